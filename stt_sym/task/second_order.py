"""Second-order robots through an output loop: the double integrator q″ = u + w (docs/design.md §13).

The state is (q, q′) ∈ R^{2k}, the input u ∈ R^k, |w_i| ≤ w̄ on the accelerations; the task
(S, T, the obstacles) is over the positions q. The first-order STT machinery drives the *output*

    y = q + β q′,        u = (v − q′)/λ,        λ = h,   β = λ − h/2 (= h/2)

with v the STT law's command and h the control period (u held on every tick). On a tick,
0 ≤ τ < h, q′(t_k + τ) = q′_k + τ u_k + ∫w and q′_k = v_k − λ u_k, so

    ẏ = v_k + (τ + β − λ) u_k + ∫₀^τ w + β w:

the output loop is ẏ = v + δ + w_y with M = I, a drift |δ_i| ≤ F̄_i = (h/2) ū_i + h w̄ (the
coefficient τ − h/2 of u_k is at most h/2 in size; ū_i ≤ u_max,i the certified input bound, by
induction over the ticks) and a disturbance |w_y,i| ≤ β w̄. That is what :func:`double_integrator`'s
loop states (the drift with ū = u_max, the gain ``w_gain`` = β). The sets of y are those of q
moved by the offset |q_i − y_i| = β |q′_i| ≤ ℓ_i = β v_max,i (:func:`output_task`): T shrunk by ℓ_i
in dimension i, a box obstacle grown by ℓ_i + body radius in dimension i, a disk by ‖ℓ‖₂ + body
radius. The speed, input and offset bounds that make these statements true are proven from the
held-loop certificate in :mod:`stt_sym.verify.second_order`.

Without a period (continuous time) :func:`double_integrator` states the look-ahead output β = λ
(:data:`CONTINUOUS_LAMBDA`, the exact loop ẏ = v + λ w), which no certificate uses; the continuous
design takes :func:`rate_loop_robot` instead (y = q, u = K_v (v − q′), certified by
:mod:`stt_sym.verify.rate_loop` with :func:`double_integrator_rate_model`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import casadi as ca
import numpy as np

from stt_sym.errors import PlanError
from stt_sym.memo import memoised
from stt_sym.task.robots import Robot, _rebuilt, _start_box
from stt_sym.task.spec import Box, Spec, robot_inputs
from stt_sym.task.systems import constant_bounds, make_system

__all__ = [
    "CONTINUOUS_LAMBDA",
    "SecondOrderRobot",
    "double_integrator",
    "double_integrator_rate_model",
    "output_task",
    "rate_loop_robot",
    "second_order_for",
]

#: λ of a design without a period (the look-ahead β = λ) [s]; only the model, never certified.
CONTINUOUS_LAMBDA = 0.1


@dataclass(frozen=True, eq=False)
class SecondOrderRobot(Robot):
    """A :class:`~stt_sym.task.robots.Robot` whose disturbance acts on its accelerations only
    and whose loop's box is its speed budget (module docstring)."""

    period: float | None = None
    lam: float = 0.0
    beta: float = 0.0
    w_bar: float = 0.0
    v_max: tuple[float, ...] = ()
    u_max: tuple[float, ...] = ()
    drift: float = 0.0
    k_v: float = 0.0  # the rate loop's gain u = K_v (v − q′) of a continuous design (0: u = (v − q′)/λ)

    def xdot(self, x, u, w=None):
        """q̇ = q′, q̈ = u + w (w of the 2k states: its velocity half acts, its position half not)."""
        k = self.m
        out = ca.vertcat(x[k:], u) + 0 * x
        if w is None:
            return out
        return out + ca.vertcat(ca.DM.zeros(k, 1), w[k:])

    def disturbance_map(self, x):
        """B_w = diag(0, I): w acts on the accelerations only (its position half is ignored)."""
        k = self.m
        out = ca.DM.zeros(2 * k, 2 * k)
        out[k:, k:] = ca.DM.eye(k)
        return out + 0 * x[0]

    def lift_push(self, x, w_pos, bound: float):
        """A push on the position enters as the acceleration toward it: (0, w_pos)."""
        return ca.vertcat(ca.DM.zeros(self.m, 1) + 0 * x[0], w_pos)

    @property
    def loop_u_max(self) -> float:
        """The loop's box |v_i| ≤ min_i v_max,i − λ w̄: a certified peak |v| inside it keeps
        |q′_i| ≤ v_max,i (|q′| ≤ max(|q′(0)|, V + λ w̄), docs/design.md §13)."""
        return float(min(self.v_max) - self.lam * self.w_bar)

    @property
    def ell(self) -> np.ndarray:
        """The offset per position, ℓ_i = β v_max,i."""
        return self.beta * np.asarray(self.v_max, dtype=float)

    def output_task(self, spec: Spec) -> Spec:
        return output_task(spec, self)

    def loop_note(self) -> str:
        if self.k_v > 0:
            return (
                f"{self.name}: tube over y = q, u = K_v (v − q′) with K_v = {self.k_v:.4g} 1/s (continuous "
                f"time), clipped to |u_i| ≤ {', '.join(f'{b:g}' for b in self.u_max)}"
            )
        return (
            f"{self.name}: tube over y = q + β q′ (β = {self.beta:.4g} s), u = (v − q′)/λ "
            f"(λ = {self.lam:.4g} s), clipped to |u_i| ≤ {', '.join(f'{b:g}' for b in self.u_max)}"
        )

    def tick_speed(self, xs: np.ndarray, us: np.ndarray, w_bar: float, h: float) -> np.ndarray:
        """Per sample k, a bound of the positions' Euclidean speed on tick k: on the tick
        q′(t_k + τ) = (1 − τ/λ) q′_k + (τ/λ) v_k + ∫w so
        |q′_i| ≤ max(|q′_k,i|, |q′_k,i + h u_k,i|) + h w̄ (a straight line in τ plus ∫w)."""
        qd = xs[:, self.m :]
        v = qd + h * us  # q′ at the tick's end without w: the held u_k's straight line
        return np.linalg.norm(np.maximum(np.abs(qd), np.abs(v)) + h * w_bar, axis=1)


