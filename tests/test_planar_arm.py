"""The planar arm: its model, the sound bounds over a joint box and the mass range, the refusal of
the model-free certificate at 40 N m in one line, bad input, and the uncertified runs."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import casadi as ca
import numpy as np
import pytest

from stt_sym.sim.arm import simulate_arm
from stt_sym.synthesis.planar_arm import design_arm
from stt_sym.task.planar_arm import arm_bounds, cos_range, planar_arm_for
from stt_sym.task.spec import builtin_spec_path, load_spec

ARM = builtin_spec_path("planar_arm")


def run_cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "stt_sym.cli", *map(str, args)], capture_output=True, text=True
    )


@pytest.fixture(scope="module")
def design():
    return design_arm(load_spec(ARM))


def test_the_model_is_euler_lagrange_and_the_law_uses_none_of_it():
    spec = load_spec(ARM)
    arm = planar_arm_for(spec, k_v=100.0)
    x, tau = ca.DM([1.4, 0.9, 0.3, -0.2]), ca.DM([3.0, -1.0])
    q, qd = x[:2], x[2:]
    M, cq, G = (np.asarray(ca.DM(a)).astype(float) for a in arm.dynamics(q, qd))
    qdd = np.asarray(ca.DM(arm.xdot(x, tau))).ravel()[2:]
    assert np.allclose(M @ qdd + cq.ravel() + G.ravel(), [3.0, -1.0])
    assert np.allclose(M, M.T) and np.all(np.linalg.eigvalsh(M) > 0)
    assert G[1, 0] == pytest.approx(9.81 * math.cos(2.3))
    # The law: τ = K_v (v − q′), nothing else.
    u = np.asarray(ca.DM(arm.to_input(x, ca.DM([0.5, 0.5])))).ravel()
    assert np.allclose(u, 100.0 * (np.array([0.5, 0.5]) - [0.3, -0.2]))
    heavy = arm.with_plant(2.0)
    M2 = np.asarray(ca.DM(heavy.dynamics(q, qd)[0]))
    assert np.allclose(M2, 2 * M)


def test_the_bounds_hold_on_a_dense_grid_of_the_box_and_the_mass_range():
    lo, hi = (1.2, 0.3), (1.9, 1.05)
    b = arm_bounds(lo, hi, (1.0, 1.0), (1.0, 1.0), 9.81, (0.5, 2.0))
    arm = planar_arm_for(load_spec(ARM))
    eig, g = [], []
    for s in (0.5, 1.0, 2.0):
        for a in np.linspace(lo[0], hi[0], 15):
            for c in np.linspace(lo[1], hi[1], 40):
                M, _, G = arm.dynamics(ca.DM([a, c]), ca.DM([0, 0]), s)
                eig.append(np.linalg.eigvalsh(np.asarray(ca.DM(M))))
                g.append(np.abs(np.asarray(ca.DM(G)).ravel()))
    eig, g = np.array(eig), np.array(g)
    assert b.lam_min <= eig[:, 0].min() and eig[:, 1].max() <= b.lam_max
    assert b.lam_min >= 0.99 * eig[:, 0].min() and b.lam_max <= 1.01 * eig[:, 1].max()  # tight
    assert np.all(g.max(axis=0) <= np.array(b.gravity))
    assert cos_range(-0.1, 0.1)[1] == 1.0 and cos_range(3.0, 3.3)[0] == -1.0


def test_check_refuses_the_item_s_arm_task_in_one_line_with_the_torque_floor(design):
    assert not design.certified and design.bounds is not None
    assert design.torque_floor > 40 and "40 N m" in design.reason and "\n" not in design.reason
    r = run_cli("check", ARM)
    assert r.returncode == 1 and r.stderr.count("\n") == 1
    assert "torque bound is at least" in r.stderr and "> u_max = 40 N m" in r.stderr


def test_a_held_arm_loop_is_refused_and_the_run_needs_force(tmp_path):
    r = run_cli("check", ARM, "--period", "0.1")
    assert r.returncode == 1 and r.stderr.count("\n") == 1 and "held model-free torque loop" in r.stderr
    out = tmp_path / "o"
    r = run_cli("run", ARM, "--out", out)
    assert r.returncode == 1 and "--force" in r.stderr and r.stderr.count("\n") == 1 and not out.exists()


def test_bad_input_three_joints_is_one_line_exit_2_nothing_written(tmp_path):
    text = ARM.read_text()
    for old, new in (("lengths = [1.0, 1.0]", "lengths = [1.0, 1.0, 1.0]"),
                     ("masses = [1.0, 1.0]", "masses = [1.0, 1.0, 1.0]")):  # fmt: skip
        bad = tmp_path / "bad.toml"
        bad.write_text(text.replace(old, new))
        out = tmp_path / "out"
        for cmd in (("check", bad), ("run", bad, "--force", "--out", out)):
            r = run_cli(*cmd)
            assert r.returncode == 2 and r.stderr.count("\n") == 1 and "3 joints, expected 2" in r.stderr
            assert not out.exists()
    r = run_cli("run", ARM, "--force", "--mass-scale", "3", "--out", tmp_path / "m")
    assert r.returncode == 2 and "mass range" in r.stderr and not (tmp_path / "m").exists()


@pytest.mark.parametrize("scale", [0.5, 2.0])
@pytest.mark.parametrize("kind", ["bias", "random"])
def test_uncertified_runs_on_lighter_and_heavier_arms(design, scale, kind):
    """Uncertified (the run says so): the law meets the task at the samples on arms of 0.5x and 2x
    the model's masses, with torques below 40 N m, never clipped."""
    r = simulate_arm(design, scale=scale, kind=kind)
    assert r["met_at_samples"] and not r["collided_at_samples"] and not r["tau_clipped"]
    assert max(r["max_abs_tau"]) < 40 and max(r["max_abs_qd"]) < 1.5
    assert "not proven" in r["between_samples"]


def test_cli_forced_run_writes_its_result(tmp_path):
    out = tmp_path / "run"
    r = run_cli("run", ARM, "--force", "--mass-scale", "0.5", "--out", out)
    assert r.returncode == 0 and "UNCERTIFIED" in r.stdout and "not certified" in r.stderr
    data = json.loads((out / "result.json").read_text())
    assert data["certified"] is False and data["forced"] and data["mass_scale"] == 0.5
