"""The baselines on the unicycle itself: nonlinear MPC and a look-ahead CBF-QP, as their communities run them.

A robot task (:mod:`stt_sym.task.robots`) states a differential drive, state (x, y, θ), inputs
(v, ω), ẋ = v cos θ + w₁, ẏ = v sin θ + w₂, θ̇ = ω + w₃ with ‖w‖∞ ≤ w̄, a body disk of radius r_b,
the box u_lo ≤ (v, ω) ≤ u_hi, and S, T and the obstacles over the position. The STT designs a tube
of the look-ahead point's loop; the two baselines here work on the same robot with the same
information (the model, the box, w̄, the obstacles and their motion, the control period) and run
through the same held loop (:func:`stt_sym.sim.robot.simulate_robot`).

**Nonlinear MPC** (:class:`UnicycleMPC`). Multiple shooting on N = 25 intervals of 0.1 s (the
setting of the public arena's MPC, arXiv 2512.05495), the first interval the control period, the
others max(0.1 s, period); on each the input is held and the model is integrated by 4 RK4 steps,
the plant's own scheme. The stage cost h_k (q ‖p_k − c_T‖² + (u_k − u_ss)ᵀ R (u_k − u_ss)) and the
terminal cost q_f ‖p_N − c_T‖² pull the position p toward T's centre c_T; every node whose time
is ≥ t_c must lie in T shrunk by ``target_margin`` of its half-widths (the terminal set, from the
moment the deadline enters the horizon). Obstacles are constraints at every node and every
interior RK4 state: the cover of :mod:`comparisons.obstacles` (a disk exactly, a box by its
corner-covering superellipse) grown by the body radius, ``obstacle_margin`` and the tightening
r(τ) = √2 w̄ min(τ, δ) (the position drift of the one hold the next solve does not see, δ the
control period; a first-order margin, not a recursive-feasibility argument). A moving
obstacle's cover is where it will be at each row's time (its centre an NLP parameter), as the
first-order MPC predicts it. Every state row has its own slack (L1 + L2 penalty); only the input
box is hard. Re-solved at every control call from the measured state, warm-started from the
previous plan moved onto the new grid; on a failure retried cold, then with IPOPT, then the
previous plan's next input is applied.

*Offset-free* (``observer``, on for the token ``mpc``, off for ``mpc-nominal``): as the
first-order ``mpc``, a lumped disturbance estimate d̂ ∈ R³ on all three states enters the
prediction (ẋ = g(x) u + d̂, d̂ an NLP parameter), estimated from the one-tick residual of the
model's own RK4 step with the applied input, filtered with a time constant of
``observer_periods`` control periods; the input cost is taken about the least-squares
steady-state input u_ss = −g(x)⁺ d̂ = (−(cos θ d̂₁ + sin θ d̂₂), −d̂₃).

**Look-ahead CBF-QP** (:class:`UnicycleCBFQP`). The standard barrier for the unicycle: the point
p = (x, y) + ℓ (cos θ, sin θ) moves as ṗ = G(θ) u + D(θ) w, G = [[cos θ, −ℓ sin θ], [sin θ,
ℓ cos θ]] invertible, so every barrier of p has relative degree 1 in (v, ω). Each obstacle's cover
grown by r_b + ℓ (p clear of it keeps the body clear: ‖position − p‖ = ℓ) plus ``margin`` and the
hold margin (v̄_p + √2 (1 + ℓ) w̄) δ/2, v̄_p = √(v̄² + ℓ² ω̄²) the box's largest speed of p (the
simulator's between-sample proof clears a tick whose two samples are each that far out), gives
h_j(t, p) ≥ 0; the QP at every sample, in (v, ω, δ_V),

    minimise    vᵀ H v + p δ_V²        (H = diag(1, ℓ²): the look-ahead point's speed)
    subject to  ∇h_j G u + ∂h_j/∂t ≥ −α h_j + κ_h ‖Dᵀ ∇h_j‖₁ w̄          (robust CBFs, hard)
                ∇V G u + σ(V) κ_V ‖Dᵀ ∇V‖₁ w̄ ≤ −λ(t, V) V + δ_V           (robust CLF, relaxed)
                u_lo ≤ u ≤ u_hi

with V = ‖p − g‖² / ρ² toward the current goal g: the corners of the shortest route of the
look-ahead point around the static obstacles (the route the STT's minimum-effort tube starts
from; moving obstacles are left to the barriers, ``waypoints = "route"``), each passed within
``waypoint_radius`` of the route's length (ρ that radius, its deadline the constant-speed schedule
along the route), then T's centre c_T (ρ: T's smallest half-width less ℓ, so V ≤ 1 puts the
position in T; ``waypoints = "none"``: c_T only, the textbook controller),
σ(V) = min(1, √V / φ) the boundary layer, and the deadline-aware rate of the first-order CBF-QP,
λ = 2 (1 − √(V_aim/V))₊ / max(t_d − t, τ), t_d = ``arrival`` · t_c. The time constants are
fractions of t_c, bounded by the sampling as there: α = min(``alpha_tc``/t_c, ``alpha_period``/δ)
(½/δ: h_{k+1} ≥ (1 − αδ) h_k with room for the second-order terms of a held tick),
τ = max(``tau_tc`` t_c, 2δ), λ ≥ 1/t_c. ‖Dᵀ ∇h‖₁ w̄ is the worst ∇h · D w over ‖w‖∞ ≤ w̄
(Hölder).
OSQP through its Python interface; an infeasible QP is solved again without the CLF row, and if
that fails too (the box cannot keep every barrier's decay, e.g. a disk that moves in faster than
the robot can leave) with one slack s ≥ 0 on the barrier rows, weighted ``barrier_slack_weight``:
the input that violates the decay least, as the soft-constrained CBF-QPs do, instead of stopping
(all counted; a tick with s > 0 does not keep the barrier's guarantee).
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
from stt_sym.errors import PlanError, SpecError
from stt_sym.memo import memo
from stt_sym.synthesis.routes import plan_for_kind
from stt_sym.task.spec import Spec
from stt_sym.task.systems import rk4_states
from stt_sym.task.task import as_task
from stt_sym.tubes.optimal import shortest_route

__all__ = ["UnicycleCBFQP", "UnicycleCBFSettings", "UnicycleMPC", "UnicycleMPCSettings"]


def _check_settings(obj, positive=(), nonneg=(), fraction=()) -> None:
    name = type(obj).__name__
    for key in positive:
        v = getattr(obj, key)
        if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise SpecError(f"{name}.{key}={v!r}: expected a finite number > 0")
    for key in nonneg:
        v = getattr(obj, key)
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            raise SpecError(f"{name}.{key}={v!r}: expected a finite number >= 0")
    for key in fraction:
        v = getattr(obj, key)
        if not (isinstance(v, (int, float)) and 0 < v <= 1):
            raise SpecError(f"{name}.{key}={v!r}: expected a fraction in (0, 1]")


def _robot_of(spec: Spec):
    task = as_task(spec)
    if task.robot is None or task.robot.name != "unicycle":
        raise SpecError(f"system.model={spec.system.model!r}: the unicycle baselines need a unicycle task")
    return task.robot


def _g(x):
    c, s = ca.cos(x[2]), ca.sin(x[2])
    return ca.vertcat(ca.horzcat(c, 0), ca.horzcat(s, 0), ca.horzcat(0, 1))


# --- nonlinear MPC --------------------------------------------------------------------------------


@dataclass(frozen=True)
class UnicycleMPCSettings:
    """The unicycle MPC's parameters (module docstring). ``dt`` is the prediction step beyond the
    first interval (which is the control period); ``control_period`` is set by the study."""

    intervals: int = 25
    dt: float = 0.1
    control_period: float | None = None
    rk4_substeps: int = 4
    q: float = 1.0
    r_v: float = 0.1
    r_omega: float = 0.01
    q_terminal: float = 10.0
    target_margin: float = 0.2
    obstacle_margin: float = 0.02
    hold_margin: bool = True
    tighten: bool = True
    interior_checks: bool = True
    slack_l1: float = 1e3
    slack_l2: float = 1e2
    observer: bool = False
    observer_periods: float = 3.0
    solver: str = "fatrop"
    jit: bool = field(default_factory=lambda: os.environ.get("STT_SYM_MPC_JIT", "1") != "0")
    warm_start: bool = True
    retry: bool = True
    u_max: float | None = None  # the study's componentwise bound (unused: the robot's box is the task's)

    def __post_init__(self) -> None:
        check_integer(self, "intervals", 2)
        check_integer(self, "rk4_substeps", 1)
        _check_settings(
            self,
            positive=("dt", "control_period", "r_v", "r_omega", "observer_periods"),
            nonneg=("q", "q_terminal", "obstacle_margin", "slack_l1", "slack_l2"),
        )
        check_target_margin(self)
        check_solver(self)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def interval_states(substeps: int, checks: int) -> ca.Function:
    """F(x, u, h, d) = (the state after one interval of h, its interior states as columns): RK4
    of the unicycle with ``substeps`` sub-steps. :func:`rk4_states` gives the states after each
    sub-step, so the interior ones, at i h/S for i = 1 … ``checks`` (≤ S − 1), are its first
    ``checks`` entries, in the order of the obstacle rows' prediction times."""
    xs, us, hh = ca.SX.sym("xs", 3), ca.SX.sym("us", 2), ca.SX.sym("hh")
    ds = ca.SX.sym("ds", 3)
    states = rk4_states(lambda _t, xx: ca.mtimes(_g(xx), us) + ds, 0.0, xs, hh, substeps)
    return ca.Function("F", [xs, us, hh, ds], [states[-1], ca.horzcat(*states[: max(checks, 1)])])


