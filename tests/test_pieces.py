"""Enclosures piece by piece (stt_sym.verify.pieces) and the vectorised choice of separating
half-spaces of the minimum-effort tube: sound, and the same as the per-segment forms."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from stt_sym import builtin_spec_path, load_spec
from stt_sym.synthesis.routes import build_tube, plan_for_kind
from stt_sym.tubes import optimal as opt
from stt_sym.verify import kinematics as kin_mod
from stt_sym.verify.certify import certify
from stt_sym.verify.pieces import PieceIntervals, by_pieces


@pytest.fixture(scope="module")
def spline_tube():
    spec = load_spec(builtin_spec_path("disk_field"))
    return build_tube(plan_for_kind(spec, "optimal"), "optimal")


def _values_and_rates(tube):
    """γ_L, γ_U and their time derivatives of the tube's own expression, numerically."""
    t, z = tube._t, tube._z
    lo, up = tube.lower_expr(t, z), tube.upper_expr(t, z)
    return ca.Function("f", [t], [lo, up, ca.jacobian(lo, t), ca.jacobian(up, t)])


def test_piece_enclosures_contain_the_tube_on_cells_that_straddle_knots_and_holds(spline_tube):
    tube = spline_tube
    assert by_pieces(tube)
    enc = PieceIntervals(
        tube,
        lambda tt, lo, up: [lo, up, ca.jacobian(lo, tt), ca.jacobian(up, tt)],
    )
    knots = np.asarray(tube.pieces().breaks)
    rng = np.random.default_rng(3)
    # Cells of every kind: random ones over [-1, t_c + 2] (many cross a knot), cells ending
    # exactly on knots, point cells on knots, cells inside the holds before 0 and after t_c.
    a = rng.uniform(-1.0, tube.t_c + 2.0, 300)
    b = a + rng.uniform(0.0, 0.3, a.size)
    a = np.concatenate([a, knots[:-1], knots, [-0.5, tube.t_c + 0.1]])
    b = np.concatenate([b, knots[1:], knots, [-0.1, tube.t_c + 3.0]])
    out = enc(a, b)
    f = _values_and_rates(tube)
    fm = f.map(41)
    for i in range(a.size):
        ts = np.linspace(a[i], b[i], 41)
        vals = [np.asarray(v) for v in fm(ts[None, :])]
        for (lo, hi), v in zip(out, vals):
            inside = np.all(lo[:, i : i + 1] <= v + 1e-12) and np.all(v <= hi[:, i : i + 1] + 1e-12)
            assert inside, (a[i], b[i])


def test_piece_kinematics_are_sound_and_no_looser_than_the_whole_expression(spline_tube):
    tube = spline_tube
    cells = np.linspace(0.0, tube.plan.spec.t_end + 1.0, 2001)
    fun, _at = kin_mod._interval_flow(tube)  # the whole expression's interval extension
    ref = fun((cells[:-1], cells[1:]), (np.zeros((0, cells.size - 1)),) * 2)
    by = kin_mod._piece_enclosures(tube, cells[:-1], cells[1:])
    for j in (0, 2, 4):  # c, ċ, c̈: each segment's own form is at least as tight as the chain
        assert np.all(by[j][0] >= ref[j][0] - 1e-9) and np.all(by[j][1] <= ref[j][1] + 1e-9)
    # The centre's speed, sampled densely, lies inside the proven per-cell bounds.
    new = kin_mod.kinematics(tube)
    t = np.linspace(0.0, tube.t_c, 4001)
    _lo, _up, dlo, dup = (np.asarray(v) for v in _values_and_rates(tube).map(t.size)(t[None, :]))
    cdot = np.abs(0.5 * (dlo + dup)).T
    cell = np.minimum(np.searchsorted(new.t, t, side="right") - 1, new.cdot.shape[0] - 1)
    assert np.all(cdot <= new.cdot[cell] + 1e-9)


def test_certificates_of_the_spline_tube_are_the_same_by_pieces(spline_tube, monkeypatch):
    fast = certify(spline_tube)
    monkeypatch.setattr("stt_sym.verify.certify.by_pieces", lambda tube: False)
    slow = certify(spline_tube)
    assert fast.certified == slow.certified
    for a, b in zip(fast.conditions, slow.conditions):
        assert a.holds == b.holds and a.margin == pytest.approx(b.margin, rel=1e-6, abs=1e-9)


def test_vectorised_half_space_choice_equals_the_per_segment_one(spline_tube):
    pr = opt._problem(spline_tube.plan, 32)
    rng = np.random.default_rng(0)
    for _ in range(5):
        Q = rng.uniform(-1.0, 4.0, (pr.K + 3, pr.n))
        R = rng.uniform(0.05, 0.4, (pr.K + 3, pr.n))
        a, b = opt._choice(pr, Q, R), _choice_loop(pr, Q, R)
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y)


def test_piece_values_are_the_whole_expressions_values(spline_tube):
    from stt_sym.verify.pieces import PieceValues

    tube = spline_tube
    f = _values_and_rates(tube)
    vals = PieceValues(tube, lambda tt, lo, up: [lo, up, ca.jacobian(lo, tt), ca.jacobian(up, tt)])
    knots = np.asarray(tube.pieces().breaks)
    t = np.concatenate([np.random.default_rng(5).uniform(-1.0, tube.t_c + 2.0, 200), knots, [np.nan]])
    ref = [np.asarray(v) for v in f.map(t.size)(t[None, :])]
    for got, want in zip(vals(t), ref):
        assert np.allclose(got, want, rtol=1e-14, atol=1e-15, equal_nan=True)


