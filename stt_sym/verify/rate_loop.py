"""The continuous-time certificate of a second-order robot's model-free rate loop (docs/design.md §13).

The robot is M(q) q″ + C(q, q′) q′ + G(q) = τ + w (the planar arm; the double integrator is M = I,
C = G = 0), its plant's M, C, G the model's times a scale s in a declared range. The law is the
first-order feedforward law on the tube over y = q, v = ċ − κ r sat(e), and τ = K (v − q′): none of
M, C, G. What the certificate needs of the model over the box the tube allows is a
:class:`RateLoopModel`. With σ = v − q′ the rate error, inside the tube (|e_i| < 1, sat(e) = e):

* **output loop.** q̇ = v − σ, so r ė = −(κ r + ṙ) e − σ: at |e_i| = ē_i the error turns back
  whenever ē_i > S_i / (κ r_i + ṙ_i) on every cell, |σ_i| ≤ S_i. Then |v_i| ≤ V_i = max(|ċ_i| +
  κ r_i ē_i), |q′_i| ≤ V_i + S_i, and v̇ = c̈ + κ² r e + κ σ, v̈ = c⃛ − κ³ r e − κ² σ + κ σ̇.
* **torque loop.** τ = K σ gives τ̇ = −K M⁻¹ (τ − D_s + w) with D_s = M v̇ + C q′ + G, so
  z = τ − D_s obeys ż = −K M⁻¹ (z + w) − Ḋ_s. With V = ½|z|² and the M⁻¹ inner product
  (a = ‖z‖_{M⁻¹} ≥ |z|/√λ_max, ‖w‖_{M⁻¹} ≤ |w|/√λ_min, both of the same M(q(t))),
  V̇ ≤ −(K/λ_max) |z| (|z| − √cond |w|) + |z| |Ḋ_s|, so |z| ≤ Z = max(|z(0)|, Z∞),
  Z∞ = √cond(M) ‖w‖ + λ_max Ḋ̄_s / K. cond(M) does not depend on the mass scale (M scales with
  it), so it is the model's over the joint box; λ_max is at the heaviest declared masses.
  |τ_i| ≤ |D_s,i| + Z and S_i = (D̄_s,i + Z) / K close the loop. σ̇ = −M⁻¹ (z + w) and
  q″ = v̇ − σ̇ bound Ḋ_s = Ṁ v̇ + M v̈ + d(C q′)/dt + Ġ.
* **a constant diagonal M** (the double integrator, :attr:`RateLoopModel.decoupled`): each
  u_i = K σ_i is a first-order filter of D_s,i − w_i, so |u_i| ≤ max(|u_i(0)|, D̄_s,i + w̄): no
  triangle, no Ḋ_s, no start step.
* **start.** z(0) = K σ(0) − s X with X = M₁(q₀) v̇(0) + C₁ q₀′ + G₁(q₀) of the model's masses
  (exactly, v̇(0) known): |z(0)| is convex in the plant's mass scale s, so it is largest at an end
  of the declared range. Where the tube comes to rest, c̈ steps to 0 (by at most its last piece's
  end value, zero up to rounding for the minimum-effort tube): z steps once by ≤ λ_max |Δc̈|,
  added to Z.

The bounds are coupled (S through ē, v̄, v̇ into D̄_s and Ḋ̄_s, back to S); :func:`check_rate_loop`
iterates them from zero and then verifies the fixed point with a margin: assuming |σ_i| ≤ S_i*,
|z| ≤ Z* gives strictly smaller bounds, so by the first-exit argument (σ, z, e are continuous:
the tube is C²) neither level is ever reached. The certificate also proves the joint-rate box
(|q′_i| ≤ v_max,i) and that the torque box is never met (|τ_i| ≤ u_max,i: the clip is inactive).
Its gains are continuous-time ones: a held torque loop is refused by the design.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from stt_sym.task.rate_model import RateLoopModel
from stt_sym.verify.kinematics import kinematics

__all__ = ["RateLoopCheck", "RateLoopModel", "check_rate_loop", "tube_jerk"]

#: The largest invariant level ē accepted (the tube's interior, with room for rounding).
E_MAX = 0.99
#: Relative margin of the verified fixed point.
MARGIN = 1e-6
_ITERATIONS = 400


@dataclass(frozen=True)
class RateLoopCheck:
    """What :func:`check_rate_loop` proved (per joint i where a tuple), and the first refusal."""

    certified: bool
    reason: str
    kappa: float
    k_v: float
    e_bar: tuple[float, ...]
    s_bound: tuple[float, ...]  # |v_i − q′_i| ≤
    v_peak: tuple[float, ...]  # |v_i| ≤ (the joint-rate command)
    qd_bound: tuple[float, ...]  # |q′_i| ≤
    vdot_bound: tuple[float, ...]  # |v̇_i| ≤
    d_bound: tuple[float, ...]  # |D_s,i| = |(M v̇ + C q′ + G)_i| ≤
    tau_bound: tuple[float, ...]  # |τ_i| ≤
    z_bound: float  # |τ − D_s| ≤ Z
    z_start: float  # |z(0)| ≤
    z_inf: float  # Z∞
    ddot_bound: float  # |Ḋ_s| ≤
    cond: float  # cond M over the joint box (mass-scale free)
    v_max: tuple[float, ...]
    u_max: tuple[float, ...]
    units: tuple[str, str, str, str] = ("tau", "N m", "rad/s", "N m s/rad")
    decoupled: bool = False

    def summary(self) -> str:
        def f(xs):
            return "(" + ", ".join(f"{x:.3g}" for x in xs) + ")"

        u, unit, rate, gain = self.units
        head = "rate-loop certificate: " + ("PROVEN" if self.certified else "refused")
        if self.decoupled:
            return (
                f"{head} (continuous time, feedforward law κ = {self.kappa:g} 1/s, {u} = K (v - q') with K = "
                f"{self.k_v:.4g} {gain}): ē {f(self.e_bar)}, |v - q'| <= {f(self.s_bound)} {rate}, |q'| <= "
                f"{f(self.qd_bound)} <= v_max {f(self.v_max)}, |{u}| <= {f(self.tau_bound)} <= u_max "
                f"{f(self.u_max)} {unit} (each {u}_i filters v'_i - w_i: |{u}_i| <= max(|{u}_i(0)| = "
                f"{self.z_start:.3g}, |v'_i| + w̄), |v'| <= {f(self.vdot_bound)})"
                + ("" if self.certified else f"; {self.reason}")
            )
        return (
            f"{head} (continuous time, feedforward law κ = {self.kappa:g} 1/s, {u} = K (v - q') with K = "
            f"{self.k_v:.4g} {gain}): ē {f(self.e_bar)}, |v - q'| <= {f(self.s_bound)} {rate}, |q'| <= "
            f"{f(self.qd_bound)} <= v_max {f(self.v_max)}, |{u}| <= {f(self.tau_bound)} <= u_max "
            f"{f(self.u_max)} {unit} (|M v' + C q' + G| <= {f(self.d_bound)}, |{u} - that| <= "
            f"{self.z_bound:.3g}: "
            f"start {self.z_start:.3g}, ultimate {self.z_inf:.3g}; cond M {self.cond:.3g})"
            + ("" if self.certified else f"; {self.reason}")
        )

    def to_dict(self) -> dict:
        out = {k: getattr(self, k) for k in self.__dataclass_fields__}
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in out.items()}


def tube_jerk(tube) -> np.ndarray:
    """max |c⃛_i| of the minimum-effort tube's centre (cubic pieces: 6 |a₃| / h³ per piece)."""
    c = tube.centre
    h = c.t_c / c.segments
    return 6.0 * np.abs(c.coefficients("centre")[:, 3, :]).max(axis=0) / h**3


