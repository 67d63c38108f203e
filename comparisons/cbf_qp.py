"""CLF-CBF-QP baseline on the nominal model, set up as the CBF literature runs it.

At every sample the controller solves, in the decision (u, δ),

    minimise    ‖u - u_esc‖² + p δ²
    subject to  L_f V + L_g V u + σ(V) κ_V ‖∂V/∂x‖₁ w̄ ≤ -λ(t, V) V + δ     (robust CLF, relaxed)
                L_f h_j + L_g h_j u ≥ -α h_j + κ_h ‖∂h_j/∂x‖₁ w̄,  j = 1 … J    (robust CBFs, hard)
                -u_max ≤ u ≤ u_max                                           (optional box)

with f, g the task's nominal model (the task's, :func:`stt_sym.task.task.as_task`) evaluated by one CasADi
Function built once, w̄ the stated bound ‖w‖∞ ≤ w̄ of the additive disturbance ẋ = f + g u + w, V
the CLF of the current waypoint and u_esc = 0 except during a deadlock escape. Unlike the STT
controller it needs the model; like the STT it is given the planner's route (as waypoints). Under a
declared input-gain range the rows hold for every gain in it ("Input-gain range" below); every
time constant is a fraction of t_c ("Time constants scale with the task").

**Robust CBF.** For ẋ = f + g u + w, ḣ = L_f h + L_g h u + ∂h/∂x · w ≥ L_f h + L_g h u - ‖∂h/∂x‖₁ w̄
(Hölder: the ℓ1 norm is dual to the ∞-norm bound on w), so the row above makes ḣ ≥ -α h for every
admissible w, and {h ≥ 0} is forward invariant in continuous time: the worst-case robust CBF of
Jankovic (2018, "Robust control barrier functions for constrained stabilization of nonlinear
systems", Automatica 96) with a known disturbance bound; the input-to-state-safe CBF of Kolathaya &
Ames (2019, "Input-to-state safety with control barrier functions", IEEE L-CSS 3(1)) replaces the
margin by ‖L_g h‖²/ε, which only keeps a neighbourhood of the safe set invariant. κ_h = 1 is the
exact worst case; κ_h = 0 gives the plain CBF, whose penetration under w is about w̄/α.

**Obstacles.** h_j is the corner-covering superellipse of :mod:`comparisons.obstacles` (the one
obstacle model of every baseline), with half-widths extended by ``margin`` (default: the task's
tube clearance d_U) plus the *hold margin*. The controller is sampled: u is held for one control
period T while the state moves by at most (v̄ + w̄) T in each coordinate (v̄ a bound of ‖g u‖∞: the
box bound u_max ‖g‖∞ if one is given, else ``hold_speed``), and the continuous-time argument above
holds only at the samples. The hold margin (v̄ + w̄) T, added to every half-width, keeps the state
reachable within one hold outside the true box along the faces (where the p = 8 superellipse is
flat, the cover's face distance grows by exactly that amount). It is a first-order margin: at the
rounded corners of the cover it is not a certified bound; it was chosen over the certified
h-offset ‖(1/a_i)‖_p (v̄ + w̄) T (h is ‖(1/a_i)‖_p-Lipschitz in the ∞-norm), which inflates the long
axis of an elongated obstacle by a_max/a_min times as much (8× on the case study's wall, enough to
close the gaps the route uses at 10 Hz).

**CLF.** V(x) = (x - x_g)ᵀ P (x - x_g) / c_T toward the current goal x_g (a waypoint or the target's
centre x*), with P the LQR Riccati solution (``control.lqr``) of the model linearised at x* with
Bryson weights Q = diag(1/d_T,i²), R = I/u_ref² (u_ref = ‖x* - x0‖/t_c, the constant speed of the
straight-line reach by the deadline); c_T = min_i d_T,i² / (P⁻¹)_ii normalises V so that {V ≤ 1} is
the largest P-ellipsoid inside T̂ ⊂ T: on the last leg V ≤ 1 implies x ∈ T.

**Robust CLF with a boundary layer.** The term σ(V) κ_V ‖∂V/∂x‖₁ w̄ asks V to decrease despite
the worst admissible w, the CLF analogue of the robust CBF (Freeman & Kokotović's robust CLF).
Near the goal ‖∂V/∂x‖₁/‖L_g V‖ does not vanish, so the robust demand alone is a discontinuous,
chattering "sliding" speed w̄ toward x_g; as in sliding-mode control it is faded inside a boundary
layer, σ(V) = min(1, √V / φ) (Slotine & Li), so the input is continuous and the error is
ultimately bounded by about the layer, √V ≲ φ: φ < 1 keeps the bound inside T.

**Rate λ (deadline aware).** For an integrator with isotropic P the minimum-energy way to bring
√V to √V_aim exactly at the leg's deadline t_d is to decrease √V linearly, i.e. V̇ = -λ V with

    λ(t, V) = 2 (1 - √(V_aim/V))₊ / max(t_d - t, τ),   clipped below at λ_min,

a constant speed re-planned at every sample. On the last leg t_d = ``arrival`` · t_c and V_aim =
``v_aim`` (1/4: half the radius of the in-target ellipsoid); on a waypoint leg √(V_aim/V) =
r_aim/‖e‖ with r_aim half the switching radius and ‖e‖ the position distance to the waypoint.
λ_min = 1/t_c keeps converging after the aim is met; the time-to-go floor τ caps λ at 2/τ at and
after the deadline, so 1/τ is the gain with which a late robot catches up.

**Waypoints.** From :func:`comparisons.waypoints.plan_waypoints`: two points per planned detour
(beyond the obstacle's entry and exit corners on the planned side) and the target's centre, with
per-leg deadlines (``deadlines="arc"``: t_c split by leg length; ``"plan"``: the plan's t_on/t_off).
The controller switches to the next waypoint when within ``waypoint_radius`` (position distance)
of the current one or when its deadline has passed; the last leg is the target with deadline t_c.
``waypoints="none"`` is the textbook controller that descends V toward x* only.

**Deadline reserve.** Every deadline is multiplied by ``arrival`` (0.75, as MPC's reference reaches
the target at 0.75 t_c): each leg is planned to take 3/4 of its share of t_c, and the quarter left
is a reserve for what the rate law does not foresee — the disturbance beyond the boundary layer,
the relaxation's 1 % shortfall, the time the barriers hold the robot back. Aiming at t_c itself,
the rate law arrives when it is due and any delay is a miss: on a 5 s task the catch-up of the
floor τ alone takes a fifth of the run. ``arrival = 1`` keeps the planned deadlines.

**Time constants scale with the task.** Every time constant is a fraction of t_c and every speed
a multiple of the task's speed v_c = ‖c_T − c_S‖/t_c (the centres of T and of S: the same for every
seed): α = ``alpha_tc``/t_c, τ = ``tau_tc`` · t_c, the hold margin's v̄ = ``hold_speed_vc`` · v_c,
the stall threshold on δ = ``deadlock_delta_vc`` · v_c, and, as before, λ_min = 1/t_c, the stall
window 0.025 t_c, the escape's 0.25 t_c and speed 2 u_ref + w̄. The sampling bounds two of them
from the other side, also in units that scale: α ≤ 1/T (the discrete-time barrier condition
h_{k+1} ≥ (1 - αT) h_k keeps αT ≤ 1) and τ ≥ 2T (the catch-up gain 2/τ stays within the held
loop's 1/T, beyond which e_{k+1} = (1 - 2T/τ) e_k overshoots). A task slowed down by k (t_c, T and
obstacle motions ×k or ÷k, w̄ ÷k) then gets every constant scaled by k and the same path, at
k times the time and 1/k the input; constants in seconds made the controller's behaviour depend
on t_c: the floor τ = 1 s tuned at t_c = 80 s (1.25 % of the task) is 20 % of a 5 s task. The
defaults (α t_c = 800, τ/t_c = 0.0125, v̄/v_c = 6, δ threshold / v_c = 0.06) give the case study
(t_c = 80 s, v_c = 0.163 m/s) its tuned α = 10 /s and τ = 1 s exactly, v̄ = 0.98 m/s for 1 m/s and
a threshold of 0.0098 for 0.01 m/s. An absolute value (``alpha``, ``tau``, ``hold_speed``,
``deadlock_delta``) replaces the scaled one; :data:`NOMINAL` (the token ``cbf-qp-nominal``) is the
controller with its earlier absolute constants, no reserve and the nominal gain.

**Input-gain range.** A task may declare its input gain uncertain, the plant's g being the
model's g diag(s) with every s_k ∈ [lo, hi] (``system.gain_range``, a study's ``--gain-scale``;
:meth:`stt_sym.task.systems.ControlAffineSystem.with_gain_range`). A barrier row then has to hold
for every s: with c_k = (L_g h)_k u_k, min over s of Σ_k s_k c_k = Σ_k (s̄ c_k − r |c_k|), s̄ and r
the range's centre and half-width — attained at the corner s_k = lo where c_k ≥ 0 and s_k = hi
where c_k < 0, so it is linear in u per sign pattern but not one linear row. It is written exactly,
with m epigraph variables t ≥ |u| shared by every row (t - u ≥ 0, t + u ≥ 0):

    L_f h_j + s̄ L_g h_j u − r |L_g h_j| t ≥ −α h_j + margin_j,
    L_f V + s̄ L_g V u + r |L_g V| t + … ≤ −λ V + δ.

Since r |L_g h_j| t ≥ r Σ_k |(L_g h_j)_k| |u_k| the row implies the robust condition for every s
(sound), and t = |u| is always feasible, so the feasible set in u is exactly that of the 2^m
corner rows. The rows over the corners themselves were tried first: where the optimum has an
input whose coefficient is small (the omnidirectional robot's turn rate in a CLF that barely
weighs the heading: the minimum-norm u puts it at the kink u_k ≈ 0), two corners differing in
that input are both active and nearly parallel, and OSQP stalled at its iteration limit on 3234
of 4401 QPs of a case-study run; the epigraph rows meet at the kink at right angles. The hold
margin's speed is scaled by hi. ``gain_robust=False`` uses the nominal gain.

**Disturbance observer (optional, off by default).** ``observer=True`` estimates the lumped
disturbance from the measured states and the applied input, as offset-free MPC does
(:mod:`comparisons.mpc`): x̂_k is the model's state after holding u_{k-1} from x_{k-1} for the
period (RK4, the gain at the range's centre s̄), r_k = (x_k − x̂_k)/T the average of what the model
missed over the hold (w, the plant's deviation from the model), and d̂ a first-order low pass of
r_k with time constant ``observer_periods`` · T (3 periods, MPC's). d̂ enters the rows' drift as a
set rather than a point: w lies in W = {‖w‖∞ ≤ w̄} and, trusted, within ρ = ``observer_error`` · w̄
of d̂_W (d̂ clipped to W), i.e. in the box B = W ∩ [d̂_W ± ρ]. The CLF's disturbance term is
∂V·d̂ + σ κ_V (max_B ∂V·w − ∂V·d̂): certainty equivalence on d̂ (unclipped: an unmodelled push is
removed too) inside the boundary layer, where the robust demand fades and a persistent push would
hold the state off x_g, and the worst case over B outside it. The barrier's margin is
−∂h·d̂_W + κ_h (∂h·d̂_W − min_B ∂h·w). Without a bound on ẇ there is no bound on the observer's
error, so the default ρ = 2 w̄ makes B = W whatever d̂ is: the barriers keep the worst case of the
stated bound and are exactly as sound as without the observer (a smaller ρ is an assumption the
task does not state; the classes bang-bang and push jump). Off by default: it only acts
inside the boundary layer, deep in the target, so it changes neither whether nor when the task
is met (measured: docs/design.md §11), and it is one more loop in a baseline.

**Relaxation and its weight.** The CLF row is divided by ‖L_g V‖ (‖L_g V‖ > 0 away from x_g), so δ
is the shortfall [m/s] of the speed along -∇V from the speed s_d = -b̂ the CLF demands. With a
constant weight on the raw row, p δ² would scale with ‖∇V‖² ∝ distance², and where -∇V is nearly
normal to an obstacle face the QP would buy V-decrease by sliding along the face at up to
√p ‖L_g V‖ s_d / 2. With it, the CLF-only solution is u = b̂ âᵀ/(1 + 1/p) when b̂ < 0 (else u = 0);
p = 100 gives 99 % of the demanded decrease in free space and lets δ resolve every CLF/CBF conflict
in favour of safety (the barriers and the box are hard).

**Deadlock and escape.** The classic CLF-CBF-QP undesired equilibrium (Reis et al. 2021, "Control
barrier function-based quadratic programs introduce undesirable asymptotically stable equilibria",
IEEE L-CSS 5(2)) is where -∇V is normal to a barrier's level set: the relaxed CLF and the barrier
balance and u → 0. It is detected as: x ∉ T, the CLF relaxed (δ > ``deadlock_delta``) and the
position distance to the current goal not reduced by ``deadlock_progress`` for ``deadlock_hold``
seconds. The escape is the standard tangential perturbation: until the straight line to the goal
no longer points into that barrier (∇h · (x_g - x) ≥ 0: the CLF is no longer blocked by it), at
most ``escape_time`` seconds, the QP drops the CLF row (whose demand toward the goal is what
holds the robot in the equilibrium) and its objective becomes ‖u - u_esc‖² with u_esc = g⁺ v_esc,
v_esc = ``escape_speed`` · t̂ and t̂ the unit tangent of the nearest barrier's level set (the
projection of the planned side's direction ±e_k onto the tangent plane; without a plan, of the
goal direction, or of the axis most tangent to the barrier when those are normal to it). The
barrier rows stay hard, so safety is unchanged. Each stall and each escape is recorded
(``stalls``, ``escapes``, ``notes()``, ``decisions``).

**Input bound.** ``u_max`` is a per-component box -u_max ≤ u ≤ u_max (linear, so the problem stays
a QP; a Euclidean-norm bound would make it a second-order cone program). The barrier rows stay hard
and the CLF relaxed; if barriers and box together are infeasible (the barrier asks more than the
box allows), the controller uses the box vertex that best increases the most violated barrier and
records it.

**Backends.** ``"cvxpy"``: the readable reference, one DPP problem with Parameters built once
(CLARABEL by default). ``"osqp"``: the same QP solved by OSQP directly, set up once; per call the
one CasADi Function returns the constraint matrix's values in OSQP's column order and the bounds,
and OSQP is updated with what changed (the linear term only when u_esc does), warm-started, tolerances 1e-9
(solution polishing is off: OSQP 1.x prints "Polishing not needed" to stdout on every solve without
an active constraint even when not verbose, osqp/osqp#785). If a QP fails the controller falls
back to the CLF-free safe QP (min ‖u - u_esc‖² subject to the barriers and bounds), then to the
box-vertex/zero input above, and records it.

**Its worst case** (the disturbance class ``worst``, :class:`stt_sym.task.disturbances.Worst`):
w = w̄ sign(v) with v = −∂h_{j*}/∂x for the barrier of smallest h where its row can bind at the
hold margin's speed (α h + ∂h/∂t + ∂h·f < (v̄ + κ_h w̄) ‖∂h/∂x‖₁), the w the robust row budgets
for; elsewhere v = +∂V/∂x toward the scheduled leg's goal, the robust CLF's worst case
(:meth:`CBFQPController.worst_push`). The same push for both backends and every preset.
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings
from dataclasses import dataclass

import casadi as ca
import numpy as np
import scipy.sparse as sp

from comparisons.obstacles import Superellipse, nearest_row, obstacle_covers, superellipse_extension
from comparisons.waypoints import DEADLINE_POLICIES, Waypoint, plan_waypoints, position_dims
from stt_sym.errors import PlanError, SpecError
from stt_sym.task.spec import Spec
from stt_sym.task.systems import ControlAffineSystem
from stt_sym.task.task import as_task

__all__ = [
    "BACKENDS",
    "NOMINAL",
    "CBFQPController",
    "CBFQPSettings",
    "Decision",
    "Escape",
    "QPTerms",
    "Stall",
    "clf_matrix",
    "obstacle_barriers",
    "superellipse_extension",
    "task_speed",
]

BACKENDS = ("osqp", "cvxpy")
WAYPOINT_POLICIES = ("plan", "none")
_TINY = 1e-12


# --- settings ------------------------------------------------------------------------------------


def _positive(name: str, v, *, allow_zero: bool = False, allow_none: bool = False) -> None:
    if v is None and allow_none:
        return
    ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
    ok = ok and (v >= 0 if allow_zero else v > 0)
    if not ok:
        what = "a finite number >= 0" if allow_zero else "a finite number > 0"
        raise SpecError(f"CBFQPSettings.{name}={v!r}: expected {what}" + (" or None" if allow_none else ""))


@dataclass(frozen=True)
class CBFQPSettings:
    """Every tunable of the CLF-CBF-QP (module docstring); validated on construction.

    Every time constant is a fraction of the task's t_c (a rate: a multiple of 1/t_c) and every
    speed a multiple of the task's speed v_c = ‖c_T − c_S‖ / t_c (the centres of T and S), so the
    same settings give the same path on a task scaled in time ("Time constants scale with the
    task", module docstring). The defaults reproduce the constants tuned on the case study
    (t_c = 80 s) but for ``arrival`` (a reserve of a quarter of each leg) and ``gain_robust``
    (which changes nothing without a declared gain range). An absolute value — the fields without
    a suffix, None by default — replaces the scaled one; :data:`NOMINAL` sets the earlier ones.

    Parameters
    ----------
    alpha : class-K gain α of the barrier condition [1/s]; None: ``alpha_tc`` / t_c, at most 1/T.
    alpha_tc : α t_c of the scaled gain (800: α = 10 /s on the case study, the tuned value).
    p : even superellipse exponent of the obstacle covers.
    margin : added to the covers' half-widths [m] (None: the task's ``tube.d_u``).
    barrier_robust : κ_h, multiplier of the robust barrier margin ‖∂h/∂x‖₁ w̄ (0: plain CBF).
    hold_margin : add the sampled-data hold margin (v̄ + w̄) T to the covers.
    period : control period T [s] of the hold margin (None: the task's ``simulation.dt``).
    hold_speed : v̄ [m/s] of the hold margin when no input bound is given; None: ``hold_speed_vc`` v_c.
    hold_speed_vc : v̄ / v_c (6: 0.98 m/s on the case study, where it was 1 m/s).
    clf_robust : κ_V, multiplier of the robust CLF term ‖∂V/∂x‖₁ w̄ (0: nominal CLF).
    clf_layer : boundary-layer width φ in √V units (σ = min(1, √V/φ)).
    relax_weight : p of the relaxation cost p δ².
    rate : constant CLF rate λ [1/s]; None: the deadline-aware law.
    v_aim, lam_min : parameters of the deadline-aware law (lam_min [1/s]; None: 1/t_c).
    tau : time-to-go floor τ [s] of the deadline-aware law; None: ``tau_tc`` t_c, at least 2 T.
    tau_tc : τ / t_c of the scaled floor (0.0125: τ = 1 s on the case study).
    arrival : each leg's deadline is this fraction of its planned one (1 - arrival of every
        leg's time kept in reserve, as MPC's ``arrival``); 1: the planned deadlines.
    waypoints : "plan" (waypoints from the avoidance plan) or "none" (the target only).
    deadlines : "arc" (t_c split by leg length) or "plan" (the plan's t_on / t_off).
    waypoint_radius : switch to the next waypoint within this position distance [m].
    waypoint_clearance : waypoints are moved this far outside the covers [m].
    u_max : per-component box bound |u_i| ≤ u_max (None: unbounded).
    gain_robust : the barrier and CLF rows hold for every input gain of the model's declared
        ``gain_range`` (exactly: rows at its centre plus epigraph variables t ≥ |u|, module
        docstring); False: the nominal gain only.
    observer : estimate the lumped disturbance d̂ from the measured states and the applied input,
        entering the CLF row's drift (and the barriers' within ``observer_error``).
    observer_periods : the observer's low-pass time constant in control periods (3, as MPC's).
    observer_error : ρ / w̄, the radius around d̂ the barrier rows trust (2: none, the full bound).
    backend : "osqp" or "cvxpy"; cvxpy_solver: the cvxpy backend's solver.
    escape : enable the deadlock escape.
    deadlock_hold : no-progress time [s] that counts as a stall (None: 0.025 t_c).
    deadlock_progress : distance [m] the goal distance must drop by to count as progress.
    deadlock_delta : CLF relaxation δ [m/s] above which the CLF counts as blocked; None:
        ``deadlock_delta_vc`` v_c.
    deadlock_delta_vc : the scaled threshold / v_c (0.06: 0.0098 m/s on the case study, was 0.01).
    escape_speed : tangential speed [m/s] of the escape (None: 2 u_ref + w̄, above the worst w).
    escape_time : longest duration [s] of one escape (None: 0.25 t_c).
    """

    alpha: float | None = None
    alpha_tc: float = 800.0
    p: int = 8
    margin: float | None = None
    barrier_robust: float = 1.0
    hold_margin: bool = True
    period: float | None = None
    hold_speed: float | None = None
    hold_speed_vc: float = 6.0
    clf_robust: float = 1.0
    clf_layer: float = 0.5
    relax_weight: float = 100.0
    rate: float | None = None
    v_aim: float = 0.25
    tau: float | None = None
    tau_tc: float = 0.0125
    lam_min: float | None = None
    arrival: float = 0.75
    waypoints: str = "plan"
    deadlines: str = "arc"
    waypoint_radius: float = 0.3
    waypoint_clearance: float = 0.1
    u_max: float | None = None
    gain_robust: bool = True
    observer: bool = False
    observer_periods: float = 3.0
    observer_error: float = 2.0
    backend: str = "osqp"
    cvxpy_solver: str = "CLARABEL"
    escape: bool = True
    deadlock_hold: float | None = None
    deadlock_progress: float = 0.02
    deadlock_delta: float | None = None
    deadlock_delta_vc: float = 0.06
    escape_speed: float | None = None
    escape_time: float | None = None

    def __post_init__(self):
        if self.backend not in BACKENDS:
            raise SpecError(
                f"CBFQPSettings.backend={self.backend!r}: expected one of {', '.join(map(repr, BACKENDS))}"
            )
        if self.waypoints not in WAYPOINT_POLICIES:
            raise SpecError(
                f"CBFQPSettings.waypoints={self.waypoints!r}: expected one of "
                f"{', '.join(map(repr, WAYPOINT_POLICIES))}"
            )
        if self.deadlines not in DEADLINE_POLICIES:
            raise SpecError(
                f"CBFQPSettings.deadlines={self.deadlines!r}: expected one of "
                f"{', '.join(map(repr, DEADLINE_POLICIES))}"
            )
        if not (isinstance(self.p, int) and not isinstance(self.p, bool) and self.p >= 2 and self.p % 2 == 0):
            raise SpecError(f"CBFQPSettings.p={self.p!r}: expected an even integer >= 2 (|s|^p smooth)")
        for name in (
            "alpha_tc",
            "hold_speed_vc",
            "clf_layer",
            "relax_weight",
            "tau_tc",
            "waypoint_radius",
            "v_aim",
            "observer_periods",
        ):
            _positive(name, getattr(self, name))
        for name in (
            "barrier_robust",
            "clf_robust",
            "waypoint_clearance",
            "deadlock_progress",
            "deadlock_delta_vc",
            "observer_error",
        ):
            _positive(name, getattr(self, name), allow_zero=True)
        for name in ("margin", "deadlock_delta"):
            _positive(name, getattr(self, name), allow_zero=True, allow_none=True)
        for name in (
            "alpha",
            "hold_speed",
            "tau",
            "period",
            "rate",
            "lam_min",
            "u_max",
            "deadlock_hold",
            "escape_speed",
            "escape_time",
        ):
            _positive(name, getattr(self, name), allow_none=True)
        a = self.arrival
        if not (isinstance(a, (int, float)) and not isinstance(a, bool) and 0 < a <= 1):
            raise SpecError(
                f"CBFQPSettings.arrival={a!r}: expected a fraction of each leg's deadline in (0, 1]"
            )
        for name in ("hold_margin", "escape", "gain_robust", "observer"):
            if not isinstance(getattr(self, name), bool):
                raise SpecError(f"CBFQPSettings.{name}={getattr(self, name)!r}: expected true or false")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


#: The CLF-CBF-QP as it ran before its constants scaled with the task (the study token
#: ``cbf-qp-nominal``): the absolute constants tuned on the case study (α = 10 /s, τ = 1 s,
#: v̄ = 1 m/s, δ threshold 0.01 m/s), the planned deadlines and the nominal input gain.
NOMINAL = {
    "alpha": 10.0,
    "hold_speed": 1.0,
    "tau": 1.0,
    "deadlock_delta": 0.01,
    "arrival": 1.0,
    "gain_robust": False,
    "observer": False,
}


# --- model pieces --------------------------------------------------------------------------------


def obstacle_barriers(spec: Spec, *, margin: float | None = None, p: int = 8) -> list[Superellipse]:
    """The covers :func:`comparisons.obstacles.obstacle_covers` with the CBF-QP's default margin d_U."""
    return obstacle_covers(spec, margin=spec.tube.d_u if margin is None else float(margin), p=p)


