"""The sound certifier: interval enclosures, adversarial tubes against dense sampling, regressions."""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest

from stt_sym import build_tube, certify, plan_for
from stt_sym.task.spec import spec_from_dict
from stt_sym.verify.adversarial import dense_check
from stt_sym.verify.intervals import IntervalFunction, picard

#: Uniform points of the dense cross-checks (dense_check's default is 10⁶): each check also samples
#: 20 000 points around every feature time, where a bend sweeps, which is where these tubes cross or
#: pass the plates; the uniform grid adds little there and costs most of the time.
DENSE = 100_000


def test_interval_extension_contains_every_sampled_value():
    t, x = ca.SX.sym("t"), ca.SX.sym("x", 2)
    expr = ca.vertcat(
        ca.tanh(x[0] * t) + ca.fmax(x[1], 0.3) * ca.sin(3 * t),
        ca.if_else(t < 1, x[0] ** 2, ca.cos(x[1])),
        ca.log(1 + x[0] ** 2) / (2 + ca.sin(t)),
        (x[1] ** 2) ** 1.5 - ca.sqrt(ca.fabs(t)) + ca.exp(-x[0]) * ca.atan(x[1]),
    )
    f = ca.Function("f", [t, x], [expr])
    rng = np.random.default_rng(0)
    c, w = rng.uniform(-3, 3, (3, 500)), rng.uniform(0, 1, (3, 500))
    lo, hi = c - w, c + w
    (elo, ehi), *_ = IntervalFunction(f)((lo[0], hi[0]), (lo[1:], hi[1:]))
    for _ in range(40):
        p = lo + rng.uniform(size=lo.shape) * (hi - lo)
        v = f.map(500)(p[:1], p[1:]).full()
        assert np.all((elo <= v) & (v <= ehi))
    assert np.all(np.isfinite(elo)) and np.all(np.isfinite(ehi))


def test_if_else_and_clamp_derivatives_stay_tight():
    # if_else(c, a, b) over an undecided c is hull(a, b); d/dx fmax(x, c) is bounded by 1.
    x = ca.SX.sym("x")
    sel = IntervalFunction(ca.Function("s", [x], [ca.if_else(x < 0, x**2 + 5, 3 * x)]))
    (lo, hi), *_ = sel((np.array([-1.0]), np.array([1.0])))
    assert lo[0, 0] == pytest.approx(-3.0) and hi[0, 0] == pytest.approx(6.0)
    d = IntervalFunction(ca.Function("d", [x], [ca.jacobian(ca.fmax(x, 0.2), x)]))
    (lo, hi), *_ = d((np.array([0.0]), np.array([1.0])))
    assert -1e-300 <= lo[0, 0] and hi[0, 0] <= 1.0 + 1e-12  # outward rounding: a few ulp


def test_picard_encloses_an_exact_solution():
    # ẏ = -2 y + t: y(t) = y0 e^{-2t} + t/2 - 1/4 (1 - e^{-2t}).
    t, y = ca.SX.sym("t"), ca.SX.sym("y")
    rhs = IntervalFunction(ca.Function("r", [t, y], [-2 * y + t]))
    a = np.linspace(0, 1, 21)[:-1]
    b = a + 0.05
    exact = lambda s: 1.0 * np.exp(-2 * s) + s / 2 - 0.25 * (1 - np.exp(-2 * s))  # noqa: E731
    ya = exact(a)[None, :]
    box, ok = picard(rhs, a, b, (ya, ya), (np.minimum(ya, exact(b)), np.maximum(ya, exact(b))))
    assert ok.all()
    for s in np.linspace(0, 1, 11):
        ts = a + s * (b - a)
        assert np.all((box[0][0] <= exact(ts)) & (exact(ts) <= box[1][0]))