def _end_acceleration(tube) -> np.ndarray:
    """c̈ at the end of the centre's last piece (the tube is at rest after it: c̈ = 0)."""
    c = tube.centre
    h = c.t_c / c.segments
    a = c.coefficients("centre")[-1]
    return (2.0 * a[2] + 6.0 * a[3]) / h**2


def _start(tube, model: RateLoopModel, x0, kappa: float):
    """(σ(0), X, |e(0)|) of module docstring: the law's rate error at the start, the model's D_s(0)."""
    c = tube.centre
    h = c.t_c / c.segments
    a = c.coefficients("centre")[0]
    rw = c.coefficients("half-width")[0]
    k = model.k
    q0, qd0 = np.asarray(x0[:k], dtype=float), np.asarray(x0[k:], dtype=float)
    c0, cd0, cdd0, r0 = a[0], a[1] / h, 2.0 * a[2] / h**2, rw[0]
    e0 = (q0 - c0) / r0
    v0 = cd0 - kappa * r0 * np.clip(e0, -1.0, 1.0)
    sigma0 = v0 - qd0
    vdot0 = cdd0 + kappa**2 * r0 * e0 + kappa * sigma0
    X = np.asarray(model.start(q0, qd0, vdot0), dtype=float)
    return sigma0, X, np.abs(e0)