#: Symbolic NLPs by structure (one per arena and grid in a process).
_UNI_NLPS = memo("unicycle-mpc-nlps", 8, "symbolic unicycle MPC NLPs by structure")


class UnicycleMPC(ShootingMPC):
    """Nonlinear MPC ``u = mpc(t, x)`` of a unicycle task (module docstring)."""

    name = "MPC (unicycle)"
    nlp_name = "unicycle_mpc"
    n_u = 2
    n_dhat = 3

    def __init__(self, spec: Spec, settings: UnicycleMPCSettings | None = None, w_max: float | None = None):
        st = settings or UnicycleMPCSettings()
        r = _robot_of(spec)
        self._setup(spec, st, r, w_max, float(st.control_period or spec.simulation.dt))
        self.u_lo, self.u_hi = np.array(r.u_lo, dtype=float), np.array(r.u_hi, dtype=float)
        self.centre = spec.target.center
        self._target_set()
        v_bar = float(max(abs(self.u_lo[0]), abs(self.u_hi[0])))
        speed = v_bar + math.sqrt(2.0) * self.w_max
        self.hold = 0.5 * speed * self.period if (st.hold_margin and math.isfinite(speed)) else 0.0
        self.grow = r.body_radius + st.obstacle_margin + self.hold
        self.covers = obstacle_covers(spec, margin=self.grow, p=8)
        self._observer()
        self.solver_name = st.solver
        S = st.rk4_substeps
        self._checks = S - 1 if (st.interior_checks and S > 1) else 0
        self._build()
        self.reset()

    # --- the NLP --------------------------------------------------------------------------------

    def radius(self, tau) -> np.ndarray:
        """The tightening r(τ) = √2 w̄ min(τ, δ) (module docstring)."""
        tau = np.asarray(tau, dtype=float)
        if not self.settings.tighten or self.w_max == 0:
            return np.zeros_like(tau)
        return math.sqrt(2.0) * self.w_max * np.minimum(tau, self.period)

    def _interior_times(self, k: int) -> list:
        """The interior RK4 states of interval k."""
        S = self.settings.rk4_substeps
        return [self.tau[k] + i * self.h[k] / S for i in range(1, self._checks + 1)]

    def _build(self) -> None:
        st, N = self.settings, self.N
        n_obs, rows = len(self.covers), self._row_times().size
        key = (
            N,
            st.rk4_substeps,
            self._checks,
            tuple((c.dims, tuple(c.axes), float(c.p)) for c in self.covers),
            tuple(self.u_lo),
            tuple(self.u_hi),
        )
        built = _UNI_NLPS.get_or_make(key, lambda: self._symbolic(n_obs))
        self.n_rows = rows
        self._compile(built)
        # the model's one-tick step (the observer) and the static parameters
        x, u, h, d = ca.SX.sym("x", 3), ca.SX.sym("u", 2), ca.SX.sym("h"), ca.SX.sym("d", 3)
        xf = rk4_states(lambda _t, xx: ca.mtimes(_g(xx), u) + d, 0.0, x, h, st.rk4_substeps)[-1]
        self._step = ca.Function("uni_step", [x, u, h, d], [xf])

    def _symbolic(self, n_obs: int) -> dict:
        _st, N, S = self.settings, self.N, self.settings.rk4_substeps
        checks = self._checks
        x_init, dhat = ca.SX.sym("x_init", 3), ca.SX.sym("dhat", 3)
        active = ca.SX.sym("active", N + 1)
        hs = ca.SX.sym("h", N)
        wts = ca.SX.sym("w", 7)  # q, r_v, r_omega, q_f, l1, l2, (unused)
        goal = ca.SX.sym("goal", 2)
        tlo, thi = ca.SX.sym("tlo", 2), ca.SX.sym("thi", 2)
        n_rows = [self._n_rows(k) for k in range(N + 1)]
        cen, grow, flat_c, flat_g = cover_symbols(self.covers, n_rows)
        P = ca.vertcat(x_init, dhat, active, hs, wts, goal, tlo, thi, *flat_c, *flat_g)
        q, rv, rw, qf, l1, l2 = (wts[i] for i in range(6))
        F = interval_states(S, checks)
        n_s = [2 + n_obs * n_rows[k] for k in range(N + 1)]
        X, U, Sl = decision_symbols(N, 3, 2, n_s)
        rows = Rows()
        add = rows.add

        def path(k, inner):
            xk, sk = X[k], Sl[k]
            rows.terminal(active[k], tlo, thi, xk, sk, 2)
            pts = ([xk] if k >= 1 else []) + ([inner[:, i] for i in range(checks)] if k < N else [])
            rows.obstacles(self.covers, pts, cen[k], grow[k], sk, 2)

        J = 0
        w_parts, layout = [], Layout()
        for k in range(N):
            w_parts += [X[k], U[k], Sl[k]]
            layout.stage(3, 2, n_s[k])
            xf, inner = F(X[k], U[k], hs[k], dhat)
            add(X[k + 1] - xf, 0.0, 0.0)  # gap closing first (fatrop's structure detection)
            if k == 0:
                add(X[0] - x_init, 0.0, 0.0)
            path(k, inner)
            add(U[k], self.u_lo, self.u_hi)
            c, s_ = ca.cos(X[k][2]), ca.sin(X[k][2])
            uss = ca.vertcat(-(c * dhat[0] + s_ * dhat[1]), -dhat[2])
            du = U[k] - uss
            e = X[k][:2] - goal
            J += hs[k] * (q * ca.dot(e, e) + rv * du[0] ** 2 + rw * du[1] ** 2)
            J += slack_cost(l1, l2, Sl[k])
        w_parts += [X[N], Sl[N]]
        layout.final(3, n_s[N])
        path(N, None)
        e = X[N][:2] - goal
        J += qf * ca.dot(e, e) + l1 * ca.sum1(Sl[N]) + l2 * ca.dot(Sl[N], Sl[N])
        return rows.built(w_parts, P, J, layout)

    # --- the loop ---------------------------------------------------------------------------------

    def _parameters(self, t: float, x: np.ndarray) -> np.ndarray:
        st = self.settings
        active, cen, grow = self._moving(t)
        wts = [st.q, st.r_v, st.r_omega, st.q_terminal, st.slack_l1, st.slack_l2, 0.0]
        return self._flat([x, self.dhat, active, self.h, wts, self.centre, self.t_lo, self.t_hi, *cen, grow])

    def cold_guess(self, t: float, x: np.ndarray) -> np.ndarray:
        """At rest at the measured state (no guess through an obstacle)."""
        X = np.tile(x, (self.N + 1, 1))
        return self._pack(X, np.zeros((self.N, 2)))

    def _residual(self, dt: float, x0: np.ndarray, u0: np.ndarray, x: np.ndarray) -> np.ndarray:
        """The one-tick residual of the model's own RK4 step on all three states."""
        pred = np.asarray(self._step(x0, u0, dt, np.zeros(3)).full()).ravel()
        return (x - pred) / dt

    # --- its worst push (ShootingMPC.worst_push) ------------------------------------------------

    def _worst_lift(self, x, v_pos):
        return ca.vertcat(v_pos, 0 * x[2])

    def _worst_cost(self, t, x):
        """+∂/∂x of its cost q ‖p − c_T‖²: away from T's centre on x, y (the heading is not in it)."""
        return ca.vertcat(x[:2] - ca.DM(self.centre), 0 * x[2])

    def _worst_drift(self) -> float:
        return self.w_max * self.period

    def _worst_cost_key(self) -> tuple:
        return ("toward T's centre", np.asarray(self.centre, dtype=float).tobytes())

    def notes(self) -> list[str]:
        st = self.settings
        out = [
            f"unicycle MPC: N = {self.N}, first interval {self.h[0]:g} s then {self.h[1]:g} s (horizon "
            f"{self.tau[-1]:g} s), {st.rk4_substeps} RK4 steps per interval, {st.solver}; obstacles grown by "
            f"the body {self.robot.body_radius:g} m + {st.obstacle_margin:g} m + hold "
            f"{self.hold:.3g} m + r(τ) ≤ "
            f"{float(self.radius(1e9)):.3g} m"
        ]
        if st.observer:
            out.append(
                f"offset-free: d̂ on (x, y, θ), final estimate {np.array2string(self.dhat, precision=3)}"
            )
        return out + self._fallback_notes()


