"""The continuous-time certificate of the planar arm's model-free law (docs/design.md §13).

The law is the first-order feedforward law on the joint tube, v = ċ − κ r sat(e), and the torque
τ = K (v − q′): none of M, C, G. With σ = v − q′ the velocity error and the arm
M q″ + C q′ + G = τ + w, inside the tube (|e_i| < 1, so sat(e) = e):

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
* **start.** z(0) = K σ(0) − s X with X = M₁(q₀) v̇(0) + C₁ q₀′ + G₁(q₀) of the model's masses
  (exactly, v̇(0) known): |z(0)| is convex in the plant's mass scale s, so it is largest at an end
  of the declared range. Where the tube comes to rest, c̈ steps to 0 (by at most its last piece's
  end value, zero up to rounding for the minimum-effort tube): z steps once by ≤ λ_max |Δc̈|,
  added to Z.

The bounds are coupled (S through ē, v̄, v̇ into D̄_s and Ḋ̄_s, back to S); :func:`check_arm`
iterates them from zero and then verifies the fixed point with a margin: assuming |σ_i| ≤ S_i*,
|z| ≤ Z* gives strictly smaller bounds, so by the first-exit argument (σ, z, e are continuous:
the tube is C²) neither level is ever reached. The certificate also proves the joint-rate box
(|q′_i| ≤ v_max,i) and that the torque box is never met (|τ_i| ≤ u_max,i: the clip is inactive).
Its gains are continuous-time ones: a held torque loop is refused by the design.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from stt_sym.task.planar_arm import ArmBounds, arm_bounds, cos_range, sin_range
from stt_sym.verify.kinematics import kinematics

__all__ = ["ArmCheck", "check_arm", "tube_jerk"]

#: The largest invariant level ē accepted (the tube's interior, with room for rounding).
E_MAX = 0.99
#: Relative margin of the verified fixed point.
MARGIN = 1e-6
_ITERATIONS = 400


@dataclass(frozen=True)
class ArmCheck:
    """What :func:`check_arm` proved (per joint i where a tuple), and the first refusal."""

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

    def summary(self) -> str:
        def f(xs):
            return "(" + ", ".join(f"{x:.3g}" for x in xs) + ")"

        head = "arm certificate: " + ("PROVEN" if self.certified else "refused")
        return (
            f"{head} (continuous time, feedforward law κ = {self.kappa:g} 1/s, τ = K (v - q') with K = "
            f"{self.k_v:.4g} N m s/rad): ē {f(self.e_bar)}, |v - q'| <= {f(self.s_bound)} rad/s, |q'| <= "
            f"{f(self.qd_bound)} <= v_max {f(self.v_max)}, |tau| <= {f(self.tau_bound)} <= u_max "
            f"{f(self.u_max)} N m (|M v' + C q' + G| <= {f(self.d_bound)}, |tau - that| <= "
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


def _start(tube, arm, x0, kappa: float, k_v: float):
    """(σ(0), X) of module docstring: the law's rate error at the start and the model's D_s(0)."""
    c = tube.centre
    h = c.t_c / c.segments
    a = c.coefficients("centre")[0]
    rw = c.coefficients("half-width")[0]
    q0, qd0 = np.asarray(x0[:2], dtype=float), np.asarray(x0[2:], dtype=float)
    c0, cd0, cdd0, r0 = a[0], a[1] / h, 2.0 * a[2] / h**2, rw[0]
    e0 = (q0 - c0) / r0
    v0 = cd0 - kappa * r0 * np.clip(e0, -1.0, 1.0)
    sigma0 = v0 - qd0
    vdot0 = cdd0 + kappa**2 * r0 * e0 + kappa * sigma0
    M, cq, G = (np.asarray(ca.DM(v)).ravel() for v in arm.dynamics(ca.DM(q0), ca.DM(qd0), 1.0))
    X = M.reshape(2, 2) @ vdot0 + cq + G
    return sigma0, X, np.abs(e0)


def check_arm(tube, arm, box, kappa: float, k_v: float, x0, t_end: float | None = None) -> ArmCheck:
    """The certificate of module docstring for ``arm`` (a :class:`~stt_sym.task.planar_arm.PlanarArm`:
    its lengths, masses, gravity, declared mass range, v_max, u_max and w̄ on the torques) on the
    joint ``tube`` (minimum-effort, over y = q) with the feedforward law of gain ``kappa`` and the
    torque gain ``k_v``, from ``x0`` = (q, q′); ``box`` = (lo, hi) the joint box the tube allows."""
    t_end = float(t_end if t_end is not None else tube.plan.t_end)
    kin = kinematics(tube, t_end)
    lo, hi = (np.asarray(v, dtype=float) for v in box)
    b: ArmBounds = arm_bounds(lo, hi, arm.lengths, arm.masses, arm.gravity, arm.mass_range)
    model = arm_bounds(lo, hi, arm.lengths, arm.masses, arm.gravity, (1.0, 1.0))
    cond = model.cond
    (l1, l2), (m1, m2) = arm.lengths, arm.masses
    s_lo, s_hi = (float(v) for v in arm.mass_range)
    g = float(arm.gravity)
    v_max, u_max = np.asarray(arm.v_max, dtype=float), np.asarray(arm.u_max, dtype=float)
    w2 = math.sqrt(2.0) * float(arm.w_bar)
    # |M_ij| over the box at the heaviest masses (M11 ≥ 0 since (m1+m2) l1² + m2 l2² ≥ 2 m2 l1 l2).
    c2_lo, c2_hi = cos_range(lo[1], hi[1])
    m11 = s_hi * ((m1 + m2) * l1**2 + m2 * l2**2 + 2 * m2 * l1 * l2 * c2_hi)
    m12 = s_hi * (m2 * l2**2 + m2 * l1 * l2 * max(abs(c2_lo), abs(c2_hi)))
    m22 = s_hi * m2 * l2**2
    m_abs = np.array([[m11, m12], [m12, m22]])
    hc = s_hi * m2 * l1 * l2  # |d h / d q2| ≤ (h = −m2 l1 l2 sin q2)
    sn1 = max(abs(v) for v in sin_range(lo[0], hi[0]))
    sn12 = max(abs(v) for v in sin_range(lo[0] + lo[1], hi[0] + hi[1]))
    jerk = tube_jerk(tube)
    r_min, r_max, cdot, rdot, cddot = kin.r_min, kin.r_max, kin.cdot, kin.rdot, kin.cddot
    denom = kappa * r_min - rdot
    sigma0, X, e0 = _start(tube, arm, x0, kappa, k_v)
    z0 = max(float(np.linalg.norm(k_v * sigma0 - s * X)) for s in (s_lo, s_hi))
    # Where the tube comes to rest its c̈ may step (by rounding, or a spline that ends moving): D_s
    # steps by M Δc̈ and z by as much, once; added to the level z had before the step.
    z_step = b.lam_max * float(np.linalg.norm(_end_acceleration(tube)))
    grav = np.asarray(b.gravity, dtype=float)

    def bounds(S: np.ndarray, Z: float):
        """Everything that |σ_i| ≤ S_i and |z| ≤ Z imply (module docstring); None: no level."""
        if np.any(denom <= 0):
            return None
        e_bar = np.maximum(e0, (S / denom).max(axis=0)) * (1 + 1e-9)
        V = (cdot + kappa * r_max * e_bar).max(axis=0)
        qd = V + S
        A = (cddot + kappa**2 * r_max * e_bar).max(axis=0) + kappa * S
        d_bar = m_abs @ A + np.asarray(b.coriolis_torque(qd)) + grav
        sig_dot = (Z + w2) / b.lam_min  # |σ̇| = |M⁻¹ (z + w)|
        q_dd = float(np.linalg.norm(A)) + sig_dot  # |q″| ≤ |v̇| + |σ̇|
        v_dd = jerk + kappa**3 * (r_max * e_bar).max(axis=0) + kappa**2 * S + kappa * sig_dot
        h_abs = b.coriolis
        m_dot_vd = hc * qd[1] * (1 + math.sqrt(2.0)) * float(np.linalg.norm(A))  # ‖[[2,1],[1,0]]‖ = 1+√2
        dc = np.array([
            hc * qd[1] * (2 * qd[0] * qd[1] + qd[1] ** 2) + h_abs * 2 * q_dd * (qd[0] + 2 * qd[1]),
            hc * qd[1] * qd[0] ** 2 + h_abs * 2 * qd[0] * q_dd,
        ])  # fmt: skip
        dg = g * s_hi * np.array([
            (m1 + m2) * l1 * sn1 * qd[0] + m2 * l2 * sn12 * (qd[0] + qd[1]),
            m2 * l2 * sn12 * (qd[0] + qd[1]),
        ])  # fmt: skip
        d_dot = m_dot_vd + b.lam_max * float(np.linalg.norm(v_dd)) + float(np.linalg.norm(dc))
        d_dot += float(np.linalg.norm(dg))
        z_inf = math.sqrt(cond) * w2 + b.lam_max * d_dot / k_v
        z_new = max(z0, z_inf) + z_step
        tau = d_bar + z_new
        return dict(e_bar=e_bar, V=V, qd=qd, A=A, d_bar=d_bar, d_dot=d_dot, z_inf=z_inf, z=z_new, tau=tau,
                    S=tau / k_v)  # fmt: skip

    def result(ok, why, S, Z, out):
        nan2 = (math.nan, math.nan)

        def t(key):
            return nan2 if out is None else tuple(float(x) for x in out[key])

        return ArmCheck(
            ok, why, float(kappa), float(k_v), t("e_bar"), tuple(float(x) for x in S), t("V"), t("qd"),
            t("A"), t("d_bar"), t("tau"), float(Z), float(z0),
            math.nan if out is None else float(out["z_inf"]),
            math.nan if out is None else float(out["d_dot"]), float(cond), tuple(v_max.tolist()),
            tuple(u_max.tolist()),
        )  # fmt: skip

    if np.any(denom <= 0):
        i = int(np.argmax(np.any(denom <= 0, axis=0)))
        return result(False, f"κ r_{i + 1} + ṙ_{i + 1} <= 0 somewhere: the tube shrinks faster than κ = "
                      f"{kappa:g} closes", np.zeros(2), z0, None)  # fmt: skip
    S, Z = np.zeros(2), z0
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
    for i in range(2):
        if out["e_bar"][i] >= E_MAX:
            reason = (
                f"no invariant level in the joint tube for q{i + 1}: ē = {out['e_bar'][i]:.3g} >= {E_MAX:g} "
                f"(|v - q'| <= {S_star[i]:.3g} rad/s against κ r)"
            )
            break
    if not reason:
        for i in range(2):
            if out["qd"][i] > v_max[i]:
                reason = f"v_max = {v_max[i]:g} cannot hold: certified |q'{i + 1}| <= {out['qd'][i]:.3f}"
                break
    if not reason:
        for i in range(2):
            if out["tau"][i] > u_max[i]:
                reason = (
                    f"u_max = {u_max[i]:g} N m cannot hold: certified |tau{i + 1}| <= {out['tau'][i]:.4g} = "
                    f"|M v' + C q' + G| <= {out['d_bar'][i]:.4g} + {Z_star:.4g} (start {z0:.4g}, ultimate "
                    f"{out['z_inf']:.4g})"
                )
                break
    return result(not reason, reason, S_star, Z_star, out)
