"""Benchmarks of the comparison: compute per decision, and the throughput of a whole study.

    python -m comparisons.bench                      # per-decision compute of every method
    python -m comparisons.bench study [--runs 200] [--bound 1] [--workers 2] [--methods ...]

**Per decision.** Every method runs the paper's case study (nominal) through the one loop
(:func:`stt_sym.study.engine.run_method`, ZOH at the same control period); the times are the method's own
work per decision: one evaluation of u = -κ ξ ε (also from generated C, a 10⁶-call loop), one NLP
solve of MPC (fatrop on JIT-compiled functions, also with fatrop's default initialisation for
the warm starts, fatrop interpreted and IPOPT, nominal and w̄ = 1, and from a cold guess at every
solve; with the iterations per solve and the CPU time of the whole run), one QP of the CBF-QP
(OSQP directly and through cvxpy). A control loop must finish a decision within its period, so
the table also gives the time per second of controlled motion (decision time × decisions per
second).

**Study throughput.** The ``stt-sym compare`` study (default: 200 seeds × the five default
methods at w̄ = 1, both cores), with the total wall time and each method's wall time per run
(runs advanced in lock step share their batch's time equally).
"""

from __future__ import annotations

import argparse
import sys
import time

from stt_sym import builtin_spec_path, load_spec, synthesize
from stt_sym.bench.codegen import c_call_ns


def decisions(period: float = 0.02) -> None:
    import dataclasses
    import os

    import numpy as np

    from stt_sym.study.engine import run_method
    from stt_sym.task.spec import DisturbanceSettings

    spec = load_spec(builtin_spec_path("paper_case"))
    disturbed = dataclasses.replace(spec, disturbance=DisturbanceSettings(kind="random", bound=1.0, seed=0))
    horizon = spec.simulation.horizon * spec.t_c
    rows = []  # (name, median µs, p99 µs, decisions per second)
    syn = synthesize(spec, kind="smooth", check=False)
    t = 30.0
    z = syn.tube.integrate_z(np.array([0.0, t]))[-1]
    lo, up = (np.asarray(a).ravel() for a in syn.tube.bounds(t, z))
    x = 0.5 * (lo + up) + 0.1 * (up - lo)
    rows.append(("STT smooth, generated C", c_call_ns(syn, t, x, z) / 1e3, None, 1 / period))
    _m, _r, row = run_method(spec, "stt-smooth", period=period)
    rows.append(
        ("STT smooth, CasADi from Python", row.decision_time_median_us, row.decision_time_p99_us, 1 / period)
    )

    load0 = os.getloadavg()
    mpc_lines = []
    variants = (
        ("fatrop, JIT", {}),
        ("fatrop, JIT, default init", {"warm_solver_options": {}}),  # fatrop defaults for warm starts too
        ("fatrop, interpreted", {"jit": False}),
        ("ipopt", {"solver": "ipopt", "jit": False}),
    )
    for case, task in (("nominal", spec), ("w̄=1", disturbed)):
        for label, settings in variants:
            run_cpu = time.process_time()
            method, res, row = run_method(task, "mpc", period=period, settings=settings)
            run_cpu = time.process_time() - run_cpu
            own = method.controller.decisions
            iters = np.array([d.iterations for d in own])
            times = np.array([d.solve_time for d in own]) * 1e6
            cpu = np.array([d.cpu_time for d in own]) * 1e3
            rows.append(
                (
                    f"MPC ({label}, {case}), per solve",
                    row.decision_time_median_us,
                    row.decision_time_p99_us,
                    row.decisions / horizon,
                )
            )
            mpc_lines.append(
                f"MPC {label:<26s} {case:<8s} solves {len(times):4d}  "
                f"median {np.median(times) / 1e3:6.2f} ms  p90 {np.percentile(times, 90) / 1e3:6.2f} ms  "
                f"CPU median {np.median(cpu):5.2f} ms  p90 {np.percentile(cpu, 90):5.2f} ms  "
                f"iterations mean {iters.mean():5.2f}  run CPU {run_cpu:5.2f} s  "
                f"retried {sum(d.retries > 0 for d in own)}  failed {method.controller.failures}  "
                f"satisfied {res.metrics.satisfied}"
            )
    for guess in ("tube", "line"):  # cold guess at every solve, every 0.5 s
        settings = {"warm_start": False, "retry": False, "guess": guess, "solve_period": 0.5}
        method, _res, _row = run_method(spec, "mpc", period=period, settings=settings)
        mpc = method.controller
        mpc_lines.append(
            f"MPC fatrop from the cold '{guess}' guess at every solve: "
            f"{mpc.failures} of {len(mpc.decisions)} failed"
        )
    load1 = os.getloadavg()
    for name, token in (("CBF-QP (osqp), per QP", "cbf-qp"), ("CBF-QP (cvxpy), per QP", "cbf-qp-cvxpy")):
        _m, _r, row = run_method(spec, token, period=period)
        rows.append((name, row.decision_time_median_us, row.decision_time_p99_us, row.decisions / horizon))

    c_us, py_us = rows[0][1], rows[1][1]
    print(
        f"per-decision compute on {spec.name}, control period {period:g} s (one run each, this machine; "
        f"1-min load average {load0[0]:.1f} before the MPC runs, {load1[0]:.1f} after, on "
        f"{os.cpu_count()} cores)"
    )
    head = ("method", "median", "p99", "÷ STT C", "÷ STT Python", "ms per s")
    print(f"{head[0]:<50s} {head[1]:>12s} {head[2]:>12s} {head[3]:>10s} {head[4]:>13s} {head[5]:>9s}")
    for name, med, p99, rate in rows:
        p99s = "-" if p99 is None else f"{p99:10.2f} us"
        print(
            f"{name:<50s} {med:10.3f} us {p99s:>12s} {med / c_us:10.0f} {med / py_us:13.2f} "
            f"{med * rate / 1e3:9.3f}"
        )
    print()
    print("\n".join(mpc_lines))


