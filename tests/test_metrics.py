"""Metrics on hand-made trajectories with known answers."""

from __future__ import annotations

import numpy as np

from stt_sym import Box, Spec
from stt_sym.sim.metrics import evaluate
from stt_sym.task.spec import SystemSettings

SPEC = Spec(
    t_c=10.0,
    initial=Box([0], [1], name="initial"),
    target=Box([9], [10], name="target"),
    unsafe=(Box([4], [5], name="U1"),),
    system=SystemSettings("integrator"),
)
T = np.linspace(0, 12, 13)


def run(xs, e=None):
    x = np.asarray(xs, float)[:, None]
    return evaluate(SPEC, T, x, np.ones_like(x), e, np.full(T.size, 1e-6))


def test_reach_then_leave_then_settle_before_t_c_is_satisfied():
    xs = [0.5, 1, 2, 3, 3.5, 6, 7, 9.5, 8.5, 9.2, 9.5, 9.5, 9.5]  # enters at 7 s, out at 8, back at 9
    m = run(xs)
    assert m.reached and m.reach_time == 7.0 and m.stay_time == 9.0 and m.stayed
    assert m.collided is False and m.satisfied
    assert m.effort_l2 == 10.0  # ‖u‖ = 1 on [0, t_c]
    assert m.min_clearance == 0.5


def test_settling_after_t_c_is_not_satisfied():
    xs = [0.5] * 5 + [6, 7, 8, 9.5, 9.5, 8.8, 9.5, 9.5]
    m = run(xs)
    assert m.reached and m.stay_time is None and not m.stayed and not m.satisfied


def test_entering_an_obstacle_is_a_collision_with_negative_clearance():
    xs = [0.5, 2, 4.5, 6, 8, 9.5, 9.5, 9.5, 9.5, 9.5, 9.5, 9.5, 9.5]
    m = run(xs)
    assert m.collided and m.min_clearance == -0.5 and not m.satisfied


def test_leaving_the_tube_is_reported_apart_from_the_task_and_non_finite_state_fails():
    xs = [0.5, 2, 3, 6, 8, 9.5, 9.5, 9.5, 9.5, 9.5, 9.5, 9.5, 9.5]
    e = np.zeros((T.size, 1))
    e[3] = 1.0
    m = run(xs, e)
    # One success rule, the task's: the run met it, and it left its tube (its own guarantee).
    assert m.inside_tube is False and m.max_abs_e == 1.0 and m.satisfied
    assert run(xs, np.zeros((T.size, 1))).inside_tube is True
    xs[4] = np.nan
    assert not run(xs).finite and not run(xs).satisfied
