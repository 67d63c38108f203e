"""The planar arm's baselines: nonlinear MPC and an HOCBF-QP of its own model, as their communities run them.

A planar-arm task (:mod:`stt_sym.task.planar_arm`) states M(q) q″ + C(q, q′) q′ + G(q) = τ + w,
state (q1, q2, q1′, q2′), |w_i| ≤ w̄ on the torques, the joint-rate box |q′_i| ≤ v_max, the torque
box |τ_i| ≤ u_max, and S, T and the forbidden boxes over the joint angles. The plant's masses may be
the model's times a factor in the declared range; both baselines use the *nominal* model (the
model's masses), as a controller designed from the data sheet would. They get the same information
as the double integrator's (:mod:`comparisons.second_order`): the model, both boxes, w̄, the
obstacles, the control period and a route, and run through the same held loop
(:func:`stt_sym.sim.robot.simulate_robot`), judged by the same rule.

**What the model says about w.** A torque w reaches the joints as M⁻¹ w: per joint at most
a_w,i = w̄ max_q ‖(M⁻¹)_i‖₁ over the task's joint region (the hull of S, T and the obstacles, 0.2 rad
wider; a grid of q2, as M depends on q2 only). On the built-in arm (1 kg at the end of 1 m links)
that is (2.7, 6.4) rad/s² for w̄ = 1 N m: the distal link is light, so the margins below are large
in joint space.

**The route** (both): :func:`comparisons.second_order.route_for`, the shortest path among the
covers (grown by ``route_clearance``) to T's centre, time-scaled rest to rest with acceleration
``accel_fraction`` · ``route_accel`` [rad/s²] and cruise at most ``speed_fraction`` · ``rate_cap``.

**Rates.** Each baseline plans inside its own joint-rate limit v_lim,i = min(v_max,i − c h a_w,i,
``rate_cap``) (c = 1.5 for MPC: one tick of w − d̂ and the between-sample drift h a_w/2; ½ for the
CBF: the between-sample drift), and its hold margin is sized by it: ‖v_lim‖₂ h/2 (the
between-sample proof of the loop clears a tick whose two samples are each that far out). The cap
(0.6 rad/s by default, 0.4 v_max) is the planner's choice that keeps the hold margin small: at
v_max the margin would be 0.11 rad, most of the room between the forbidden box and T.

**MPC** (:class:`ArmMPC`). Multiple shooting on N = ``intervals`` (20) intervals, the first the
control period, the others ``dt`` (0.2 s): a 3.9 s horizon, about t_c. On each interval τ is held
and the nominal model is integrated by ``rk4_substeps`` (4) RK4 steps, the plant's own scheme.
Hard: the torque box and the joint-rate box at every node. Soft (own slack per row, L1 + L2): every
obstacle at every node and every interior RK4 state, its cover (p = ``cover_p`` = 20, as the
double integrator's) grown by ``obstacle_margin``, the hold margin and the one-hold drift
r(τ) = ‖a_w‖₂ min(τ, δ)²/2 (the drift of the hold the next solve does not see; the velocity error it
leaves is the next solve's); and from t_c on every node in T shrunk by ``target_margin`` of its
half-widths (the terminal set). Cost Σ h_k (q ‖q_k − p_ref‖² + q_v ‖q′_k − v_ref‖² +
r ‖τ_k − τ_ss(q_k)‖²) + q_f (‖q_N − p_ref‖² + ‖q′_N − v_ref‖²), τ_ss = G(q) − d̂ the torque that
holds the arm still (gravity compensation). *Offset-free* (``observer``, on for ``mpc``, off for
``mpc-nominal``): the torque-bias estimate d̂ ∈ R² enters the prediction (M q″ = τ + d̂ − C q′ − G),
estimated from the one-tick residual of the model's RK4 step with the applied torque, mapped to a
torque by M(q_k), filtered with a time constant of ``observer_periods`` periods: a plant of other
masses shows up as a gravity and inertia bias, which d̂ absorbs at rest. fatrop through CasADi (IPOPT
on a failure), warm start, retries as the other robots' MPCs (:mod:`comparisons.shooting`).

**HOCBF-QP** (:class:`ArmCBFQP`). For each obstacle the barrier h_j(q) (its cover scaled by its
smallest semi-axis, a length in rad), relative degree 2 in τ: ḧ = q′ᵀ ∇²h q′ + ∇h M⁻¹ (τ − C q′ − G).
The HOCBF of Xiao & Belta with ψ₁ = ḣ + α₁ h and ψ̇₁ + α₂ ψ₁ ≥ κ_h ‖∇h M⁻¹‖₁ w̄ (robust to the torque
disturbance, Hölder). The joint-rate box as first-order barriers v_lim ∓ q′_i ≥ 0 (relative degree 1
in τ): ∓(M⁻¹ τ − M⁻¹(C q′ + G))_i ≥ −α_v (v_lim ± q′_i) + ‖(M⁻¹)_i‖₁ w̄. The tracking term is the
relaxed CLF of the sliding variable σ = (q′ − v_ref) + κ (q − p_ref), V = ‖σ‖², with the robust term
2 ‖M⁻ᵀ σ‖₁ w̄ in a boundary layer. The QP in (τ, δ_V):

    minimise    ‖τ − τ₀‖² + p δ_V²        (τ₀ = G(q) + C(q, q′) q′: the torque of no acceleration)
    subject to  HOCBF rows, rate rows, CLF row (relaxed), |τ_i| ≤ u_max

α₁ = min(``alpha_tc``/t_c, ``alpha_brake`` (u_max − Ḡ − 2√2 w̄)/(λ̄ v_max)) (the braking limit of an
HOCBF with a torque box: Ḡ the largest ‖G‖ and λ̄ the largest eigenvalue of M over the joint region),
α₂ = ``alpha2_period``/δ, α_v = ``alpha_v_period``/δ, κ = 1/max(``tau_p_tc`` t_c, 2δ),
λ = 2/max(``tau_v_tc`` t_c, 2δ). At rest beside an obstacle the robust row needs
α₁ α₂ h ≥ κ_h ‖∇h M⁻¹‖₁ w̄: the robot is held that far off every face (measured in docs/design.md
§13). OSQP; an infeasible QP is solved again without the CLF row, then with one slack on the barrier
rows (weighted ``barrier_slack_weight``, as the soft-constrained CBF-QPs do; counted).
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
import scipy.sparse as sp

from comparisons.obstacles import obstacle_covers
from comparisons.second_order import route_for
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
from stt_sym.task.planar_arm import arm_bounds
from stt_sym.task.spec import Spec
from stt_sym.task.systems import rk4_states
from stt_sym.task.task import as_task

__all__ = ["ArmCBFQP", "ArmCBFSettings", "ArmMPC", "ArmMPCSettings", "arm_region", "disturbance_accel"]


def _robot_of(spec: Spec):
    task = as_task(spec)
    if task.robot is None or task.robot.name != "planar_arm":
        raise SpecError(
            f"system.model={spec.system.model!r}: the planar-arm baselines need a planar_arm task"
        )
    return task.robot.with_plant(1.0) if task.robot.plant_scale != 1.0 else task.robot


def arm_region(spec: Spec, pad: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
    """The task's joint region: the hull of S, T and the obstacles (their bounded extent), ``pad`` wider."""
    los = [spec.initial.lo_array, spec.target.lo_array]
    his = [spec.initial.hi_array, spec.target.hi_array]
    for u in spec.unsafe:
        lo, hi = u.box_at(0.0)
        los.append(np.where(np.isfinite(lo), lo, spec.initial.lo_array))
        his.append(np.where(np.isfinite(hi), hi, spec.initial.hi_array))
    return np.min(los, axis=0) - pad, np.max(his, axis=0) + pad


