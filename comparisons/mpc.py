"""Robust receding-horizon MPC baseline for the reach-avoid-stay tasks of :mod:`stt_sym`.

Unlike the STT controller, MPC *uses the nominal model* ẋ = f(x) + g(x) u of the task's built-in
system (the task's, :func:`stt_sym.task.task.as_task`) and the stated disturbance bound w̄ (‖w‖∞ ≤ w̄). It is
run the way robust MPC is usually run on a sampled-data plant: a nonlinear program re-solved from
the measured state every ``solve_period`` (10 Hz by default), constraints tightened by the error
tube that an ancillary feedback guarantees, and that feedback applied at every control call in
between (tube MPC).

**The NLP** (built once, re-solved with new parameters), on a fixed non-uniform grid
0 = τ_0 < τ_1 < … < τ_N of prediction times (:func:`prediction_grid`): the first interval is
``first_interval`` (default: the solve period) and the lengths grow geometrically, h_k = h_0 ρ^k,
so that τ_N = ``horizon`` (``None``: t_c, so that from the start the horizon reaches the deadline;
the default is a shorter look-ahead, enough with the route reference below and several times
cheaper per solve). Fine near the start, where the plan is applied; coarse far out, where it only
shapes the cost-to-go.

* multiple shooting; on interval k the input u_k is constant and the model is integrated by
  ``rk4_substeps`` RK4 steps (:func:`stt_sym.task.systems.rk4_states`, the plant's own scheme);
* cost Σ_k h_k (‖x_k − x_ref(t + τ_k)‖²_Q + r ‖u_k‖²) + q_f ‖x_N − x_ref(t + τ_N)‖²_Q + slack
  penalties, with Q = q·diag(``state_weights``) and by default q_f = √(q r)·diag(``state_weights``),
  the exact infinite-horizon cost-to-go of the LQ problem of ẋ = u (the omni robot is a single
  integrator in its body frame and ‖R(x₃) u‖ = ‖u‖). The reference x_ref is the planner's route
  (``reference="tube"``: the centre of the STT closed-form tube re-timed to constant speed,
  reaching the target centre c at ``arrival`` · t_c, then c) — the same route information the STT
  controller gets — or c itself (``reference="target"``, pure regulation). Regulating to c with a
  horizon of a few seconds is the classic way to get stuck in front of a wall (in the paper case the
  robot parks below U² in front of the wall U³, whose far side is 5 m up); tracking the route
  avoids that local minimum without a horizon that spans the whole detour;
* **obstacles**: the one cover of the baselines (:mod:`comparisons.obstacles`), the
  corner-covering superellipse h(x) = ‖(x − m)/a‖_p − 1 ≥ 0, of each box *inflated by the tube
  radius* r(τ) of the row's prediction time τ (the extension e of the covering is recomputed
  for the inflated half-widths, so that the inflated box — every state within r of the planned
  one — is covered; adding r to the axes alone leaves its corners outside) plus
  ``obstacle_margin``. Imposed at every node and, with ``interior_checks``, at every interior RK4
  substep state, so the plan cannot jump over a thin obstacle between two nodes;
* **deadline (time-to-go aware terminal sets)**: every node whose absolute time t + τ_k is ≥ t_c
  must lie in T shrunk by ``target_margin`` (a fraction of T's half-widths) plus r(τ_k). Before
  t_c enters the horizon only the cost pulls x to c; afterwards every node must stay in T;
* the model's validity region (omni: |x₃| < π/2) shrunk by ``region_margin`` + r(τ);
* **per-row slacks**: every state-constraint row (each node and each interior check, each
  obstacle; one per dimension for the target and region boxes, whose two sides cannot both be
  violated) has its own slack s ≥ 0 with penalty ``slack_l1``·s + ``slack_l2``·s². With a slack
  shared by a node and its interior checks, a state pushed inside the margin would make the whole
  interval's violation free up to that depth; with one slack per row every row pays for its own
  violation, so the plan pushes away. The exact L1 penalty keeps s = 0 whenever a feasible plan
  exists and the multipliers stay below ``slack_l1``; the NLP is always feasible (only the
  optional |u_i| ≤ ``u_max`` is hard).

Variables and constraints are laid out in stage order ([x_k, u_k, s_k]; per stage the
gap-closing x_{k+1} = F(x_k, u_k) first, then the stage's path rows), which fatrop's
``structure_detection='auto'`` needs; IPOPT gets the same NLP.

**Robust tightening** (constraint tightening of Chisci, Rossiter & Zappa, "Systems with persistent
disturbances: predictive control with restricted constraints", Automatica 2001, with the
ancillary feedback of tube MPC, Mayne, Seron & Raković, "Robust model predictive control of
constrained linear systems with bounded disturbances", Automatica 2005). Between re-solves the
controller applies, at every call (control period δ, the input held for δ),

    u = g(x)⁻¹ [ f(x̄) − f(x) + g(x̄) ū − K (x − x̄) ],

with (x̄, ū) the current plan at the call's time and K = ``feedback_gain``. It cancels the model
terms of the error e = x − x̄, so per component e_{j+1} = (1 − Kδ) e_j + ∫w over one hold, and
from e = 0 at a re-solve (the NLP starts at the measured state) |e_i(τ)| ≤ w̄ δ Σ_{i<j}(1 − Kδ)^i
≤ w̄ · min(τ, 1/K) for Kδ ≤ 1, at every instant between samples too. The tightening at
prediction time τ is therefore

    r(τ) = w̄ · min(τ, 1/K)              (K > 0; needs K · control_period ≤ 1),
    r(τ) = w̄ · min(τ, solve_period)     (K = 0: the plan's input is held; only the worst drift
                                         between two re-solves is covered, not the later ones).

For a state-dependent g (omni: the heading rotates g within a hold) the cancellation is exact
only at the sampling instants; the difference is second order in δ and is what
``obstacle_margin`` is for. Recursive feasibility follows the cited argument (the shifted plan
plus the feedback stays inside the tightened sets) up to that approximation and to the slacks.

**Warm start, failures, cold guess.** Each solve starts from the previous plan moved onto the
new grid (states interpolated at the new node times, inputs taken at the interval midpoints,
last input and state held beyond the old horizon; the first node is the measured state).
Only the primal plan is carried over (fatrop takes no multipliers), but it is close to the new
optimum, so the warm-started fatrop solves start the interior point method from a small barrier
parameter and leave the guess almost where it is with respect to its bounds
(:data:`FATROP_WARM_OPTIONS`: ``mu_init`` 1e-3 and ``bound_push`` = ``bound_frac`` = 1e-6 instead
of fatrop's 0.1 and 0.01, which are meant for a guess of unknown quality); the same NLP and
tolerance, about half the iterations. The cold starts keep fatrop's defaults.
The cold guess (first solve, and the first retry) is the planner's tube centre re-timed to
constant speed (:func:`comparisons.reference.tube_centre_guess`, ``guess="tube"``) or the
straight line to c (``guess="line"``), with the matching inputs. When a solve fails (status not
success or a non-finite result) the controller retries from the cold guess with the same solver
(with its cold-start options), then with IPOPT from the warm guess, and only then falls back to
the previous plan (tracked with the ancillary feedback) or, with no plan at all, to u = 0. Every
decision is recorded in :attr:`MPCController.decisions` (time, status, success, wall time
including retries, retries).

**Fast solves.** With ``jit=True`` the NLP's functions are JIT-compiled (CasADi ``jit`` with the
shell compiler, gcc ``-O2``) and the compiled solver is serialised with the binary embedded into
a cache directory (``STT_SYM_CACHE`` or the system temp dir) keyed by a hash of the NLP, the
options and the CasADi version, so later controllers — in this or any worker process — load it
in milliseconds instead of recompiling (the cold-start and the warm-start solver are two such
artefacts; a process keeps the solvers it has loaded for its next controllers). The solver and
the feedback law are called on numpy arrays bound once (CasADi's ``FunctionBuffer``), which
avoids converting and allocating the arguments at every call. Measured timings are in
``python -m comparisons.bench``.

**Offset-free MPC** (``observer``, ``tighten_gain``, ``tighten_inputs``; the study token ``mpc``
sets all three, ``mpc-nominal`` none: the MPC above). Without a disturbance model the plan
predicts ẋ = f + g u while the plant is pushed by a persistent w (and by g(diag(s) − I) u for a
plant gain s inside the declared range): every re-solve starts from the measured state, but the
plan's first input never contains the push, so the loop settles where the cost's pull balances
it (the offset of offset-free MPC; Pannocchia & Rawlings, "Disturbance models for offset-free
model-predictive control", AIChE J. 2003; Maeder, Borrelli & Morari, "Linear offset-free model
predictive control", Automatica 2009). The standard remedy is used:

* *disturbance model*: the prediction is x' = f(x) + g(x) u + d with d' = 0 (d̂ an NLP
  parameter, so the one compiled solver serves every estimate), and the stage cost weighs the
  input beyond the estimate's steady-state input, r ‖u − u_ss(x)‖² with u_ss = −g(x)⁻¹ d̂ (the
  target calculation of offset-free MPC: with r ‖u‖² the optimum would still trade a state
  offset for the input that cancels d̂; with d̂ = 0 it is the nominal cost);
* *estimator*: a lumped disturbance observer. The controller measures the whole state and knows
  the input it applied, so the augmented model's disturbance is seen directly: at every call
  the one-tick residual r_j = (x_j − F(x_{j−1}, u_{j−1}, δ_j)) / δ_j (F: the prediction's own RK4
  step of the nominal model, u held) is the hold average of everything the model misses (w, the
  gain error on the applied input, the model's own discretisation error), and d̂ follows it
  through a first-order filter, d̂_j = d̂_{j−1} + (1 − e^{−δ_j/T}) (r_j − d̂_{j−1}), with
  T = ``observer_periods`` × the decision period max(solve_period, control period) (10 Hz, 3
  periods: 0.3 s). It is the stationary Kalman filter of the augmented model when w is a random
  walk d plus white noise: with x measured, r_j = d_j + noise, and the filter of that local-level
  model is this first-order one, its gain set by the two noises' ratio (T here). A Luenberger or
  Kalman observer of the augmented state would only add an estimate of x, which is measured;
  the one time constant is the trade between following a push that switches and smoothing one
  that varies fast. A constant d is estimated to within e^{−t/T} of its initial error (|d̂ − d| < 1 % of
  w̄ after 5 T). d̂ is not clipped: inside the declared class it lies in the lumped
  disturbance's box (below) by construction, and outside it (an unmodelled gain error or drift)
  it still removes the offset; the boxes then use d̂ clipped to the box, and a note counts the
  solves where it was outside (the tightening does not cover such a plant);
* *ancillary law with the estimate*: between re-solves, u = g(x)⁻¹[f(x̄) − f(x) + g(x̄) ū − Δ − K e]
  with x̄ the plan integrated with its d̂_p and Δ = d̂ − d̂_p the estimate's change since the solve
  (clipped to ±β, below), so e' = −K e + (w_l − d̂_p − Δ) with w_l the lumped disturbance;
* *tightening by what the estimate cannot know* (sound for every ‖w‖∞ ≤ w̄ and every gain in
  the declared range, no assumption on how w varies): the lumped disturbance lies in
  [−W, W], W_i = w̄ + σ Γ_i u_max (``tighten_gain``: σ = max|s − 1| over the system's declared
  ``gain_range``, Γ_i the largest row sum of |g| at the corners of the error box around the
  previous plan's nodes, running maximum along the horizon). The remainder the compensated loop
  sees is w_l − z with z = d̂_p + Δ ∈ [z_lo, z_hi] = [max(d̂_p − β, −W), min(d̂_p + β, W)], so the
  error-rate box is [a, b] = [−W − z_hi, W − z_lo] and e(τ) ∈ [a, b] · min(τ, 1/K) (the argument
  of the robust tightening above, with the box in place of ±w̄). On the side of the push the
  box is what W − |d̂| can still add; on the other side it is W + |d̂| (the push may stop or turn):
  the total width is that of the nominal tube for the same W (+2β), but it is moved where the
  error can go.
  The target and region rows are shrunk by −a ρ below and b ρ above; each obstacle's cover is
  moved by the box's centre and inflated by its half-width. β = (1 − e^{−(P − δ)/T}) (W + |d̂_p|)
  bounds how far the filter can move between a solve and the last call before the next one (the
  residuals lie in [−W, W]); at 10 Hz with one call per solve β = 0;
* *input tightening* (``tighten_inputs``, tube-MPC practice, constraint tightening of the input
  by the ancillary law's share): for every interval applied before the next re-solve the NLP's
  box is |ū_k + g(x_k)⁻¹ q_mid| ≤ u_max − share, with q ∈ [q_lo, q_hi] the ancillary's addition in
  ẋ units (q = −Δ − K e, from the boxes above at the last call of the interval before the next
  solve) and share = max over the error box's corners of Σ_j |g⁻¹_ij| q_half,j +
  Σ_j |(g(x)⁻¹ g(x̄) − I)_ij| u_max + the like terms of f and of g⁻¹'s change: the applied input
  then stays in the box before the clip (:attr:`MPCController.clipped` counts the calls where the
  clip acted). At 10 Hz with one call per solve the first interval's share is 0 (u = ū₀). Later
  intervals keep |ū_k| ≤ u_max: their inputs are never applied while the solves succeed, and the
  reserve a recursive-feasibility argument needs there (W + 2β for the lumped push, 0.75–0.85 of
  u_max in the case study under w̄ = 0.5, u_max = 1 and gains in [0.8, 1.25]) would leave the
  plan almost no input; that property is not claimed.

The study token ``mpc`` (:func:`offset_free`) re-solves at every call and uses the deadbeat
ancillary gain K = 1/δ: called at 50 Hz between 10 Hz solves, the first interval's sound share
on the case study is 1.25 (K = 5) to 2 (K = 10) times u_max (the estimate may move by β and the
push may turn within the 0.08 s before the next solve), so the NLP would keep 5 % of the box and
the robot would not move; with one solve per call the share is 0 and the error box is one hold's
drift. The time constant stays ``observer_periods`` decision periods (0.3 s at 10 Hz, 0.06 s at
50 Hz). The prediction grid's first interval is the period too: the tightening bounds the error
at the plan's rows only, so the state the next solve measures must be one of them (node 1, its
rows tightened by r(δ)). With the nominal's 0.1 s first interval at 50 Hz the states at 0.02–0.08 s
were constrained by no row, the path between node 0 and the interior check at 0.05 s could cut a
cover's corner, and the next solve's node 0 (the measured state, which no decision moves) then
lay inside the margin: slacks up to 6e-4 with no disturbance at all.

The corners (Γ, the shares) are evaluated around the previous plan's nodes: a bound for the
plan the solve is warm-started from, not over every plan the NLP may choose (the second-order
terms, like the nominal's rotation within a hold, are what ``obstacle_margin`` is for). With no
input box the gain term has no bound: only w̄ is covered then (a note says so).

**Its worst case** (the disturbance class ``worst``, :class:`stt_sym.task.disturbances.Worst`):
w = w̄ sign(v) with v = −∂h_{j*}/∂x for the tightened row of the plan's first node (covers
inflated by r(τ₁) + ``obstacle_margin``, the region's faces, from t_c on T's faces) of smallest
margin μ = h/‖∂h‖₁ where μ < r̄ + w̄ P (the largest tightening plus one decision period's drift:
the error can reach it before the next decision); elsewhere v = W (x − x_ref(t + τ_N)), up the
cost-to-go toward the reference at the horizon's end (:meth:`MPCController.worst_push`). The
same rule for ``mpc`` and ``mpc-nominal``, each with its own r and P.
"""

