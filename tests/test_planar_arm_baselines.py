"""The planar arm's baselines (comparisons.planar_arm) in the robot loop: the MPC meets the task on the
nominal plant, the HOCBF-QP keeps out of the forbidden box, the torque box holds, the STT's held
design is a one-line "no design" row, the mass scale of a study, and the proven between-sample
joint-rate bound against a fine simulation of the plant."""

from __future__ import annotations

import subprocess
import sys

import casadi as ca
import numpy as np
import pytest

from stt_sym.errors import SpecError
from stt_sym.sim.robot import arm_tick_rates
from stt_sym.study.execution import run_one, run_task
from stt_sym.study.tasks import RunTask, make_tasks, mass_scale
from stt_sym.task.spec import builtin_spec_path, load_spec
from stt_sym.task.task import as_task

ARM = builtin_spec_path("planar_arm")


@pytest.fixture(scope="module")
def spec():
    return load_spec(ARM)


def _run(spec, method, *, bound=0.0, kind="random", scale=1.0, seed=0):
    task = RunTask(spec, method, seed, bound=bound, period=0.1, disturbance=kind, gain_scale=(scale, scale))
    return run_one(task)


def test_mpc_meets_the_arm_task_on_the_nominal_plant_without_disturbance(spec):
    _, out = _run(spec, "mpc")
    r = out.row
    assert r.satisfied and not r.collided and r.between_samples == "proven"
    assert r.reach_time <= spec.t_c and r.min_clearance > 0
    assert r.input_violations == 0 and r.velocity_violations == 0
    assert r.solver_failures == 0


@pytest.mark.parametrize("bound", [0.0, 1.0])
def test_cbf_qp_keeps_out_of_the_forbidden_box_and_inside_the_torque_box(spec, bound):
    _, out = _run(spec, "cbf-qp", bound=bound, seed=1)
    r = out.row
    assert not r.collided and r.min_clearance > 0 and r.between_samples == "proven"
    assert r.input_violations == 0 and r.peak_u <= 40 * np.sqrt(2) + 1e-9
    if bound == 0.0:
        assert r.satisfied


def test_the_torque_box_is_never_exceeded_by_any_baseline_command(spec):
    """The commands themselves (before the actuator's clip) stay in |τ_i| <= 40 under w̄ = 1."""
    for method in ("mpc", "cbf-qp"):
        _, out = _run(spec, method, bound=1.0, kind="bias", seed=2)
        assert out.row.input_violations == 0, method


def test_the_stt_at_a_period_is_a_one_line_no_design_row_and_the_others_run(spec):
    rows = [run_task(RunTask(spec, m, 0, bound=0.0, period=0.1)).row for m in ("stt-optimal", "cbf-qp")]
    stt, cbf = rows
    assert stt.status == "error" and stt.error.startswith("no design: planar_arm at h = 0.1 s")
    assert "held model-free rate loop" in stt.error and "\n" not in stt.error
    assert cbf.status == "ok" and cbf.satisfied


def test_a_method_without_an_arm_design_is_refused_in_one_line(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "stt_sym.cli", "compare", str(ARM), "--methods", "cbf-qp-cvxpy", "--runs", "1",
         "--period", "0.1", "--out", str(tmp_path / "o")],
        capture_output=True, text=True,
    )  # fmt: skip
    assert r.returncode == 2 and r.stderr.count("\n") == 1
    assert "no design for a robot task (system.model='planar_arm')" in r.stderr and "mpc" in r.stderr
    assert not (tmp_path / "o").exists()


def test_the_mass_scale_is_drawn_inside_the_declared_range(spec):
    tasks = make_tasks(spec, ["mpc"], 3, period=0.1, gain_scale="0.5,2")
    scales = [mass_scale(t) for t in tasks]
    assert all(0.5 <= s <= 2 for s in scales) and len(set(scales)) == 3
    fixed = make_tasks(spec, ["mpc"], 2, period=0.1, gain_scale="2,2")
    assert [mass_scale(t) for t in fixed] == [2.0, 2.0]
    with pytest.raises(SpecError, match="declared mass range"):
        make_tasks(spec, ["mpc"], 1, period=0.1, gain_scale="3,3")
    with pytest.raises(SpecError, match="gain-error"):
        make_tasks(spec, ["mpc"], 1, period=0.1, gain_error=0.1)


def test_the_plant_of_a_scaled_run_has_the_scaled_masses(spec):
    """The held loop runs on the heavier arm: the CBF-QP's (nominal) gravity torque no longer holds it
    still, so its first tick moves differently from the nominal plant's."""
    _, light = _run(spec, "cbf-qp", scale=1.0, seed=3)
    _, heavy = _run(spec, "cbf-qp", scale=2.0, seed=3)
    assert heavy.row.gain_factors == (2.0,)
    assert light.row.gain_factors == (1.0,)
    assert light.row.effort_l2 != heavy.row.effort_l2


