"""C export of the unicycle's STT controller: parity with the CasADi controller, the input transform,
finiteness, the float error, the compiled closed loop against the Python run, the CLI."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from stt_sym.cli import main
from stt_sym.control.robot import RobotController
from stt_sym.export import codegen
from stt_sym.export import robot as rx
from stt_sym.synthesis.pipeline import synthesize
from stt_sym.task.spec import spec_from_dict
from stt_sym.task.task import as_task

pytestmark = pytest.mark.skipif(codegen.compiler_on_path() is None, reason="no C compiler")

H = 0.01
#: The public arena's disks with a wider box than the arena's (v in [-1, 1], |ω| <= 10): the held
#: loop at 100 Hz is certified in it (the arena's own box is not, at any period: paper/NOTES.md).
WIDE = {
    "t_c": 10.0,
    "x0": [0.35, 0.35, 0.5236],
    "initial": {"lo": [0.2, 0.2], "hi": [0.5, 0.5]},
    "target": {"lo": [2.5, 2.5], "hi": [2.8, 2.8]},
    "unsafe": [
        {"shape": "disk", "center": c, "radius": 0.25}
        for c in ([0.75, 0.75], [1.75, 1.75], [0.25, 1.75], [2.25, 0.75])
    ],
    "system": {"model": "unicycle", "body_radius": 0.05},
    "controller": {"u_min": [-1.0, -10.0], "u_max": [1.0, 10.0]},
}


@pytest.fixture(scope="module")
def design():
    task = as_task(spec_from_dict(WIDE, name="wide"))
    syn = synthesize(task, period=H, w_max=0.0)
    assert syn.sampled.certified and syn.tube.nz == 0
    return task, syn


@pytest.fixture(scope="module")
def built(design, tmp_path_factory):
    task, syn = design
    return codegen.compile_code(rx.robot_generate(syn, task, tmp_path_factory.mktemp("double"), step=H))


@pytest.fixture(scope="module")
def single(design, tmp_path_factory):
    task, syn = design
    out = tmp_path_factory.mktemp("single")
    return codegen.compile_code(rx.robot_generate(syn, task, out, step=H, precision="single"))


def _states(n, seed, t_end=11.0):
    """Random (t, x, y, θ): t over the run and beyond it, positions over the arena and outside it,
    headings over several turns."""
    rng = np.random.default_rng(seed)
    ts = rng.uniform(-1.0, t_end + 1.0, n)
    xs = np.column_stack([rng.uniform(-1, 4, n), rng.uniform(-1, 4, n), rng.uniform(-20, 20, n)])
    return ts, xs


#: Every entry of (t, x, y, θ) NaN, +inf, -inf or huge, alone and all together (``nonfinite_states``).
NONFINITE = (5.0, [1.2, 1.0, 0.4], (math.nan, math.inf, -math.inf, 1e308, -1e308))


def test_c_matches_the_casadi_controller_on_random_and_non_finite_states(design, built, nonfinite_states):
    """u, e, the tick, the tube and the Jacobians of the compiled double library equal the CasADi
    Functions (the run's RobotController.function for u) to DOUBLE_TOLERANCE, on 5000 random states
    and (all but the Jacobians) on non-finite ones, where they are finite."""
    task, syn = design
    ext = codegen.load_library(built.library)
    ref = rx.robot_reference_functions(syn, task)
    run_fn = RobotController(syn.controller, task.robot).function
    ts, xs = _states(5000, seed=0)
    tn, xn = nonfinite_states(*NONFINITE, together=True)
    ts, xs = np.concatenate([ts, tn]), np.vstack([xs, xn])
    n = ts.size
    z = np.zeros((0, n))
    for name, args in (
        ("controller", (ts[None, :], xs.T, z)),
        ("step", (ts[None, :], xs.T, z, np.full((1, n), H))),
        ("jacobians", (ts[None, :], xs.T, z)),
    ):
        out_c = ext[name].map(n)(*args)
        out_py = ref[f"sttgen_{name}"].map(n)(*args)
        for a, b in zip(out_c, out_py):
            a, b = np.asarray(a), np.asarray(b)
            # The Jacobians are compared on the random (finite) states; one block of columns per point.
            cols = (
                slice(None) if name != "jacobians" else np.repeat(np.arange(n) < n - tn.size, a.shape[1] // n)
            )
            assert np.all(np.isfinite(a[:, cols])), name
            assert np.all(np.abs(a - b)[:, cols] <= rx.DOUBLE_TOLERANCE * (1 + np.abs(b[:, cols]))), name
    u_c = np.asarray(ext["controller"].map(n)(ts[None, :], xs.T, z)[0])
    u_run = np.asarray(run_fn.map(n)(ts[None, :], xs.T, z)[0])
    assert np.all(np.isfinite(u_c))
    assert np.max(np.abs(u_c - u_run) / (1 + np.abs(u_run))) <= rx.DOUBLE_TOLERANCE
    g_c = np.asarray(ext["tube"].map(n)(ts[None, :], z)[0])
    g_py = np.asarray(syn.tube.bounds.map(n)(ts[None, :], z)[0])
    good = np.isfinite(ts)
    assert np.allclose(g_c[:, good], g_py[:, good], rtol=1e-13, atol=1e-13)


def test_c_input_is_the_inverse_map_of_the_loop_command_clipped_to_the_box(design, built):
    """Independently of the composed expression: p = (x, y) + ℓ (cos θ, sin θ), p̂ the output's
    STT law at p, then (v, ω) = (cos θ p̂₁ + sin θ p̂₂, (−sin θ p̂₁ + cos θ p̂₂)/ℓ) clipped to the
    box; the clip binds on some states (far outside the tube) and never is exceeded."""
    task, syn = design
    robot = task.robot
    ell = robot.offset
    ext = codegen.load_library(built.library)
    ts, xs = _states(3000, seed=1, t_end=10.0)
    n = ts.size
    theta = xs[:, 2]
    p = xs[:, :2] + ell * np.column_stack([np.cos(theta), np.sin(theta)])
    ph = np.asarray(syn.controller.function.map(n)(ts[None, :], p.T, np.zeros((0, n)))[0]).T
    v = np.cos(theta) * ph[:, 0] + np.sin(theta) * ph[:, 1]
    w = (-np.sin(theta) * ph[:, 0] + np.cos(theta) * ph[:, 1]) / ell
    want = np.clip(np.column_stack([v, w]), robot.u_lo, robot.u_hi)
    u_c = np.asarray(ext["controller"].map(n)(ts[None, :], xs.T, np.zeros((0, n)))[0]).T
    assert np.max(np.abs(u_c - want) / (1 + np.abs(want))) <= 1e-11
    assert np.all(u_c >= np.array(robot.u_lo) - 1e-15) and np.all(u_c <= np.array(robot.u_hi) + 1e-15)
    assert np.any(np.isclose(np.abs(u_c[:, 1]), 10.0))  # the clip is exercised
    assert np.any(np.abs(u_c[:, 1]) < 9.0)


def test_the_header_states_the_robot_api(built, design):
    task, _ = design
    text = (built.out_dir / "stt_api.h").read_text()
    for needle in ("#define STT_NX 3", "#define STT_NU 2", "#define STT_NY 2", "#define STT_NZ 0",
                   "G(theta)^-1 p_hat", "int stt_tick(", "stt_real stt_clearance("):  # fmt: skip
        assert needle in text
    assert f"{task.robot.offset!r}" in text  # STT_LOOKAHEAD, exact
    assert "certified for a held input at this tick" in text


def test_c_clearance_is_the_body_s_distance_to_the_obstacles(design, built):
    """stt_clearance(t, x) = min over the disks of ‖(x, y) − c‖ − R − body radius, negative inside."""
    task, _ = design
    ext = codegen.load_library(built.library)
    _, xs = _states(2000, seed=2)
    n = xs.shape[0]
    got = np.asarray(ext["clearance"].map(n)(np.zeros((1, n)), xs.T)).ravel()
    disks = task.stated_spec.unsafe
    want = (
        np.min([np.linalg.norm(xs[:, :2] - np.array(u.center), axis=1) - u.radius for u in disks], axis=0)
        - task.robot.body_radius
    )
    assert np.allclose(got, want, atol=1e-14)
    assert np.any(got < 0) and np.any(got > 0)


def test_the_compiled_closed_loop_meets_the_task_and_agrees_with_the_python_run(design, built):
    """The robot's model in C (RK4, held input) with the exported controller: task met with the
    body's clearance proven between samples, inside the tube; the same states, inputs and verdict
    as simulate_robot to rounding."""
    task, syn = design
    _rc, report, trace = rx.robot_run_trace(built, task.robot)
    assert _rc == 0 and report["satisfied"] and report["inside_tube"] and report["finite"]
    assert report["between_samples"] == "proven" and report["stay_proven"] and not report["collided"]
    assert report["max_abs_e"] <= max(syn.sampled.e_bar) + 1e-9
    vs = rx.robot_vs_python(task, syn, trace)
    assert vs["same_ticks"] and vs["ticks"] == round(task.stated_spec.t_end / H) + 1
    assert vs["max_abs_dx"] <= 1e-10 and vs["max_abs_du"] <= 1e-9 and vs["max_abs_de"] <= 1e-10
    assert vs["python_satisfied"] and vs["python_between_samples"] == "proven"
    assert report["clearance_bound"] == pytest.approx(vs["python_min_clearance"], abs=1e-9)
    assert report["reach_time"] == pytest.approx(vs["python_reach_time"])


def test_float_controller_error_is_small_finite_and_below_its_estimate(
    design, built, single, nonfinite_states
):
    """The float C against the double expression: measured at the float run's ticks and random
    states of the certified set; below the first-order estimate and below the stated figures
    (|Δv| ≤ 2e-4 m/s, |Δω| ≤ 3e-3 rad/s: about κ · 2⁻²⁴ |p| / ℓ); finite for non-finite inputs;
    the float closed loop still meets the task."""
    task, syn = design
    rc_s, rep_s, tr_s = rx.robot_run_trace(single, task.robot)
    _rc_d, _rep_d, tr_d = rx.robot_run_trace(built, task.robot)
    assert rc_s == 0 and rep_s["satisfied"] and rep_s["precision"] == "single"
    err = rx.robot_float_error(syn, task, single, tr_s, tr_d, samples=1500)
    du, est = np.array(err["du_measured"]), np.array(err["du_estimate"])
    assert err["estimate_holds"] and np.all(du <= est)
    assert du[0] <= 2e-4 and du[1] <= 3e-3
    assert np.all(du > 0)  # float is not double: the measurement sees the rounding
    assert err["proven"] is None and "not proven" in err["method"]
    tn, xn = nonfinite_states(*NONFINITE, together=True)
    with np.errstate(over="ignore"):  # ±1e308 is ±inf in float
        u, e = codegen.c_controller(single)(tn, xn, np.zeros((tn.size, 0)))
    assert np.all(np.isfinite(u)) and np.all(np.isfinite(e))
    src = (single.out_dir / "sttgen.c").read_text()
    assert "cosf(" in src and "sinf(" in src and " cos(" not in src


def test_an_adaptive_tube_exports_its_state_and_the_c_loop_reports_leaving_the_tube(tmp_path):
    """The smooth tube (one tube state z) on one disk, not certified at 100 Hz: C u and z_next equal
    CasADi's with z on the tube's trajectory, and the compiled loop, like the Python run, leaves
    the tube (exit 1, inside_tube false) while the position still reaches T."""
    data = {**WIDE, "unsafe": [{"shape": "disk", "center": [1.5, 1.5], "radius": 0.25}]}
    task = as_task(spec_from_dict(data, name="one"))
    syn = synthesize(task, kind="smooth", period=H, w_max=0.0)
    assert syn.tube.nz == 1 and not syn.sampled.certified
    code = codegen.compile_code(rx.robot_generate(syn, task, tmp_path, step=H))
    ext = codegen.load_library(code.library)
    ref = rx.robot_reference_functions(syn, task)
    ts, xs = _states(2000, seed=4, t_end=10.0)
    ts = np.sort(np.abs(ts))
    zs = syn.tube.integrate_z(np.concatenate([[0.0], ts]))[1:]
    n = ts.size
    args = (ts[None, :], xs.T, zs.T, np.full((1, n), H))
    for a, b in zip(ext["step"].map(n)(*args), ref["sttgen_step"].map(n)(*args)):
        a, b = np.asarray(a), np.asarray(b)
        assert np.all(np.isfinite(a)) and np.all(np.abs(a - b) <= rx.DOUBLE_TOLERANCE * (1 + np.abs(b)))
    rc, report, trace = rx.robot_run_trace(code, task.robot)
    assert rc == 1 and not report["inside_tube"] and report["max_abs_e"] > 1
    vs = rx.robot_vs_python(task, syn, trace)
    assert vs["max_abs_dx"] <= 1e-9 and vs["python_satisfied"] == report["satisfied"]


def test_cli_exports_a_robot_task_and_refuses_bad_input_in_one_line(tmp_path, capsys):
    path = tmp_path / "wide.toml"
    lines = [f"t_c = {WIDE['t_c']}", f"x0 = {WIDE['x0']}"]
    lines += [
        "[initial]",
        "lo = [0.2, 0.2]",
        "hi = [0.5, 0.5]",
        "[target]",
        "lo = [2.5, 2.5]",
        "hi = [2.8, 2.8]",
    ]
    for u in WIDE["unsafe"]:
        lines += ["[[unsafe]]", 'shape = "disk"', f"center = {u['center']}", "radius = 0.25"]
    lines += ["[system]", 'model = "unicycle"', "body_radius = 0.05"]
    lines += ["[controller]", "u_min = [-1.0, -10.0]", "u_max = [1.0, 10.0]"]
    path.write_text("\n".join(lines) + "\n")
    out = tmp_path / "c"
    assert main(["codegen", str(path), "--period", "0.01", "--out", str(out)]) == 0
    report = json.loads((out / "codegen.json").read_text())
    assert report["robot"] == "unicycle" and report["sampled_certificate"]["certified"]
    assert {"sttgen.c", "stt_api.h", "stt_closed_loop.c"} <= {p.name for p in out.iterdir()}
    capsys.readouterr()
    bad = tmp_path / "bad_step"
    assert main(["codegen", str(path), "--out", str(bad), "--period", "-1"]) == 2
    err = capsys.readouterr().err
    assert "--step" in err and err.count("\n") == 1 and not bad.exists()
    with pytest.raises(SystemExit) as info:
        main(["codegen", str(path), "--out", str(bad), "--precision", "half"])
    err = capsys.readouterr().err
    assert info.value.code == 2 and "invalid choice" in err and err.count("\n") == 1 and not bad.exists()
    pushed = tmp_path / "push.toml"
    pushed.write_text(path.read_text() + '[disturbance]\nkind = "push"\nbound = 0.01\n')
    bad = tmp_path / "bad_push"
    assert main(["codegen", str(pushed), "--out", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "disturbance of time only" in err and err.count("\n") == 1 and not bad.exists()
    # The built-in arena's box admits no certified held design: one line, exit 1, nothing written.
    bad = tmp_path / "arena"
    assert main(["codegen", "unicycle_arena", "--out", str(bad)]) == 1
    err = capsys.readouterr().err
    assert "fits the input box" in err and err.count("\n") == 1 and not bad.exists()


def test_the_tick_benchmark_times_the_exported_robot_tick(design):
    """The benchmark's timing program builds and runs on the robot's code (stt_tick, x = (x, y, θ))."""
    task, syn = design
    times = rx.robot_call_times_ns(syn, task, 5.0, [1.0, 1.0, 0.7], np.zeros(0), loops=3, calls=20_000)
    assert times.shape == (3,) and np.all(np.isfinite(times)) and np.all(times > 0)