def clf_matrix(spec: Spec, system: ControlAffineSystem | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(P / c_T, x*): the normalised LQR matrix of the CLF V = (x-x*)ᵀ P (x-x*) / c_T and its centre.

    See the module docstring for the weights (Bryson's rule) and the normalisation (V ≤ 1 ⇒ x ∈ T).
    """
    import control

    system = as_task(spec, system).system
    x_star = spec.target.center
    xs = ca.SX.sym("x", spec.n)
    G = ca.Function("g", [xs], [system.g(xs)])
    F = ca.Function("f", [xs], [system.f(xs)])
    g_star = G(x_star).full()
    f_star = F(x_star).full().ravel()
    u_star = np.linalg.lstsq(g_star, -f_star, rcond=None)[0]  # equilibrium input (0 for driftless models)
    us = ca.SX.sym("u", g_star.shape[1])
    jac = ca.Function("A", [xs, us], [ca.jacobian(system.xdot(xs, us), xs)])
    A = jac(x_star, u_star).full()
    d_t = spec.d_t
    u_ref = max(float(np.linalg.norm(x_star - spec.x0_array)) / spec.t_c, 1e-6)
    Q = np.diag(1.0 / d_t**2)
    R = np.eye(g_star.shape[1]) / u_ref**2
    _K, S, _E = control.lqr(A, g_star, Q, R)
    S = 0.5 * (S + S.T)
    c_t = float(np.min(d_t**2 / np.diag(np.linalg.inv(S))))
    return S / c_t, x_star


def task_speed(spec: Spec) -> float:
    """v_c = ‖c_T − c_S‖ / t_c [m/s]: the task's own speed, the unit of the CBF-QP's speeds.

    The distance between the centres of the target and of the initial set (not of a seed's x0:
    every seed of a task gets the same constants), at least the target's diagonal."""
    c_s = 0.5 * (spec.initial.lo_array + spec.initial.hi_array)
    c_t = 0.5 * (spec.target.lo_array + spec.target.hi_array)
    size = float(np.linalg.norm(spec.target.hi_array - spec.target.lo_array))
    return max(float(np.linalg.norm(c_t - c_s)), size) / spec.t_c


@dataclass(frozen=True)
class QPTerms:
    """The QP's data at one (t, x): CLF row a_V u + c_V t ≤ b_V + δ, barrier rows A_h u + C_h t ≥ b_h
    (t ≥ |u|), target u_esc.

    Under a declared gain range [lo, hi] (module docstring, "Input-gain range") a_V and A_h are
    the rows at the range's centre s̄ and c_V = r |a_V|, C_h = -r |A_h| (r its half-width)
    weigh the epigraph variables t ≥ |u|; at the nominal gain c_V and C_h are empty (size 0):
    the rows are the nominal ones and z = (u, δ). ``robust_h`` is the disturbance margin
    subtracted from each barrier's drift. ``dist`` is the position distance to the leg's goal;
    ``a_csc`` the constraint matrix's values in the OSQP backend's column order
    (:func:`_constraint_pattern`), None when not computed.
    """

    a_v: np.ndarray
    b_v: float
    a_h: np.ndarray
    b_h: np.ndarray
    V: float
    lam: float
    h: np.ndarray
    dh: np.ndarray
    xdot_free: np.ndarray
    g: np.ndarray
    robust_h: np.ndarray
    robust_v: float
    u_esc: np.ndarray | None = None
    dist: float = math.nan
    a_csc: np.ndarray | None = None
    c_v: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    c_h: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 0)))

    def barrier_values(self, u: np.ndarray) -> np.ndarray:
        """A_h u + C_h |u| - b_h: each barrier row's slack at u (with t = |u|, its least value)."""
        r = self.a_h @ u - self.b_h
        return r + self.c_h @ np.abs(u) if self.c_h.size else r


