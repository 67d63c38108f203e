"""The unicycle as a robot task: its look-ahead loop, the certificate's held turn, the body in runs."""

from __future__ import annotations

import dataclasses
import math

import casadi as ca
import numpy as np
import pytest

from stt_sym import builtin_spec_path
from stt_sym.cli import main
from stt_sym.control.robot import RobotController
from stt_sym.errors import PlanError, SpecError
from stt_sym.sim.robot import simulate_robot
from stt_sym.synthesis.pipeline import synthesize
from stt_sym.task.robots import unicycle
from stt_sym.task.spec import load_spec, spec_from_dict
from stt_sym.task.task import as_task

ARENA = builtin_spec_path("unicycle_arena")


def _data(**changes):
    data = {
        "t_c": 10.0,
        "x0": [0.35, 0.35, 0.5236],
        "initial": {"lo": [0.2, 0.2], "hi": [0.5, 0.5]},
        "target": {"lo": [2.5, 2.5], "hi": [2.8, 2.8]},
        "unsafe": [{"shape": "disk", "center": [1.5, 1.5], "radius": 0.25}],
        "system": {"model": "unicycle", "body_radius": 0.05},
        "controller": {"u_min": [-0.25, -2.5], "u_max": [0.8, 2.5]},
    }
    for key, value in changes.items():
        section, _, field = key.partition(".")
        if field:
            data[section] = {**data.get(section, {}), field: value}
        else:
            data[section] = value
    return data


@pytest.fixture(scope="module")
def arena():
    return load_spec(ARENA)


def test_the_look_ahead_point_moves_as_the_loop_command_exactly():
    """ṗ = G(θ) (v, ω) with (v, ω) = G(θ)⁻¹ p̂ gives ṗ = p̂ at every state (the continuous loop)."""
    r = unicycle(0.07)
    x, v = ca.SX.sym("x", 3), ca.SX.sym("v", 2)
    pdot = ca.jtimes(r.output(x), x, r.xdot(x, r.to_input(x, v)))
    f = ca.Function("pdot", [x, v], [pdot])
    rng = np.random.default_rng(1)
    for _ in range(20):
        xs, vs = rng.normal(size=3) * [2, 2, 3], rng.normal(size=2)
        assert np.allclose(np.asarray(f(xs, vs)).ravel(), vs, atol=1e-12)


