"""Elementary tube geometry, written once for both numeric (NumPy) and symbolic (CasADi) use.

Every function takes an ``ops`` namespace (:data:`NUMPY` or :data:`CASADI`), so the avoidance plan
evaluates exactly the expressions that the CasADi tubes are built from. The singular points of the
paper's warp ``tanh(t / (t_c - t))`` are removed by clamping arguments where the result is already
exact in double precision, so no NaN or inf can arise for any real input, in values or derivatives.

:func:`casadi_on` gives CASADI ops for one span of time: :func:`rho` and :func:`bump` then return
the constants that their warps are, to the last bit, over the whole span (tanh(x) is ±1.0 in double
for |x| ≥ 22), so an expression built for a span needs no tanh where the tube does not bend. Such
an expression equals the CASADI one for every t of its span (the exported controller is built
from them piece by piece, :meth:`stt_sym.tubes.Tube.pieces`).
"""

from __future__ import annotations

from types import SimpleNamespace

import casadi as ca
import numpy as np

__all__ = [
    "CASADI",
    "NUMPY",
    "bump",
    "casadi_on",
    "progress",
    "progress_saturation_time",
    "rho",
    "smooth_step",
    "smooth_step_breaks",
    "warp_inverse",
]

NUMPY = SimpleNamespace(tanh=np.tanh, where=np.where, fmin=np.minimum, fmax=np.maximum, name="numpy")
CASADI = SimpleNamespace(tanh=ca.tanh, where=ca.if_else, fmin=ca.fmin, fmax=ca.fmax, name="casadi")

#: tanh(x) == 1.0 exactly in IEEE double for x > 19.06; beyond this argument nothing changes.
_WARP_ARG_MAX = 40.0
#: σ(τ) is exactly 0 (1) in double for τ ≤ 0.02 (τ ≥ 0.98), since tanh(24.5) == 1.0.
_STEP_EPS = 0.02
#: An argument from which on tanh is 1.0 in double with margin (1 - tanh(22) < 2e-19, half an ulp of
#: 1 is 1.1e-16): the spans of :func:`casadi_on` treat the warps as constant only beyond it.
_TANH_ONE = 22.0


def casadi_on(t_lo: float, t_hi: float, one=1.0) -> SimpleNamespace:
    """CASADI ops for expressions that hold for t in [t_lo, t_hi) only (module docstring).

    With ``t_hi = inf`` the span also holds t = +inf and NaN, so a constant is used there only
    where the CASADI expression has that value at +inf and NaN too. ``one`` stands for a bump
    that is 1 on the span: a symbol whose value is 1.0 keeps γ = ρ + b (ψ - ρ) evaluated as
    the tube evaluates it (a constant 1 would let CasADi simplify ρ + (ψ - ρ) to ψ, which is
    not the same double).
    """
    return SimpleNamespace(**vars(CASADI), span=(float(t_lo), float(t_hi)), one=one)


def _span(ops):
    return getattr(ops, "span", None)


def progress(t, t_c: float, ops=NUMPY):
    """r(t) = tanh(t / (t_c - t)) for t < t_c and 1 after (the warp of paper eq. (rho)).

    The denominator is floored at t_c / 41: there the argument is >= 40 and tanh is already 1.0 in
    double precision, so the value is exact while the singular point t = t_c is never evaluated.
    """
    denom = ops.fmax(t_c - t, t_c / (_WARP_ARG_MAX + 1.0))
    return ops.where(t < t_c, ops.tanh(t / denom), 1.0 + 0.0 * t)


def progress_saturation_time(t_c: float) -> float:
    """A time from which on r(t) is 1.0 in double: t / max(t_c - t, t_c/41) ≥ 22 there.

    r(t) = 1.0 also at t = +inf and NaN (the branch for t ≥ t_c is taken), so the span from this
    time to inf may use the constant 1.0 for every input.
    """
    t = _TANH_ONE / (_TANH_ONE + 1.0) * t_c
    while not t / max(t_c - t, t_c / (_WARP_ARG_MAX + 1.0)) >= _TANH_ONE:
        t = np.nextafter(t, np.inf)
    return float(t)


def progress_on(t, t_c: float, ops=NUMPY):
    """r(t) of :func:`progress`, or the constant 1.0 on a span of :func:`casadi_on` that starts at
    or after :func:`progress_saturation_time`: the argument of tanh is non-decreasing in t for
    t > 0 (rounding is monotone) and at least 22 from that time on."""
    span = _span(ops)
    if span is not None and span[0] >= progress_saturation_time(t_c):
        return 1.0
    return progress(t, t_c, ops)


def rho(t, s_lo, t_lo, t_c: float, ops=NUMPY, r=None):
    """Reachability margin ρ_i(t) = Ŝlo_i + (T̂lo_i - Ŝlo_i) r(t) (docs/design.md §2.1, paper eq. (rho)).

    ``r`` is :func:`progress_on` of (t, t_c, ops) when the caller has it already: one r for every
    dimension and every copy of the tube's bounds, so the generated code evaluates its tanh once
    (a C compiler does not merge libm calls); the value is the same double either way.
    """
    if r is None:
        r = progress_on(t, t_c, ops)
    return s_lo + (t_lo - s_lo) * r


