"""Avoidance plan: ρ̇, closed-form intervals, the dimension rules on the paper's case study."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stt_sym import PlanError, certify, plan_for
from stt_sym.plan.detours import overlap_interval
from stt_sym.synthesis.routes import build_tube
from stt_sym.task import geometry as geo


def test_paper_rho_dot_equals_the_casadi_derivative_of_rho():
    t = ca.SX.sym("t")
    s_lo, t_lo, t_c = 0.25, 11.0, 80.0
    d_rho = ca.Function("d", [t], [ca.jacobian(geo.rho(t, s_lo, t_lo, t_c, geo.CASADI), t)])
    ts = np.concatenate([np.linspace(0, 79.99, 4001), [80.0, 85.0]])
    ad = np.array(d_rho.map(ts.size)(ts[None, :])).ravel()
    paper = geo.rho_dot_paper(ts, s_lo, t_lo, t_c)
    # Same closed form, different operation order; (t_c - t)^-2 amplifies rounding near t_c, so
    # agreement is to ~100 ulps of max|ρ̇| (~0.14).
    assert np.max(np.abs(ad - paper)) <= 1e-13 * np.abs(paper).max()
    assert np.all(np.isfinite(ad))


def test_rho_is_exact_at_the_ends_and_finite_everywhere():
    t_c = 80.0
    assert geo.rho(0.0, 1.0, 5.0, t_c) == 1.0
    assert geo.rho(t_c, 1.0, 5.0, t_c) == 5.0
    ts = np.array([-1e9, -1.0, 0.0, t_c - 1e-12, t_c, t_c + 1e-12, 1e9])
    assert np.all(np.isfinite(geo.rho(ts, 1.0, 5.0, t_c)))


def test_smooth_step_is_exactly_flat_outside_and_monotone():
    tau = np.linspace(-1, 2, 30001)
    s = geo.smooth_step(tau)
    assert np.all(s[tau <= 0] == 0) and np.all(s[tau >= 1] == 1)
    assert np.all(np.diff(s) >= 0)
    assert abs(geo.smooth_step(0.5) - 0.5) < 1e-15


@settings(max_examples=300, deadline=None, derandomize=True)
@given(
    s_lo=st.floats(-5, 5),
    span=st.floats(-10, 10).filter(lambda v: abs(v) > 1e-3),
    w=st.floats(0.05, 2),
    u_lo=st.floats(-12, 12),
    u_len=st.floats(0.01, 5),
)
def test_closed_form_intervals_agree_with_dense_sampling(s_lo, span, w, u_lo, u_len):
    t_c = 50.0
    t_lo, u_hi = s_lo + span, u_lo + u_len
    iv = overlap_interval(s_lo, t_lo, w, u_lo, u_hi, t_c)
    ts = np.linspace(0, t_c, 20001)
    r = geo.rho(ts, s_lo, t_lo, t_c)
    overlap = (r < u_hi) & (r + w > u_lo)
    if iv is None:
        assert not overlap.any()
        return
    inside = (ts >= iv[0]) & (ts <= iv[1])
    # Every sampled overlap lies in the interval; every sample in the interval overlaps the closed
    # box up to 1e-9 (ρ saturates to T̂lo in floating point before t_c, so a level equal to T̂lo is
    # only touched there).
    assert np.all(inside[overlap])
    tol = 1e-9
    assert np.all((r[inside] <= u_hi + tol) & (r[inside] + w >= u_lo - tol))


def test_paper_rule_picks_x1_for_u1_and_u3_and_the_tube_collides(paper_rule_plan):
    a = paper_rule_plan.analyses
    assert a[0].paper_dim == 0 and a[2].paper_dim == 0
    # x1 cannot avoid U1 or U3: x2 overlaps both while x1 crosses them.
    assert a[0].intervals[1][0] == 0.0 and a[0].intervals[1][1] > a[0].intervals[0][1]
    assert a[2].intervals[1] == (0.0, 80.0)
    cert = certify(build_tube(paper_rule_plan, "closed-form"))
    avoid = cert.condition("(iii)")
    assert not avoid.holds and avoid.margin < -0.5
    assert set(cert.extras["intersected"]) >= {"U1", "U3"}


def test_safe_rule_bends_x2_and_every_sound_variant_is_certified(safe_plan):
    assert {d.dim for d in safe_plan.detours} == {1}
    assert all(0 not in a.eligible for a in (safe_plan.analyses[0], safe_plan.analyses[2]))
    for kind, mode in (("closed-form", None), ("smooth", "guarded"), ("circumvent", None)):
        cert = certify(build_tube(safe_plan, kind, mode=mode))
        assert cert.certified, cert.summary()
        # The plan keeps d_U from every obstacle; certification confirms it (to sampling).
        assert cert.condition("(iii)").margin >= safe_plan.spec.tube.d_u - 1e-3


def _two_walls(sides=()):
    from stt_sym import Box, Spec
    from stt_sym.task.spec import SystemSettings, TubeSettings

    return Spec(
        t_c=20.0,
        initial=Box([0, 0], [1, 1], name="initial"),
        target=Box([9, 0], [10, 1], name="target"),
        unsafe=(Box([3, -3], [4, 0.6], name="U1"), Box([4.5, 0.4], [5.5, 4], name="U2")),
        system=SystemSettings("integrator"),
        tube=TubeSettings(kind="closed-form", delta=1.0, delta_t=0.2, v=0.05, sides=sides),
    )


def test_detours_that_cannot_be_separated_are_refused():
    plan = plan_for(_two_walls())  # auto sides: merged onto one side
    assert len(plan.detours) == 1 and plan.detours[0].obstacles == (0, 1)
    assert certify(build_tube(plan, "closed-form")).certified
    with pytest.raises(PlanError, match=r"U1 and U2: detours in x2 overlap"):
        plan_for(_two_walls(sides=("L", "U")))


def test_plan_table_names_intervals_and_detours(safe_plan):
    text = safe_plan.table()
    assert "U1" in text and "detour" in text and "x2" in text
    assert "[t_lower, t_upper]" in text


def test_the_closed_form_speed_bound_holds_on_every_grid_step(safe_plan):
    from stt_sym.plan.detours import _grid, closed_form_speed_bound

    t = _grid(safe_plan.spec, safe_plan.detours)
    bound = closed_form_speed_bound(safe_plan, t)
    tube = build_tube(safe_plan, "closed-form")
    # Twenty points per grid step, against the bound of the step they fall in.
    fine = np.unique(np.concatenate([t, np.linspace(0.0, safe_plan.spec.t_c, 20 * t.size)]))
    speed = np.abs(tube.sample(fine).dlower).T  # (n, N)
    step = np.clip(np.searchsorted(t, fine, side="right") - 1, 0, t.size - 2)
    assert np.all(speed <= bound[:, step] + 1e-12)
    assert bound.max() < 10.0  # and it is not vacuous: the bends move at about 2 m/s


def test_the_grid_proves_a_route_only_where_the_certifier_agrees():
    """Every candidate the grid proves clear is certified (the sweeping bend it cannot prove is in
    tests/test_certify.py)."""
    from stt_sym.bench.sampled import random_task
    from stt_sym.plan.detours import detour_candidates, grid_proves_clearance
    from stt_sym.task.options import PlanOptions

    rng = np.random.default_rng(11)
    proven = 0
    for _ in range(200):  # about 4 draws prove 12; the bound turns a regression into a failure
        if proven >= 12:
            break
        spec = random_task(rng)
        if spec is None:
            continue
        system = plan_for(spec).system
        options = PlanOptions.of(spec, rule="safe")
        for k, (cand, hit) in enumerate(detour_candidates(spec, options, system, [])):
            if k == 3:
                break
            if grid_proves_clearance(cand):
                proven += 1
                assert not hit and certify(build_tube(cand, "closed-form")).certified, cand.table()
    if proven < 12:
        pytest.fail(f"200 random tasks gave {proven} candidates the grid proves clear, fewer than 12")


def test_kind_auto_is_smooth_with_a_detour_plan_and_optimal_without():
    import dataclasses

    from stt_sym.synthesis.pipeline import synthesize
    from stt_sym.task.spec import TubeSettings, builtin_spec_path, load_spec

    assert TubeSettings().kind == "auto"
    paper = load_spec(builtin_spec_path("paper_case"))
    auto = dataclasses.replace(paper, tube=dataclasses.replace(paper.tube, kind="auto"))
    syn = synthesize(auto, check=False)
    assert syn.tube.kind == "smooth" and syn.notes == ()
    # A disk crossing the route that no detour hold clears: the minimum-effort tube, said so.
    crossing = load_spec(builtin_spec_path("crossing_disk"))
    assert crossing.tube.kind == "auto"
    syn = synthesize(crossing)
    assert syn.tube.kind == "optimal" and syn.certificate.certified
    assert any("tube.kind auto" in n for n in syn.notes)
    # A task that names its kind keeps it, refusal included.
    with pytest.raises(PlanError, match="--tube optimal"):
        synthesize(crossing.with_options(kind="smooth"), check=False)


def test_kind_auto_takes_the_minimum_effort_tube_where_the_smooth_held_loop_is_not_certified(narrow_gap_spec):
    # Two disks leave a 0.15 m gap on the diagonal: the detour plan clears them, but at h = 0.05 s
    # the smooth tube's bend is too fast for any held law; the minimum-effort tube keeps its speed.
    from stt_sym.synthesis.pipeline import synthesize

    spec = narrow_gap_spec
    smooth = synthesize(spec.with_options(kind="smooth"), period=0.05, check=False)
    assert not smooth.sampled.certified  # a task that names its kind keeps it
    syn = synthesize(spec, period=0.05, check=False)
    assert syn.tube.kind == "optimal" and syn.sampled.certified, syn.sampled.reason
    assert any("held loop is not certified at h = 0.05 s" in n for n in syn.notes)
    # In continuous time the smooth tube stays the choice.
    assert synthesize(spec, check=False).tube.kind == "smooth"


def test_a_longer_transition_that_leaves_a_moving_disk_unplanned_is_skipped_not_raised():
    # A disk zig-zagging at 2-3 m/s across the route: the smooth tube's held loop is not certified
    # at 20 Hz, and the longer transitions tried to slow it leave the disk with no clearing hold.
    # Those are skipped (before: their PlanError ended the design), and auto takes the optimal tube.
    from stt_sym.synthesis.pipeline import synthesize
    from stt_sym.task.spec import spec_from_dict

    path = [[0.0, 0.0, 0.0]] + [[2.0 * k, 3.0 * (-1) ** (k + 1), 3.0 * (-1) ** k] for k in range(1, 9)]
    spec = spec_from_dict(
        {
            "t_c": 20.0,
            "initial": {"lo": [0.0, 0.0], "hi": [1.0, 1.0]},
            "target": {"lo": [9.0, 9.0], "hi": [10.0, 10.0]},
            "unsafe": [{"shape": "disk", "center": [5.0, 5.0], "radius": 0.5, "path": path}],
        }
    )
    smooth = synthesize(spec.with_options(kind="smooth"), period=0.05, check=False)
    assert smooth.tube.kind == "smooth" and not smooth.sampled.certified
    syn = synthesize(spec, period=0.05, check=False)
    assert syn.tube.kind == "optimal" and syn.sampled.certified, syn.sampled.reason


def test_a_plan_that_plans_no_obstacle_does_not_say_no_detour_is_needed():
    # The crossing disk is left to the minimum-effort tube: the table says so, and not that the
    # reachability tube avoids "every obstacle of the planned obstacles" (there are none).
    from stt_sym.synthesis.routes import plan_for_kind
    from stt_sym.task.spec import builtin_spec_path, load_spec

    table = plan_for_kind(load_spec(builtin_spec_path("crossing_disk")), "auto").table()
    assert "minimum-effort tube" in table and "no detour needed" not in table
