"""The planar two-link arm in joint space, driven by torques, with a model-free law (docs/design.md §13).

State (q1, q2, q1′, q2′), input τ = (τ1, τ2), M(q) q″ + C(q, q′) q′ + G(q) = τ + w, links l1, l2 with
point masses m1, m2 at their ends, gravity g along −y of the arm's plane (q1 from the x axis):

    M = [[(m1 + m2) l1² + m2 l2² + 2 m2 l1 l2 cos q2,  m2 l2² + m2 l1 l2 cos q2],
         [m2 l2² + m2 l1 l2 cos q2,                    m2 l2²]]
    C = h [[q2′, q1′ + q2′], [−q1′, 0]],  h = −m2 l1 l2 sin q2
    G = g [(m1 + m2) l1 cos q1 + m2 l2 cos(q1 + q2),  m2 l2 cos(q1 + q2)]

The plant's masses are the model's times a factor s in the declared range (``[system] gain_range``);
S, T and the obstacles are boxes of (q1, q2), ``v_max`` bounds the joint rates, ``u_max`` the torques.

**The law** uses none of M, C, G: the tube is over y = q (with an unknown M the look-ahead output
has no exact form), the first-order STT law gives a joint-rate command v, and τ = K_v (v − q′),
clipped to the torque box. With s = v − q′ and W = ½ sᵀ M s, Ṁ − 2C skew,

    Ẇ ≤ −(K_v − c_C v̄) |s|² + |s| Φ,   Φ = λ_max(M) |v̇| + ‖C q′‖ + ‖G‖ + ‖w‖,

so |s| ≤ S = √(λ_max/λ_min) Φ / (K_v − c_C v̄) is invariant, and the output loop is the first-order
loop ẏ = v − s with the disturbance |s_i| ≤ S; |q′| ≤ V + S and |τ_i| ≤ K_v S. The torque bound this
certificate can state is therefore at least √(λ_max/λ_min) (‖G‖ + ‖w‖) for every gain (K_v S ≥
√cond · Φ). :func:`arm_bounds` gives the sound bounds of M's eigenvalues, |G_i| and c_C over a joint
box and the mass range (exact extremes of cos and sin over intervals; λ_min of the affine family
M(cos q2) is concave and λ_max convex in cos q2, so both take their extremes at the interval's ends).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from stt_sym.memo import memoised
from stt_sym.task.second_order import SecondOrderRobot
from stt_sym.task.spec import GRAVITY, Spec
from stt_sym.task.systems import constant_bounds, make_system

__all__ = [
    "ArmBounds",
    "PlanarArm",
    "arm_bounds",
    "arm_rate_model",
    "cos_range",
    "planar_arm",
    "planar_arm_for",
]

#: Relative pad of the stated bounds against the rounding of their own evaluation.
PAD = 1e-12


def cos_range(lo: float, hi: float) -> tuple[float, float]:
    """The exact range of cos over [lo, hi]."""
    vals = [math.cos(lo), math.cos(hi)]
    k0, k1 = math.ceil(lo / math.pi), math.floor(hi / math.pi)
    for k in range(k0, k1 + 1):
        vals.append(1.0 if k % 2 == 0 else -1.0)
    return min(vals), max(vals)


def sin_range(lo: float, hi: float) -> tuple[float, float]:
    """The exact range of sin over [lo, hi] (sin x = cos(x − π/2))."""
    return cos_range(lo - math.pi / 2, hi - math.pi / 2)


def _abs_max(r: tuple[float, float]) -> float:
    return max(abs(r[0]), abs(r[1]))


def _mass_matrix(c2: float, lengths, masses, s: float) -> np.ndarray:
    (l1, l2), (m1, m2) = lengths, masses
    a = (m1 + m2) * l1**2 + m2 * l2**2 + 2 * m2 * l1 * l2 * c2
    b = m2 * l2**2 + m2 * l1 * l2 * c2
    return s * np.array([[a, b], [b, m2 * l2**2]])


@dataclass(frozen=True)
class ArmBounds:
    """Sound bounds over a joint box and the mass range (module docstring)."""

    lam_min: float  # smallest eigenvalue of M
    lam_max: float  # largest eigenvalue of M
    gravity: tuple[float, float]  # |G_i| ≤
    coriolis: float  # |h| = m2 l1 l2 |sin q2| ≤ (‖C(q, q′)‖₂ ≤ √3 |h| ‖q′‖)

    @property
    def cond(self) -> float:
        return self.lam_max / self.lam_min

    def coriolis_torque(self, v_bar) -> tuple[float, float]:
        """|(C q′)_i| ≤ for |q′_i| ≤ v̄_i: (C q′)₁ = h (2 q1′ q2′ + q2′²), (C q′)₂ = −h q1′²."""
        a, b = (float(x) for x in v_bar)
        return (self.coriolis * (2 * a * b + b * b), self.coriolis * a * a)


def arm_bounds(lo, hi, lengths, masses, gravity: float, mass_range) -> ArmBounds:
    """The eigenvalue range of M, |G_i| and |h| over the joint box [lo, hi] and masses × [s_lo, s_hi]."""
    (l1, l2), (m1, m2) = lengths, masses
    s_lo, s_hi = (float(v) for v in mass_range)
    c2 = cos_range(lo[1], hi[1])
    lam_min = min(np.linalg.eigvalsh(_mass_matrix(c, lengths, masses, 1.0))[0] for c in c2) * s_lo
    lam_max = max(np.linalg.eigvalsh(_mass_matrix(c, lengths, masses, 1.0))[1] for c in c2) * s_hi
    c1 = _abs_max(cos_range(lo[0], hi[0]))
    c12 = _abs_max(cos_range(lo[0] + lo[1], hi[0] + hi[1]))
    g1 = gravity * s_hi * ((m1 + m2) * l1 * c1 + m2 * l2 * c12)
    g2 = gravity * s_hi * m2 * l2 * c12
    h = s_hi * m2 * l1 * l2 * _abs_max(sin_range(lo[1], hi[1]))
    return ArmBounds(
        lam_min * (1 - PAD), lam_max * (1 + PAD), (g1 * (1 + PAD), g2 * (1 + PAD)), h * (1 + PAD)
    )


def arm_rate_model(arm, box):
    """The :class:`~stt_sym.verify.rate_loop.RateLoopModel` of ``arm`` over the joint ``box`` =
    (lo, hi) and its declared mass range: |M_ij| at the heaviest masses (M11 ≥ 0 because
    (m1 + m2) l1² + m2 l2² ≥ 2 m2 l1 l2), the eigenvalue range, the model's condition number (the
    masses scale M), |C q′ + G|, and |Ṁ v̇ + d(C q′)/dt + Ġ| with Ṁ = −s m2 l1 l2 sin q2 q2′
    [[2, 1], [1, 0]] (norm 1 + √2), (C q′) = h (2 q1′ q2′ + q2′², −q1′²), |ḣ| ≤ s m2 l1 l2 |q2′|."""
    from stt_sym.task.rate_model import RateLoopModel

    lo, hi = (np.asarray(v, dtype=float) for v in box)
    b = arm_bounds(lo, hi, arm.lengths, arm.masses, arm.gravity, arm.mass_range)
    model = arm_bounds(lo, hi, arm.lengths, arm.masses, arm.gravity, (1.0, 1.0))
    (l1, l2), (m1, m2) = arm.lengths, arm.masses
    s_hi = float(arm.mass_range[1])
    g = float(arm.gravity)
    c2_lo, c2_hi = cos_range(lo[1], hi[1])
    m11 = s_hi * ((m1 + m2) * l1**2 + m2 * l2**2 + 2 * m2 * l1 * l2 * c2_hi)
    m12 = s_hi * (m2 * l2**2 + m2 * l1 * l2 * max(abs(c2_lo), abs(c2_hi)))
    m_abs = np.array([[m11, m12], [m12, s_hi * m2 * l2**2]]) * (1 + PAD)
    hc = s_hi * m2 * l1 * l2 * (1 + PAD)
    h_abs = b.coriolis
    sn1 = _abs_max(sin_range(lo[0], hi[0]))
    sn12 = _abs_max(sin_range(lo[0] + lo[1], hi[0] + hi[1]))
    grav = np.asarray(b.gravity, dtype=float)

    def bias(qd):
        return np.asarray(b.coriolis_torque(qd)) + grav

    def bias_rate(qd, vdot, qdd):
        m_dot = hc * qd[1] * (1 + math.sqrt(2.0)) * vdot
        dc = np.array([
            hc * qd[1] * (2 * qd[0] * qd[1] + qd[1] ** 2) + h_abs * 2 * qdd * (qd[0] + 2 * qd[1]),
            hc * qd[1] * qd[0] ** 2 + h_abs * 2 * qd[0] * qdd,
        ])  # fmt: skip
        dg = g * s_hi * np.array([
            (m1 + m2) * l1 * sn1 * qd[0] + m2 * l2 * sn12 * (qd[0] + qd[1]),
            m2 * l2 * sn12 * (qd[0] + qd[1]),
        ])  # fmt: skip
        return (m_dot + float(np.linalg.norm(dc)) + float(np.linalg.norm(dg))) * (1 + PAD)

    def start(q0, qd0, vdot0):
        M, cq, G = (np.asarray(ca.DM(v)).ravel() for v in arm.dynamics(ca.DM(q0), ca.DM(qd0), 1.0))
        return M.reshape(2, 2) @ np.asarray(vdot0) + cq + G

    return RateLoopModel(
        2, m_abs, b.lam_min, b.lam_max, model.cond * (1 + PAD), bias, bias_rate, start,
        tuple(float(v) for v in arm.mass_range), float(arm.w_bar), tuple(arm.v_max), tuple(arm.u_max),
    )  # fmt: skip


@dataclass(frozen=True, eq=False)
class PlanarArm(SecondOrderRobot):
    """The two-link arm (module docstring): the tube over y = q (β = 0), τ = K_v (v − q′); the
    plant's masses are the model's times ``plant_scale``."""

    lengths: tuple[float, float] = (1.0, 1.0)
    masses: tuple[float, float] = (1.0, 1.0)
    gravity: float = GRAVITY
    mass_range: tuple[float, float] = (1.0, 1.0)
    k_v: float = 1.0
    plant_scale: float = 1.0

    def dynamics(self, q, qd, s: float | None = None):
        """(M, C q′, G) of the plant (masses × s, default ``plant_scale``) as CasADi expressions."""
        s = self.plant_scale if s is None else s
        (l1, l2), (m1, m2) = self.lengths, self.masses
        m1, m2 = s * m1, s * m2
        c2 = ca.cos(q[1])
        a = (m1 + m2) * l1**2 + m2 * l2**2 + 2 * m2 * l1 * l2 * c2
        b = m2 * l2**2 + m2 * l1 * l2 * c2
        M = ca.vertcat(ca.horzcat(a, b), ca.horzcat(b, m2 * l2**2))
        h = -m2 * l1 * l2 * ca.sin(q[1])
        cq = ca.vertcat(h * (2 * qd[0] * qd[1] + qd[1] ** 2), -h * qd[0] ** 2)
        g = self.gravity
        G = ca.vertcat(
            g * ((m1 + m2) * l1 * ca.cos(q[0]) + m2 * l2 * ca.cos(q[0] + q[1])),
            g * m2 * l2 * ca.cos(q[0] + q[1]),
        )
        return M, cq, G

    def xdot(self, x, u, w=None):
        """q̇ = q′, M q″ = τ + w − C q′ − G (w of the 4 states: its joint half is the torque's)."""
        q, qd = x[:2], x[2:]
        M, cq, G = self.dynamics(q, qd)
        tau = u if w is None else u + w[2:]
        return ca.vertcat(qd, ca.solve(M, tau - cq - G))

    @property
    def loop_u_max(self) -> float:
        return float(min(self.v_max))

    def with_plant(self, scale: float) -> PlanarArm:
        """The same design on a plant whose masses are the model's times ``scale``."""
        from dataclasses import replace

        return replace(self, plant_scale=float(scale), key=(*self.key, "plant", float(scale)))

    def loop_note(self) -> str:
        return (
            f"{self.name}: tube over y = q, τ = K_v (v − q′) with K_v = {self.k_v:.4g} N m s/rad "
            "(no M, C, G), "
            f"clipped to |τ_i| ≤ {', '.join(f'{b:g}' for b in self.u_max)}"
        )

    def tick_speed(self, xs, us, w_bar, h):
        """The arm's held ticks are bounded in the simulator, by a validated enclosure
        (:func:`stt_sym.sim.robot.arm_tick_rates`), not by a closed form."""
        raise NotImplementedError("the planar arm's tick bound is stt_sym.sim.robot.arm_tick_rates")


@memoised("planar arms", 16, "planar arms by their parameters")
def planar_arm(
    lengths: tuple[float, float],
    masses: tuple[float, float],
    gravity: float,
    mass_range: tuple[float, float],
    v_max: tuple[float, float],
    u_max: tuple[float, float],
    w_bar: float,
    k_v: float,
    body_radius: float = 0.0,
) -> PlanarArm:
    """The planar arm with gain K_v = ``k_v`` (module docstring); equal parameters, one object."""
    lengths = tuple(float(v) for v in lengths)
    masses = tuple(float(v) for v in masses)
    key = ("planar_arm", lengths, masses, float(gravity), tuple(mass_range), tuple(v_max), tuple(u_max),
           float(w_bar), float(k_v), float(body_radius))  # fmt: skip
    loop = make_system("integrator", 2).with_bounds(
        constant_bounds(2, (1.0, 1.0), 0.0, 0.0), declared=(1, 1, 0, 0)
    )

    def f(x):  # the arm is not control-affine with a constant g: f, g at the model's masses
        return ca.vertcat(x[2:], ca.DM.zeros(2, 1)) + 0 * x

    def g(x):
        return ca.vertcat(ca.DM.zeros(2, 2), ca.DM.eye(2)) + 0 * x[0]

    def output(x):
        return x[:2]

    def to_input(x, vv):
        return k_v * (vv - x[2:])

    return PlanarArm(
        "planar_arm", 4, 2, f, g, output, to_input, 0.0, float(body_radius), 1.0,
        tuple(-a for a in u_max), tuple(u_max), loop, ("tau1", "tau2"), ("q1", "q2", "dq1", "dq2"),
        f"planar two-link arm (links {lengths[0]:g}, {lengths[1]:g} m; masses {masses[0]:g}, "
        f"{masses[1]:g} kg; "
        f"g = {gravity:g}): M(q) q'' + C q' + G = tau + w", key,
        period=None, lam=0.0, beta=0.0, w_bar=float(w_bar), v_max=tuple(v_max), u_max=tuple(u_max), drift=0.0,
        lengths=lengths, masses=masses, gravity=float(gravity), mass_range=tuple(mass_range), k_v=float(k_v),
    )  # fmt: skip


def planar_arm_for(spec: Spec, k_v: float = 1.0) -> PlanarArm:
    """The arm a task names (its lengths, masses, gravity, mass range, limits, w̄) with gain ``k_v``."""
    s = spec.system
    _, hi = spec.controller.input_box(2)
    v = tuple(np.broadcast_to(np.asarray(s.v_max, dtype=float), (2,)).tolist())
    return planar_arm(
        tuple(s.lengths), tuple(s.masses), GRAVITY if s.gravity is None else float(s.gravity),
        tuple(s.gain_range), v, tuple(hi.tolist()), float(spec.disturbance.bound), float(k_v), s.body_radius,
    )  # fmt: skip
