"""Elementary tube geometry, written once for both numeric (NumPy) and symbolic (CasADi) use.

Every function takes an ``ops`` namespace (:data:`NUMPY` or :data:`CASADI`), so the avoidance plan
evaluates exactly the expressions that the CasADi tubes are built from. The singular points of the
paper's warp ``tanh(t / (t_c - t))`` are removed by clamping arguments where the result is already
exact in double precision, so no NaN or inf can arise for any real input, in values or derivatives.
"""

from __future__ import annotations

from types import SimpleNamespace

import casadi as ca
import numpy as np

__all__ = ["CASADI", "NUMPY", "bump", "progress", "rho", "smooth_step", "warp_inverse"]

NUMPY = SimpleNamespace(tanh=np.tanh, where=np.where, fmin=np.minimum, fmax=np.maximum, name="numpy")
CASADI = SimpleNamespace(tanh=ca.tanh, where=ca.if_else, fmin=ca.fmin, fmax=ca.fmax, name="casadi")

#: tanh(x) == 1.0 exactly in IEEE double for x > 19.06; beyond this argument nothing changes.
_WARP_ARG_MAX = 40.0
#: σ(τ) is exactly 0 (1) in double for τ ≤ 0.02 (τ ≥ 0.98), since tanh(24.5) == 1.0.
_STEP_EPS = 0.02


def progress(t, t_c: float, ops=NUMPY):
    """r(t) = tanh(t / (t_c - t)) for t < t_c and 1 after (the warp of paper eq. (rho)).

    The denominator is floored at t_c / 41: there the argument is >= 40 and tanh is already 1.0 in
    double precision, so the value is exact while the singular point t = t_c is never evaluated.
    """
    denom = ops.fmax(t_c - t, t_c / (_WARP_ARG_MAX + 1.0))
    return ops.where(t < t_c, ops.tanh(t / denom), 1.0 + 0.0 * t)


def rho(t, s_lo, t_lo, t_c: float, ops=NUMPY):
    """Reachability margin ρ_i(t) = Ŝlo_i + (T̂lo_i - Ŝlo_i) r(t) (docs/design.md §2.1, paper eq. (rho))."""
    return s_lo + (t_lo - s_lo) * progress(t, t_c, ops)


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


def bump(t, t1: float, t_on: float, t_off: float, t2: float, ops=NUMPY):
    """b(t): 0 before t1, rises to 1 on [t1, t_on], 1 on the hold [t_on, t_off], 0 after t2."""
    return smooth_step((t - t1) / (t_on - t1), ops) - smooth_step((t - t_off) / (t2 - t_off), ops)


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