@dataclass
class Stall:
    """A detected deadlock: stalled from ``start`` (state ``state``, nearest barrier ``obstacle``)
    until ``end`` (None: still stalled at the end of the run)."""

    start: float
    end: float | None
    state: np.ndarray
    obstacle: str | None


@dataclass
class Escape:
    """One tangential escape: from ``start`` to ``end`` around ``obstacle`` along ``direction``."""

    start: float
    end: float | None
    obstacle: str | None
    direction: np.ndarray


@dataclass(frozen=True, slots=True)
class Decision:
    """One QP: time, how it was solved, the active barriers, δ, compute time, leg and escape flag,
    and the QP solver's own time of its solves in this decision [s] (``qp_time``; OSQP: update +
    solve, cvxpy: the solver's ``solve_time``; NaN when the solver did not report one)."""

    t: float
    status: str
    active: tuple[str, ...]
    slack: float
    solve_time: float
    leg: int
    escaping: bool
    qp_time: float = math.nan


# --- QP backends ---------------------------------------------------------------------------------


def _constraint_pattern(m: int, n_bar: int, box: bool, n_abs: int = 0) -> np.ndarray:
    """Structural nonzeros of the constraint matrix of z = (u, δ, t): rows CLF, barriers, |u|, box.

    The CLF and barrier rows are dense in u and in t (their values change every call), the CLF
    row holds -δ, the box rows are the identity on u. With a gain range (``n_abs`` = m: the
    epigraph variables t ≥ |u|, module docstring) the rows t - u ≥ 0 and t + u ≥ 0 follow the
    barriers, input by input; without one (``n_abs`` = 0) z = (u, δ). OSQP's CSC values are the
    entries of this mask taken column by column (rows ascending); the CasADi terms Function
    returns them in that order.
    """
    rows = 1 + n_bar + 2 * n_abs + (m if box else 0)
    mask = np.zeros((rows, m + 1 + n_abs), dtype=bool)
    mask[: 1 + n_bar, :m] = True
    mask[0, m] = True
    if n_abs:
        mask[: 1 + n_bar, m + 1 :] = True
        k = np.arange(n_abs)
        for r0 in (1 + n_bar + 2 * k, 2 + n_bar + 2 * k):
            mask[r0, k] = True
            mask[r0, m + 1 + k] = True
    if box:
        mask[1 + n_bar + 2 * n_abs + np.arange(m), np.arange(m)] = True
    return mask


