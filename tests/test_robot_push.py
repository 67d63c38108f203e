"""The state-feedback classes push and worst on robots (the unicycle, the double integrator).

push: one rule on the position for every method, lifted to the robot's state (the unicycle's x, y
rows and a heading turn toward the push, the double integrator's accelerations); worst: each
method's own hardest push on the robot's state, a corner of the box that lowers the margin of
that method's own guarantee (docs/design.md §3, §12, §13).
"""

from __future__ import annotations

import dataclasses
import math

import casadi as ca
import numpy as np
import pytest

from comparisons.second_order import (
    DoubleIntegratorCBFQP,
    DoubleIntegratorCBFSettings,
    DoubleIntegratorMPC,
    DoubleIntegratorMPCSettings,
)
from comparisons.shooting import h_cover
from comparisons.unicycle import UnicycleCBFQP, UnicycleCBFSettings, UnicycleMPC, UnicycleMPCSettings
from stt_sym import builtin_spec_path
from stt_sym.cli import main
from stt_sym.control.robot import RobotController
from stt_sym.errors import SpecError
from stt_sym.study import methods as registry
from stt_sym.study.execution import run_one
from stt_sym.study.tasks import check_robot_study, make_tasks, seeded_spec, task_spec
from stt_sym.synthesis.second_order import second_order_spec
from stt_sym.task.disturbances import RobotPush, robot_disturbance_of
from stt_sym.task.spec import load_spec
from stt_sym.task.task import as_task

ARENA = builtin_spec_path("unicycle_arena")
DI = builtin_spec_path("double_integrator_reach_avoid")
PERIOD = 0.1


@pytest.fixture(scope="module")
def arena():
    return load_spec(ARENA)


@pytest.fixture(scope="module")
def di():
    return load_spec(DI)


def _corner(w, bound):
    """Every entry of every row in {−w̄, 0, w̄}, and ‖row‖∞ = w̄."""
    w = np.atleast_2d(np.asarray(w, dtype=float))
    on = np.isclose(np.abs(w), bound, rtol=0, atol=1e-12) | (w == 0)
    return bool(np.all(on) and np.allclose(np.abs(w).max(axis=1), bound))


def _num(f, *args) -> np.ndarray:
    return np.asarray(f(*args).full(), dtype=float).ravel()


# --- push: the position's rule, lifted ----------------------------------------------------------------


def test_push_on_a_unicycle_points_the_position_and_the_heading_toward_the_nearest_obstacle(arena):
    spec = seeded_spec(arena, 0, 0.1, "push")
    task = as_task(spec)
    dist = robot_disturbance_of(task)
    assert isinstance(dist, RobotPush) and dist.n == 3 and dist.state_dependent
    centre = np.array([0.75, 0.75])  # the nearest disk to these states (radius 0.25, body 0.05)
    for pos, theta in [((0.45, 0.40), 0.0), ((0.40, 0.45), 3.0), ((1.05, 0.90), -2.0)]:
        x = np.array([*pos, theta])
        w = dist(0.0, x[None])[0]
        v = centre - x[:2]
        assert np.allclose(w[:2], 0.1 * v / np.abs(v).max())  # toward it, ‖w_pos‖∞ = w̄
        cross = math.cos(theta) * v[1] - math.sin(theta) * v[0]
        assert w[2] == pytest.approx(0.1 * np.sign(cross))  # the turn toward it
        # the look-ahead point moves toward the obstacle too: ṗ's w-part has v·ṗ > 0
        ell = task.robot.offset
        p_dot = w[:2] + ell * w[2] * np.array([-math.sin(theta), math.cos(theta)])
        assert p_dot @ v > 0
    far = np.array([2.4, 2.4, 0.3])  # > near from every body-grown disk: away from T's centre
    w = dist(0.0, far[None])[0]
    assert np.allclose(w[:2], -0.1 * np.ones(2))