def _cpu_s() -> float:
    """CPU seconds of this process and its finished children (the pool's workers)."""
    import resource

    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def study(runs: int, bound: float, workers: int, methods: list[str], period: float, batch: int) -> None:
    """One study per method (so each method's CPU time is measured alone), then the totals.

    CPU seconds do not depend on how loaded the machine is; the wall time an idle machine would
    need is at least the CPU total divided by the workers.
    """
    from stt_sym.study.engine import make_tasks, run_study
    from stt_sym.study.report import SUMMARY_COLUMNS, to_markdown

    spec = load_spec(builtin_spec_path("paper_case"))
    lines, summary = [], []
    for m in methods:
        tasks = make_tasks(spec, [m], runs, bound=bound, period=period)
        c0, t0 = _cpu_s(), time.perf_counter()
        result = run_study(tasks, workers=workers, batch=batch)
        lines.append((m, time.perf_counter() - t0, _cpu_s() - c0, result.executor))
        summary += result.summary()
        print(f"{m}: {lines[-1][1]:.1f} s wall, {lines[-1][2]:.1f} s CPU", file=sys.stderr, flush=True)
    print(to_markdown(summary, SUMMARY_COLUMNS), end="")
    print(f"\n{runs} seeds × {len(methods)} methods, w̄ = {bound:g}, period {period:g} s, batch {batch}")
    print(f"{'method':<18s} {'wall [s]':>9s} {'CPU [s]':>9s} {'CPU per run [s]':>16s}  executor")
    for m, wall, cpu, ex in lines:
        print(f"{m:<18s} {wall:9.1f} {cpu:9.1f} {cpu / runs:16.3f}  {ex}")
    wall = sum(x[1] for x in lines)
    cpu = sum(x[2] for x in lines)
    print(
        f"{'total':<18s} {wall:9.1f} {cpu:9.1f}   idle-machine wall >= CPU / {workers} "
        f"= {cpu / workers:.1f} s"
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m comparisons.bench", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="what")
    d = sub.add_parser("decisions", help="per-decision compute (default)")
    d.add_argument("--period", type=float, default=0.02)
    s = sub.add_parser("study", help="throughput of a whole study")
    s.add_argument("--runs", type=int, default=200)
    s.add_argument("--bound", type=float, default=1.0)
    s.add_argument("--workers", type=int, default=2)
    s.add_argument("--period", type=float, default=0.02)
    s.add_argument("--batch", type=int, default=25, help="runs of one method advanced in lock step (1: none)")
    s.add_argument("--methods", default="stt-smooth,stt-closed-form,stt-circumvent,mpc,cbf-qp")
    args = p.parse_args(argv)
    if args.what == "study":
        methods = [m for m in args.methods.split(",") if m]
        study(args.runs, args.bound, args.workers, methods, args.period, args.batch)
    else:
        decisions(getattr(args, "period", 0.02))
    return 0


if __name__ == "__main__":
    sys.exit(main())
