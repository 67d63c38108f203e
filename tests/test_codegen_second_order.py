"""C export of the double integrator's controller: parity with the CasADi controller and with the
law written out by hand, the compiled closed loop (task, velocity and input boxes) against the
Python run, a closed loop that sees a broken bound, single precision, the CLI, the tick timer."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from stt_sym.cli import main
from stt_sym.control.robot import RobotController
from stt_sym.export import codegen
from stt_sym.export import robot as rx
from stt_sym.synthesis.second_order import design_second_order
from stt_sym.task.spec import builtin_spec_path, load_spec

pytestmark = pytest.mark.skipif(codegen.compiler_on_path() is None, reason="no C compiler")

REACH = builtin_spec_path("double_integrator_reach_avoid")


@pytest.fixture(scope="module")
def design():
    d = design_second_order(load_spec(REACH))
    assert d.certified and d.synthesis.tube.nz == 0
    return d


@pytest.fixture(scope="module")
def built(design, tmp_path_factory):
    out = tmp_path_factory.mktemp("double")
    h = design.robot.period
    return codegen.compile_code(
        rx.robot_generate(design.synthesis, design.task, out, step=h, check=design.check)
    )


def _states(n, seed):
    """Random (t, q, q′): t over the run and beyond, positions over the arena and outside it,
    velocities inside and outside the box."""
    rng = np.random.default_rng(seed)
    ts = rng.uniform(-1.0, 17.0, n)
    xs = np.column_stack([rng.uniform(-1, 11, (n, 2)), rng.uniform(-2, 2, (n, 2))])
    return ts, xs


#: Every entry of (t, q, q′) NaN, +inf, -inf or huge, one at a time (``nonfinite_states``).
NONFINITE = (5.0, [3.0, 3.0, 0.2, 0.1], (math.nan, math.inf, -math.inf, 1e308))


def test_c_controller_is_the_casadi_law_and_the_input_map_written_out(design, built, nonfinite_states):
    """u of the compiled library equals the run's RobotController.function to 1e-12 on random and
    non-finite states (finite everywhere), and equals clip((v(t, q + β q′) − q′)/λ) with v the
    output's STT law; the clip binds somewhere and is never exceeded."""
    syn, robot = design.synthesis, design.robot
    ext = codegen.load_library(built.library)
    ts, xs = _states(4000, 0)
    tn, xn = nonfinite_states(*NONFINITE)
    ta, xa = np.concatenate([ts, tn]), np.vstack([xs, xn])
    n = ta.size
    z = np.zeros((0, n))
    u_c = np.asarray(ext["controller"].map(n)(ta[None, :], xa.T, z)[0])
    u_py = np.asarray(RobotController(syn.controller, robot).function.map(n)(ta[None, :], xa.T, z)[0])
    assert np.all(np.isfinite(u_c))
    assert np.max(np.abs(u_c - u_py) / (1 + np.abs(u_py))) <= rx.DOUBLE_TOLERANCE
    n = ts.size
    y = xs[:, :2] + robot.beta * xs[:, 2:]
    v = np.asarray(syn.controller.function.map(n)(ts[None, :], y.T, np.zeros((0, n)))[0]).T
    want = np.clip((v - xs[:, 2:]) / robot.lam, -0.5, 0.5)
    got = u_c[:, :n].T
    assert np.max(np.abs(got - want)) <= 1e-12
    assert np.any(np.isclose(np.abs(got), 0.5)) and np.any(np.abs(got) < 0.4)
    assert np.all(np.abs(got) <= 0.5)


def test_the_header_states_the_double_integrator_api(built):
    text = (built.out_dir / "stt_api.h").read_text()
    for needle in ("#define STT_NX 4", "#define STT_NU 2", "#define STT_NY 2", "u = (v - q') / lambda",
                   "y = q + beta q'", "certified for a held input at this tick"):  # fmt: skip
        assert needle in text
    assert "theta" not in text


def test_compiled_closed_loop_meets_the_task_in_its_boxes_and_agrees_with_python(design, built):
    """Task met with the clearance proven between samples, inside the tube; |q′| between samples
    inside v_max, |q′| at the samples inside the certified v̄, |u| inside the certified ū (< u_max,
    so never clipped); the same states, inputs and verdict as the Python run, and the same peaks."""
    task, syn, chk = design.task, design.synthesis, design.check
    rc, rep, trace = rx.robot_run_trace(built, task.robot)
    assert rc == 0 and rep["satisfied"] and rep["inside_tube"] and rep["finite"]
    assert rep["between_samples"] == "proven" and rep["stay_proven"] and not rep["collided"]
    assert rep["velocity_in_box"] and rep["velocity_within_certified"]
    assert rep["input_within_certified"] and not rep["input_clipped"]
    assert np.all(np.array(rep["peak_abs_u"]) <= np.array(chk.u_bound))
    assert np.all(np.array(rep["peak_abs_qd_between"]) <= 1.0)
    assert rep["max_abs_e"] <= max(syn.sampled.e_bar)
    vs = rx.robot_vs_python(task, syn, trace)
    assert vs["same_ticks"] and vs["ticks"] == round(task.stated_spec.t_end / 0.1) + 1
    assert vs["max_abs_dx"] <= 1e-10 and vs["max_abs_du"] <= 1e-10 and vs["max_abs_de"] <= 1e-10
    assert vs["python_satisfied"] and vs["python_between_samples"] == "proven"
    assert rep["clearance_bound"] == pytest.approx(vs["python_min_clearance"], abs=1e-9)
    # The peaks the C reports are the trace's own (the check is on what was applied).
    assert np.allclose(rep["peak_abs_u"], np.abs(trace["u"]).max(axis=0), rtol=0, atol=0)
    assert np.allclose(rep["peak_abs_qd"], np.abs(trace["x"][:, 2:]).max(axis=0), rtol=0, atol=0)


