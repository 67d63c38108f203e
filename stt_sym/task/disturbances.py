"""Additive disturbances w(t, x) with a stated bound ‖w‖∞ ≤ bound, as CasADi expressions.

Every kind is deterministic given its settings (the seed draws its shape), is written once as a
CasADi expression of t and x (:meth:`Disturbance.expr`) — the plant step, the continuous-time
closed loop, the between-sample checks and the C export all integrate that one expression — and
is evaluated on samples by :meth:`Disturbance.__call__` (the simulator records the realisation
w(t_k, x_k) of every run). The kinds (docs/design.md §3, "Disturbance classes"):

* ``sinusoidal``: w_i(t) = w̄ sin(2π f t + iπ/2);
* ``random``: a seeded random Fourier series, w_i(t) = w̄ Σ_k a_ik sin(ω_k t + φ_ik) / Σ_k |a_ik|
  (smooth, zero-mean, |w_i| ≤ w̄);
* ``bias``: a constant w = w̄ s with s ∈ {−1, 1}ⁿ drawn per seed (a corner of the box);
* ``gust``: calm (w = 0) and gusts (w = w̄ s_k, s_k ∈ {−1, 1}ⁿ drawn per gust) alternating at the
  events of a Poisson process of rate f (mean 1/f s between switches), calm first;
* ``bang-bang``: w_i = ±w̄ on every axis, the sign drawn per seed and flipped at the events of an
  independent Poisson process of rate f per axis;
* ``push``: state feedback, w(t, x) = w̄ v / ‖v‖∞ with v the direction from x to the nearest
  point of the nearest obstacle while that obstacle's signed distance is below ``near``, and
  v = x − c_T (away from the target's centre) otherwise; the same rule for every method (a
  heuristic push, not a worst case for anyone); on a robot (:class:`RobotPush`,
  :func:`robot_disturbance_of`) the rule of its position, lifted to its state by the robot
  (the unicycle's x, y rows and a heading turn toward the push, the double integrator's
  accelerations);
* ``worst``: state feedback, w(t, x) = w̄ sign(v(t, x)) with v the method's *own* hardest push
  (:class:`Worst`): a corner of the box ‖w‖∞ ≤ w̄, so each method meets the push its own
  guarantee is weakest against — the STT its tube wall, MPC its tightened set, the CBF-QP its
  barrier's level set; on a robot each states it on the robot's own state (:func:`worst_for`
  with the robot's dimension).

The time-driven kinds (all but ``push`` and ``worst``) are the same function of t for every method
of a seed; ``push`` is the same function of (t, x) for every method, ``worst`` each method's own.
``adversarial`` is the earlier name of ``push`` (:data:`stt_sym.task.spec.DISTURBANCE_ALIASES`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import casadi as ca
import numpy as np

from stt_sym.errors import PlanError, SpecError
from stt_sym.task.spec import DisturbanceSettings

__all__ = [
    "Disturbance",
    "Fourier",
    "Push",
    "RobotPush",
    "Steps",
    "Worst",
    "disturbance_for",
    "disturbance_of",
    "robot_disturbance_of",
    "worst_for",
]

#: Switch times are drawn up to this time when the task's horizon is not given [s].
DEFAULT_HORIZON = 1000.0


class Disturbance:
    """w(t, x) with ‖w‖∞ ≤ ``bound`` on an n-dimensional state (subclasses below).

    ``state_dependent``: w depends on x (then :meth:`__call__` needs the states).
    ``exact_enclosure``: interval arithmetic on :meth:`expr` encloses w over a box of (t, x);
    otherwise (piecewise-constant or state-feedback kinds) the between-sample checks enclose w by
    the whole box [−w̄, w̄]ⁿ, which every kind satisfies.
    """

    kind: str
    bound: float
    state_dependent: bool = False
    exact_enclosure: bool = True

    @property
    def n(self) -> int:
        raise NotImplementedError

    def expr(self, t, x=None):
        """w(t, x) as an (n, 1) CasADi expression."""
        raise NotImplementedError

    def key(self) -> tuple:
        """A hashable value that identifies the realisation (for caches of compiled steps)."""
        raise NotImplementedError

    @cached_property
    def function(self) -> ca.Function:
        """``w(t, x) -> (n, 1)`` as a CasADi Function."""
        t, x = ca.SX.sym("t"), ca.SX.sym("x", self.n)
        return ca.Function("w", [t, x], [ca.DM.zeros(self.n, 1) + self.expr(t, x)])

    def jumps_in(self, a, b) -> np.ndarray:
        """Per interval (a_k, b_k]: the largest jump |Δw_i| the realisation makes in time there, per
        dimension (shape (K, n)); 0 for a kind continuous in t (the state-feedback kind is judged
        by its state, not here)."""
        return np.zeros((np.size(a), self.n))

    def __call__(self, t, x=None) -> np.ndarray:
        """w at times t (N,) and, for a state-dependent kind, states x (N, n): shape (N, n)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        if x is None:
            if self.state_dependent:
                raise ValueError(f"disturbance {self.kind!r} depends on the state: pass x")
            x = np.zeros((t.size, self.n))
        x = np.asarray(x, dtype=float).reshape(t.size, self.n)
        return np.asarray(self.function.map(t.size)(t[None, :], x.T).full()).T


