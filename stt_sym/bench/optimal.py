"""Benchmark of the minimum-effort tube: synthesis time, effort ÷ L*²/t_c, tube speed, disturbed runs.

``python -m stt_sym.bench.optimal [--repeats 5] [--disturbed 20] [--random 3]`` prints

* the synthesis time of ``kind="optimal"`` on the case study (route search + QP + certification),
  the median of several uncached runs, cold (first, including the QP's construction) and warm;
  likewise the unicycle's look-ahead tube on the public arena and the double integrator's held
  design on the narrow passage (every cache cleared before each run);
* one table over every built-in task and a few random 2-D integrator tasks: L*²/t_c
  (:func:`stt_sym.plan.bounds.effort_lower_bound`), ℓ²/t_c (the least effort of any tube of
  half-width ≥ r_min, :func:`stt_sym.tubes.optimal.centre_effort_floor`, and its ratio to L*²/t_c:
  the price of the least width), the nominal closed-loop effort ∫‖u‖² of the closed-form tube and
  of the optimal tube with a constant and with a variable width and its ratio to the bound, the
  peak centre speed max_t ‖ċ‖ and the variable tube's range of half-widths;
* on the case study with ‖w‖∞ ≤ 1 (seeded random disturbances): success and effort of the tubes;
* on the case study with a 10 Hz zero-order-hold loop (κ = 0.1): whether each tube can be tracked
  (the variable width also with the least half-width that rate needs, r_min = 0.2 m).

Timings depend on the machine's load; ratios and efforts do not.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time

import numpy as np

from stt_sym.control.law import STTController
from stt_sym.errors import PlanError
from stt_sym.plan.bounds import effort_lower_bound
from stt_sym.sim.simulate import simulate
from stt_sym.synthesis.routes import build_tube, optimal_tube, plan_for, plan_for_kind
from stt_sym.task.spec import (
    Box,
    DisturbanceSettings,
    Spec,
    SystemSettings,
    TubeSettings,
    builtin_spec_path,
    builtin_specs,
    load_spec,
)
from stt_sym.tubes.optimal import OptimalTube, centre_effort_floor
from stt_sym.verify.certify import certify

__all__ = ["peak_speed", "random_tasks", "robot_synthesis_times", "run_table", "synthesis_times"]

#: The tubes compared: (label, tube kind, tube options).
_TUBES = (
    ("closed-form", "closed-form", {}),
    ("optimal, constant width", "optimal", {"width": "constant"}),
    ("optimal", "optimal", {"width": "variable"}),
)


def random_tasks(count: int = 3, seed: int = 2024) -> list[Spec]:
    """``count`` random 2-D integrator tasks with two or three box obstacles, reproducible from ``seed``.

    S near the left edge of a 12 × 10 field, T near the right edge, obstacles between them; a draw
    is kept when the closed-form tube of the planner is certified, so every method has a tube.
    """

    rng = np.random.default_rng(seed)
    out: list[Spec] = []
    while len(out) < count:
        s = rng.uniform([0.0, 0.0], [1.0, 9.0])
        t = rng.uniform([10.0, 0.0], [11.0, 9.0])
        obstacles = []
        for j in range(int(rng.integers(2, 4))):
            lo = rng.uniform([2.5, 0.0], [8.5, 8.5])
            size = rng.uniform([0.5, 1.0], [2.0, 4.0])
            obstacles.append(Box(tuple(lo), tuple(np.minimum(lo + size, [9.5, 10.0])), name=f"U{j + 1}"))
        try:
            spec = Spec(
                t_c=float(np.round(rng.uniform(30.0, 60.0))),
                initial=Box(tuple(s), tuple(s + 1.0), name="initial"),
                target=Box(tuple(t), tuple(t + 1.0), name="target"),
                unsafe=tuple(obstacles),
                system=SystemSettings("integrator"),
                tube=TubeSettings(kind="closed-form", delta=3.0, delta_t=0.3, v=0.05, d_u=0.1),
                name=f"random_{len(out) + 1}",
            )
            if certify(build_tube(plan_for(spec), "closed-form")).certified:
                out.append(spec)
        except PlanError:
            continue
    return out


def peak_speed(tube, samples: int = 8001) -> float:
    """max over [0, t_c] of the centre's speed ‖ċ(t)‖₂ on a dense grid (γ̇_L = ċ for the
    constant-width tubes; the spline's own derivative for the optimal tube)."""
    ts = np.linspace(0.0, tube.t_c, samples)
    if isinstance(tube, OptimalTube):
        return float(np.linalg.norm(tube.centre.evaluate(ts, 1), axis=1).max())
    return float(np.linalg.norm(tube.sample(ts).dlower, axis=1).max())