def test_the_closed_loop_reports_a_bound_the_run_breaks(design, tmp_path):
    """Handed bounds below what the run reaches (ū and v̄ at half their values), the compiled loop
    says so and exits 1, although the task itself is met."""
    chk = dataclasses.replace(
        design.check,
        u_bound=tuple(0.5 * a for a in design.check.u_bound),
        v_bound=tuple(0.5 * a for a in design.check.v_bound),
    )
    code = codegen.compile_code(
        rx.robot_generate(design.synthesis, design.task, tmp_path, step=0.1, check=chk)
    )
    rc, rep, _ = rx.robot_run_trace(code, design.task.robot)
    assert rc == 1 and rep["satisfied"]
    assert not rep["input_within_certified"] and not rep["velocity_within_certified"]


def test_single_precision_closed_loop_and_its_float_error(design, built, tmp_path):
    task, syn = design.task, design.synthesis
    single = codegen.compile_code(
        rx.robot_generate(syn, task, tmp_path, step=0.1, precision="single", check=design.check)
    )
    rc, rep, tr_s = rx.robot_run_trace(single, task.robot)
    assert rc == 0 and rep["satisfied"] and rep["precision"] == "single" and rep["input_within_certified"]
    _, _, tr_d = rx.robot_run_trace(built, task.robot)
    err = rx.robot_float_error(syn, task, single, tr_s, tr_d, samples=1500)
    du = np.array(err["du_measured"])
    assert err["estimate_holds"] and np.all(du > 0) and np.all(du <= 1e-4)
    assert err["proven"] is None and "not proven" in err["method"]
    src = (single.out_dir / "sttgen.c").read_text()
    assert " fabs(" not in src or "fabsf(" in src


def test_cli_exports_the_double_integrator_and_refuses_in_one_line(tmp_path, capsys):
    out = tmp_path / "c"
    assert main(["codegen", "double_integrator_reach_avoid", "--compile", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "velocity_in_box" in text and "vs the Python run" in text
    rep = json.loads((out / "codegen.json").read_text())
    assert rep["robot"] == "double_integrator" and rep["step"] == 0.1 and rep["second_order"]["certified"]
    assert rep["closed_loop"]["satisfied"] and rep["vs_python"]["max_abs_dx"] <= 1e-10
    bad = tmp_path / "bad"
    assert main(["codegen", "double_integrator_reach_avoid", "--step", "-1", "--out", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "--step" in err and err.count("\n") == 1 and not bad.exists()
    # A box the design cannot prove: one line, exit 1, nothing written.
    assert main(["codegen", "double_integrator_reach_avoid", "--u-max", "0.06", "--out", str(bad)]) == 1
    err = capsys.readouterr().err
    assert "u_max = 0.06 cannot reach" in err and err.count("\n") == 1 and not bad.exists()


def test_the_tick_benchmark_times_the_double_integrator_tick(design):
    syn, robot = design.synthesis, design.robot
    x = [4.0, 4.0, 0.5, 0.5]
    times = rx.robot_call_times_ns(syn, design.task, 7.0, x, np.zeros(0), loops=3, calls=20_000)
    assert times.shape == (3,) and np.all(np.isfinite(times)) and np.all(times > 0)
    assert robot.period == 0.1


def test_a_study_row_of_the_double_integrator_carries_its_c_tick():
    """The STT row of a double-integrator study times the held design's exported stt_tick at the
    study's period, once per study point, on the run that made it; the row of another seed at the
    same point gets the same number in the parent; a planar-arm task is not timed (no held design)."""
    from stt_sym.study.execution import run_one
    from stt_sym.study.tasks import make_tasks
    from stt_sym.study.timing import mark_native, native_timed, time_native_stt

    tasks = mark_native(make_tasks(load_spec(REACH), ["stt-optimal"], 2, period=0.1, bound=0.05))
    assert [t.native for t in tasks] == [True, False]
    rows = [run_one(t)[1].row for t in tasks]
    first = rows[0]
    assert first.status == "ok" and first.satisfied
    assert first.compute_native_us is not None and 0 < first.compute_native_us < first.decision_time_median_us
    assert "stt_tick (h = 0.1 s) of the robot" in first.compute_native_what
    assert rows[1].compute_native_us is None
    timed = time_native_stt(tasks, rows)
    assert timed[1].compute_native_us == first.compute_native_us
    assert not native_timed(load_spec(builtin_spec_path("planar_arm")))
