"""A run of the planar arm's model-free law (``stt-sym run``; ``--force`` where the design is not
certified): the design of :func:`stt_sym.synthesis.planar_arm.design_arm` on an arm whose masses
are the model's scaled."""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from stt_sym.control.robot import RobotController
from stt_sym.sim.metrics import evaluate
from stt_sym.sim.robot import _continuous
from stt_sym.task.disturbances import disturbance_for
from stt_sym.task.robots import metric_spec

__all__ = ["simulate_arm"]


def simulate_arm(
    design, *, scale: float = 1.0, kind: str | None = None, dt: float = 0.002, states: bool = False
) -> dict:
    """Run the design's law (certified or not, as the design says) on the arm whose masses are the
    model's × ``scale``, in continuous time (CVODES), sampled every ``dt``, with the task's
    disturbance settings (``kind``: another kind at the same bound): the run's verdict at the
    samples (T reached by t_c and stayed in, no obstacle entered) and the peaks; with ``states``
    also the sampled states (``states``, an (N, 4) array, not JSON)."""
    spec = design.spec
    robot = design.robot if scale == 1.0 else design.robot.with_plant(scale)
    k = robot.m
    ctrl = RobotController(design.controller, robot)
    settings = spec.disturbance if kind is None else dataclasses.replace(spec.disturbance, kind=kind)
    dist = disturbance_for(settings, robot.n, spec=None)
    t_end = spec.t_end
    n = max(1, round(t_end / dt))
    ts = np.linspace(0.0, n * dt, n + 1)
    ctrl.reset()
    t0 = time.perf_counter()
    xs, zs, notes = _continuous(robot, ctrl, dist, ts, spec.state0, None)
    F = ctrl.function.map(ts.size)
    good = np.all(np.isfinite(xs), axis=1)
    u, e, _ = F(ts[None, :], np.nan_to_num(xs).T, np.nan_to_num(zs).T)
    u, e = np.asarray(u.full()).T, np.asarray(e.full()).T
    v = np.asarray(design.controller.function.map(ts.size)(ts[None, :], np.nan_to_num(xs[:, :k]).T,
                                                            np.nan_to_num(zs).T)[0].full()).T  # fmt: skip
    s = v - xs[:, k:]
    metric = metric_spec(spec, robot) if robot.body_radius > 0 else spec  # the body against U
    m = evaluate(metric, ts, xs[:, :k], u, e, np.zeros(ts.size))
    late = ts > 0.05
    out = {
        "mass_scale": float(scale),
        "disturbance": f"{settings.kind}, |w| <= {settings.bound:g} "
        + (design.check.units[1] if design.check is not None else ""),
        "met_at_samples": bool(m.satisfied and good.all()),
        "reached": bool(m.reached),
        "reach_time": m.reach_time,
        "collided_at_samples": bool(m.collided),
        "min_clearance_at_samples": float(m.min_clearance),
        "between_samples": (
            "the continuous-time certificate keeps the joint tube (the run is judged at the samples)"
            if design.certified
            else "not proven (continuous run, sampled every dt)"
        ),
        "max_abs_tau": np.abs(u).max(axis=0).tolist(),
        "tau_clipped": bool(np.any(np.abs(u) >= np.asarray(robot.u_max) * (1 - 1e-12))),
        "max_abs_qd": np.abs(xs[:, k:]).max(axis=0).tolist(),
        "max_abs_s_after_0_05s": np.abs(s[late]).max(axis=0).tolist(),
        "max_abs_e": np.abs(e).max(axis=0).tolist(),
        "final_q": xs[-1, :k].tolist(),
        "k_v": float(robot.k_v),
        "dt": dt,
        "notes": list(notes),
        "time_s": time.perf_counter() - t0,
    }
    if states:
        out["states"] = xs
    return out