def _plate_spec(t_c: float, plate_hi_x1: float, **tube):
    """A block and a thin plate lying where a bend of x1 around the block sweeps (not ρ itself)."""
    return spec_from_dict(
        {
            "t_c": t_c,
            "initial": {"lo": [0.0, 0.0], "hi": [1.0, 1.0]},
            "target": {"lo": [9.0, 9.0], "hi": [10.0, 10.0]},
            "unsafe": [{"lo": [4.0, 4.0], "hi": [6.0, 6.0]}, {"lo": [5.0, 3.3], "hi": [plate_hi_x1, 3.6]}],
            "system": {"model": "integrator"},
            "tube": tube,
        }
    )


def _bend_x1(plan):
    """The plan with its detour moved to x1 (where the bend sweeps through the plate)."""
    d = plan.detours[0]
    return dataclasses.replace(plan, detours=(dataclasses.replace(d, dim=0),))


@pytest.mark.parametrize("kind", ["closed-form", "circumvent", "smooth"])
def test_a_bend_sweeping_through_a_thin_plate_is_not_certified(kind):
    """Δ = 4 ms, δt = 1 ms, v = 0.2 ms at t_c = 30 s: the bend crosses the plate within 4 ms."""
    plan = _bend_x1(plan_for(_plate_spec(30.0, 5.001, delta=0.004, delta_t=0.001, v=0.0002)))
    tube = build_tube(plan, kind)
    cert = certify(tube)
    assert cert.status == "not certified" and "U2" in cert.extras["intersected"], cert.summary()
    depth, when = cert.extras["intersected"]["U2"]
    assert depth < -0.3 and 7.78 < when < 7.80  # the plate is crossed 0.45 m deep at the bend
    assert dense_check(tube, DENSE)["gap"] < -0.3


def test_the_planner_refuses_the_sweeping_bend_and_bends_x2_instead():
    plan = plan_for(_plate_spec(30.0, 5.001, delta=0.004, delta_t=0.001, v=0.0002))
    assert plan.detours[0].dim == 1
    for kind in ("closed-form", "circumvent", "smooth"):
        tube = build_tube(plan, kind)
        assert certify(tube).certified and dense_check(tube, DENSE)["gap"] > 0


def test_a_circumvent_sweep_past_a_sub_millimetre_plate_at_t_c_30000():
    """Default tube parameters, t_c = 30000 s, a 0.8 mm plate: certified only if it is clear."""
    plan = _bend_x1(plan_for(_plate_spec(30000.0, 5.0008)))
    tube = build_tube(plan, "circumvent")
    cert = certify(tube)
    assert not cert.certified and "U2" in cert.extras["intersected"], cert.summary()
    assert dense_check(tube, DENSE)["gap"] < 0


def test_the_speed_bound_is_proven_not_sampled(safe_plan):
    cert = certify(build_tube(safe_plan, "circumvent"))
    dense = build_tube(safe_plan, "circumvent").sample(np.linspace(0, 80, 200_001))
    assert np.all(np.abs(dense.dlower).max(axis=0) <= np.array(cert.max_abs_dgamma) + 1e-12)


def test_an_exhausted_budget_is_undecided_with_the_window(safe_plan):
    cert = certify(build_tube(safe_plan, "circumvent"), samples=3, max_samples=20)
    assert cert.status == "undecided" and not cert.certified
    assert "undecided on t ∈ [" in cert.reason and "cell budget" in cert.reason
    c = next(c for c in cert.conditions if c.status == "undecided")
    assert c.window is not None and 0 <= c.window[0] < c.window[1] <= 80


def test_built_in_tubes_are_certified_with_a_proven_clearance(safe_plan):
    for kind in ("closed-form", "circumvent", "smooth"):
        cert = certify(build_tube(safe_plan, kind))
        assert cert.certified, cert.summary()
        bound = cert.condition("(iii)").bound
        # The proven bound is below the sampled clearance and above zero.
        assert 0 < bound <= cert.condition("(iii)").margin + 1e-12


def test_the_grid_cannot_prove_the_sweeping_bend():
    from stt_sym.plan.detours import grid_proves_clearance

    plan = plan_for(_plate_spec(30.0, 5.001, delta=0.004, delta_t=0.001, v=0.0002))
    assert not grid_proves_clearance(_bend_x1(plan))