def test_push_on_the_double_integrator_is_on_the_accelerations(di):
    spec = second_order_spec(seeded_spec(di, 0, 0.05, "push"), PERIOD, None)
    dist = robot_disturbance_of(as_task(spec))
    assert dist.n == 4
    x = np.array([[2.7, 4.5, 0.3, -0.2], [3.5, 3.8, 0.0, 0.0], [1.0, 2.0, 0.0, 0.0]])
    w = dist(np.zeros(3), x)
    assert np.all(w[:, :2] == 0)  # the positions take no w
    assert np.allclose(w[0, 2:], [0.05, 0.0]) and np.allclose(w[1, 2:], [0.0, 0.05])  # toward the box
    assert np.allclose(w[2, 2:], 0.05 * np.array([-6.5, -6.5]) / 6.5)  # far: away from T's centre
    assert _corner(w[:2], 0.05)


# --- worst: each method's own ---------------------------------------------------------------------------


def _stt_run(spec, kind):
    (task,) = make_tasks(spec, ["stt-optimal"], 1, period=PERIOD, bound=spec_bound(spec), disturbance=kind)
    method, out = run_one(dataclasses.replace(task, keep=True))
    return task, method, out


def spec_bound(spec):
    return 0.1 if spec.system.model == "unicycle" else 0.05


@pytest.mark.parametrize("which", ["unicycle", "double_integrator"])
def test_the_stts_worst_push_drives_its_outputs_error_outward_at_every_sample(arena, di, which):
    """On every sample the STT's worst w is a corner of the box and its part in ẏ, ∂y/∂x B_w w,
    has the sign of e in every output dimension where e ≠ 0 (the look-ahead point's, and the
    double integrator's y = q + β q′ through its accelerations)."""
    spec = arena if which == "unicycle" else di
    task, method, out = _stt_run(spec, "worst")
    tr, w_bar = out.result.trajectory, spec_bound(spec)
    assert out.row.status == "ok" and np.all(np.isfinite(tr.w))
    assert _corner(tr.w, w_bar)
    design = getattr(method, "second_order", None)
    robot = as_task(task.spec).robot if design is None else design.robot
    xs = ca.SX.sym("x", robot.n)
    ws = ca.SX.sym("w", robot.n)
    b_w = ca.mtimes(robot.disturbance_map(xs), ws)
    y_dot = ca.Function("yw", [xs, ws], [ca.mtimes(ca.jacobian(robot.output(xs), xs), b_w)])
    rates = np.array([_num(y_dot, x, w) for x, w in zip(tr.x, tr.w)])
    moving = np.abs(tr.e) > 1e-6
    assert moving.sum() > 50
    assert np.all(np.sign(rates[moving]) == np.sign(tr.e[moving]))
    if which == "double_integrator":
        assert np.all(tr.w[:, :2] == 0)  # on the accelerations only


