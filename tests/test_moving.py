"""Round and moving obstacles end to end: plans, tubes, certificates, runs, the CLI."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import tomllib

import numpy as np
import pytest
from PIL import Image

from stt_sym import PlanError, simulate, synthesize
from stt_sym.errors import SpecError
from stt_sym.export import codegen
from stt_sym.plan.bounds import effort_lower_bound
from stt_sym.study import plotting
from stt_sym.synthesis.routes import build_tube, plan_for, plan_for_kind
from stt_sym.task.obstacles import Obstacle
from stt_sym.task.spec import builtin_spec_path, load_spec, spec_from_dict

GAP = """
name = "disk_gap"
t_c = 10.0
x0 = [0.25, 0.25, 0.0]
[initial]
lo = [0.0, 0.0, -0.5]
hi = [0.5, 0.5, 0.5]
[target]
lo = [2.5, 2.5, -0.5]
hi = [3.0, 3.0, 0.5]
[tube]
delta = 1.0
delta_t = 0.2
[[unsafe]]
shape = "disk"
center = [0.9, 2.0]
radius = 0.38
[[unsafe]]
shape = "disk"
center = [2.1, 1.0]
radius = 0.38
[[unsafe]]
lo = [-100.0, 2.0, -inf]
hi = [0.9, 2.3, inf]
[[unsafe]]
lo = [2.1, 0.6, -inf]
hi = [100.0, 0.9, inf]
"""


def _gap(boxes: bool):
    text = GAP
    if boxes:  # each disk replaced by its bounding box
        text = text.replace(
            'shape = "disk"\ncenter = [0.9, 2.0]\nradius = 0.38',
            "lo = [0.52, 1.62, -inf]\nhi = [1.28, 2.38, inf]",
        )
        text = text.replace(
            'shape = "disk"\ncenter = [2.1, 1.0]\nradius = 0.38',
            "lo = [1.72, 0.62, -inf]\nhi = [2.48, 1.38, inf]",
        )
    return spec_from_dict(tomllib.loads(text))


@pytest.mark.slow
def test_disks_leave_a_gap_that_their_bounding_boxes_close():
    balls, boxes = _gap(False), _gap(True)
    assert [u.shape for u in balls.unsafe] == ["disk", "disk", "box", "box"]
    # A tube of width w does not pass between the boxes (the optimal one with a constant width); the
    # optimal tube of variable width narrows to r_min = w/4 there and passes.
    constant = boxes.with_options(width="constant")
    for spec, kind in ((constant, "optimal"), (boxes, "closed-form"), (boxes, "smooth")):
        with pytest.raises(PlanError):
            build_tube(plan_for_kind(spec, kind), kind)
    assert build_tube(plan_for_kind(boxes, "optimal"), "optimal").certificate.certified
    syn = synthesize(balls, kind="optimal")
    assert syn.certificate.certified, syn.certificate.summary()
    res = simulate(balls, syn.controller)
    assert res.satisfied and res.metrics.min_clearance > 0
    # The detour tubes see each disk as its box: no plan for them either.
    with pytest.raises(PlanError):
        build_tube(plan_for_kind(balls, "closed-form"), "closed-form")


@pytest.mark.slow
def test_a_disk_crossing_the_route_is_passed_in_time_by_the_optimal_tube(tmp_path):
    spec = load_spec(builtin_spec_path("crossing_disk"))
    assert spec.unsafe[0].moving
    syn = synthesize(spec, kind="optimal")
    cond = syn.certificate.condition("(iii)")
    assert syn.certificate.certified and "after (moving U)" in cond.description
    res = simulate(spec, syn.controller)
    assert res.satisfied and res.metrics.min_clearance > 0
    # Figures: the plane with the disk's path, the space-time bands, an animation of the run.
    plotting.save(plotting.plot_plane(spec, [res]), tmp_path / "plane")
    plotting.save(plotting.plot_dimensions(spec, res), tmp_path / "dims")
    plotting.animate_run(spec, res, tmp_path / "run.gif", frames=6)
    with Image.open(tmp_path / "run.gif") as gif:
        assert gif.n_frames == 6
    # The crossing disk sweeps the straight route: the detour tubes refuse it with one line.
    for kind in ("closed-form", "smooth", "circumvent"):
        with pytest.raises(PlanError, match=r"U1 moves .*--tube optimal"):
            build_tube(plan_for(spec), kind)
    assert "U1: moving where no detour hold clears" in plan_for(spec).table()


def test_cli_names_the_moving_obstacle_and_the_tube_that_handles_it(tmp_path):
    run = subprocess.run(
        [sys.executable, "-m", "stt_sym.cli", "check", "crossing_disk", "--tube", "closed-form"],
        capture_output=True,
        text=True,
    )
    assert run.returncode == 1, run.stderr
    lines = [ln for ln in run.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "U1 moves" in lines[0] and "--tube optimal" in lines[0]


def test_the_effort_bound_says_how_it_treats_disks_and_moving_obstacles():
    b = effort_lower_bound(load_spec(builtin_spec_path("crossing_disk")))
    assert "1 moving obstacle(s) ignored" in b.reason and b.valid
    d = effort_lower_bound(load_spec(builtin_spec_path("disk_field")))
    assert "4 static disk(s) as their inscribed squares" in d.reason


def _random_moving_task(rng):
    """A 3-D omni task in a 3 m arena with 1-2 disks or boxes moving across the diagonal."""
    unsafe = []
    for _ in range(int(rng.integers(1, 3))):
        start = rng.uniform([0.9, 0.9], [2.1, 2.1])
        v = rng.uniform(-0.3, 0.3, 2)
        if rng.random() < 0.5:
            unsafe.append(
                Obstacle("disk", center=tuple(start), radius=float(rng.uniform(0.15, 0.3)), velocity=tuple(v))
            )
        else:
            half = rng.uniform(0.1, 0.25, 2)
            path = ((0.0, 0.0, 0.0, 0.0), (float(rng.uniform(3, 8)), *(v * 5.0), 0.0))
            lo, hi = (*(start - half), -np.inf), (*(start + half), np.inf)
            unsafe.append(Obstacle("box", lo, hi, path=path))
    spec = spec_from_dict(tomllib.loads(GAP.split("[[unsafe]]")[0]))
    return dataclasses.replace(spec, unsafe=tuple(unsafe), name="random_moving")


def _certified_tubes_keep_off_moving_obstacles(draws: frozenset[int]) -> int:
    """Dense sampling in time: every certified tube of the draws ``draws`` (0-based) of seed 7 keeps
    off every moving obstacle to the run's end; returns how many were certified. The other draws
    are made all the same (the generator's state), just not synthesised."""
    rng = np.random.default_rng(7)
    certified = 0
    for k in range(max(draws) + 1):
        try:
            spec = _random_moving_task(rng)
        except SpecError:  # a draw whose obstacle meets S at 0 or T at t_c is not a task
            continue
        if k not in draws:
            continue
        try:
            tube = build_tube(plan_for_kind(spec, "optimal"), "optimal")
        except PlanError:
            continue
        certified += 1
        t_end = spec.simulation.horizon * spec.t_c
        ts = np.linspace(0.0, t_end, 40001)
        smp = tube.sample(np.minimum(ts, spec.t_c))  # the tube is Γ(t_c) after t_c
        for u in spec.unsafe:
            sep = u.separation(smp.lower, smp.upper, ts, ts)
            assert sep.min() > 0, (u.describe(), float(sep.min()), float(ts[np.argmin(sep)]))
    return certified


#: Draws of the quick test: the cheapest certified one, one refused, one not a task (measured).
QUICK_DRAWS = frozenset({0, 1, 8})


def test_property_no_certified_tube_meets_a_moving_obstacle():
    """The property on draws 1, 2 and 9 of the 12 of seed 7 (measured: one refused, one not a task,
    one certified); the other 9 are ``slow`` (the next test). Each moving-obstacle search solves
    and certifies up to five timed routes (3-10 s a draw)."""
    assert _certified_tubes_keep_off_moving_obstacles(QUICK_DRAWS) >= 1  # exercised, not vacuous


@pytest.mark.slow
def test_property_no_certified_tube_meets_a_moving_obstacle_on_the_other_draws():
    """The other 9 draws of seed 7 (measured: all certified); with the test above, all 12."""
    assert _certified_tubes_keep_off_moving_obstacles(frozenset(range(12)) - QUICK_DRAWS) >= 4


@pytest.mark.skipif(codegen.compiler_on_path() is None, reason="no C compiler")
def test_the_c_closed_loop_judges_collisions_with_the_moving_disk_where_it_is(tmp_path):
    spec = load_spec(builtin_spec_path("crossing_disk"))
    # The tick's law designed for its period: the tube narrows to r_min = w/4 at the disk, where the
    # paper law's gain 4κ/r² at κ = 1 needs a faster tick than 0.02 s.
    syn = synthesize(spec, kind="optimal", period=0.02)
    code = codegen.compile_code(codegen.generate(syn, tmp_path, step=0.02))
    clearance = codegen.load_library(code.library)["clearance"]
    rng = np.random.default_rng(3)
    for _ in range(50):  # the exported distance is the obstacle model's, moving disk included
        t, x = float(rng.uniform(0, 11)), rng.uniform([0, 0, -0.5], [3, 3, 0.5])
        assert float(clearance(t, x)) == pytest.approx(float(spec.unsafe[0].distance(x, t)), abs=1e-12)
    # The route crosses where the disk passes later: judged at each time, not by the swept box.
    rc, report = codegen.run_closed_loop(code)
    assert rc == 0 and report["satisfied"] and not report["collided"]


def test_a_refusal_names_the_moving_disk_that_sweeps_the_target_after_the_deadline():
    # A disk of radius 1 crosses T from t ≈ 20.2 s (after t_c = 20 s, inside the run to 22 s):
    # the tube cannot stay there; every route's QP is infeasible, and the line names the disk.
    from stt_sym.task.spec import spec_from_dict

    spec = spec_from_dict(
        {
            "t_c": 20.0,
            "initial": {"lo": [0.0, 0.0], "hi": [1.0, 1.0]},
            "target": {"lo": [9.0, 9.0], "hi": [10.0, 10.0]},
            "unsafe": [{"shape": "disk", "center": [31.2, 9.5], "radius": 1.0, "velocity": [-1.0, 0.0]}],
        }
    )
    with pytest.raises(PlanError, match=r"U1 meets T from t ≈ 20\.2 s, where the tube must stay"):
        synthesize(spec, kind="optimal", check=False)


def test_the_moving_arena_task_file_is_the_benchmark_arena():
    """docs/four_moving_disks.toml, the file the verdict's moving-arena table is run on, states the
    same task as the benchmark's arena (sets, deadline, disks and their motion, tube timing)."""
    from pathlib import Path

    from stt_sym.bench.moving import arena

    path = Path(__file__).resolve().parents[1] / "docs" / "four_moving_disks.toml"
    a, b = load_spec(path), arena()
    assert (a.t_c, a.x0, a.initial, a.target, a.unsafe) == (b.t_c, b.x0, b.initial, b.target, b.unsafe)
    assert (a.system.model, a.tube.delta, a.tube.delta_t) == (b.system.model, b.tube.delta, b.tube.delta_t)