def _constant_rows(m: int, n_bar: int, n_abs: int) -> tuple[list[tuple[int, int, float]], int]:
    """The constant entries (row, column, value) of the |u| rows, and the first box row."""
    out = []
    for k in range(n_abs):
        r = 1 + n_bar + 2 * k
        out += [(r, k, -1.0), (r, m + 1 + k, 1.0), (r + 1, k, 1.0), (r + 1, m + 1 + k, 1.0)]
    return out, 1 + n_bar + 2 * n_abs


class _OSQPBackend:
    """The QP in OSQP form, z = (u, δ[, t]): min ½ zᵀ P z + qᵀz s.t. l ≤ A z ≤ u, set up once.

    Per call only what changes is passed on: the matrix values, the bounds (the CLF row's upper
    and the barrier rows' lower bound; infinities are stored as ±OSQP_INFTY, as OSQP clips them)
    and the linear term only when u_esc changed. The calls go to the solver object of OSQP's
    Python interface (its ``update``/``solve`` wrappers re-clip the bounds, cache data for
    derivatives and copy every info field on each call); without it, to the interface.
    ``n_abs`` epigraph variables t ≥ |u| (a declared gain range) have no cost.
    """

    def __init__(self, m: int, n_bar: int, relax: float, u_max: np.ndarray | None, n_abs: int = 0):
        import osqp

        self.m, self.J, self.n_abs = m, n_bar, n_abs
        self.status_ok = frozenset(
            int(v) for v in (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE)
        )
        P = sp.diags(np.r_[np.full(m, 2.0), 2.0 * relax, np.zeros(n_abs)]).tocsc()
        mask = _constraint_pattern(m, n_bar, u_max is not None, n_abs)
        rows = mask.shape[0]
        self.A = sp.csc_matrix(mask.astype(float))
        self.A.sort_indices()
        self._cols = np.repeat(np.arange(mask.shape[1]), np.diff(self.A.indptr))
        self._rows = self.A.indices.copy()
        self.dense = np.zeros(mask.shape)
        self.dense[0, m] = -1.0
        self.solver = osqp.OSQP()
        self.native_s = math.nan  # OSQP's own time of the last solve [s]
        self.inf = float(self.solver.constant("OSQP_INFTY"))
        self.l = np.full(rows, -self.inf)
        self.u = np.full(rows, self.inf)
        self.q = np.zeros(mask.shape[1])
        self._q_zero = True  # the linear term currently set is 0 (no u_esc)
        const, box0 = _constant_rows(m, n_bar, n_abs)
        for r, c, v in const:
            self.dense[r, c] = v
        self.l[1 + n_bar : box0] = 0.0  # t ∓ u ≥ 0
        if u_max is not None:
            self.dense[box0 + np.arange(m), np.arange(m)] = 1.0
            self.l[box0:], self.u[box0:] = -u_max, u_max
        self.A.data = self.dense[self._rows, self._cols]
        self.solver.setup(
            P,
            self.q,
            self.A,
            self.l,
            self.u,
            verbose=False,
            polishing=False,  # OSQP 1.x prints "Polishing not needed" even when not verbose (osqp#785)
            warm_starting=True,
            eps_abs=1e-9,
            eps_rel=1e-9,
            max_iter=20000,
        )
        ext = getattr(self.solver, "_solver", None)
        needed = ("update_data_vec", "update_data_mat", "solve", "info", "solution")
        self._ext = ext if ext is not None and all(hasattr(ext, k) for k in needed) else None

    def _matrix_values(self, terms: QPTerms) -> np.ndarray:
        if terms.a_csc is not None:
            return terms.a_csc
        m, J = self.m, self.J
        self.dense[0, :m] = terms.a_v
        self.dense[1 : 1 + J, :m] = terms.a_h
        if self.n_abs:
            self.dense[0, m + 1 :] = terms.c_v
            self.dense[1 : 1 + J, m + 1 :] = terms.c_h
        return self.dense[self._rows, self._cols]

    def solve(self, terms: QPTerms, *, with_clf: bool = True):
        m, J = self.m, self.J
        self.u[0] = terms.b_v if with_clf else self.inf
        self.l[1 : 1 + J] = terms.b_h
        ax = self._matrix_values(terms)
        q = None
        if terms.u_esc is not None:
            self.q[:m] = -2.0 * terms.u_esc
            q, self._q_zero = self.q, False
        elif not self._q_zero:
            self.q[:m] = 0.0
            q, self._q_zero = self.q, True
        ext = self._ext
        if ext is not None:
            ext.update_data_vec(q=q, l=self.l, u=self.u)
            ext.update_data_mat(P_x=None, P_i=None, A_x=ax, A_i=None)
            ext.solve()
            info = ext.info
            x = ext.solution.x
        else:
            self.solver.update(Ax=ax, l=self.l, u=self.u, **({} if q is None else {"q": q}))
            res = self.solver.solve(raise_error=False)
            info, x = res.info, res.x
        ok = int(info.status_val) in self.status_ok and all(map(math.isfinite, x.tolist()))
        sol = (x[:m], max(float(x[m]), 0.0) if with_clf else 0.0) if ok else None
        # OSQP's own timers of this call (the setup, once, is not a decision's work).
        self.native_s = float(info.update_time) + float(info.solve_time) + float(info.polish_time)
        return sol, info.status


class _CvxpyBackend:
    """The same QP written with cvxpy Parameters (DPP), compiled once; the readable reference."""

    def __init__(
        self, m: int, n_bar: int, relax: float, u_max: np.ndarray | None, solver: str, n_abs: int = 0
    ):
        import cvxpy as cp

        self.cp = cp
        self.solver = solver
        self.native_s = math.nan  # the solver's own time of the last solve [s] (solver_stats)
        # Clarabel's equilibration makes it cycle to its iteration limit on some of these QPs
        # (paper case, nominal: 37 of 4401 closed-loop QPs near a waypoint, every barrier row far
        # from active); the rows are already scaled (the CLF row is normalised, the barriers are
        # distance-like), and without it every QP of that run solves.
        self.options = {"equilibrate_enable": False} if solver == "CLARABEL" else {}
        self.u = cp.Variable(m, name="u")
        self.delta = cp.Variable(name="delta")
        self.a_v = cp.Parameter(m, name="a_V")
        self.b_v = cp.Parameter(name="b_V")
        self.u_esc = cp.Parameter(m, name="u_esc")
        safe = []
        self.a_h = self.b_h = self.c_v = self.c_h = None
        lhs_v = self.a_v @ self.u
        if n_abs:  # the gain range's epigraph variables t ≥ |u| (module docstring)
            t = cp.Variable(n_abs, name="t")
            self.c_v = cp.Parameter(n_abs, name="c_V")
            lhs_v = lhs_v + self.c_v @ t
            safe += [t >= self.u, t >= -self.u]
        if n_bar:
            self.a_h = cp.Parameter((n_bar, m), name="A_h")
            self.b_h = cp.Parameter(n_bar, name="b_h")
            lhs_h = self.a_h @ self.u
            if n_abs:
                self.c_h = cp.Parameter((n_bar, n_abs), name="C_h")
                lhs_h = lhs_h + self.c_h @ t
            safe.append(lhs_h >= self.b_h)
        if u_max is not None:
            safe += [self.u <= u_max, self.u >= -u_max]
        clf = lhs_v - self.delta <= self.b_v
        # ‖u - u_esc‖² = ‖u‖² - 2 u_escᵀu + const: written with the linear term to stay DPP.
        cost = cp.sum_squares(self.u) - 2 * self.u_esc @ self.u
        self.problem = cp.Problem(cp.Minimize(cost + relax * cp.square(self.delta)), [clf, *safe])
        self.safe_problem = cp.Problem(cp.Minimize(cost), safe) if safe else None
        if not self.problem.is_dcp(dpp=True):  # pragma: no cover - guards the formulation above
            raise RuntimeError("CBF-QP: the cvxpy problem is not DPP")

    def solve(self, terms: QPTerms, *, with_clf: bool = True):
        cp = self.cp
        self.a_v.value = terms.a_v
        self.b_v.value = terms.b_v
        self.u_esc.value = np.zeros(self.u.shape[0]) if terms.u_esc is None else terms.u_esc
        if self.c_v is not None:
            self.c_v.value = terms.c_v
        if self.a_h is not None:
            self.a_h.value = terms.a_h
            self.b_h.value = terms.b_h
            if self.c_h is not None:
                self.c_h.value = terms.c_h
        problem = self.problem if with_clf else self.safe_problem
        self.native_s = math.nan
        if problem is None:  # no barrier and no bound: the safe QP is u = u_esc
            self.native_s = 0.0
            return (self.u_esc.value.copy(), 0.0), "trivial"
        with warnings.catch_warnings(record=True) as caught:  # recorded as a failure, never escapes
            warnings.simplefilter("always")
            try:
                problem.solve(solver=self.solver, warm_start=True, **self.options)
            except cp.error.SolverError as exc:
                return None, f"solver error: {str(exc).splitlines()[0]}"
        stats = problem.solver_stats
        if stats is not None and stats.solve_time is not None:
            self.native_s = float(stats.solve_time)
        status = problem.status
        if caught:
            status = f"{status} ({caught[0].category.__name__}: {str(caught[0].message).splitlines()[0]})"
        u = self.u.value
        if problem.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or u is None or caught:
            return None, status
        if not np.all(np.isfinite(u)):
            return None, status
        d = max(float(self.delta.value), 0.0) if with_clf else 0.0
        return (np.asarray(u, dtype=float).copy(), d), status