def disturbance_accel(robot, lo, hi, w_bar: float, samples: int = 201) -> np.ndarray:
    """a_w,i = w̄ max ‖(M⁻¹)_i‖₁ over q2 in [lo[1], hi[1]] (nominal masses; a grid: a design margin)."""
    (l1, l2), (m1, m2) = robot.lengths, robot.masses
    out = np.zeros(2)
    for q2 in np.linspace(lo[1], hi[1], samples):
        c = math.cos(q2)
        a = (m1 + m2) * l1**2 + m2 * l2**2 + 2 * m2 * l1 * l2 * c
        b = m2 * l2**2 + m2 * l1 * l2 * c
        Minv = np.linalg.inv(np.array([[a, b], [b, m2 * l2**2]]))
        out = np.maximum(out, np.abs(Minv).sum(axis=1))
    return w_bar * out


def _nominal_terms(robot):
    """CasADi (M, C q′, G) of the nominal model at x = (q, q′)."""
    x = ca.SX.sym("x", 4)
    M, cq, G = robot.dynamics(x[:2], x[2:], 1.0)
    return x, M, cq, G


def _rate_limits(robot, a_w: np.ndarray, h: float, factor: float, cap: float) -> np.ndarray:
    v_max = np.asarray(robot.v_max, dtype=float)
    v = np.minimum(v_max - factor * h * a_w, cap)
    if np.any(v <= 0):
        raise SpecError(
            f"planar_arm: the joint-rate box {v_max.tolist()} leaves no room after the disturbance's "
            f"{factor:g} h a_w = {(factor * h * a_w).round(3).tolist()} rad/s"
        )
    return v