# --- look-ahead CBF-QP -------------------------------------------------------------------------


@dataclass(frozen=True)
class UnicycleCBFSettings:
    """The look-ahead CBF-QP's parameters (module docstring); ``lookahead`` None: the robot's ℓ."""

    lookahead: float | None = None
    alpha_tc: float = 800.0
    alpha_period: float = 0.5
    margin: float = 0.02
    hold_margin: bool = True
    barrier_robust: float = 1.0
    clf_robust: float = 1.0
    clf_layer: float = 0.5
    relax_weight: float = 100.0
    barrier_slack_weight: float = 1e6
    v_aim: float = 0.25
    tau_tc: float = 0.0125
    arrival: float = 0.75
    waypoints: str = "route"
    waypoint_radius: float = 0.05
    period: float | None = None
    u_max: float | None = None  # the study's componentwise bound (unused: the robot's box is the task's)

    def __post_init__(self) -> None:
        _check_settings(
            self,
            positive=(
                "lookahead",
                "alpha_tc",
                "alpha_period",
                "clf_layer",
                "relax_weight",
                "barrier_slack_weight",
                "v_aim",
                "tau_tc",
                "period",
            ),
            nonneg=("margin", "barrier_robust", "clf_robust"),
            fraction=("arrival", "waypoint_radius"),
        )
        if self.waypoints not in ("route", "none"):
            raise SpecError(
                f"UnicycleCBFSettings.waypoints={self.waypoints!r}: expected 'route' (the shortest route's "
                "corners) or 'none' (the target only)"
            )

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


