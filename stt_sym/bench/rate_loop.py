"""The continuous rate-loop designs on a study's seeded starts (docs/design.md §13).

``python -m stt_sym.bench.rate_loop [--task planar_arm] [--seeds 20] [--bound 1]`` designs the
task's continuous rate loop (:func:`stt_sym.synthesis.planar_arm.design_arm` for an arm, else
:func:`stt_sym.synthesis.second_order.design_continuous`) from each seed's start (the one draw of
every study, :func:`stt_sym.study.tasks.seeded_spec`), runs it in its own continuous loop on the
plant masses × each ``--scales`` (an arm; 1 otherwise) under random and bias disturbances of
‖w‖∞ ≤ ``--bound``, and prints per cell how many starts were certified, how many runs met the task
and how many kept every stated bound (|e| ≤ ē, |q′| ≤ v̄, |u| ≤ ū), and the peak |u|. These runs are
the design's own continuous loop, not the study's sampled loop.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from stt_sym.errors import PlanError
from stt_sym.sim.arm import simulate_arm
from stt_sym.study.tasks import seeded_spec
from stt_sym.task.spec import builtin_spec_path, load_spec

__all__ = ["main", "rate_loop_cells"]


def _design(spec):
    if spec.system.model == "planar_arm":
        from stt_sym.synthesis.planar_arm import design_arm

        return design_arm(spec)
    from stt_sym.synthesis.second_order import design_continuous

    spec = dataclasses.replace(spec, controller=dataclasses.replace(spec.controller, period=None))
    return design_continuous(spec)


def rate_loop_cells(spec, seeds: int, bound: float, scales=(1.0,), kinds=("random", "bias")) -> list[dict]:
    """One dict per (disturbance class, mass scale): certified starts, runs met, bounds kept, peaks."""
    out = []
    designs = {}
    for kind in kinds:
        for seed in range(seeds):
            s = seeded_spec(spec, seed, bound, kind)
            try:
                designs[kind, seed] = _design(s)
            except PlanError as exc:  # a start with no design: counted as not certified
                designs[kind, seed] = exc
    for kind in kinds:
        for scale in scales:
            cert = met = kept = 0
            peaks_u, peaks_qd = [], []
            for seed in range(seeds):
                d = designs[kind, seed]
                if isinstance(d, Exception) or not d.certified:
                    continue
                cert += 1
                r = simulate_arm(d, scale=scale)
                c = d.check
                ok = (
                    np.all(np.array(r["max_abs_tau"]) <= c.tau_bound)
                    and np.all(np.array(r["max_abs_qd"]) <= c.qd_bound)
                    and np.all(np.array(r["max_abs_e"]) <= c.e_bar)
                )
                kept += bool(ok)
                met += bool(r["met_at_samples"])
                peaks_u.append(max(r["max_abs_tau"]))
                peaks_qd.append(max(r["max_abs_qd"]))
            out.append(
                dict(kind=kind, scale=scale, seeds=seeds, certified=cert, met=met, kept=kept,
                     peak_u_median=float(np.median(peaks_u)) if peaks_u else float("nan"),
                     peak_u_max=float(np.max(peaks_u)) if peaks_u else float("nan"),
                     peak_qd_max=float(np.max(peaks_qd)) if peaks_qd else float("nan"))
            )  # fmt: skip
    return out


def main(argv=None) -> int:
    head = __doc__.splitlines()[0]
    p = argparse.ArgumentParser(prog="python -m stt_sym.bench.rate_loop", description=head)
    p.add_argument("--task", default="planar_arm", help="a built-in task or a task file (default planar_arm)")
    p.add_argument("--seeds", type=int, default=20)
    p.add_argument("--bound", type=float, default=None, help="‖w‖∞ (default: the task's [disturbance] bound)")
    p.add_argument("--scales", default="0.5,1,2", help="an arm's plant mass scales (default 0.5,1,2)")
    a = p.parse_args(argv)
    path = builtin_spec_path(a.task) if not a.task.endswith(".toml") else a.task
    spec = load_spec(path)
    bound = float(spec.disturbance.bound if a.bound is None else a.bound)
    scales = tuple(float(v) for v in a.scales.split(",")) if spec.system.model == "planar_arm" else (1.0,)
    t0 = time.perf_counter()
    cells = rate_loop_cells(spec, a.seeds, bound, scales)
    print(f"{spec.name}: the continuous rate-loop design on {a.seeds} seeded starts, ‖w‖∞ <= {bound:g}")
    head = "| w class | masses | certified | met | bounds kept | peak |u| median | peak |u| max "
    print(head + "| peak |q'| max |")
    print("|---|---|---|---|---|---|---|---|")
    for c in cells:
        print(
            f"| {c['kind']} | {c['scale']:g}x | {c['certified']}/{c['seeds']} | "
            f"{c['met']}/{c['certified']} | "
            f"{c['kept']}/{c['certified']} | {c['peak_u_median']:.3g} | {c['peak_u_max']:.3g} | "
            f"{c['peak_qd_max']:.3g} |"
        )
    print(f"({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