@dataclass(frozen=True, eq=False)
class Fourier(Disturbance):
    """w_i(t) = bound · Σ_k a_ik sin(ω_k t + φ_ik) / Σ_k |a_ik| (``none``, ``sinusoidal``, ``random``)."""

    kind: str
    bound: float
    amplitudes: np.ndarray  # (n, K)
    omegas: np.ndarray  # (K,)
    phases: np.ndarray  # (n, K)

    @property
    def n(self) -> int:
        return self.amplitudes.shape[0]

    def key(self) -> tuple:
        arrays = (np.asarray(a, float) for a in (self.amplitudes, self.omegas, self.phases))
        return (self.kind, float(self.bound), *((a.shape, a.tobytes()) for a in arrays))

    def expr(self, t, x=None):
        if self.kind == "none":
            return ca.DM.zeros(self.n, 1)
        # One matrix expression (n, K): built in a few CasADi calls whatever n and K are.
        a = ca.DM(self.amplitudes)
        arg = ca.repmat(ca.DM(self.omegas).T, self.n, 1) * t + ca.DM(self.phases)
        scale = ca.DM(self.bound / np.abs(self.amplitudes).sum(axis=1))
        return scale * ca.sum2(a * ca.sin(arg))

    def __call__(self, t, x=None) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        if self.kind == "none":
            return np.zeros((*t.shape, self.n))
        s = np.sin(t[..., None, None] * self.omegas + self.phases)  # (..., n, K)
        return self.bound * (s * self.amplitudes).sum(-1) / np.abs(self.amplitudes).sum(-1)


@dataclass(frozen=True, eq=False)
class Steps(Disturbance):
    """Piecewise-constant w_i(t): ``values[i][j]`` on [times[i][j-1], times[i][j]) (right-continuous)
    (``bias``, ``gust``, ``bang-bang``)."""

    kind: str
    bound: float
    times: tuple[np.ndarray, ...]  # per axis, increasing switch times
    values: tuple[np.ndarray, ...]  # per axis, one more entry than its times

    @property
    def n(self) -> int:
        return len(self.values)

    @property
    def exact_enclosure(self) -> bool:  # a constant is enclosed exactly; a jump is not
        return all(ts.size == 0 for ts in self.times)

    def key(self) -> tuple:
        return (
            self.kind,
            float(self.bound),
            *((a.tobytes(), b.tobytes()) for a, b in zip(self.times, self.values)),
        )

    def expr(self, t, x=None):
        rows = [
            float(v[0]) + 0 * t if ts.size == 0 else ca.pw_const(t, ca.DM(ts), ca.DM(v))
            for ts, v in zip(self.times, self.values)
        ]
        return ca.vertcat(*rows)

    def __call__(self, t, x=None) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        cols = [v[np.searchsorted(ts, t, side="right")] for ts, v in zip(self.times, self.values)]
        return np.stack(cols, axis=-1)

    def jumps_in(self, a, b) -> np.ndarray:
        a, b = np.atleast_1d(np.asarray(a, dtype=float)), np.atleast_1d(np.asarray(b, dtype=float))
        out = np.zeros((a.size, self.n))
        for i, (ts, v) in enumerate(zip(self.times, self.values)):
            if ts.size == 0:
                continue
            steps = np.abs(np.diff(v))  # the jump at ts[j]
            first = np.searchsorted(ts, a, side="right")  # switches in (a, b]
            last = np.searchsorted(ts, b, side="right")
            has = last > first
            if np.any(has):
                # the largest jump in each interval (few switches per interval: a short loop)
                out[has, i] = [steps[lo:hi].max() for lo, hi in zip(first[has], last[has])]
        return out