def test_the_held_turn_bounds_the_loop_matrix_averaged_over_a_tick():
    """M(t) = R(θ(t) − θ_k) for the nominal robot: the step is the heading's worst turn over the
    tick, and for turns δ(τ) whose rate stays within it (straight, reversing, random) the average
    of M over every [0, s], s ≤ h, lies in the stated bounds, which are tighter than the bounds
    of M at the tick's worst turn (what the held certificate integrates: docs/design.md §12)."""
    ell, h, w = 0.07, 0.05, 0.02
    r = unicycle(ell)
    loop = r.loop
    u_abs = np.array([0.3, 0.2])
    step = loop.held_step(h, w * r.w_gain, u_abs)
    worst = h * (np.hypot(*u_abs) / ell + w)
    assert np.allclose(step, worst)
    mb = loop.model_bounds(np.zeros(2), np.ones(2), step=step)
    assert mb.g_off[0, 1] < 0.55 * math.sin(worst) and mb.g_diag_lo[0] > math.cos(worst)
    rng = np.random.default_rng(3)
    n = 400
    rates = [np.full(n, worst), np.full(n, -worst), np.r_[np.full(n // 2, worst), np.full(n // 2, -worst)]]
    rates += [rng.uniform(-worst, worst, n) for _ in range(20)]
    for scale in (1.0, 3.0, 0.3):  # turns of a quarter, a half and a tenth of a turn and more
        step_k = step * scale
        mb_k = loop.model_bounds(np.zeros(2), np.ones(2), step=step_k)
        for rate in rates:
            delta = np.r_[0.0, np.cumsum(rate * scale) / n]
            for m in (n // 5, n // 2, n):
                c = np.trapezoid(np.cos(delta[: m + 1])) / m
                sn = np.trapezoid(np.abs(np.sin(delta[: m + 1]))) / m
                assert mb_k.g_diag_lo[0] - 1e-6 <= c <= mb_k.g_diag_hi[0] + 1e-6  # the quadrature: O(n⁻²)
                assert sn <= mb_k.g_off[0, 1] + 1e-6
    at_rest = loop.model_bounds(np.zeros(2), np.ones(2))  # continuous time: M = I
    assert np.allclose(at_rest.g_diag_lo, 1) and np.allclose(at_rest.g_off, 0)


def test_the_task_moves_to_the_look_ahead_point(arena):
    task = as_task(arena)
    robot, out = task.robot, task.spec
    ell = robot.offset
    assert task.stated_spec is arena and out.n == 2 and task.system is robot.loop
    assert np.allclose(out.target.lo_array, arena.target.lo_array + ell)
    assert out.unsafe[0].radius == pytest.approx(arena.unsafe[0].radius + ell + robot.body_radius)
    p0 = np.array(arena.state0[:2]) + ell * np.array([math.cos(arena.state0[2]), math.sin(arena.state0[2])])
    assert np.allclose(out.x0, p0)
    assert out.disturbance.bound == pytest.approx(arena.disturbance.bound * (1 + ell))
    # the loop's box keeps (v, ω) inside the robot's: |v| ≤ √2 b ≤ v̄, |ω| ≤ √2 b / ℓ ≤ ω̄
    b = robot.loop_u_max
    assert math.sqrt(2) * b <= 0.25 + 1e-12 and math.sqrt(2) * b / ell <= 2.5 + 1e-12


def test_a_run_keeps_the_body_clear_checked_densely(arena):
    """The public arena in continuous time: certified tube, task met, and a dense independent
    check (the samples every 1 ms, exact disk distances minus the body radius) agrees."""
    task = as_task(arena)
    syn = synthesize(task)
    assert syn.certificate.certified
    result = simulate_robot(task, RobotController(syn.controller, task.robot))
    assert result.satisfied and result.metrics.between_samples == "proven"
    x = result.trajectory.x
    t = result.trajectory.t
    fine = np.linspace(0, t[-1], 20 * t.size)
    pos = np.column_stack([np.interp(fine, t, x[:, i]) for i in range(2)])
    for u in arena.unsafe:
        gap = np.linalg.norm(pos - np.array(u.center), axis=1) - u.radius - task.robot.body_radius
        assert gap.min() > 0
    end = x[np.searchsorted(t, arena.t_c)]
    assert np.all(end[:2] >= arena.target.lo_array) and np.all(end[:2] <= arena.target.hi_array)


def test_the_held_loop_is_certified_and_its_run_stays_inside_its_levels():
    """At 100 Hz, ‖w‖∞ ≤ 0.1 on all three states, no box: certified; a bias run's samples stay
    within the certified ē (the run audits its certificate)."""
    spec = spec_from_dict(_data(controller={}, disturbance={"kind": "bias", "bound": 0.1}), name="uni")
    task = as_task(spec)
    syn = synthesize(task, period=0.01, w_max=0.1)
    assert syn.sampled.certified
    result = simulate_robot(task, RobotController(syn.controller, task.robot))
    assert result.satisfied
    assert np.all(np.array(result.metrics.max_abs_e_dims) <= np.array(syn.sampled.e_bar) + 1e-6)


def test_the_held_loop_at_100_hz_is_certified_against_four_times_the_disturbance():
    """At 100 Hz, no box, ‖w‖∞ ≤ 0.4 on all three states (the tick-averaged held turn; the worst
    turn at every instant certified at most 0.12): certified, and bang-bang and bias runs meet
    the task with every sample inside the certified ē and the body's clearance proven between
    samples."""
    data = _data(
        controller={},
        unsafe=[
            {"shape": "disk", "center": c, "radius": 0.25}
            for c in ([0.75, 0.75], [1.75, 1.75], [0.25, 1.75], [2.25, 0.75])
        ],
    )
    for kind, seed in (("bang-bang", 1), ("bias", 0)):
        spec = spec_from_dict({**data, "disturbance": {"kind": kind, "bound": 0.4, "seed": seed}}, name="uni")
        task = as_task(spec)
        syn = synthesize(task, period=0.01, w_max=0.4)
        assert syn.sampled.certified
        result = simulate_robot(task, RobotController(syn.controller, task.robot))
        assert result.satisfied and result.metrics.between_samples == "proven"
        e = np.abs(np.asarray(result.trajectory.e, dtype=float))
        assert np.all(e <= np.array(syn.sampled.e_bar) + 1e-6)


@pytest.mark.parametrize(
    "changes, match",
    [
        ({"x0": [0.35, 0.35]}, r"x0: has 2 entries; a unicycle's state is \(x, y, heading\): expected 3"),
        ({"controller": {"u_min": [1.0, -2.5], "u_max": [0.8, 2.5]}}, r"u_min\[0\]=1 >= u_max\[0\]=0.8"),
        (
            {"controller": {"u_max": [0.8, 2.5]}, "system.wheel_radius": 0.03, "system.axle_length": 0.16,
             "system.wheel_speed_max": 20.0},
            r"the wheel limits .* state the box",
        ),
        ({"system.wheel_radius": 0.03}, r"wheel_radius, axle_length and wheel_speed_max together"),
        ({"target": {"lo": [2.5, 2.5], "hi": [2.8, 2.8], "heading": [1.0]}}, r"target.heading=.*\[lo, hi\]"),
    ],
)  # fmt: skip
def test_bad_robot_tasks_give_one_line_errors(changes, match):
    with pytest.raises(SpecError, match=match) as info:
        spec_from_dict(_data(**changes))
    assert "\n" not in str(info.value)


def test_a_heading_target_on_a_model_without_heading_is_refused():
    data = {
        "t_c": 5.0,
        "initial": {"lo": [0.0, 0.0], "hi": [1.0, 1.0]},
        "target": {"lo": [4.0, 4.0], "hi": [5.0, 5.0], "heading": [0.0, 1.0]},
    }
    with pytest.raises(SpecError, match=r"target\.heading: model 'integrator' has no separate heading"):
        spec_from_dict(data)


def test_a_robot_that_cannot_reverse_is_refused_in_one_line():
    spec = spec_from_dict(_data(controller={"u_min": [0.0, -2.5], "u_max": [0.8, 2.5]}))
    with pytest.raises(PlanError, match=r"u_min\[0\]=0: the unicycle cannot take v of both signs"):
        as_task(spec)


@pytest.mark.slow  # the whole pipeline from the command line, with its animation
def test_the_cli_runs_a_robot_task_and_refuses_it_where_it_has_no_path(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", str(ARENA), "--out", str(out), "--quiet", "--animate"]) == 0
    header = (out / "trajectory.csv").read_text().splitlines()[0]
    assert header.startswith("t,x,y,theta,v,omega,e1,e2")
    assert (out / "plane.png").is_file() and (out / "result.json").is_file()
    from PIL import Image

    with Image.open(out / "animation.gif") as gif:  # the robot as an oriented disk, frame by frame
        assert gif.n_frames > 10
    capsys.readouterr()
    missing = tmp_path / "nothing"
    assert main(["derivatives", str(ARENA)]) == 2
    assert "does not take this robot" in capsys.readouterr().err
    assert not missing.exists()
    bad = tmp_path / "bad.toml"
    bad.write_text(ARENA.read_text().replace("x0 = [0.35, 0.35, 0.5236]", "x0 = [0.35, 0.35]"))
    assert main(["run", str(bad), "--out", str(tmp_path / "b")]) == 2
    assert not (tmp_path / "b").exists()


def test_a_non_finite_state_gives_a_finite_input(arena):
    task = as_task(arena)
    ctrl = RobotController(synthesize(task).controller, task.robot)
    for x in ([np.nan, 0.3, 0.1], [0.3, np.inf, 0.0], [0.3, 0.3, np.nan], [1e308, -1e308, 1e308]):
        assert np.all(np.isfinite(ctrl(1.0, np.array(x))))


def test_omni_tasks_are_unchanged_by_the_robot_fields():
    spec = load_spec(builtin_spec_path("paper_case"))
    assert spec.state0 is None and spec.target_heading is None and as_task(spec).robot is None
    assert dataclasses.replace(spec).controller.per_input is False


def test_the_robotarium_task_is_certified_at_30_hz_inside_its_limits():
    """The Robotarium-sized built-in (3.2 m × 2 m walls, |v| ≤ 0.2, |ω| ≤ 3.6, body 0.055 m): the
    held loop at its 30 Hz period and its ‖w‖∞ ≤ 0.02 is certified with the certified peak inside
    the loop's box, so the clip never acts; a run meets the task with (v, ω) inside the box."""
    spec = load_spec(builtin_spec_path("robotarium"))
    task = as_task(spec)
    syn = synthesize(task, period=spec.controller.period, w_max=spec.disturbance.bound)
    assert syn.sampled.certified
    assert max(syn.sampled.u_peak) <= task.robot.loop_u_max
    result = simulate_robot(task, RobotController(syn.controller, task.robot))
    assert result.satisfied and result.metrics.between_samples == "proven"
    u = np.asarray(result.trajectory.u)
    assert np.all(np.abs(u[:, 0]) <= 0.2 + 1e-12) and np.all(np.abs(u[:, 1]) <= 3.6 + 1e-12)
    assert np.all(np.array(result.metrics.max_abs_e_dims) <= np.array(syn.sampled.e_bar) + 1e-6)


def test_the_dynamic_arena_keeps_the_body_clear_of_the_moving_disks():
    """The public arena's dynamic variant (t_c = 5 s, two disks moving across): continuous tube
    certified, the run meets the task, and the body's distance to every disk where it is at each
    sample (exact disk distance minus the body radius) stays positive."""
    spec = load_spec(builtin_spec_path("unicycle_dynamic"))
    assert sum(u.moving for u in spec.unsafe) == 2
    task = as_task(spec)
    syn = synthesize(task)
    assert syn.certificate.certified
    result = simulate_robot(task, RobotController(syn.controller, task.robot))
    assert result.satisfied
    t, x = result.trajectory.t, result.trajectory.x
    for u in spec.unsafe:
        centres = np.array(u.center)[None] + np.array([u.displacement(tt) for tt in t]).reshape(t.size, 2)
        gap = np.linalg.norm(x[:, :2] - centres, axis=1) - u.radius - task.robot.body_radius
        assert gap.min() > 0


def test_a_start_facing_a_close_obstacle_gets_a_shorter_look_ahead():
    """The look-ahead point starts ℓ along the heading and the obstacles grow by ℓ: a start in S
    that faces the first disk has no clear output start at the default ℓ; a shorter ℓ (a
    fraction of it) gives it one, and the tube is certified in continuous time. The stated
    start keeps the default ℓ."""
    arena = load_spec(ARENA)
    default = as_task(arena).robot.offset
    spec = dataclasses.replace(arena, x0=(0.41, 0.41), state0=(0.41, 0.41, 0.5236))
    fixed = dataclasses.replace(spec, system=dataclasses.replace(spec.system, lookahead=default))
    with pytest.raises((SpecError, PlanError)):
        synthesize(as_task(fixed))
    task = as_task(spec)
    assert task.robot.offset < default
    p0 = np.array(task.spec.x0)
    assert all(float(u.distance(p0, 0.0)) > 0 for u in task.spec.unsafe)
    assert synthesize(task).certificate.certified
    assert as_task(load_spec(ARENA)).robot.offset == pytest.approx(0.075)


def test_the_robotarium_task_is_certified_at_a_period_of_90_ms_inside_its_limits():
    """With the tick-averaged held turn the Robotarium-sized task is certified at h = 0.09 s (its
    largest certified period at ‖w‖∞ ≤ 0.02 was 0.061 s) with the certified peak inside the loop's
    box; a bang-bang run stays inside the certified ē, (v, ω) inside the box."""
    base = load_spec(builtin_spec_path("robotarium"))
    dist = dataclasses.replace(base.disturbance, kind="bang-bang", seed=1)
    spec = dataclasses.replace(base, disturbance=dist)
    task = as_task(spec)
    syn = synthesize(task, period=0.09, w_max=spec.disturbance.bound)
    assert syn.sampled.certified
    assert max(syn.sampled.u_peak) <= task.robot.loop_u_max
    result = simulate_robot(task, RobotController(syn.controller, task.robot))
    assert result.satisfied and result.metrics.between_samples == "proven"
    u = np.asarray(result.trajectory.u)
    assert np.all(np.abs(u[:, 0]) <= 0.2 + 1e-12) and np.all(np.abs(u[:, 1]) <= 3.6 + 1e-12)
    e = np.abs(np.asarray(result.trajectory.e, dtype=float))
    assert np.all(e <= np.array(syn.sampled.e_bar) + 1e-6)