from __future__ import annotations

import atexit
import bisect
import dataclasses
import fcntl
import hashlib
import itertools
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import casadi as ca
import numpy as np

from comparisons.obstacles import Superellipse, obstacle_covers
from comparisons.reference import tube_centre_guess
from stt_sym.errors import PlanError, SpecError
from stt_sym.memo import memo
from stt_sym.task.checks import check_bound
from stt_sym.task.spec import Spec
from stt_sym.task.systems import ControlAffineSystem, rk4_states
from stt_sym.task.task import as_task

__all__ = [
    "FATROP_OPTIONS",
    "FATROP_WARM_OPTIONS",
    "IPOPT_OPTIONS",
    "Decision",
    "MPCController",
    "MPCSettings",
    "offset_free",
    "prediction_grid",
    "robust_covers",
    "tube_radius",
]

#: nlpsol options for fatrop (casadi 3.8 interface; the inner dict goes to fatrop itself).
FATROP_OPTIONS: dict[str, Any] = {
    "expand": True,
    "print_time": False,
    "structure_detection": "auto",
    "debug": False,
    "fatrop": {"print_level": 0, "max_iter": 300, "tol": 1e-4},
}
#: Merged over the fatrop options for the solves warm-started from the previous plan (see the
#: module docstring; ``MPCSettings.warm_solver_options`` replaces it).
FATROP_WARM_OPTIONS: dict[str, Any] = {"fatrop": {"mu_init": 1e-3, "bound_push": 1e-6, "bound_frac": 1e-6}}
#: nlpsol options for IPOPT (``record_time``: CasADi's own ``t_wall_total`` of each solve in
#: ``stats()``; fatrop reports its own ``time_total`` without it).
IPOPT_OPTIONS: dict[str, Any] = {
    "expand": True,
    "print_time": False,
    "record_time": True,
    "ipopt": {"print_level": 0, "sb": "yes", "max_iter": 300, "tol": 1e-6},
}
#: Extra options when the NLP functions are JIT-compiled.
JIT_OPTIONS: dict[str, Any] = {
    "jit": True,
    "compiler": "shell",
    "jit_options": {"flags": ["-O2"], "verbose": False},
    "jit_serialize": "embed",
}
SOLVERS = ("fatrop", "ipopt")
GUESSES = ("tube", "line")
REFERENCES = ("tube", "target")


def offset_free(period: float) -> dict:
    """The settings of the study token ``mpc`` over :class:`MPCSettings`' defaults (which are the
    nominal MPC, ``mpc-nominal``), for the control period ``period``: offset-free MPC (the module
    docstring) re-solved at every call, so that no call falls between two solves and the
    ancillary law's input share is 0 (u = ū₀); the prediction grid's first interval is the
    period, so that the next call's state is the plan's node 1, whose rows are tightened by the
    error box r(δ) that one hold can add, and the ancillary gain is the deadbeat K = 1/δ, the
    largest the tube bound admits (K δ ≤ 1: the error box is a hold's drift)."""
    period = float(period)
    return {
        "observer": True,
        "tighten_gain": True,
        "tighten_inputs": True,
        "solve_period": period,
        "first_interval": period,
        "feedback_gain": 1.0 / period,
    }


def _bad(name: str, value, expected: str) -> SpecError:
    return SpecError(f"MPCSettings.{name}={value!r}: expected {expected}")


@dataclass(frozen=True)
class MPCSettings:
    """Every parameter of the MPC baseline (see the module docstring for the formulation).

    The defaults of ``feedback_gain``, ``r`` and ``obstacle_margin`` are the choice of the search
    ``comparisons.tuning.MPC_GRID`` at 50 Hz on the tuning seeds (``python -m comparisons.tuning
    mpc``); at 10 Hz that search chooses ``feedback_gain=10``.

    Attributes
    ----------
    intervals : int
        Number N of shooting intervals.
    horizon : float or None
        Prediction horizon τ_N [s]; None: t_c (from the start the horizon reaches the deadline).
    first_interval : float or None
        Length h_0 of the first interval [s]; None: ``solve_period``.
    solve_period : float
        Time between re-solves [s] (≥ 10 Hz by default).
    feedback_gain : float
        Ancillary feedback gain K [1/s] applied between re-solves; 0: hold the plan's input.
    control_period : float or None
        Period δ at which the controller is called (default: the task's ``simulation.dt``);
        only used to check K δ ≤ 1, which the tube radius needs.
    tighten : bool
        Tighten the constraints by the tube radius r(τ) for the given w̄.
    q, r : float
        State and input weights of the stage cost h_k (q ‖x − c‖²_W + r ‖u‖²).
    q_terminal : float or None
        Terminal weight (times W); None: √(q r).
    state_weights : tuple of float or None
        Diagonal W (None: all ones).
    u_max : float or None
        Hard bound |u_i| ≤ u_max (also applied to the tracked input); None: no bound.
    obstacle_margin : float
        Margin beyond the (inflated) corner-covering superellipse [state units].
    superellipse_p : float
        Exponent p ≥ 2 of the covers (the baselines' common default is 8).
    target_margin : float
        Fraction of T's half-widths removed on each side for the deadline rows.
    region_margin : float
        Margin kept from the boundary of the model's validity region.
    slack_l1, slack_l2 : float
        Penalty weights of the per-row slacks.
    rk4_substeps : int
        RK4 steps per interval (the interior checks are at their states).
    interior_checks : bool
        Impose the obstacle rows at the interior RK4 states too.
    solver : {"fatrop", "ipopt"}
    jit : bool
        JIT-compile the NLP functions (cached on disk). Default: True, unless the environment
        variable ``STT_SYM_MPC_JIT`` is ``0`` (the test suite sets it: on a machine without the
        cache each NLP takes 10–30 s to compile, far more than the interpreted solves cost).
    warm_start : bool
        Start each solve from the previous plan (False: from the cold guess every time).
    reference : {"tube", "target"}
        What the stage cost tracks: the planner's route (the STT tube centre re-timed to constant
        speed, reaching c at ``arrival`` · t_c) or the target centre c itself (pure regulation).
    arrival : float
        Fraction of t_c at which the tube-centre reference reaches c (0 < arrival ≤ 1).
    guess : {"tube", "line"}
        Cold guess: the re-timed tube centre (as the reference), or the straight line to c.
    retry : bool
        On a failed solve, retry from the cold guess and with IPOPT before falling back.
    observer : bool
        Offset-free MPC (module docstring): a lumped disturbance estimate d̂ in the prediction,
        in the tightening and in the ancillary law. False: the nominal MPC.
    observer_periods : float
        The observer's time constant T in decision periods max(solve_period, control period)
        (3: 0.3 s at 10 Hz); the filter's step per call is 1 − e^{−δ/T}.
    tighten_gain : bool
        Add the declared gain range's effect σ Γ u_max (σ = max|s − 1|) to the disturbance box the
        constraints are tightened for (needs ``u_max``).
    tighten_inputs : bool
        Tighten the NLP's input box by the ancillary law's share over the intervals applied before
        the next re-solve, so the applied input stays inside ``u_max`` without the clip.
    solver_options : mapping or None
        Merged over the solver's defaults (nested dicts for "fatrop"/"ipopt" key by key).
    warm_solver_options : mapping or None
        Merged over those for the solves warm-started from the previous plan; None:
        :data:`FATROP_WARM_OPTIONS` with fatrop, nothing with IPOPT. When it changes nothing
        (e.g. ``{}``), the warm and the cold starts share one solver.
    """

    intervals: int = 12
    horizon: float | None = 16.0
    first_interval: float | None = None
    solve_period: float = 0.1
    feedback_gain: float = 5.0
    control_period: float | None = None
    tighten: bool = True
    q: float = 1.0
    r: float = 20.0
    q_terminal: float | None = None
    state_weights: tuple[float, ...] | None = None
    u_max: float | None = None
    obstacle_margin: float = 0.02
    superellipse_p: float = 8.0
    target_margin: float = 0.2
    region_margin: float = 0.1
    slack_l1: float = 1e3
    slack_l2: float = 1e2
    rk4_substeps: int = 2
    interior_checks: bool = True
    solver: str = "fatrop"
    jit: bool = field(default_factory=lambda: os.environ.get("STT_SYM_MPC_JIT", "1") != "0")
    warm_start: bool = True
    reference: str = "tube"
    arrival: float = 0.75
    guess: str = "tube"
    retry: bool = True
    observer: bool = False
    observer_periods: float = 3.0
    tighten_gain: bool = False
    tighten_inputs: bool = False
    solver_options: Mapping | None = field(default=None, compare=False, hash=False)
    warm_solver_options: Mapping | None = field(default=None, compare=False, hash=False)

    def __post_init__(self) -> None:
        def integer(name, lo):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                raise _bad(name, v, f"an integer >= {lo}")

        def number(name, *, positive=False, optional=False, upper=None):
            v = getattr(self, name)
            if v is None and optional:
                return
            ok = isinstance(v, (int, float, np.number)) and not isinstance(v, bool) and math.isfinite(v)
            ok = ok and (v > 0 if positive else v >= 0) and (upper is None or v < upper)
            if not ok:
                rng = "> 0" if positive else ">= 0"
                extra = f" and < {upper:g}" if upper is not None else ""
                raise _bad(name, v, f"a finite number {rng}{extra}" + (" or None" if optional else ""))

        integer("intervals", 1)
        integer("rk4_substeps", 1)
        for name in ("horizon", "first_interval", "control_period", "u_max", "q_terminal"):
            number(name, positive=name != "q_terminal", optional=True)
        number("solve_period", positive=True)
        for name in ("feedback_gain", "q", "obstacle_margin", "region_margin", "slack_l1", "slack_l2"):
            number(name)
        number("r", positive=True)
        number("observer_periods", positive=True)
        number("target_margin", upper=1.0)
        if not (isinstance(self.superellipse_p, (int, float)) and 2 <= self.superellipse_p < math.inf):
            raise _bad("superellipse_p", self.superellipse_p, "a finite exponent >= 2")
        if self.solver not in SOLVERS:
            raise _bad("solver", self.solver, f"one of {', '.join(map(repr, SOLVERS))}")
        if self.reference not in REFERENCES:
            raise _bad("reference", self.reference, f"one of {', '.join(map(repr, REFERENCES))}")
        if not (isinstance(self.arrival, (int, float)) and 0 < self.arrival <= 1):
            raise _bad("arrival", self.arrival, "a fraction of t_c in (0, 1]")
        if self.guess not in GUESSES:
            raise _bad("guess", self.guess, f"one of {', '.join(map(repr, GUESSES))}")
        if self.state_weights is not None:
            w = np.asarray(self.state_weights, dtype=float)
            if w.ndim != 1 or not np.all(np.isfinite(w)) or np.any(w < 0):
                raise _bad("state_weights", self.state_weights, "a sequence of finite numbers >= 0")
            object.__setattr__(self, "state_weights", tuple(float(v) for v in w))
        for name in ("solver_options", "warm_solver_options"):
            if getattr(self, name) is not None and not isinstance(getattr(self, name), Mapping):
                raise _bad(name, getattr(self, name), "a mapping of nlpsol options or None")
        if (
            self.feedback_gain > 0
            and self.control_period is not None
            and self.feedback_gain * self.control_period > 1 + 1e-12
        ):
            raise _bad(
                "feedback_gain",
                self.feedback_gain,
                f"K · control_period <= 1 (control_period={self.control_period:g} s)",
            )

    def to_dict(self) -> dict:
        """Plain data (for result tables)."""
        out = dataclasses.asdict(self)
        for name in ("solver_options", "warm_solver_options"):
            v = getattr(self, name)
            out[name] = None if v is None else json.loads(json.dumps(v, default=str))
        return out


