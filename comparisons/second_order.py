"""The baselines on the double integrator: linear-model MPC and an HOCBF-QP, as their communities run them.

A double-integrator task (:mod:`stt_sym.task.second_order`) states q″ = u + w per position,
state (q, q′) ∈ R^{2k}, |w_i| ≤ w̄ on the accelerations, the velocity box |q′_i| ≤ v_max,i, the
input box |u_i| ≤ u_max,i, a body ball of radius r_b, and S, T and the obstacles (boxes and balls,
static or moving) over the positions. The STT designs a tube of the output y = q + β q′; the two
baselines here work on the same robot with the same information (the model, both boxes, w̄, the
obstacles and their motion, the control period, and a route: below) and run through the same held
loop (:func:`stt_sym.sim.robot.simulate_robot`), judged by the same rule.

**The route** (both baselines; the STT gets its planner's). The shortest path from the start to
T's centre among the obstacles' covers (their bounding boxes grown by ``route_clearance``), by
the visibility graph of :func:`stt_sym.plan.bounds.shortest_path_to_box` (the route of the effort
bound L*; a straight line outside the plane or without static obstacles), time-scaled rest to rest
by a trapezoid: acceleration ``accel_fraction`` (u_max − w̄), cruise speed at most
``speed_fraction`` v_max, arriving at ``arrival`` · t_c (sooner when the speed cap leaves no
slower profile; later only when the caps cannot make it). It gives p_ref(t), v_ref(t), a_ref(t).
A box obstacle in the way of a regulator toward T's centre is the classic local minimum of both
methods; the route is how their users avoid it (the first-order baselines follow the planner's
waypoints for the same reason).

**Obstacles** (both): the baselines' one cover (:mod:`comparisons.obstacles`), a ball exactly
(its circle or sphere) and a box by its corner-covering superellipse of exponent ``cover_p``
(20 here, not the first-order baselines' 8: the narrow passage's 0.5 m corridors close under the
wider cover), grown by the body radius, ``obstacle_margin`` and the hold margin
(√k v̄ + √k h w̄) h/2 (v̄ = v_max: the between-sample proof of the loop clears a tick whose two
samples are each that far out). A moving obstacle's cover is where it will be at each time.

**MPC** (:class:`DoubleIntegratorMPC`). Multiple shooting on N = ``intervals`` (30) intervals, the
first the control period, the others ``dt`` (0.2 s): a 5.9 s horizon. The model is the exact
zero-order-hold discretisation q⁺ = q + h q′ + h²/2 (u + d̂), q′⁺ = q′ + h (u + d̂). Hard
constraints: the input box |u_i| ≤ u_max,i and the velocity box |q′_i| ≤ v_max,i − 2.5 h w̄ at every
node (q′ is affine in time on an interval, so the nodes are its extremes; the tightening covers
one tick of w − d̂ and the between-sample bound h w̄/2). Soft (own slack per row, L1 + L2): every
obstacle at every node and at every interval's midpoint, its cover grown by the position
tightening r(τ) = √k w̄ (min(τ, δ)²/2 + δ (τ − δ)₊) (the drift of the one hold the next solve does
not see, and the velocity error it leaves; a first-order margin, not a recursive-feasibility
argument); and from t_c on every node in T shrunk by ``target_margin`` of its half-widths (the
terminal set, from the moment the deadline enters the horizon). Cost Σ h_k (q ‖p_k − p_ref‖² +
q_v ‖q′_k − v_ref‖² + r ‖u_k − u_ss‖²) + q_f (‖p_N − p_ref‖² + ‖q′_N − v_ref‖²): the route's
reference at each node's time, toward T's centre at rest. *Offset-free* (``observer``, on for the
token ``mpc``, off for ``mpc-nominal``): the disturbance estimate d̂ ∈ R^k on the accelerations
enters the prediction, estimated from the one-tick residual of the exact model with the applied
input (the mean w of the tick), filtered with a time constant of ``observer_periods`` control
periods; the input cost is about the steady-state input u_ss = −d̂. fatrop through CasADi (IPOPT
when fatrop is not built in or fails), warm-started from the previous plan moved onto the new
grid; on a failure retried cold (the reference as the guess), then with IPOPT, then the previous
plan's next input is applied.

**HOCBF-QP** (:class:`DoubleIntegratorCBFQP`). A position barrier h_j(t, p) ≥ 0 per obstacle
(its cover scaled by its smallest semi-axis, so that h is a length: a ball's is its exact
distance), relative degree 2 in u; the higher-order CBF of Xiao & Belta (IEEE TAC 2022) with
ψ₁ = ḣ + α₁ h and the constraint ψ̇₁ + α₂ ψ₁ ≥ κ_h ‖∇h‖₁ w̄ (robust to the acceleration
disturbance, Hölder). At rest beside an obstacle the robust row needs α₁ α₂ h ≥ κ_h ‖∇h‖₁ w̄: with one
slow α for both (α₁ = α₂ ≈ 0.3 1/s) the robot is held ~0.6 m off every face and the narrow
passage's corridors close, so the inner rate α₂ is fast (sampling-bounded) and α₁ slow.
The velocity box as first-order barriers v_lim ∓ q′_i ≥ 0, v_lim = v_max − h w̄/2, with
rate α_v = ``alpha_v_period``/δ (held: h_{k+1} ≥ (1 − α_v δ) h_k). The tracking term is a relaxed
CLF of the sliding variable σ = (q′ − v_ref) + κ (p − p_ref) (σ → 0 gives p → p_ref at rate κ),
V = ‖σ‖²: 2σᵀ (u − a_ref + κ (q′ − v_ref)) + m_V ≤ −λ V + δ_V, m_V the robust term
2 ‖σ‖₁ w̄ in a boundary layer ‖σ‖ < ``clf_layer``. The QP at every sample, in (u, δ_V):

    minimise    ‖u‖² + p δ_V²
    subject to  ∇h_j · u ≥ −L_f²h_j − (α₁ + α₂) L_f h_j − α₁ α₂ h_j + κ_h ‖∇h_j‖₁ w̄   (HOCBF)
                CLF row                                                  (relaxed)
                max(−u_max, −α_v (v_lim + q′_i) + w̄) ≤ u_i ≤ min(u_max, α_v (v_lim − q′_i) − w̄)

The time constants are fractions of t_c, bounded by the sampling and by the input box:
α₁ = min(``alpha_tc``/t_c, ``alpha_brake`` (u_max − 2w̄)/v_max) (the last: on ψ₁ = 0 the row
needs ḧ ≥ α₁ v + κ_h w̄, so the HOCBF with an input box is feasible there only while
α₁ v ≤ u_max − 2w̄, a known limitation of the method), α₂ = ``alpha2_period``/δ,
κ = 1/max(``tau_p_tc`` t_c, 2δ), λ = 2/max(``tau_v_tc`` t_c, 2δ).
OSQP through its Python interface; an infeasible QP is solved again without the CLF row, and if
that fails too the robot brakes (u = clip(−q′/δ)) for the tick (both counted).
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
import scipy.sparse as sp

from comparisons.obstacles import nearest_row, obstacle_covers
from comparisons.shooting import (
    Layout,
    Rows,
    ShootingMPC,
    check_integer,
    check_solver,
    check_target_margin,
    cover_symbols,
    decision_symbols,
    slack_cost,
)
from comparisons.unicycle import _check_settings
from stt_sym.errors import SpecError
from stt_sym.memo import memo
from stt_sym.plan.bounds import shortest_path_to_box
from stt_sym.task.spec import Spec
from stt_sym.task.task import as_task

__all__ = [
    "DoubleIntegratorCBFQP",
    "DoubleIntegratorCBFSettings",
    "DoubleIntegratorMPC",
    "DoubleIntegratorMPCSettings",
    "Route",
    "route_for",
]


def _robot_of(spec: Spec):
    task = as_task(spec)
    if task.robot is None or task.robot.name != "double_integrator":
        raise SpecError(
            f"system.model={spec.system.model!r}: the double-integrator baselines need a "
            "double_integrator task"
        )
    return task.robot


def _fatrop_available() -> bool:
    try:
        return bool(ca.has_nlpsol("fatrop"))
    except Exception:  # pragma: no cover - an old CasADi
        return False


# --- the route ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Route:
    """A polyline from the start to T's centre, time-scaled rest to rest by a trapezoid."""

    points: np.ndarray  # (P, k)
    lengths: np.ndarray  # cumulative arc length at each point
    accel: float
    cruise: float
    t_arrive: float

    @property
    def length(self) -> float:
        return float(self.lengths[-1])

    def _s(self, t):
        """Arc length, speed and acceleration of the trapezoid at times t."""
        t = np.asarray(t, dtype=float)
        a, v, L = self.accel, self.cruise, self.length
        if L <= 0 or v <= 0:
            z = np.zeros_like(t)
            return z, z, z
        ta = v / a
        tc = self.t_arrive - ta  # start of the deceleration
        s = np.where(
            t < ta,
            0.5 * a * np.clip(t, 0, None) ** 2,
            np.where(
                t < tc, 0.5 * a * ta**2 + v * (t - ta), L - 0.5 * a * np.clip(self.t_arrive - t, 0, None) ** 2
            ),
        )
        sd = np.where(
            t < ta, a * np.clip(t, 0, None), np.where(t < tc, v, a * np.clip(self.t_arrive - t, 0, None))
        )
        sdd = np.where(t < ta, a, np.where(t < tc, 0.0, -a))
        done = t >= self.t_arrive
        s = np.where(done, L, np.clip(s, 0, L))
        sd = np.where(done | (t < 0), 0.0, sd)
        sdd = np.where(done | (t < 0), 0.0, sdd)
        return s, sd, sdd

    def at(self, t):
        """(p_ref, v_ref, a_ref) at times t, each (len(t), k)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        s, sd, sdd = self._s(t)
        seg = np.clip(np.searchsorted(self.lengths, s, side="right") - 1, 0, len(self.points) - 2)
        d = self.points[seg + 1] - self.points[seg]
        n = np.linalg.norm(d, axis=1, keepdims=True)
        u = np.divide(d, n, out=np.zeros_like(d), where=n > 0)
        p = self.points[seg] + u * (s - self.lengths[seg])[:, None]
        return p, u * sd[:, None], u * sdd[:, None]


def route_for(
    spec: Spec,
    robot,
    covers,
    *,
    clearance: float,
    accel_fraction: float,
    speed_fraction: float,
    arrival: float,
    accel: float | None = None,
) -> Route:
    """The route of module docstring, from the task's start position to T's centre; ``accel``: the
    trapezoid's acceleration itself (default ``accel_fraction`` (u_max − w̄), an input that is an
    acceleration)."""
    k = robot.m
    x0 = np.asarray(spec.state0[:k], dtype=float)
    goal = np.asarray(spec.target.center, dtype=float)
    pts = [x0, goal]
    static = [c for c in covers if not c.moving]
    if k == 2 and static:
        boxes = []
        for c in static:
            lo, hi = np.full(k, -np.inf), np.full(k, np.inf)
            idx = list(c.dims)
            lo[idx] = c.center - c.axes - clearance
            hi[idx] = c.center + c.axes + clearance
            boxes.append((lo, hi))
        length, path = shortest_path_to_box(x0, goal, goal, boxes)
        if math.isfinite(length) and path:
            pts = [np.asarray(p, dtype=float) for p in path]
    points = np.array(pts)
    keep = [0] + [i for i in range(1, len(points)) if np.linalg.norm(points[i] - points[i - 1]) > 1e-12]
    points = points[keep] if len(keep) > 1 else np.vstack([points[0], points[0]])
    lengths = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    L = float(lengths[-1])
    a = accel_fraction * (min(robot.u_max) - robot.w_bar) if accel is None else accel_fraction * accel
    v_cap = speed_fraction * min(robot.v_max)
    T = arrival * spec.t_c
    disc = (a * T) ** 2 - 4 * a * L
    v = 0.5 * (a * T - math.sqrt(disc)) if disc >= 0 else a * T / 2
    v = min(v, v_cap, math.sqrt(a * L) if L > 0 else 0.0)
    t_arr = (L / v + v / a) if v > 0 else 0.0
    return Route(points, lengths, a, v, t_arr)


def route_expr(route: Route, t, samples: int = 2001):
    """(p_ref(t), v_ref(t)) of ``route`` as CasADi expressions of t: linear between ``samples``
    times over [0, t_arrive + 1] (at rest at T's centre after), t clamped to that range."""
    end = float(route.t_arrive) + 1.0
    times = np.linspace(0.0, end, samples)
    p, v, _ = route.at(times)
    s = ca.fmin(ca.fmax(t, 0.0), end)
    k = p.shape[1]
    pe = ca.vertcat(*[ca.interpolant(f"route_p{i}", "linear", [times], p[:, i])(s) for i in range(k)])
    ve = ca.vertcat(*[ca.interpolant(f"route_v{i}", "linear", [times], v[:, i])(s) for i in range(k)])
    return pe, ve


def _route_key(route: Route) -> tuple:
    return (route.points.tobytes(), float(route.accel), float(route.cruise), float(route.t_arrive))


def _hold(robot, period: float, w_bar: float) -> float:
    """The hold margin (√k v̄ + √k h w̄) h/2 (module docstring)."""
    rk = math.sqrt(robot.m)
    return 0.5 * (rk * min(robot.v_max) + rk * period * w_bar) * period


# --- MPC ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DoubleIntegratorMPCSettings:
    """The double integrator's MPC (module docstring); ``control_period`` is set by the study."""

    intervals: int = 30
    dt: float = 0.2
    control_period: float | None = None
    q: float = 1.0
    q_v: float = 0.5
    r: float = 2.0
    q_terminal: float = 10.0
    target_margin: float = 0.2
    obstacle_margin: float = 0.02
    cover_p: float = 20.0
    hold_margin: bool = True
    tighten: bool = True
    interior_checks: bool = True
    slack_l1: float = 1e3
    slack_l2: float = 1e2
    observer: bool = False
    observer_periods: float = 3.0
    route_clearance: float = 0.08
    accel_fraction: float = 0.8
    speed_fraction: float = 0.9
    arrival: float = 0.8
    solver: str = "fatrop"
    jit: bool = field(default_factory=lambda: os.environ.get("STT_SYM_MPC_JIT", "1") != "0")
    warm_start: bool = True
    retry: bool = True
    u_max: float | None = None  # the study's componentwise bound (unused: the robot's box is the task's)

    def __post_init__(self) -> None:
        check_integer(self, "intervals", 2)
        _check_settings(
            self,
            positive=("dt", "control_period", "r", "observer_periods", "cover_p"),
            nonneg=("q", "q_v", "q_terminal", "obstacle_margin", "slack_l1", "slack_l2", "route_clearance"),
            fraction=("accel_fraction", "speed_fraction", "arrival"),
        )
        check_target_margin(self)
        if self.cover_p < 2:
            raise SpecError(f"DoubleIntegratorMPCSettings.cover_p={self.cover_p!r}: expected >= 2")
        check_solver(self)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


#: Symbolic NLPs by structure (one per task geometry and grid in a process).
_DI_NLPS = memo("double-integrator-mpc-nlps", 8, "symbolic double-integrator MPC NLPs by structure")


class DoubleIntegratorMPC(ShootingMPC):
    """MPC ``u = mpc(t, x)`` of a double-integrator task (module docstring)."""

    name = "MPC (double integrator)"
    nlp_name = "di_mpc"

    def __init__(
        self, spec: Spec, settings: DoubleIntegratorMPCSettings | None = None, w_max: float | None = None
    ):
        st = settings or DoubleIntegratorMPCSettings()
        r = _robot_of(spec)
        self.k = self.n_u = self.n_dhat = r.m
        self._setup(
            spec, st, r, w_max, float(st.control_period or spec.controller.period or spec.simulation.dt)
        )
        self.u_max = np.asarray(r.u_max, dtype=float)
        self.u_lo, self.u_hi = -self.u_max, self.u_max
        self.v_lim = np.asarray(r.v_max, dtype=float) - (
            2.5 * self.period * self.w_max if st.tighten else 0.0
        )
        self._target_set()
        self.hold = _hold(r, self.period, self.w_max) if st.hold_margin else 0.0
        self.grow = r.body_radius + st.obstacle_margin + self.hold
        self.covers = obstacle_covers(spec, margin=self.grow, p=st.cover_p)
        self.route = route_for(
            spec, r, self.covers, clearance=st.route_clearance, accel_fraction=st.accel_fraction,
            speed_fraction=st.speed_fraction, arrival=st.arrival,
        )  # fmt: skip
        self._observer()
        self.solver_name = st.solver if (st.solver != "fatrop" or _fatrop_available()) else "ipopt"
        self._checks = 1 if st.interior_checks else 0
        self._build()
        self.reset()

    # --- the NLP --------------------------------------------------------------------------------

    def radius(self, tau) -> np.ndarray:
        """The position tightening r(τ) = √k w̄ (min(τ, δ)²/2 + δ (τ − δ)₊) (module docstring)."""
        tau = np.asarray(tau, dtype=float)
        if not self.settings.tighten or self.w_max == 0:
            return np.zeros_like(tau)
        d = self.period
        return math.sqrt(self.k) * self.w_max * (np.minimum(tau, d) ** 2 / 2 + d * np.maximum(tau - d, 0.0))

    def _interior_times(self, j: int) -> list:
        """The midpoint of interval j."""
        return [self.tau[j] + 0.5 * self.h[j]] if self._checks else []

    def _build(self) -> None:
        N, k = self.N, self.k
        key = (
            N,
            k,
            self._checks,
            tuple((c.dims, tuple(c.axes), float(c.p)) for c in self.covers),
            tuple(self.u_max),
        )
        self._compile(_DI_NLPS.get_or_make(key, lambda: self._symbolic(len(self.covers))))

    def _symbolic(self, n_obs: int) -> dict:
        N, k, checks = self.N, self.k, self._checks
        n = 2 * k
        x_init, dhat = ca.SX.sym("x_init", n), ca.SX.sym("dhat", k)
        active = ca.SX.sym("active", N + 1)
        hs = ca.SX.sym("h", N)
        wts = ca.SX.sym("w", 7)  # q, q_v, r, q_f, l1, l2, (unused)
        ref = ca.SX.sym("ref", n, N + 1)
        tlo, thi = ca.SX.sym("tlo", k), ca.SX.sym("thi", k)
        vlim = ca.SX.sym("vlim", k)
        n_rows = [self._n_rows(j) for j in range(N + 1)]
        cen, grow, flat_c, flat_g = cover_symbols(self.covers, n_rows)
        P = ca.vertcat(x_init, dhat, active, hs, wts, ca.vec(ref), tlo, thi, vlim, *flat_c, *flat_g)
        q, qv, rr, qf, l1, l2 = (wts[i] for i in range(6))
        n_s = [k + n_obs * n_rows[j] for j in range(N + 1)]
        X, U, Sl = decision_symbols(N, n, k, n_s)
        rows = Rows()
        add = rows.add

        def step(x, u, h, frac=1.0):
            tt = frac * h
            return ca.vertcat(x[:k] + tt * x[k:] + 0.5 * tt**2 * (u + dhat), x[k:] + tt * (u + dhat))

        def path(j, mid):
            xj, sj = X[j], Sl[j]
            rows.terminal(active[j], tlo, thi, xj, sj, k)
            pts = ([xj] if j >= 1 else []) + ([mid] if mid is not None else [])
            rows.obstacles(self.covers, pts, cen[j], grow[j], sj, k)
            if j >= 1:  # the velocity box, hard
                add(xj[k:] - vlim, -np.inf, 0.0)
                add(xj[k:] + vlim, 0.0, np.inf)

        J = 0
        w_parts, layout = [], Layout()
        for j in range(N):
            w_parts += [X[j], U[j], Sl[j]]
            layout.stage(n, k, n_s[j])
            add(X[j + 1] - step(X[j], U[j], hs[j]), 0.0, 0.0)  # gap closing first (fatrop)
            if j == 0:
                add(X[0] - x_init, 0.0, 0.0)
            mid = step(X[j], U[j], hs[j], 0.5) if checks else None
            path(j, mid)
            add(U[j], -self.u_max, self.u_max)
            ep, ev = X[j][:k] - ref[:k, j], X[j][k:] - ref[k:, j]
            du = U[j] + dhat
            J += hs[j] * (q * ca.dot(ep, ep) + qv * ca.dot(ev, ev) + rr * ca.dot(du, du))
            J += slack_cost(l1, l2, Sl[j])
        w_parts += [X[N], Sl[N]]
        layout.final(n, n_s[N])
        path(N, None)
        ep, ev = X[N][:k] - ref[:k, N], X[N][k:] - ref[k:, N]
        J += qf * (ca.dot(ep, ep) + ca.dot(ev, ev)) + l1 * ca.sum1(Sl[N]) + l2 * ca.dot(Sl[N], Sl[N])
        return rows.built(w_parts, P, J, layout)

    # --- the loop ---------------------------------------------------------------------------------

    def _reference(self, t: float) -> np.ndarray:
        p, v, _ = self.route.at(t + self.tau)
        return np.hstack([p, v])  # (N + 1, 2k)

    def _parameters(self, t: float, x: np.ndarray) -> np.ndarray:
        st = self.settings
        active, cen, grow = self._moving(t)
        wts = [st.q, st.q_v, st.r, st.q_terminal, st.slack_l1, st.slack_l2, 0.0]
        ref = self._reference(t).T  # (2k, N + 1), column-major below
        parts = [x, self.dhat, active, self.h, wts, ref.ravel(order="F"), self.t_lo, self.t_hi, self.v_lim]
        return self._flat([*parts, *cen, grow])

    def cold_guess(self, t: float, x: np.ndarray) -> np.ndarray:
        """The route's reference at the node times (its inputs the reference's accelerations)."""
        X = self._reference(t)
        X[0] = x
        _, _, a = self.route.at(t + self.tau[:-1])
        return self._pack(X, np.clip(a, -self.u_max, self.u_max))

    def _residual(self, dt: float, x0: np.ndarray, u0: np.ndarray, x: np.ndarray) -> np.ndarray:
        """The one-tick residual of the exact model on the velocities (the tick's mean w)."""
        k = self.k
        return (x[k:] - x0[k:]) / dt - u0

    # --- its worst push (ShootingMPC.worst_push) ------------------------------------------------

    def _worst_lift(self, x, v_pos):
        return ca.vertcat(0 * x[: self.k], v_pos)  # w acts on the accelerations

    def _worst_cost(self, t, x):
        """+∂/∂w of its stage cost at node 1 with the free motion, p₁ ≈ q + δ q′ + δ²/2 w,
        q′₁ ≈ q′ + δ w: q δ² (p₁ − p_ref) + 2 q_v δ (q′₁ − v_ref) at t + δ (the route's reference),
        the acceleration that undoes the plan's progress fastest."""
        k, d, st = self.k, float(self.h[0]), self.settings
        pr, vr = route_expr(self.route, t + d)
        q, qd = x[:k], x[k:]
        return self._worst_lift(x, st.q * d**2 * (q + d * qd - pr) + 2.0 * st.q_v * d * (qd - vr))

    def _worst_drift(self) -> float:
        return math.sqrt(self.k) * self.w_max * self.period**2 / 2.0

    def _worst_cost_key(self) -> tuple:
        st = self.settings
        return ("node-1 tracking cost", st.q, st.q_v, float(self.h[0]), _route_key(self.route))

    def notes(self) -> list[str]:
        st = self.settings
        out = [
            f"double-integrator MPC: N = {self.N}, first interval {self.h[0]:g} s then {self.h[1]:g} s "
            f"(horizon {self.tau[-1]:g} s), exact ZOH model, {self.solver_name}; |q'| <= "
            f"{self.v_lim.min():.4g} and |u| <= {self.u_max.min():g} hard; obstacles (p = {st.cover_p:g}) "
            "grown by the body "
            f"{self.robot.body_radius:g} m + {st.obstacle_margin:g} m + hold {self.hold:.3g} m + r(τ) <= "
            f"{float(self.radius(self.tau[-1])):.3g} m; route {self.route.length:.3g} m at <= "
            f"{self.route.cruise:.3g} m/s, arriving at {self.route.t_arrive:.3g} s"
        ]
        if st.observer:
            out.append(
                "offset-free: d̂ on the accelerations, final estimate "
                f"{np.array2string(self.dhat, precision=3)}"
            )
        return out + self._fallback_notes()


# --- HOCBF-QP ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DoubleIntegratorCBFSettings:
    """The double integrator's HOCBF-QP (module docstring)."""

    alpha_tc: float = 8.0
    alpha_brake: float = 0.8
    alpha2_period: float = 0.5
    alpha_v_period: float = 0.5
    tau_p_tc: float = 0.1
    tau_v_tc: float = 0.03
    margin: float = 0.02
    cover_p: float = 20.0
    hold_margin: bool = True
    barrier_robust: float = 1.0
    clf_robust: float = 1.0
    clf_layer: float = 0.05
    relax_weight: float = 100.0
    route_clearance: float = 0.08
    accel_fraction: float = 0.8
    speed_fraction: float = 0.9
    arrival: float = 0.8
    period: float | None = None
    u_max: float | None = None  # the study's componentwise bound (unused: the robot's box is the task's)

    def __post_init__(self) -> None:
        _check_settings(
            self,
            positive=(
                "alpha_tc", "alpha2_period", "alpha_brake", "alpha_v_period", "tau_p_tc", "tau_v_tc",
                "clf_layer", "relax_weight", "period", "cover_p",
            ),
            nonneg=("margin", "barrier_robust", "clf_robust", "route_clearance"),
            fraction=("accel_fraction", "speed_fraction", "arrival"),
        )  # fmt: skip
        if self.alpha_v_period > 1:
            raise SpecError(
                f"DoubleIntegratorCBFSettings.alpha_v_period={self.alpha_v_period!r}: expected <= 1 "
                "(α_v δ <= 1 keeps the held velocity barrier)"
            )

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


class DoubleIntegratorCBFQP:
    """The HOCBF-QP ``u = cbf(t, x)`` of a double-integrator task (module docstring)."""

    name = "CBF-QP (double integrator, HOCBF)"

    def __init__(
        self, spec: Spec, settings: DoubleIntegratorCBFSettings | None = None, w_max: float | None = None
    ):
        import osqp

        st = settings or DoubleIntegratorCBFSettings()
        self.spec, self.settings = spec, st
        self.robot = r = _robot_of(spec)
        self.k = k = r.m
        self.w_max = w = float(spec.disturbance.bound if w_max is None else w_max)
        self.period = T = float(st.period or spec.controller.period or spec.simulation.dt)
        self.u_max = np.asarray(r.u_max, dtype=float)
        v_max = np.asarray(r.v_max, dtype=float)
        t_c = spec.t_c
        a_bar = float(self.u_max.min()) - w
        if a_bar <= 0:
            raise SpecError(
                f"u_max = {self.u_max.min():g} <= w̄ = {w:g}: the disturbance out-pushes every input"
            )
        # α₁ (the position's rate): a fraction of t_c, capped by braking (module docstring); α₂ the
        # inner rate of ψ₁, bounded by the sampling.
        self.alpha = min(st.alpha_tc / t_c, st.alpha_brake * (a_bar - w) / float(v_max.max()))
        if self.alpha <= 0:
            raise SpecError(f"u_max = {self.u_max.min():g}: no braking left after 2 w̄ = {2 * w:g}")
        self.alpha2 = st.alpha2_period / T
        self.alpha_v = st.alpha_v_period / T
        self.kappa = 1.0 / max(st.tau_p_tc * t_c, 2 * T)
        self.lam = 2.0 / max(st.tau_v_tc * t_c, 2 * T)
        self.v_lim = v_max - 0.5 * T * w
        self.hold = _hold(r, T, w) if st.hold_margin else 0.0
        self.grow = r.body_radius + st.margin + self.hold
        self.covers = obstacle_covers(spec, margin=self.grow, p=st.cover_p)
        self.route = route_for(
            spec, r, self.covers, clearance=st.route_clearance, accel_fraction=st.accel_fraction,
            speed_fraction=st.speed_fraction, arrival=st.arrival,
        )  # fmt: skip
        self._build_terms()
        J = self.J = len(self.covers)
        # OSQP: z = (u, δ); rows: CLF, barriers, the combined input and velocity box per input
        self.P = sp.csc_matrix(np.diag([2.0] * k + [2.0 * st.relax_weight]))
        dense = np.zeros((1 + J + k, k + 1))
        dense[0, :] = 1.0
        dense[1 : 1 + J, :k] = 1.0
        dense[1 + J :, :k] = np.eye(k)
        A = sp.csc_matrix(dense)
        A.sort_indices()
        self._cols = np.repeat(np.arange(k + 1), np.diff(A.indptr))
        self._rows = A.indices.copy()
        self._dense = dense
        self.solver = osqp.OSQP()
        self.inf = float(self.solver.constant("OSQP_INFTY"))
        self.l = np.full(1 + J + k, -self.inf)
        self.u = np.full(1 + J + k, self.inf)
        self.l[1 + J :], self.u[1 + J :] = -self.u_max, self.u_max
        self.solver.setup(
            self.P, np.zeros(k + 1), A, self.l, self.u, verbose=False, polishing=False, warm_starting=True,
            eps_abs=1e-9, eps_rel=1e-9, max_iter=20000,
        )  # fmt: skip
        self._ok = {int(osqp.SolverStatus.OSQP_SOLVED), int(osqp.SolverStatus.OSQP_SOLVED_INACCURATE)}
        self.reset()

    def _build_terms(self) -> None:
        k = self.k
        t, x = ca.SX.sym("t"), ca.SX.sym("x", 2 * k)
        hs, a_h, lo_h = self._barrier_rows(t, x)

        def cat(xs, shape):
            return ca.vertcat(*xs) if xs else ca.DM.zeros(*shape)

        self._terms = ca.Function(
            "di_cbf_terms", [t, x], [cat(hs, (0, 1)), cat(a_h, (0, k)), cat(lo_h, (0, 1))]
        )

    def _barrier_rows(self, t, x):
        """Per cover: h (a length), ∇_p h (the row's input coefficients) and the row's lower bound
        on ∇h · u (module docstring), as expressions of t and x."""
        k, st, w = self.k, self.settings, self.w_max
        a1, a2 = self.alpha, self.alpha2
        p, qd = x[:k], x[k:]
        hs, a_h, lo_h = [], [], []
        for cover in self.covers:
            h = cover.expr(p, t) * float(np.min(cover.axes))  # a length (module docstring)
            dh_p = ca.jacobian(h, p)
            lf = ca.mtimes(dh_p, qd) + ca.jacobian(h, t)  # ḣ without u
            dlf_x = ca.jacobian(lf, x)
            lf2 = ca.mtimes(dlf_x[:, :k], qd) + ca.jacobian(lf, t)  # the drift part of ḧ
            lglf = dlf_x[:, k:]  # = ∇_p h
            m = st.barrier_robust * w * ca.sum2(ca.fabs(lglf))
            hs.append(h)
            a_h.append(lglf)
            lo_h.append(m - lf2 - (a1 + a2) * lf - a1 * a2 * h)
        return hs, a_h, lo_h

    # --- the worst-case disturbance for this method (stt_sym.task.disturbances.Worst) --------

    def worst_push(self, t, x):
        """The HOCBF-QP's hardest push on (q, q′), as a CasADi expression of symbolic t and x: down
        the gradient of its nearest barrier where that barrier's row can bind, up its CLF elsewhere.

        j* is the barrier with the smallest h_j(t, q) (its own covers and margins, a moving
        obstacle's at t). Its row ∇h · u ≥ ℓ_j (the HOCBF's lower bound, module docstring) can
        bind for some input of the box only where β = −ℓ_j − Σ_i u_max,i |∂h/∂q_i| < 0; there
        v = (0, −∇h) and w = w̄ sign(v) on the accelerations lowers ψ̇₁ (and so h) fastest, by
        w̄ ‖∇h‖₁, the whole margin κ_h ‖∇h‖₁ w̄ the robust row budgets. Elsewhere v = (0, σ),
        σ = (q′ − v_ref) + κ (q − p_ref) its sliding variable: ∂V/∂q′ = 2σ, the w that raises its
        CLF V = ‖σ‖² fastest (the robust CLF's worst case)."""
        fn = getattr(self, "_worst_fn", None)
        if fn is None:
            ts, xs = ca.SX.sym("t"), ca.SX.sym("x", 2 * self.k)
            fn = self._worst_fn = ca.Function("di_cbf_worst_push", [ts, xs], [self._worst_push(ts, xs)])
        return fn(t, x)

    def _worst_push(self, t, x):
        k = self.k
        q, qd = x[:k], x[k:]
        pr, vr = route_expr(self.route, t)
        sigma = (qd - vr) + self.kappa * (q - pr)
        zero = 0 * q
        away = ca.vertcat(zero, sigma)
        hs, a_h, lo_h = self._barrier_rows(t, x)
        if not hs:
            return away
        u_max = ca.DM(self.u_max)
        rows = []
        for h, dh, lo in zip(hs, a_h, lo_h):
            dh = dh.T  # (k, 1): ∇_p h
            beta = -lo - ca.dot(u_max, ca.fabs(dh))
            rows.append((h, dh, beta))
        _best_h, best_dh, best_beta = nearest_row(rows)
        return ca.if_else(best_beta < 0, ca.vertcat(zero, -best_dh), away)

    def worst_key(self) -> tuple:
        covers = tuple(
            (c.name, c.dims, c.center.tobytes(), c.axes.tobytes(), float(c.p), c.obstacle)
            for c in self.covers
        )
        constants = (self.alpha, self.alpha2, self.kappa, self.settings.barrier_robust, self.w_max)
        return (
            "double-integrator hocbf-qp barrier level set, else its CLF",
            self.robot.key,
            covers,
            constants,
            self.u_max.tobytes(),
            _route_key(self.route),
        )

    def reset(self) -> None:
        self.min_h = math.inf
        self.qp_failures = 0
        self.stops = 0
        self.qp_time = math.nan

    @property
    def deadlocked(self) -> bool:
        return False

    def _solve(self, a_V, b_V, a_h, lo_h, lo_b, hi_b, with_clf: bool):
        J, k = self.J, self.k
        d = self._dense
        d[0, :k], d[0, k] = a_V, -1.0
        if J:
            d[1 : 1 + J, :k] = a_h
        self.u[0] = min(b_V, self.inf) if with_clf else self.inf
        self.l[1 : 1 + J] = np.clip(lo_h, -self.inf, self.inf)
        self.l[1 + J :], self.u[1 + J :] = lo_b, hi_b
        self.solver.update(Ax=d[self._rows, self._cols], l=self.l, u=self.u)
        res = self.solver.solve(raise_error=False)
        info = res.info
        self.qp_time += float(info.update_time) + float(info.solve_time)
        ok = int(info.status_val) in self._ok and np.all(np.isfinite(res.x))
        return np.asarray(res.x[:k], dtype=float) if ok else None

    def __call__(self, t: float, x) -> np.ndarray:
        t, x = float(t), np.asarray(x, dtype=float).ravel()
        k, w = self.k, self.w_max
        self.qp_time = 0.0
        if not np.all(np.isfinite(x)):
            return np.zeros(k)
        h, a_h, lo_h = (np.asarray(v.full(), dtype=float) for v in self._terms(t, x))
        h = h.ravel()
        if h.size:
            self.min_h = min(self.min_h, float(h.min()))
        p, qd = x[:k], x[k:]
        pr, vr, ar = (v[0] for v in self.route.at(t))
        sigma = (qd - vr) + self.kappa * (p - pr)
        V = float(sigma @ sigma)
        layer = min(1.0, math.sqrt(V) / self.settings.clf_layer)
        m_V = self.settings.clf_robust * layer * 2.0 * float(np.abs(sigma).sum()) * w
        a_V = 2.0 * sigma
        b_V = -self.lam * V - 2.0 * float(sigma @ (-ar + self.kappa * (qd - vr))) - m_V
        # the velocity barriers folded into the input box (module docstring)
        lo_b = np.maximum(-self.u_max, -self.alpha_v * (self.v_lim + qd) + w)
        hi_b = np.minimum(self.u_max, self.alpha_v * (self.v_lim - qd) - w)
        bad = lo_b > hi_b
        if np.any(bad):  # the velocity is already beyond v_lim: brake as hard as the box allows
            mid = np.clip(-np.sign(qd) * self.u_max, -self.u_max, self.u_max)
            lo_b, hi_b = np.where(bad, mid, lo_b), np.where(bad, mid, hi_b)
        u = self._solve(a_V, b_V, a_h.reshape(-1, k), lo_h.ravel(), lo_b, hi_b, True)
        if u is None:
            self.qp_failures += 1
            u = self._solve(a_V, b_V, a_h.reshape(-1, k), lo_h.ravel(), lo_b, hi_b, False)
        if u is None:
            self.stops += 1
            u = -qd / self.period
        return np.clip(u, -self.u_max, self.u_max)

    def notes(self) -> list[str]:
        out = [
            f"double-integrator HOCBF-QP: α₁ = {self.alpha:.3g} 1/s (ψ₁ = ḣ + α₁ h), α₂ = "
            f"{self.alpha2:.3g} 1/s, α_v = "
            f"{self.alpha_v:.3g} 1/s, κ = {self.kappa:.3g} 1/s, λ = {self.lam:.3g} 1/s; covers "
            f"(p = {self.settings.cover_p:g}) grown by "
            f"{self.grow:.3g} m (hold {self.hold:.3g} m); route {self.route.length:.3g} m at <= "
            f"{self.route.cruise:.3g} m/s, arriving at {self.route.t_arrive:.3g} s; min h at the samples "
            f"{self.min_h:.3g} m"
        ]
        if self.qp_failures:
            out.append(f"CBF-QP: {self.qp_failures} QPs infeasible with the CLF row, {self.stops} brakes")
        return out