# --- the controller ------------------------------------------------------------------------------


class CBFQPController:
    """Robust CLF-CBF-QP controller (t, x) -> u on the nominal model; see the module docstring.

    Parameters
    ----------
    spec : Spec
    settings : CBFQPSettings, optional
        Every tunable (defaults: the robust, waypoint-following controller).
    system : ControlAffineSystem, optional
        The model the QP uses (default: the task's nominal model).
    w_max : float, optional
        The disturbance bound w̄ (‖w‖∞ ≤ w̄) the robust terms use; default: the task's stated
        ``disturbance.bound`` (0 for an undisturbed task).
    plan : Plan, optional
        The avoidance plan the waypoints come from (default: ``plan_for(spec)``).
    **overrides
        Fields of :class:`CBFQPSettings` replacing those of ``settings`` (e.g. ``backend="cvxpy"``).
    """

    def __init__(
        self,
        spec: Spec,
        settings: CBFQPSettings | None = None,
        *,
        system: ControlAffineSystem | None = None,
        w_max: float | None = None,
        plan=None,
        **overrides,
    ):
        settings = settings or CBFQPSettings()
        if overrides:
            bad = sorted(set(overrides) - {f.name for f in dataclasses.fields(CBFQPSettings)})
            if bad:
                raise SpecError(
                    f"CBFQPController: unknown setting {bad[0]!r}; expected a CBFQPSettings field"
                )
            settings = dataclasses.replace(settings, **overrides)
        w_max = spec.disturbance.bound if w_max is None else w_max
        _positive("w_max", w_max, allow_zero=True)
        s = self.settings = settings
        self.spec = spec
        self.backend = s.backend
        self.name = f"CBF-QP ({s.backend})"
        self.system = as_task(spec, system).system
        self.w_max = float(w_max)
        t_c = spec.t_c
        self.period = spec.simulation.dt if s.period is None else s.period
        # The time constants and speeds of the task (module docstring, "Time constants scale
        # with the task"): an absolute setting, else the scaled one.
        self.v_c = task_speed(spec)
        T = self.period
        self.alpha = s.alpha if s.alpha is not None else min(s.alpha_tc / t_c, 1.0 / T)
        self.tau = s.tau if s.tau is not None else max(s.tau_tc * t_c, 2.0 * T)
        self.hold_speed = s.hold_speed if s.hold_speed is not None else s.hold_speed_vc * self.v_c
        self.deadlock_delta = (
            s.deadlock_delta if s.deadlock_delta is not None else s.deadlock_delta_vc * self.v_c
        )
        self.observer_time = s.observer_periods * T
        self.lam_min = 1.0 / t_c if s.lam_min is None else s.lam_min
        self.P, self.x_star = clf_matrix(spec, self.system)
        self.u_ref = max(float(np.linalg.norm(self.x_star - spec.x0_array)) / t_c, 1e-6)
        self.deadlock_hold = 0.025 * t_c if s.deadlock_hold is None else s.deadlock_hold
        self.escape_speed = 2.0 * self.u_ref + self.w_max if s.escape_speed is None else s.escape_speed
        self.escape_time = 0.25 * t_c if s.escape_time is None else s.escape_time
        # The input-gain range the rows hold over (the model's declared one; nominal: (1, 1)) and
        # the number of epigraph variables t ≥ |u| its rows need (0 for an exactly known gain).
        self.gain_range = tuple(map(float, self.system.gain_range)) if s.gain_robust else (1.0, 1.0)

        # Model terms first (m, g's norm for the hold speed), then the covers.
        self._terms_fn = None
        self._worst_fn = None
        self.m = self._input_dim()
        self.n_abs = self.m if self.gain_range[0] < self.gain_range[1] else 0
        self.u_max = None if s.u_max is None else np.full(self.m, float(s.u_max))
        base_margin = spec.tube.d_u if s.margin is None else s.margin
        self.hold_v = self._hold_speed_bound()
        self.hold_extra = (self.hold_v + self.w_max) * self.period if s.hold_margin else 0.0
        self.barriers = obstacle_barriers(spec, margin=base_margin + self.hold_extra, p=s.p)
        self.pos = list(position_dims(spec, self.barriers))
        self.plan = None
        self.plan_note = ""
        self.waypoints: tuple[Waypoint, ...] = self._waypoints(plan)
        self._wp_pos = [[float(w.x[i]) for i in self.pos] for w in self.waypoints]
        self._target_lo, self._target_hi = list(spec.target.lo), list(spec.target.hi)
        self._terms_fn = self._build_terms()
        self._step_fn = self._build_step() if s.observer else None
        J = len(self.barriers)
        if s.backend == "osqp":
            self._qp = _OSQPBackend(self.m, J, s.relax_weight, self.u_max, self.n_abs)
        else:
            self._qp = _CvxpyBackend(self.m, J, s.relax_weight, self.u_max, s.cvxpy_solver, self.n_abs)
        self.reset()

    # --- construction helpers --------------------------------------------------------------

    def _input_dim(self) -> int:
        x = ca.SX.sym("x", self.spec.n)
        return int(self.system.g(x).shape[1])

    def _hold_speed_bound(self) -> float:
        """v̄, the bound of ‖g u‖∞ of the hold margin (v̄ + w̄) T, the ∞-norm distance the state can
        move during one hold (module docstring): the box's u_max ‖g‖∞ if a box is given, else
        ``hold_speed``; times the gain range's upper end."""
        if self.settings.u_max is not None:
            # ‖g u‖∞ ≤ ‖g‖∞ u_max for |u_i| ≤ u_max; ‖g‖∞ (max row sum) sampled at the target centre
            # and maximised over headings for state-dependent g (rotations: ‖R‖∞ ≤ √2).
            x = ca.SX.sym("x", self.spec.n)
            G = ca.Function("g", [x], [self.system.g(x)])
            probes = [self.x_star.copy()]
            rng = np.random.default_rng(0)
            lo = np.maximum(self.system.region_lo, -np.pi)
            hi = np.minimum(self.system.region_hi, np.pi)
            for _ in range(64):
                probes.append(np.where(np.isfinite(lo) & np.isfinite(hi), rng.uniform(lo, hi), self.x_star))
            g_inf = max(float(np.abs(G(pt).full()).sum(axis=1).max()) for pt in probes)
            v = g_inf * float(self.settings.u_max)
        else:
            v = self.hold_speed
        # The plant's gain may be up to the range's upper end (‖g diag(s) u‖∞ ≤ s_hi ‖g u‖∞).
        v = v * self.gain_range[1] if self.gain_range[1] > 1.0 else v
        return v

    def _waypoints(self, plan) -> tuple[Waypoint, ...]:
        target = Waypoint(np.asarray(self.x_star, float).copy(), float(self.spec.t_c), "target")
        if self.settings.waypoints == "none" or not self.spec.unsafe:
            return self._reserve((target,))
        if plan is None:
            from stt_sym.synthesis.routes import plan_for

            try:
                plan = plan_for(self.spec)
            except PlanError as exc:
                self.plan_note = f"no plan ({str(exc).splitlines()[0]}): target only"
                return (target,)
        self.plan = plan
        s = self.settings
        clear = obstacle_barriers(
            self.spec,
            margin=(self.spec.tube.d_u if s.margin is None else s.margin)
            + self.hold_extra
            + s.waypoint_clearance
            + s.barrier_robust * self.w_max / self.alpha,  # the robust barrier's worst-case stand-off
            p=s.p,
        )
        return self._reserve(plan_waypoints(self.spec, plan, covers=clear, deadlines=s.deadlines))

    def _reserve(self, waypoints: tuple[Waypoint, ...]) -> tuple[Waypoint, ...]:
        """Every leg's deadline times ``arrival``: each leg keeps 1 - arrival of its time in reserve."""
        a = self.settings.arrival
        if a == 1.0:
            return waypoints
        return tuple(dataclasses.replace(w, deadline=a * w.deadline) for w in waypoints)

    def _build_terms(self) -> ca.Function:
        """One CasADi Function (x, x_g, t, d̂) -> every QP datum but the rate λ(t), as one dense column.

        Segments (``self._split``): V, the position distance to x_g, ‖L_g V‖ (the rows' scale,
        at least _TINY), L_f V, the CLF's disturbance term D_V; the normalised CLF rows A_V (one
        per gain corner); A_h = ∂h/∂x g diag(s) (one row per barrier and corner), b_h = -α h -
        L_f h - ∂h/∂t - D_h, h, the barriers' margins -D_h, ∂h/∂x, f, g (matrices row-major) and
        the constraint matrix's values in the OSQP backend's column order
        (:func:`_constraint_pattern`). Without the observer D_V = σ(V) κ_V ‖∂V/∂x‖₁ w̄ and D_h =
        -κ_h ‖∂h/∂x‖₁ w̄ (the worst cases over ‖w‖∞ ≤ w̄); with it, module docstring. Evaluated
        into preallocated arrays through CasADi's buffer interface: no DM conversion per call.
        """
        s = self.settings
        n, m = self.spec.n, self.m
        x = ca.SX.sym("x", n)
        xg = ca.SX.sym("x_g", n)
        t = ca.SX.sym("t")
        d = ca.SX.sym("d_hat", n)
        f = self.system.f(x)
        g = self.system.g(x)
        if isinstance(g, ca.DM):
            g = ca.SX(g)
        if isinstance(f, ca.DM):
            f = ca.SX(f)
        e = x - xg
        V = ca.mtimes([e.T, ca.DM(self.P), e])
        dV = ca.jacobian(V, x)
        hs = [b.expr(x, t) for b in self.barriers]  # a moving obstacle's barrier depends on t
        J = len(hs)
        h = ca.vertcat(*hs) if hs else ca.SX(0, 1)
        dh = ca.jacobian(h, x) if hs else ca.SX(0, n)
        dh_dt = ca.jacobian(h, t) if hs else ca.SX(0, 1)
        a_v = ca.mtimes(dV, g)
        scale = ca.fmax(ca.norm_2(a_v), _TINY)
        a_vn = a_v / scale
        sigma = ca.fmin(1.0, ca.sqrt(ca.fmax(V, 0.0)) / s.clf_layer)
        a_h = ca.mtimes(dh, g)
        if s.observer:
            # w is in W = {‖w‖∞ ≤ w̄} and, trusted, within ρ of d̂ clipped to W: the box
            # B = W ∩ [d̂_W ± ρ] (module docstring, "Disturbance observer").
            w_b, rho = self.w_max, s.observer_error * self.w_max
            d_w = ca.fmin(ca.fmax(d, -w_b), w_b)
            lo, hi = ca.fmax(-w_b, d_w - rho), ca.fmin(w_b, d_w + rho)
            ce_v = ca.mtimes(dV, d)  # the CLF: certainty equivalence on d̂ itself
            worst_v = ca.sum1(ca.fmax(dV.T * lo, dV.T * hi))  # max over B of ∂V/∂x · w
            robust_v = ce_v + sigma * s.clf_robust * (worst_v - ce_v)
            if hs:
                ce_h = ca.mtimes(dh, d_w)
                worst_h = ca.sum2(ca.fmin(dh * ca.repmat(lo.T, J, 1), dh * ca.repmat(hi.T, J, 1)))
                robust_h = -(ce_h - s.barrier_robust * (ce_h - worst_h))
            else:
                robust_h = ca.SX(0, 1)
        else:
            robust_v = sigma * s.clf_robust * ca.sum2(ca.fabs(dV)) * self.w_max
            robust_h = s.barrier_robust * ca.sum2(ca.fabs(dh)) * self.w_max if hs else ca.SX(0, 1)
        # ḣ = ∂h/∂x (f + g u) + ∂h/∂t ≥ -α h + margin: the obstacle's own motion enters as ∂h/∂t.
        b_h = -self.alpha * h - ca.mtimes(dh, f) - dh_dt + robust_h
        dist = ca.norm_2(e[self.pos])

        # Over the gain range s ∈ [lo, hi]^m (module docstring): min_s Σ_k s_k c_k = s̄ c_k - r |c_k|
        # for c_k = (L_g h)_k u_k, |c_k| ≤ |(L_g h)_k| t_k with t ≥ |u|: rows at s̄ plus r |row| t.
        lo_s, hi_s = self.gain_range
        M = self.n_abs
        s_bar, r_s = 0.5 * (lo_s + hi_s), 0.5 * (hi_s - lo_s)
        if M:
            c_v = r_s * ca.fabs(a_vn)
            c_h = -r_s * ca.fabs(a_h) if hs else ca.SX(0, m)
        else:
            c_v, c_h = ca.SX(1, 0), ca.SX(J, 0)
        if (lo_s, hi_s) != (1.0, 1.0):
            a_vn, a_h = s_bar * a_vn, s_bar * a_h

        # The constraint matrix with its values, then its structural nonzeros column by column.
        mask = _constraint_pattern(m, J, self.u_max is not None, M)
        full = [[0.0] * mask.shape[1] for _ in range(mask.shape[0])]
        for k in range(m):
            full[0][k] = a_vn[k]
            for j in range(J):
                full[1 + j][k] = a_h[j, k]
        for k in range(M):
            full[0][m + 1 + k] = c_v[k]
            for j in range(J):
                full[1 + j][m + 1 + k] = c_h[j, k]
        const, box0 = _constant_rows(m, J, M)
        for r, c, val in const:
            full[r][c] = val
        if self.u_max is not None:
            for k in range(m):
                full[box0 + k][k] = 1.0
        full[0][m] = -1.0
        csc = [full[r][c] for c in range(mask.shape[1]) for r in np.flatnonzero(mask[:, c])]
        parts = [
            V,
            dist,
            scale,
            ca.mtimes(dV, f),
            robust_v,
            a_vn.T,
            ca.vec(a_h.T),
            b_h,
            h,
            robust_h,
            ca.vec(dh.T),
            f,
            ca.vec(g.T),
            ca.vertcat(*csc),
            c_v.T,
            ca.vec(c_h.T),
        ]
        sizes = [1, 1, 1, 1, 1, m, J * m, J, J, J, J * n, n, n * m, len(csc), M, J * M]
        self._split = tuple(int(c) for c in np.cumsum([0, *sizes]))
        out = ca.densify(ca.vertcat(*parts))
        fn = ca.Function("cbf_qp_terms", [x, xg, t, d], [out], ["x", "x_g", "t", "d_hat"], ["terms"])
        self._x_in = np.zeros(n)
        self._xg_in = np.zeros(n)
        self._t_in = np.zeros(1)
        self.d_hat = np.zeros(n)  # the observer's estimate (stays 0 without it)
        self._out = np.zeros(int(self._split[-1]))
        buf, self._eval = fn.buffer()
        buf.set_arg(0, memoryview(self._x_in))
        buf.set_arg(1, memoryview(self._xg_in))
        buf.set_arg(2, memoryview(self._t_in))
        buf.set_arg(3, memoryview(self.d_hat))
        buf.set_res(0, memoryview(self._out))
        self._buffer = buf  # keeps the bound arrays' buffer alive
        return fn

    def _build_step(self) -> ca.Function:
        """(x, u, Δt) -> the model's state after holding u for Δt (RK4, 4 steps; the input gain at
        the centre s̄ of the declared range, as in the rows): the observer's prediction, whose miss
        is the lumped disturbance of the hold."""
        n = self.spec.n
        x, u, dt = ca.SX.sym("x", n), ca.SX.sym("u", self.m), ca.SX.sym("dt")
        s_bar = 0.5 * (self.gain_range[0] + self.gain_range[1])

        def rhs(z):
            return self.system.f(z) + s_bar * ca.mtimes(self.system.g(z), u)

        z, hstep = x, dt / 4
        for _ in range(4):
            k1 = rhs(z)
            k2 = rhs(z + 0.5 * hstep * k1)
            k3 = rhs(z + 0.5 * hstep * k2)
            k4 = rhs(z + hstep * k3)
            z = z + hstep / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return ca.Function("cbf_qp_step", [x, u, dt], [z])

    # --- QP data ---------------------------------------------------------------------------

    @property
    def relax_weight(self) -> float:
        return self.settings.relax_weight

    def goal(self, leg: int | None = None) -> Waypoint:
        return self.waypoints[self.leg if leg is None else leg]

    def clf_rate(self, t: float, V: float, *, leg: int | None = None, dist: float | None = None) -> float:
        """λ(t, V) of the leg (module docstring); the last leg uses V_aim = ``v_aim``."""
        s = self.settings
        if s.rate is not None:
            return s.rate
        leg = len(self.waypoints) - 1 if leg is None else leg
        t_go = max(self.waypoints[leg].deadline - t, self.tau)
        if V <= 0:
            return self.lam_min
        if leg == len(self.waypoints) - 1 or dist is None:
            ratio = math.sqrt(s.v_aim / V)
        else:
            ratio = 0.5 * s.waypoint_radius / max(dist, _TINY)
        return max(2.0 * max(0.0, 1.0 - ratio) / t_go, self.lam_min)

    def terms(self, t: float, x: np.ndarray, *, leg: int | None = None, u_esc=None) -> QPTerms:
        """The QP data at (t, x) for the current (or a given) leg."""
        leg = self.leg if leg is None else leg
        wp = self.waypoints[leg]
        n, m, J = self.spec.n, self.m, len(self.barriers)
        M = self.n_abs
        self._x_in[:] = x
        self._xg_in[:] = wp.x
        self._t_in[0] = t
        self._eval()
        v = self._out.copy()  # the returned views outlive the next evaluation
        k = self._split
        V, dist, scale, lf_v, robust_v = v[:5].tolist()
        lam = self.clf_rate(t, V, leg=leg, dist=dist)
        return QPTerms(
            a_v=v[k[5] : k[6]],
            b_v=(-lam * V - lf_v - robust_v) / scale,
            a_h=v[k[6] : k[7]].reshape(J, m),
            b_h=v[k[7] : k[8]],
            V=V,
            lam=lam,
            h=v[k[8] : k[9]],
            dh=v[k[10] : k[11]].reshape(J, n),
            xdot_free=v[k[11] : k[12]],
            g=v[k[12] : k[13]].reshape(n, m),
            robust_h=v[k[9] : k[10]],
            robust_v=robust_v,
            u_esc=u_esc,
            dist=dist,
            a_csc=v[k[13] : k[14]],
            c_v=v[k[14] : k[15]],
            c_h=v[k[15] : k[16]].reshape(J, M),
        )

    # --- the worst-case disturbance for this method (stt_sym.task.disturbances.Worst) --------

    def worst_push(self, t, x):
        """The CBF-QP's hardest push, as a CasADi expression of symbolic t and x: down the gradient
        of its nearest barrier where that barrier's row can bind, against its CLF elsewhere.

        j* is the barrier with the smallest h_j(t, x) (the QP's own covers with their margins, a
        moving obstacle's at its position at t). Its row ∂h(f + g u) + ∂h/∂t ≥ −α h + κ_h ‖∂h‖₁ w̄
        can bind for some input of the hold margin's speed (‖g u‖∞ ≤ v̄) only where

            β = α h + ∂h/∂t + ∂h·f − (v̄ + κ_h w̄) ‖∂h/∂x‖₁ < 0;

        there v = −∂h_{j*}/∂x, and w = w̄ sign(v) is the w that lowers h fastest (ḣ falls by
        w̄ ‖∂h‖₁, the whole margin the robust row budgets). Elsewhere no barrier row can bind and
        v = +∂V/∂x = 2 P (x − x_g(t)), the w that raises V fastest (the robust CLF's worst case),
        with x_g(t) the goal of the leg the controller is on at t at the latest (the waypoint
        schedule; legs are switched at their deadlines, or earlier within the switching radius).
        Finite everywhere: h's root is offset (:mod:`comparisons.obstacles`) and nothing divides.
        Built once on symbols and called on t, x (expressions too: an integrator's stages)."""
        if self._worst_fn is None:
            ts, xs = ca.SX.sym("t"), ca.SX.sym("x", self.spec.n)
            self._worst_fn = ca.Function("cbf_qp_worst_push", [ts, xs], [self._worst_push(ts, xs)])
        return self._worst_fn(t, x)

    def _worst_push(self, t: ca.SX, x: ca.SX) -> ca.SX:
        n = self.spec.n
        s = self.settings
        goal = ca.DM(np.asarray(self.waypoints[0].x, dtype=float))
        passed = -math.inf
        for a, b in zip(self.waypoints[:-1], self.waypoints[1:]):
            passed = max(passed, float(a.deadline))  # the controller leaves a leg by its deadline
            goal = goal + ca.if_else(t >= passed, 1.0, 0.0) * ca.DM(np.asarray(b.x - a.x, dtype=float))
        away = 2.0 * ca.mtimes(ca.DM(self.P), x - goal)  # ∂V/∂x
        if not self.barriers:
            return away
        f = self.system.f(x)
        f = ca.DM.zeros(n, 1) + f
        rows = []
        for bar in self.barriers:
            h = bar.expr(x, t)
            dh = ca.gradient(h, x)
            beta = (
                self.alpha * h
                + ca.jacobian(h, t)
                + ca.dot(dh, f)
                - (self.hold_v + s.barrier_robust * self.w_max) * ca.sum1(ca.fabs(dh))
            )
            rows.append((h, dh, beta))
        _best_h, best_dh, best_beta = nearest_row(rows)
        return ca.if_else(best_beta < 0, -best_dh, away)

    def worst_key(self) -> tuple:
        """The push's numbers: the covers, the CLF, the leg schedule, the binding level's constants."""
        covers = tuple(
            (b.name, b.dims, b.center.tobytes(), b.axes.tobytes(), float(b.p), b.obstacle)
            for b in self.barriers
        )
        legs = tuple((np.asarray(w.x, dtype=float).tobytes(), float(w.deadline)) for w in self.waypoints)
        constants = (self.alpha, self.hold_v, self.settings.barrier_robust, self.w_max)
        return (
            "cbf-qp barrier level set, else its CLF",
            self.system,
            covers,
            legs,
            self.P.tobytes(),
            constants,
        )

    # --- the loop --------------------------------------------------------------------------

    def reset(self) -> None:
        self.calls = 0
        self.qp_failures = 0
        self.safe_failures = 0
        self.first_failure: tuple[float, str] | None = None
        self.stalls: list[Stall] = []
        self.escapes: list[Escape] = []
        self.decisions: list[Decision] = []
        self.switches: list[tuple[float, int, str]] = []
        self.leg = 0
        self.last: dict = {}
        self.max_delta = 0.0
        self.min_h = math.inf  # smallest barrier value h_j(t_k, x_k) over the run's ticks
        self._ref = None  # (t, distance) of the last progress on the current leg
        self._escape: Escape | None = None
        self._t_last = -np.inf
        self.qp_time = math.nan
        self.d_hat[:] = 0.0  # the observer forgets its estimate (an array the terms Function reads)
        self.max_d_hat = 0.0  # largest ‖d̂‖∞ of the run
        self._held: tuple[float, np.ndarray, np.ndarray] | None = None  # (t, x, u) of the last call

    def solve(self, terms: QPTerms, *, with_clf: bool = True) -> tuple[np.ndarray, float, str]:
        """(u, δ, how) for given QP data: how ∈ {"qp", "escape", "safe", "bound", "zero"}.

        ``with_clf=False`` (during an escape) solves the safe QP min ‖u - u_esc‖² subject to the
        barriers and the box only; "safe", "bound" and "zero" are the fallbacks of a failed QP.
        """
        sol, status = self._qp.solve(terms, with_clf=with_clf)
        self.qp_time = self._qp.native_s
        if sol is not None:
            return sol[0], sol[1], "qp" if with_clf else "escape"
        self.qp_failures += 1
        if self.first_failure is None:
            self.first_failure = (float(self.last.get("t", np.nan)), str(status))
        if with_clf:  # the fallback: the safe QP (its solver time counts too)
            sol, status = self._qp.solve(terms, with_clf=False)
            self.qp_time += self._qp.native_s
        else:
            sol = None
        if sol is not None:
            return sol[0], 0.0, "safe"
        self.safe_failures += 1
        if self.u_max is not None and terms.h.size:
            # The box vertex that most increases the most violated barrier row.
            j = int(np.argmin(terms.a_h @ np.zeros(self.m) - terms.b_h))
            return self.u_max * np.sign(terms.a_h[j]), 0.0, "bound"
        return np.zeros(self.m), 0.0, "zero"

    def _advance_leg(self, t: float, x: list[float]) -> None:
        if self.leg >= len(self.waypoints) - 1:
            return
        xp = [x[i] for i in self.pos]  # x: a list of floats
        while self.leg < len(self.waypoints) - 1:
            wp = self.waypoints[self.leg]
            near = math.dist(xp, self._wp_pos[self.leg]) <= self.settings.waypoint_radius
            if not (near or t >= wp.deadline):
                return
            self.switches.append((float(t), self.leg + 1, "radius" if near else "deadline"))
            self.leg += 1
            self._ref = None

    def __call__(self, t: float, x) -> np.ndarray:
        x = np.asarray(x, dtype=float).reshape(-1)
        t = float(t)
        self.calls += 1
        self.qp_time = math.nan  # the QP solver's own time of this call's solves (set by solve)
        self.last = {"t": t}
        xl = x.tolist()
        if not (math.isfinite(t) and all(map(math.isfinite, xl))):
            self.qp_failures += 1
            self.safe_failures += 1
            if self.first_failure is None:
                self.first_failure = (t, "non-finite state")
            return np.zeros(self.m)
        c0 = time.perf_counter()
        if self._step_fn is not None:
            self._observe(t, x)
        self._advance_leg(t, xl)
        terms = self.terms(t, x)
        if terms.h.size:
            self.min_h = min(self.min_h, float(terms.h.min()))
        escaping = self._escape is not None
        if escaping:
            terms = dataclasses.replace(terms, u_esc=self._escape_input(t, x, terms))
        u, delta, how = self.solve(terms, with_clf=not escaping)
        solve_s = time.perf_counter() - c0
        if delta > self.max_delta:
            self.max_delta = delta
        # Active barrier rows: residual r = A_h u + C_h |u| - b_h <= 1e-6 max(1, |r|), i.e. r <= 1e-6.
        r = terms.barrier_values(u).tolist()
        active = tuple(b.name for b, rj in zip(self.barriers, r) if rj <= 1e-6)
        self.decisions.append(Decision(t, how, active, delta, solve_s, self.leg, escaping, self.qp_time))
        self.last.update(how=how, V=terms.V, lam=terms.lam, delta=delta, solve_s=solve_s, leg=self.leg)
        self._track_deadlock(t, x, delta, terms, self._in_target(xl))
        self._t_last = t
        if self._step_fn is not None:
            self._held = (t, x.copy(), np.asarray(u, dtype=float).copy())
        return u

    def _observe(self, t: float, x: np.ndarray) -> None:
        """d̂ ← d̂ + β (r - d̂), r = (x - x̂)/Δt the miss of the nominal model's prediction x̂ of
        the last hold (its input held from the last call's state), β = 1 - exp(-Δt/T_d)."""
        if self._held is None:
            return
        t0, x0, u0 = self._held
        dt = t - t0
        if not dt > 0:
            return
        pred = np.asarray(self._step_fn(x0, u0, dt)).reshape(-1)
        r = (x - pred) / dt
        if not np.all(np.isfinite(r)):
            return
        self.d_hat += (1.0 - math.exp(-dt / self.observer_time)) * (r - self.d_hat)
        self.max_d_hat = max(self.max_d_hat, float(np.abs(self.d_hat).max()))

    # --- deadlock detection and escape ------------------------------------------------------

    def _in_target(self, x: list[float]) -> bool:
        return all(a <= v <= b for a, v, b in zip(self._target_lo, x, self._target_hi))

    def _track_deadlock(self, t: float, x: np.ndarray, delta: float, terms: QPTerms, in_target: bool) -> None:
        s = self.settings
        goal = self.waypoints[self.leg].x
        dist = terms.dist  # to the current leg's goal: terms are computed after the leg switch
        stalled = bool(self.stalls) and self.stalls[-1].end is None
        progress = self._ref is None or dist < self._ref[1] - s.deadlock_progress or in_target
        if progress:
            self._ref = (t, dist)
            if stalled:
                self.stalls[-1].end = t
        esc = self._escape
        if esc is not None:
            j = next(k for k, b in enumerate(self.barriers) if b.name == esc.obstacle)
            # Done once the straight line to the goal no longer points into the barrier's level
            # set (the CLF's pull is no longer blocked by it), in T, or after escape_time.
            clear = float((goal - x) @ terms.dh[j]) >= 0.0
            if clear or in_target or t - esc.start >= self.escape_time:
                self._end_escape(t)
                self._ref = (t, dist)  # a fresh window before the next detection
            return
        if progress or stalled:
            return
        if t - self._ref[0] >= self.deadlock_hold and delta > self.deadlock_delta:
            j = int(np.argmin(terms.h)) if terms.h.size else None
            name = self.barriers[j].name if j is not None else None
            self.stalls.append(Stall(self._ref[0], None, x.copy(), name))
            if s.escape and j is not None:
                d = self._escape_direction(x, j, terms)
                self._escape = Escape(t, None, name, d)
                self.escapes.append(self._escape)

    def _end_escape(self, t: float) -> None:
        self._escape.end = t
        self._escape = None

    def _escape_direction(self, x: np.ndarray, j: int, terms: QPTerms) -> np.ndarray:
        """Unit tangent (full state, zero off the barrier's dims) of barrier j's level set at x."""
        bar = self.barriers[j]
        dims = list(bar.dims)
        normal = terms.dh[j][dims]
        nrm = float(np.linalg.norm(normal))
        normal = normal / nrm if nrm > _TINY else np.eye(len(dims))[0]
        want = None
        if self.plan is not None:
            k = int(bar.name[1:]) - 1
            for d in self.plan.detours:
                if k in d.obstacles and d.dim in dims:
                    want = np.zeros(len(dims))
                    want[dims.index(d.dim)] = 1.0 if d.side == "L" else -1.0
                    break
        if want is None:
            want = (self.goal().x - x)[dims]
        tangent = want - float(want @ normal) * normal
        if np.linalg.norm(tangent) < 0.1 * max(float(np.linalg.norm(want)), _TINY):
            axis = np.zeros(len(dims))
            axis[int(np.argmin(np.abs(normal)))] = 1.0  # the axis most tangent to the level set
            tangent = axis - float(axis @ normal) * normal
        out = np.zeros(self.spec.n)
        out[dims] = tangent / max(float(np.linalg.norm(tangent)), _TINY)
        return out

    def _escape_input(self, t: float, x: np.ndarray, terms: QPTerms | None = None) -> np.ndarray:
        """u_esc = g⁺ v_esc, v_esc along the current tangent on the side chosen at the stall."""
        terms = self.terms(t, x) if terms is None else terms
        j = self.barriers.index(next(b for b in self.barriers if b.name == self._escape.obstacle))
        d = self._escape_direction(x, j, terms)
        if float(d @ self._escape.direction) < 0:  # keep turning the same way round the obstacle
            d = -d
        self._escape.direction = d
        return np.linalg.lstsq(terms.g, self.escape_speed * d - terms.xdot_free, rcond=None)[0]

    # --- outcome ---------------------------------------------------------------------------

    @property
    def stalled(self) -> bool:
        """True if a stall was detected at least once (see ``stalls``)."""
        return bool(self.stalls)

    @property
    def deadlocked(self) -> bool:
        """True if the run ended stalled: a deadlock that no escape released."""
        return bool(self.stalls) and self.stalls[-1].end is None

    @property
    def deadlock_time(self) -> float | None:
        """Start of the first stall (None if none)."""
        return self.stalls[0].start if self.stalls else None

    @property
    def deadlock_released(self) -> bool:
        """True if every stall ended (the robot moved on); False if stuck at the end or never stalled."""
        return bool(self.stalls) and self.stalls[-1].end is not None

    @property
    def outcome(self) -> str:
        """ "deadlock" (stuck at the end of the run), "stalled" (a deadlock the robot later left),
        "qp-failure" (some QP needed a fallback) or "ok" — from the controller's own view."""
        if self.stalls:
            return "stalled" if self.deadlock_released else "deadlock"
        return "qp-failure" if self.qp_failures else "ok"

    def solve_times(self) -> np.ndarray:
        """Compute time [s] of every decision (QP data + QP + bookkeeping)."""
        return np.array([d.solve_time for d in self.decisions])

    def notes(self) -> list[str]:
        s = self.settings
        out = [
            f"{self.name}: {self.calls} QPs, {self.qp_failures} failed (fell back to the safe QP), "
            f"{self.safe_failures} fell back to a bound vertex or u = 0; "
            f"max relaxation δ = {self.max_delta:.3g}",
            f"settings: α={self.alpha:.3g}, p={s.p}, w̄={self.w_max:g} (κ_h={s.barrier_robust:g}, "
            f"κ_V={s.clf_robust:g}, layer φ={s.clf_layer:g}), hold margin {self.hold_extra:.3g} m "
            f"(T={self.period:g} s), u_max={s.u_max}, waypoints={s.waypoints} ({len(self.waypoints) - 1} "
            f"before the target, deadlines {s.deadlines} × {s.arrival:g}, radius {s.waypoint_radius:g} m)",
            f"time constants: τ={self.tau:.3g} s, α t_c={self.alpha * self.spec.t_c:.3g}, "
            f"v̄={self.hold_speed:.3g} m/s (v_c={self.v_c:.3g} m/s); gain range "
            + (
                "nominal"
                if self.gain_range == (1.0, 1.0)
                else f"[{self.gain_range[0]:g}, {self.gain_range[1]:g}] (rows at its centre, t ≥ |u|)"
            )
            + (
                f"; observer T_d={self.observer_time:.3g} s, max |d̂|={self.max_d_hat:.3g}"
                if s.observer
                else "; no observer"
            ),
        ]
        if self.plan_note:
            out.append(self.plan_note)
        if self.switches:
            out.append(
                "waypoint switches: "
                + ", ".join(f"t={t:.2f} s → leg {k} ({why})" for t, k, why in self.switches)
            )
        if self.first_failure is not None:
            out.append(f"first QP failure at t={self.first_failure[0]:.2f} s: {self.first_failure[1]}")
        for st in self.stalls:
            xs = ", ".join(f"{v:.3f}" for v in st.state)
            end = "not released by the end of the run" if st.end is None else f"released at t={st.end:.2f} s"
            out.append(
                f"deadlock: stalled (no progress by {s.deadlock_progress:g} m toward the goal for >= "
                f"{self.deadlock_hold:g} s with the CLF relaxed) from t={st.start:.2f} s at x=({xs}) against "
                f"{st.obstacle}; {end}"
            )
        for esc in self.escapes:
            end = "still active at the end" if esc.end is None else f"until t={esc.end:.2f} s"
            out.append(
                f"deadlock escape: tangential {self.escape_speed:.3g} m/s around {esc.obstacle} from "
                f"t={esc.start:.2f} s {end}"
            )
        if not self.stalls:
            out.append("deadlock: none detected")
        return out


