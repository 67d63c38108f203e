"""The double integrator through its output loop (docs/design.md §13): model, spec, tube, checks, CLI."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import casadi as ca
import numpy as np
import pytest

from stt_sym.errors import PlanError, SpecError
from stt_sym.synthesis.second_order import design_continuous, design_second_order
from stt_sym.task.spec import builtin_spec_path, load_spec, spec_from_dict
from stt_sym.task.task import as_task

REACH = builtin_spec_path("double_integrator_reach_avoid")
NARROW = builtin_spec_path("double_integrator_narrow_passage")


def task_dict(**over):
    d = {
        "t_c": 15.0,
        "x0": [1.0, 2.0, 0.0, 0.0],
        "initial": {"lo": [0.5, 1.5], "hi": [1.5, 2.5]},
        "target": {"lo": [7.0, 8.0], "hi": [8.0, 9.0]},
        "unsafe": [{"lo": [3.0, 4.0], "hi": [5.0, 6.0]}],
        "system": {"model": "double_integrator", "v_max": 1.0},
        "controller": {"u_max": 0.5, "period": 0.1},
        "disturbance": {"kind": "random", "bound": 0.05, "seed": 1},
    }
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(d.get(key), dict):
            d[key] = {**d[key], **value}
        else:
            d[key] = value
    return d


def run_cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "stt_sym.cli", *map(str, args)], capture_output=True, text=True
    )


def test_the_model_its_output_input_map_and_loop_bounds():
    task = as_task(spec_from_dict(task_dict(x0=[1.0, 2.0, 0.2, -0.1])))
    r = task.robot
    assert (r.n, r.m, r.lam, r.beta) == (4, 2, 0.1, 0.05)
    assert r.drift == pytest.approx(0.1 * 0.5 / 2 + 0.1 * 0.05)  # h u_max/2 + h w̄
    assert r.loop_u_max == pytest.approx(1.0 - 0.1 * 0.05)
    x = ca.DM([1.0, 2.0, 0.2, -0.1])
    assert np.allclose(ca.DM(r.output(x)).full().ravel(), [1.01, 1.995])
    assert np.allclose(ca.DM(r.to_input(x, ca.DM([0.3, 0.0]))).full().ravel(), [1.0, 1.0])
    # The output's task: x0 the output, T shrunk by ℓ = β v_max, the box grown by it, w̄ times β.
    s = task.spec
    assert np.allclose(s.x0, [1.01, 1.995])
    assert np.allclose(s.target.lo, [7.05, 8.05]) and np.allclose(s.unsafe[0].hi, [5.05, 6.05])
    assert s.disturbance.bound == pytest.approx(0.0025)
    assert s.tube.start_velocity == (0.2, -0.1) and s.tube.kind == "optimal"
    # The disturbance acts on the accelerations only.
    xd = ca.DM(r.xdot(x, ca.DM([0.0, 0.0]), ca.DM([9.0, 9.0, 0.5, 0.5]))).full().ravel()
    assert np.allclose(xd, [0.2, -0.1, 0.5, 0.5])


def test_the_tube_starts_at_the_robot_velocity_and_keeps_its_acceleration_bound():
    from stt_sym.synthesis.routes import build_tube, plan_for_kind
    from stt_sym.verify.kinematics import kinematics

    task = as_task(spec_from_dict(task_dict(x0=[1.0, 2.0, 0.3, 0.0])))
    spec = task.spec.for_sampled_design().with_options(max_speed=0.9, max_accel=0.27)
    tube = build_tube(plan_for_kind(spec, "optimal", system=task.system), "optimal")
    c = tube.centre
    assert np.allclose(c.evaluate(np.array([0.0]), 1)[0], [0.3, 0.0], atol=1e-6)
    acc = np.abs(c.evaluate(np.linspace(0, spec.t_c, 2001), 2)).max()
    assert acc <= 0.27 * (1 + 1e-6)
    assert float(np.max(kinematics(tube).cddot)) <= 0.27 * 1.01
    # Without the option the program is the first-order one, which starts at another speed.
    free = build_tube(plan_for_kind(task.spec.for_sampled_design(), "optimal", system=task.system), "optimal")
    assert np.abs(free.centre.evaluate(np.linspace(0, spec.t_c, 2001), 2)).max() > 0.2


@pytest.mark.parametrize("path", [REACH, NARROW], ids=["reach_avoid", "narrow_passage"])
def test_the_builtins_are_certified_with_every_bound_inside_its_box(path):
    d = design_second_order(load_spec(path))
    assert d.certified, d.reason
    chk = d.check
    assert max(chk.v_bound) <= 1.0 and max(chk.u_bound) <= 0.5
    assert all(o <= ell for o, ell in zip(chk.offset, chk.ell))
    assert max(d.synthesis.sampled.e_bar) < 1


def test_run_meets_the_task_and_every_measurement_is_inside_its_bound(tmp_path):
    r = run_cli("run", REACH, "--out", tmp_path / "o", "--quiet")
    assert r.returncode == 0, r.stderr
    data = json.loads((tmp_path / "o" / "result.json").read_text())
    assert data["satisfied"] and data["certificate_violated"] is None
    m, so = data["measured"], data["second_order"]
    assert all(a <= b for a, b in zip(m["velocity_samples"], so["v_bound"]))
    assert all(a <= b for a, b in zip(m["input_before_clip"], so["u_bound"]))
    assert all(a <= b for a, b in zip(m["offset"], so["offset_bound"]))
    header = (tmp_path / "o" / "trajectory.csv").read_text().splitlines()[0]
    assert header.startswith("t,q1,q2,dq1,dq2,u1,u2,e1,e2")
    assert (tmp_path / "o" / "plane.png").exists()


def test_the_worst_bias_stays_inside_the_certified_bounds():
    """A constant push on the accelerations at w̄ (and its mirror) in the held loop."""
    from stt_sym.control.robot import RobotController
    from stt_sym.sim.robot import simulate_robot
    from stt_sym.task.disturbances import disturbance_for

    spec = load_spec(REACH)
    d = design_second_order(spec)
    for kind in ("bias", "bang-bang"):
        dist = disturbance_for(dataclasses.replace(spec.disturbance, kind=kind, bound=0.05), 4, spec=None)
        ctrl = RobotController(d.synthesis.controller, d.robot)
        res = simulate_robot(d.task, ctrl, disturbance=dist)
        qd, u = res.trajectory.x[:, 2:], res.trajectory.u
        assert res.satisfied
        assert np.all(np.abs(qd).max(axis=0) <= np.asarray(d.check.v_bound))
        assert np.all(np.abs(u).max(axis=0) <= np.asarray(d.check.u_bound))
        assert np.all(np.abs(res.trajectory.e).max(axis=0) <= np.asarray(d.synthesis.sampled.e_bar))


def test_refusals_are_one_line():
    fast = spec_from_dict(task_dict(t_c=5.0))
    with pytest.raises(PlanError, match=r"v_max = 1 cannot cross 6.5 m by t_c = 5 s"):
        design_second_order(fast)
    tight = design_second_order(spec_from_dict(task_dict(t_c=10.0)))
    assert not tight.certified and "no minimum-effort tube" in tight.reason and "\n" not in tight.reason
    weak = spec_from_dict(task_dict(controller={"u_max": 0.04}))
    with pytest.raises(PlanError, match=r"u_max = 0.04 <= w̄ = 0.05"):
        design_second_order(weak)
    short = spec_from_dict(task_dict(t_c=7.0, system={"model": "double_integrator", "v_max": 2.0}))
    with pytest.raises(
        PlanError, match=r"u_max = 0\.5 cannot reach: 6\.5 m in 7 s needs a tube acceleration"
    ):
        design_second_order(short)
    d = task_dict()
    del d["controller"]["period"]
    continuous = spec_from_dict(d)
    with pytest.raises(SpecError, match=r"the held design needs a period"):
        design_second_order(continuous)
    # Without a period the continuous rate-loop design refuses the same reasons in one line.
    fast_c = dict(task_dict(t_c=5.0))
    del fast_c["controller"]["period"]
    with pytest.raises(PlanError, match=r"v_max = 1 cannot cross 6.5 m by t_c = 5 s"):
        design_continuous(spec_from_dict(fast_c))
    weak_c = task_dict(controller={"u_max": 0.04})
    weak_c["controller"].pop("period", None)
    with pytest.raises(PlanError, match=r"u_max = 0.04 <= w̄ = 0.05"):
        design_continuous(spec_from_dict(weak_c))


@pytest.mark.parametrize(
    "over, message",
    [
        ({"x0": [1.0, 2.0]}, r"x0: has 2 entries, expected 4 \(positions, then velocities\)"),
        (
            {"system": {"model": "double_integrator", "v_max": -1.0}},
            r"system.v_max=-1.0: expected a finite number > 0",
        ),
        (
            {"system": {"model": "integrator", "v_max": 1.0}},
            r"system.v_max: model 'integrator' has no velocities",
        ),
        ({"system": {"model": "double_integrator", "v_max": None}}, r"system.v_max: missing"),
        ({"x0": [1.0, 2.0, 1.5, 0.0]}, r"expected \|q'1\(0\)\| <= system.v_max=1"),
    ],
)
def test_bad_input_one_line(over, message):
    with pytest.raises(SpecError, match=message) as info:
        spec_from_dict(task_dict(**over))
    assert "\n" not in str(info.value)


@pytest.fixture
def two_entry_x0(tmp_path):
    text = REACH.read_text().replace("x0 = [1.0, 2.0, 0.0, 0.0]", "x0 = [1.0, 2.0]")
    p = tmp_path / "bad.toml"
    p.write_text(text)
    return p


def test_cli_refuses_in_one_line(tmp_path, two_entry_x0):
    out = tmp_path / "o"
    r = run_cli("run", two_entry_x0, "--out", out, "--quiet")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "x0: has 2 entries" in r.stderr
    assert not out.exists()
    for cmd in (
        ("compare", REACH, "--methods", "stt-optimal", "--out", out),  # not at the task's own period
        ("codegen", two_entry_x0, "--out", out),
    ):  # codegen: exported elsewhere
        r = run_cli(*cmd)
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert not out.exists()
    r = run_cli("check", REACH)
    assert r.returncode == 0 and "second-order checks: proven" in r.stdout