def test_the_unicycle_baselines_worst_pushes_lower_their_own_margins(arena):
    spec = seeded_spec(arena, 0, 0.1, "worst")
    mpc = UnicycleMPC(spec, UnicycleMPCSettings(control_period=PERIOD, observer=True, jit=False), w_max=0.1)
    cbf = UnicycleCBFQP(spec, UnicycleCBFSettings(period=PERIOD), w_max=0.1)
    disk = np.array([1.75, 1.75])
    eps = 1e-5
    # MPC: just outside its first node's row of the centre disk (margin below ν): down that row
    cover = next(c for c in mpc.covers if np.allclose(c.center, disk))
    r1 = float(mpc.radius(mpc.tau[1]))
    a = float(cover.axes[0]) + r1
    x = np.array([*(disk + 1.002 * a * np.array([-0.6, -0.8])), 0.4])

    def h_mpc(xx):
        return float(h_cover(cover, xx[:2], list(cover.center), r1))

    w = 0.1 * np.sign(_num(mpc.worst_push, 1.0, x))
    assert _corner(w, 0.1) and w[2] == 0  # no row depends on the heading
    assert h_mpc(x) * a < mpc.worst_near  # its margin μ = h/‖∇h‖₁ ≤ h a is within reach
    assert (h_mpc(x + eps * w) - h_mpc(x)) / eps < 0
    # far from every row: up its cost ‖p − c_T‖² (away from T's centre)
    x_far = np.array([1.2, 1.0, 0.0])
    w = 0.1 * np.sign(_num(mpc.worst_push, 1.0, x_far))
    e = x_far[:2] - spec.target.center
    assert _corner(w, 0.1) and ((x_far[:2] + eps * w[:2] - spec.target.center) ** 2).sum() > e @ e
    # CBF-QP: the look-ahead point just outside its barrier of the centre disk: down it
    bar = next(c for c in cbf.covers if np.allclose(c.center, disk))
    theta = 0.9
    p = disk + 1.01 * float(bar.axes[0]) * np.array([-0.6, -0.8])
    x = np.array([*(p - cbf.ell * np.array([math.cos(theta), math.sin(theta)])), theta])

    def h_cbf(xx):
        pp = xx[:2] + cbf.ell * np.array([math.cos(xx[2]), math.sin(xx[2])])
        return float(bar(pp, 1.0))

    w = 0.1 * np.sign(_num(cbf.worst_push, 1.0, x))
    assert _corner(w, 0.1) and w[2] != 0  # the heading's turn carries the point toward the disk
    assert (h_cbf(x + eps * w) - h_cbf(x)) / eps < 0
    # without the heading's row the decrease is smaller: the turn is part of the hardest push
    w_xy = w * np.array([1, 1, 0])
    assert h_cbf(x + eps * w) < h_cbf(x + eps * w_xy)


def test_the_double_integrator_baselines_worst_pushes_lower_their_own_margins(di):
    spec = second_order_spec(seeded_spec(di, 0, 0.05, "worst"), PERIOD, None)
    settings = DoubleIntegratorMPCSettings(control_period=PERIOD, observer=True, jit=False)
    mpc = DoubleIntegratorMPC(spec, settings, w_max=0.05)
    cbf = DoubleIntegratorCBFQP(spec, DoubleIntegratorCBFSettings(period=PERIOD), w_max=0.05)
    eps = 1e-4
    # MPC: left of the box's cover (grown at its first node), moving toward it: down its row,
    # through the accelerations (ḧ gains ∇h · w)
    (cover,) = mpc.covers
    r1 = float(mpc.radius(mpc.tau[1]))
    edge = float(cover.center[0] - cover.axes[0] - r1)
    x = np.array([edge - 0.005, 5.0, 0.4, 0.0])
    w = 0.05 * np.sign(_num(mpc.worst_push, 1.0, x))
    assert _corner(w, 0.05) and np.all(w[:2] == 0)

    def h_mpc(q):
        return float(h_cover(cover, q, list(cover.center), r1))

    assert (h_mpc(x[:2] + eps * w[2:]) - h_mpc(x[:2])) / eps < 0
    # CBF-QP: next to its barrier with the robot moving in (its row binds): down it
    (bar,) = cbf.covers
    x = np.array([float(bar.center[0] - bar.axes[0]) - 0.01, 5.0, 0.5, 0.0])
    w = 0.05 * np.sign(_num(cbf.worst_push, 1.0, x))
    assert _corner(w, 0.05) and np.all(w[:2] == 0)

    def h_cbf(q):
        return float(bar(q, 1.0))

    assert (h_cbf(x[:2] + eps * w[2:]) - h_cbf(x[:2])) / eps < 0
    # far from the box at rest: up its CLF, along the sliding variable σ
    x = np.array([1.0, 2.0, 0.0, 0.0])
    w = 0.05 * np.sign(_num(cbf.worst_push, 3.0, x))
    pr, vr, _ = (v[0] for v in cbf.route.at(3.0))
    sigma = (x[2:] - vr) + cbf.kappa * (x[:2] - pr)
    assert _corner(w, 0.05) and np.all(np.sign(w[2:]) == np.sign(sigma))