def synthesis_times(spec: Spec, repeats: int = 5) -> dict:
    """Wall times [s] of ``optimal_tube`` without its result cache: the first call (it also builds
    the QP's structure), the median of ``repeats`` more, and the median including ``plan_for``."""
    plan = plan_for(spec)
    times, with_plan = [], []
    for _ in range(repeats + 1):
        t0 = time.perf_counter()
        optimal_tube(plan, use_cache=False)
        times.append(time.perf_counter() - t0)
    for _ in range(repeats):
        t0 = time.perf_counter()
        optimal_tube(plan_for(spec, cache=False), use_cache=False)
        with_plan.append(time.perf_counter() - t0)
    med = statistics.median
    return {"first": times[0], "median": med(times[1:]), "with_plan": med(with_plan)}


def robot_synthesis_times(repeats: int = 5) -> list[tuple[str, str, list[float]]]:
    """Wall times [s] of the robots' designs with every cache cleared before each run: the
    unicycle's synthesis on the public arena (its look-ahead point's plan, minimum-effort tube and
    continuous certificate) and the double integrator's held design on the narrow
    passage (tube, law search and the velocity, input and offset proofs)."""
    from stt_sym.memo import clear_caches
    from stt_sym.synthesis.pipeline import synthesize
    from stt_sym.synthesis.second_order import design_second_order
    from stt_sym.task.task import as_task

    out = []
    arena = load_spec(builtin_spec_path("unicycle_arena"))
    passage = load_spec(builtin_spec_path("double_integrator_narrow_passage"))
    for name, what, run in (
        ("unicycle_arena", "unicycle look-ahead tube synthesis", lambda: synthesize(as_task(arena))),
        (
            "double_integrator_narrow_passage",
            "double-integrator held design",
            lambda: design_second_order(passage),
        ),
    ):
        times = []
        for _ in range(repeats + 1):
            clear_caches()
            t0 = time.perf_counter()
            run()
            times.append(time.perf_counter() - t0)
        out.append((name, what, times))
    return out


def _tube(spec: Spec, kind: str, options: dict):
    spec = spec.with_options(**options)
    return spec, build_tube(plan_for_kind(spec, kind), kind)


def _run(spec: Spec, kind: str, options: dict):
    spec, tube = _tube(spec, kind, options)
    ctrl = STTController(tube, kappa=spec.controller.kappa, e_max=spec.controller.e_max)
    return tube, simulate(spec, ctrl)


def run_table(specs: list[Spec]) -> list[dict]:
    """One row per task: bound, nominal efforts and ratios, peak centre speeds, half-widths."""
    rows = []
    for spec in specs:
        bound = effort_lower_bound(spec)
        floor = centre_effort_floor(plan_for_kind(spec, "optimal"))
        row = {"task": spec.name, "bound": bound.effort, "valid": bound.valid, "floor": floor}
        for label, kind, options in _TUBES:
            try:
                tube, res = _run(spec, kind, options)
            except PlanError:  # the detour tubes have no plan for some tasks (moving obstacles)
                row[label] = None
                continue
            row[label] = {
                "effort": res.metrics.effort_l2,
                "ratio": res.metrics.effort_l2 / bound.effort,
                "speed": peak_speed(tube),
                "satisfied": res.satisfied,
            }
            if isinstance(tube, OptimalTube):
                r = tube.centre.evaluate(np.linspace(0.0, spec.t_c, 8001), which="half-width")
                row[label]["half_width"] = (r.min(axis=0), r.max(axis=0))
        rows.append(row)
    return rows


