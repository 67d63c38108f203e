"""The minimum-effort tube: certified, near the effort lower bound, deterministic, exported, refused."""

from __future__ import annotations

import dataclasses
import math
import shutil

import numpy as np
import pytest

from stt_sym import PlanError, STTController, plan_for, simulate, synthesize
from stt_sym.errors import SpecError
from stt_sym.export import codegen
from stt_sym.export.derivatives import check_derivatives
from stt_sym.plan.bounds import effort_lower_bound, shortest_path_to_box
from stt_sym.plan.detours import Plan
from stt_sym.synthesis.routes import build_tube, optimal_tube
from stt_sym.task.spec import (
    Box,
    Spec,
    SystemSettings,
    TubeSettings,
    builtin_spec_path,
    builtin_specs,
    load_spec,
)
from stt_sym.tubes.optimal import OptimalTube, centre_effort_floor
from stt_sym.verify.certify import certify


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


@pytest.mark.parametrize("name", builtin_specs())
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
    # Lower bounds first: no tube of this width can beat ℓ²/t_c, no run at all L*²/t_c.
    assert bound.effort <= floor <= centre
    # The stated goal: nominal effort ≤ 1.3 L*²/t_c on the case study.
    assert centre / bound.effort <= 1.3
    res = case_run
    assert res.satisfied
    # The closed loop tracks the centre with gain 4κ/r² (≈ 79 s⁻¹ here): its effort is the
    # centre's up to the lag transients, well within 1 %.
    assert res.metrics.effort_l2 == pytest.approx(centre, rel=1e-2)
    assert res.metrics.effort_l2 / bound.effort <= 1.3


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
            spec, "safe", 4.0, tuple(spec.s_hat_lo), tuple(spec.t_hat_lo), tuple(spec.width), (), (), 0.0, 0
        )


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


@pytest.mark.parametrize("name", builtin_specs())
def test_derivative_checks_pass(name):
    syn = synthesize(load_spec(builtin_spec_path(name)), kind="optimal", check=False)
    report = check_derivatives(syn, points=60)
    assert report.passed, report.summary()


@pytest.mark.skipif(shutil.which("cc") is None and shutil.which("gcc") is None, reason="no C compiler")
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
    for K in range(3, 3 + optimal._STRUCTURES_SIZE + 4):
        optimal._structure(2, K, 1, 1.0)
    assert len(optimal._STRUCTURES) == optimal._STRUCTURES_SIZE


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
    keys = {(k[1], k[2]) for k in routes._OPTIMAL._d}
    assert {("safe", builtin.plan.system), ("safe", mine)} <= keys
    assert optimal_tube(plan_for(spec, system=mine)).certificate is custom.certificate  # a hit
