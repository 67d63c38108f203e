"""The extra proven checks of a second-order robot's held loop (docs/design.md §13).

The positions' tube is the output loop's: :func:`stt_sym.verify.certify.certify` and
:func:`stt_sym.verify.sampled.certify_sampled` on the loop of :mod:`stt_sym.task.second_order`
prove |e_i(t)| ≤ ē_i for the output y = q + β q′. What they take for granted, and what is proven
here from ē and the tube's proven per-tick kinematics (:func:`stt_sym.verify.kinematics.kinematics`):

* **velocity** |q′_i(t)| ≤ v̄_i = max(|q′_i(0)|, V_i + λ w̄) ≤ v_max,i, V_i the largest |v_k,i| of
  the law at |e| ≤ ē (on a tick q′ is the convex combination (1 − τ/λ) q′_k + (τ/λ) v_k plus
  ∫w, τ ≤ h = λ, so the level V + λ w̄ is invariant);
* **input** |u_i| ≤ ū_i = max(|s_i(0)|/λ, max_k Δv_k,i/h + w̄) ≤ u_max,i, s = v − q′: at λ = h
  u_{k+1} = (v_{k+1} − v_k − ∫w)/h exactly, and the law's step over a tick is bounded by
  Δv_k ≤ h C̈_k + σ_k L_ψ Δe_k (+ κ h Ṙ_k ψ(ē) for the feedforward law, whose σ = κ r moves), with
  Δe_k ≤ h (σ_k ψ(ē) + D + h C̈_k/2 + Ṙ_k ē)/r_min,k and D = F̄ + β w̄ the loop's drift and
  disturbance bounds. The drift F̄ assumed |u| ≤ u_max: by induction over the ticks (ū ≤ u_max
  on the ticks before holds the certificate's hypothesis on the next one) the two are consistent;
* **offset** |q_i − y_i| = β |q′_i| ≤ β v̄_i ≤ ℓ_i = β v_max,i, the translation of the sets.

Only the feedforward and soft laws (bounded ψ′) are taken; a continuous-time design has no ē and
is refused by the design.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from stt_sym.verify.kinematics import kinematics

__all__ = ["SecondOrderCheck", "check_second_order"]


@dataclass(frozen=True)
class SecondOrderCheck:
    """What :func:`check_second_order` proved (per position i), and the first refusal."""

    certified: bool
    reason: str
    e_bar: tuple[float, ...]
    v_peak: tuple[float, ...]  # V_i: the law's command
    v_bound: tuple[float, ...]  # v̄_i: the velocity
    u_bound: tuple[float, ...]  # ū_i: the input
    u_start: tuple[float, ...]  # |s_i(0)|/λ
    offset: tuple[float, ...]  # β v̄_i
    ell: tuple[float, ...]  # β v_max,i (the sets' translation)
    v_max: tuple[float, ...]
    u_max: tuple[float, ...]
    accel_peak: tuple[float, ...]  # max |c̈_i| of the tube
    worst_time: tuple[float, ...]  # where Δv_k/h peaks

    def summary(self) -> str:
        def f(xs):
            return "(" + ", ".join(f"{x:.3f}" for x in xs) + ")"

        head = "second-order checks: " + ("proven" if self.certified else "refused")
        return (
            f"{head}: |q'| <= {f(self.v_bound)} <= v_max {f(self.v_max)}; |u| <= {f(self.u_bound)} <= "
            f"u_max {f(self.u_max)} (tube accel {f(self.accel_peak)}); |q - y| <= {f(self.offset)} <= ℓ "
            f"{f(self.ell)}" + ("" if self.certified else f"; {self.reason}")
        )

    def to_dict(self) -> dict:
        return {
            "certified": self.certified,
            "reason": self.reason,
            "e_bar": list(self.e_bar),
            "v_peak": list(self.v_peak),
            "v_bound": list(self.v_bound),
            "u_bound": list(self.u_bound),
            "u_start": list(self.u_start),
            "offset_bound": list(self.offset),
            "ell": list(self.ell),
            "v_max": list(self.v_max),
            "u_max": list(self.u_max),
            "tube_accel_peak": list(self.accel_peak),
        }


def check_second_order(
    tube, robot, law, sampled, v0_command, qd0, t_end: float | None = None
) -> SecondOrderCheck:
    """The velocity, input and offset checks of module docstring for the held loop of ``robot`` (a
    :class:`~stt_sym.task.second_order.SecondOrderRobot` with a period) on ``tube`` with ``law``,
    given its certificate ``sampled``, the law's command at t = 0, ``v0_command`` (the output's
    v(0) at y(0)), and the robot's initial velocity ``qd0``."""
    h, lam, beta, w = robot.period, robot.lam, robot.beta, robot.w_bar
    k = robot.m
    v_max, u_max = np.asarray(robot.v_max, dtype=float), np.asarray(robot.u_max, dtype=float)
    qd0 = np.asarray(qd0, dtype=float)
    e = np.asarray(sampled.e_bar, dtype=float)
    t_end = float(t_end if t_end is not None else tube.plan.t_end)
    ticks = max(1, math.ceil(t_end / h - 1e-9)) + 1
    _c_min, _c_max, r_min, r_max, cdot, rdot, cddot, *_ = kinematics(tube, t_end).windows(h, ticks)
    sigma = np.maximum(law.scale(r_min), law.scale(r_max))  # the law's scale on the tick (K, k)
    psi, dpsi = law.psi(e), law.dpsi_max(e)
    V = np.maximum((cdot + sigma * psi).max(axis=0), np.asarray(sampled.u_peak, dtype=float))
    v_bar = np.maximum(np.abs(qd0), V + lam * w)
    D = robot.drift + beta * w
    de = h * (sigma * psi + D + h * cddot / 2 + rdot * e) / r_min
    moving = law.kappa * h * rdot * psi if law.shape == "feedforward" else 0.0  # σ = κ r
    dv = (h * cddot + sigma * dpsi * de + moving) / h  # (K, k): the law's |Δv_k| / h
    s0 = np.abs(np.asarray(v0_command, dtype=float) - qd0)
    u_start = s0 / lam
    u_bar = np.maximum(u_start, dv.max(axis=0) + w)
    offset = beta * v_bar
    ell = beta * v_max
    reason = ""
    for i in range(k):
        if v_bar[i] > v_max[i]:
            reason = (
                f"v_max = {v_max[i]:g} cannot hold: certified |q'{i + 1}| <= {v_bar[i]:.3f} (tube speed "
                f"{cdot[:, i].max():.3f} + feedback {V[i] - cdot[:, i].max():.3f} + λw̄ {lam * w:.3g})"
            )
            break
    if not reason:
        for i in range(k):
            if u_bar[i] > u_max[i]:
                if u_start[i] >= dv[:, i].max() + w:
                    reason = (
                        f"start velocity |q'{i + 1}(0)| needs |s(0)|/λ = {u_start[i]:.3g} > u_max = "
                        f"{u_max[i]:g}: "
                        "the tube does not start at the robot's velocity"
                    )
                else:
                    j = int(np.argmax(dv[:, i]))
                    reason = (
                        f"u_max = {u_max[i]:g} cannot hold: certified |u{i + 1}| <= {u_bar[i]:.3f} "
                        f"(|v'| <= {dv[j, i]:.3f} near t = {j * h:.1f} s, tube accel {cddot[j, i]:.3f})"
                    )
                break
    if not reason:  # sound once the velocity holds; stated, not assumed
        for i in range(k):
            if offset[i] > ell[i]:
                reason = f"offset |q{i + 1} - y{i + 1}| <= {offset[i]:.4g} exceeds ℓ = {ell[i]:.4g}"
                break
    worst = tuple(float(np.argmax(dv[:, i]) * h) for i in range(k))
    return SecondOrderCheck(
        not reason,
        reason,
        tuple(e.tolist()),
        tuple(V.tolist()),
        tuple(v_bar.tolist()),
        tuple(u_bar.tolist()),
        tuple(u_start.tolist()),
        tuple(offset.tolist()),
        tuple(ell.tolist()),
        tuple(v_max.tolist()),
        tuple(u_max.tolist()),
        tuple(cddot.max(axis=0).tolist()),
        worst,
    )