# The continuous loop re-simulates many intervals (slow: CI runs it); the held loop is quick.
@pytest.mark.parametrize("sampled", [pytest.param(False, marks=pytest.mark.slow), True])
def test_between_samples_by_pieces_is_the_check_on_the_whole_expression(spline_tube, sampled, monkeypatch):
    """A clipped law under a disturbance (continuous or held loop) on the spline tube: the check
    piece by piece gives the outcome, the clearance and |e| of the check on the whole expression."""
    import dataclasses

    from stt_sym.sim.simulate import simulate
    from stt_sym.study.methods import SaturatedSTTController
    from stt_sym.task.disturbances import disturbance_of
    from stt_sym.task.spec import DisturbanceSettings
    from stt_sym.task.systems import system_for
    from stt_sym.verify import intersample

    tube = spline_tube
    spec = dataclasses.replace(
        tube.plan.spec, disturbance=DisturbanceSettings(kind="random", bound=0.3, seed=2)
    )
    ctrl = SaturatedSTTController(tube, kappa=2.0, u_max=1.5, law="paper", period=0.05 if sampled else None)
    run = simulate(spec, ctrl, sampled=sampled, dt=0.05)
    system, dist = system_for(spec), disturbance_of(spec)
    fast = intersample.check_between_samples(spec, system, dist, ctrl, run.trajectory, sampled=sampled)
    monkeypatch.setattr(intersample, "by_pieces", lambda tube: False)
    whole = intersample.check_between_samples(spec, system, dist, ctrl, run.trajectory, sampled=sampled)
    assert fast.proven == whole.proven and fast.tube_proven == whole.tube_proven
    assert (fast.collided, fast.left_tube) == (whole.collided, whole.left_tube)
    # Enclosures by pieces are tighter, so no more intervals are re-simulated, and the points
    # checked are among the whole expression's (the same re-simulation of fewer intervals).
    assert fast.refined_intervals <= whole.refined_intervals and fast.points <= whole.points
    assert whole.min_clearance - 1e-12 <= fast.min_clearance
    assert fast.max_abs_e <= whole.max_abs_e + 1e-12
    assert fast.refined_intervals > 0 or sampled  # the continuous loop needs its refinements


# --- the per-segment reference of the vectorised half-space choice (tubes.optimal._choice) -------


def _options(pr, Q: np.ndarray, R: np.ndarray, i: int, ko):
    """The half-spaces aQ·Q_p + aR·R_p ≤ b that keep segment i off an obstacle, with their
    clearance at (Q, R).

    Axis half-spaces of the swept box (2n: below / above in each dimension, c_k + r_k ≤ lo_k or
    c_k - r_k ≥ hi_k; none on an unbounded side), and for a ball one tangent half-space whose
    normal ν points from the ball's centre box to the segment's control points (chosen from Q):
    ν·c - Σ|ν_i| r_i ≥ ν·m + Σ|ν_i| half_i + reach, the tube box's support
    function. Returns (AQ (o, n), AR (o, n), b (o,), clearance (o,)), clearance = min over the
    segment's four points of (b - aQ·Q_p - aR·R_p) / ‖aQ‖.
    """
    n = pr.n
    seg, rad = Q[i : i + 4], R[i : i + 4]
    AQ, AR, bs = [], [], []
    for k in range(n):
        e = np.zeros(n)
        e[k] = 1.0
        AQ.append(e.copy())
        AR.append(e.copy())
        bs.append(ko.lo[i, k])  # Q_k + R_k ≤ lo_k: below
        AQ.append(-e)
        AR.append(e.copy())
        bs.append(-ko.hi[i, k])  # Q_k - R_k ≥ hi_k: above
    if ko.ball:
        kd = ko.clo.shape[1]
        mid, half = 0.5 * (ko.clo[i] + ko.chi[i]), 0.5 * (ko.chi[i] - ko.clo[i])
        g = seg[:, :kd].mean(axis=0) - mid
        norm = float(np.linalg.norm(g))
        nrm = g / norm if norm > 1e-12 else np.eye(kd)[0]
        a = np.zeros(n)
        a[:kd] = -nrm  # -ν·Q + Σ|ν_i| R_i ≤ -(ν·m + Σ|ν_i| half_i + reach)
        ar = np.zeros(n)
        ar[:kd] = np.abs(nrm)
        AQ.append(a)
        AR.append(ar)
        bs.append(-(nrm @ mid + np.abs(nrm) @ half + ko.reach))
    AQ, AR, bs = np.array(AQ), np.array(AR), np.array(bs)
    with np.errstate(invalid="ignore"):
        clear = (bs[:, None] - AQ @ seg.T - AR @ rad.T).min(axis=1) / np.linalg.norm(AQ, axis=1)
    clear = np.where(np.isfinite(bs), clear, -np.inf)
    return AQ, AR, bs, clear


def _choice_loop(pr, Q: np.ndarray, R: np.ndarray):
    """``opt._choice`` one segment and obstacle at a time through :func:`_options`."""
    K, m, n = pr.K, len(pr.obstacles), pr.n
    idx = np.zeros((K, m), dtype=int)
    AQ = np.zeros((K, m, n))
    AR = np.zeros((K, m, n))
    b = np.zeros((K, m))
    for i in range(K):
        for j, ko in enumerate(pr.obstacles):
            Ai, Ri, bi, clear = _options(pr, Q, R, i, ko)
            best = int(np.argmax(clear))
            idx[i, j], AQ[i, j], AR[i, j], b[i, j] = best, Ai[best], Ri[best], bi[best]
    return idx, AQ, AR, b
