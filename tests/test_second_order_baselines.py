"""The baselines on the double integrator (comparisons.second_order) and `compare` on its tasks:
the STT's held design, MPC and the HOCBF-QP through the one robot loop, the second-order effort
bound, and the velocity and input limit counts of every method."""

import dataclasses
import math

import numpy as np
import pytest

from comparisons.second_order import (
    DoubleIntegratorCBFQP,
    DoubleIntegratorCBFSettings,
    DoubleIntegratorMPC,
    DoubleIntegratorMPCSettings,
)
from stt_sym.errors import SpecError
from stt_sym.plan.bounds import effort_lower_bound
from stt_sym.sim.robot import second_order_limits, simulate_robot
from stt_sym.study.execution import run_method
from stt_sym.study.methods import check_robot_methods
from stt_sym.study.tasks import make_tasks, seeded_spec
from stt_sym.task.spec import builtin_spec_path, load_spec
from stt_sym.task.task import as_task

REACH = load_spec(builtin_spec_path("double_integrator_reach_avoid"))
NARROW = load_spec(builtin_spec_path("double_integrator_narrow_passage"))


def _judged(spec, controller):
    res = simulate_robot(as_task(spec), controller, dt=0.1)
    return res, res.metrics, res.limits


def test_the_route_avoids_the_covers_and_is_timed_rest_to_rest():
    spec = seeded_spec(NARROW, 0, 0.05)
    c = DoubleIntegratorCBFQP(spec, DoubleIntegratorCBFSettings(period=0.1))
    route = c.route
    assert np.allclose(route.points[0], spec.state0[:2]) and np.allclose(route.points[-1], spec.target.center)
    assert len(route.points) > 2  # through the corridor, not the straight line
    ts = np.linspace(0.0, route.t_arrive, 2001)
    p, v, _ = route.at(ts)
    for cover in c.covers:  # every point of the route clear of every cover
        assert np.all(cover(p, ts) > 0)
    assert np.allclose(v[0], 0) and np.allclose(route.at(route.t_arrive + 1.0)[1], 0)
    assert np.allclose(route.at(route.t_arrive + 1.0)[0], spec.target.center)
    speed = np.linalg.norm(v, axis=1)
    assert speed.max() <= 0.9 * 1.0 + 1e-12  # speed_fraction v_max
    assert route.t_arrive <= 0.8 * spec.t_c + 1e-9  # arrival t_c


def test_the_second_order_effort_bound():
    b = effort_lower_bound(REACH)
    assert b.valid and "12 L*²/t_c³" in b.reason
    assert math.isclose(b.effort, 12 * b.length**2 / REACH.t_c**3)
    assert (
        b.length > np.linalg.norm(np.array(REACH.target.center) - REACH.x0_array) - 1.0
    )  # L* over the plane
    moving = dataclasses.replace(REACH, state0=(*REACH.x0, 0.1, 0.0))
    assert not effort_lower_bound(moving).valid  # the rest-to-rest bound needs q'(0) = 0


def test_limit_counts_are_proven_between_samples():
    robot = as_task(REACH).robot
    ts = np.arange(4) * 0.1
    xs = np.zeros((4, 4))
    xs[:, 2] = [0.0, 0.5, 0.999, 0.9]  # 0.999 + h w̄/2 > v_max: the tick is not proven inside
    raw = np.zeros((4, 2))
    raw[1, 1] = 0.6  # one command above u_max
    lim = second_order_limits(robot, ts, xs, raw, 0.05, True)
    assert lim["velocity_violations"] == 2 and lim["input_violations"] == 1
    assert lim["peak_velocity_between"] == pytest.approx(0.999 + 0.0025)
    assert second_order_limits(robot, ts, xs, raw, 0.05, False) is None


@pytest.mark.parametrize("kind", ["random", "bias"])
def test_the_hocbf_qp_meets_the_narrow_passage_inside_both_boxes(kind):
    spec = seeded_spec(NARROW, 1, 0.05, kind)
    c = DoubleIntegratorCBFQP(spec, DoubleIntegratorCBFSettings(period=0.1))
    _, m, lim = _judged(spec, c)
    assert m.satisfied and not m.collided and m.between_samples == "proven"
    assert lim["velocity_violations"] == 0 and lim["input_violations"] == 0
    assert c.min_h > 0 and c.stops == 0


def test_offset_free_mpc_meets_the_task_and_estimates_the_bias():
    spec = seeded_spec(REACH, 0, 0.05, "bias")
    st = DoubleIntegratorMPCSettings(control_period=0.1, observer=True, jit=False, intervals=15, dt=0.4)
    c = DoubleIntegratorMPC(spec, st)
    res, m, lim = _judged(spec, c)
    assert m.satisfied and not m.collided
    assert lim["velocity_violations"] == 0 and lim["input_violations"] == 0
    assert c.failures == 0
    w = np.asarray(res.trajectory.w[0, 2:])  # the bias on the accelerations
    assert np.allclose(c.dhat, w, atol=5e-3)


def test_compare_takes_the_double_integrator_methods_and_refuses_in_one_line():
    check_robot_methods(REACH, ["stt-optimal", "stt-auto", "mpc", "mpc-nominal", "cbf-qp"])
    with pytest.raises(SpecError, match="no design for a robot task"):
        check_robot_methods(REACH, ["stt-closed-form"])
    with pytest.raises(SpecError, match=r"own \[controller\] period = 0.1 s.*expected --period 0.1"):
        make_tasks(REACH, ["cbf-qp"], 1, period=0.02, bound=0.05)
    assert len(make_tasks(REACH, ["stt-optimal", "cbf-qp"], 2, period=0.1, bound=0.05)) == 4


def test_the_stt_and_the_hocbf_qp_through_the_study_rows():
    spec = seeded_spec(REACH, 2, 0.05, "random")
    rows = {}
    for token in ("stt-optimal", "cbf-qp"):
        _, _, row = run_method(spec, token, period=0.1)
        rows[token] = row
        assert row.satisfied and not row.collided
        assert row.velocity_violations == 0 and row.input_violations == 0
        assert row.peak_velocity is not None and row.peak_velocity <= 1.0
        assert row.effort_ratio is not None and row.effort_ratio > 0.25  # ≥ the free-end bound's quarter
    stt = rows["stt-optimal"]
    assert stt.held_certificate == "certified" and stt.certificate_violated is False
    with pytest.raises(SpecError, match="own \\[controller\\] period"):
        run_method(spec, "stt-optimal", period=0.05)