@pytest.mark.parametrize(("scale", "w_bar"), [(1.0, 1.0), (2.0, 1.0), (0.5, 0.3)])
def test_the_between_sample_rate_bound_holds_on_a_fine_simulation(spec, scale, w_bar):
    """arm_tick_rates bounds |q′_i| on every tick: checked against 200 RK4 steps per tick of the
    plant under a torque disturbance at the bound (constant on each tick, of both signs), torques
    about the plant's holding torque."""
    arm = as_task(spec).robot.with_plant(scale)
    rng = np.random.default_rng(4)
    h, n = 0.1, 12
    x = np.array([1.4, 0.9, 0.2, -0.3])
    xs, us, peaks = [x], [], []
    X, U, W = ca.SX.sym("x", 4), ca.SX.sym("u", 2), ca.SX.sym("w", 2)
    f = ca.Function("f", [X, U, W], [arm.xdot(X, U, ca.vertcat(0, 0, W))])
    grav = ca.Function("G", [X], [arm.dynamics(X[:2], X[2:])[2]])
    for _ in range(n):  # about the plant's holding torque, as a controller commands it
        tau = np.asarray(grav(x)).ravel() + rng.uniform(-1.5, 1.5, 2) * scale
        w = w_bar * np.sign(rng.uniform(-1, 1, 2))
        peak, y, dt = np.abs(x[2:]), x.copy(), h / 200
        for _ in range(200):
            k1 = np.asarray(f(y, tau, w)).ravel()
            k2 = np.asarray(f(y + dt / 2 * k1, tau, w)).ravel()
            k3 = np.asarray(f(y + dt / 2 * k2, tau, w)).ravel()
            k4 = np.asarray(f(y + dt * k3, tau, w)).ravel()
            y = y + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            peak = np.maximum(peak, np.abs(y[2:]))
        x = y
        xs.append(x)
        us.append(tau)
        peaks.append(peak)
    us.append(us[-1])
    ts = np.arange(n + 1) * h
    bound = arm_tick_rates(arm, ts, np.array(xs), np.array(us), w_bar)
    assert np.all(np.array(peaks) <= bound)
    assert np.all(np.isfinite(bound))
    assert np.all(bound <= np.array(peaks) + 0.7)  # and useful: within one tick of the worst w


def test_compare_on_the_arm_reports_the_stt_refusal_in_one_line_and_runs_the_rest(tmp_path):
    import json

    out = tmp_path / "study"
    r = subprocess.run(
        [sys.executable, "-m", "stt_sym.cli", "compare", str(ARM), "--methods", "stt-optimal,cbf-qp",
         "--runs", "1", "--period", "0.1", "--quiet", "--out", str(out)],
        capture_output=True, text=True,
    )  # fmt: skip
    assert r.returncode == 1 and r.stderr.count("\n") == 1
    assert r.stderr.startswith("stt-sym: stt-optimal: no design for 1 of its runs")
    assert "held model-free rate loop" in r.stderr and "ended in error" not in r.stderr
    rows = {row["method"]: row for row in json.loads((out / "results.json").read_text())}
    assert rows["stt-optimal"]["status"] == "error" and rows["cbf-qp"]["status"] == "ok"
    assert rows["cbf-qp"]["satisfied"]


def test_the_cbf_qp_observer_finds_a_constant_torque_bias(spec):
    """Held at 10 Hz on the model's own plant with a constant bias b on the torques, the
    observer's estimate d̂ settles near b once the arm is at rest (the residual's Euler error is
    gone there), and the run with the observer holds the arm closer to its route than without."""
    from comparisons.planar_arm import ArmCBFQP, ArmCBFSettings
    from stt_sym.task.planar_arm import planar_arm_for

    arm = planar_arm_for(spec)
    x, tau = ca.SX.sym("x", 4), ca.SX.sym("tau", 2)
    f = ca.Function("f", [x, tau], [arm.xdot(x, tau)])
    bias = np.array([0.8, -0.6])

    def step(xk, tk, h=0.1, n=50):
        for _ in range(n):
            dt = h / n
            k1 = np.asarray(f(xk, tk + bias)).ravel()
            k2 = np.asarray(f(xk + dt / 2 * k1, tk + bias)).ravel()
            k3 = np.asarray(f(xk + dt / 2 * k2, tk + bias)).ravel()
            k4 = np.asarray(f(xk + dt * k3, tk + bias)).ravel()
            xk = xk + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return xk

    err = {}
    for observer in (True, False):
        cbf = ArmCBFQP(spec, ArmCBFSettings(observer=observer, period=0.1), w_max=1.0)
        xk = np.asarray(spec.state0, dtype=float)
        dev = []
        for k in range(40):
            t = 0.1 * k
            tk = cbf(t, xk)
            dev.append(float(np.linalg.norm(xk[:2] - cbf.route.at(t)[0][0])))
            xk = step(xk, tk)
        err[observer] = max(dev[10:])
        if observer:
            assert np.all(np.abs(cbf.dhat - bias) <= 0.1 * np.abs(bias)), cbf.dhat
        else:
            assert np.all(cbf.dhat == 0)
    assert err[True] < err[False]
