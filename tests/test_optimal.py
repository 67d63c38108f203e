"""The minimum-effort tube: certified, near the effort lower bound, deterministic, exported, refused."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from stt_sym import PlanError, STTController, plan_for, simulate, synthesize
from stt_sym.errors import SpecError
from stt_sym.export import codegen
from stt_sym.export.derivatives import check_derivatives
from stt_sym.plan.bounds import effort_lower_bound, shortest_path_to_box
from stt_sym.plan.detours import Plan
from stt_sym.synthesis.routes import build_tube, optimal_tube, plan_for_kind
from stt_sym.task.spec import (
    Box,
    Spec,
    SystemSettings,
    TubeSettings,
    builtin_spec_path,
    builtin_specs,
    load_spec,
)
from stt_sym.task.task import as_task
from stt_sym.tubes.optimal import OptimalTube, centre_effort_floor
from stt_sym.verify.certify import certify

#: Every built-in task; the one with a moving disk is ``slow`` (its minimum-effort search solves and
#: certifies five timed routes, 12 s; the quick moving-obstacle tests are in tests/test_moving.py).
# The first-order tasks (a robot task's design problem is its output's: tests/test_unicycle.py).
FIRST_ORDER = [n for n in builtin_specs() if not load_spec(builtin_spec_path(n)).system.robot]
BUILTINS = [pytest.param(n, marks=pytest.mark.slow) if n == "crossing_disk" else n for n in FIRST_ORDER]


@pytest.fixture(scope="module")
def case_tube(safe_plan):
    return optimal_tube(safe_plan)


@pytest.fixture(scope="module")
def case_run(case_tube, paper_spec):
    """The nominal closed loop on the minimum-effort tube (its proof between samples is the costly
    part), shared by the tests that need it."""
    ctrl = STTController(case_tube, kappa=paper_spec.controller.kappa, e_max=paper_spec.controller.e_max)
    return simulate(paper_spec, ctrl)


def _centre_path_effort(spec: Spec) -> float:
    """ℓ²/t_c of the shortest centre path, recomputed here from the inflated boxes directly.

    Every tube of half-width r(t) ≥ r_min that keeps d_U has its centre outside the obstacles
    inflated by r_min + d_U and ends within d_T - r_min of η, so ∫‖ċ‖² ≥ ℓ²/t_c (Cauchy–Schwarz):
    the least effort such a tube can have.
    """
    r = spec.half_width_range[0]
    obstacles = [
        (lo[:2] - r[:2] - spec.tube.d_u, hi[:2] + r[:2] + spec.tube.d_u) for lo, hi in spec.obstacle_boxes
    ]
    slack = spec.d_t[:2] - r[:2]
    length, _ = shortest_path_to_box(spec.x0_array[:2], spec.eta[:2] - slack, spec.eta[:2] + slack, obstacles)
    # r_min is at most w/2 shrunk by 1e-9 relative (rounding guard): ℓ moves by less than that.
    assert length**2 / spec.t_c == pytest.approx(centre_effort_floor(plan_for(spec)), rel=1e-8)
    return length**2 / spec.t_c


@pytest.mark.parametrize("name", BUILTINS)
def test_certified_on_every_builtin_task(name):
    spec = load_spec(builtin_spec_path(name))
    tube = build_tube(plan_for(spec), "optimal")
    assert isinstance(tube, OptimalTube) and tube.kind == "optimal" and tube.nz == 0
    assert tube.certificate.certified, tube.certificate.summary()
    # The stored certificate is the certifier's verdict on this very tube.
    assert certify(tube).certified


def test_case_study_effort_is_within_the_stated_ratio_of_the_lower_bound(case_tube, case_run, paper_spec):
    bound = effort_lower_bound(paper_spec)
    centre = case_tube.centre.effort
    floor = _centre_path_effort(paper_spec)
    # Lower bounds first: no tube of half-width ≥ r_min can beat ℓ²/t_c, no run at all L*²/t_c.
    assert bound.effort <= floor <= centre
    # The stated goal: nominal effort ≤ 1.2 L*²/t_c on the case study (1.10 measured; 1.16 with
    # the constant width).
    assert centre / bound.effort <= 1.2
    res = case_run
    assert res.satisfied
    # The closed loop tracks the centre with gain 4κ/r² (≥ 79 s⁻¹ here): its effort is the
    # centre's up to the lag transients, well within 1 %.
    assert res.metrics.effort_l2 == pytest.approx(centre, rel=1e-2)
    assert res.metrics.effort_l2 / bound.effort <= 1.2


@pytest.mark.slow
def test_lower_bound_is_below_every_method_nominal_effort(paper_spec, safe_plan, case_tube, case_run):
    bound = effort_lower_bound(paper_spec)
    assert bound.valid
    optimal = synthesize(paper_spec, kind="optimal", plan=safe_plan, check=False).controller
    # The synthesised controller is the one of case_run: the same tube (cached), κ and ē.
    assert optimal.tube.centre is case_tube.centre
    assert (optimal.kappa, optimal.e_max) == (paper_spec.controller.kappa, paper_spec.controller.e_max)
    runs = {"optimal": case_run}
    for kind in ("closed-form", "circumvent"):
        syn = synthesize(paper_spec, kind=kind, plan=safe_plan, check=False)
        runs[kind] = simulate(paper_spec, syn.controller)
    for kind, res in runs.items():
        assert res.satisfied, kind
        assert bound.effort <= res.metrics.effort_l2, kind


def test_deterministic(safe_plan, case_tube):
    again = optimal_tube(safe_plan, use_cache=False)
    assert np.array_equal(again.centre.points, case_tube.centre.points)
    assert again.centre.effort == case_tube.centre.effort


def test_warm_start_reproduces_the_solution(safe_plan, case_tube):
    warm = optimal_tube(safe_plan, warm_start=case_tube, use_cache=False)
    assert warm.certificate.certified and warm.centre.route == "warm start"
    # Same convex QP, same separating choice: the same optimum to the solver's tolerance.
    assert np.abs(warm.centre.points - case_tube.centre.points).max() <= 1e-6


def test_tube_holds_in_the_target_after_t_c_and_is_c2(case_tube, paper_spec):
    t_c = paper_spec.t_c
    s = case_tube.sample(np.array([t_c, t_c + 1.0, 10 * t_c]))
    assert np.array_equal(s.lower[0], s.lower[1]) and np.array_equal(s.lower[0], s.lower[2])
    assert np.all(s.dlower == 0) and np.all(s.ddlower == 0)
    assert np.all(s.lower[0] >= paper_spec.target.lo_array) and np.all(
        s.upper[0] <= paper_spec.target.hi_array
    )
    # C² at every knot: left and right limits of γ, γ̇, γ̈ agree to rounding.
    knots = case_tube.feature_times()
    assert knots[0] == 0.0 and knots[-1] == t_c
    eps = 1e-9
    left, right = case_tube.sample(knots[1:-1] - eps), case_tube.sample(knots[1:-1] + eps)
    scale = np.abs(right.ddlower).max()
    assert np.abs(left.ddlower - right.ddlower).max() <= 1e-6 * scale  # c''' bounded: jump ~ eps
    assert np.abs(left.dlower - right.dlower).max() <= 1e-8
    # x0 is the centre of Γ(0).
    s0 = case_tube.sample(np.array([0.0]))
    assert np.allclose(0.5 * (s0.lower[0] + s0.upper[0]), paper_spec.x0_array, atol=1e-12)


def test_peak_speed_is_far_below_the_closed_form_tube(case_tube, safe_plan):
    ts = np.linspace(0, case_tube.t_c, 8001)
    opt = np.linalg.norm(case_tube.centre.evaluate(ts, 1), axis=1).max()  # the centre's speed
    cf = np.linalg.norm(build_tube(safe_plan, "closed-form").sample(ts).dlower, axis=1).max()
    # Constant-speed travel: peak speed near ℓ / t_c, not the closed-form tube's sprints.
    floor = math.sqrt(_centre_path_effort(safe_plan.spec) * case_tube.t_c) / case_tube.t_c
    assert floor <= opt * (1 + 1e-9) and opt <= 1.5 * floor
    assert opt < cf / 5


def test_max_speed_is_kept(paper_spec):
    # ℓ/t_c is the least possible peak speed; ask for 20 % above it.
    floor = math.sqrt(_centre_path_effort(paper_spec) * paper_spec.t_c) / paper_spec.t_c
    spec = paper_spec.with_options(max_speed=1.2 * floor)
    tube = optimal_tube(plan_for(spec))
    ts = np.linspace(0, spec.t_c, 16001)
    s = tube.sample(ts)
    # The centre (γ_L + γ_U)/2, from the tube's expression: its speed, the convex hull of the
    # derivative's control points, holds the bound everywhere, to rounding.
    centre = 0.5 * (s.lower + s.upper)
    assert np.allclose(centre, tube.centre.evaluate(ts), rtol=0, atol=1e-12)
    assert np.abs(tube.centre.evaluate(ts, 1)).max() <= spec.tube.max_speed * (1 + 1e-9)
    assert np.abs(np.diff(centre, axis=0)).max() <= spec.tube.max_speed * (ts[1] - ts[0]) * (1 + 1e-9)
    assert tube.certificate.certified


def test_refuses_with_a_reason_when_the_speed_bound_makes_it_impossible(paper_spec):
    # 80 s × 0.05 m/s = 4 m < the 10.89 m from x0 to the nearest final centre in x1 (11.25 - d_T + r_min).
    spec = paper_spec.with_options(max_speed=0.05)
    with pytest.raises(PlanError, match=r"tube\.max_speed=0\.05: .* expected at least 0\.1361"):
        optimal_tube(plan_for(spec))
    # Fast enough for the distance per dimension, too slow for the detour: the QP refuses.
    spec = paper_spec.with_options(max_speed=0.14)
    with pytest.raises(PlanError, match=r"optimal.*no certified") as err:
        optimal_tube(plan_for(spec))
    assert "\n" not in str(err.value) and "QP" in str(err.value)


def _slit_plan(**tube):
    # A wall with a 0.6 m slit; only the slit leads to T. w = 0.9 m, d_U = 0.05 m.
    spec = Spec(
        t_c=30.0,
        initial=Box((0, 0), (1, 1)),
        target=Box((9, 0), (10, 1)),
        unsafe=(Box((4, -np.inf), (5, 0.2), allow_inf=True), Box((4, 0.8), (5, np.inf), allow_inf=True)),
        system=SystemSettings("integrator"),
        tube=TubeSettings(**tube),
    )
    try:
        return plan_for(spec)
    except PlanError:  # the planner refuses too; the optimal tube must decide on its own
        return Plan(
            spec, "safe", 4.0, tuple(spec.s_hat_lo), tuple(spec.t_hat_lo), tuple(spec.width), (), (), 0.0, 0,
            system=as_task(spec).system,
        )  # fmt: skip


@pytest.mark.parametrize("tube", [{"width": "constant"}, {"min_half_width": 0.3}])
def test_refuses_when_the_tube_does_not_fit_through_the_gap(tube):
    # 2 r_min + 2 d_U = 1.0 m (constant) or 0.7 m (r_min = 0.3) > 0.6 m: no tube fits.
    with pytest.raises(PlanError, match=r"optimal.*no certified"):
        optimal_tube(_slit_plan(**tube))


def test_variable_width_narrows_through_the_gap_and_widens_beyond_it():
    # r_min = w/4 = 0.225: 2 r_min + 2 d_U = 0.55 m < 0.6 m. The tube narrows in the slit (x1 in
    # [4, 5]) to at most 0.25 in x2 and is wider on either side of it.
    tube = optimal_tube(_slit_plan())
    assert tube.certificate.certified, tube.certificate.summary()
    ts = np.linspace(0.0, tube.t_c, 3001)
    c, r = tube.centre.evaluate(ts), tube.centre.evaluate(ts, which="half-width")
    in_slit = (c[:, 0] + r[:, 0] > 4.0) & (c[:, 0] - r[:, 0] < 5.0)
    assert in_slit.any() and r[in_slit, 1].max() <= 0.25 + 1e-9
    assert r[~in_slit, 1].max() > 0.3
    assert np.all(c[in_slit, 1] - r[in_slit, 1] >= 0.25 - 1e-9)
    assert np.all(c[in_slit, 1] + r[in_slit, 1] <= 0.75 + 1e-9)


def test_a_sampled_design_takes_the_variable_width_where_the_constant_width_has_no_room():
    # width auto is the constant w/2 at a control period; through the 0.6 m slit only the variable
    # width fits, so the design falls back to it, says so, and the held loop is certified and met.
    spec = _slit_plan().spec
    assert spec.tube.width == "auto"
    with pytest.raises(PlanError, match=r"optimal.*no certified"):
        synthesize(spec.with_options(width="constant"), period=0.1)
    syn = synthesize(spec, period=0.1)
    assert syn.tube.plan.spec.tube.width == "variable"
    assert any("constant width w/2 leaves the minimum-effort tube no room" in n for n in syn.notes)
    assert syn.sampled.certified, syn.sampled.reason
    run = simulate(spec, syn.controller, sampled=True)
    assert run.metrics.satisfied and run.metrics.inside_tube, run.metrics


@pytest.mark.parametrize("value", [0, -1.0, float("nan"), "fast", True])
def test_max_speed_validation(value):
    with pytest.raises(SpecError, match=r"tube\.max_speed"):
        TubeSettings(max_speed=value)


def test_max_speed_accepts_inf_and_toml(tmp_path):
    assert TubeSettings().max_speed == math.inf
    text = builtin_spec_path("figure1").read_text().replace("[tube]", "[tube]\nmax_speed = 0.5")
    (tmp_path / "t.toml").write_text(text)
    assert load_spec(tmp_path / "t.toml").tube.max_speed == 0.5
    bad = text.replace("max_speed = 0.5", "max_speed = -2")
    (tmp_path / "b.toml").write_text(bad)
    with pytest.raises(SpecError, match=r"tube\.max_speed=-2"):
        load_spec(tmp_path / "b.toml")


@pytest.mark.parametrize("name", BUILTINS)
def test_derivative_checks_pass(name):
    syn = synthesize(load_spec(builtin_spec_path(name)), kind="optimal", check=False)
    report = check_derivatives(syn, points=60)
    assert report.passed, report.summary()


@pytest.mark.skipif(codegen.compiler_on_path() is None, reason="no C compiler")
def test_c_export_parity(tmp_path):
    # figure1 (2-D, fewer segments) keeps the generated file small; the expression is the same kind.
    spec = load_spec(builtin_spec_path("figure1"))
    syn = synthesize(spec, kind="optimal")
    code = codegen.compile_code(codegen.generate(syn, tmp_path, step=0.01))
    ext = codegen.load_library(code.library)
    py = codegen.export_functions(syn)
    rng = np.random.default_rng(0)
    n = 5000
    ts = np.sort(rng.uniform(0, 1.1 * spec.t_c, n))
    zs = np.zeros((0, n))
    lo, up = (np.asarray(a.full()).T for a in syn.tube.bounds.map(n)(ts[None, :], zs))
    xs = 0.5 * (lo + up) + 0.5 * (up - lo) * rng.uniform(-3, 3, size=lo.shape)
    for name, args in (
        ("controller", (ts[None, :], xs.T, zs)),
        ("tube", (ts[None, :], zs)),
        ("jacobians", (ts[None, :], xs.T, zs)),
    ):
        for a, b in zip(ext[name].map(n)(*args), py[f"sttgen_{name}"].map(n)(*args)):
            a, b = np.asarray(a), np.asarray(b)
            # Same expression graph, same libm: agreement to rounding of the operation order.
            err = np.abs(a - b) / np.maximum(np.abs(b), 1e-300)
            assert np.all(np.isfinite(a)) and float(err.max(initial=0.0)) <= 1e-12, name
    rc, report = codegen.run_closed_loop(code)
    assert rc == 0 and report["satisfied"] and report["inside_tube"]


def test_certified_with_x0_off_centre_where_gamma0_touches_the_initial_set(paper_spec):
    # d_S < d_T in x1 and x3: r = d_S there, Γ(0) shares a face with S; still Γ(0) ⊂ S.
    spec = dataclasses.replace(paper_spec, x0=(0.15, 0.3, -0.3))
    tube = optimal_tube(plan_for(spec))
    assert tube.certificate.certified, tube.certificate.summary()
    s0 = tube.sample(np.array([0.0]))
    assert np.all(s0.lower[0] >= spec.initial.lo_array) and np.all(s0.upper[0] <= spec.initial.hi_array)
    assert np.all(s0.lower[0] < spec.x0_array) and np.all(spec.x0_array < s0.upper[0])


def test_random_tasks_certified_and_between_the_bounds():
    from stt_sym.bench.optimal import random_tasks

    for spec in random_tasks(3):
        tube = optimal_tube(plan_for(spec))
        assert tube.certificate.certified, (spec.name, tube.certificate.summary())
        bound, floor = effort_lower_bound(spec).effort, centre_effort_floor(plan_for(spec))
        assert bound <= floor <= tube.centre.effort
        # The point of the tube: far cheaper than the closed-form tube's centre, ∫‖γ̇‖² of the same width.
        cf = build_tube(plan_for(spec), "closed-form").sample(np.linspace(0, spec.t_c, 20001))
        assert tube.centre.effort < np.trapezoid(np.sum(cf.dlower**2, axis=1), cf.t), spec.name
        # The stated goal, ≤ 1.2 L*²/t_c (1.08-1.09 measured; 1.14-1.56 with the constant width).
        assert tube.centre.effort / bound <= 1.2, spec.name


def test_figure1_nominal_effort_within_1_2_of_the_bound_where_the_constant_width_needs_1_33():
    spec = load_spec(builtin_spec_path("figure1"))
    bound = effort_lower_bound(spec).effort
    variable = optimal_tube(plan_for(spec))
    constant = optimal_tube(plan_for(spec.with_options(width="constant")))
    assert variable.certificate.certified and constant.certificate.certified
    ratio_c = constant.centre.effort / bound
    assert 1.3 <= ratio_c <= 1.35  # the price of keeping w/2 + d_U from the corner throughout
    res = simulate(spec, STTController(variable, kappa=spec.controller.kappa))
    assert res.satisfied
    assert res.metrics.effort_l2 / bound <= 1.2 and variable.centre.effort / bound <= 1.2
    # The reward's price is bounded by α L*²/t_c over the least effort of a tube with r ≥ r_min.
    assert variable.centre.effort <= centre_effort_floor(variable.plan) * 1.05 + 0.05 * bound


def _dense(tube, points=200_001):
    """A dense grid of [0, t_c] plus both sides of every knot, and the bounds on it from the NumPy
    spline (``centre.evaluate``), with the indices of the points where the CasADi expression is
    compared with it: every 10th point and every knot side (the mapped CasADi call costs ~30 µs a
    point, the spline 0.5 µs)."""
    spec = tube.plan.spec
    knots = tube.feature_times()
    sides = np.concatenate([k + np.array([-1e-9, 0.0, 1e-9]) for k in knots])
    ts = np.unique(np.clip(np.concatenate([np.linspace(0.0, spec.t_c, points), sides]), 0.0, spec.t_c))
    c, r = tube.centre.evaluate(ts), tube.centre.evaluate(ts, which="half-width")
    at_knot = np.isin(ts, np.clip(sides, 0.0, spec.t_c))
    check = np.flatnonzero(at_knot | (np.arange(ts.size) % 10 == 0))
    return ts, c - r, c + r, check


@pytest.mark.parametrize("name", BUILTINS)
def test_dense_sampling_the_variable_width_tube_keeps_d_u_fits_s_and_holds_in_t(name):
    """The tube's properties on 200 001 points of [0, t_c] and both sides of every knot; the CasADi
    expression (what the controller and the certificate use) equals the NumPy spline to 1e-12 on
    every knot side and every 10th of those points (20 001 of them)."""
    spec = load_spec(builtin_spec_path(name))
    tube = build_tube(plan_for_kind(spec, "optimal"), "optimal")
    assert spec.tube.width == "auto"  # the default: variable in continuous time
    ts, lo, up, check = _dense(tube)
    assert check.size > 20_000
    r = 0.5 * (up - lo)
    r_min, r_max = spec.half_width_range
    # Half-widths within [r_min, r_max] (r_min may be the guarded w/2), never below r_min.
    assert np.all(r >= r_min * (1 - 1e-8)) and np.all(r <= np.maximum(r_max, r_min) * (1 + 1e-9))
    assert np.any(r.max(axis=0) > r.min(axis=0) + 1e-3)  # the width does vary
    # Every obstacle at least d_U away at every sampled time (the program's margin), and after t_c
    # over the whole run (the tube is at rest there).
    for u in spec.unsafe:
        assert float(u.separation(lo, up, ts, ts).min()) >= spec.tube.d_u * (1 - 1e-6), (name, u.name)
        stay = np.linspace(spec.t_c, spec.t_end, 2001)
        k = stay.size
        sep = u.separation(np.tile(lo[-1], (k, 1)), np.tile(up[-1], (k, 1)), stay, stay)
        assert float(sep.min()) >= spec.tube.d_u * (1 - 1e-6), (name, u.name)
    # Γ(0) ⊂ Ŝ ⊂ S with x0 its centre; Γ(t) = Γ(t_c) ⊂ T̂ ⊂ T for t ≥ t_c.
    assert np.all(lo[0] >= spec.s_hat_lo) and np.all(up[0] <= spec.x0_array + spec.d_s)
    assert np.allclose(0.5 * (lo[0] + up[0]), spec.x0_array, rtol=0, atol=1e-12)
    after = np.array([spec.t_c, 1.5 * spec.t_c, spec.t_end, 1e6 * spec.t_c])
    a_lo, a_up = (
        np.asarray(v.full()).T for v in tube.bounds.map(after.size)(after[None, :], np.zeros((0, 4)))
    )
    assert np.all(a_lo == a_lo[0]) and np.all(a_up == a_up[0])
    assert np.all(a_lo[0] >= spec.t_hat_lo) and np.all(a_up[0] <= spec.eta + spec.d_t)
    # The CasADi expression is the NumPy spline: the same tube.
    tc = ts[check]
    x_lo, x_up = (
        np.asarray(a.full()).T for a in tube.bounds.map(tc.size)(tc[None, :], np.zeros((0, tc.size)))
    )
    assert np.allclose(x_lo, lo[check], rtol=0, atol=1e-12) and np.allclose(
        x_up, up[check], rtol=0, atol=1e-12
    )


def test_case_study_half_width_narrows_at_the_corners_and_widens_in_the_open(case_tube, paper_spec):
    # w/2 = (0.225, 0.225, 0.45); r_min = w/4, r_max = w. In the plane the tube passes the corners of
    # U1-U3 at r_min and is up to the cap wide between them.
    ts = np.linspace(0, paper_spec.t_c, 8001)
    r = case_tube.centre.evaluate(ts, which="half-width")
    half = 0.5 * paper_spec.width
    assert np.allclose(r.min(axis=0)[:2], 0.5 * half[:2], rtol=1e-6)
    assert np.all(r.max(axis=0) > 1.5 * half)
    assert "half-width r(t) from" in case_tube.describe()


def test_constant_width_is_the_tube_of_half_width_w_over_2(safe_plan, paper_spec):
    spec = paper_spec.with_options(width="constant")
    tube = optimal_tube(plan_for(spec))
    assert tube.certificate.certified
    lo, hi = tube.centre.half_width_range
    assert np.array_equal(lo, hi) and np.allclose(lo, 0.5 * spec.width, rtol=1e-8)
    assert tube.centre.effort / effort_lower_bound(spec).effort == pytest.approx(1.16, abs=0.01)
    assert len(tube._moving) == 2  # x1, x2 of the centre: r and the heading are constants


def test_max_width_rate_is_kept(paper_spec):
    spec = paper_spec.with_options(max_width_rate=0.01)
    tube = optimal_tube(plan_for(spec))
    assert tube.certificate.certified
    ts = np.linspace(0, spec.t_c, 16001)
    rdot = tube.centre.evaluate(ts, 1, which="half-width")
    assert np.abs(rdot).max() <= 0.01 * (1 + 1e-9)
    free = optimal_tube(plan_for(paper_spec)).centre.evaluate(ts, 1, which="half-width")
    assert np.abs(free).max() > 0.02  # the bound acts


def test_min_half_width_is_a_synthesis_parameter_and_part_of_the_cache_key(safe_plan, case_tube):
    from stt_sym.synthesis import routes

    wide = optimal_tube(safe_plan, min_half_width=0.2)
    assert wide.plan.spec.tube.min_half_width == 0.2
    least = wide.centre.half_width_range[0]
    assert np.allclose(least[:2], 0.2, rtol=1e-9) and least[2] >= 0.2  # the heading meets no corner
    assert wide.centre is not case_tube.centre
    assert optimal_tube(safe_plan, min_half_width=0.2).centre is wide.centre  # a hit
    assert optimal_tube(safe_plan).centre is case_tube.centre
    # The same through the spec; the plan (detours) does not depend on it: for the same system
    # it is the memoised one, stated for this spec.
    spec = safe_plan.spec.with_options(min_half_width=0.2)
    plan = plan_for(spec, system=safe_plan.system)
    assert plan.spec == spec and plan.detours == safe_plan.detours
    key = routes._plan_key(safe_plan.spec, plan.rule, plan.system)
    assert routes._plan_key(spec, plan.rule, plan.system) == key
    assert optimal_tube(plan).centre is wide.centre
    # A narrower tube costs less effort at the corners: the larger r_min, the larger the effort.
    assert case_tube.centre.effort < wide.centre.effort
    with pytest.raises(SpecError, match=r"tube\.min_half_width=0\.3 in x1: expected at most w/2 = 0\.225"):
        optimal_tube(safe_plan, min_half_width=0.3)


@pytest.mark.parametrize(
    "options, match",
    [
        ({"width": "wide"}, r"tube\.width='wide': expected one of 'auto', 'variable', 'constant'"),
        ({"min_half_width": 0}, r"tube\.min_half_width=0: expected a finite number > 0"),
        ({"min_half_width": float("nan")}, r"tube\.min_half_width=nan"),
        ({"min_half_width": "thin"}, r"tube\.min_half_width: expected a number"),
        ({"min_half_width": []}, r"tube\.min_half_width=\[\]"),
        ({"min_half_width": [0.1, -1]}, r"tube\.min_half_width\[1\]=-1"),
        ({"max_width_rate": "fast"}, r"tube\.max_width_rate: expected a number"),
        ({"max_width_rate": 0}, r"tube\.max_width_rate=0: expected a number > 0"),
        ({"width_reward": 0}, r"tube\.width_reward=0: expected a finite number > 0"),
        ({"width_reward": 2}, r"tube\.width_reward=2: expected a fraction in \(0, 1\]"),
    ],
)
def test_width_options_validation(options, match):
    with pytest.raises(SpecError, match=match):
        TubeSettings(**options)


def test_width_options_checked_against_the_task_and_read_from_toml(tmp_path, paper_spec):
    with pytest.raises(SpecError, match=r"tube\.min_half_width: has 2 entries, expected one number or 3"):
        paper_spec.with_options(min_half_width=(0.1, 0.1))
    with pytest.raises(SpecError, match=r"tube\.min_half_width=0\.5 in x3: expected at most w/2 = 0\.45"):
        paper_spec.with_options(min_half_width=(0.1, 0.1, 0.5))
    # tube.max_half_width caps w itself, and every half-width: r_min is lowered to the cap.
    capped = paper_spec.with_options(max_half_width=(0.3, 0.3, 0.1))
    lo, hi = capped.half_width_range
    assert np.allclose(lo, [0.1125, 0.1125, 0.05]) and np.allclose(hi, [0.3, 0.3, 0.1])
    lo, hi = paper_spec.with_options(max_half_width=0.1, min_half_width=0.15).half_width_range
    assert np.allclose(lo, 0.1) and np.allclose(hi, 0.1)
    text = builtin_spec_path("figure1").read_text()
    extra = '[tube]\nwidth = "variable"\nmin_half_width = [0.3, 0.2]\nmax_half_width = 1.0\n'
    extra += "max_width_rate = 0.5\n"
    (tmp_path / "t.toml").write_text(text.replace("[tube]\n", extra))
    spec = load_spec(tmp_path / "t.toml")
    assert spec.tube.min_half_width == (0.3, 0.2) and spec.tube.max_half_width == (1.0,)
    assert np.array_equal(spec.half_width_range[0], [0.3, 0.2]) and spec.tube.max_width_rate == 0.5
    (tmp_path / "b.toml").write_text(text.replace("[tube]\n", "[tube]\nmin_half_width = [0.3, 0.2, 0.1]\n"))
    with pytest.raises(SpecError, match=r"tube\.min_half_width: has 3 entries"):
        load_spec(tmp_path / "b.toml")


def test_effort_converges_to_the_width_floor_as_the_knots_refine(safe_plan, paper_spec):
    # The per-segment half-spaces cut corners by about the distance travelled per segment, so the
    # gap to ℓ²/t_c is O(h): doubling K should about halve it (0.6 leaves room for O(h²) terms).
    floor = centre_effort_floor(safe_plan)
    gaps = [optimal_tube(safe_plan, segments=K).centre.effort - floor for K in (24, 48, 96)]
    assert all(g > 0 for g in gaps)
    assert gaps[1] <= 0.6 * gaps[0] and gaps[2] <= 0.6 * gaps[1]


def test_trackable_by_a_10_hz_sampled_loop(paper_spec):
    # κ = 0.1 at h = 0.1 s: the held-input loop is stable where 4κh/r² < 2, r > 0.141 m, so the rate
    # sets the least half-width (as a rate-aware law design does): r_min = 0.2 m, 4κh/r² ≤ 1. The lag
    # |ċ| r²/(4κ) of this slow tube is e ≲ 0.14 of r; 0.5 leaves over 3× that for the hold overshoot.
    spec = paper_spec.with_options(min_half_width=(0.2, 0.2, 0.45))
    tube = optimal_tube(plan_for(spec))
    assert tube.centre.half_width_range[0] == pytest.approx([0.2, 0.2, 0.45], rel=1e-9)
    res = simulate(spec, STTController(tube, kappa=0.1), sampled=True, dt=0.1)
    assert res.satisfied and res.metrics.max_abs_e < 0.5


def test_qp_patterns_are_cached_by_their_integers_and_bounded():
    from stt_sym.tubes import optimal

    optimal._STRUCTURES.clear()
    a = optimal._structure(2, 6, 3, 5.0)
    for h in np.linspace(0.5, 9.5, 30):  # the segment length only scales the Hessian
        optimal._structure(2, 6, 3, float(h))
    assert len(optimal._STRUCTURES) == 1
    b = optimal._structure(2, 6, 3, 2.5)
    assert b.solver is a.solver and np.array_equal(b.H_effort, 2.0 * a.H_effort)
    for K in range(3, 3 + optimal._STRUCTURES.bound + 4):
        optimal._structure(2, K, 1, 1.0)
    assert len(optimal._STRUCTURES) == optimal._STRUCTURES.bound


def test_the_result_cache_tells_systems_and_rules_apart():
    import casadi as ca

    from stt_sym.synthesis import routes
    from stt_sym.task.systems import ControlAffineSystem, constant_bounds

    spec = load_spec(builtin_spec_path("skewed_integrator"))
    n = spec.n
    mine = ControlAffineSystem(
        "slow-integrator", n, lambda x: 0.1 * ca.sin(x), lambda x: 0.8 * ca.DM.eye(n),
        (-np.inf,) * n, (np.inf,) * n, "user model", constant_bounds(n, (0.8, 0.8), 0.0, 0.1),
    )  # fmt: skip
    builtin = optimal_tube(plan_for(spec))
    custom = optimal_tube(plan_for(spec, system=mine))
    for tube, system in ((builtin, builtin.plan.system), (custom, mine)):
        assert tube.plan.system is system
        # The certificate is the one made for this system (its region), not a cached other one.
        assert repr(system.name) in tube.certificate.condition("model").description
    keys = {(k[1].rule, k[3]) for k in routes._OPTIMAL._d}  # (problem, plan options, tube options, system, …)
    assert {("safe", builtin.plan.system), ("safe", mine)} <= keys
    assert optimal_tube(plan_for(spec, system=mine)).certificate is custom.certificate  # a hit


def test_auto_width_is_variable_in_continuous_time_and_constant_for_a_sampled_design(paper_spec, safe_plan):
    # The held-loop and input-box designs are made for the constant width (docs/design.md §8).
    assert paper_spec.tube.width == "auto"
    continuous = synthesize(paper_spec, kind="optimal", plan=safe_plan, check=False)
    lo, hi = continuous.tube.centre.half_width_range
    assert np.any(hi > lo)
    sampled = synthesize(paper_spec, kind="optimal", plan=safe_plan, period=0.1, check=False)
    # The synthesis states the task as asked; its plan and tube state the width it resolved.
    assert sampled.spec == paper_spec and sampled.plan.spec.tube.width == "constant"
    assert sampled.tube.options.width == "constant" and sampled.tube.plan == sampled.plan
    lo, hi = sampled.tube.centre.half_width_range
    assert np.array_equal(lo, hi) and sampled.sampled.certified
    # An explicit width is kept.
    variable = paper_spec.with_options(width="variable")
    assert variable.for_sampled_design() is variable


def test_start_and_end_rows_are_met_to_rounding_not_to_the_solver_tolerance(safe_plan, case_tube):
    """A solution that misses c(0) = x0, r(0) ≤ r_start and the end rows by a solver-sized 1e-8
    is moved onto them (so Γ(0) ⊂ S keeps its guard); one met to rounding is left bit for bit."""
    from stt_sym.tubes import optimal as opt

    K = case_tube.centre.segments
    pr = opt._problem(safe_plan, K)
    Q, R = case_tube.centre.points.copy(), case_tube.centre.radii.copy()
    same_Q, same_R = opt._meet_ends(pr, Q, R)
    assert np.array_equal(same_Q, Q) and np.array_equal(same_R, R)
    bad_Q, bad_R = Q.copy(), R.copy()
    bad_Q[:3] += 1e-8  # c(0) off x0
    bad_R[:3] = pr.r_start + 1e-8  # r(0) above its guarded bound
    bad_Q[K:] = pr.t_hi - bad_R[K] + 1e-8  # the end past T̂
    fixed_Q, fixed_R = opt._meet_ends(pr, bad_Q, bad_R)
    c0 = (fixed_Q[0] + 4 * fixed_Q[1] + fixed_Q[2]) / 6
    r0 = (fixed_R[0] + 4 * fixed_R[1] + fixed_R[2]) / 6
    ulp = 4 * np.spacing(1.0)  # met to rounding, far inside the guard (1e-9 of the half-width)
    assert np.allclose(c0, pr.x0, rtol=0, atol=ulp) and np.all(r0 <= pr.r_start + ulp)
    assert np.all(fixed_Q[K] + fixed_R[K] <= pr.t_hi + 8 * ulp)
    assert np.all(fixed_Q[K] - fixed_R[K] >= pr.t_lo - 8 * ulp)
    assert np.max(np.abs(fixed_Q - bad_Q)) <= 2e-8 and np.max(np.abs(fixed_R - bad_R)) <= 2e-8


def test_an_acceleration_bound_is_met_where_the_constant_speed_sides_leave_no_room():
    """The public unicycle arena with |c̈| ≤ 0.5: the sides chosen from the constant-speed guess
    turn its corners at once and leave the bounded program infeasible; solved first without the
    bound and tightened from the smoother solutions, the tube exists, is certified, and its
    c̈ (the spline's own, on a fine grid) stays within the bound."""
    spec = load_spec(builtin_spec_path("unicycle_arena"))
    spec = dataclasses.replace(spec, tube=dataclasses.replace(spec.tube, kind="optimal", max_accel=0.5))
    syn = synthesize(as_task(spec))
    assert syn.certificate.certified
    spline = syn.tube.centre
    t = np.linspace(0.0, spec.t_c, 4001)
    assert np.max(np.abs(spline.evaluate(t, 2))) <= 0.5 * (1 + 1e-6)
