"""Robots whose task is over an output: the unicycle (differential drive) and its look-ahead loop.

A *robot* has a state of its own (the unicycle's (x, y, θ)) and inputs of its own ((v, ω)); its
task — S, T, the obstacles — is over its position (x, y), and its body is a disk of
``body_radius`` around it. The STT machinery (plan, tube, law, continuous and held-loop
certificates) is first order: one tube dimension per input, ẏ = M v + w. A robot states how it
becomes such a loop (:class:`Robot`):

* an **output** y = h(x) of dimension k = m whose velocity is an invertible map of the input,
  ẏ = G(x) u + D(x) w, and the input transform u = G(x)⁻¹ v that the controller applies;
* the **loop** the STT law drives: a :class:`~stt_sym.task.systems.ControlAffineSystem` of
  dimension k with the stated bounds of the held loop's matrix M(t) = G(x(t)) diag(s) G(x(t_k))⁻¹
  (what the certificates use) and the disturbance gain: ‖D(x) w‖∞ ≤ ``w_gain`` · ‖w‖∞;
* the **offset** ℓ: the position lies within ℓ of the output (Euclidean), so the task becomes a
  task of the output (:func:`output_spec`): S a box around the output at x0, T shrunk by ℓ, every
  obstacle grown by ℓ + body radius. A tube of the output that keeps clear of the grown
  obstacles and ends in the shrunk target keeps the *body* clear of the obstacles and the *position* in T.

**The unicycle.** ẋ = v cos θ + w₁, ẏ = v sin θ + w₂, θ̇ = ω + w₃. The look-ahead point
p = (x, y) + ℓ (cos θ, sin θ) moves as ṗ = R(θ) diag(1, ℓ) (v, ω) + (w₁ − ℓ sin θ w₃,
w₂ + ℓ cos θ w₃): G(θ) = R(θ) diag(1, ℓ) is invertible for ℓ > 0, and

    v = cos θ p̂₁ + sin θ p̂₂,   ω = (−sin θ p̂₁ + cos θ p̂₂) / ℓ

makes ṗ = p̂ + w_p exactly in continuous time (p̂ the STT law's output), with |w_p,i| ≤ (1 + ℓ) w̄.
Held on a tick, u_k = G(θ_k)⁻¹ p̂_k meets G(θ(t)): M(t) = R(θ(t)) diag(s) R(θ_k)ᵀ = N R(δ),
δ = θ(t) − θ_k, N = R(θ) diag(s) R(θ)ᵀ (the omni robot's rotation form, with the heading unknown:
the worst |sin 2θ|). The turn inside a tick of length h is |δ| ≤ h (s̄ ‖p̂‖₂ / ℓ + w̄), from
the applied input's certified bound (the loop's ``held_step``). |v| ≤ ‖p̂‖₂ and
|ω| ≤ ‖p̂‖₂ / ℓ: the (v, ω) box holds when
|p̂_i| ≤ min(v̄, ℓ ω̄)/√2, the loop's box (:attr:`Robot.loop_u_max`), with v̄, ω̄ the box's
symmetric part (the law commands v of either sign: a robot that cannot reverse is refused).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import casadi as ca
import numpy as np

from stt_sym.errors import PlanError, SpecError
from stt_sym.memo import memoised
from stt_sym.task.obstacles import Obstacle
from stt_sym.task.spec import MIN_HALF_WIDTH_FRACTION, ROBOT_INPUTS, Box, Spec
from stt_sym.task.systems import ControlAffineSystem, ModelBounds, held_step_function

__all__ = ["Robot", "metric_spec", "output_spec", "unicycle", "unicycle_for"]


@dataclass(frozen=True, eq=False)
class Robot:
    """A robot with a state of its own and a first-order loop over an output (module docstring).

    ``f(x)``, ``g(x)`` (n, m) are the plant; ``output(x)`` the k = m output the tube is over;
    ``to_input(x, v)`` the input for the loop's command v; the task's coordinates (the position)
    are the first k states; ``offset`` ℓ bounds ‖position − output‖₂; ``w_gain`` the loop's
    disturbance gain; ``u_lo``, ``u_hi`` the input box (±inf: none); ``loop`` the k-dimensional
    system the STT is designed on."""

    name: str
    n: int
    m: int
    f: Callable
    g: Callable
    output: Callable
    to_input: Callable
    offset: float
    body_radius: float
    w_gain: float
    u_lo: tuple[float, ...]
    u_hi: tuple[float, ...]
    loop: ControlAffineSystem
    input_names: tuple[str, ...]
    state_names: tuple[str, ...]
    description: str = ""
    key: tuple = ()

    def __eq__(self, other) -> bool:
        return self is other or (isinstance(other, Robot) and bool(self.key) and self.key == other.key)

    def __hash__(self) -> int:
        return hash(self.key) if self.key else id(self)

    @property
    def k(self) -> int:
        return self.m

    def xdot(self, x, u, w=None):
        """ẋ = f(x) + g(x) u + w (n states, m inputs)."""
        out = self.f(x) + ca.mtimes(self.g(x), u)
        return out if w is None else out + w

    def disturbance_map(self, x):
        """B_w(x) (n, n): how w enters ẋ = f + g u + B_w w (every state, for the unicycle)."""
        return ca.DM.eye(self.n) + 0 * x[0]

    def lift_push(self, x, w_pos, bound: float):
        """The state disturbance (n, 1) of a push ``w_pos`` on the position (‖w_pos‖∞ = w̄): the
        unicycle's x, y rows take it as it is, its heading row w̄ sign(cos θ w₂ − sin θ w₁), the
        turn that brings the heading toward the push's direction (so that the robot's own forward
        speed, and the look-ahead point ℓ ahead of it, are carried the push's way too:
        ṗ gains ℓ θ̇ (−sin θ, cos θ), whose component along w_pos is then ≥ 0). docs/design.md §12."""
        cross = ca.cos(x[2]) * w_pos[1] - ca.sin(x[2]) * w_pos[0]
        return ca.vertcat(w_pos, float(bound) * ca.sign(cross))

    def step_function(self, w: Callable | None = None, substeps: int = 4) -> ca.Function:
        """``robot_step(t, x, u, h) -> x_next``: RK4 with u held and w(t, x) added (the simulator's)."""
        return held_step_function(self.xdot, self.n, self.m, w, substeps, "robot_step")

    @property
    def symmetric_box(self) -> np.ndarray:
        """Per input, the largest a with [−a, a] inside [u_lo, u_hi] (≤ 0: the box excludes one sign)."""
        return np.minimum(-np.asarray(self.u_lo), np.asarray(self.u_hi))

    @property
    def loop_u_max(self) -> float:
        """The loop's box |v_i| ≤ b that keeps (v, ω) in the robot's box (module docstring); inf
        without limits. Refused in one line when the box excludes a sign the law needs."""
        a = self.symmetric_box
        names = self.input_names
        for j in range(self.m):
            if a[j] <= 0:
                side = "u_min" if -self.u_lo[j] <= self.u_hi[j] else "u_max"
                raise PlanError(
                    f"controller.{side}[{j}]={(self.u_lo if side == 'u_min' else self.u_hi)[j]:g}: the "
                    f"{self.name} cannot take {names[j]} of both signs, which the look-ahead law commands "
                    f"({names[0]} = cos θ p̂₁ + sin θ p̂₂ turns sign with the heading); no certificate "
                    f"bounds it; expected u_min[{j}] < 0 < u_max[{j}]"
                )
        return float(min(a[0], self.offset * a[1]) / math.sqrt(2.0))


def _unicycle_f(x):
    return ca.DM.zeros(3, 1) + 0 * x


def _unicycle_g(x):
    c, s = ca.cos(x[2]), ca.sin(x[2])
    return ca.vertcat(ca.horzcat(c, 0), ca.horzcat(s, 0), ca.horzcat(0, 1))


def _lookahead_bounds(ell: float, s_hi_all: float):
    """The loop's stated bounds: |M_ij| ≤ s̄ for the speed of the held tick (bounds_on)."""

    def bounds(lo: np.ndarray, hi: np.ndarray) -> ModelBounds:
        shape = np.broadcast_shapes(np.shape(lo), np.shape(hi))[:-1]
        off = np.full((*shape, 2, 2), s_hi_all)
        off[..., 0, 0] = off[..., 1, 1] = 0.0
        return ModelBounds(
            np.full((*shape, 2), -s_hi_all), np.full((*shape, 2), s_hi_all), off, np.zeros((*shape, 2))
        )

    return bounds


def _lookahead_turn(ell: float, s_hi: float):
    """The heading's turn on a held tick of length h: |θ̇| ≤ s̄ |ω_cmd| + w̄ with
    |ω_cmd| = |−sin θ v₁ + cos θ v₂| / ℓ ≤ ‖v‖₂ / ℓ, and w̄ the state's bound (the loop's w̄ over
    its gain 1 + ℓ); the same turn for both output dimensions (:attr:`ControlAffineSystem.held_step`)."""

    def turn(h: float, w_loop: float, u_abs: np.ndarray) -> np.ndarray:
        u_abs = np.asarray(u_abs, dtype=float)
        t = h * (s_hi * np.sqrt(np.sum(u_abs**2, axis=-1)) / ell + w_loop / (1.0 + ell))
        return np.repeat(t[..., None], 2, axis=-1)

    return turn


def _tick_averages(turn: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bounds of cos δ and |sin δ| averaged over a held tick whose turn grows at most linearly,
    |δ(τ)| ≤ T τ/h (the heading's rate is bounded on the tick; T = ``turn``, the turn at τ = h).

    Returns (P, Q, S) with, for every s ∈ (0, h], (1/s)∫₀ˢ max(cos δ, 0) ≥ P,
    (1/s)∫₀ˢ max(−cos δ, 0) ≤ Q and (1/s)∫₀ˢ |sin δ| ≤ S: pointwise cos δ ≥ cos min(|δ|, π) and
    |sin δ| ≤ sin min(|δ|, π/2), functions of |δ| ≤ Tτ/h that are monotone in τ, so their running
    averages are monotone in s and their values at s = h bound every shorter s (docs/design.md §12).
    T = 0 gives (1, 0, 0); an unbounded or NaN turn (0, 1, 1)."""
    t = np.where(np.isnan(turn), np.inf, np.maximum(turn, 0.0))
    small = t < 1e-6
    tt = np.where(small | ~np.isfinite(t), 1.0, t)
    pos = np.sin(np.minimum(tt, np.pi / 2))  # ∫ max(cos, 0)
    neg = np.where(tt > np.pi / 2, 1.0 - np.sin(np.minimum(tt, np.pi)), 0.0) + np.maximum(tt - np.pi, 0.0)
    sin_int = 1.0 - np.cos(np.minimum(tt, np.pi / 2)) + np.maximum(tt - np.pi / 2, 0.0)
    p, q, s = pos / tt, neg / tt, sin_int / tt
    p = np.where(small, 1.0, np.where(np.isfinite(t), p, 0.0))
    q = np.where(small, 0.0, np.where(np.isfinite(t), q, 1.0))
    s = np.where(small, 0.5 * t, np.where(np.isfinite(t), s, 1.0))
    return p, q, s


def _lookahead_held_bounds(ell: float):
    """M(t) = N R(δ), N = R(θ) diag(s) R(θ)ᵀ with θ unknown, |δ(τ)| ≤ the turn times τ/h (module
    docstring): the bounds of M averaged over the tick (:func:`_tick_averages`), which is what
    the held certificate's integral ∫ M over [t_k, t_k + s] needs."""

    def bounds(lo, hi, s_lo, s_hi, step) -> ModelBounds:
        shape = np.broadcast_shapes(np.shape(lo), np.shape(hi))[:-1]
        d_lo, d_hi = float(min(s_lo[0], s_lo[1])), float(max(s_hi[0], s_hi[1]))
        n12 = 0.5 * max(s_hi[0] - s_lo[1], s_hi[1] - s_lo[0], 0.0)  # |sin 2θ| ≤ 1: the heading is free
        step = np.broadcast_to(np.asarray(step, dtype=float), (*shape, 2))
        turn = np.min(step, axis=-1)  # the heading's turn (_lookahead_turn)
        cos_pos, cos_neg, sin_avg = _tick_averages(turn)
        g_lo = np.empty((*shape, 2))
        g_hi = np.empty((*shape, 2))
        # M₁₁ = N₁₁ cos δ + N₁₂ sin δ with N₁₁ ∈ [d_lo, d_hi], |N₁₂| ≤ n12, pointwise in τ.
        g_lo[...] = (d_lo * cos_pos - d_hi * cos_neg - n12 * sin_avg)[..., None]
        g_hi[...] = (d_hi + n12 * sin_avg)[..., None]
        off = np.zeros((*shape, 2, 2))
        off[..., 0, 1] = off[..., 1, 0] = d_hi * sin_avg + n12
        u_of_v = np.zeros((*shape, 2, 2))
        u_of_v[..., 0, 0] = u_of_v[..., 1, 1] = 1.0
        return ModelBounds(g_lo, g_hi, off, np.zeros((*shape, 2)), u_of_v)

    return bounds


@memoised("robots", 64, "robot models by their parameters (one loop object per robot)")
def unicycle(
    lookahead: float,
    body_radius: float = 0.0,
    u_lo: tuple[float, float] = (-math.inf, -math.inf),
    u_hi: tuple[float, float] = (math.inf, math.inf),
    gain_range: tuple[float, float] = (1.0, 1.0),
) -> Robot:
    """The unicycle with look-ahead ℓ = ``lookahead`` (module docstring); equal parameters give
    the same object (its loop is then one cache key for every stage)."""
    ell = float(lookahead)
    if not (math.isfinite(ell) and ell > 0):
        raise SpecError(f"system.lookahead={lookahead!r}: expected a finite length > 0")
    lo_s, hi_s = (float(v) for v in gain_range)
    key = (
        "unicycle",
        ell,
        float(body_radius),
        tuple(map(float, u_lo)),
        tuple(map(float, u_hi)),
        (lo_s, hi_s),
    )
    loop = ControlAffineSystem(
        "unicycle-lookahead",
        2,
        lambda y: 0 * y,
        lambda y: ca.DM.eye(2) + 0 * y[0],
        (-np.inf, -np.inf),
        (np.inf, np.inf),
        f"the unicycle's look-ahead point at ℓ = {ell:g} m, ṗ = p̂ + w_p through (v, ω) = G(θ)⁻¹ p̂",
        _lookahead_bounds(ell, hi_s),
        gain_range=(lo_s, hi_s),
        inverse=lambda y: ca.DM.eye(2) + 0 * y[0],
        inverse_bounds_on=_lookahead_held_bounds(ell),
        inverse_region=((-np.inf, -np.inf), (np.inf, np.inf)),
        input_map="inverse",
        held_step=_lookahead_turn(ell, hi_s),
    )

    def output(x):
        return ca.vertcat(x[0] + ell * ca.cos(x[2]), x[1] + ell * ca.sin(x[2]))

    def to_input(x, v):
        c, s = ca.cos(x[2]), ca.sin(x[2])
        return ca.vertcat(c * v[0] + s * v[1], (-s * v[0] + c * v[1]) / ell)

    return Robot(
        "unicycle",
        3,
        2,
        _unicycle_f,
        _unicycle_g,
        output,
        to_input,
        ell,
        float(body_radius),
        1.0 + ell,
        tuple(map(float, u_lo)),
        tuple(map(float, u_hi)),
        loop,
        ROBOT_INPUTS["unicycle"],
        ("x", "y", "theta"),
        "unicycle (differential drive): x' = v cos θ, y' = v sin θ, θ' = ω",
        key,
    )


def _box_of(spec: Spec, m: int) -> tuple[np.ndarray, np.ndarray]:
    s = spec.system
    if s.wheel_radius is not None:  # v = r (ω_R + ω_L)/2, ω = r (ω_R − ω_L)/L with |ω_wheel| ≤ ω̄
        v = s.wheel_radius * s.wheel_speed_max
        w = 2.0 * s.wheel_radius * s.wheel_speed_max / s.axle_length
        # Each of (v, ω) alone may use the whole wheel range; together |v|/v̄ + |ω|/ω̄ ≤ 1. The
        # loop's box below is inside that diamond when each input stays within half its range.
        return np.array([-v / 2, -w / 2]), np.array([v / 2, w / 2])
    return spec.controller.input_box(m)


def unicycle_for(spec: Spec) -> Robot:
    """The unicycle a robot task names, with its body, look-ahead and input box (one line on bad
    values); :func:`stt_sym.task.task.robot_for` dispatches the robot models."""
    s = spec.system
    if s.model != "unicycle":  # pragma: no cover - the spec validates the robot names
        raise SpecError(f"system.model={s.model!r}: not a robot model")
    lo, hi = _box_of(spec, 2)
    d_t = 0.5 * (spec.target.hi_array - spec.target.lo_array)
    if s.lookahead is not None:
        ell = s.lookahead
        if not ell < float(d_t.min()):
            raise SpecError(
                f"system.lookahead={ell:g}: expected less than the target's smallest half-width "
                f"{float(d_t.min()):g} (T is shrunk by ℓ for the look-ahead point)"
            )
    else:
        a = np.minimum(-lo, hi)
        # ℓ = v̄/ω̄ spends both limits alike (the loop's box min(v̄, ℓ ω̄)/√2); at most half of T's
        # smallest half-width, and without limits a quarter of it.
        ell = float(a[0] / a[1]) if np.all(np.isfinite(a)) and np.all(a > 0) else math.inf
        ell = min(ell, 0.5 * float(d_t.min())) if math.isfinite(ell) else 0.25 * float(d_t.min())
        ell = _clear_lookahead(spec, ell)
    return unicycle(ell, s.body_radius, tuple(lo.tolist()), tuple(hi.tolist()), s.gain_range)


#: Look-ahead lengths tried at a start close to an obstacle, as fractions of the default ℓ.
_LOOKAHEAD_FRACTIONS = (1.0, 0.5, 0.25, 0.125, 0.0625)


def _clear_lookahead(spec: Spec, ell: float) -> float:
    """The largest of ``ell`` × :data:`_LOOKAHEAD_FRACTIONS` whose look-ahead point at the initial
    state keeps d_U plus the least half-width of the tube (its default, a fraction of
    min(d_S, d_T) per dimension, as a Euclidean length) from every obstacle grown by ℓ + body
    radius (the room its start and tube need), else ``ell``. The point starts ℓ along the
    heading and the obstacles grow by ℓ, so a start that faces a close obstacle loses 2ℓ of its
    clearance: a shorter look-ahead gives such a start its design back."""
    x0 = np.asarray(spec.state0, dtype=float)
    d_s = np.minimum(spec.x0_array - spec.initial.lo_array, spec.initial.hi_array - spec.x0_array)
    t_half = 0.5 * (spec.target.hi_array - spec.target.lo_array)
    for f in _LOOKAHEAD_FRACTIONS:
        cand = ell * f
        d_t = (1.0 - spec.tube.target_margin) * (t_half - cand)  # T shrunk by ℓ, less its margin
        need = spec.tube.d_u + MIN_HALF_WIDTH_FRACTION * float(np.linalg.norm(np.minimum(d_s, d_t)))
        p0 = x0[:2] + cand * np.array([math.cos(x0[2]), math.sin(x0[2])])
        gaps = [float(u.distance(p0, 0.0)) for u in spec.unsafe]
        if min(gaps, default=math.inf) - cand - spec.system.body_radius >= need:
            return cand
    return ell


def _grown(u: Obstacle, by: float) -> Obstacle:
    """``u`` grown by ``by`` on every side: a disk's radius, a box's finite faces (the L∞ gap of a
    point to the grown box is its gap to ``u`` minus ``by``; a Euclidean gap ≥ the L∞ gap)."""
    if by <= 0:
        return u
    if u.shape == "disk":
        return replace(u, radius=u.radius + by)
    lo = tuple(v - by if math.isfinite(v) else v for v in u.lo)
    hi = tuple(v + by if math.isfinite(v) else v for v in u.hi)
    return replace(u, lo=lo, hi=hi)


def metric_spec(spec: Spec, robot: Robot) -> Spec:
    """The task as the robot's position meets it: every obstacle grown by the body radius (the
    body disk clear of U exactly when the position is clear of U grown by r, for a disk; soundly
    for a box), the rest as stated."""
    unsafe = [_grown(u, robot.body_radius) for u in spec.unsafe]
    initial = _start_box(spec, spec.x0_array, unsafe, "the robot's body (radius r) at x0")
    return _rebuilt(spec, initial, spec.target, unsafe, spec.x0)


def _start_box(spec: Spec, centre: np.ndarray, unsafe, what: str) -> Box:
    """A start box centred at ``centre``: the half-widths of Ŝ (the largest box centred at x0
    inside S) scaled down until it meets no obstacle of ``unsafe`` at t = 0 (one line when even
    a box 2⁻²⁰ of that size meets one: ``what`` is inside an obstacle)."""
    half = np.minimum(spec.x0_array - spec.initial.lo_array, spec.initial.hi_array - spec.x0_array)
    scale = 1.0
    for _ in range(21):
        lo, hi = centre - scale * half, centre + scale * half
        hit = next((u for u in unsafe if u.meets_box(lo, hi, 0.0)), None)
        if hit is None:
            return Box(tuple(lo.tolist()), tuple(hi.tolist()), name="initial")
        scale *= 0.5
    raise SpecError(f"x0: {what} meets {hit.name} at t=0; expected a start clear of every obstacle")


def output_spec(spec: Spec, robot: Robot) -> Spec:
    """The task of the robot's output (module docstring): S grown and T shrunk by ℓ, obstacles
    grown by ℓ + body radius, x0 the output at the initial state, the loop's disturbance bound
    w_gain · w̄ and its input box; the sets' model named as the loop's integrator-like form.
    A robot with a task of its own (``output_task``, e.g. a second-order robot) makes it."""
    if hasattr(robot, "output_task"):
        return robot.output_task(spec)
    ell = robot.offset
    x0 = np.asarray(ca.DM(robot.output(ca.DM(spec.state0))).full()).ravel()
    t_lo, t_hi = spec.target.lo_array + ell, spec.target.hi_array - ell
    if np.any(t_lo >= t_hi):
        raise PlanError(
            f"target: the look-ahead point's target (T shrunk by ℓ = {ell:g}) is empty; expected a target "
            f"wider than 2ℓ, or a smaller system.lookahead"
        )
    unsafe = [_grown(u, ell + robot.body_radius) for u in spec.unsafe]
    initial = _start_box(spec, x0, unsafe, f"the look-ahead point (ℓ = {ell:g} m, obstacles grown by ℓ + r)")
    box = robot.loop_u_max
    controller = replace(spec.controller, u_max=box, u_min=None, input_map="identity")
    d = spec.disturbance
    disturbance = replace(d, bound=d.bound * robot.w_gain)
    return _rebuilt(
        spec,
        initial,
        Box(tuple(t_lo.tolist()), tuple(t_hi.tolist()), name="target"),
        unsafe,
        tuple(x0.tolist()),
        controller=controller,
        disturbance=disturbance,
    )  # fmt: skip


_PLAIN_SYSTEM = {"model": "integrator", "body_radius": 0.0, "lookahead": None, "wheel_radius": None,
                 "axle_length": None, "wheel_speed_max": None, "gain_range": (1.0, 1.0), "v_max": None,
                 "lengths": None, "masses": None, "gravity": None}  # fmt: skip


def _rebuilt(spec: Spec, initial: Box, target: Box, unsafe, x0, **settings) -> Spec:
    """``spec`` with these sets and x0 and without the robot's own state: a task of its sets' space,
    its model the plain integrator form (the robot itself travels beside it, in the task)."""
    settings.setdefault("system", replace(spec.system, **_PLAIN_SYSTEM))
    settings.setdefault("controller", replace(spec.controller, u_max=math.inf, u_min=None))
    try:
        return replace(
            spec, initial=initial, target=target, unsafe=tuple(unsafe), x0=tuple(x0), state0=None,
            target_heading=None, **settings,
        )  # fmt: skip
    except SpecError as exc:
        raise PlanError(f"the robot's task in its output's space: {exc}") from None