def _print_table(rows: list[dict]) -> None:
    print(
        "| task | L*²/t_c | ℓ²/t_c (r ≥ r_min) | closed-form effort (÷) | optimal, constant width (÷) | "
        "optimal (÷) | peak centre speed closed-form / constant / optimal | optimal half-widths |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        mark = "" if r["valid"] else " (not a bound: model)"
        floor = "-" if r["floor"] is None else f"{r['floor']:.4g} ({r['floor'] / r['bound']:.3g})"
        cells, speeds = [], []
        for label, _, _ in _TUBES:
            m = r[label]
            cells.append("-" if m is None else f"{m['effort']:.4g} ({m['ratio']:.3g})")
            speeds.append("-" if m is None else f"{m['speed']:.3g}")
        op = r["optimal"]
        widths = "-" if op is None else f"{op['half_width'][0].min():.3g} – {op['half_width'][1].max():.3g}"
        print(
            f"| {r['task']} | {r['bound']:.4g}{mark} | {floor} | {' | '.join(cells)} | "
            f"{' / '.join(speeds)} | {widths} |"
        )


def disturbed(spec: Spec, seeds: int = 20) -> dict:
    """Success count and efforts of the tubes under ‖w‖∞ ≤ 1, seeds 0..seeds-1."""
    out = {}
    for label, kind, options in _TUBES:
        spec_k, tube = _tube(spec, kind, options)
        ctrl = STTController(tube, kappa=spec.controller.kappa, e_max=spec.controller.e_max)
        ok, efforts = 0, []
        for seed in range(seeds):
            s = dataclasses.replace(spec_k, disturbance=DisturbanceSettings("random", 1.0, seed=seed))
            res = simulate(s, ctrl)
            ok += res.satisfied
            efforts.append(res.metrics.effort_l2)
        out[label] = {
            "satisfied": ok,
            "runs": seeds,
            "effort_median": float(np.median(efforts)),
            "effort_min": float(np.min(efforts)),
            "effort_max": float(np.max(efforts)),
        }
    return out


def sampled(spec: Spec, period: float = 0.1, kappa: float = 0.1) -> dict:
    """The tubes under a zero-order-hold loop of ``period`` with gain κ (no disturbance).

    The law's gain near e = 0 is 4κ/r²; κ must make the held-input loop stable at the period
    (4κ h / r² < 2), and the tube must then be slow enough for the lag |ċ| r²/(4κ) to stay inside.
    The variable width is also run with r_min = 0.2 m in the plane (4κh/r² = 1), as a rate-aware
    design sets it.
    """
    out = {}
    rate_aware = (
        "optimal, r_min = 0.2 m",
        "optimal",
        {"width": "variable", "min_half_width": (0.2, 0.2, 0.45)},
    )
    for label, kind, options in (*_TUBES, rate_aware):
        spec_k, tube = _tube(spec, kind, options)
        res = simulate(spec_k, STTController(tube, kappa=kappa), sampled=True, dt=period)
        out[label] = {
            "satisfied": res.satisfied,
            "max_abs_e": res.metrics.max_abs_e,
            "effort": res.metrics.effort_l2,
        }
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m stt_sym.bench.optimal", description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=5, help="timed synthesis runs (median)")
    p.add_argument("--disturbed", type=int, default=20, help="disturbed seeds on the case study (0: skip)")
    p.add_argument("--random", type=int, default=3, help="random 2-D tasks in the table")
    args = p.parse_args(argv)
    case = load_spec(builtin_spec_path("paper_case"))
    t = synthesis_times(case, args.repeats)
    print(
        f"optimal tube synthesis on paper_case (route + QP + certification): first {t['first']:.3f} s, "
        f"median of {args.repeats} further runs {t['median']:.3f} s, with plan_for {t['with_plan']:.3f} s "
        "(measured under the machine's current load)"
    )
    for name, what, times in robot_synthesis_times(args.repeats):
        print(f"{what} on {name}: first {times[0]:.3f} s, median of {len(times) - 1} further runs "
              f"{statistics.median(times[1:]):.3f} s (target ≤ 2 s)")  # fmt: skip
    specs = [s for s in (load_spec(builtin_spec_path(n)) for n in builtin_specs()) if not s.system.robot]
    specs += random_tasks(args.random)
    _print_table(run_table(specs))
    if args.disturbed:
        d = disturbed(case, args.disturbed)
        print(f"\npaper_case, ‖w‖∞ ≤ 1 (random, seeds 0..{args.disturbed - 1}):")
        print("| tube | satisfied | effort median | min | max |")
        print("|---|---|---|---|---|")
        for label, r in d.items():
            print(
                f"| {label} | {r['satisfied']}/{r['runs']} | {r['effort_median']:.4g} | "
                f"{r['effort_min']:.4g} | {r['effort_max']:.4g} |"
            )
    period, kappa = 0.1, 0.1
    print(f"\npaper_case, sampled-data loop at {1 / period:g} Hz, κ = {kappa:g}, no disturbance:")
    print("| tube | satisfied | max abs e | effort |")
    print("|---|---|---|---|")
    for label, r in sampled(case, period, kappa).items():
        e = r["max_abs_e"]
        print(f"| {label} | {r['satisfied']} | {e:.3g} | {r['effort']:.4g} |")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
