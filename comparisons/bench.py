"""Per-step compute time of every method's fastest implementation, in one run, as ratios.

    python -m comparisons.bench

Every method runs the paper's case study (nominal) through the one simulator; the times are the
controller's own work per decision:

* STT: one evaluation of u = -κ ξ ε, from generated C (10⁶-call loop) and through the CasADi
  Function from Python (the simulator's measured calls);
* MPC: one NLP solve per re-solve (every 0.1 s; the calls in between evaluate the ancillary
  feedback), with fatrop on JIT-compiled functions (default), fatrop interpreted, and IPOPT; on the
  disturbed case (w̄ = 1, seed 0) too, and from a cold guess at every solve (no warm start, no
  retries: the failure count of each cold guess);
* CBF-QP: one QP per control step (every 0.02 s), OSQP directly (fast path) and through cvxpy.

A control loop must finish a decision within its period, so the table also gives the time per
second of controlled motion (decision time × decisions per second).
"""

from __future__ import annotations

import numpy as np

from stt_sym import builtin_spec_path, load_spec, simulate, synthesize
from stt_sym.bench_codegen import c_call_ns


def main() -> None:
    from comparisons.cbf_qp import CBFQPController
    from comparisons.mpc import MPCController

    spec = load_spec(builtin_spec_path("paper_case"))
    dt = spec.simulation.dt
    rows = []  # (method, median µs, p99 µs, decisions per second)

    syn = synthesize(spec, kind="smooth", check=False)
    t = 30.0
    z = syn.tube.integrate_z(np.array([0.0, t]))[-1]
    lo, up = (np.asarray(a).ravel() for a in syn.tube.bounds(t, z))
    x = 0.5 * (lo + up) + 0.1 * (up - lo)
    rows.append(("STT smooth, generated C", c_call_ns(syn, t, x, z) / 1e3, None, 1 / dt))
    r = simulate(spec, syn.controller)
    rows.append(
        (
            "STT smooth, CasADi from Python",
            r.metrics.step_time_us["median"],
            r.metrics.step_time_us["p99"],
            1 / dt,
        )
    )
    import dataclasses
    import os

    from comparisons.mpc import MPCSettings
    from stt_sym.spec import DisturbanceSettings

    load0 = os.getloadavg()
    disturbed = dataclasses.replace(spec, disturbance=DisturbanceSettings(kind="random", bound=1.0, seed=0))
    mpc_lines = []
    variants = (
        ("fatrop, JIT", MPCSettings()),
        ("fatrop, interpreted", MPCSettings(jit=False)),
        ("ipopt", MPCSettings(solver="ipopt", jit=False)),
    )
    for case, task in (("nominal", spec), ("w̄=1", disturbed)):
        for label, st in variants:
            mpc = MPCController(task, st)
            res = simulate(task, mpc)
            times = np.array([d.solve_time for d in mpc.decisions]) * 1e6
            cpu = np.array([d.cpu_time for d in mpc.decisions]) * 1e3
            rows.append(
                (
                    f"MPC ({label}, {case}), per solve",
                    float(np.median(times)),
                    float(np.percentile(times, 99)),
                    1 / st.solve_period,
                )
            )
            mpc_lines.append(
                f"MPC {label:<20s} {case:<8s} solves {len(times):4d}  "
                f"median {np.median(times) / 1e3:6.2f} ms  p90 {np.percentile(times, 90) / 1e3:6.2f} ms  "
                f"CPU median {np.median(cpu):5.2f} ms  p90 {np.percentile(cpu, 90):5.2f} ms  "
                f"retried {sum(d.retries > 0 for d in mpc.decisions)}  failed {mpc.failures}  "
                f"satisfied {res.metrics.satisfied}"
            )
    for guess in ("tube", "line"):  # cold guess at every solve, every 0.5 s (177 solves)
        st = MPCSettings(warm_start=False, retry=False, guess=guess, solve_period=0.5)
        mpc = MPCController(spec, st)
        simulate(spec, mpc)
        mpc_lines.append(
            f"MPC fatrop from the cold '{guess}' guess at every solve: "
            f"{mpc.failures} of {len(mpc.decisions)} failed"
        )
    load1 = os.getloadavg()
    for backend in ("osqp", "cvxpy"):
        r = simulate(spec, CBFQPController(spec, backend=backend))
        rows.append(
            (
                f"CBF-QP ({backend}), per QP",
                r.metrics.step_time_us["median"],
                r.metrics.step_time_us["p99"],
                1 / dt,
            )
        )

    c_us, py_us = rows[0][1], rows[1][1]
    print(
        f"per-decision compute on {spec.name} (one run, this machine; 1-min load average "
        f"{load0[0]:.1f} before the MPC runs, {load1[0]:.1f} after, on {os.cpu_count()} cores)"
    )
    head = ("method", "median", "p99", "÷ STT C", "÷ STT Python", "ms per s")
    print(f"{head[0]:<44s} {head[1]:>12s} {head[2]:>12s} {head[3]:>10s} {head[4]:>13s} {head[5]:>9s}")
    for name, med, p99, rate in rows:
        p99s = "-" if p99 is None else f"{p99:10.2f} us"
        print(
            f"{name:<44s} {med:10.3f} us {p99s:>12s} {med / c_us:10.0f} {med / py_us:13.2f} "
            f"{med * rate / 1e3:9.3f}"
        )
    print()
    print("\n".join(mpc_lines))


if __name__ == "__main__":
    main()
