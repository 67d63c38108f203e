"""C export of the planar arm's model-free law, held at a tick no certificate covers: refused without
--force (exit 2, one line saying why, nothing written), the generated C against the CasADi Function and
the law written out, the compiled closed loop against the held loop in Python and the continuous run,
single precision, the tick timer."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from stt_sym.cli import main
from stt_sym.control.robot import RobotController
from stt_sym.export import codegen
from stt_sym.export import robot as rx
from stt_sym.synthesis.planar_arm import design_arm
from stt_sym.task.spec import builtin_spec_path, load_spec

pytestmark = pytest.mark.skipif(codegen.compiler_on_path() is None, reason="no C compiler")

ARM = builtin_spec_path("planar_arm")
LOADED = builtin_spec_path("planar_arm_loaded")
#: A tick at which the held torque loop of the built-in arm is stable at the model's masses x 2.
STEP = 1e-4


@pytest.fixture(scope="module")
def design():
    d = design_arm(load_spec(ARM))  # certified in continuous time; no certificate of a held loop
    assert d.certified and d.robot is not None and d.tube.nz == 0
    return d


@pytest.fixture(scope="module")
def heavy(design, tmp_path_factory):
    """(synthesis, task, compiled code) of the arm's export on the plant with masses x 2."""
    syn, task = rx.arm_export(design, 2.0)
    out = tmp_path_factory.mktemp("arm")
    return syn, task, codegen.compile_code(rx.robot_generate(syn, task, out, step=STEP, check=design))