def check_rate_loop(
    tube, model: RateLoopModel, kappa: float, k_v: float, x0, t_end: float | None = None
) -> RateLoopCheck:
    """The certificate of module docstring for the robot ``model`` states on the ``tube`` over
    y = q (minimum-effort, :class:`~stt_sym.tubes.optimal.OptimalTube`) with the feedforward law of
    gain ``kappa`` and the rate gain ``k_v``, from ``x0`` = (q, q′)."""
    t_end = float(t_end if t_end is not None else tube.plan.t_end)
    kin = kinematics(tube, t_end)
    k = model.k
    s_lo, s_hi = (float(v) for v in model.scales)
    v_max, u_max = np.asarray(model.v_max, dtype=float), np.asarray(model.u_max, dtype=float)
    w2 = math.sqrt(k) * float(model.w_bar)
    m_abs, cond = np.asarray(model.m_abs, dtype=float), float(model.cond)
    lam_min, lam_max = float(model.lam_min), float(model.lam_max)
    jerk = tube_jerk(tube)
    r_min, r_max, cdot, rdot, cddot = kin.r_min, kin.r_max, kin.cdot, kin.rdot, kin.cddot
    denom = kappa * r_min - rdot
    sigma0, X, e0 = _start(tube, model, x0, kappa)
    u0 = np.abs(k_v * sigma0)  # the law's input at the start
    z0 = max(float(np.linalg.norm(k_v * sigma0 - s * X)) for s in (s_lo, s_hi))
    # Where the tube comes to rest its c̈ may step (by rounding, or a spline that ends moving): D_s
    # steps by M Δc̈ and z by as much, once; added to the level z had before the step.
    z_step = lam_max * float(np.linalg.norm(_end_acceleration(tube)))
    if model.decoupled:
        z0 = float(np.max(u0))  # reported as the start: |u_i(0)|

    def bounds(S: np.ndarray, Z: float):
        """Everything that |σ_i| ≤ S_i and |z| ≤ Z imply (module docstring); None: no level."""
        if np.any(denom <= 0):
            return None
        e_bar = np.maximum(e0, (S / denom).max(axis=0)) * (1 + 1e-9)
        V = (cdot + kappa * r_max * e_bar).max(axis=0)
        qd = V + S
        A = (cddot + kappa**2 * r_max * e_bar).max(axis=0) + kappa * S
        d_bar = m_abs @ A + np.asarray(model.bias(qd), dtype=float)
        sig_dot = (Z + w2) / lam_min  # |σ̇| = |M⁻¹ (z + w)|
        q_dd = float(np.linalg.norm(A)) + sig_dot  # |q″| ≤ |v̇| + |σ̇|
        v_dd = jerk + kappa**3 * (r_max * e_bar).max(axis=0) + kappa**2 * S + kappa * sig_dot
        d_dot = lam_max * float(np.linalg.norm(v_dd))
        d_dot += float(model.bias_rate(qd, float(np.linalg.norm(A)), q_dd))
        if model.decoupled:  # a filter per input (RateLoopModel.decoupled): no triangle, no Ḋ_s
            z_inf, d_dot = float(model.w_bar), 0.0
            tau = np.maximum(u0, d_bar + model.w_bar)
            return dict(e_bar=e_bar, V=V, qd=qd, A=A, d_bar=d_bar, d_dot=d_dot, z_inf=z_inf,
                        z=z0, tau=tau, S=tau / k_v)  # fmt: skip
        z_inf = math.sqrt(cond) * w2 + lam_max * d_dot / k_v
        z_new = max(z0, z_inf) + z_step
        tau = d_bar + z_new
        return dict(e_bar=e_bar, V=V, qd=qd, A=A, d_bar=d_bar, d_dot=d_dot, z_inf=z_inf, z=z_new, tau=tau,
                    S=tau / k_v)  # fmt: skip

    def result(ok, why, S, Z, out):
        nans = (math.nan,) * k

        def t(key):
            return nans if out is None else tuple(float(x) for x in out[key])

        return RateLoopCheck(
            ok, why, float(kappa), float(k_v), t("e_bar"), tuple(float(x) for x in S), t("V"), t("qd"),
            t("A"), t("d_bar"), t("tau"), float(Z), float(z0),
            math.nan if out is None else float(out["z_inf"]),
            math.nan if out is None else float(out["d_dot"]), float(cond), tuple(v_max.tolist()),
            tuple(u_max.tolist()), (model.what, model.unit, model.rate_unit, model.gain_unit),
            model.decoupled,
        )  # fmt: skip

    if np.any(denom <= 0):
        i = int(np.argmax(np.any(denom <= 0, axis=0)))
        return result(False, f"κ r_{i + 1} + ṙ_{i + 1} <= 0 somewhere: the tube shrinks faster than κ = "
                      f"{kappa:g} closes", np.zeros(k), z0, None)  # fmt: skip
    S, Z = np.zeros(k), z0
    out = None
    for _ in range(_ITERATIONS):
        out = bounds(S, Z)
        if np.any(out["e_bar"] >= E_MAX) or np.any(out["tau"] > 1e3 * u_max):
            break
        S_new, Z_new = np.maximum(S, out["S"]), max(Z, out["z"])
        if np.all(S_new <= S * (1 + 1e-12)) and Z_new <= Z * (1 + 1e-12):
            break
        S, Z = S_new, Z_new
    # Verify the fixed point with a margin: the assumed levels must give strictly smaller ones.
    S_star, Z_star = S * (1 + MARGIN) + 1e-12, Z * (1 + MARGIN) + 1e-12
    out = bounds(S_star, Z_star)
    if not (np.all(out["S"] < S_star) and out["z"] < Z_star):
        return result(False, "the coupled bounds have no fixed point (the gain cannot dominate the model's "
                      "bounds)", S_star, Z_star, out)  # fmt: skip
    reason = ""
    for i in range(k):
        if out["e_bar"][i] >= E_MAX:
            reason = (
                f"no invariant level in the joint tube for q{i + 1}: ē = {out['e_bar'][i]:.3g} >= {E_MAX:g} "
                f"(|v - q'| <= {S_star[i]:.3g} rad/s against κ r)"
            )
            break
    if not reason:
        for i in range(k):
            if out["qd"][i] > v_max[i]:
                reason = f"v_max = {v_max[i]:g} cannot hold: certified |q'{i + 1}| <= {out['qd'][i]:.3f}"
                break
    if not reason:
        for i in range(k):
            if out["tau"][i] > u_max[i]:
                reason = (
                    f"u_max = {u_max[i]:g} {model.unit} cannot hold: certified |{model.what}{i + 1}| <= "
                    f"{out['tau'][i]:.4g} = "
                    f"|M v' + C q' + G| <= {out['d_bar'][i]:.4g} + {Z_star:.4g} (start {z0:.4g}, ultimate "
                    f"{out['z_inf']:.4g})"
                )
                break
    return result(not reason, reason, S_star, Z_star, out)