@dataclass(frozen=True, eq=False)
class Push(Disturbance):
    """w(t, x) = bound · v / ‖v‖∞: toward the nearest obstacle within ``near``, else away from T."""

    kind: str
    bound: float
    dim: int
    obstacles: tuple = ()
    target_centre: tuple[float, ...] = ()
    near: float = 0.5
    state_dependent: bool = field(default=True, init=False)
    exact_enclosure: bool = field(default=False, init=False)

    @property
    def n(self) -> int:
        return self.dim

    def key(self) -> tuple:
        return (self.kind, float(self.bound), self.obstacles, self.target_centre, float(self.near))

    def expr(self, t, x=None):
        if x is None:
            raise ValueError("the push disturbance depends on the state: pass x")
        n = self.n
        away = x - ca.DM(self.target_centre)
        v = away
        if self.obstacles:
            best_d, best_v = None, None
            for u in self.obstacles:
                d, toward = u.distance_expr(x, t), _toward(u, x, t, n)
                if best_d is None:
                    best_d, best_v = d, toward
                else:
                    closer = d < best_d
                    best_d = ca.if_else(closer, d, best_d)
                    best_v = ca.if_else(closer, toward, best_v)
            v = ca.if_else(best_d < self.near, best_v, away)
        return self.bound * v / ca.fmax(ca.mmax(ca.fabs(v)), 1e-12)


@dataclass(frozen=True, eq=False)
class RobotPush(Disturbance):
    """A robot's ``push``: the :class:`Push` ``base`` of its position (the first k states),
    lifted to its state by the robot's own rule (:meth:`stt_sym.task.robots.Robot.lift_push`:
    the unicycle's x, y rows and a heading turn toward the push, the double integrator's
    accelerations)."""

    kind: str
    bound: float
    base: Push
    robot: object
    state_dependent: bool = field(default=True, init=False)
    exact_enclosure: bool = field(default=False, init=False)

    @property
    def n(self) -> int:
        return self.robot.n

    def key(self) -> tuple:
        return ("robot", self.robot.key or id(self.robot), self.base.key())

    def expr(self, t, x=None):
        if x is None:
            raise ValueError("the push disturbance depends on the state: pass x")
        k = self.base.n
        return self.robot.lift_push(x, self.base.expr(t, x[:k]), self.bound)


@dataclass(frozen=True, eq=False)
class Worst(Disturbance):
    """w(t, x) = bound · sign(v(t, x)), v = ``push(t, x)`` the method's own hardest direction.

    A method that can meet it states ``worst_push(t, x)`` (a CasADi expression of symbolic t, x:
    the direction in which w lowers the margin of its own guarantee fastest) and ``worst_key()``
    (a hashable value naming that push, for caches of compiled steps). The sign makes it the
    corner of the box ‖w‖∞ ≤ w̄ that maximises v·w."""

    kind: str
    bound: float
    dim: int
    push: object = None
    push_key: tuple = ()
    state_dependent: bool = field(default=True, init=False)
    exact_enclosure: bool = field(default=False, init=False)

    @property
    def n(self) -> int:
        return self.dim

    def key(self) -> tuple:
        return (self.kind, float(self.bound), self.push_key)

    def expr(self, t, x=None):
        if x is None:
            raise ValueError("the worst-case disturbance depends on the state: pass x")
        return self.bound * ca.sign(self.push(t, x))


def worst_for(method, spec, dim: int | None = None) -> Worst:
    """The ``worst`` disturbance of ``spec`` against ``method`` (its stated push), one line when
    the method states none; ``dim``: the state's dimension (a robot's own, default ``spec.n``)."""
    push = getattr(method, "worst_push", None)
    if push is None:
        name = getattr(method, "name", type(method).__name__)
        raise PlanError(
            f"disturbance.kind='worst': method {name!r} states no worst-case push (worst_push); "
            "expected a method that names its own constraint, or another disturbance kind"
        )
    n = spec.n if dim is None else int(dim)
    return Worst("worst", float(spec.disturbance.bound), n, push, tuple(method.worst_key()))


def robot_disturbance_of(task) -> Disturbance:
    """The disturbance of a robot run of ``task`` (a robot :class:`~stt_sym.task.task.Task`) on
    the robot's whole state: the kinds of time as :func:`disturbance_for` makes them (drawn up
    to :data:`DEFAULT_HORIZON`), ``push`` as :class:`RobotPush` (the nearest obstacle grown by
    the body radius, so ``near`` is the body's clearance; the stated target's centre); ``worst``
    is made for a method (:func:`worst_for`), not here."""
    robot, problem = task.robot, task.stated_spec
    settings = problem.disturbance
    if settings.kind != "push":
        return disturbance_for(settings, robot.n, spec=None)
    centre = tuple(0.5 * (problem.target.lo_array + problem.target.hi_array))
    unsafe = tuple(task.metrics_spec.unsafe)
    base = Push("push", float(settings.bound), robot.k, unsafe, centre, float(settings.near))
    return RobotPush("push", float(settings.bound), base, robot)