class _RouteRobot:
    """What :func:`route_for` reads of a robot (its positions' count, rate box, w̄, torque box)."""

    def __init__(self, robot, v_cap: np.ndarray):
        self.m, self.v_max, self.w_bar, self.u_max = 2, tuple(v_cap.tolist()), 0.0, robot.u_max


# --- MPC ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ArmMPCSettings:
    """The planar arm's MPC (module docstring); ``control_period`` is set by the study."""

    intervals: int = 20
    dt: float = 0.2
    control_period: float | None = None
    rk4_substeps: int = 4
    q: float = 10.0
    q_v: float = 1.0
    r: float = 0.02
    q_terminal: float = 50.0
    target_margin: float = 0.2
    obstacle_margin: float = 0.01
    cover_p: float = 20.0
    rate_cap: float = 0.6
    hold_margin: bool = True
    tighten: bool = True
    interior_checks: bool = True
    slack_l1: float = 1e3
    slack_l2: float = 1e2
    observer: bool = False
    observer_periods: float = 3.0
    route_clearance: float = 0.03
    route_accel: float = 1.0
    accel_fraction: float = 0.8
    speed_fraction: float = 0.9
    arrival: float = 0.8
    solver: str = "fatrop"
    jit: bool = field(default_factory=lambda: os.environ.get("STT_SYM_MPC_JIT", "1") != "0")
    warm_start: bool = True
    retry: bool = True
    #: IPOPT after fatrop's warm and cold attempts fail: off, as on the arm's NLP (RK4 of M⁻¹ at
    #: 80 stages) an IPOPT solve not JIT-compiled takes minutes, and it does not recover what
    #: fatrop could not (measured on the 0.5× plant); the previous plan's next input is applied.
    ipopt_retry: bool = False
    u_max: float | None = None  # the study's componentwise bound (unused: the robot's box is the task's)

    def __post_init__(self) -> None:
        check_integer(self, "intervals", 2)
        check_integer(self, "rk4_substeps", 1)
        _check_settings(
            self,
            positive=("dt", "control_period", "r", "observer_periods", "cover_p", "rate_cap", "route_accel"),
            nonneg=("q", "q_v", "q_terminal", "obstacle_margin", "slack_l1", "slack_l2", "route_clearance"),
            fraction=("accel_fraction", "speed_fraction", "arrival"),
        )
        check_target_margin(self)
        if self.cover_p < 2:
            raise SpecError(f"ArmMPCSettings.cover_p={self.cover_p!r}: expected >= 2")
        check_solver(self)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


#: Symbolic NLPs by structure (one per task geometry and grid in a process).
_ARM_NLPS = memo("arm-mpc-nlps", 8, "symbolic planar-arm MPC NLPs by structure")