# --- the CBF-QP study ----------------------------------------------------------------------------


def _without_solve_lists(tuning: dict) -> dict:
    """The tuning result with each run's per-QP time lists left out (kept: the summaries)."""
    out = dict(tuning)
    out["configurations"] = [
        {
            **row,
            "per_seed": [
                {k: v for k, v in r.items() if k not in ("solve_ms", "solve_cpu_ms")} for r in row["per_seed"]
            ],
        }
        for row in tuning["configurations"]
    ]
    return out


def main(argv=None) -> None:
    """Tune on seeds 100–104 and evaluate on seeds 0–19 at 50 Hz and 10 Hz; write one JSON file.

    The search and the evaluation are :func:`comparisons.tuning.tune` and
    :func:`comparisons.tuning.evaluate` with :data:`comparisons.tuning.CBF_GRID` (the budget and
    the sampled-data loop of every baseline); then ablations at 50 Hz and the nominal runs.
    """
    import argparse
    import json
    from pathlib import Path

    from comparisons.tuning import CBF_GRID, cbf_factory, evaluate, tune
    from stt_sym import builtin_spec_path, load_spec
    from stt_sym.sim.simulate import simulate

    ap = argparse.ArgumentParser(
        prog="python -m comparisons.cbf_qp", description=main.__doc__.splitlines()[0]
    )
    ap.add_argument("--out", default="comparisons/results/cbf_qp_study.json")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--eval-seeds", type=int, default=20)
    args = ap.parse_args(argv)
    spec = load_spec(builtin_spec_path("paper_case"))
    seeds = range(args.eval_seeds)
    out = {"task": spec.name, "bound": 1.0, "grid": CBF_GRID, "rates": {}}

    def summary(ev: dict) -> str:
        return json.dumps({k: v for k, v in ev.items() if k not in ("settings", "seeds")})

    for period in (0.02, 0.1):
        tuned = tune(cbf_factory, CBF_GRID, spec=spec, bound=1.0, period=period, workers=args.workers)
        ev = evaluate(cbf_factory, tuned.best, seeds, spec, bound=1.0, period=period, workers=args.workers)
        out["rates"][f"{1 / period:g} Hz"] = {
            "tuning": _without_solve_lists(tuned.to_dict()),
            "evaluation": ev,
        }
        print(f"{1 / period:g} Hz: chosen {tuned.best}; {summary(ev)}", flush=True)
    # Ablations at 50 Hz, with the chosen values: what the robust terms and the waypoints buy.
    chosen = out["rates"]["50 Hz"]["tuning"]["best"]
    ablations = {
        "plain CBF and CLF (κ_h = κ_V = 0)": {**chosen, "barrier_robust": 0.0, "clf_robust": 0.0},
        "robust, no waypoints": {**chosen, "waypoints": "none"},
        "robust, no escape": {**chosen, "escape": False},
    }
    out["ablations_50Hz"] = {}
    for label, params in ablations.items():
        ev = evaluate(cbf_factory, params, seeds, spec, bound=1.0, period=0.02, workers=args.workers)
        out["ablations_50Hz"][label] = ev
        print(f"ablation {label}: {summary(ev)}", flush=True)
    nominal = {}
    for label, params in (("waypoints", {}), ("no waypoints", {"waypoints": "none"})):
        ctrl = CBFQPController(spec, CBFQPSettings(**{**chosen, **params}), w_max=0.0)
        res = simulate(spec, ctrl)
        m = res.metrics
        nominal[label] = {
            "satisfied": m.satisfied,
            "reach_time": m.reach_time,
            "effort_l2": m.effort_l2,
            "peak_u": m.peak_u,
            "min_clearance": m.min_clearance,
            "outcome": ctrl.outcome,
            "notes": list(res.notes),
        }
        print(f"nominal ({label}): {nominal[label]}", flush=True)
    out["nominal"] = nominal
    path = Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=1, default=float))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