class UnicycleCBFQP:
    """The look-ahead CLF-CBF-QP ``u = cbf(t, x)`` of a unicycle task (module docstring)."""

    name = "CBF-QP (unicycle, look-ahead)"

    def __init__(self, spec: Spec, settings: UnicycleCBFSettings | None = None, w_max: float | None = None):
        import osqp

        st = settings or UnicycleCBFSettings()
        self.spec, self.settings = spec, st
        self.robot = r = _robot_of(spec)
        self.w_max = float(spec.disturbance.bound if w_max is None else w_max)
        self.period = T = float(st.period or spec.simulation.dt)
        self.ell = ell = float(st.lookahead or r.offset)
        self.u_lo, self.u_hi = np.array(r.u_lo, dtype=float), np.array(r.u_hi, dtype=float)
        t_c = spec.t_c
        self.alpha = min(st.alpha_tc / t_c, st.alpha_period / T)
        self.tau = max(st.tau_tc * t_c, 2.0 * T)
        self.lam_min = 1.0 / t_c
        self.deadline = st.arrival * t_c
        v_bar = float(max(abs(self.u_lo[0]), abs(self.u_hi[0])))
        w_bar = float(max(abs(self.u_lo[1]), abs(self.u_hi[1])))
        speed = math.hypot(v_bar, ell * w_bar) if math.isfinite(v_bar) and math.isfinite(w_bar) else 0.0
        self.hold = 0.5 * (speed + math.sqrt(2.0) * (1 + ell) * self.w_max) * T if st.hold_margin else 0.0
        self.grow = r.body_radius + ell + st.margin + self.hold
        self.covers = obstacle_covers(spec, margin=self.grow, p=8)
        half = 0.5 * (spec.target.hi_array - spec.target.lo_array)
        self.rho = float(half.min() - ell)
        if self.rho <= 0:
            raise SpecError(f"target: narrower than 2ℓ = {2 * ell:g} m; expected a smaller lookahead")
        self.centre = spec.target.center
        self.goals, self.radii, self.deadlines = self._route()
        self._build_terms()
        # OSQP: z = (v, ω, δ); rows: CLF, barriers, box (v, ω)
        J = len(self.covers)
        self.J = J
        self.P = sp.csc_matrix(np.diag([2.0, 2.0 * ell**2, 2.0 * st.relax_weight]))
        dense = np.zeros((1 + J + 2, 3))
        dense[0, :] = 1.0
        dense[1 : 1 + J, :2] = 1.0
        dense[1 + J, 0] = dense[1 + J + 1, 1] = 1.0
        self._mask = dense != 0
        A = sp.csc_matrix(dense)
        A.sort_indices()
        self._cols = np.repeat(np.arange(3), np.diff(A.indptr))
        self._rows = A.indices.copy()
        self._dense = dense
        self.l = np.full(1 + J + 2, -np.inf)
        self.u = np.full(1 + J + 2, np.inf)
        self.l[1 + J :], self.u[1 + J :] = self.u_lo, self.u_hi
        self.solver = osqp.OSQP()
        self.inf = float(self.solver.constant("OSQP_INFTY"))
        self.l = np.clip(self.l, -self.inf, self.inf)
        self.u = np.clip(self.u, -self.inf, self.inf)
        self.solver.setup(
            self.P, np.zeros(3), A, self.l, self.u, verbose=False, polishing=False, warm_starting=True,
            eps_abs=1e-9, eps_rel=1e-9, max_iter=20000,
        )  # fmt: skip
        self._ok = {int(osqp.SolverStatus.OSQP_SOLVED), int(osqp.SolverStatus.OSQP_SOLVED_INACCURATE)}
        # The fallback: z = (v, ω, s), rows: barriers + s, box (v, ω), s ≥ 0.
        soft = np.zeros((J + 3, 3))
        soft[:J, :] = 1.0
        soft[J, 0] = soft[J + 1, 1] = soft[J + 2, 2] = 1.0
        S = sp.csc_matrix(soft)
        S.sort_indices()
        self._soft = soft
        self._soft_cols = np.repeat(np.arange(3), np.diff(S.indptr))
        self._soft_rows = S.indices.copy()
        self.soft_l = np.full(J + 3, -self.inf)
        self.soft_u = np.full(J + 3, self.inf)
        self.soft_l[J : J + 2] = np.clip(self.u_lo, -self.inf, self.inf)
        self.soft_u[J : J + 2] = np.clip(self.u_hi, -self.inf, self.inf)
        self.soft_l[J + 2] = 0.0
        self.soft_solver = osqp.OSQP()
        self.soft_solver.setup(
            sp.csc_matrix(np.diag([2.0, 2.0 * ell**2, 2.0 * st.barrier_slack_weight])), np.zeros(3), S,
            self.soft_l, self.soft_u, verbose=False, polishing=False, warm_starting=True,
            eps_abs=1e-9, eps_rel=1e-9, max_iter=20000,
        )  # fmt: skip
        self.reset()

    def _route(self):
        """The goals of the CLF: the corners of the shortest route of the look-ahead point around
        the static obstacles (the STT's own route, :func:`stt_sym.tubes.optimal.shortest_route`;
        moving ones are left to the barriers), then T's centre; each with its switching radius and
        its deadline (the constant-speed schedule along the route over ``arrival`` · t_c)."""
        centre = np.asarray(self.centre, dtype=float)
        goals, radii, deadlines = [centre], [self.rho], [self.deadline]
        if self.settings.waypoints == "none" or not self.spec.unsafe:
            return goals, radii, deadlines
        task = as_task(self.spec)
        try:
            route, _ = shortest_route(plan_for_kind(task.spec.with_options(kind="optimal"), "optimal"))
        except PlanError:  # no plan for the look-ahead point: the textbook CLF toward T
            route = None
        if route is None or len(route) < 3:
            return goals, radii, deadlines
        pts = np.asarray(route, dtype=float)[:, :2]
        arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]
        radius = self.settings.waypoint_radius * float(arc[-1])
        corners = [(pts[i], self.deadline * arc[i] / arc[-1]) for i in range(1, len(pts) - 1)]
        return (
            [c for c, _ in corners] + goals,
            [radius] * len(corners) + radii,
            [d for _, d in corners] + deadlines,
        )

    def _build_terms(self) -> None:
        ell, st = self.ell, self.settings
        t, x, ps = ca.SX.sym("t"), ca.SX.sym("x", 3), ca.SX.sym("p", 2)
        c, s = ca.cos(x[2]), ca.sin(x[2])
        p = ca.vertcat(x[0] + ell * c, x[1] + ell * s)

        goal, scale = ca.SX.sym("goal", 2), ca.SX.sym("scale")

        def at_p(expr_of_ps):  # d/dp of an expression of the point, evaluated at p(x)
            f = ca.Function(
                "at_p",
                [t, ps, goal, scale],
                [expr_of_ps, ca.jacobian(expr_of_ps, ps), ca.jacobian(expr_of_ps, t)],
            )
            return f(t, p, goal, scale)

        G = ca.vertcat(ca.horzcat(c, -ell * s), ca.horzcat(s, ell * c))
        D = ca.vertcat(ca.horzcat(1, 0, -ell * s), ca.horzcat(0, 1, ell * c))
        w = self.w_max
        hs, a_h, b_h, m_h = [], [], [], []
        for cover in self.covers:
            h, dh, dt_h = at_p(cover.expr(ps, t))
            hs.append(h)
            a_h.append(ca.mtimes(dh, G))
            b_h.append(dt_h)
            m_h.append(st.barrier_robust * w * ca.sum2(ca.fabs(ca.mtimes(dh, D))))
        e = ps - goal
        V, dV, _ = at_p(ca.dot(e, e) / scale**2)
        sigma = ca.fmin(1.0, ca.sqrt(V + 1e-300) / st.clf_layer)
        m_V = st.clf_robust * sigma * w * ca.sum2(ca.fabs(ca.mtimes(dV, D)))
        J = len(self.covers)

        def cat(xs, shape):
            return ca.vertcat(*xs) if xs else ca.DM.zeros(*shape)

        self._terms = ca.Function(
            "uni_cbf_terms",
            [t, x, goal, scale],
            [cat(hs, (0, 1)), cat(a_h, (0, 2)), cat(b_h, (0, 1)), cat(m_h, (0, 1)), V, ca.mtimes(dV, G), m_V],
        )
        self._J = J

    def reset(self) -> None:
        self.leg = 0
        self.min_h = math.inf
        self.qp_failures = 0
        self.relaxed = 0
        self.stops = 0
        self.qp_time = math.nan
        self.decisions_n = 0

    @property
    def deadlocked(self) -> bool:
        return False

    def rate(self, t: float, V: float, deadline: float | None = None) -> float:
        t_go = max((self.deadline if deadline is None else deadline) - t, self.tau)
        if V <= 0:
            return self.lam_min
        return max(2.0 * max(0.0, 1.0 - math.sqrt(self.settings.v_aim / V)) / t_go, self.lam_min)

    def _solve(self, a_V, b_V, a_h, b_h, with_clf: bool):
        J = self.J
        d = self._dense
        d[0, :2], d[0, 2] = a_V, -1.0
        if J:
            d[1 : 1 + J, :2] = a_h
        self.u[0] = b_V if with_clf else self.inf
        self.l[1 : 1 + J] = b_h
        ax = d[self._rows, self._cols]
        self.solver.update(Ax=ax, l=self.l, u=self.u)
        res = self.solver.solve(raise_error=False)
        info = res.info
        self.qp_time += float(info.update_time) + float(info.solve_time)
        ok = int(info.status_val) in self._ok and np.all(np.isfinite(res.x))
        return (np.asarray(res.x[:2], dtype=float) if ok else None), info.status

    def __call__(self, t: float, x) -> np.ndarray:
        t, x = float(t), np.asarray(x, dtype=float).ravel()
        self.qp_time = 0.0
        if not np.all(np.isfinite(x)):
            return np.zeros(2)
        last = len(self.goals) - 1
        p = x[:2] + self.ell * np.array([math.cos(x[2]), math.sin(x[2])])
        while self.leg < last and np.linalg.norm(p - self.goals[self.leg]) <= self.radii[self.leg]:
            self.leg += 1  # the next corner once within its radius
        k = self.leg
        terms = self._terms(t, x, self.goals[k], self.radii[k])
        h, a_h, b_h, m_h, V, a_V, m_V = (np.asarray(v.full(), dtype=float) for v in terms)
        h = h.ravel()
        if h.size:
            self.min_h = min(self.min_h, float(h.min()))
        V = float(V.ravel()[0])
        lam = self.rate(t, V, self.deadlines[k])
        b_V = -lam * V - float(m_V.ravel()[0])
        lo_h = -self.alpha * h - b_h.ravel() + m_h.ravel()
        u, _ = self._solve(a_V.ravel(), b_V, a_h.reshape(-1, 2), lo_h, True)
        if u is None:
            self.qp_failures += 1
            u, _ = self._solve(a_V.ravel(), b_V, a_h.reshape(-1, 2), lo_h, False)
        if u is None:
            self.relaxed += 1
            u = self._solve_soft(a_h.reshape(-1, 2), lo_h)
        if u is None:
            self.stops += 1
            u = np.zeros(2)
        return np.clip(u, self.u_lo, self.u_hi)

    # --- the worst-case disturbance for this method (stt_sym.task.disturbances.Worst) --------

    def worst_push(self, t, x):
        """The look-ahead CBF-QP's hardest push on (x, y, θ), as a CasADi expression of symbolic
        t and x (its plant analogue: :meth:`comparisons.cbf_qp.CBFQPController.worst_push`): down
        the gradient of its nearest barrier where that barrier's row can bind, up its CLF elsewhere.

        j* is the barrier of the look-ahead point p(x) with the smallest h_j(t, p) (the QP's own
        covers, grown by r_b + ℓ, the margin and the hold margin; a moving obstacle's at t). Its
        row ∇h G u + ∂h/∂t ≥ −α h + κ_h ‖Dᵀ∇h‖₁ w̄ can bind for some input of the box (‖G u‖₂ ≤
        v̄_p = ‖(v̄, ℓ ω̄)‖) only where β = α h + ∂h/∂t − v̄_p ‖∇h‖₂ − κ_h w̄ ‖Dᵀ∇h‖₁ < 0; there
        v = −Dᵀ∇h = −∂h/∂x (D = ∂p/∂x, w enters every state), and w = w̄ sign(v) lowers h fastest
        (ḣ falls by w̄ ‖Dᵀ∇h‖₁, the whole margin the robust row budgets; the heading row turns the
        point toward the obstacle). Elsewhere v = +∂V/∂x = Dᵀ 2 (p − g(t))/ρ², the w that raises
        its CLF fastest, g(t) the goal of the leg it is on at t at the latest (legs by deadline)."""
        fn = getattr(self, "_worst_fn", None)
        if fn is None:
            ts, xs = ca.SX.sym("t"), ca.SX.sym("x", 3)
            fn = self._worst_fn = ca.Function("uni_cbf_worst_push", [ts, xs], [self._worst_push(ts, xs)])
        return fn(t, x)

    def _worst_speed(self) -> float:
        v_bar = float(max(abs(self.u_lo[0]), abs(self.u_hi[0])))
        w_bar = float(max(abs(self.u_lo[1]), abs(self.u_hi[1])))
        speed = math.hypot(v_bar, self.ell * w_bar)
        return speed if math.isfinite(speed) else 1e12

    def _worst_push(self, t, x):
        ell, st = self.ell, self.settings
        ps = ca.SX.sym("p", 2)
        p = ca.vertcat(x[0] + ell * ca.cos(x[2]), x[1] + ell * ca.sin(x[2]))
        goal = ca.DM(np.asarray(self.goals[0], dtype=float))
        for a, b, deadline in zip(self.goals[:-1], self.goals[1:], self.deadlines[:-1]):
            step = ca.DM(np.asarray(b, dtype=float) - np.asarray(a, dtype=float))
            goal = goal + ca.if_else(t >= float(deadline), 1.0, 0.0) * step
        away = ca.gradient(ca.sumsqr(p - goal), x)  # ∝ ∂V/∂x (ρ > 0 scales it)
        if not self.covers:
            return away
        speed = self._worst_speed()
        rows = []
        for cover in self.covers:
            hp = cover.expr(ps, t)
            grad_p = ca.substitute(ca.gradient(hp, ps), ps, p)
            h = ca.substitute(hp, ps, p)
            dh = ca.gradient(h, x)  # Dᵀ ∇h
            beta = (
                self.alpha * h
                + ca.jacobian(h, t)
                - speed * ca.norm_2(grad_p)
                - st.barrier_robust * self.w_max * ca.sum1(ca.fabs(dh))
            )
            rows.append((h, dh, beta))
        _best_h, best_dh, best_beta = nearest_row(rows)
        return ca.if_else(best_beta < 0, -best_dh, away)

    def worst_key(self) -> tuple:
        covers = tuple(
            (c.name, c.dims, c.center.tobytes(), c.axes.tobytes(), float(c.p), c.obstacle)
            for c in self.covers
        )
        legs = tuple(
            (np.asarray(g, dtype=float).tobytes(), float(d)) for g, d in zip(self.goals, self.deadlines)
        )
        constants = (self.ell, self.alpha, self._worst_speed(), self.settings.barrier_robust, self.w_max)
        return ("unicycle cbf-qp barrier level set, else its CLF", self.robot.key, covers, legs, constants)

    def _solve_soft(self, a_h, lo_h):
        """The barrier rows with one slack s ≥ 0 (module docstring), or None if even that fails."""
        J = self.J
        self._soft[:J, :2] = a_h
        self.soft_l[:J] = np.clip(lo_h, -self.inf, self.inf)
        ax = self._soft[self._soft_rows, self._soft_cols]
        self.soft_solver.update(Ax=ax, l=self.soft_l, u=self.soft_u)
        res = self.soft_solver.solve(raise_error=False)
        self.qp_time += float(res.info.update_time) + float(res.info.solve_time)
        ok = int(res.info.status_val) in self._ok and np.all(np.isfinite(res.x))
        return np.asarray(res.x[:2], dtype=float) if ok else None

    def notes(self) -> list[str]:
        out = [
            f"unicycle CBF-QP: look-ahead ℓ = {self.ell:.3g} m, covers grown by r_b + ℓ + margin + hold = "
            f"{self.grow:.3g} m (hold margin {self.hold:.3g} m), α = {self.alpha:.3g} 1/s, τ = "
            f"{self.tau:.3g} s, "
            f"deadline {self.deadline:.3g} s; min h at the samples {self.min_h:.3g}",
            f"CLF goals: {len(self.goals) - 1} route corner(s), then T's centre",
        ]
        if self.qp_failures:
            out.append(
                f"CBF-QP: {self.qp_failures} QPs infeasible with the CLF row, {self.relaxed} with the "
                f"barriers kept exactly (solved with their slack), {self.stops} stops (u = 0)"
            )
        return out
