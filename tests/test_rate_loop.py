"""The double integrator in continuous time: the model-free rate loop u = K_v (v − q′) on the tube
over y = q, its certificate (a first-order filter per input, docs/design.md §13), kept by dense
runs under bias, random and bang-bang disturbances on the accelerations; the CLI's --no-period."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

from stt_sym.sim.arm import simulate_arm
from stt_sym.synthesis.second_order import design_continuous
from stt_sym.task.second_order import double_integrator_rate_model
from stt_sym.task.spec import builtin_spec_path, load_spec
from stt_sym.verify.rate_loop import check_rate_loop

REACH = builtin_spec_path("double_integrator_reach_avoid")


def run_cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "stt_sym.cli", *map(str, args)], capture_output=True, text=True
    )


def continuous(spec):
    return dataclasses.replace(spec, controller=dataclasses.replace(spec.controller, period=None))


@pytest.fixture(scope="module")
def design():
    return design_continuous(continuous(load_spec(REACH)))


def test_the_reach_avoid_task_is_certified_in_continuous_time_inside_its_boxes(design):
    c = design.check
    assert design.certified and c.certified and c.decoupled
    assert np.all(np.array(c.qd_bound) <= 1.0) and np.all(np.array(c.tau_bound) <= 0.5)
    # The filter's bound: |u_i| ≤ max(|u_i(0)|, |v̇_i| + w̄), |v − q′| ≤ that / K_v.
    assert np.allclose(c.tau_bound, np.maximum(c.z_start, np.array(c.vdot_bound) + 0.05))
    assert np.allclose(c.s_bound, np.array(c.tau_bound) / c.k_v, rtol=1e-5)
    assert design.robot.k_v == c.k_v and design.robot.beta == 0.0


def test_a_tighter_box_or_a_larger_disturbance_is_refused_in_one_line(design):
    small = dataclasses.replace(design.robot, u_max=(0.3, 0.3))
    c = check_rate_loop(design.tube, double_integrator_rate_model(small), design.check.kappa,
                        design.check.k_v, design.spec.state0)  # fmt: skip
    assert not c.certified and "u_max = 0.3 m/s^2 cannot hold" in c.reason and "\n" not in c.reason
    r = run_cli("check", REACH, "--no-period", "--w-max", "0.6")
    assert r.returncode in (1, 2) and r.stderr.count("\n") == 1


@pytest.mark.parametrize("kind", ["bias", "random", "bang-bang"])
def test_runs_keep_every_certified_bound(design, kind):
    c = design.check
    for seed in (1, 2, 3):
        spec = dataclasses.replace(
            design.spec, disturbance=dataclasses.replace(design.spec.disturbance, seed=seed)
        )
        r = simulate_arm(dataclasses.replace(design, spec=spec), kind=kind, dt=0.02)
        assert r["met_at_samples"] and not r["collided_at_samples"] and not r["tau_clipped"]
        assert np.all(np.array(r["max_abs_e"]) <= c.e_bar)
        assert np.all(np.array(r["max_abs_qd"]) <= c.qd_bound)
        assert np.all(np.array(r["max_abs_tau"]) <= c.tau_bound)
        assert np.all(np.array(r["max_abs_s_after_0_05s"]) <= c.s_bound)


def test_cli_check_and_run_without_the_period(tmp_path):
    r = run_cli("check", REACH, "--no-period")
    assert r.returncode == 0 and "PROVEN" in r.stdout and r.stderr == ""
    out = tmp_path / "run"
    r = run_cli("run", REACH, "--no-period", "--out", out)
    assert r.returncode == 0 and "certified run" in r.stdout
    data = json.loads((out / "result.json").read_text())
    assert data["certified"] and data["met_at_samples"] and data["certificate"]["decoupled"]
    r = run_cli("check", REACH, "--no-period", "--period", "0.1")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "--no-period" in r.stderr
    r = run_cli("run", REACH, "--no-period", "--mass-scale", "2", "--out", tmp_path / "m")
    assert r.returncode == 2 and "mass range" in r.stderr and not (tmp_path / "m").exists()


def test_codegen_exports_the_continuous_design_only_with_force(tmp_path):
    """The continuous design held at a tick has no certificate: without --force one line, exit 2,
    nothing written; with it the C law, and --no-period is refused on a model without the design."""
    out = tmp_path / "c"
    r = run_cli("codegen", REACH, "--no-period", "--out", out)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "UNCERTIFIED" in r.stderr and not out.exists()
    r = run_cli("codegen", REACH, "--no-period", "--force", "--step", "0.01", "--out", out)
    assert r.returncode == 0 and (out / "sttgen.c").exists()
    report = json.loads((out / "codegen.json").read_text())
    assert report["forced"] and report["step"] == 0.01 and report["k_v"] > 0
    r = run_cli("codegen", "paper_case", "--no-period", "--out", tmp_path / "p")
    assert r.returncode == 2 and "--no-period" in r.stderr and not (tmp_path / "p").exists()


@pytest.mark.slow
def test_the_compiled_continuous_design_follows_the_python_held_loop(tmp_path):
    out = tmp_path / "c"
    r = run_cli("codegen", REACH, "--no-period", "--force", "--compile", "--out", out)
    assert r.returncode == 0, r.stderr
    vs = json.loads((out / "codegen.json").read_text())["vs_python"]
    assert vs["max_abs_dx"] <= 1e-12 and vs["same_ticks"]


def test_the_seeded_starts_benchmark_counts_what_it_ran():
    from stt_sym.bench.rate_loop import rate_loop_cells

    cells = rate_loop_cells(load_spec(REACH), 2, 0.05, kinds=("bias",))
    (c,) = cells
    assert c["kind"] == "bias" and c["seeds"] == 2
    assert c["certified"] == 2 and c["met"] == 2 and c["kept"] == 2
    assert 0 < c["peak_u_median"] <= c["peak_u_max"] <= 0.5