def _toward(u, x, t, n: int):
    """The direction from x to the nearest point of obstacle ``u`` at t (to the centre of its
    bounded dimensions when x is inside it), zero in the dimensions the obstacle does not bound."""
    d = u.displacement_expr(t)
    if u.shape == "disk":
        return ca.vertcat(*[u.center[i] + d[i] - x[i] if i < u.k else 0 * x[i] for i in range(n)])
    out, inside = [], []
    for i in range(n):
        lo, hi = u.lo[i], u.hi[i]
        di = d[i] if i < u.k else 0.0
        if np.isinf(lo) and np.isinf(hi):
            out.append(0 * x[i])
            inside.append(0 * x[i])
            continue
        out.append(ca.fmin(ca.fmax(x[i], lo + di), hi + di) - x[i])
        inside.append(0.5 * (lo + hi) + di - x[i] if np.isfinite(lo) and np.isfinite(hi) else 0 * x[i])
    return ca.if_else(u.distance_expr(x, t) > 0, ca.vertcat(*out), ca.vertcat(*inside))


def _poisson_times(rng: np.random.Generator, rate: float, horizon: float) -> np.ndarray:
    """Event times of a Poisson process of ``rate`` on [0, horizon] (drawn one by one, so the
    times below any horizon do not depend on the horizon)."""
    out, t = [], 0.0
    while True:
        t += rng.exponential(1.0 / rate)
        if t > horizon:
            return np.array(out)
        out.append(t)


def _signs(rng: np.random.Generator, size) -> np.ndarray:
    return np.where(rng.random(size) < 0.5, -1.0, 1.0)


def disturbance_for(settings: DisturbanceSettings, n: int, *, spec=None) -> Disturbance:
    """Build the disturbance a task asks for (module docstring for the kinds).

    ``spec``: the task (the push kind needs its obstacles and target; the switching kinds
    draw their switch times up to its horizon, else up to :data:`DEFAULT_HORIZON`, the same times
    below either).
    """
    kind, w = settings.kind, settings.bound
    omega0 = 2 * np.pi * settings.frequency
    if kind in ("none", "sinusoidal"):
        amps = np.ones((n, 1))
        phases = np.arange(n, dtype=float)[:, None] * (np.pi / 2)
        return Fourier(kind, w, amps, np.array([omega0]), phases)
    if kind == "random":
        rng = np.random.default_rng(settings.seed)
        k = 6
        amps = rng.uniform(0.2, 1.0, size=(n, k))
        omegas = omega0 * rng.uniform(0.2, 2.0, size=k)
        phases = rng.uniform(0, 2 * np.pi, size=(n, k))
        return Fourier("random", w, amps, omegas, phases)
    horizon = float(spec.t_end) if spec is not None else DEFAULT_HORIZON
    # Each class its own stream of the seed: the draws of one class never shift another's.
    stream = {"bias": 1, "gust": 2, "bang-bang": 3}
    if kind == "bias":
        rng = np.random.default_rng([settings.seed, stream[kind]])
        s = _signs(rng, n)
        return Steps(kind, w, tuple(np.zeros(0) for _ in range(n)), tuple(np.array([w * si]) for si in s))
    if kind == "gust":
        rng = np.random.default_rng([settings.seed, stream[kind]])
        ts = _poisson_times(rng, settings.frequency, horizon)
        vals = np.zeros((ts.size + 1, n))  # segment 0 calm, then gust, calm, gust, ...
        vals[1::2] = w * _signs(rng, vals[1::2].shape)
        return Steps(kind, w, tuple(ts.copy() for _ in range(n)), tuple(vals[:, i].copy() for i in range(n)))
    if kind == "bang-bang":
        times, values = [], []
        for i in range(n):
            rng = np.random.default_rng([settings.seed, stream[kind], i])
            s0 = _signs(rng, 1)[0]
            ts = _poisson_times(rng, settings.frequency, horizon)
            times.append(ts)
            values.append(w * s0 * (-1.0) ** np.arange(ts.size + 1))
        return Steps(kind, w, tuple(times), tuple(values))
    if kind == "push":
        if spec is None:
            raise SpecError("disturbance.kind='push': needs the task (its obstacles and target)")
        centre = tuple(0.5 * (spec.target.lo_array + spec.target.hi_array))
        return Push(kind, w, n, tuple(spec.unsafe), centre, float(settings.near))
    if kind == "worst":
        raise SpecError(
            "disturbance.kind='worst': pushes each method toward its own constraint, so it is made "
            "for a method (stt-sym run or compare), not from the task alone"
        )
    raise SpecError(f"disturbance.kind={kind!r}: no realisation for it")  # pragma: no cover


def disturbance_of(spec) -> Disturbance:
    """The disturbance of the task ``spec`` (its ``[disturbance]`` settings)."""
    return disturbance_for(spec.disturbance, spec.n, spec=spec)