@memoised("second-order robots", 32, "double integrators by their parameters (one loop object each)")
def double_integrator(
    k: int,
    period: float | None,
    w_bar: float,
    v_max: tuple[float, ...],
    u_max: tuple[float, ...],
    body_radius: float = 0.0,
) -> object:
    """The double integrator over k positions for a control period (None: continuous time), with
    disturbance bound w̄ on the accelerations, speed limits v_max and input box u_max (one per
    position); equal parameters give the same object (module docstring)."""
    k = int(k)
    v = tuple(float(a) for a in np.broadcast_to(np.asarray(v_max, dtype=float), (k,)))
    u = tuple(float(a) for a in np.broadcast_to(np.asarray(u_max, dtype=float), (k,)))
    if period is None:
        lam, beta, drift = CONTINUOUS_LAMBDA, CONTINUOUS_LAMBDA, 0.0
    else:
        h = float(period)
        lam, beta = h, h / 2.0
        # |δ| ≤ max(|β − λ|, |h + β − λ|) u_max + h w̄ = (h/2) u_max + h w̄ (module docstring).
        drift = max(abs(beta - lam), abs(h + beta - lam)) * max(u) + h * float(w_bar)
    loop = make_system("integrator", k).with_bounds(
        constant_bounds(k, (1.0, 1.0), 0.0, drift), declared=(1.0, 1.0, 0.0, drift)
    )
    loop = replace(
        loop,
        name="double-integrator-output",
        description=(
            f"the double integrator's output y = q + β q′ (β = {beta:g} s, λ = {lam:g} s): "
            f"ẏ = v + δ + w_y, |δ_i| ≤ {drift:.4g}, |w_y,i| ≤ β w̄"
        ),
    )
    key = (
        "double_integrator",
        k,
        None if period is None else float(period),
        float(w_bar),
        v,
        u,
        float(body_radius),
    )

    def f(x):
        return ca.vertcat(x[k:], ca.DM.zeros(k, 1)) + 0 * x

    def g(x):
        return ca.vertcat(ca.DM.zeros(k, k), ca.DM.eye(k)) + 0 * x[0]

    def output(x):
        return x[:k] + beta * x[k:]

    def to_input(x, vv):
        return (vv - x[k:]) / lam

    return SecondOrderRobot(
        "double_integrator",
        2 * k,
        k,
        f,
        g,
        output,
        to_input,
        beta * max(v),
        float(body_radius),
        beta,
        tuple(-a for a in u),
        u,
        loop,
        robot_inputs("double_integrator", k),
        tuple(f"q{i + 1}" for i in range(k)) + tuple(f"dq{i + 1}" for i in range(k)),
        f"double integrator over {k} positions: q'' = u + w",
        key,
        period=None if period is None else float(period),
        lam=lam,
        beta=beta,
        w_bar=float(w_bar),
        v_max=v,
        u_max=u,
        drift=drift,
    )


