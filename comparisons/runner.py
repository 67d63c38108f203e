"""Comparison studies: methods × seeds on one task, through the one simulator and metrics module.

Each run draws, from its seed, an initial state x0 in the central half of S (a tube needs room
around x0: d_S > 0), a disturbance realisation (seeded random, ‖w‖∞ ≤ ``bound``) and optionally
applies model mismatch to the *plant* (a gain error in g and an unmodelled drift), which no
controller is told about. Runs are independent and deterministic given their seed, so a local
process pool and a Dask cluster give identical results (timings aside).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import casadi as ca
import numpy as np

from stt_sym.errors import SpecError
from stt_sym.spec import DisturbanceSettings, Spec
from stt_sym.systems import ControlAffineSystem, system_for

__all__ = [
    "METHODS",
    "RunTask",
    "StudyResult",
    "decision_time_us",
    "make_tasks",
    "run_one",
    "run_study",
    "summarise",
]

#: Method names accepted by the runner and ``stt-sym compare --methods``.
METHODS = (
    "stt-smooth",
    "stt-closed-form",
    "stt-circumvent",
    "stt-optimal",
    "mpc",
    "cbf-qp",
    "cbf-qp-cvxpy",
)
#: Per-run fields that depend on the machine's load, excluded when comparing two executions.
TIMING_FIELDS = (
    "step_time_median_us",
    "step_time_p99_us",
    "decision_time_median_us",
    "decision_time_p99_us",
    "wall_time_s",
)


@dataclass(frozen=True)
class RunTask:
    """One simulation: a method on the task from a seeded initial state and disturbance."""

    spec: Spec
    method: str
    seed: int
    bound: float = 0.0
    gain_error: float = 0.0
    drift: float = 0.0


def make_controller(spec: Spec, method: str):
    """A fresh controller of ``method`` for ``spec`` (callable (t, x) -> u)."""
    if method.startswith("stt-"):
        from stt_sym.pipeline import synthesize

        return synthesize(spec, kind=method[4:], check=False).controller
    if method == "mpc":
        from comparisons.mpc import MPCController

        return MPCController(spec)
    if method in ("cbf-qp", "cbf-qp-cvxpy"):
        from comparisons.cbf_qp import CBFQPController

        return CBFQPController(spec, backend="cvxpy" if method.endswith("cvxpy") else "osqp")
    raise SpecError(f"method={method!r}: expected one of {', '.join(METHODS)}")


def mismatched_plant(system: ControlAffineSystem, gain_error: float, drift: float) -> ControlAffineSystem:
    """The plant with g scaled by (1 + gain_error) and an unmodelled drift `drift`·sin(x) added."""
    if gain_error == 0 and drift == 0:
        return system
    return dataclasses.replace(
        system,
        name=f"{system.name}+mismatch",
        f=lambda x: system.f(x) + drift * ca.sin(x),
        g=lambda x: (1 + gain_error) * system.g(x),
    )


def _task_spec(task: RunTask) -> Spec:
    spec = task.spec
    rng = np.random.default_rng(task.seed)
    lo, hi = spec.initial.lo_array, spec.initial.hi_array
    c, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    x0 = c + rng.uniform(-0.5, 0.5, size=spec.n) * half
    dist = (
        DisturbanceSettings(kind="random", bound=task.bound, seed=task.seed)
        if task.bound > 0
        else DisturbanceSettings()
    )
    return dataclasses.replace(spec, x0=tuple(x0.tolist()), disturbance=dist)


def run_one(task: RunTask) -> dict:
    """Run one task and return its row (plain data, picklable)."""
    from stt_sym.simulate import simulate

    spec = _task_spec(task)
    t0 = time.perf_counter()
    ctrl = make_controller(spec, task.method)
    plant = mismatched_plant(system_for(spec), task.gain_error, task.drift)
    result = simulate(spec, ctrl, system=plant)
    m = result.metrics
    decision = decision_time_us(ctrl, result)
    return {
        "method": task.method,
        "seed": task.seed,
        "x0": list(spec.x0),
        "bound": task.bound,
        "gain_error": task.gain_error,
        "drift": task.drift,
        "satisfied": m.satisfied,
        "reached": m.reached,
        "reach_time": m.reach_time,
        "late": bool(m.reached is False or (m.reach_time is not None and m.reach_time > spec.t_c)),
        "collided": m.collided,
        "deadlock": bool(getattr(ctrl, "deadlocked", False)),
        "min_clearance": m.min_clearance,
        "inside_tube": m.inside_tube,
        "effort_l2": m.effort_l2,
        "peak_u": m.peak_u,
        "step_time_median_us": m.step_time_us["median"],
        "step_time_p99_us": m.step_time_us["p99"],
        "decision_time_median_us": decision[0],
        "decision_time_p99_us": decision[1],
        "wall_time_s": time.perf_counter() - t0,
        "notes": "; ".join(result.notes),
        # Plane trajectory every 0.5 s, for the figures (not written to the CSV/JSON tables).
        "_spec": task.spec,
        "_xy": result.trajectory.x[:: max(1, round(0.5 / spec.simulation.dt)), :2].tolist(),
    }


def decision_time_us(ctrl, result) -> tuple[float, float]:
    """(median, p99) compute per decision [µs]: one evaluation of the law, one QP, one NLP solve.

    MPC solves once per MPC step and only holds its input in between, so its per-call time would
    hide the solve; its own solve records are used instead.
    """
    if getattr(ctrl, "solves", None):
        dec = np.array([s.solve_time for s in ctrl.solves]) * 1e6
        return float(np.median(dec)), float(np.percentile(dec, 99))
    return result.metrics.step_time_us["median"], result.metrics.step_time_us["p99"]


def make_tasks(
    spec: Spec,
    methods: Sequence[str],
    runs: int,
    *,
    bound: float = 0.0,
    gain_error: float = 0.0,
    drift: float = 0.0,
    seed0: int = 0,
) -> list[RunTask]:
    for m in methods:
        if m not in METHODS:
            raise SpecError(f"--methods: unknown method {m!r}; expected some of {', '.join(METHODS)}")
    if runs < 1:
        raise SpecError(f"--runs={runs}: expected at least 1")
    for name, v in (("--bound", bound), ("--gain-error", gain_error), ("--drift", drift)):
        if not math.isfinite(v) or v < 0 or (name == "--gain-error" and v >= 1):
            raise SpecError(
                f"{name}={v!r}: expected a finite value >= 0" + (" and < 1" if name == "--gain-error" else "")
            )
    return [RunTask(spec, m, seed0 + i, bound, gain_error, drift) for i in range(runs) for m in methods]


@dataclass
class StudyResult:
    rows: list[dict]
    wall_time_s: float
    executor: str

    def summary(self) -> list[dict]:
        return summarise(self.rows)


def run_study(
    tasks: Sequence[RunTask],
    *,
    workers: int = 2,
    dask_address: str | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> StudyResult:
    """Run every task on a local process pool (default) or on an existing Dask cluster."""
    t0 = time.perf_counter()
    rows: list[dict] = []
    if dask_address:
        from distributed import Client, as_completed

        with Client(dask_address) as client:
            futures = client.map(run_one, list(tasks), pure=False)
            index = {f.key: i for i, f in enumerate(futures)}
            out: list[dict | None] = [None] * len(futures)
            for k, fut in enumerate(as_completed(futures), 1):
                out[index[fut.key]] = fut.result()
                if progress:
                    progress(k, len(futures))
            rows = [r for r in out if r is not None]
        executor = f"dask ({dask_address})"
    elif workers <= 1:
        for k, task in enumerate(tasks, 1):
            rows.append(run_one(task))
            if progress:
                progress(k, len(tasks))
        executor = "serial"
    else:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            for k, row in enumerate(pool.map(run_one, tasks), 1):
                rows.append(row)
                if progress:
                    progress(k, len(tasks))
        executor = f"process pool ({workers} workers)"
    return StudyResult(rows, time.perf_counter() - t0, executor)


def _stats(values):
    v = np.array([x for x in values if x is not None and np.isfinite(x)], dtype=float)
    if not v.size:
        return None, None
    return float(v.mean()), float(np.percentile(v, 90))


def summarise(rows: Sequence[dict], reference_effort: float | None = None) -> list[dict]:
    """One line per method: success rate, failure counts, effort, peak, clearance, timing."""
    out = []
    for method in dict.fromkeys(r["method"] for r in rows):
        rs = [r for r in rows if r["method"] == method]
        eff_mean, eff_p90 = _stats(r["effort_l2"] for r in rs)
        reach = [r["reach_time"] for r in rs if r["reach_time"] is not None]
        line = {
            "method": method,
            "runs": len(rs),
            "success_rate": sum(r["satisfied"] for r in rs) / len(rs),
            "collisions": sum(r["collided"] for r in rs),
            "deadlocks": sum(r["deadlock"] for r in rs),
            "late_or_missed": sum(r["late"] for r in rs),
            "effort_mean": eff_mean,
            "effort_p90": eff_p90,
            "effort_over_reference": (eff_mean / reference_effort)
            if (reference_effort and eff_mean)
            else None,
            "peak_u_mean": _stats(r["peak_u"] for r in rs)[0],
            "min_clearance_min": min(r["min_clearance"] for r in rs),
            "reach_time_mean": float(np.mean(reach)) if reach else None,
            "step_time_median_us": float(np.median([r["step_time_median_us"] for r in rs])),
            "step_time_p99_us": float(np.percentile([r["step_time_p99_us"] for r in rs], 99)),
            "decision_time_median_us": float(np.median([r["decision_time_median_us"] for r in rs])),
            "decision_time_p99_us": float(np.percentile([r["decision_time_p99_us"] for r in rs], 99)),
        }
        out.append(line)
    return out


def write_outputs(study: StudyResult, folder, *, reference_effort: float | None = None) -> list[str]:
    """results.csv, results.json, summary.json, summary.md (and figures) into ``folder``."""
    from pathlib import Path

    folder = Path(folder)
    rows = public_rows(study.rows)
    with (folder / "results.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        for r in rows:
            w.writerow({k: (json.dumps(v) if isinstance(v, list) else v) for k, v in r.items()})
    from stt_sym.cli import write_json

    summary = summarise(rows, reference_effort)
    write_json(folder / "results.json", rows)
    write_json(
        folder / "summary.json",
        {
            "executor": study.executor,
            "wall_time_s": study.wall_time_s,
            "reference_effort": reference_effort,
            "methods": summary,
        },
    )
    (folder / "summary.md").write_text(summary_markdown(summary))
    write_figures(study.rows, study.rows[0]["_spec"] if "_spec" in study.rows[0] else None, folder)
    return [
        "results.csv",
        "results.json",
        "summary.json",
        "summary.md",
        "trajectories.png",
        "distributions.png",
    ]


def public_rows(rows: Sequence[dict]) -> list[dict]:
    """Rows without the private fields (trajectories) used only for figures."""
    return [{k: v for k, v in r.items() if not k.startswith("_")} for r in rows]


def write_figures(rows: Sequence[dict], spec: Spec | None, folder) -> None:
    """Trajectories of every method (first seed) on one plane; effort and step-time distributions."""
    import matplotlib.pyplot as plt

    from stt_sym import plotting

    methods = list(dict.fromkeys(r["method"] for r in rows))
    fig, ax = plt.subplots(figsize=(7, 5.2), constrained_layout=True)
    if spec is not None:
        plotting.draw_sets(ax, spec)
    first = min(r["seed"] for r in rows)
    for k, m in enumerate(methods):
        for r in rows:
            if r["method"] == m and r["seed"] == first:
                xy = np.array(r["_xy"])
                ax.plot(
                    xy[:, 0],
                    xy[:, 1],
                    color=plotting.COLORS[k % len(plotting.COLORS)],
                    lw=1.3,
                    label=m,
                    ls=("-", "--", "-.", ":")[k % 4],
                )
    ax.legend(fontsize=8, loc="upper left")
    ax.set_title(f"trajectories of every method (seed {first})")
    plotting.save(fig, folder / "trajectories")
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
    for ax, key, label in (
        (axes[0], "effort_l2", "∫‖u‖²dt"),
        (axes[1], "decision_time_median_us", "decision [µs]"),
    ):
        data = [[r[key] for r in rows if r["method"] == m and np.isfinite(r[key])] for m in methods]
        ax.boxplot(data, tick_labels=methods)
        ax.set_yscale("log")
        ax.set_ylabel(label)
        ax.tick_params(axis="x", rotation=30)
        ax.grid(alpha=0.3, which="both")
    axes[0].set_title("control effort per run")
    axes[1].set_title("compute per decision (median per run; MPC: per NLP solve)")
    plotting.save(fig, folder / "distributions")


def summary_markdown(summary: Sequence[dict]) -> str:
    def f(v, spec=".3g"):
        return "–" if v is None else (format(v, spec) if isinstance(v, float) else str(v))

    lines = [
        "| method | runs | success | collisions | deadlocks | late/missed | effort mean | effort p90 | "
        "÷ reference | peak ‖u‖ | min clearance | reach time | decision median [µs] | decision p99 [µs] |",
        "|" + "---|" * 14,
    ]
    for s in summary:
        lines.append(
            f"| {s['method']} | {s['runs']} | {s['success_rate']:.0%} | {s['collisions']} | "
            f"{s['deadlocks']} | {s['late_or_missed']} | {f(s['effort_mean'])} | {f(s['effort_p90'])} | "
            f"{f(s['effort_over_reference'])} | {f(s['peak_u_mean'])} | {f(s['min_clearance_min'])} | "
            f"{f(s['reach_time_mean'])} | {f(s['decision_time_median_us'])} | "
            f"{f(s['decision_time_p99_us'])} |"
        )
    return "\n".join(lines) + "\n"