class Decision(NamedTuple):
    """One re-solve: time [s], final status, success, wall time incl. retries [s], retries, iterations,
    the process CPU time of the solve [s] (less sensitive than wall time to a loaded machine), and
    the solvers' own time of it [s] (``native_time``: fatrop's ``time_total``, IPOPT's CasADi
    ``t_wall_total``, summed over the attempts; NaN when an attempt reported none)."""

    t: float
    status: str
    success: bool
    solve_time: float
    retries: int
    iterations: int
    cpu_time: float = math.nan
    native_time: float = math.nan


def _solver_time(stats: Mapping) -> float:
    """The solver's own time of the solve whose ``stats()`` these are [s]: fatrop's ``time_total``
    (its own timer), else CasADi's ``t_wall_total`` (with ``record_time``); NaN when neither is
    there (a solver called through a buffer leaves CasADi's total at 0, so fatrop's comes first)."""
    own = stats.get("fatrop")
    if isinstance(own, Mapping) and "time_total" in own:
        return float(own["time_total"])
    total = stats.get("t_wall_total")
    return float(total) if total else math.nan


def prediction_grid(intervals: int, horizon: float, first: float) -> np.ndarray:
    """Interval lengths h_k = h_0 ρ^k (k < N) with Σ h_k = ``horizon`` and ρ ≥ 1 (geometric growth).

    If N h_0 ≥ horizon the grid is uniform with h = horizon / N (no interval longer than h_0).
    """
    N = int(intervals)
    if N * first >= horizon * (1 - 1e-12):
        return np.full(N, horizon / N)
    lo, hi = 1.0, 2.0
    while first * (hi**N - 1) / (hi - 1) < horizon:
        hi *= 2
    for _ in range(200):  # Σ_k h_0 ρ^k is increasing in ρ: bisection
        mid = 0.5 * (lo + hi)
        if first * (mid**N - 1) / (mid - 1) < horizon:
            lo = mid
        else:
            hi = mid
    h = first * hi ** np.arange(N)
    return h * (horizon / h.sum())  # exact sum; h_0 changes by the bisection tolerance only


def tube_radius(tau, w_max: float, feedback_gain: float, solve_period: float):
    """r(τ) = w̄ min(τ, 1/K) (K > 0) or w̄ min(τ, solve_period) (K = 0): see the module docstring."""
    cap = 1.0 / feedback_gain if feedback_gain > 0 else solve_period
    return w_max * np.minimum(np.asarray(tau, dtype=float), cap)


def robust_covers(spec: Spec, radius: float, *, margin: float, p: float) -> list[Superellipse]:
    """Corner-covering superellipses of the obstacles inflated by ``radius`` in every axis, + margin.

    For ``radius = 0`` these are exactly :func:`comparisons.obstacles.obstacle_covers`. For
    ``radius > 0`` the extension is recomputed for the half-widths d_i + radius, so that every
    state within L∞ distance ``radius`` of a point outside the cover lies outside the box.
    """
    covers = obstacle_covers(spec, margin=margin, p=p)
    if radius <= 0:
        return covers
    return [c.inflated(radius, margin) for c in covers]


def _merge(base: dict, over: Mapping | None) -> dict:
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in base.items()}
    for k, v in (over or {}).items():
        if isinstance(v, Mapping) and isinstance(out.get(k), dict):
            out[k].update(v)
        else:
            out[k] = v
    return out


def cache_dir() -> Path:
    """Directory of the compiled solvers (``STT_SYM_CACHE`` or <tmp>/stt_sym_cache)."""
    return Path(os.environ.get("STT_SYM_CACHE") or Path(tempfile.gettempdir()) / "stt_sym_cache")


#: Compiled solvers already loaded in this process, by artefact path (a content hash): a study
#: runs many controllers per worker, and each takes its own memory (:class:`_FastCall`).
_LOADED = memo("mpc-solvers", 16, "compiled MPC solvers loaded in this process, by artefact path")
#: Symbolic NLPs built in this process, by structure (see :meth:`MPCController._build`).
_NLPS = memo("mpc-nlps", 16, "symbolic MPC NLPs by structure")


def _nlp_serialized(nlp: dict) -> str:
    """The NLP's functions f, g serialised (what the cache key hashes)."""
    return ca.Function("nlp", [nlp["x"], nlp["p"]], [nlp["f"], nlp["g"]]).serialize()


def _nlpsol(
    name: str, solver: str, nlp: dict, opts: dict, jit: bool, serialized: str | None = None
) -> tuple[ca.Function, str]:
    """nlpsol, JIT-compiled and cached on disk when ``jit``; returns (solver, how it was obtained).

    ``serialized``: :func:`_nlp_serialized` of ``nlp`` if already computed.
    """
    if not jit:
        return ca.nlpsol(name, solver, nlp, opts), "interpreted"
    opts = _merge(opts, JIT_OPTIONS)
    key = hashlib.sha256()
    key.update((serialized or _nlp_serialized(nlp)).encode())
    key.update(json.dumps(opts, sort_keys=True, default=str).encode())
    key.update(f"{ca.__version__}|{solver}".encode())
    path = cache_dir() / f"mpc_{solver}_{key.hexdigest()[:24]}.casadi"
    if path in _LOADED:
        return _LOADED.get(path), "cached (loaded)"
    f, how = _nlpsol_file(name, solver, nlp, opts, path)
    _LOADED.put(path, f)
    return f, how


#: Run in a child process whose working directory is a private one: CasADi's JIT writes its C
#: sources to the working directory, and changing the directory of this process would change it
#: for every thread (a threaded worker pool runs several controllers at once).
_COMPILE = """
import json, sys
import casadi as ca
tmp, name, solver = sys.argv[1:4]
nlp_fn = ca.Function.load(tmp + "/nlp.casadi")
with open(tmp + "/opts.json") as fh:
    opts = json.load(fh)
sym = ca.SX if nlp_fn.is_a("SXFunction") else ca.MX
x, p = sym.sym("x", nlp_fn.sparsity_in(0)), sym.sym("p", nlp_fn.sparsity_in(1))
f, g = nlp_fn(x, p)
ca.nlpsol(name, solver, {"x": x, "p": p, "f": f, "g": g}, opts).save(tmp + "/solver.casadi")
"""


