"""The baselines on the unicycle (comparisons.unicycle) and `compare` on a robot task."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from comparisons.unicycle import UnicycleCBFQP, UnicycleCBFSettings, UnicycleMPC, UnicycleMPCSettings
from stt_sym import builtin_spec_path
from stt_sym.cli import main
from stt_sym.sim.robot import simulate_robot
from stt_sym.study.execution import run_one
from stt_sym.study.tasks import make_tasks, seeded_spec
from stt_sym.study.timing import mark_native
from stt_sym.task.spec import load_spec
from stt_sym.task.task import as_task

ARENA = builtin_spec_path("unicycle_arena")
PERIOD = 0.1


@pytest.fixture(scope="module")
def arena():
    return load_spec(ARENA)


def _run(spec, ctrl):
    return simulate_robot(as_task(spec), ctrl, dt=PERIOD)


def test_mpc_keeps_the_body_clear_and_reaches_the_target(arena):
    mpc = UnicycleMPC(arena, UnicycleMPCSettings(control_period=PERIOD), w_max=0.0)
    res = _run(arena, mpc)
    m = res.metrics
    assert m.satisfied and not m.collided
    assert m.between_samples == "proven" and m.min_clearance > 0
    assert m.reach_time is not None and m.reach_time <= arena.t_c
    assert mpc.failures == 0 and max(mpc.max_slack) <= 1e-6
    # the applied inputs stay in the robot's box
    u = res.trajectory.u
    robot = as_task(arena).robot
    assert np.all(u >= np.array(robot.u_lo) - 1e-9) and np.all(u <= np.array(robot.u_hi) + 1e-9)
    again = _run(arena, mpc)  # deterministic: reset() forgets the plan
    assert np.array_equal(again.trajectory.x, res.trajectory.x)


def test_offset_free_mpc_estimates_a_bias_on_every_state(arena):
    spec = seeded_spec(arena, 0, 0.1, "bias")
    mpc = UnicycleMPC(spec, UnicycleMPCSettings(control_period=PERIOD, observer=True), w_max=0.1)
    res = _run(spec, mpc)
    assert res.metrics.satisfied
    w = res.trajectory.w[-1]
    assert np.allclose(mpc.dhat, w, atol=0.02)  # a constant push: the estimate converges to it
    assert spec.state0[:2] == spec.x0 and spec.state0[2] == arena.state0[2]


@pytest.mark.parametrize("kind, seed", [("none", None), ("random", 0), ("bias", 1)])
def test_cbf_qp_never_violates_its_barriers_on_the_samples(arena, kind, seed):
    spec = arena if seed is None else seeded_spec(arena, seed, 0.1, kind)
    w = 0.0 if seed is None else 0.1
    cbf = UnicycleCBFQP(spec, UnicycleCBFSettings(period=PERIOD), w_max=w)
    res = _run(spec, cbf)
    assert cbf.min_h >= 0 and cbf.stops == 0
    m = res.metrics
    assert m.satisfied and not m.collided and m.between_samples == "proven"
    # the barrier is of the look-ahead point against the covers grown by r_b + ℓ + margins: the
    # body's clearance is at least the hold margin and the margin at every sample
    assert m.min_clearance_samples >= cbf.settings.margin + cbf.hold - 1e-6


def test_the_look_ahead_barrier_has_relative_degree_one(arena):
    cbf = UnicycleCBFQP(arena, UnicycleCBFSettings(period=PERIOD), w_max=0.0)
    for theta in np.linspace(-np.pi, np.pi, 7):
        _, a_h, *_ = (
            np.asarray(v.full())
            for v in cbf._terms(0.0, np.array([1.2, 0.4, theta]), cbf.goals[-1], cbf.radii[-1])
        )
        assert np.all(np.linalg.norm(a_h, axis=1) > 1e-6)  # (v, ω) acts on every barrier at any heading


def test_a_study_on_the_robot_gives_a_row_for_each_method(arena):
    tasks = make_tasks(
        arena, ["stt-optimal", "mpc", "cbf-qp"], 1, period=PERIOD, bound=0.1, disturbance="random"
    )
    tasks = mark_native(tasks)
    rows = [run_one(t)[1].row for t in tasks]
    assert [r.method for r in rows] == ["stt-optimal", "mpc", "cbf-qp"]
    for r in rows:
        assert r.status == "ok" and r.satisfied and not r.collided, r.method
        assert r.x0 == tasks[0].spec.x0 or len(r.x0) == 2
    mpc, cbf = rows[1], rows[2]
    assert mpc.guarantee_kept and cbf.guarantee_kept
    assert mpc.compute_native_us is not None and cbf.compute_native_us is not None
    stt = rows[0]  # the robot's exported tick, timed by the run that made it
    assert stt.compute_native_us > 0 and "stt_tick (h = 0.1 s) of the robot" in stt.compute_native_what


def test_compare_on_the_arena_writes_a_row_per_method(tmp_path, capsys):
    out = tmp_path / "study"
    argv = ["compare", "unicycle_arena", "--methods", "mpc,cbf-qp", "--runs", "1", "--period", "0.1"]
    argv += ["--bound", "0.1", "--disturbance", "bias", "--workers", "1", "--out", str(out), "--quiet"]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "MPC (unicycle), offset-free" in text and "CBF-QP (unicycle, look-ahead)" in text
    rows = json.loads((out / "results.json").read_text())
    assert sorted(r["method"] for r in rows) == ["cbf-qp", "mpc"]
    assert all(r["satisfied"] for r in rows)


@pytest.mark.parametrize(
    "extra, needle",
    [
        (["--methods", "stt-optimal,reference"], "method 'reference': no design for a robot task"),
        (["--methods", "cbf-qp-nominal"], "method 'cbf-qp-nominal': no design for a robot task"),
        (["--methods", "mpc", "--u-max", "1"], "--u-max: a unicycle's box is its task's own"),
        (["--methods", "mpc", "--gain-scale", "0.8,1.25"], "--gain-scale/--gain-error/--drift"),
        (["--methods", "reference", "--matrix"], "method 'reference': no design for a robot task"),
    ],
)
def test_compare_refuses_what_a_robot_study_does_not_take_in_one_line(tmp_path, capsys, extra, needle):
    out = tmp_path / "study"
    assert main(["compare", "unicycle_arena", "--runs", "1", "--out", str(out), "--quiet", *extra]) == 2
    err = capsys.readouterr().err
    assert needle in err and err.count("\n") == 1
    assert not out.exists()


def test_the_matrix_of_a_robot_task_takes_the_robot_grid():
    from stt_sym.study import matrix

    grid = matrix.parse_grid(["disturbance=random,bias"], robot=True)
    assert (
        grid["u_max"] == (float("inf"),) and grid["gain_scale"] == ((1.0, 1.0),) and grid["period"] == (0.1,)
    )
    tasks = matrix.matrix_tasks(load_spec(ARENA), ["mpc", "cbf-qp"], 2, grid=grid)
    assert len(tasks) == 2 * 2 * 2 and {t.disturbance for t in tasks} == {"random", "bias"}


def test_the_cbf_qp_follows_the_route_past_moving_disks():
    """On the dynamic arena the CBF-QP's CLF follows the corners of the look-ahead point's shortest
    route around the static disks (the STT's own route) before T's centre; without them (the
    textbook CLF toward T) it is pushed into the static disks by the moving ones. One seed each."""
    spec = load_spec(builtin_spec_path("unicycle_dynamic"))
    spec = dataclasses.replace(
        spec, disturbance=dataclasses.replace(spec.disturbance, kind="none", bound=0.1)
    )
    task = as_task(spec)
    routed = UnicycleCBFQP(spec, UnicycleCBFSettings(period=0.1))
    assert len(routed.goals) > 1 and np.allclose(routed.goals[-1], spec.target.center)
    assert all(a <= b for a, b in zip(routed.deadlines, routed.deadlines[1:]))
    straight = UnicycleCBFQP(spec, UnicycleCBFSettings(period=0.1, waypoints="none"))
    assert len(straight.goals) == 1
    met = {}
    for name, ctrl in (("route", routed), ("none", straight)):
        result = simulate_robot(task, ctrl, dt=0.1)
        met[name] = (result.satisfied, result.metrics.collided)
    assert met["route"] == (True, False)
    assert met["none"] != (True, False)


def test_the_mpc_checks_its_interior_states_at_the_rows_times():
    """The obstacle rows of an interval sit at τ_k + i h/S (i = 1 … S − 1): the states they check
    are the sub-steps' own, not shifted by one (the last interior column is not the interval's end)."""
    import casadi as ca

    from comparisons.unicycle import interval_states
    from stt_sym.task.systems import rk4_states

    S, h = 4, 0.2
    F = interval_states(S, S - 1)
    x0, u, d = np.array([0.1, 0.2, 0.3]), np.array([0.7, 1.5]), np.zeros(3)
    end, inner = (np.asarray(v) for v in F(x0, u, h, d))
    xs = ca.SX.sym("x", 3)
    for i in range(1, S):
        ref = rk4_states(lambda _t, xx: ca.vertcat(u[0] * ca.cos(xx[2]), u[0] * ca.sin(xx[2]), u[1]),
                         0.0, xs, i * h / S, i)[-1]  # fmt: skip
        expected = np.asarray(ca.Function("r", [xs], [ref])(x0)).ravel()
        assert np.allclose(inner[:, i - 1], expected, atol=1e-12)
    assert not np.allclose(inner[:, -1], end.ravel())