def rho_dot_paper(t, s_lo, t_lo, t_c: float):
    """The paper's formula ρ̇ = t_c (T̂lo - Ŝlo) / (t_c - t)² sech²(t / (t_c - t)), t < t_c; 0 after."""
    t = np.asarray(t, dtype=float)
    out = np.zeros(np.broadcast(t, s_lo, t_lo).shape)
    m = np.broadcast_to(t < t_c, out.shape)
    tt = np.broadcast_to(t, out.shape)[m]
    d = np.broadcast_to(np.asarray(t_lo) - np.asarray(s_lo), out.shape)[m]
    out[m] = t_c * d / (t_c - tt) ** 2 * (1.0 - np.tanh(tt / (t_c - tt)) ** 2)  # sech² = 1 - tanh²
    return out


def warp_inverse(r: float, t_c: float) -> float:
    """Time at which r(t) = r: t = a/(1 + a) t_c, a = atanh(r), r clamped to [0, 1] (docs/design.md §2.3)."""
    if r <= 0.0:
        return 0.0
    if r >= 1.0:
        return t_c
    a = float(np.arctanh(r))
    return a / (1.0 + a) * t_c


def smooth_step(tau, ops=NUMPY):
    """C^∞ step σ(τ): 0 for τ ≤ 0, 1 for τ ≥ 1, ½(1 + tanh((2τ-1) / (2τ(1-τ)))) between.

    The same tanh warp as ρ, made symmetric so that every derivative vanishes at both ends (a
    one-sided warp tanh(τ/(1-τ)) has slope 1 at τ = 0, which would make γ̇ jump). Peak slope 2.
    """
    tc = ops.fmin(ops.fmax(tau, _STEP_EPS), 1.0 - _STEP_EPS)
    return 0.5 * (1.0 + ops.tanh((2.0 * tc - 1.0) / (2.0 * tc * (1.0 - tc))))


def smooth_step_breaks(a: float, b: float) -> tuple[float, float]:
    """Times (t_0, t_1) with σ((t - a)/(b - a)) exactly 0 for t ≤ t_0 and exactly 1 for t ≥ t_1.

    τ = (t - a)/(b - a) as evaluated in double is non-decreasing in t, so it suffices that τ(t_0)
    ≤ 0.02 and τ(t_1) ≥ 0.98 as evaluated; the nominal times are moved by ulps until they are.
    """
    t0 = a + _STEP_EPS * (b - a)
    while (t0 - a) / (b - a) > _STEP_EPS:
        t0 = np.nextafter(t0, -np.inf)
    t1 = a + (1.0 - _STEP_EPS) * (b - a)
    while (t1 - a) / (b - a) < 1.0 - _STEP_EPS:
        t1 = np.nextafter(t1, np.inf)
    return float(t0), float(t1)


def _step_on(t, a: float, b: float, ops):
    """σ((t - a)/(b - a)), or its constant value 0.0 / 1.0 on a span where it is constant."""
    span = _span(ops)
    if span is not None:
        t0, t1 = smooth_step_breaks(a, b)
        if span[1] <= t0:  # t < span[1] ≤ t0
            return 0.0
        if span[0] >= t1:
            return 1.0
    return smooth_step((t - a) / (b - a), ops)


def bump(t, t1: float, t_on: float, t_off: float, t2: float, ops=NUMPY):
    """b(t): 0 before t1, rises to 1 on [t1, t_on], 1 on the hold [t_on, t_off], 0 after t2.

    On a span of :func:`casadi_on` each of the two steps is its constant where it is constant (a
    bump that is then 1 is the span's ``one``); a span that reaches +inf (and so holds NaN, where
    both steps are 0) uses the constant b = 0 only when both steps are 1 on it, and the full
    expression otherwise.
    """
    rise, fall = _step_on(t, t1, t_on, ops), _step_on(t, t_off, t2, ops)
    span = _span(ops)
    if span is None:
        return rise - fall
    constant = isinstance(rise, float) and isinstance(fall, float)
    if span[1] == np.inf and not constant:
        rise, fall = _step_on(t, t1, t_on, CASADI), _step_on(t, t_off, t2, CASADI)
    if constant and rise - fall == 1.0:
        return ops.one
    return rise - fall


def tanh_step(t, v: float, ops=NUMPY):
    """s(t) = 0.5 tanh(t / v) (paper, α weights and the circumvent function)."""
    return 0.5 * ops.tanh(t / v)


def signed_gap(lo, hi, u_lo, u_hi):
    """Signed L∞ separation of boxes [lo, hi] and [u_lo, u_hi] (last axis = dimension).

    Positive: the boxes are apart by that much in the best-separating dimension; negative: they
    overlap (a point inside has minus its L∞ depth). Unbounded obstacle dimensions never separate.
    """
    with np.errstate(invalid="ignore"):
        gaps = np.maximum(np.asarray(u_lo) - hi, lo - np.asarray(u_hi))
    gaps = np.where(np.isnan(gaps), -np.inf, gaps)
    return gaps.max(axis=-1)