class ArmMPC(ShootingMPC):
    """Nonlinear MPC ``τ = mpc(t, x)`` of a planar-arm task (module docstring)."""

    name = "MPC (planar arm)"
    nlp_name = "arm_mpc"
    n_u = 2
    n_dhat = 2

    def __init__(self, spec: Spec, settings: ArmMPCSettings | None = None, w_max: float | None = None):
        st = settings or ArmMPCSettings()
        r = _robot_of(spec)
        self._setup(
            spec, st, r, w_max, float(st.control_period or spec.controller.period or spec.simulation.dt)
        )
        self.u_max = np.asarray(r.u_max, dtype=float)
        self.u_lo, self.u_hi = -self.u_max, self.u_max
        lo, hi = arm_region(spec)
        self.a_w = disturbance_accel(r, lo, hi, self.w_max)
        self.v_lim = _rate_limits(r, self.a_w, self.period, 1.5 if st.tighten else 0.0, st.rate_cap)
        self._target_set()
        self.hold = 0.5 * float(np.linalg.norm(self.v_lim)) * self.period if st.hold_margin else 0.0
        self.grow = r.body_radius + st.obstacle_margin + self.hold
        self.covers = obstacle_covers(spec, margin=self.grow, p=st.cover_p)
        self.route = route_for(
            spec, _RouteRobot(r, self.v_lim), self.covers, clearance=st.route_clearance,
            accel_fraction=st.accel_fraction, speed_fraction=st.speed_fraction, arrival=st.arrival,
            accel=st.route_accel,
        )  # fmt: skip
        self._observer()
        self.solver_name = st.solver
        S = st.rk4_substeps
        self._checks = S - 1 if (st.interior_checks and S > 1) else 0
        self._build()
        self.reset()

    def radius(self, tau) -> np.ndarray:
        """The one-hold drift r(τ) = ‖a_w‖₂ min(τ, δ)²/2 (module docstring)."""
        tau = np.asarray(tau, dtype=float)
        if not self.settings.tighten or self.w_max == 0:
            return np.zeros_like(tau)
        return float(np.linalg.norm(self.a_w)) * np.minimum(tau, self.period) ** 2 / 2

    def _interior_times(self, k: int) -> list:
        S = self.settings.rk4_substeps
        return [self.tau[k] + i * self.h[k] / S for i in range(1, self._checks + 1)]

    def _xdot(self, x, tau):
        M, cq, G = self.robot.dynamics(x[:2], x[2:], 1.0)
        return ca.vertcat(x[2:], ca.solve(M, tau - cq - G))

    def _build(self) -> None:
        st, N = self.settings, self.N
        key = (
            N,
            st.rk4_substeps,
            self._checks,
            tuple((c.dims, tuple(c.axes), float(c.p)) for c in self.covers),
            tuple(self.u_max),
            self.robot.lengths,
            self.robot.masses,
            self.robot.gravity,
        )
        self._compile(_ARM_NLPS.get_or_make(key, lambda: self._symbolic(len(self.covers))))
        x, u, h = ca.SX.sym("x", 4), ca.SX.sym("u", 2), ca.SX.sym("h")
        xf = rk4_states(lambda _t, xx: self._xdot(xx, u), 0.0, x, h, st.rk4_substeps)[-1]
        self._step = ca.Function("arm_step", [x, u, h], [xf])
        xs, M, _cq, G = _nominal_terms(self.robot)
        self._MG = ca.Function("arm_MG", [xs], [M, G])

    def _symbolic(self, n_obs: int) -> dict:
        N, S, checks = self.N, self.settings.rk4_substeps, self._checks
        x_init, dhat = ca.SX.sym("x_init", 4), ca.SX.sym("dhat", 2)
        active = ca.SX.sym("active", N + 1)
        hs = ca.SX.sym("h", N)
        wts = ca.SX.sym("w", 7)  # q, q_v, r, q_f, l1, l2, (unused)
        ref = ca.SX.sym("ref", 4, N + 1)
        tlo, thi = ca.SX.sym("tlo", 2), ca.SX.sym("thi", 2)
        vlim = ca.SX.sym("vlim", 2)
        n_rows = [self._n_rows(j) for j in range(N + 1)]
        cen, grow, flat_c, flat_g = cover_symbols(self.covers, n_rows)
        P = ca.vertcat(x_init, dhat, active, hs, wts, ca.vec(ref), tlo, thi, vlim, *flat_c, *flat_g)
        q, qv, rr, qf, l1, l2 = (wts[i] for i in range(6))
        xs, us, hh, ds = ca.SX.sym("xs", 4), ca.SX.sym("us", 2), ca.SX.sym("hh"), ca.SX.sym("ds", 2)
        states = rk4_states(lambda _t, xx: self._xdot(xx, us + ds), 0.0, xs, hh, S)
        F = ca.Function("F", [xs, us, hh, ds], [states[-1], ca.horzcat(*states[: max(checks, 1)])])
        _, _, Gq = self.robot.dynamics(xs[:2], xs[2:], 1.0)
        Gf = ca.Function("G", [xs], [Gq])
        n_s = [2 + n_obs * n_rows[j] for j in range(N + 1)]
        X, U, Sl = decision_symbols(N, 4, 2, n_s)
        rows = Rows()
        add = rows.add

        def path(j, inner):
            xj, sj = X[j], Sl[j]
            rows.terminal(active[j], tlo, thi, xj, sj, 2)
            pts = ([xj] if j >= 1 else []) + ([inner[:, i] for i in range(checks)] if j < N else [])
            rows.obstacles(self.covers, pts, cen[j], grow[j], sj, 2)
            if j >= 1:  # the joint-rate box, hard
                add(xj[2:] - vlim, -np.inf, 0.0)
                add(xj[2:] + vlim, 0.0, np.inf)

        J = 0
        w_parts, layout = [], Layout()
        for j in range(N):
            w_parts += [X[j], U[j], Sl[j]]
            layout.stage(4, 2, n_s[j])
            xf, inner = F(X[j], U[j], hs[j], dhat)
            add(X[j + 1] - xf, 0.0, 0.0)  # gap closing first (fatrop)
            if j == 0:
                add(X[0] - x_init, 0.0, 0.0)
            path(j, inner)
            add(U[j], -self.u_max, self.u_max)
            ep, ev = X[j][:2] - ref[:2, j], X[j][2:] - ref[2:, j]
            du = U[j] - (Gf(X[j]) - dhat)
            J += hs[j] * (q * ca.dot(ep, ep) + qv * ca.dot(ev, ev) + rr * ca.dot(du, du))
            J += slack_cost(l1, l2, Sl[j])
        w_parts += [X[N], Sl[N]]
        layout.final(4, n_s[N])
        path(N, None)
        ep, ev = X[N][:2] - ref[:2, N], X[N][2:] - ref[2:, N]
        J += qf * (ca.dot(ep, ep) + ca.dot(ev, ev)) + slack_cost(l1, l2, Sl[N])
        return rows.built(w_parts, P, J, layout)

    # --- the loop ---------------------------------------------------------------------------------

    def _reference(self, t: float) -> np.ndarray:
        p, v, _ = self.route.at(t + self.tau)
        return np.hstack([p, v])

    def _parameters(self, t: float, x: np.ndarray) -> np.ndarray:
        st = self.settings
        active, cen, grow = self._moving(t)
        wts = [st.q, st.q_v, st.r, st.q_terminal, st.slack_l1, st.slack_l2, 0.0]
        ref = self._reference(t).T
        parts = [x, self.dhat, active, self.h, wts, ref.ravel(order="F"), self.t_lo, self.t_hi, self.v_lim]
        return self._flat([*parts, *cen, grow])

    def cold_guess(self, t: float, x: np.ndarray) -> np.ndarray:
        """The route's reference at the node times, holding torques (gravity) as the inputs."""
        X = self._reference(t)
        X[0] = x
        U = np.array([np.asarray(self._MG(xx)[1].full()).ravel() - self.dhat for xx in X[:-1]])
        return self._pack(X, np.clip(U, -self.u_max, self.u_max))

    def _residual(self, dt: float, x0: np.ndarray, u0: np.ndarray, x: np.ndarray) -> np.ndarray:
        """The one-tick residual of the model's RK4 step on the rates, as a torque: M(q_k) Δq′/dt."""
        pred = np.asarray(self._step(x0, u0, dt).full()).ravel()
        M = np.asarray(self._MG(x0)[0].full())
        return M @ ((x[2:] - pred[2:]) / dt)

    def notes(self) -> list[str]:
        st = self.settings
        out = [
            f"planar-arm MPC: N = {self.N}, first interval {self.h[0]:g} s then {self.h[1]:g} s (horizon "
            f"{self.tau[-1]:g} s), {st.rk4_substeps} RK4 steps per interval of the nominal model, "
            f"{self.solver_name}; |q'| <= {np.array2string(self.v_lim, precision=3)} rad/s and |tau| <= "
            f"{self.u_max.min():g} N m hard; a_w = {np.array2string(self.a_w, precision=3)} rad/s^2; "
            f"obstacles (p = {st.cover_p:g}) grown by {st.obstacle_margin:g} + hold {self.hold:.3g} + "
            "r(τ) <= "
            f"{float(self.radius(self.tau[-1])):.3g} rad; route {self.route.length:.3g} rad at <= "
            f"{self.route.cruise:.3g} rad/s, arriving at {self.route.t_arrive:.3g} s"
        ]
        if st.observer:
            out.append(
                f"offset-free: torque bias d̂, final estimate {np.array2string(self.dhat, precision=3)} N m"
            )
        return out + self._fallback_notes()


