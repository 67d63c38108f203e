"""What the continuous-time certificate of a model-free rate loop needs of a second-order robot
(:mod:`stt_sym.verify.rate_loop`, docs/design.md §13): sound bounds of its M, C, G over a joint box."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

__all__ = ["RateLoopModel"]


@dataclass(frozen=True)
class RateLoopModel:
    """What :func:`check_rate_loop` needs of a robot M q″ + C q′ + G = τ + w over the joint box
    the tube allows and the declared scale range [s_lo, s_hi] of M, C, G (sound bounds):

    ``m_abs`` |M_ij| ≤ (k, k); ``lam_min`` ≤ λ_min(M) and ``lam_max`` ≥ λ_max(M) over the box and
    the range; ``cond`` ≥ λ_max/λ_min of one M (the scale cancels); ``bias(qd)`` per component
    |C q′ + G| ≤ for |q′_i| ≤ qd_i; ``bias_rate(qd, vdot, qdd)`` ≥ |Ṁ v̇ + d(C q′)/dt + Ġ|₂ for
    |v̇|₂ ≤ vdot, |q″|₂ ≤ qdd; ``start(q0, qd0, vdot0)`` the model's (s = 1) M v̇ + C q′ + G at the
    start; ``w_bar`` ‖w‖∞ ≤; ``v_max``, ``u_max`` the rate and input boxes."""

    k: int
    m_abs: np.ndarray
    lam_min: float
    lam_max: float
    cond: float
    bias: Callable
    bias_rate: Callable
    start: Callable
    scales: tuple[float, float]
    w_bar: float
    v_max: tuple[float, ...]
    u_max: tuple[float, ...]
    what: str = "tau"  # the input's name, its unit, the rate's unit, the gain K's unit
    unit: str = "N m"
    rate_unit: str = "rad/s"
    gain_unit: str = "N m s/rad"
    #: M is a constant diagonal (the double integrator): each u_i = K σ_i is then a first-order
    #: filter, u̇_i = −(K/m_i) (u_i − D_s,i + w_i), so |u_i| ≤ max(|u_i(0)|, D̄_s,i + w̄) exactly.
    decoupled: bool = False
