"""The built-in 3-D double integrator among spheres (two moving): certified at 10 Hz, met, and the
body's distance to every sphere checked on the run's samples independently of the run's judgement."""

from __future__ import annotations

import numpy as np
import pytest

from stt_sym.control.robot import RobotController
from stt_sym.sim.robot import simulate_robot
from stt_sym.synthesis.second_order import design_second_order
from stt_sym.task.spec import builtin_spec_path, load_spec


@pytest.mark.slow  # the whole 3-D design and run
def test_the_3d_spheres_task_is_certified_at_10_hz_and_met():
    spec = load_spec(builtin_spec_path("double_integrator_3d_spheres"))
    assert spec.n == 3 and len(spec.state0) == 6
    spheres = spec.unsafe
    assert all(u.shape == "disk" and u.k == 3 for u in spheres) and sum(u.moving for u in spheres) == 2
    d = design_second_order(spec)
    assert d.certified and d.robot.period == 0.1 and d.synthesis.sampled.certified
    r = simulate_robot(d.task, RobotController(d.synthesis.controller, d.robot))
    assert r.satisfied and r.metrics.between_samples == "proven"
    tr = r.trajectory
    q, qd = tr.x[:, :3], tr.x[:, 3:]
    # Independent: the body (radius 0.1) clear of every sphere where it is at each sample.
    for u in spheres:
        centre = np.array(u.center) + np.outer(tr.t, np.array(u.velocity or (0.0, 0.0, 0.0)))
        assert np.min(np.linalg.norm(q - centre, axis=1) - u.radius - spec.system.body_radius) > 0.3
    # q' and u in their boxes, and inside the certified bounds.
    assert np.all(np.abs(qd).max(axis=0) <= np.array(d.check.v_bound))
    assert np.all(np.abs(tr.u).max(axis=0) <= np.array(d.check.u_bound))
    assert np.all(np.array(d.check.u_bound) < 0.5) and np.all(np.array(d.check.v_bound) < 1.0)
    assert np.all((q[-1] > 3.2) & (q[-1] < 3.8))