# --- HOCBF-QP ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ArmCBFSettings:
    """The planar arm's HOCBF-QP (module docstring)."""

    alpha_tc: float = 8.0
    alpha_brake: float = 0.8
    alpha2_period: float = 0.5
    alpha_v_period: float = 0.5
    tau_p_tc: float = 0.05  # chosen on tuning seeds 1000+ of the upright arm (docs/design.md §13)
    tau_v_tc: float = 0.03
    margin: float = 0.01
    cover_p: float = 20.0
    rate_cap: float = 0.6
    hold_margin: bool = True
    barrier_robust: float = 0.0
    rate_robust: float = 0.0
    clf_robust: float = 1.0
    clf_layer: float = 0.05
    relax_weight: float = 100.0
    barrier_slack_weight: float = 1e4
    route_clearance: float = 0.03
    route_accel: float = 1.0
    accel_fraction: float = 0.8
    speed_fraction: float = 0.9
    arrival: float = 0.8
    #: A disturbance observer (DOB-CBF): the torque bias d̂ from the one-tick residual
    #: M (q′_k − q′_{k−1})/h − (τ_{k−1} − C q′ − G), low-passed over ``observer_periods`` ticks,
    #: enters the barrier, rate and CLF rows and the cost's holding torque as M q″ = τ + d̂ − C q′ − G.
    observer: bool = True
    observer_periods: float = 3.0
    period: float | None = None
    u_max: float | None = None  # the study's componentwise bound (unused: the robot's box is the task's)

    def __post_init__(self) -> None:
        _check_settings(
            self,
            positive=(
                "alpha_tc", "alpha2_period", "alpha_brake", "alpha_v_period", "tau_p_tc", "tau_v_tc",
                "clf_layer", "relax_weight", "barrier_slack_weight", "period", "cover_p", "rate_cap",
                "route_accel", "observer_periods",
            ),
            nonneg=("margin", "barrier_robust", "rate_robust", "clf_robust", "route_clearance"),
            fraction=("accel_fraction", "speed_fraction", "arrival"),
        )  # fmt: skip
        if self.alpha_v_period > 1:
            raise SpecError(f"ArmCBFSettings.alpha_v_period={self.alpha_v_period!r}: expected <= 1")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