# --- runs and refusals ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "which, token",
    [("unicycle", "stt-optimal"), ("double_integrator", "cbf-qp")],
)
def test_a_robot_run_under_push_meets_the_task_with_the_push_it_records(arena, di, which, token):
    """Seed 0 under push meets the task (as measured in docs/design.md), every sample finite, the
    body's clearance proven between samples, and the recorded w is the push at each sample."""
    spec = arena if which == "unicycle" else di
    (task,) = make_tasks(spec, [token], 1, period=PERIOD, bound=spec_bound(spec), disturbance="push")
    _, out = run_one(dataclasses.replace(task, keep=True))
    r, tr = out.row, out.result.trajectory
    assert r.status == "ok" and r.satisfied and not r.collided
    assert out.result.metrics.between_samples == "proven"
    assert all(np.all(np.isfinite(a)) for a in (tr.x, tr.u, tr.w))
    run_spec = task_spec(task) if which == "unicycle" else second_order_spec(task_spec(task), PERIOD, None)
    dist = robot_disturbance_of(as_task(run_spec))
    assert np.allclose(tr.w, dist(tr.t, tr.x))
    w_pos = tr.w[:, :2] if which == "unicycle" else tr.w[:, 2:]  # where the push acts
    assert np.allclose(np.abs(w_pos).max(axis=1), spec_bound(spec))  # at the full bound
    if which == "double_integrator":
        assert np.all(tr.w[:, :2] == 0)


def test_a_robot_method_without_a_worst_push_is_refused_in_one_line(arena, tmp_path, capsys):
    info = registry.method_info("cbf-qp")
    registry.register_method("no-push-robot", info.factory, description="test", robot=("unicycle",))
    try:
        with pytest.raises(SpecError, match="states no worst-case push"):
            make_tasks(arena, ["no-push-robot"], 1, period=PERIOD, bound=0.1, disturbance="worst")
        make_tasks(arena, ["no-push-robot"], 1, period=PERIOD, bound=0.1, disturbance="push")  # the rule
        out = tmp_path / "study"
        argv = ["compare", "unicycle_arena", "--methods", "stt-optimal,no-push-robot", "--runs", "1"]
        argv += ["--disturbance", "worst", "--bound", "0.1", "--out", str(out), "--quiet"]
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert "method 'no-push-robot': states no worst-case push" in err and err.count("\n") == 1
        assert not out.exists()
    finally:
        registry._REGISTRY.pop("no-push-robot", None)


def test_the_planar_arm_still_takes_classes_of_time_only():
    spec = load_spec(builtin_spec_path("planar_arm"))
    with pytest.raises(SpecError, match="a planar_arm run takes a disturbance of time only"):
        check_robot_study(spec, disturbance="push")


def test_the_stt_worst_push_of_a_unicycle_lowers_every_outputs_margin_at_a_state(arena):
    """At one state off the tube's centre, both output errors grow under the STT's worst w (ℓ < 1:
    the heading's part, at most ℓ w̄, never outweighs the position's w̄)."""
    task, method, _ = _stt_run(arena, "push")

    robot = as_task(task.spec).robot
    ctrl = RobotController(method, robot)
    ctrl.reset()
    t = 2.0
    z = ctrl.advance(t)
    lo, up = (np.asarray(v.full()).ravel() for v in ctrl.tube.bounds(t, z))
    c, r = 0.5 * (lo + up), 0.5 * (up - lo)
    theta = 2.5
    y = c + 0.3 * r * np.array([1.0, -1.0])
    x = np.array([*(y - robot.offset * np.array([math.cos(theta), math.sin(theta)])), theta])
    w = 0.1 * np.sign(_num(ctrl.worst_push, t, x))
    assert _corner(w, 0.1)

    def e(xx):
        return np.asarray(ctrl.function(t, xx, z)[1].full()).ravel()

    eps = 1e-6
    grow = (np.abs(e(x + eps * w)) - np.abs(e(x))) / eps
    assert np.all(grow > 0) and robot.offset < 1