def second_order_for(spec: Spec):
    """The double integrator a task names: its period (``[controller] period``), w̄
    (``[disturbance] bound``), v_max and u_max (:func:`double_integrator`)."""
    k = spec.n
    _, hi = spec.controller.input_box(k)
    return double_integrator(
        k,
        spec.controller.period,
        float(spec.disturbance.bound),
        tuple(np.broadcast_to(np.asarray(spec.system.v_max, dtype=float), (k,)).tolist()),
        tuple(hi.tolist()),
        spec.system.body_radius,
    )


def rate_loop_robot(robot: SecondOrderRobot) -> SecondOrderRobot:
    """The double integrator ``robot`` (no period) as the continuous rate-loop design takes it:
    the tube over y = q (β = λ = 0, no offset), the loop ẏ = v − σ an integrator with no drift,
    u = K_v (v − q′) once the design has chosen K_v (:mod:`stt_sym.synthesis.rate_loop`)."""
    k = robot.m

    def output(x):
        return x[:k]

    return replace(
        robot, output=output, offset=0.0, w_gain=1.0, beta=0.0, lam=0.0, drift=0.0,
        key=(*robot.key, "rate loop"), description=robot.description + "; tube over y = q, u = K_v (v - q')",
    )  # fmt: skip


def double_integrator_rate_model(robot: SecondOrderRobot):
    """The :class:`~stt_sym.verify.rate_loop.RateLoopModel` of the double integrator: M = I,
    C = G = 0, no scale range (cond 1, the model's D_s(0) is v̇(0)), decoupled (a filter per input)."""
    from stt_sym.task.rate_model import RateLoopModel

    k = robot.m
    return RateLoopModel(
        k, np.eye(k), 1.0, 1.0, 1.0, lambda qd: np.zeros(k), lambda qd, vdot, qdd: 0.0,
        lambda q0, qd0, vdot0: np.asarray(vdot0, dtype=float), (1.0, 1.0), float(robot.w_bar),
        tuple(robot.v_max), tuple(robot.u_max), "u", "m/s^2", "m/s", "1/s", decoupled=True,
    )  # fmt: skip


def _grown(u, ell: np.ndarray, body: float):
    """A box's finite faces moved by ℓ_i + r in dimension i (the L∞ offset is per dimension); a
    disk's radius by ‖ℓ‖₂ + r (the Euclidean offset)."""
    if u.shape == "disk":
        return replace(u, radius=u.radius + float(np.linalg.norm(ell)) + body)
    lo = tuple(a - d - body if math.isfinite(a) else a for a, d in zip(u.lo, ell))
    hi = tuple(b + d + body if math.isfinite(b) else b for b, d in zip(u.hi, ell))
    return replace(u, lo=lo, hi=hi)


def output_task(spec: Spec, robot) -> Spec:
    """The task of the output y (module docstring): x0 = y(0) = q0 + β q′0, T shrunk by ℓ_i,
    obstacles grown, the loop's box (the speed budget), w̄ times β, and the minimum-effort tube
    started at the robot's velocity (``tube.start_velocity`` = q′(0), ``tube.kind`` optimal)."""
    k = robot.m
    ell = robot.ell
    state = np.asarray(spec.state0, dtype=float)
    x0 = state[:k] + robot.beta * state[k:]
    t_lo, t_hi = spec.target.lo_array + ell, spec.target.hi_array - ell
    if np.any(t_lo >= t_hi):
        i = int(np.argmax(t_lo - t_hi))
        raise PlanError(
            f"target: the output's target (T shrunk by ℓ = β v_max = {ell[i]:.4g} in q{i + 1}) is empty; "
            "expected a target wider than 2 β v_max"
        )
    unsafe = [_grown(u, ell, robot.body_radius) for u in spec.unsafe]
    initial = _start_box(
        spec, x0, unsafe, f"the output y = q + β q′ (obstacles grown by ℓ = {max(ell):.4g} + r)"
    )
    box = robot.loop_u_max
    if not box > 0:
        raise PlanError(
            f"system.v_max={min(robot.v_max):g}: the speed budget v_max − λ w̄ = {box:.4g} leaves the law "
            "no command; expected v_max > λ w̄"
        )
    controller = replace(spec.controller, u_max=box, u_min=None, input_map="identity")
    disturbance = replace(spec.disturbance, bound=spec.disturbance.bound * robot.w_gain)
    out = _rebuilt(
        spec, initial, Box(tuple(t_lo.tolist()), tuple(t_hi.tolist()), name="target"), unsafe,
        tuple(x0.tolist()), controller=controller, disturbance=disturbance,
    )  # fmt: skip
    return out.with_options(kind="optimal", start_velocity=tuple(state[k:].tolist()))