class ArmCBFQP:
    """The HOCBF-QP ``τ = cbf(t, x)`` of a planar-arm task (module docstring)."""

    name = "CBF-QP (planar arm, HOCBF)"

    def __init__(self, spec: Spec, settings: ArmCBFSettings | None = None, w_max: float | None = None):
        import osqp

        st = settings or ArmCBFSettings()
        self.spec, self.settings = spec, st
        self.robot = r = _robot_of(spec)
        self.w_max = w = float(spec.disturbance.bound if w_max is None else w_max)
        self.period = T = float(st.period or spec.controller.period or spec.simulation.dt)
        self.u_max = np.asarray(r.u_max, dtype=float)
        v_max = np.asarray(r.v_max, dtype=float)
        lo, hi = arm_region(spec)
        b = arm_bounds(lo, hi, r.lengths, r.masses, r.gravity, (1.0, 1.0))
        g_bar = math.hypot(*b.gravity)
        self.a_w = disturbance_accel(r, lo, hi, w)
        room = float(self.u_max.min()) - g_bar - 2 * math.sqrt(2.0) * w
        if room <= 0:
            raise SpecError(
                f"u_max = {self.u_max.min():g} N m: no braking torque left after gravity {g_bar:.3g} N m "
                f"and 2 sqrt(2) w̄ = {2 * math.sqrt(2) * w:.3g} N m"
            )
        self.alpha = min(st.alpha_tc / spec.t_c, st.alpha_brake * room / (b.lam_max * float(v_max.max())))
        self.alpha2 = st.alpha2_period / T
        self.alpha_v = st.alpha_v_period / T
        self.kappa = 1.0 / max(st.tau_p_tc * spec.t_c, 2 * T)
        self.lam = 2.0 / max(st.tau_v_tc * spec.t_c, 2 * T)
        self.v_lim = _rate_limits(r, self.a_w, T, 0.5, st.rate_cap)
        self.hold = 0.5 * float(np.linalg.norm(self.v_lim)) * T if st.hold_margin else 0.0
        self.grow = r.body_radius + st.margin + self.hold
        self.covers = obstacle_covers(spec, margin=self.grow, p=st.cover_p)
        self.route = route_for(
            spec, _RouteRobot(r, self.v_lim), self.covers, clearance=st.route_clearance,
            accel_fraction=st.accel_fraction, speed_fraction=st.speed_fraction, arrival=st.arrival,
            accel=st.route_accel,
        )  # fmt: skip
        self._build_terms()
        J = self.J = len(self.covers)
        # OSQP: z = (τ, δ, s); rows: CLF, barriers, rate rows (2), torque box (2), s >= 0
        self.n_rows = 1 + J + 2 + 2 + 1
        self.P = sp.csc_matrix(np.diag([2.0, 2.0, 2.0 * st.relax_weight, 2.0 * st.barrier_slack_weight]))
        dense = np.zeros((self.n_rows, 4))
        dense[0, :3] = 1.0
        dense[1 : 1 + J, :2] = 1.0
        dense[1 : 1 + J, 3] = 1.0
        dense[1 + J : 3 + J, :2] = 1.0
        dense[3 + J : 5 + J, :2] = np.eye(2)
        dense[5 + J, 3] = 1.0
        A = sp.csc_matrix(dense)
        A.sort_indices()
        self._cols = np.repeat(np.arange(4), np.diff(A.indptr))
        self._rows = A.indices.copy()
        self._dense = dense
        self.solver = osqp.OSQP()
        self.inf = float(self.solver.constant("OSQP_INFTY"))
        self.l = np.full(self.n_rows, -self.inf)
        self.u = np.full(self.n_rows, self.inf)
        self.l[3 + J : 5 + J], self.u[3 + J : 5 + J] = -self.u_max, self.u_max
        self.l[5 + J], self.u[5 + J] = 0.0, 0.0
        self.solver.setup(
            self.P, np.zeros(4), A, self.l, self.u, verbose=False, polishing=False, warm_starting=True,
            eps_abs=1e-9, eps_rel=1e-9, max_iter=20000,
        )  # fmt: skip
        self._ok = {int(osqp.SolverStatus.OSQP_SOLVED), int(osqp.SolverStatus.OSQP_SOLVED_INACCURATE)}
        self.reset()

    def _build_terms(self) -> None:
        st, w = self.settings, self.w_max
        a1, a2 = self.alpha, self.alpha2
        x, M, cq, G = _nominal_terms(self.robot)
        tau = ca.SX.sym("tau", 2)
        Minv = ca.inv(M)
        qdd = ca.mtimes(Minv, tau - cq - G)
        xdot = ca.vertcat(x[2:], qdd)
        q, qd = x[:2], x[2:]
        hs, a_h, lo_h = [], [], []
        for cover in self.covers:
            h = cover.expr(q) * float(np.min(cover.axes))
            hd = ca.mtimes(ca.jacobian(h, q), qd)
            hdd = ca.mtimes(ca.jacobian(hd, x), xdot)
            A = ca.jacobian(hdd, tau)  # ∇h M⁻¹
            b0 = ca.substitute(hdd, tau, ca.DM.zeros(2))
            m = st.barrier_robust * w * ca.sum2(ca.fabs(A))
            hs.append(h)
            a_h.append(A)
            lo_h.append(m - b0 - (a1 + a2) * hd - a1 * a2 * h)

        def cat(xs, shape):
            return ca.vertcat(*xs) if xs else ca.DM.zeros(*shape)

        drift = -ca.mtimes(Minv, cq + G)  # q″ at τ = 0
        self._terms = ca.Function(
            "arm_cbf_terms", [x],
            [cat(hs, (0, 1)), cat(a_h, (0, 2)), cat(lo_h, (0, 1)), Minv, drift, cq + G, M],
        )  # fmt: skip

    def reset(self) -> None:
        self.min_h = math.inf
        self.qp_failures = 0
        self.soft = 0
        self.stops = 0
        self.qp_time = math.nan
        self.dhat = np.zeros(2)
        self._last = None  # (t, q′, τ) of the previous tick, for the observer

    def _observe(self, t: float, x: np.ndarray, M: np.ndarray, tau0: np.ndarray) -> None:
        """The observer's update from the tick just ended (ArmCBFSettings.observer)."""
        last = self._last
        if last is None or not self.settings.observer:
            return
        t1, qd1, tau1 = last
        dt = t - t1
        if not dt > 0:
            return
        raw = M @ ((x[2:] - qd1) / dt) - (tau1 - tau0)
        if np.all(np.isfinite(raw)):
            self.dhat = self.dhat + (raw - self.dhat) / max(1.0, self.settings.observer_periods)

    @property
    def deadlocked(self) -> bool:
        return False

    def _solve(self, q0, with_clf: bool, soft: bool):
        J = self.J
        self.u[0] = self._b_V if with_clf else self.inf
        self.u[5 + J] = self.inf if soft else 0.0
        self.solver.update(q=q0, Ax=self._dense[self._rows, self._cols], l=self.l, u=self.u)
        res = self.solver.solve(raise_error=False)
        info = res.info
        self.qp_time += float(info.update_time) + float(info.solve_time)
        ok = int(info.status_val) in self._ok and np.all(np.isfinite(res.x))
        return (np.asarray(res.x[:2], dtype=float), float(res.x[3])) if ok else None

    def __call__(self, t: float, x) -> np.ndarray:
        t, x = float(t), np.asarray(x, dtype=float).ravel()
        st, w, J = self.settings, self.w_max, self.J
        self.qp_time = 0.0
        if not np.all(np.isfinite(x)):
            return np.zeros(2)
        h, a_h, lo_h, Minv, drift, tau0, M = (np.asarray(v.full(), dtype=float) for v in self._terms(x))
        h, Minv, drift, tau0 = h.ravel(), Minv.reshape(2, 2), drift.ravel(), tau0.ravel()
        self._observe(t, x, M.reshape(2, 2), tau0)
        dh = self.dhat
        drift = drift + Minv @ dh  # q″ at τ = 0 with the estimate
        lo_h = lo_h.ravel() - (a_h.reshape(-1, 2) @ dh if a_h.size else 0.0)
        tau0 = tau0 - dh  # the torque that holds the arm, the estimate taken off
        if h.size:
            self.min_h = min(self.min_h, float(h.min()))
        q, qd = x[:2], x[2:]
        pr, vr, ar = (v[0] for v in self.route.at(t))
        sigma = (qd - vr) + self.kappa * (q - pr)
        V = float(sigma @ sigma)
        layer = min(1.0, math.sqrt(V) / st.clf_layer)
        g_sig = Minv.T @ sigma
        m_V = st.clf_robust * layer * 2.0 * float(np.abs(g_sig).sum()) * w
        d = self._dense
        d[0, :2], d[0, 2] = 2.0 * g_sig, -1.0
        self._b_V = -self.lam * V - 2.0 * float(sigma @ (drift - ar + self.kappa * (qd - vr))) - m_V
        if J:
            d[1 : 1 + J, :2] = a_h.reshape(-1, 2)
            self.l[1 : 1 + J] = np.clip(lo_h, -self.inf, self.inf)
        # the joint-rate barriers: (M⁻¹ τ)_i between lo and hi
        rob = st.rate_robust * w * np.abs(Minv).sum(axis=1)
        hi_v = self.alpha_v * (self.v_lim - qd) - drift - rob
        lo_v = -self.alpha_v * (self.v_lim + qd) - drift + rob
        bad = lo_v > hi_v
        lo_v = np.where(bad & (qd > 0), -self.inf, lo_v)
        hi_v = np.where(bad & (qd <= 0), self.inf, hi_v)
        d[1 + J : 3 + J, :2] = Minv
        self.l[1 + J : 3 + J], self.u[1 + J : 3 + J] = lo_v, hi_v
        q0 = np.array([-2.0 * tau0[0], -2.0 * tau0[1], 0.0, 0.0])
        out = self._solve(q0, True, False)
        if out is None:
            self.qp_failures += 1
            out = self._solve(q0, False, False)
        if out is None:
            out = self._solve(q0, False, True)
            if out is not None:
                self.soft += 1
        if out is None:
            self.stops += 1
            tau = tau0 - np.linalg.solve(Minv, qd / self.period)
        else:
            tau = out[0]
        tau = np.clip(tau, -self.u_max, self.u_max)
        self._last = (t, qd.copy(), tau.copy())
        return tau

    def notes(self) -> list[str]:
        out = [
            f"planar-arm HOCBF-QP: α₁ = {self.alpha:.3g} 1/s, α₂ = {self.alpha2:.3g} 1/s, α_v = "
            f"{self.alpha_v:.3g} 1/s, κ = {self.kappa:.3g} 1/s, λ = {self.lam:.3g} 1/s; |q'| <= "
            f"{np.array2string(self.v_lim, precision=3)} rad/s; covers (p = {self.settings.cover_p:g}) grown "
            f"by {self.grow:.3g} rad (hold {self.hold:.3g}); route {self.route.length:.3g} rad at <= "
            f"{self.route.cruise:.3g} rad/s, arriving at {self.route.t_arrive:.3g} s; min h at the samples "
            f"{self.min_h:.3g} rad"
        ]
        if self.settings.observer:
            out.append(
                "disturbance observer: final torque-bias estimate "
                f"{np.array2string(self.dhat, precision=3)} N m"
            )
        if self.qp_failures:
            out.append(
                f"CBF-QP: {self.qp_failures} QPs infeasible with the CLF row, {self.soft} with a barrier "
                f"slack, {self.stops} brakes"
            )
        return out