def test_codegen_without_force_is_refused_in_one_line_exit_2_nothing_written(design, tmp_path, capsys):
    """The continuously certified design: its held law is not certified (why: the tick's ratio); the
    loaded task's design certifies nothing (why: the design's own reason)."""
    out = tmp_path / "c"
    assert main(["codegen", str(ARM), "--out", str(out), "--compile"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "UNCERTIFIED" in err and "--force" in err
    assert rx.arm_uncertified_reason(design, rx.arm_default_step(design)) in err
    ratio = rx.arm_held_ratio(design, rx.arm_default_step(design))
    assert "certified in continuous time only" in err and f"K_v h / lambda_min(M) = {ratio:.3g})" in err
    assert 1 < ratio < 2
    loaded = design_arm(load_spec(LOADED))
    assert not loaded.certified and loaded.robot is not None
    assert main(["codegen", str(LOADED), "--out", str(out), "--step", "1e-5"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "UNCERTIFIED" in err and loaded.reason in err
    assert rx.arm_uncertified_reason(loaded, 1e-5) == loaded.reason
    assert not out.exists() and not list(tmp_path.iterdir())


def test_a_mass_scale_outside_the_range_or_on_another_task_is_refused(tmp_path, capsys):
    out = tmp_path / "c"
    assert main(["codegen", str(ARM), "--out", str(out), "--force", "--mass-scale", "3"]) == 2
    assert "gain_range" in capsys.readouterr().err
    assert main(["codegen", "paper_case", "--out", str(out), "--mass-scale", "1"]) == 2
    assert "only a planar arm" in capsys.readouterr().err
    assert not out.exists()


def test_c_controller_is_the_casadi_law_and_the_torque_law_written_out(design, heavy, nonfinite_states):
    """τ of the compiled library equals the run's RobotController.function to 1e-12 on random and
    non-finite states (finite everywhere), and equals clip(K_v (v(t, q) − q′)) with v the output's
    law; the clip binds somewhere and is never exceeded."""
    syn, task, code = heavy
    robot = task.robot
    ext = codegen.load_library(code.library)
    rng = np.random.default_rng(0)
    n = 4000
    ts = rng.uniform(-0.5, 5.0, n)
    xs = np.column_stack([rng.uniform(1.0, 2.0, (n, 2)), rng.uniform(-0.5, 0.5, (n, 2))])
    tn, xn = nonfinite_states(2.0, [1.5, 0.6, 0.1, 0.0], (math.nan, math.inf, -math.inf, 1e308))
    ta, xa = np.concatenate([ts, tn]), np.vstack([xs, xn])
    m = ta.size
    z = np.zeros((0, m))
    u_c = np.asarray(ext["controller"].map(m)(ta[None, :], xa.T, z)[0])
    u_py = np.asarray(RobotController(syn.controller, robot).function.map(m)(ta[None, :], xa.T, z)[0])
    assert np.all(np.isfinite(u_c))
    assert np.max(np.abs(u_c - u_py) / (1 + np.abs(u_py))) <= rx.DOUBLE_TOLERANCE
    v = np.asarray(design.controller.function.map(n)(ts[None, :], xs[:, :2].T, np.zeros((0, n)))[0]).T
    want = np.clip(robot.k_v * (v - xs[:, 2:]), -40.0, 40.0)
    got = u_c[:, :n].T
    assert np.max(np.abs(got - want) / (1 + np.abs(want))) <= 1e-12
    assert np.any(np.isclose(np.abs(got), 40.0)) and np.any(np.abs(got) < 30.0)
    assert np.all(np.abs(got) <= 40.0)


def test_the_header_says_the_law_is_uncertified_and_why(design, heavy):
    text = (heavy[2].out_dir / "stt_api.h").read_text()
    flat = " ".join(line.lstrip(" *") for line in text.splitlines())
    for needle in ("#define STT_NX 4", "#define STT_NU 2", "#define STT_NY 2", "tau = K_v (v - q')",
                   "UNCERTIFIED at this tick", "masses x 2", "in continuous time only"):  # fmt: skip
        assert needle in flat, needle
    assert "theta" not in text and "lambda = h" not in text


def test_compiled_loop_is_the_held_python_loop_and_close_to_the_continuous_run(design, heavy):
    """The compiled loop on the heavier arm meets the task at the samples inside the tube without
    the clip acting, tick for tick equal to the held loop in Python (the same Functions) and within
    the hold's difference of the continuous run of ``run --force`` on the same plant."""
    syn, task, code = heavy
    rc, rep, trace = rx.robot_run_trace(code, task.robot)
    assert rc == 0 and rep["satisfied"] and rep["inside_tube"] and rep["finite"] and not rep["collided"]
    assert rep["between_samples"] == "not proven" and rep["certified"] is False
    assert rep["mass_scale"] == 2.0 and rep["clipped_ticks"] == 0 and rep["velocity_in_box"]
    assert rep["ticks"] == round(task.stated_spec.t_end / STEP) + 1
    vs = rx.arm_vs_python(design, task, syn, STEP, trace)
    assert vs["same_ticks"] and vs["max_abs_dx"] <= 1e-10 and vs["max_abs_du"] <= 1e-8
    c = vs["continuous"]
    assert c["met_at_samples"] and c["max_abs_dq"] <= 1e-5 and c["max_abs_dqd"] <= 1e-2
    assert c["reach_time"] == pytest.approx(rep["reach_time"], abs=10 * STEP)
    assert np.allclose(rep["peak_abs_tau"], np.abs(trace["u"]).max(axis=0), rtol=0, atol=0)


def test_the_plant_is_the_scaled_arm(design, heavy):
    """A step of the exported plant is the heavier arm's step, not the model's."""
    _, task, code = heavy
    x, u = np.array([1.4, 0.9, 0.1, -0.2]), np.array([5.0, -3.0])
    step = task.robot.step_function(rx.robot_disturbance(task).expr)
    light = design.robot.with_plant(1.0).step_function(rx.robot_disturbance(task).expr)
    got = np.asarray(codegen.load_library(code.library)["plant_step"](0.3, x, u, 0.01)).ravel()
    assert np.allclose(got, np.asarray(step(0.3, x, u, 0.01)).ravel(), rtol=0, atol=1e-13)
    assert not np.allclose(got, np.asarray(light(0.3, x, u, 0.01)).ravel(), rtol=0, atol=1e-6)


@pytest.mark.slow
def test_single_precision_loop_and_its_float_error(design, heavy, tmp_path):
    syn, task, double = heavy
    single = codegen.compile_code(
        rx.robot_generate(syn, task, tmp_path, step=STEP, precision="single", check=design)
    )
    rc, rep, tr_s = rx.robot_run_trace(single, task.robot)
    assert rc == 0 and rep["satisfied"] and rep["precision"] == "single"
    _, _, tr_d = rx.robot_run_trace(double, task.robot)
    err = rx.robot_float_error(syn, task, single, tr_s, tr_d, samples=1500)
    du = np.array(err["du_measured"])
    assert err["estimate_holds"] and np.all(du > 0) and np.all(du <= 1e-2)
    assert err["proven"] is None and "not certified" in err["why_not_proven"]
    assert "fabsf(" in (single.out_dir / "sttgen.c").read_text()


@pytest.mark.slow
def test_cli_forced_export_compiles_and_runs_at_the_default_tick(design, tmp_path, capsys):
    out = tmp_path / "c"
    assert main(["codegen", str(ARM), "--out", str(out), "--force", "--compile"]) == 0
    cap = capsys.readouterr()
    assert cap.err.count("\n") == 1 and "UNCERTIFIED" in cap.err
    assert "vs the held loop in Python" in cap.out and "not proven between them" in cap.out
    rep = json.loads((out / "codegen.json").read_text())
    step = rx.arm_default_step(design)
    assert rep["robot"] == "planar_arm" and rep["forced"] and rep["certified"] is False
    assert rep["certified_continuous"] and rep["step"] == step
    assert rep["uncertified_because"] == rx.arm_uncertified_reason(design, step)
    assert cap.err.strip().endswith(rep["uncertified_because"])
    assert rep["held_ratio"] < 2 and rep["closed_loop"]["satisfied"]
    assert rep["vs_python"]["max_abs_dx"] <= 1e-10 and rep["vs_python"]["continuous"]["max_abs_dq"] <= 1e-5


def test_cli_forced_export_without_compile_writes_the_sources(design, tmp_path, capsys):
    out = tmp_path / "c"
    assert main(["codegen", str(ARM), "--out", str(out), "--force", "--step", "1e-4"]) == 0
    assert "UNCERTIFIED" in capsys.readouterr().err
    assert {"sttgen.c", "stt_api.h", "stt_api.c", "stt_closed_loop.c", "codegen.json"} <= {
        p.name for p in out.iterdir()
    }
    rep = json.loads((out / "codegen.json").read_text())
    assert rep["step"] == 1e-4 and rep["mass_scale"] == 1.0 and rep["k_v"] == design.robot.k_v


def test_the_tick_timer_times_the_arm_tick(heavy):
    syn, task, _ = heavy
    x = [1.4, 0.9, 0.2, 0.2]
    times = rx.robot_call_times_ns(syn, task, 2.0, x, np.zeros(0), loops=3, calls=20_000, step=STEP)
    assert times.shape == (3,) and np.all(np.isfinite(times)) and np.all(times > 0)


def test_the_default_tick_keeps_the_held_loop_s_linear_part_stable(design):
    h = rx.arm_default_step(design)
    assert rx.arm_held_ratio(design, h) < 2 <= rx.arm_held_ratio(design, 2 * h)
    assert f"{h:g}"[0] in "125"
