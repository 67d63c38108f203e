"""The planar arm: its model, the sound bounds over a joint box and the mass range, the
continuous-time certificate of the model-free law (proven on the built-in task, and kept by runs
on arms of 0.5x and 2x the model's masses under bias, random and bang-bang torques), its one-line
refusal on the loaded posture, bad input, and the forced uncertified runs."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys

import casadi as ca
import numpy as np
import pytest

from stt_sym.sim.arm import simulate_arm
from stt_sym.synthesis.planar_arm import design_arm
from stt_sym.task.planar_arm import arm_bounds, arm_rate_model, cos_range, planar_arm_for
from stt_sym.task.spec import builtin_spec_path, load_spec
from stt_sym.verify.rate_loop import check_rate_loop

ARM = builtin_spec_path("planar_arm")
LOADED = builtin_spec_path("planar_arm_loaded")


def run_cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "stt_sym.cli", *map(str, args)], capture_output=True, text=True
    )


@pytest.fixture(scope="module")
def design():
    return design_arm(load_spec(ARM))


@pytest.fixture(scope="module")
def loaded():
    return design_arm(load_spec(LOADED))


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


def test_the_built_in_arm_task_is_certified_inside_its_boxes(design):
    c = design.check
    assert design.certified and c.certified and not design.reason
    assert max(c.e_bar) < 0.99 and np.all(np.array(c.qd_bound) <= 1.5) and np.all(np.array(c.tau_bound) <= 40)
    # The closed loop of the bounds: S = (D̄ + Z)/K, Z = max(start, ultimate).
    assert np.allclose(c.s_bound, (np.array(c.d_bound) + c.z_bound) / c.k_v, rtol=1e-5)
    assert c.z_bound >= max(c.z_start, c.z_inf) * (1 - 1e-9)
    assert c.z_inf >= math.sqrt(c.cond) * math.sqrt(2.0) * 1.0  # the disturbance's share, w̄ = 1 N m
    # The law is the design's gain on the model-free τ = K_v (v − q′).
    x = ca.DM([1.41, 0.125, 0.1, -0.2])
    u = np.asarray(ca.DM(design.robot.to_input(x, ca.DM([0.3, 0.1])))).ravel()
    assert np.allclose(u, c.k_v * (np.array([0.3, 0.1]) - [0.1, -0.2]))
    r = run_cli("check", ARM)
    assert r.returncode == 0 and "PROVEN" in r.stdout and r.stderr == ""


def test_the_certificate_tightens_and_refuses_as_its_inputs_say(design):
    """A larger w̄ raises the ultimate bound by its √cond share; a smaller torque box refuses in
    one line naming the bound; no fixed point at a weak gain."""
    tube, box, x0 = design.tube, design.box, design.spec.state0
    c = design.check
    heavier = dataclasses.replace(design.robot, w_bar=2.0)
    c2 = check_rate_loop(tube, arm_rate_model(heavier, box), c.kappa, c.k_v, x0)
    assert c2.z_inf >= c.z_inf + math.sqrt(c.cond) * math.sqrt(2.0) * (1 - 1e-9)
    small = dataclasses.replace(design.robot, u_max=(20.0, 20.0))
    c3 = check_rate_loop(tube, arm_rate_model(small, box), c.kappa, c.k_v, x0)
    assert not c3.certified and "u_max = 20 N m cannot hold" in c3.reason and "\n" not in c3.reason
    weak = check_rate_loop(tube, arm_rate_model(design.robot, box), c.kappa, 1.0, x0)
    assert not weak.certified and weak.reason and "\n" not in weak.reason


@pytest.mark.parametrize("scale", [0.5, 1.0, 2.0])
@pytest.mark.parametrize("kind", ["bias", "random", "bang-bang"])
def test_certified_runs_keep_every_bound_on_lighter_and_heavier_arms(design, scale, kind):
    """Runs on plants of the declared mass range stay inside what the certificate states (dense
    samples every 2 ms): |e| ≤ ē, |q′| ≤ v̄, |τ| ≤ τ̄ (never clipped), |v − q′| ≤ S; and meet the task."""
    c = design.check
    for seed in (1, 2, 3):
        spec = dataclasses.replace(
            design.spec, disturbance=dataclasses.replace(design.spec.disturbance, seed=seed)
        )
        r = simulate_arm(dataclasses.replace(design, spec=spec), scale=scale, kind=kind)
        assert r["met_at_samples"] and not r["collided_at_samples"] and not r["tau_clipped"]
        assert np.all(np.array(r["max_abs_e"]) <= c.e_bar)
        assert np.all(np.array(r["max_abs_qd"]) <= c.qd_bound)
        assert np.all(np.array(r["max_abs_tau"]) <= c.tau_bound)
        assert np.all(np.array(r["max_abs_s_after_0_05s"]) <= c.s_bound)


def test_check_refuses_the_loaded_posture_in_one_line_with_its_bounds(loaded):
    assert not loaded.certified and loaded.bounds is not None and loaded.check is not None
    assert "u_max = 40 N m cannot hold" in loaded.reason and "\n" not in loaded.reason
    assert max(loaded.check.tau_bound) > 40
    r = run_cli("check", LOADED)
    assert r.returncode == 1 and r.stderr.count("\n") == 1 and "no gain pair certifies" in r.stderr


def test_a_held_arm_loop_is_refused_and_an_uncertified_run_needs_force(tmp_path):
    r = run_cli("check", ARM, "--period", "0.1")
    assert r.returncode == 1 and r.stderr.count("\n") == 1 and "held model-free rate loop" in r.stderr
    out = tmp_path / "o"
    r = run_cli("run", LOADED, "--out", out)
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
def test_uncertified_runs_on_the_loaded_posture(loaded, scale):
    """Uncertified (the run says so): the law still meets the loaded task at the samples."""
    r = simulate_arm(loaded, scale=scale, kind="bias")
    assert r["met_at_samples"] and not r["collided_at_samples"]
    assert "not proven" in r["between_samples"]


def test_cli_runs_write_their_result(tmp_path):
    out = tmp_path / "run"
    r = run_cli("run", LOADED, "--force", "--mass-scale", "0.5", "--out", out)
    assert r.returncode == 0 and "UNCERTIFIED" in r.stdout and "not certified" in r.stderr
    data = json.loads((out / "result.json").read_text())
    assert data["certified"] is False and data["forced"] and data["mass_scale"] == 0.5
    out = tmp_path / "certified"
    r = run_cli("run", ARM, "--mass-scale", "2", "--out", out)
    assert r.returncode == 0 and "certified run" in r.stdout and r.stderr == ""
    data = json.loads((out / "result.json").read_text())
    assert data["certified"] is True and not data["forced"] and data["certificate"]["certified"]