def _nlpsol_file(name: str, solver: str, nlp: dict, opts: dict, path: Path) -> tuple[ca.Function, str]:
    """The compiled solver at ``path``, compiled and saved there first if it is not there yet."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_suffix(".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # one compile per artefact, other workers wait and load it
        if path.exists():
            try:
                return _load(path), "cached"
            except RuntimeError:  # a truncated or foreign file: rebuild it
                pass
        tmp = Path(tempfile.mkdtemp(dir=path.parent))
        try:
            ca.Function("nlp", [nlp["x"], nlp["p"]], [nlp["f"], nlp["g"]]).save(str(tmp / "nlp.casadi"))
            opts = _merge(opts, {"jit_options": {"directory": f"{tmp}{os.sep}"}})
            (tmp / "opts.json").write_text(json.dumps(opts))
            run = subprocess.run(
                [sys.executable, "-c", _COMPILE, str(tmp), name, solver],
                cwd=tmp,
                capture_output=True,
                text=True,
            )
            if run.returncode != 0:
                lines = [ln for ln in run.stderr.splitlines() if ln.strip()] or ["no message"]
                raise RuntimeError(f"MPC: compiling the {solver} solver failed: {lines[-1].strip()}")
            os.replace(tmp / "solver.casadi", path)  # atomic: a reader never sees a partial file
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return _load(path), "compiled"


#: CasADi writes the library embedded in a solver file to its temporary work directory (by
#: default the working directory, where an empty source file would be left behind); a load
#: points it at a private directory of this process for the time of the load.
_WORK_DIR: list[str] = []
_WORK_LOCK = threading.Lock()


def _libraries(folder: Path) -> dict[Path, tuple[int, int]]:
    """The shared libraries in the sub-folders of ``folder``, with their inode and mtime."""
    out = {}
    for lib in folder.glob("*/*.so"):
        try:
            st = lib.stat()
        except FileNotFoundError:
            continue
        out[lib] = (st.st_ino, st.st_mtime_ns)
    return out


def _load(path: Path) -> ca.Function:
    """Load a serialised solver (its compiled library is embedded in the file).

    CasADi writes the embedded library to the path it had when it was compiled (a folder of the
    cache, recreated) and maps it; the next process to load the same solver would rewrite that
    file in place under the first one's mapping (SIGBUS). So every load holds the cache's load
    lock and unlinks the library it wrote once it is mapped: the mapping keeps its inode, and the
    next load writes a new file.
    """
    with _WORK_LOCK, open(path.parent / "loads.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not _WORK_DIR:
            _WORK_DIR.append(tempfile.mkdtemp(prefix="stt_sym_casadi_"))
            atexit.register(shutil.rmtree, _WORK_DIR[0], True)
        before = ca.GlobalOptions.getTempWorkDir()
        ca.GlobalOptions.setTempWorkDir(f"{_WORK_DIR[0]}{os.sep}")
        libs = _libraries(path.parent)
        try:
            return ca.Function.load(str(path))
        finally:
            ca.GlobalOptions.setTempWorkDir(before)
            for lib, stamp in _libraries(path.parent).items():
                if libs.get(lib) != stamp:  # written by this load (no other load runs now)
                    lib.unlink(missing_ok=True)


class _FastCall:
    """A CasADi Function evaluated in place on numpy arrays bound once (CasADi's FunctionBuffer).

    ``args[i]`` / ``res[i]`` are the nonzeros of input / output i (the inputs start at the
    Function's defaults); a call converts and allocates nothing, which at the controller's call
    rate is most of the cost of a small Function. ``stats()`` are those of the last call.
    """

    def __init__(self, f: ca.Function) -> None:
        self.function = f
        self._buffer, self._eval = f.buffer()
        self.args = [np.full(f.nnz_in(i), float(f.default_in(i))) for i in range(f.n_in())]
        self.res = [np.zeros(f.nnz_out(i)) for i in range(f.n_out())]
        for i, a in enumerate(self.args):
            self._buffer.set_arg(i, memoryview(a))
        for i, r in enumerate(self.res):
            self._buffer.set_res(i, memoryview(r))
        self.index_in = {f.name_in(i): i for i in range(f.n_in())}
        self.index_out = {f.name_out(i): i for i in range(f.n_out())}

    def arg(self, name: str) -> np.ndarray:
        return self.args[self.index_in[name]]

    def out(self, name: str) -> np.ndarray:
        return self.res[self.index_out[name]]

    def __call__(self) -> int:
        self._eval()
        return self._buffer.ret()

    def stats(self) -> dict:
        return self._buffer.stats()


class MPCController:
    """Robust receding-horizon NLP controller ``u = mpc(t, x)`` for a :class:`~stt_sym.task.spec.Spec`.

    Parameters
    ----------
    spec : Spec
    settings : MPCSettings
    system : ControlAffineSystem, optional
        Prediction model (default: the task's built-in system).
    w_max : float, optional
        Disturbance bound w̄ (‖w‖∞ ≤ w̄) the constraints are tightened for; None: the task's stated
        ``disturbance.bound`` (the information every method is given).

    After a run: :attr:`decisions` (one per solve), :attr:`clipped` (calls at which the clip to
    ``u_max`` acted), and with ``observer`` :attr:`dhat` (the disturbance estimate) and
    :attr:`estimates` ((t, d̂) after every call).
    """

    name = "MPC"

    def __init__(
        self,
        spec: Spec,
        settings: MPCSettings | None = None,
        system: ControlAffineSystem | None = None,
        w_max: float | None = None,
    ) -> None:
        st = settings or MPCSettings()
        if not isinstance(st, MPCSettings):
            raise SpecError(f"settings={st!r}: expected an MPCSettings")
        w_max = spec.disturbance.bound if w_max is None else w_max
        w_max = check_bound(w_max, "w_max", t_end=spec.t_end)
        self.spec = spec
        self.settings = st
        self.system = as_task(spec, system).system
        self.n = n = spec.n
        if st.state_weights is not None and len(st.state_weights) != n:
            raise _bad("state_weights", st.state_weights, f"{n} numbers (one per state)")
        self.w_max = float(w_max)
        self.control_period = st.control_period or spec.simulation.dt
        if st.feedback_gain * self.control_period > 1 + 1e-12:
            raise _bad(
                "feedback_gain",
                st.feedback_gain,
                f"K · control_period <= 1 (the task's simulation.dt = {self.control_period:g} s)",
            )
        self.N = st.intervals
        horizon = st.horizon if st.horizon is not None else spec.t_c
        self.h = prediction_grid(st.intervals, horizon, st.first_interval or st.solve_period)
        self.tau = np.concatenate([[0.0], np.cumsum(self.h)])
        self._tau_list = self.tau.tolist()
        self.K = float(st.feedback_gain)
        self.q_terminal = math.sqrt(st.q * st.r) if st.q_terminal is None else float(st.q_terminal)
        self.W = np.ones(n) if st.state_weights is None else np.asarray(st.state_weights)
        self.centre = spec.target.center
        self._half_T = 0.5 * (spec.target.hi_array - spec.target.lo_array)
        self._notes: list[str] = []
        # Offset-free MPC (module docstring): the robust parameters are set at every solve.
        self.robust = bool(st.observer or st.tighten_gain or st.tighten_inputs)
        if self.robust:
            self.name = "MPC, offset-free" if st.observer else "MPC, tightened"
        lo_s, hi_s = self.system.gain_range
        self.gain_sigma = max(1.0 - lo_s, hi_s - 1.0, 0.0) if st.tighten_gain else 0.0
        self._u_gain = st.u_max if st.u_max is not None else 0.0
        if self.gain_sigma > 0 and st.u_max is None:
            self._notes.append("MPC: no input box, the gain range's effect is not bounded (w̄ only)")
        #: Time between two decisions P and the observer's time constant T (a multiple of P).
        self.decision_period = max(st.solve_period, self.control_period)
        self.observer_time = st.observer_periods * self.decision_period
        # How far the estimate may move between a solve and the last call before the next one.
        between = max(self.decision_period - self.control_period, 0.0)
        self._beta_coef = (
            1.0 - math.exp(-between / self.observer_time) if (st.observer and st.feedback_gain > 0) else 0.0
        )
        S = st.rk4_substeps
        self._checks = S - 1 if (st.interior_checks and S > 1) else 0
        self._build_functions()
        self._build()
        self._ipopt: ca.Function | None = None
        self._route_cache: np.ndarray | None = None
        self._worst_fn: ca.Function | None = None
        self.reset()

    # --- construction -------------------------------------------------------------------------

    def radius(self, tau) -> np.ndarray:
        """Tube radius r(τ) the constraints at prediction time τ are tightened by."""
        if not self.settings.tighten or self.w_max == 0:
            return np.zeros_like(np.asarray(tau, dtype=float))
        st = self.settings
        return tube_radius(tau, self.w_max, self.K, st.solve_period)

    def _build_functions(self) -> None:
        n, sysm = self.n, self.system
        x, u, h = ca.SX.sym("x", n), ca.SX.sym("u", n), ca.SX.sym("h")
        S = self.settings.rk4_substeps
        states = rk4_states(lambda _t, xx: sysm.xdot(xx, u), 0.0, x, h, S)
        self.F = ca.Function("F", [x, u, h], [states[-1]], ["x", "u", "h"], ["xf"])
        self._states = states
        self._xsym, self._usym, self._hsym = x, u, h
        # Ancillary feedback at plan time s into interval (xk, uk): x̄ = F(xk, uk, s).
        xk, uk, s, K = ca.SX.sym("xk", n), ca.SX.sym("uk", n), ca.SX.sym("s"), ca.SX.sym("K")
        xbar = rk4_states(lambda _t, xx: sysm.xdot(xx, uk), 0.0, xk, s, S)[-1]
        rhs = sysm.f(xbar) - sysm.f(x) + ca.mtimes(sysm.g(xbar), uk) - K * (x - xbar)
        u_fb = ca.solve(sysm.g(x), rhs)
        self._track = ca.Function("track", [x, xk, uk, s, K], [u_fb, xbar])
        # the same law with one packed input [x, x_k, u_k, s, K]: one conversion per call at 50 Hz
        packed = ca.vertcat(x, xk, uk, s, K)
        self._track_packed = ca.Function("track_packed", [packed], [u_fb])
        self._track_fast = _FastCall(self._track_packed)
        self._track_arg, self._track_out = self._track_fast.args[0], self._track_fast.res[0]
        self._track_arg[3 * n + 1] = self.K
        self._ginv_xdot = ca.Function("ginv", [x, u], [ca.solve(sysm.g(x), u)])  # u with g(x) u = v
        self._step_fast = _FastCall(self.F)  # the observer's one-tick model step
        if self.robust:
            self._build_robust_functions()

    def _build_robust_functions(self) -> None:
        """The offset-free prediction F(x, u, h, d), its ancillary law and the model at many states."""
        n, sysm, S = self.n, self.system, self.settings.rk4_substeps
        x, u, h, d = self._xsym, self._usym, self._hsym, ca.SX.sym("d", n)
        states = rk4_states(lambda _t, xx: sysm.xdot(xx, u) + d, 0.0, x, h, S)
        self.F_d = ca.Function("F_d", [x, u, h, d], [states[-1]], ["x", "u", "h", "d"], ["xf"])
        self._states_d, self._dsym = states, d
        # Ancillary law with the estimate: x̄ = F_d(x_k, u_k, s, d_p), Δ = d̂ − d_p (clipped).
        xk, uk, s, K = ca.SX.sym("xk", n), ca.SX.sym("uk", n), ca.SX.sym("s"), ca.SX.sym("K")
        dp, dd = ca.SX.sym("dp", n), ca.SX.sym("dd", n)
        xbar = rk4_states(lambda _t, xx: sysm.xdot(xx, uk) + dp, 0.0, xk, s, S)[-1]
        rhs = sysm.f(xbar) - sysm.f(x) + ca.mtimes(sysm.g(xbar), uk) - dd - K * (x - xbar)
        packed = ca.vertcat(x, xk, uk, s, K, dp, dd)
        self._track_d = ca.Function("track_d", [x, xk, uk, s, K, dp, dd], [ca.solve(sysm.g(x), rhs), xbar])
        self._track_d_fast = _FastCall(ca.Function("track_d_packed", [packed], [ca.solve(sysm.g(x), rhs)]))
        self._track_d_fast.args[0][3 * n + 1] = self.K
        # g, g⁻¹ and f at a state (flattened column-major), evaluated on many columns at once.
        G = sysm.g(x)
        self._model_at = ca.Function(
            "model_at",
            [x],
            [ca.densify(ca.reshape(e, -1, 1)) for e in (G, ca.solve(G, ca.DM.eye(n)), sysm.f(x) + 0 * x)],
        )
        self._maps: dict[int, _FastCall] = {}
        corners = np.array(list(itertools.product((-1.0, 1.0), repeat=n)))
        self._corners = corners  # (2^n, n)

    def _model_columns(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """g, g⁻¹ (m, n, n) and f (m, n) at the states X (m, n) (one mapped call on bound arrays)."""
        m, n = X.shape
        fm = self._maps.get(m)
        if fm is None:
            fm = self._maps[m] = _FastCall(self._model_at.map(m))
        fm.args[0][:] = X.ravel()  # column-major (n, m): state by state
        fm()
        g = fm.res[0].reshape(m, n, n).transpose(0, 2, 1)  # each column of g⁻¹ and g is column-major
        gi = fm.res[1].reshape(m, n, n).transpose(0, 2, 1)
        return g, gi, fm.res[2].reshape(m, n).copy()

    def _row_covers(self, tau: float) -> list[Superellipse]:
        """The obstacle covers of a row at prediction time τ (inflated by r(τ), + obstacle_margin)."""
        key = round(float(self.radius(tau)), 12)
        if key not in self._cover_cache:
            st = self.settings
            self._cover_cache[key] = robust_covers(
                self.spec, key, margin=st.obstacle_margin, p=st.superellipse_p
            )
        return self._cover_cache[key]

    def _build(self) -> None:
        """The NLP, with every tunable number (grid, weights, margins) a parameter.

        Only the structure (N, substeps, interior checks, p, u_max, the task's sets) is fixed, so
        one compiled solver serves every setting of the weights, margins, grid and tube radius.
        """
        st, n, N = self.settings, self.n, self.N
        sysm = self.system
        self._cover_cache: dict[float, list[Superellipse]] = {}
        base_covers = obstacle_covers(self.spec, margin=0.0, p=st.superellipse_p)
        n_obs = len(base_covers)
        self.n_obstacles = n_obs
        region = [
            (i, lo, hi)
            for i, (lo, hi) in enumerate(zip(sysm.region_lo, sysm.region_hi))
            if math.isfinite(lo) or math.isfinite(hi)
        ]
        self._region = region
        checks = self._checks
        # Slacks per stage: n (target, one per dim) + obstacles × (node + checks) + region dims.
        n_s = [n + n_obs * (1 + (checks if k < N else 0)) + len(region) for k in range(N + 1)]
        self.n_slack = n_s
        n_rows = [1 + (checks if k < N else 0) for k in range(N + 1)]  # obstacle rows per stage

        # The symbolic NLP depends on the structure only (its numbers are parameters): built once
        # per process for a structure, also for the later controllers of a study.
        covers_key = tuple(
            (tuple(c.dims), tuple(float(m) for m in c.center), float(c.p), c.moving) for c in base_covers
        )
        key = (self.F.serialize(), n, N, st.rk4_substeps, checks, float(st.superellipse_p), st.u_max)
        key += (covers_key, tuple(region))
        if self.robust:  # the offset-free structure: d̂, every cover's centre and q_mid are parameters
            key += ("offset-free", self.F_d.serialize())
        built = _NLPS.get_or_make(key, lambda: self._symbolic_nlp(base_covers, region, n_s, n_rows))
        self._nlp, self._eq = built["nlp"], built["eq"]
        self._lbg, self._ubg = built["lbg"], built["ubg"]
        if self.robust:  # the input rows' bounds are set at every solve: this controller's copies
            self._lbg, self._ubg = self._lbg.copy(), self._ubg.copy()
            self._u_rows = built["u_rows"]
        P = self._nlp["p"]
        off, self._ix, self._iu, self._is = 0, [], [], []
        for k in range(N + 1):
            self._ix.append(np.arange(off, off + n))
            off += n
            if k < N:
                self._iu.append(np.arange(off, off + n))
                off += n
            self._is.append(np.arange(off, off + n_s[k]))
            off += n_s[k]
        self.n_w = off
        self._ix_all, self._iu_all = np.array(self._ix), np.array(self._iu)  # (N + 1, n), (N, n)
        self._is_all = np.concatenate(self._is)
        self._p_static = self._static_parameters(base_covers, n_rows)
        self._base_covers, self._n_rows = base_covers, n_rows
        n_moving = sum(len(c.dims) for c in base_covers if (c.moving or self.robust)) * sum(n_rows)
        n_robust = n + N * n if self.robust else 0
        assert self._p_static.size + n + (N + 1) * (n + 1) + n_moving + n_robust == P.numel()
        if self.robust:  # where the per-solve parts lie in the static parameters, and the rows
            self._row_tau = self._row_times()
            self._row_stage = np.repeat(np.arange(N + 1), n_rows)
            self._row_rho = self._rho(self._row_tau)
            self._region_arrays = (
                np.array([i for i, _, _ in region], dtype=int),
                np.array([lo for _, lo, _ in region], dtype=float)[None, :],
                np.array([hi for _, _, hi in region], dtype=float)[None, :],
            )
            off = N + 5 + n
            size_t, size_r = (N + 1) * n, (N + 1) * len(region)
            self._sl_bounds = slice(off, off + 2 * size_t + 2 * size_r)
            self._sl_axes = slice(off + 2 * size_t + 2 * size_r, self._p_static.size)
        base = FATROP_OPTIONS if st.solver == "fatrop" else IPOPT_OPTIONS
        opts = _merge(base, st.solver_options)
        if st.solver == "fatrop":
            opts["equality"] = self._eq
        warm_over = st.warm_solver_options
        if warm_over is None:
            warm_over = FATROP_WARM_OPTIONS if st.solver == "fatrop" else {}
        warm_opts = _merge(opts, warm_over)
        c0 = time.perf_counter()
        if st.jit and built["serialized"] is None:
            built["serialized"] = _nlp_serialized(self._nlp)
        serialized = built["serialized"]
        self._solver, how = _nlpsol("mpc", st.solver, self._nlp, opts, st.jit, serialized)
        if warm_opts == opts:
            self._warm_solver = self._solver
        else:  # the warm-start variant: same NLP, other interior-point initialisation
            self._warm_solver, how_warm = _nlpsol("mpc", st.solver, self._nlp, warm_opts, st.jit, serialized)
            how = f"{how}, its warm-start variant {how_warm}"
        self.build_note = f"{st.solver} solver {how} in {time.perf_counter() - c0:.2f} s"
        self._solver_fast = self._fast_solver(self._solver)
        self._warm_fast = (
            self._solver_fast if self._warm_solver is self._solver else self._fast_solver(self._warm_solver)
        )

    def _symbolic_nlp(self, base_covers, region, n_s, n_rows) -> dict:
        """The NLP's expressions and constraint bounds (see :meth:`_build`)."""
        st, n, N = self.settings, self.n, self.N
        checks = self._checks
        # Parameters: measured state, deadline flags, then the static data (set once per settings).
        x_init = ca.SX.sym("x_init", n)
        active = ca.SX.sym("active", N + 1)  # 1 where the node's time is >= t_c
        xref = [ca.SX.sym(f"xref{k}", n) for k in range(N + 1)]  # reference at the node times
        hs = ca.SX.sym("h", N)  # interval lengths
        wts = ca.SX.sym("weights", 5)  # q, r, q_f, slack_l1, slack_l2
        Wp = ca.SX.sym("W", n)
        t_lo = [ca.SX.sym(f"tlo{k}", n) for k in range(N + 1)]  # tightened target per node
        t_hi = [ca.SX.sym(f"thi{k}", n) for k in range(N + 1)]
        r_lo = [ca.SX.sym(f"rlo{k}", len(region)) for k in range(N + 1)]  # tightened region
        r_hi = [ca.SX.sym(f"rhi{k}", len(region)) for k in range(N + 1)]
        axes = [  # inflated superellipse semi-axes per stage, row and obstacle
            [
                [ca.SX.sym(f"a{k}_{i}_{o}", len(c.dims)) for o, c in enumerate(base_covers)]
                for i in range(n_rows[k])
            ]
            for k in range(N + 1)
        ]
        static = [hs, wts, Wp, *t_lo, *t_hi, *r_lo, *r_hi]
        static += [a for k in range(N + 1) for row in axes[k] for a in row]
        # A moving obstacle's cover centre at every row's time: set at each solve (its motion). In
        # the offset-free structure every cover's centre is (the tube's box moves it).
        robust = self.robust
        centres = [
            [
                [
                    ca.SX.sym(f"c{k}_{i}_{o}", len(c.dims)) if (c.moving or robust) else None
                    for o, c in enumerate(base_covers)
                ]
                for i in range(n_rows[k])
            ]
            for k in range(N + 1)
        ]
        moving = [c for k in range(N + 1) for row in centres[k] for c in row if c is not None]
        dhat = ca.SX.sym("dhat", n) if robust else None  # the disturbance estimate of the prediction
        qmid = [ca.SX.sym(f"qmid{k}", n) for k in range(N)] if robust else []  # input rows' centres
        P = ca.vertcat(x_init, active, *xref, *static, *moving, *([dhat, *qmid] if robust else []))
        q, r, qf, l1, l2 = (wts[i] for i in range(5))

        X = [ca.SX.sym(f"x{k}", n) for k in range(N + 1)]
        U = [ca.SX.sym(f"u{k}", n) for k in range(N)]
        Sl = [ca.SX.sym(f"s{k}", n_s[k]) for k in range(N + 1)]
        if robust:
            xs_, us_, hs_, ds_ = self._xsym, self._usym, self._hsym, self._dsym
            F_inner_d = (
                ca.Function("F_inner_d", [xs_, us_, hs_, ds_], [ca.horzcat(*self._states_d[:-1])])
                if checks
                else None
            )

            def F_inner(xx, uu, hh):
                return F_inner_d(xx, uu, hh, dhat)

            def step(xx, uu, hh):
                return self.F_d(xx, uu, hh, dhat)

            ginv = ca.Function("ginv_q", [xs_, us_], [ca.solve(self.system.g(xs_), us_)])
        else:
            F_inner = (
                ca.Function("F_inner", [self._xsym, self._usym, self._hsym], [ca.horzcat(*self._states[:-1])])
                if checks
                else None
            )
            step = self.F
        u_rows: list[np.ndarray] = []

        def h_obstacle(cover: Superellipse, a, x, centre):
            # the cover's h(x) (Superellipse.expr) with parametric semi-axes a (and centre, moving)
            p_exp = float(cover.p)
            acc = 0
            for j, (i, m) in enumerate(zip(cover.dims, cover.center)):
                c = float(m) if centre is None else centre[j]
                acc = acc + (((x[i] - c) / a[j]) ** 2) ** (p_exp / 2)
            return (acc + 1e-16) ** (1.0 / p_exp) - 1.0

        g_parts, lbg, ubg, eq = [], [], [], []

        def add(expr, lo, hi):
            expr = ca.vec(expr)
            m = expr.numel()
            g_parts.append(expr)
            lbg.extend(np.broadcast_to(lo, (m,)).tolist())
            ubg.extend(np.broadcast_to(hi, (m,)).tolist())
            eq.extend([bool(lo == hi)] * m)

        def path(k):
            xk, sk = X[k], Sl[k]
            j = 0
            for i in range(n):  # deadline: active·(lo' − x) ≤ s, active·(x − hi') ≤ s, one slack per dim
                add(active[k] * (t_lo[k][i] - xk[i]) - sk[j], -np.inf, 0.0)
                add(active[k] * (xk[i] - t_hi[k][i]) - sk[j], -np.inf, 0.0)
                j += 1
            rows = [xk]
            if k < N and checks:
                xs = F_inner(xk, U[k], hs[k])
                rows += [xs[:, i] for i in range(checks)]
            for o, cover in enumerate(base_covers):  # one slack per obstacle row
                for i, xr in enumerate(rows):
                    add(h_obstacle(cover, axes[k][i][o], xr, centres[k][i][o]) + sk[j], 0.0, np.inf)
                    j += 1
            for m, (i, lo, hi) in enumerate(region):  # one slack per dimension
                if math.isfinite(lo):
                    add(xk[i] - r_lo[k][m] + sk[j], 0.0, np.inf)
                if math.isfinite(hi):
                    add(r_hi[k][m] - xk[i] + sk[j], 0.0, np.inf)
                j += 1
            add(sk, 0.0, np.inf)
            if k < N and st.u_max is not None:
                start = len(lbg)
                add(U[k] + ginv(xk, qmid[k]) if robust else U[k], -st.u_max, st.u_max)
                u_rows.append(np.arange(start, len(lbg)))

        J = 0
        w_parts = []
        for k in range(N):
            w_parts += [X[k], U[k], Sl[k]]
            add(X[k + 1] - step(X[k], U[k], hs[k]), 0.0, 0.0)  # gap closing first (fatrop)
            if k == 0:
                add(X[0] - x_init, 0.0, 0.0)
            path(k)
            e = X[k] - xref[k]
            # offset-free: the input beyond the estimate's steady-state input u_ss = −g(x)⁻¹ d̂
            du = U[k] + ginv(X[k], dhat) if robust else U[k]
            J += hs[k] * (q * ca.dot(Wp * e, e) + r * ca.dot(du, du))
            J += l1 * ca.sum1(Sl[k]) + l2 * ca.dot(Sl[k], Sl[k])
        w_parts += [X[N], Sl[N]]
        path(N)
        e = X[N] - xref[N]
        J += qf * ca.dot(Wp * e, e)
        J += l1 * ca.sum1(Sl[N]) + l2 * ca.dot(Sl[N], Sl[N])
        nlp = {"x": ca.vertcat(*w_parts), "p": P, "f": J, "g": ca.vertcat(*g_parts)}
        built = {"nlp": nlp, "eq": eq, "lbg": np.array(lbg), "ubg": np.array(ubg), "serialized": None}
        return {**built, "u_rows": u_rows}

    def _fast_solver(self, solver: ca.Function) -> _FastCall:
        fast = _FastCall(solver)
        fast.arg("lbg")[:] = self._lbg
        fast.arg("ubg")[:] = self._ubg
        return fast

    def _static_parameters(self, base_covers, n_rows) -> np.ndarray:
        """Grid, weights, tightened target/region bounds and inflated axes, in the order of P."""
        st, N = self.settings, self.N
        r_node = self.radius(self.tau)
        lo_T, hi_T = self.spec.target.lo_array, self.spec.target.hi_array
        shrink = st.target_margin * self._half_T[None, :] + r_node[:, None]
        cap = 0.95 * self._half_T[None, :]
        if np.any(shrink > cap):
            self._notes.append(
                "MPC: target tightening capped at 95 % of T's half-widths "
                f"(tube radius up to {r_node.max():.3g})"
            )
        shrink = np.minimum(shrink, cap)
        t_lo, t_hi = lo_T[None, :] + shrink, hi_T[None, :] - shrink
        reg = self._region
        m_reg = st.region_margin + r_node
        r_lo = np.array(
            [[lo + m_reg[k] if math.isfinite(lo) else 0.0 for _, lo, _ in reg] for k in range(N + 1)]
        )
        r_hi = np.array(
            [[hi - m_reg[k] if math.isfinite(hi) else 0.0 for _, _, hi in reg] for k in range(N + 1)]
        )
        axes = []
        for k in range(N + 1):
            for i in range(n_rows[k]):
                tr = self.tau[k] + (i * self.h[k] / st.rk4_substeps if k < N else 0.0)
                axes += [c.axes for c in self._row_covers(tr)]
        parts = [
            self.h,
            [st.q, st.r, self.q_terminal, st.slack_l1, st.slack_l2],
            self.W,
            t_lo.ravel(),
            t_hi.ravel(),
            r_lo.ravel(),
            r_hi.ravel(),
            *axes,
        ]
        return np.concatenate([np.asarray(v, dtype=float).ravel() for v in parts])

    def _ipopt_solver(self) -> ca.Function:
        if self._ipopt is None:
            over = (self.settings.solver_options or {}) if self.settings.solver == "ipopt" else {}
            self._ipopt = ca.nlpsol("mpc_ipopt", "ipopt", self._nlp, _merge(IPOPT_OPTIONS, over))
        return self._ipopt

    # --- plans and guesses --------------------------------------------------------------------

    def reset(self) -> None:
        """Forget the plan and the logs (called by the simulator before a run)."""
        self._w: np.ndarray | None = None  # current plan (accepted solve or fall-back)
        self._t_plan: float | None = None  # absolute time of the plan's node 0
        self._next_solve: float | None = None
        self.decisions: list[Decision] = []
        self.fallbacks: list[tuple[float, str]] = []
        self.max_slack: list[float] = []
        self._last_call: float | None = None
        self._periods: list[float] = []
        #: Calls at which the clip to u_max acted (the applied input left the box before it).
        self.clipped = 0
        #: The observer: current estimate d̂, the plan's d̂_p, and (t, d̂) after every call.
        self.dhat = np.zeros(self.n)
        self._dhat_plan = np.zeros(self.n)
        self.estimates: list[tuple[float, np.ndarray]] = []
        self._prev: tuple[float, np.ndarray, np.ndarray] | None = None  # (t, x, applied u)
        self._robust_state: dict | None = None  # the last solve's boxes (robust structure)
        self._capped = {"target": 0, "input": 0, "outside": 0}  # solves capped, or out of class
        self._largest = {"box": 0.0, "share": 0.0}  # the largest error box and input share
        self._beta = np.zeros(self.n)

    @property
    def solves(self) -> list[Decision]:
        """Alias of :attr:`decisions` (one record per re-solve)."""
        return self.decisions

    @property
    def failures(self) -> int:
        """Decisions whose final status (after the retries) is not success."""
        return sum(not d.success for d in self.decisions)

    def _unpack(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return w[self._ix_all], w[self._iu_all]

    def _pack(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        w = np.zeros(self.n_w)
        w[self._ix_all] = X
        w[self._iu_all] = U
        return w

    @property
    def plan(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Current plan (X (N+1, n) at times t_plan + τ, U (N, n)), or None before the first solve."""
        return None if self._w is None else self._unpack(self._w)

    def _inputs_along(self, X: np.ndarray) -> np.ndarray:
        """Inputs that move x_k to x_{k+1} in h_k at constant velocity (g(x_k) u = Δx / h_k, less
        the disturbance estimate in the offset-free structure)."""
        d = self.dhat if self.robust else 0.0
        return np.array(
            [self._ginv_xdot(X[k], (X[k + 1] - X[k]) / self.h[k] - d).full().ravel() for k in range(self.N)]
        )

    def _route(self) -> np.ndarray | None:
        """The tube centre re-timed to constant speed, sampled on [0, t_c] (None if unavailable)."""
        if self._route_cache is None:
            try:
                self._route_t = np.linspace(0.0, self.spec.t_c, 1601)
                self._route_cache = tube_centre_guess(self.spec, self._route_t)
            except PlanError as exc:  # no detour plan for this task: regulate to the target centre
                self._notes.append(f"MPC: no tube-centre route ({exc}); target centre used")
                self._route_cache = np.empty((0, self.n))
        return self._route_cache if self._route_cache.size else None

    def reference_at(self, times: np.ndarray) -> np.ndarray:
        """Reference states (len(times), n): the re-timed route (reaching c at arrival · t_c) or c."""
        times = np.asarray(times, dtype=float)
        route = self._route() if self.settings.reference == "tube" else None
        if route is None:
            return np.tile(self.centre, (times.size, 1))
        s = np.clip(times / self.settings.arrival, 0.0, self.spec.t_c)
        out = np.column_stack([np.interp(s, self._route_t, route[:, i]) for i in range(self.n)])
        out[s >= self.spec.t_c] = self.centre
        return out

    def cold_guess(self, t: float, x: np.ndarray) -> np.ndarray:
        """The cold initial guess at (t, x): the re-timed tube centre or the straight line to c."""
        route = self._route() if self.settings.guess == "tube" else None
        if route is not None:
            s = np.clip((t + self.tau) / self.settings.arrival, 0.0, self.spec.t_c)
            X = np.column_stack([np.interp(s, self._route_t, route[:, i]) for i in range(self.n)])
            X[s >= self.spec.t_c] = self.centre
        else:
            frac = np.clip(self.tau / max(self.spec.t_c - t, self.tau[-1] / 4, 1e-9), 0.0, 1.0)[:, None]
            X = x[None, :] + frac * (self.centre - x)[None, :]
        X[0] = x
        return self._pack(X, self._inputs_along(X))

    def _shifted(self, t: float, x: np.ndarray) -> np.ndarray:
        """The current plan moved onto the grid starting at t (see the module docstring)."""
        X, U = self._unpack(self._w)
        old = self._t_plan + self.tau
        new = t + self.tau
        Xn = np.column_stack([np.interp(new, old, X[:, i]) for i in range(self.n)])
        mid = t + 0.5 * (self.tau[:-1] + self.tau[1:])
        idx = np.clip(np.searchsorted(old, mid, side="right") - 1, 0, self.N - 1)
        Un = U[idx]
        Xn[0] = x
        return self._pack(Xn, Un)

    def _row_times(self) -> np.ndarray:
        """Prediction times of every obstacle row (nodes and interior checks), in P's order."""
        st, N = self.settings, self.N
        out = []
        for k in range(N + 1):
            for i in range(self._n_rows[k]):
                out.append(self.tau[k] + (i * self.h[k] / st.rk4_substeps if k < N else 0.0))
        return np.array(out)

    def _centres(self, t: float) -> np.ndarray:
        """The moving covers' centres at the rows' absolute times t + τ (empty for static tasks)."""
        moving = [c for c in self._base_covers if c.moving]
        if not moving:
            return np.zeros(0)
        times = t + self._row_times()
        per_row = np.stack([c.center_at(times) for c in moving], axis=1)  # (rows, covers, dims)
        return np.concatenate([per_row[r, o] for r in range(times.size) for o in range(len(moving))])

    def _active(self, t: float) -> np.ndarray:
        return ((t + self.tau) >= self.spec.t_c - 1e-9).astype(float)

    # --- offset-free MPC ----------------------------------------------------------------------

    def _rho(self, tau) -> np.ndarray:
        """min(τ, 1/K) (K > 0) or min(τ, solve_period): the tube's growth for a unit error rate."""
        cap = 1.0 / self.K if self.K > 0 else self.settings.solve_period
        return np.minimum(np.maximum(np.asarray(tau, dtype=float), 0.0), cap)

    def _observe(self, t: float, x: np.ndarray) -> None:
        """The lumped disturbance observer's update at a call (module docstring)."""
        prev = self._prev
        if prev is not None and t > prev[0] + 1e-12 and np.isfinite(prev[1]).all():
            t0, x0, u0 = prev
            dt = t - t0
            fast = self._step_fast
            fast.args[0][:], fast.args[1][:], fast.args[2][0] = x0, u0, dt
            fast()
            raw = (x - fast.res[0]) / dt
            alpha = 1.0 - math.exp(-dt / self.observer_time)
            self.dhat = self.dhat + alpha * (raw - self.dhat)
        self.estimates.append((t, self.dhat.copy()))

    def _box_corners(self, X: np.ndarray, R: np.ndarray) -> np.ndarray:
        """The corners X_k ± R_k of each node's error box, (nodes, 2^n, n)."""
        return X[:, None, :] + self._corners[None, :, :] * R[:, None, :]

    def _robust_terms(self, t: float, X: np.ndarray) -> dict:
        """The per-solve parameters of the offset-free structure around the warm-start nodes X."""
        st, n, N = self.settings, self.n, self.N
        prev = self._robust_state
        R = prev["R"] if prev is not None else np.zeros((N + 1, n))
        rho = self._rho(self.tau)
        for _ in range(1 if prev is not None else 2):  # a first solve: once more with its own box
            if self.gain_sigma > 0:
                C = self._box_corners(X, R).reshape(-1, n)
                g, _, _ = self._model_columns(C)
                gam = np.abs(g).sum(axis=2).reshape(N + 1, -1, n).max(axis=1)  # (N + 1, n)
                W = self.w_max + self.gain_sigma * self._u_gain * gam
            else:
                W = np.full((N + 1, n), self.w_max)
            W = np.maximum.accumulate(W, axis=0)  # the error at τ has seen every earlier rate
            d_pred = self.dhat.copy() if st.observer else np.zeros(n)  # the prediction's d̂
            d = np.clip(d_pred, -W[0], W[0])  # inside the declared class it is d̂ itself
            beta = self._beta_coef * (W + np.abs(d)[None, :])
            z_lo = np.maximum(d[None, :] - beta, -W)
            z_hi = np.minimum(d[None, :] + beta, W)
            a, b = -W - z_hi, W - z_lo  # the error-rate box of the compensated loop, per node
            R = np.maximum(-a, b) * rho[:, None]
        out = {"R": R, "a": a, "b": b, "d": d_pred, "beta": beta[0], "W": W}
        if np.any(np.abs(d_pred - d) > 1e-6 * (1.0 + W[0])):
            self._capped["outside"] += 1
        tight = 1.0 if (st.tighten and (W > 0).any()) else 0.0
        e_lo, e_hi = tight * a * rho[:, None], tight * b * rho[:, None]  # the error box per node
        # target and region rows
        half_T = self._half_T[None, :]
        s_lo = st.target_margin * half_T - e_lo
        s_hi = st.target_margin * half_T + e_hi
        cap = 0.95 * half_T
        over = np.any((s_lo > cap) | (s_hi > cap), axis=1) & (self._active(t) > 0)
        if np.any(over):  # a deadline row of this solve is tightened by less than its box
            self._capped["target"] += 1
        lo_T, hi_T = self.spec.target.lo_array, self.spec.target.hi_array
        t_lo, t_hi = lo_T[None, :] + np.minimum(s_lo, cap), hi_T[None, :] - np.minimum(s_hi, cap)
        dims, lo_r, hi_r = self._region_arrays
        r_lo = np.where(np.isfinite(lo_r), lo_r + st.region_margin - e_lo[:, dims], 0.0)
        r_hi = np.where(np.isfinite(hi_r), hi_r - st.region_margin - e_hi[:, dims], 0.0)
        out["bounds"] = np.concatenate([t_lo.ravel(), t_hi.ravel(), r_lo.ravel(), r_hi.ravel()])
        # obstacle rows: each cover moved by the error box's centre and inflated by its half-width
        stage, rr = self._row_stage, self._row_rho
        mid = tight * 0.5 * (a + b)[stage] * rr[:, None]  # (rows, n)
        half = (tight * 0.5 * (b - a)[stage] * rr[:, None]).max(axis=1)
        times = t + self._row_tau
        covers = self._base_covers
        shifted = [np.atleast_2d(c.center_at(times)) - mid[:, list(c.dims)] for c in covers]
        axes, centres = [], []
        for row in range(stage.size):
            for o, c in enumerate(self._robust_covers(float(half[row]))):
                axes.append(c.axes)
                centres.append(shifted[o][row])
        out["axes"] = np.concatenate(axes) if axes else np.zeros(0)
        out["centres"] = np.concatenate(centres) if centres else np.zeros(0)
        # input rows: the ancillary's addition q = −Δ − K e over the intervals applied before the
        # next solve, q ∈ [d − z_hi − b κ, d − z_lo − a κ] (κ = K ρ at the interval's last call)
        qmid = np.zeros((N, n))
        ub = np.full((N, n), st.u_max if st.u_max is not None else np.inf)
        if st.tighten_inputs and st.u_max is not None:
            P, dt = self.decision_period, self.control_period
            applied = [k for k in range(N) if self.tau[k] < P - 1e-9]
            last = np.array([max(min(self.tau[k + 1], P) - dt - self.tau[k], 0.0) for k in applied])
            s_last = np.array([self.tau[k] for k in applied]) + last
            kappa = self.K * self._rho(s_last) if self.K > 0 else np.zeros(len(applied))
            idx = np.array(applied)
            q_lo = d[None, :] - z_hi[idx] - b[idx] * kappa[:, None]
            q_hi = d[None, :] - z_lo[idx] - a[idx] * kappa[:, None]
            q_mid, q_half = 0.5 * (q_lo + q_hi), 0.5 * (q_hi - q_lo)
            R_in = np.maximum(-a[idx], b[idx]) * self._rho(s_last)[:, None]
            C = self._box_corners(X[idx], R_in)  # (applied, 2^n, n)
            m = C.shape[1]
            g, gi, f = self._model_columns(np.concatenate([X[idx], C.reshape(-1, n)]))
            g0, gi0, f0 = g[: len(idx)], gi[: len(idx)], f[: len(idx)]
            gic = gi[len(idx) :].reshape(len(idx), m, n, n)
            fc = f[len(idx) :].reshape(len(idx), m, n)
            eye = np.eye(n)
            share = (
                np.abs(gic) @ q_half[:, None, :, None]  # Σ_j |g⁻¹_ij| q_half,j
                + np.abs(gic @ g0[:, None] - eye).sum(axis=3, keepdims=True) * st.u_max
                + np.abs(gic - gi0[:, None]) @ np.abs(q_mid)[:, None, :, None]
                + np.abs(gic @ (f0[:, None, :] - fc)[..., None])
            )[..., 0].max(axis=1)  # (applied, n)
            floor = 0.05 * st.u_max
            if np.any(st.u_max - share < floor):
                self._capped["input"] += 1
            qmid[idx] = q_mid
            ub[idx] = np.maximum(st.u_max - share, floor)
            out["share"] = share
        out["qmid"], out["ub"] = qmid, ub
        return out

    def _robust_notes(self) -> list[str]:
        st = self.settings
        parts = []
        if st.observer:
            d = np.array2string(self.dhat, precision=3, separator=", ")
            parts.append(f"lumped disturbance observer, T = {self.observer_time:.3g} s, last d̂ = {d}")
        if self.gain_sigma > 0:
            lo, hi = self.system.gain_range
            parts.append(f"gain range [{lo:g}, {hi:g}] covered (σ = {self.gain_sigma:.3g})")
        parts.append(f"error box up to {self._largest['box']:.3g}")
        if st.tighten_inputs:
            parts.append(f"input share up to {self._largest['share']:.3g}")
        out = ["MPC offset-free: " + "; ".join(parts)]
        if self._capped["target"]:
            out.append(
                f"MPC: target tightening capped at 95 % of T's half-widths in {self._capped['target']} solves"
            )
        if self._capped["input"]:
            out.append(f"MPC: input tightening capped (5 % of u_max kept) in {self._capped['input']} solves")
        if self._capped["outside"]:
            out.append(
                f"MPC: the estimate left the declared disturbance box in {self._capped['outside']} solves "
                "(the plant is outside the declared class; the tightening does not cover it there)"
            )
        if st.u_max is not None:
            out.append(f"MPC: the clip to u_max acted at {self.clipped} calls")
        return out

    def _robust_covers(self, radius: float) -> list[Superellipse]:
        """The covers inflated by ``radius`` rounded up to 1e-3 (cached: radii repeat across solves)."""
        key = math.ceil(radius * 1e3 - 1e-9) / 1e3 if radius > 0 else 0.0
        return self._row_covers_at(key)

    def _row_covers_at(self, radius: float) -> list[Superellipse]:
        if radius not in self._cover_cache:
            st = self.settings
            self._cover_cache[radius] = robust_covers(
                self.spec, radius, margin=st.obstacle_margin, p=st.superellipse_p
            )
        return self._cover_cache[radius]

    def _robust_parameters(self, t: float, x: np.ndarray, X: np.ndarray) -> np.ndarray:
        """The offset-free structure's parameter vector at (t, x), with X the warm-start nodes; the
        input rows' bounds are set in lbg/ubg."""
        terms = self._robust_terms(t, X)
        self._pending = terms  # installed with the plan it was solved for (:meth:`solve`)
        ps = self._p_static.copy()
        ps[self._sl_bounds] = terms["bounds"]
        ps[self._sl_axes] = terms["axes"]
        if self._u_rows:
            ub = terms["ub"]
            for k, rows in enumerate(self._u_rows):
                self._lbg[rows], self._ubg[rows] = -ub[k], ub[k]
            for fast in {id(f): f for f in (self._solver_fast, self._warm_fast)}.values():
                fast.arg("lbg")[:] = self._lbg
                fast.arg("ubg")[:] = self._ubg
        parts = [x, self._active(t), self.reference_at(t + self.tau).ravel(), ps, terms["centres"]]
        return np.concatenate([*parts, terms["d"], terms["qmid"].ravel()])

    # --- solving ------------------------------------------------------------------------------

    def _run(self, solver: ca.Function | _FastCall, w0: np.ndarray, p: np.ndarray, kind: str):
        try:
            if isinstance(solver, _FastCall):  # the same solve on bound arrays
                solver.arg("x0")[:] = w0
                solver.arg("p")[:] = p
                solver()
            else:
                res = solver(x0=w0, p=p, lbg=self._lbg, ubg=self._ubg)
        except RuntimeError as exc:  # e.g. a non-finite evaluation: a failure like any other
            self._native = math.nan
            return False, f"{kind}: exception {str(exc).strip().splitlines()[-1][:100]}", None, 0
        stats = solver.stats()
        self._native = _solver_time(stats)
        status = str(stats.get("return_status", "unknown"))
        if kind.startswith("fatrop"):
            status = f"{status} ({stats.get('unified_return_status', '?')})"
        if isinstance(solver, _FastCall):
            w = solver.out("x").copy()
        else:
            w = np.asarray(res["x"].full()).ravel()
        ok = bool(stats.get("success", False)) and bool(np.all(np.isfinite(w)))
        return ok, f"{kind}: {status}", w, int(stats.get("iter_count", 0))

    def solve(self, t: float, x: np.ndarray) -> bool:
        """Re-solve at (t, x) with retries; install the new plan (or the fall-back). True on success."""
        st = self.settings
        x = np.asarray(x, dtype=float).reshape(-1)
        have_plan = self._w is not None
        warm = self._shifted(t, x) if (have_plan and st.warm_start) else None
        if self.robust:  # the boxes around the plan the solve starts from (or the cold guess)
            start = (
                warm if warm is not None else (self._shifted(t, x) if have_plan else self.cold_guess(t, x))
            )
            p = self._robust_parameters(t, x, self._unpack(start)[0])
        else:
            p = np.concatenate(
                [
                    x,
                    self._active(t),
                    self.reference_at(t + self.tau).ravel(),
                    self._p_static,
                    self._centres(t),
                ]
            )
        attempts: list[tuple[str, np.ndarray | None]] = []
        primary = st.solver
        attempts.append((primary, warm))  # None: cold guess (built lazily)
        if st.retry:
            if warm is not None:
                attempts.append((primary, None))
            if primary != "ipopt":
                attempts.append(("ipopt", warm))
        c0, p0 = time.perf_counter(), time.process_time()
        ok, status, w, iters, retries, native = False, "", None, 0, -1, 0.0
        for kind, w0 in attempts:
            retries += 1
            if w0 is None:
                w0 = self.cold_guess(t, x)
            cold = w0 is not warm
            if kind == primary:
                solver = self._solver_fast if cold else self._warm_fast
            else:
                solver = self._ipopt_solver()
            label = kind + (" (cold)" if cold else "")
            ok, status, w, it = self._run(solver, w0, p, label)
            iters += it
            native += self._native
            if ok:
                break
        dt, cpu = time.perf_counter() - c0, time.process_time() - p0
        self.decisions.append(Decision(float(t), status, ok, dt, retries, iters, cpu, native))
        if ok:
            self._w, self._t_plan = w, float(t)
            if self.robust:  # the plan's estimate, boxes and the bound of the estimate's change
                pend = self._robust_state = self._pending
                self._dhat_plan, self._beta = pend["d"], pend["beta"]
                big = self._largest
                big["box"] = max(big["box"], float(pend["R"].max()))
                big["share"] = max(big["share"], float(pend.get("share", np.zeros(1)).max()))
            self._XU = self._unpack(w)  # unpacked once: the tracking calls read it at every sample
            self.max_slack.append(float(w[self._is_all].max()))
            return True
        if have_plan:
            self.fallbacks.append((float(t), f"{status}: previous plan kept"))
            return False
        self.fallbacks.append((float(t), f"{status}: no plan, u = 0"))
        return False

    def __call__(self, t: float, x: np.ndarray) -> np.ndarray:
        t = float(t)
        x = np.asarray(x, dtype=float).reshape(-1)
        if self._last_call is not None and t > self._last_call:
            if len(self._periods) < 64:
                self._periods.append(t - self._last_call)
        self._last_call = t
        if not np.isfinite(x).all():
            return np.zeros(self.n)
        if self.settings.observer:
            self._observe(t, x)
        if self._next_solve is None or t >= self._next_solve - 1e-9:
            period = self.settings.solve_period
            self._next_solve = (math.floor(t / period + 1e-9) + 1) * period
            self.solve(t, x)
        u = self._tracked(t, x)
        u_max = self.settings.u_max
        if u_max is not None:
            if np.any(np.abs(u) > u_max * (1 + 1e-9)):
                self.clipped += 1
            u = np.clip(u, -u_max, u_max)
        u = u if np.isfinite(u).all() else np.zeros(self.n)
        if self.settings.observer:
            self._prev = (t, x.copy(), u.copy())
        return u

    def _tracked(self, t: float, x: np.ndarray) -> np.ndarray:
        """The plan's input at t, corrected by the ancillary feedback (hold it if K = 0)."""
        if self._w is None:
            return np.zeros(self.n)
        X, U = self._XU
        s = t - self._t_plan
        k = min(max(bisect.bisect_right(self._tau_list, s) - 1, 0), self.N - 1)
        if self.K == 0:
            return U[k].copy()
        if self.robust:  # [x, x_k, u_k, s - τ_k, K, d_p, Δ]: the plan's estimate and its change
            n, fast = self.n, self._track_d_fast
            arg = fast.args[0]
            arg[:n] = x
            arg[n : 2 * n] = X[k]
            arg[2 * n : 3 * n] = U[k]
            arg[3 * n] = s - self._tau_list[k]
            arg[3 * n + 2 : 4 * n + 2] = self._dhat_plan
            arg[4 * n + 2 :] = np.clip(self.dhat - self._dhat_plan, -self._beta, self._beta)
            fast()
            return fast.res[0].copy()
        n, arg = self.n, self._track_arg  # [x, x_k, u_k, s - τ_k, K] (K set once)
        arg[:n] = x
        arg[n : 2 * n] = X[k]
        arg[2 * n : 3 * n] = U[k]
        arg[3 * n] = s - self._tau_list[k]
        self._track_fast()
        return self._track_out.copy()

    # --- the worst-case disturbance for this method (stt_sym.task.disturbances.Worst) ----------

    @property
    def worst_near(self) -> float:
        """ν = r̄ + w̄ P: the margin within which the worst push goes for a constraint (r̄ = r(τ_N)
        the largest tightening, P the decision period)."""
        return float(self.radius(self.tau[-1])) + self.w_max * self.decision_period

    def worst_push(self, t, x):
        """MPC's hardest push, as a CasADi expression of symbolic t and x: down the gradient of
        its nearest tightened constraint where the error can reach it before the next decision,
        against its cost-to-go elsewhere.

        The constraints are the rows of the plan's first node, tightened by r₁ = r(τ₁) (the rows
        of later nodes are the same sets shrunk further, so their nearest member points the same
        way; offset-free MPC's box at d̂ = 0 and the nominal gain is this radius): every obstacle
        cover inflated by r₁ plus ``obstacle_margin``, h_j(t, x) = ‖(x − m_j(t))/a_j‖_p − 1 ≥ 0
        (a moving obstacle's at its position at t); every face of the model's region shrunk by
        ``region_margin`` + r₁; and from t_c on (the deadline rows are active) every face of T
        shrunk by ``target_margin`` · its half-width + r₁ (capped at 95 % of it, as the rows are).
        Each margin is measured in the box norm of w to first order, μ_j = h_j / ‖∂h_j/∂x‖₁ (a
        face's is its distance; w at the bound closes μ_j at speed w̄), and j* has the smallest.
        Where

            μ_{j*} < ν = r̄ + w̄ P

        (r̄ = r(τ_N) the largest tightening the plan budgets for the error, w̄ P what the push adds
        before MPC decides again) the push can carry the state past what the tightening holds in
        reserve: v = −∂h_{j*}/∂x, and w = w̄ sign(v) lowers h_{j*} fastest (ḣ falls by
        w̄ ‖∂h‖₁; inside a cover: deeper). Elsewhere no row is within the error's reach and
        v = +W (x − x_ref(t + τ_N)), the gradient of the LQ cost-to-go q_f ‖x − x_ref‖²_W
        toward the reference at the horizon's end (the route re-timed to reach c at
        ``arrival`` · t_c, then c; c with ``reference="target"``), the w that undoes the plan's
        progress fastest. Finite everywhere: μ's denominator is floored, h's root is offset
        (:mod:`comparisons.obstacles`) and v divides by nothing. Built once on symbols and called
        on t, x (expressions too: an integrator's stages)."""
        if self._worst_fn is None:
            ts, xs = ca.SX.sym("t"), ca.SX.sym("x", self.n)
            self._worst_fn = ca.Function("mpc_worst_push", [ts, xs], [self._worst_push(ts, xs)])
        return self._worst_fn(t, x)

    def _worst_rows(self):
        """The first node's tightened rows of :meth:`worst_push`: the covers, the region's and T's
        faces (dimension, bound, side), and r₁."""
        st, n = self.settings, self.n
        r1 = float(self.radius(self.tau[1]))
        covers = self._row_covers(float(self.tau[1]))
        region = []
        for i, lo, hi in self._region:
            if math.isfinite(lo):
                region.append((i, lo + st.region_margin + r1, -1.0))
            if math.isfinite(hi):
                region.append((i, hi - st.region_margin - r1, 1.0))
        shrink = np.minimum(st.target_margin * self._half_T + r1, 0.95 * self._half_T)
        lo_T, hi_T = self.spec.target.lo_array + shrink, self.spec.target.hi_array - shrink
        target = [(i, float(lo_T[i]), -1.0) for i in range(n)] + [(i, float(hi_T[i]), 1.0) for i in range(n)]
        return covers, region, target, r1

    def _worst_goal(self, t):
        """x_ref(t + τ_N) as expressions of t: linear between the route's samples, c beyond."""
        s = t + float(self.tau[-1])
        route = self._route() if self.settings.reference == "tube" else None
        if route is None:
            return ca.DM(self.centre)
        times = self._route_t * self.settings.arrival
        ref = self.reference_at(times)
        times = np.append(times, times[-1] + 1.0)
        ref = np.vstack([ref, self.centre])
        s = ca.fmin(ca.fmax(s, 0.0), float(times[-1]))
        return ca.vertcat(
            *[ca.interpolant(f"mpc_ref{i}", "linear", [times], ref[:, i])(s) for i in range(self.n)]
        )

    def _worst_push(self, t: ca.SX, x: ca.SX) -> ca.SX:
        n = self.n
        covers, region, target, _ = self._worst_rows()
        eye = np.eye(n)
        rows = []  # (μ, v): the margin in w's box norm and the direction that lowers it
        for c in covers:
            h = c.expr(x, t)
            dh = ca.gradient(h, x)
            rows.append((h / ca.fmax(ca.sum1(ca.fabs(dh)), 1e-12), -dh))
        for i, bound, side in region:
            rows.append((side * (bound - x[i]), ca.DM(side * eye[i])))
        late = t >= self.spec.t_c - 1e-9  # the deadline rows hold from t_c on
        for i, bound, side in target:
            rows.append((ca.if_else(late, side * (bound - x[i]), 1e30), ca.DM(side * eye[i])))
        away = ca.DM(self.W) * (x - self._worst_goal(t))  # ½ ∂/∂x ‖x − x_ref‖²_W
        best_m, best_v = rows[0]
        for m, v in rows[1:]:
            lower = m < best_m
            best_m = ca.if_else(lower, m, best_m)
            best_v = ca.if_else(lower, v, best_v)
        return ca.if_else(best_m < self.worst_near, best_v, away)

    def worst_key(self) -> tuple:
        """The push's numbers: the tightened rows, the reach ν, the cost-to-go's reference."""
        covers, region, target, r1 = self._worst_rows()
        covers = tuple(
            (c.name, c.dims, c.center.tobytes(), c.axes.tobytes(), float(c.p), c.obstacle) for c in covers
        )
        st = self.settings
        route = self._route() if st.reference == "tube" else None
        ref = (st.reference, st.arrival, None if route is None else route.tobytes())
        return (
            "mpc tightened constraint, else its cost-to-go",
            self.system,
            covers,
            tuple(region),
            tuple(target),
            (r1, self.worst_near, float(self.tau[-1]), float(self.spec.t_c)),
            self.W.tobytes(),
            self.centre.tobytes(),
            ref,
        )

    # --- reporting ----------------------------------------------------------------------------

    def notes(self) -> list[str]:
        """Summary lines (copied into the simulation result by :func:`stt_sym.sim.simulate.simulate`)."""
        st = self.settings
        head = (
            f"MPC ({st.solver}{', JIT' if st.jit else ''}, N={self.N}, horizon {self.tau[-1]:g} s, "
            f"first interval {self.h[0]:.3g} s, re-solve every {st.solve_period:g} s, K={self.K:g}, "
            f"w̄={self.w_max:g}, "
            + (
                "error box per solve)"
                if self.robust
                else f"tube radius <= {float(self.radius(self.tau[-1])):.3g})"
            )
        )
        out = [head, *dict.fromkeys(self._notes)]
        if self.robust:
            out += self._robust_notes()
        if self._periods and self.K > 0 and self.K * float(np.median(self._periods)) > 1 + 1e-9:
            out.append(
                f"MPC: K·(call period {np.median(self._periods):g} s) > 1: "
                "the tube radius bound does not hold"
            )
        if not self.decisions:
            return [*out, "MPC: no solves"]
        times = np.array([d.solve_time for d in self.decisions]) * 1e3
        cpu = np.array([d.cpu_time for d in self.decisions]) * 1e3
        retried = sum(d.retries > 0 for d in self.decisions)
        out += [
            f"MPC: {len(self.decisions)} solves, {retried} retried, {self.failures} failed after retries, "
            f"{len(self.fallbacks)} fall-backs",
            f"MPC solve time [ms]: median {np.median(times):.2f}, p90 {np.percentile(times, 90):.2f}, "
            f"max {times.max():.2f}; CPU median {np.median(cpu):.2f} ({self.build_note})",
        ]
        if self.max_slack:
            out.append(f"MPC max slack of an accepted plan: {max(self.max_slack):.3g}")
        statuses = sorted({d.status for d in self.decisions if not d.success})
        if statuses:
            out.append("MPC failure statuses: " + ", ".join(statuses))
        return out
