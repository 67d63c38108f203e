"""Task specifications: boxes, the RAS task and its settings, loaded from TOML.

A :class:`Spec` is the single input of the pipeline (spec → plan → tube → controller → simulation /
C code). It is a frozen value object that validates itself on construction, so every later stage can
assume a well-formed task. All validation errors are :class:`~stt_sym.errors.SpecError` with a
one-line message naming the field.
"""

from __future__ import annotations

import difflib
import math
import sys
import tomllib
from dataclasses import dataclass, field, fields, replace
from functools import cached_property
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from stt_sym.errors import SpecError
from stt_sym.task.obstacles import Obstacle
from stt_sym.task.values import MAX_COORDINATE, number, shown, string
from stt_sym.task.values import vector as _vector

__all__ = [
    "Box",
    "ControllerSettings",
    "DisturbanceSettings",
    "SimulationSettings",
    "Spec",
    "SystemSettings",
    "TubeSettings",
    "builtin_spec_path",
    "builtin_specs",
    "load_spec",
    "max_disturbance",
    "spec_from_dict",
]

TUBE_KINDS = ("smooth", "closed-form", "circumvent", "optimal")
#: ``tube.kind`` may also be "auto": the smooth tube where the detour planner has a plan for the
#: task, else the minimum-effort tube, which keeps clear of every obstacle by itself.
TUBE_KIND_CHOICES = ("auto", *TUBE_KINDS)
#: Deadlines outside this range [s] are refused (subnormal or astronomically long).
MIN_T_C, MAX_T_C = 1e-6, 1e9
#: A tube narrower than this times (1 + the largest |coordinate| of S, T) is numerically meaningless.
MIN_RELATIVE_WIDTH = 1e-9
#: Tube time scales (v, δt, Δ) below this times t_c have no distinct floating-point times.
MIN_RELATIVE_TIME = 1e-12
#: The same two tolerances bound the obstacles, on the arena's scale L = 1 + the largest |coordinate|
#: of S, T and the obstacles at t = 0 (:attr:`Spec.arena_scale`), and on t_c: refused are an obstacle
#: thinner than MIN_RELATIVE_WIDTH · L (a box's hi - lo, a disk's diameter), a ``tube.d_u`` or an
#: push ``disturbance.near`` below MIN_RELATIVE_WIDTH · L, a path step below
#: MIN_RELATIVE_TIME · t_c, and a speed (a velocity entry, a path segment's slope) above
#: L / (MIN_RELATIVE_TIME · t_c): faster, the obstacle crosses the arena in less than the shortest
#: time a tube resolves.
#: Most periods (or switches) of the disturbance in a run, frequency × simulation.horizon × t_c: the
#: run's own sample cap (stt_sym.sim.simulate.MAX_SAMPLES); gusts at 1e9 Hz would be 1e10 times.
MAX_DISTURBANCE_PERIODS = 2_000_000
#: Least input-gain factor of ``system.gain_range``: relative 1e-9 of the model's own input gain
#: (at a subnormal factor h · g underflows to 0 and the law's design divides by it).
MIN_GAIN = 1e-9
#: Widest input-gain range, hi / lo, of ``system.gain_range`` and of the declared
#: ``system.g_diag_min`` .. ``g_diag_max``: no gain certifies a wider one (the one-step contraction
#: max |1 - κ h g| over the range is then within 2e-6 of 1). A declared g_ii has the model's units,
#: so only its range is judged, and its least value must be a normal double (a subnormal one has
#: lost its precision).
MAX_GAIN_RATIO = 1e6
#: How the messages name the scale of lengths: 1 + the largest |coordinate| (of S, T and, for the
#: obstacles' lengths, the obstacles).
_SCALE = "(1 + largest |coordinate|)"
#: Largest gain κ: beyond it u = -κ ξ ε overflows near the tube's boundary.
MAX_KAPPA = 1e6
SMOOTH_MODES = ("guarded", "paper")
DIMENSION_RULES = ("safe", "paper")
SIDES = ("auto", "L", "U")
#: Half-width of the minimum-effort tube: a spline of its own (``variable``), w/2 throughout
#: (``constant``), or ``auto``: variable in continuous time, constant for a sampled-data design
#: (:meth:`Spec.for_sampled_design`; docs/design.md §8).
WIDTH_MODES = ("auto", "variable", "constant")
#: Defaults of ``tube.min_half_width`` and ``tube.max_half_width`` as multiples of w/2
#: (docs/design.md §8: the effort these buy and the disturbance they leave room for).
MIN_HALF_WIDTH_FRACTION = 0.5
MAX_HALF_WIDTH_FACTOR = 2.0
#: Largest ``tube.max_width_factor`` accepted.
MAX_WIDTH_FACTOR_LIMIT = 100.0
DISTURBANCE_KINDS = ("none", "sinusoidal", "random", "bias", "gust", "bang-bang", "push", "worst")
#: Earlier names of disturbance kinds, accepted wherever a kind is read and mapped to the name.
DISTURBANCE_ALIASES = {"adversarial": "push"}


def disturbance_kind(kind):
    """The kind named by ``kind``: an earlier name (:data:`DISTURBANCE_ALIASES`) mapped to the
    current one, anything else as given (checked where it is used)."""
    return DISTURBANCE_ALIASES.get(kind, kind) if isinstance(kind, str) else kind


#: Built-in plant models (built in :mod:`stt_sym.task.systems`; listed here so the spec needs no model).
SYSTEM_NAMES = ("omni", "integrator", "skewed-integrator", "van-der-pol")
#: Robots whose task is over an output of a larger state (:mod:`stt_sym.task.robots`): the sets,
#: obstacles and tube are over the position; the state adds the heading (the unicycle's inputs are
#: (v, ω)) or the velocities (the double integrator q″ = u, one input per position,
#: :mod:`stt_sym.task.second_order`).
ROBOT_MODELS = ("unicycle", "double_integrator", "planar_arm")
#: State dimension of each robot model for its k-dimensional position sets.
ROBOT_STATES = {
    "unicycle": lambda k: k + 1,
    "double_integrator": lambda k: 2 * k,
    "planar_arm": lambda k: 2 * k,
}
#: Input names of each robot model (for messages and trajectory columns); the double integrator's
#: are u1 … uk, one per position (:func:`robot_inputs`).
ROBOT_INPUTS = {"unicycle": ("v", "omega"), "planar_arm": ("tau1", "tau2")}
#: Robot models whose state holds velocities (``system.v_max`` bounds them).
VELOCITY_MODELS = ("double_integrator", "planar_arm")
#: The planar arm's keys (:mod:`stt_sym.task.planar_arm`): two links, their lengths and the point
#: masses at their ends, gravity along −y of the arm's plane.
ARM_KEYS = ("lengths", "masses", "gravity")
#: Standard gravity [m/s²], the planar arm's default.
GRAVITY = 9.81


def robot_inputs(model: str, k: int) -> tuple[str, ...]:
    """The input names of robot ``model`` over k-dimensional positions."""
    if model == "double_integrator":
        return tuple(f"u{i + 1}" for i in range(k))
    return ROBOT_INPUTS[model]


#: Control laws: the paper's barrier law, its bounded-gain variant, or chosen from the period.
LAWS = ("auto", "paper", "bounded", "feedforward", "soft")
#: How the STT law's output v becomes the input u: ``identity`` (u = v, model-free: the paper's
#: law) or ``inverse`` (u = ĝ(x)⁻¹ v through the nominal model's input matrix).
INPUT_MAPS = ("identity", "inverse")


def max_disturbance(t_end: float) -> float:
    """The largest disturbance bound w̄ with meaning over a run of ``t_end`` s: MAX_COORDINATE / t_end.

    The disturbance alone moves the state by up to w̄ · t_end; past MAX_COORDINATE no task has
    coordinates (:mod:`stt_sym.task.checks`).
    """
    return MAX_COORDINATE / t_end


def _positive(name: str, value: Any, *, allow_zero: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise SpecError(f"{name}: expected a number, got {shown(value)}")
    v = float(value)
    if not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        expected = "a finite number >= 0" if allow_zero else "a finite number > 0"
        raise SpecError(f"{name}={value!r}: expected {expected}")
    return v


def _choice(name: str, value: Any, options: tuple[str, ...]) -> str:
    if value not in options:
        near = difflib.get_close_matches(str(value), options, n=1)
        hint = f" (did you mean {near[0]!r}?)" if near else ""
        raise SpecError(f"{name}={value!r}: expected one of {', '.join(map(repr, options))}{hint}")
    return value


def _half_widths(name: str, value: Any) -> float | tuple[float, ...] | None:
    """None, one finite number > 0, or a non-empty list of them (as a tuple)."""
    if value is None:
        return None
    if isinstance(value, (list, tuple)):
        if not value:
            raise SpecError(f"{name}=[]: expected a number > 0 or one per dimension")
        return tuple(_positive(f"{name}[{i}]", v) for i, v in enumerate(value))
    return _positive(name, value)


@dataclass(frozen=True)
class Box:
    """Axis-aligned box ``[lo_1, hi_1] × … × [lo_n, hi_n]``.

    Bounds may be ``±inf`` only where ``allow_inf`` (obstacles unbounded in a dimension); they are
    never NaN, and ``lo_i < hi_i`` strictly (a degenerate box has no interior).
    """

    lo: tuple[float, ...]
    hi: tuple[float, ...]
    name: str = "box"
    allow_inf: bool = False

    def __post_init__(self) -> None:
        lo = _vector(f"{self.name}.lo", self.lo, allow_inf=self.allow_inf)
        hi = _vector(f"{self.name}.hi", self.hi, allow_inf=self.allow_inf)
        if len(lo) != len(hi):
            raise SpecError(
                f"{self.name}: lo has {len(lo)} entries but hi has {len(hi)}; expected equal lengths"
            )
        for i, (a, b) in enumerate(zip(lo, hi)):
            if a > b:
                raise SpecError(f"{self.name}: lo={a:g} > hi={b:g} in x{i + 1}")
            if a == b:
                raise SpecError(f"{self.name}: lo=hi={a:g} in x{i + 1} is a degenerate (empty) box")
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)

    @property
    def n(self) -> int:
        return len(self.lo)

    @property
    def lo_array(self) -> np.ndarray:
        return np.array(self.lo)

    @property
    def hi_array(self) -> np.ndarray:
        return np.array(self.hi)

    @property
    def center(self) -> np.ndarray:
        return 0.5 * (self.lo_array + self.hi_array)

    def contains(self, x: Any, *, strict: bool = False) -> bool:
        x = np.asarray(x, dtype=float)
        if strict:
            return bool(np.all((self.lo_array < x) & (x < self.hi_array)))
        return bool(np.all((self.lo_array <= x) & (x <= self.hi_array)))

    def intersects(self, other: Box) -> bool:
        """True when the closed boxes share a point."""
        return bool(np.all((self.lo_array <= other.hi_array) & (other.lo_array <= self.hi_array)))


def _optional_number(name: str, value: Any, *, allow_inf: bool = False) -> float | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise SpecError(f"{name}: expected a number, got {shown(value)}")
    v = float(value)
    if math.isnan(v) or v < 0 or (math.isinf(v) and not allow_inf):
        raise SpecError(f"{name}={value!r}: expected a finite number >= 0")
    return v


def _limits(name: str, value: Any) -> tuple[float, ...]:
    """A non-empty list of input limits: numbers, ±inf allowed, never NaN."""
    if isinstance(value, (str, bytes)) or not isinstance(value, (list, tuple)) or not value:
        raise SpecError(f"{name}={shown(value)}: expected a number or a list of numbers, one per input")
    out = []
    for j, v in enumerate(value):
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or math.isnan(v):
            raise SpecError(f"{name}[{j}]={shown(v)}: expected a number (inf: no limit)")
        out.append(float(v))
    return tuple(out)


def gain_range(name: str, value: Any) -> tuple[float, float]:
    """A model range [lo, hi] of input-gain factors: two finite numbers with 0 < lo <= hi."""
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != 2:
        raise SpecError(f"{name}={value!r}: expected [lo, hi], two numbers with 0 < lo <= hi")
    lo, hi = (_positive(name, v) for v in value)
    if lo < MIN_GAIN:
        raise SpecError(
            f"{name}=[{number(lo)}, {number(hi)}]: expected factors of at least {MIN_GAIN:g} (of the model's "
            "own input gain)"
        )
    if lo > hi:
        raise SpecError(f"{name}=[{lo:g}, {hi:g}]: expected lo <= hi")
    if hi / lo > MAX_GAIN_RATIO:
        raise SpecError(
            f"{name}=[{lo:g}, {hi:g}]: expected hi / lo <= {MAX_GAIN_RATIO:g} (no gain certifies a wider "
            "range)"
        )
    return (lo, hi)


@dataclass(frozen=True)
class SystemSettings:
    """Which built-in model the task is posed for, and optionally its stated bounds.

    The stated bounds are what the sampled-data certificate (:mod:`stt_sym.verify.sampled`) may assume of
    the plant over the whole state space: g_ii ∈ [``g_diag_min``, ``g_diag_max``],
    |g_ij| ≤ ``g_offdiag_max`` (j ≠ i) and |f_i| ≤ ``drift_max``. Built-in models declare their own
    (tighter, over each box the tube visits); stating them here replaces those. The controller
    never uses them.

    ``gain_range = [lo, hi]`` declares the model's uncertainty: the plant's g is the model's g times
    a factor in [lo, hi] per input (default [1, 1]: the model as stated). The sampled-data
    certificate and the law's gain hold over the whole range (:meth:`ControlAffineSystem.with_gain_range`);
    the baselines keep the nominal model and may use the range for their margins.
    """

    model: str | None = None  # None: "omni" for 3-D sets (the paper's robot), else "integrator"
    g_diag_min: float | None = None
    g_diag_max: float | None = None
    g_offdiag_max: float | None = None
    drift_max: float | None = None
    gain_range: tuple[float, float] = (1.0, 1.0)
    #: A robot's body: a disk of this radius around its position (0: a point); robots only.
    body_radius: float = 0.0
    #: The unicycle's look-ahead distance ℓ [m] (None: chosen from its limits, :mod:`stt_sym.task.robots`).
    lookahead: float | None = None
    #: A differential drive's wheels: radius [m], axle length [m] and largest wheel speed [rad/s];
    #: all three or none, and then the (v, ω) box follows from them (u_min / u_max not given).
    wheel_radius: float | None = None
    axle_length: float | None = None
    wheel_speed_max: float | None = None
    #: A second-order robot's speed limit |q′_i| ≤ v_max (one number, or one per position), kept
    #: by the certificate (:mod:`stt_sym.task.second_order`); models with velocities only.
    v_max: float | tuple[float, ...] | None = None
    #: The planar arm's links [m], the point masses at their ends [kg] (two each) and gravity
    #: [m/s²] (None: 9.81; 0: a horizontal arm); ``gain_range`` is the declared range of the masses.
    lengths: tuple[float, ...] | None = None
    masses: tuple[float, ...] | None = None
    gravity: float | None = None

    @property
    def robot(self) -> bool:
        """Whether the model is a robot whose sets are over an output (:data:`ROBOT_MODELS`)."""
        return self.model in ROBOT_MODELS

    def __post_init__(self) -> None:
        if self.model is not None:
            _choice("system.model", self.model, SYSTEM_NAMES + ROBOT_MODELS)
        object.__setattr__(
            self, "body_radius", _positive("system.body_radius", self.body_radius, allow_zero=True)
        )
        for name in ("lookahead", "wheel_radius", "axle_length", "wheel_speed_max"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, _positive(f"system.{name}", value))
        wheels = [getattr(self, k) is not None for k in ("wheel_radius", "axle_length", "wheel_speed_max")]
        if any(wheels) and not all(wheels):
            raise SpecError(
                "system: wheel limits need wheel_radius, axle_length and wheel_speed_max together"
            )
        arm = [k for k in ARM_KEYS if getattr(self, k) is not None]
        if arm and self.model != "planar_arm":
            raise SpecError(f"system.{arm[0]}: only for model 'planar_arm'; model {self.model!r} has none")
        for name in ("lengths", "masses"):
            value = getattr(self, name)
            if self.model == "planar_arm" and value is None:
                raise SpecError(f"system.{name}: missing; a planar_arm states its two links' {name}")
            if value is not None:
                if isinstance(value, (str, bytes)) or not isinstance(value, (list, tuple)):
                    raise SpecError(f"system.{name}={shown(value)}: expected a list of two numbers > 0")
                if len(value) != 2:
                    raise SpecError(f"system.{name}: planar_arm has {len(value)} joints, expected 2")
                v = tuple(_positive(f"system.{name}[{i}]", x) for i, x in enumerate(value))
                object.__setattr__(self, name, v)
        if self.gravity is not None:
            object.__setattr__(self, "gravity", _positive("system.gravity", self.gravity, allow_zero=True))
        robot_only = [k for k in ("lookahead", "wheel_radius") if getattr(self, k) is not None]
        if self.body_radius > 0:
            robot_only.insert(0, "body_radius")
        if self.v_max is not None:
            if isinstance(self.v_max, (list, tuple)):
                if not self.v_max:
                    raise SpecError("system.v_max: expected a number > 0 or a list of them")
                v = tuple(_positive(f"system.v_max[{i}]", x) for i, x in enumerate(self.v_max))
            else:
                v = _positive("system.v_max", self.v_max)
            object.__setattr__(self, "v_max", v)
            if self.model is not None and self.model not in VELOCITY_MODELS:
                raise SpecError(
                    f"system.v_max: model {self.model!r} has no velocities in its state; expected v_max "
                    f"only for {', '.join(VELOCITY_MODELS)}"
                )
        if robot_only and self.model is not None and not self.robot:
            raise SpecError(
                f"system.{robot_only[0]}: only for a robot model ({', '.join(ROBOT_MODELS)}); "
                f"model {self.model!r} has none"
            )
        object.__setattr__(self, "gain_range", gain_range("system.gain_range", self.gain_range))
        for name in ("g_diag_min", "g_diag_max", "g_offdiag_max", "drift_max"):
            object.__setattr__(self, name, _optional_number(f"system.{name}", getattr(self, name)))
        lo, hi = self.g_diag_min, self.g_diag_max
        given = [v is not None for v in (lo, hi, self.g_offdiag_max, self.drift_max)]
        if any(given) and not (given[0] and given[1]):
            raise SpecError(
                "system: declared bounds need both g_diag_min and g_diag_max "
                "(g_offdiag_max and drift_max default to 0)"
            )
        if lo is not None and not 0 < lo <= hi:
            raise SpecError(
                f"system.g_diag_min={lo:g}: expected 0 < g_diag_min <= g_diag_max={hi:g} "
                "(Assumption 2 needs a positive input gain)"
            )
        if lo is not None and hi / lo > MAX_GAIN_RATIO:
            raise SpecError(
                f"system.g_diag_min={number(lo)}: expected g_diag_max / g_diag_min <= {MAX_GAIN_RATIO:g}, "
                f"got {number(hi)} / {number(lo)} (no gain certifies a wider range)"
            )
        if lo is not None and lo < sys.float_info.min:
            raise SpecError(
                f"system.g_diag_min={number(lo)}: expected a normal double >= {sys.float_info.min:.3g} (a "
                "subnormal gain has lost its precision)"
            )

    def declared_bounds(self) -> tuple[float, float, float, float] | None:
        """(g_diag_min, g_diag_max, g_offdiag_max, drift_max) if the task states them, else None."""
        if self.g_diag_min is None:
            return None
        return (self.g_diag_min, self.g_diag_max, self.g_offdiag_max or 0.0, self.drift_max or 0.0)


#: The paper's transition timing (Δ, δt, v) [s], the default of a task that leaves it unset.
DEFAULT_TIMING = (4.0, 0.5, 0.1)


@dataclass(frozen=True)
class TubeSettings:
    """Tube construction parameters; the paper leaves most of them unstated (paper/NOTES.md).

    Attributes
    ----------
    kind : {"auto", "smooth", "closed-form", "circumvent", "optimal"}
        ``auto`` (default): the smooth tube when the detour planner finds a plan for the task,
        otherwise the minimum-effort tube (e.g. around moving disks no detour clears); a task that
        names a kind gets that kind, or its refusal.
    mode : {"guarded", "paper"}
        Only for ``kind="smooth"``: the paper's adaptive ODE literally, or with the guards of
        docs/design.md §2.7.
    rule : {"safe", "paper"}
        Dimension rule of the avoidance plan (docs/design.md §2.4).
    delta : float
        Transition margin Δ [s] before and after each hold (paper: Δ).
    delta_t : float
        Buffer δt [s] of the α weights (paper: δt < Δ).
    v : float
        Steepness v [s] of s(t) = 0.5 tanh(t/v) (paper: v).
    d_u : float
        Clearance d_U kept from every obstacle (paper: d_U^(j)), in state units.
    target_margin : float
        Fraction of T's half-width kept as slack: d_T = (1 - target_margin) · half-width.
    sides : tuple of {"auto", "L", "U"}
        Forced side per obstacle (empty: all "auto").
    max_speed : float
        Bound on every |ċ_i| [state units/s], the speed of the centre of ``kind="optimal"`` (inf:
        none), e.g. to fit a control period or an input box.
    max_accel : float
        Bound on every |c̈_i| [state units/s²] of ``kind="optimal"`` (inf: none), through the
        centre spline's second differences |Q_{p+2} − 2 Q_{p+1} + Q_p| ≤ max_accel h_knot² (c̈ is
        linear on each segment between those values), e.g. a second-order robot's acceleration.
    start_velocity : tuple of float
        ``kind="optimal"``: the centre's velocity ċ(0), one per dimension (empty: free), e.g. a
        second-order robot's initial velocity, so its tube starts where the robot moves.
    max_half_width : tuple of float
        Cap on the tube's half-width per dimension (one entry for all, or one per dimension; empty:
        none), for every kind: w_i = min(2 min(d_S,i, d_T,i), 2 cap_i). A narrower tube in a
        dimension the input gain depends on (a robot's heading) bounds the gain's coupling there.
        The variable width of ``kind="optimal"`` keeps r_i(t) ≤ min(cap_i, max_width_factor ·
        w_i/2).
    width : {"auto", "variable", "constant"}
        Only for ``kind="optimal"``: its half-width r(t) is a spline of its own (``variable``: wide
        where the space allows, narrow at corners) or w/2 throughout (``constant``); ``auto``:
        variable in continuous time, constant for a design with a control period (variable there
        too where the constant width leaves the tube no room).
    min_half_width : float or tuple of float, optional
        ``width="variable"``: the least half-width r_i(t), one number or one per dimension, at most
        min(d_S,i, d_T,i) (default: MIN_HALF_WIDTH_FRACTION · w/2), e.g. from a sampled-data
        certificate; lowered to ``max_half_width`` where that is smaller.
    max_width_rate : float
        ``width="variable"``: bound on every |ṙ_i| [state units/s] (inf: none).
    width_reward : float
        ``width="variable"``: the width's reward, as the fraction of the straight-line effort
        dist(x0, T)²/t_c by which it may raise the centre's effort at most (docs/design.md §8).
    max_width_factor : float
        ``width="variable"``: the widest half-width as a multiple of w/2 (default
        MAX_HALF_WIDTH_FACTOR), further capped by ``max_half_width``.
    """

    kind: str = "auto"
    mode: str = "guarded"
    rule: str = "safe"
    delta: float | None = None  # None: DEFAULT_TIMING, scaled to t_c where it does not fit (Spec)
    delta_t: float | None = None
    v: float | None = None
    d_u: float = 0.05
    target_margin: float = 0.1
    sides: tuple[str, ...] = ()
    max_speed: float = math.inf
    max_accel: float = math.inf
    start_velocity: tuple[float, ...] = ()
    max_half_width: tuple[float, ...] = ()
    width: str = "auto"
    min_half_width: float | tuple[float, ...] | None = None
    max_width_rate: float = math.inf
    width_reward: float = 0.05
    max_width_factor: float = MAX_HALF_WIDTH_FACTOR

    def __post_init__(self) -> None:
        _choice("tube.kind", self.kind, TUBE_KIND_CHOICES)
        caps = self.max_half_width
        if isinstance(caps, (int, float)) and not isinstance(caps, bool):
            caps = (caps,)
        if isinstance(caps, (str, bytes)) or not hasattr(caps, "__iter__"):
            raise SpecError(f"tube.max_half_width={caps!r}: expected a list of numbers > 0")
        out = []
        for i, c in enumerate(caps):
            if isinstance(c, bool) or not isinstance(c, (int, float, np.integer, np.floating)) or not c > 0:
                raise SpecError(f"tube.max_half_width[{i}]={c!r}: expected a number > 0 (inf: no cap)")
            out.append(float(c))
        object.__setattr__(self, "max_half_width", tuple(out))
        start = self.start_velocity
        if isinstance(start, (str, bytes)) or not hasattr(start, "__iter__"):
            raise SpecError(f"tube.start_velocity={shown(start)}: expected a list of numbers (ċ(0))")
        object.__setattr__(
            self,
            "start_velocity",
            _vector("tube.start_velocity", tuple(start), allow_inf=False) if start else (),
        )
        for name in ("max_speed", "max_accel", "max_width_rate"):
            vmax = getattr(self, name)
            if isinstance(vmax, bool) or not isinstance(vmax, (int, float, np.integer, np.floating)):
                raise SpecError(f"tube.{name}: expected a number, got {shown(vmax)}")
            if math.isnan(vmax) or vmax <= 0:
                raise SpecError(f"tube.{name}={vmax!r}: expected a number > 0 (inf: no bound)")
            object.__setattr__(self, name, float(vmax))
        _choice("tube.width", self.width, WIDTH_MODES)
        object.__setattr__(self, "min_half_width", _half_widths("tube.min_half_width", self.min_half_width))
        reward = _positive("tube.width_reward", self.width_reward)
        if reward > 1:
            raise SpecError(f"tube.width_reward={reward:g}: expected a fraction in (0, 1]")
        object.__setattr__(self, "width_reward", reward)
        factor = _positive("tube.max_width_factor", self.max_width_factor)
        if not 1 <= factor <= MAX_WIDTH_FACTOR_LIMIT:
            raise SpecError(
                f"tube.max_width_factor={factor:g}: expected a multiple of w/2 in "
                f"[1, {MAX_WIDTH_FACTOR_LIMIT:g}]"
            )
        object.__setattr__(self, "max_width_factor", factor)
        _choice("tube.mode", self.mode, SMOOTH_MODES)
        _choice("tube.rule", self.rule, DIMENSION_RULES)
        for name in ("delta", "delta_t", "v", "d_u"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, _positive(f"tube.{name}", getattr(self, name)))
        if self.delta is not None and self.delta_t is not None and self.delta_t >= self.delta:
            raise SpecError(
                f"tube.delta_t={self.delta_t:g}: expected a value below tube.delta={self.delta:g}"
            )
        m = _positive("tube.target_margin", self.target_margin, allow_zero=True)
        if m >= 1:
            raise SpecError(f"tube.target_margin={m:g}: expected a fraction in [0, 1)")
        object.__setattr__(self, "target_margin", m)
        sides = tuple(self.sides)
        for j, s in enumerate(sides):
            _choice(f"tube.sides[{j}]", s, SIDES)
        object.__setattr__(self, "sides", sides)

    def timed(self, t_c: float, detours: bool = True) -> TubeSettings:
        """These settings with Δ, δt and v resolved for a deadline t_c: each one given is kept;
        one left unset is the paper's (:data:`DEFAULT_TIMING`: 4, 0.5, 0.1 s) where that fits
        — Δ below t_c/2 when there are detours to make, δt below Δ — and otherwise scaled in the
        paper's proportions, Δ = t_c/20, δt = Δ/8, v = δt/5 (a short deadline)."""
        d0, dt0, v0 = DEFAULT_TIMING
        delta = self.delta
        scaled = False
        if delta is None:
            scaled = detours and 2 * d0 >= t_c
            delta = t_c / 20 if scaled else d0
        delta_t = self.delta_t
        if delta_t is None:
            delta_t = delta / 8 if scaled or dt0 >= delta else dt0
            scaled = scaled or dt0 >= delta
        v = self.v if self.v is not None else (delta_t / 5 if scaled else v0)
        if (delta, delta_t, v) == (self.delta, self.delta_t, self.v):
            return self
        return replace(self, delta=delta, delta_t=delta_t, v=v)


@dataclass(frozen=True)
class ControllerSettings:
    """The control law and its gain; ``e_max`` saturates |e|.

    Attributes
    ----------
    kappa : float
        Gain κ of u = -κ ξ ε (paper eq. (control)) in continuous time.
    period : float, optional
        Control period h [s] of a sampled-data (held-input) deployment. When set, the law and its
        gain are chosen from h and the disturbance bound so that the sampled-data certificate holds
        (:func:`stt_sym.synthesis.law_design.design_law`), and ``kappa`` is the paper law's first candidate.
    law : {"auto", "paper", "bounded", "feedforward"}
        ``paper``: the barrier law; ``bounded``: its bounded-gain variant u_i = -κ r_i sat(e_i);
        ``feedforward``: the bounded-gain law plus the tube centre's velocity ċ_i; ``auto``: the
        paper law in continuous time, and with a period the paper law if it certifies, else the
        certified variant with the smallest invariant level.
    u_max : float
        Input box |u_i| <= u_max (default inf: none). With a period, the law, its gain and the
        minimum-effort tube's speed are chosen so that the held-loop certificate's peak |u_i| stays
        within the box (:func:`stt_sym.synthesis.pipeline.synthesize`).
    input_map : {"identity", "inverse"}
        ``identity`` (default): u is the law's output, which uses neither f nor g (the paper's
        model-free law). ``inverse``: u = ĝ(x)⁻¹ v through the nominal model's input matrix (for the
        omnidirectional robot, the world-frame command rotated into the robot's frame), so the
        heading no longer couples the position inputs and its tube may be wide; the certificate
        covers the declared gain range (:meth:`stt_sym.task.systems.ControlAffineSystem.with_input_map`).
    """

    kappa: float = 1.0
    e_max: float = 1.0 - 1e-9
    period: float | None = None
    law: str = "auto"
    u_max: float | tuple[float, ...] = math.inf
    input_map: str = "identity"
    #: A robot's lower input limits, one per input (u_max then may be a list too); None: −u_max.
    u_min: float | tuple[float, ...] | None = None

    @property
    def per_input(self) -> bool:
        """Whether the box is stated per input (a list u_max, or a u_min): robots only."""
        return self.u_min is not None or isinstance(self.u_max, tuple)

    def __post_init__(self) -> None:
        object.__setattr__(self, "kappa", _positive("controller.kappa", self.kappa))
        if self.kappa > MAX_KAPPA:
            raise SpecError(
                f"controller.kappa={self.kappa:g}: expected a gain <= {MAX_KAPPA:g} (u overflows beyond)"
            )
        e = _positive("controller.e_max", self.e_max)
        if e >= 1:
            raise SpecError(f"controller.e_max={e!r}: expected a value in (0, 1)")
        object.__setattr__(self, "e_max", e)
        if self.period is not None:
            object.__setattr__(self, "period", _positive("controller.period", self.period))
        _choice("controller.law", self.law, LAWS)
        _choice("controller.input_map", self.input_map, INPUT_MAPS)
        u = self.u_max
        if isinstance(u, (list, tuple)):
            object.__setattr__(self, "u_max", _limits("controller.u_max", u))
        elif isinstance(u, bool) or not isinstance(u, (int, float, np.integer, np.floating)) or not u > 0:
            if self.u_min is None:
                raise SpecError(f"controller.u_max={u!r}: expected an input bound > 0 (inf: none)")
            object.__setattr__(self, "u_max", _limits("controller.u_max", [u]))
        else:
            object.__setattr__(self, "u_max", float(u))
        if self.u_min is not None:
            lo = _limits(
                "controller.u_min", self.u_min if isinstance(self.u_min, (list, tuple)) else [self.u_min]
            )
            object.__setattr__(self, "u_min", lo)

    def input_box(self, m: int) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) of the input box for m inputs: u_min (default −u_max) and u_max, each one
        number for every input or one per input; a one-line error when the lengths or the order
        are wrong."""
        hi = (
            np.broadcast_to(np.asarray(self.u_max, dtype=float), (m,))
            if np.size(self.u_max) in (1, m)
            else None
        )
        if hi is None:
            raise SpecError(
                f"controller.u_max: has {np.size(self.u_max)} entries, expected 1 or {m} (one per input)"
            )
        if self.u_min is None:
            return -hi.copy(), hi.copy()
        if len(self.u_min) not in (1, m):
            raise SpecError(
                f"controller.u_min: has {len(self.u_min)} entries, expected 1 or {m} (one per input)"
            )
        lo = np.broadcast_to(np.asarray(self.u_min, dtype=float), (m,)).copy()
        for j, (a, b) in enumerate(zip(lo, hi)):
            if not a < b:
                raise SpecError(f"controller.u_min[{j}]={a:g} >= u_max[{j}]={b:g}: expected u_min < u_max")
        return lo, hi.copy()


@dataclass(frozen=True)
class DisturbanceSettings:
    """Additive disturbance w(t, x) with ‖w‖∞ ≤ ``bound`` (see :mod:`stt_sym.task.disturbances`).

    ``frequency`` [Hz]: of the sinusoid, the random series' base, and the mean switching rate of
    ``gust`` and ``bang-bang``; ``near``: the signed distance [task length units] below which the
    ``push`` kind pushes toward the nearest obstacle instead of away from the target (the same
    rule for every method; ``adversarial`` is its earlier name and reads as ``push``).
    ``worst`` pushes each method toward its own constraint (the method states its push; a task on
    its own has none, :class:`stt_sym.task.disturbances.Worst`).
    """

    kind: str = "none"
    bound: float = 0.0
    frequency: float = 0.2
    seed: int = 0
    near: float = 0.5

    def __post_init__(self) -> None:
        object.__setattr__(self, "kind", disturbance_kind(self.kind))
        _choice("disturbance.kind", self.kind, DISTURBANCE_KINDS)
        object.__setattr__(self, "bound", _positive("disturbance.bound", self.bound, allow_zero=True))
        object.__setattr__(self, "frequency", _positive("disturbance.frequency", self.frequency))
        object.__setattr__(self, "near", _positive("disturbance.near", self.near))
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise SpecError(f"disturbance.seed={self.seed!r}: expected an integer >= 0")
        if self.kind != "none" and self.bound == 0:
            raise SpecError(f"disturbance.bound=0 with kind={self.kind!r}: expected a bound > 0")


@dataclass(frozen=True)
class SimulationSettings:
    """Closed-loop simulation horizon (as a multiple of t_c) and output sampling.

    ``dt`` unset (None) is resolved with the deadline (:meth:`timed`): :data:`DEFAULT_DT` where
    the run has at least :data:`MIN_SAMPLES_TO_T_C` samples up to t_c, else t_c /
    MIN_SAMPLES_TO_T_C (a short deadline: a tube that crosses 10 m in 0.2 s is not followed, nor
    decided between samples, from 11 samples).
    """

    horizon: float = 1.1
    dt: float | None = None

    def __post_init__(self) -> None:
        h = _positive("simulation.horizon", self.horizon)
        if h < 1:
            raise SpecError(f"simulation.horizon={h:g}: expected a multiple of t_c that is >= 1")
        object.__setattr__(self, "horizon", h)
        if self.dt is not None:
            object.__setattr__(self, "dt", _positive("simulation.dt", self.dt))

    def timed(self, t_c: float) -> SimulationSettings:
        """These settings with an unset ``dt`` resolved for the deadline t_c."""
        if self.dt is not None:
            return self
        dt = min(DEFAULT_DT, t_c / MIN_SAMPLES_TO_T_C)
        # (A deadline too short for any sampling is refused by its own check, on t_c.)
        return replace(self, dt=dt if dt > 0 else DEFAULT_DT)


#: Output sampling [s] of a run whose task sets no ``simulation.dt`` (and a deadline of at least
#: DEFAULT_DT · MIN_SAMPLES_TO_T_C = 5 s).
DEFAULT_DT = 0.02
#: The fewest output samples up to t_c of a run whose task sets no ``simulation.dt``.
MIN_SAMPLES_TO_T_C = 250


def half_width_range(
    width: np.ndarray,
    mode: str,
    min_half_width: float | tuple[float, ...] | None,
    max_width_factor: float,
    max_half_width: tuple[float, ...],
) -> tuple[np.ndarray, np.ndarray]:
    """(r_min, r_max) per dimension of the minimum-effort tube's half-width on the tube width
    ``width`` (:attr:`Spec.half_width_range`, from the tube options given one by one)."""
    half = 0.5 * np.asarray(width, dtype=float)
    n = half.size
    if mode == "constant":
        return half, half.copy()
    lo = MIN_HALF_WIDTH_FRACTION * half
    if min_half_width is not None:
        lo = np.broadcast_to(np.asarray(min_half_width, dtype=float), (n,))
        lo = np.minimum(lo, half)
    hi = max_width_factor * half
    if max_half_width:
        hi = np.minimum(hi, np.broadcast_to(np.asarray(max_half_width, dtype=float), (n,)))
    return lo, np.maximum(hi, lo)


@dataclass(frozen=True)
class Spec:
    """A prescribed-time reach-avoid-stay task (paper Definition 1) and its settings.

    Attributes
    ----------
    t_c : float
        Prescribed completion time [s].
    initial, target : Box
        Initial set S and target set T (bounded).
    unsafe : tuple of Box
        Obstacles U^(j); a dimension may be unbounded (±inf).
    x0 : tuple of float
        Initial state; defaults to the centre of S.
    """

    t_c: float
    initial: Box
    target: Box
    unsafe: tuple[Obstacle, ...] = ()
    x0: tuple[float, ...] | None = None
    system: SystemSettings = field(default_factory=SystemSettings)
    tube: TubeSettings = field(default_factory=TubeSettings)
    controller: ControllerSettings = field(default_factory=ControllerSettings)
    disturbance: DisturbanceSettings = field(default_factory=DisturbanceSettings)
    simulation: SimulationSettings = field(default_factory=SimulationSettings)
    name: str = "task"
    #: A robot's whole initial state (x0 is then its position, the first n entries), e.g. the
    #: unicycle's (x, y, θ); None for a model whose state is the sets' space.
    state0: tuple[float, ...] | None = None
    #: ``[target] heading = [lo, hi]``: the heading a robot must have in T (None: free).
    target_heading: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        string("name", self.name)
        object.__setattr__(self, "t_c", _positive("t_c", self.t_c))
        n = self.initial.n
        if self.target.n != n:
            raise SpecError(f"target: has {self.target.n} dimensions, initial has {n}")
        unsafe = tuple(_as_obstacle(u, f"U{j + 1}", n) for j, u in enumerate(self.unsafe))
        object.__setattr__(self, "unsafe", unsafe)
        object.__setattr__(self, "tube", self.tube.timed(self.t_c, detours=bool(unsafe)))
        object.__setattr__(self, "simulation", self.simulation.timed(self.t_c))
        if self.system.model is None:  # unnamed: the paper's omni robot in 3-D, a point elsewhere
            object.__setattr__(self, "system", replace(self.system, model="omni" if n == 3 else "integrator"))
        if self.x0 is None:
            object.__setattr__(self, "x0", tuple(self.initial.center.tolist()))
        x0 = _vector("x0", self.x0, allow_inf=False)
        if len(x0) != n:
            raise SpecError(f"x0: has {len(x0)} entries, expected {n} (the dimension of initial)")
        object.__setattr__(self, "x0", x0)
        for i, (a, v, b) in enumerate(zip(self.initial.lo, x0, self.initial.hi)):
            if not a < v < b:
                raise SpecError(
                    f"x0 (x{i + 1})={v:g}: expected a value strictly inside initial ({a:g}, {b:g})"
                )
        for j, u in enumerate(unsafe):
            if u.meets_box(self.initial.lo, self.initial.hi, 0.0):
                raise SpecError(f"U{j + 1}: meets the initial set at t=0; expected S and U disjoint")
            if u.meets_box(self.target.lo, self.target.hi, self.t_c):
                raise SpecError(
                    f"U{j + 1}: meets the target set at t_c={self.t_c:g} s; expected T and U disjoint"
                )
        if len(self.tube.start_velocity) not in (0, self.n):
            raise SpecError(
                f"tube.start_velocity: has {len(self.tube.start_velocity)} entries, expected {self.n} "
                "(one per dimension)"
            )
        if len(self.tube.max_half_width) not in (0, 1, self.n):
            raise SpecError(
                f"tube.max_half_width: has {len(self.tube.max_half_width)} entries, expected 1 or {self.n}"
            )
        if self.tube.sides and len(self.tube.sides) != len(unsafe):
            raise SpecError(
                f"tube.sides: has {len(self.tube.sides)} entries, expected one per obstacle ({len(unsafe)})"
            )
        # The model's region (Assumption 2) is checked where the system object is known: plan_for.
        # x0 strictly inside Γ(0) (docs/design.md §2.2): needs d_S,i < w_i.
        d_s, d_t = self.d_s, self.d_t
        for i in range(n):
            w = 2 * min(d_s[i], d_t[i])
            if not d_s[i] < w:
                raise SpecError(
                    f"x0 (x{i + 1})={x0[i]:g}: lies on the boundary of the tube at t=0 (d_S={d_s[i]:g} >= "
                    f"width {w:g}); expected x0 closer to the centre of initial or a larger target"
                )
        self._check_half_widths()
        self._check_numerics()
        self._check_robot()

    def _check_robot(self) -> None:
        """A robot task's state, heading target and input box; none of them on another model."""
        model, c = self.system.model, self.controller
        if not self.system.robot:
            if self.state0 is not None:
                raise SpecError(
                    f"x0: model {model!r} has no state beyond its sets; expected {self.n} entries"
                )
            if self.target_heading is not None:
                raise SpecError(
                    f"target.heading: model {model!r} has no separate heading (its sets are over its whole "
                    "state); expected no target.heading"
                )
            if c.per_input:
                raise SpecError(
                    f"controller.u_max: per-input limits (a list, or u_min) are for robot models "
                    f"({', '.join(ROBOT_MODELS)}); model {model!r} takes one number"
                )
            return
        n_state = ROBOT_STATES[model](self.n)
        if model == "planar_arm" and self.n != 2:
            raise SpecError(
                f"initial: planar_arm has {self.n} joints, expected 2 (its sets are over (q1, q2))"
            )
        if model in ("double_integrator", "planar_arm"):
            self._check_second_order(n_state)
            return
        if self.n != 2:
            raise SpecError(
                f"initial: a {model}'s sets are over its position (x, y): expected 2 dimensions, got {self.n}"
            )
        state = _vector("x0", self.state0 if self.state0 is not None else (*self.x0, 0.0), allow_inf=False)
        if len(state) != n_state:
            raise SpecError(
                f"x0: has {len(state)} entries; a {model}'s state is (x, y, heading): expected {n_state}"
            )
        object.__setattr__(self, "state0", state)
        if self.target_heading is not None:
            h = self.target_heading
            if isinstance(h, (str, bytes)) or not isinstance(h, (list, tuple)) or len(h) != 2:
                raise SpecError(f"target.heading={shown(h)}: expected [lo, hi] in radians")
            lo, hi = _vector("target.heading", h, allow_inf=False)
            if not lo < hi:
                raise SpecError(f"target.heading=[{lo:g}, {hi:g}]: expected lo < hi")
            object.__setattr__(self, "target_heading", (lo, hi))
        m = len(ROBOT_INPUTS[model])
        wheels = self.system.wheel_radius is not None
        if wheels and (c.u_min is not None or c.u_max != math.inf):
            raise SpecError(
                "controller.u_max: the wheel limits (system.wheel_radius, axle_length, wheel_speed_max) "
                "state the box; expected no u_min / u_max beside them"
            )
        c.input_box(m)  # lengths and order, one line

    def _check_second_order(self, n_state: int) -> None:
        """A double integrator's task: x0 the positions then the velocities (the velocities 0 when
        x0 has no more entries than the sets' dimension is not given), a speed limit that x0's
        velocities meet, a finite input box of one number or one per position, no heading."""
        k, s, c = self.n, self.system, self.controller
        given = self.state0 if self.state0 is not None else (*self.x0, *([0.0] * k))
        state = _vector("x0", given, allow_inf=False)
        if len(state) != n_state:
            raise SpecError(f"x0: has {len(state)} entries, expected {n_state} (positions, then velocities)")
        object.__setattr__(self, "state0", state)
        if self.target_heading is not None:
            raise SpecError("target.heading: a double integrator has no heading; expected no target.heading")
        if s.v_max is None:
            raise SpecError(
                "system.v_max: missing; a double integrator's task states its speed limit |q'_i| <= v_max "
                "(the certificate keeps it, and the tube's output sits up to β v_max ahead of the position)"
            )
        if s.lookahead is not None or s.wheel_radius is not None:
            raise SpecError(
                f"system.{'lookahead' if s.lookahead is not None else 'wheel_radius'}: the unicycle's; a "
                "double integrator has none"
            )
        v = np.broadcast_to(np.asarray(s.v_max, dtype=float), (np.size(s.v_max),))
        if v.size not in (1, k):
            raise SpecError(f"system.v_max: has {v.size} entries, expected 1 or {k} (one per position)")
        v = np.broadcast_to(v, (k,))
        for i, (q, vi) in enumerate(zip(state[k:], v)):
            if not abs(q) <= vi:
                raise SpecError(
                    f"x0 (velocity q'{i + 1})={q:g}: expected |q'{i + 1}(0)| <= system.v_max={vi:g}"
                )
        if c.u_min is not None:
            raise SpecError("controller.u_min: a double integrator's box is symmetric; expected u_max only")
        _lo, hi = c.input_box(k)
        if not np.all(np.isfinite(hi)):
            raise SpecError(
                "controller.u_max: a double integrator's held loop is certified inside a finite input box; "
                "expected a number > 0 (or one per position)"
            )

    def _check_half_widths(self) -> None:
        """``tube.min_half_width``: one entry or n, and at most min(d_S, d_T) in every dimension
        (``tube.max_half_width`` below it lowers r_min to the cap, :attr:`half_width_range`)."""
        value, n = self.tube.min_half_width, self.n
        if value is None:
            return
        if isinstance(value, tuple) and len(value) not in (1, n):
            raise SpecError(
                f"tube.min_half_width: has {len(value)} entries, expected one number or {n} "
                "(one per dimension)"
            )
        lo = np.broadcast_to(np.asarray(value, dtype=float), (n,))
        half = np.minimum(self.d_s, self.d_t)
        for i in range(n):
            if lo[i] > half[i]:
                raise SpecError(
                    f"tube.min_half_width={lo[i]:g} in x{i + 1}: expected at most w/2 = {half[i]:.4g} "
                    f"(the half-width that Γ(0) ⊂ S and Γ(t_c) ⊂ T̂ leave in x{i + 1})"
                )

    @property
    def half_width_range(self) -> tuple[np.ndarray, np.ndarray]:
        """(r_min, r_max) per dimension of the minimum-effort tube's half-width: both w/2 when
        ``tube.width`` is constant; else ``tube.min_half_width`` (default MIN_HALF_WIDTH_FRACTION
        · w/2) and ``tube.max_width_factor`` · w/2, both at most ``tube.max_half_width`` (which caps
        w/2 too)."""
        o = self.tube
        return half_width_range(self.width, o.width, o.min_half_width, o.max_width_factor, o.max_half_width)

    def _check_numerics(self) -> None:
        """Refuse parameters whose ratios leave the tube without meaning in double precision."""
        t_c, o = self.t_c, self.tube
        if not MIN_T_C <= t_c <= MAX_T_C:
            raise SpecError(f"t_c={t_c:g}: expected a deadline in [{MIN_T_C:g}, {MAX_T_C:g}] s")
        scale = 1.0 + max(
            float(np.max(np.abs(np.concatenate([b.lo_array, b.hi_array]))))
            for b in (self.initial, self.target)
        )
        for i, cap in enumerate(o.max_half_width):
            if 2 * cap < MIN_RELATIVE_WIDTH * scale:
                raise SpecError(
                    f"tube.max_half_width[{i}]={number(cap)}: expected at least {MIN_RELATIVE_WIDTH:g} × "
                    f"{_SCALE} / 2 = {MIN_RELATIVE_WIDTH * scale / 2:.3g} (a narrower tube is numerically "
                    "meaningless)"
                )
        w = self.width
        for i in range(self.n):
            if w[i] < MIN_RELATIVE_WIDTH * scale:
                raise SpecError(
                    f"x0 (x{i + 1})={self.x0[i]:g}: the tube would be {w[i]:.3g} wide in x{i + 1} (twice the "
                    f"distance of x0 to the edge of initial or half the width of target), expected at least "
                    f"{MIN_RELATIVE_WIDTH:g} × (1 + largest |coordinate|) = {MIN_RELATIVE_WIDTH * scale:.3g}"
                )
        r_min = self.half_width_range[0]
        for i in range(self.n):
            if 2 * r_min[i] < MIN_RELATIVE_WIDTH * scale:
                raise SpecError(
                    f"tube.min_half_width={r_min[i]:g} in x{i + 1}: expected at least {MIN_RELATIVE_WIDTH:g} "
                    f"× (1 + largest |coordinate|) / 2 = {MIN_RELATIVE_WIDTH * scale / 2:.3g}"
                )
        for name in ("v", "delta_t", "delta"):
            value = getattr(o, name)
            if value < MIN_RELATIVE_TIME * t_c:
                raise SpecError(
                    f"tube.{name}={value:g}: expected at least {MIN_RELATIVE_TIME:g} × t_c = "
                    f"{MIN_RELATIVE_TIME * t_c:.3g} s (a shorter ramp has no distinct times at this t_c)"
                )
        self._check_obstacle_scales()
        if self.unsafe and 2 * o.delta >= t_c:
            raise SpecError(
                f"tube.delta={o.delta:g}: a detour needs two transitions of Δ inside (0, t_c); "
                f"expected tube.delta below t_c/2 = {t_c / 2:g} s"
            )
        if self.simulation.dt >= t_c:
            raise SpecError(f"simulation.dt={self.simulation.dt:g}: expected a step below t_c={t_c:g} s")
        w, cap = self.disturbance.bound, max_disturbance(self.t_end)
        if w > cap:
            raise SpecError(
                f"disturbance.bound={w:g}: expected a bound <= {cap:.3g} ({MAX_COORDINATE:g} / "
                f"(simulation.horizon × t_c = {self.t_end:g} s): beyond it the disturbance alone moves the "
                f"state farther than any coordinate of a task)"
            )
        d = self.disturbance
        if d.kind in ("sinusoidal", "random", "gust", "bang-bang"):
            periods = d.frequency * self.t_end
            if periods > MAX_DISTURBANCE_PERIODS:
                raise SpecError(
                    f"disturbance.frequency={number(d.frequency)}: {d.frequency:g} Hz × {self.t_end:g} s = "
                    f"{periods:.3g} periods (or switches) in a run, beyond the cap of "
                    f"{MAX_DISTURBANCE_PERIODS:.0e}; expected at most "
                    f"{MAX_DISTURBANCE_PERIODS / self.t_end:.3g} Hz or a shorter simulation.horizon × t_c"
                )
        if d.kind == "push":
            self._check_length(f"disturbance.near={number(d.near)}", d.near, "a smaller distance")

    @cached_property
    def arena_scale(self) -> float:
        """L = 1 + the largest |coordinate| of S, T and the obstacles at t = 0 (their finite bounds; a
        disk's |centre| + radius): the scale obstacle sizes, clearances and speeds are judged on."""
        big = max(max(abs(v) for v in b.lo + b.hi) for b in (self.initial, self.target))
        for u in self.unsafe:
            if u.is_box:
                big = max([big, *(abs(v) for v in u.lo + u.hi if math.isfinite(v))])
            else:
                big = max([big, *(abs(c) + u.radius for c in u.center)])
        return 1.0 + big

    def _check_length(self, field: str, value: float, what: str, half: bool = False) -> None:
        """A length of the arena (``field`` is "NAME=VALUE"): at least MIN_RELATIVE_WIDTH · L, half that
        for a half-width (a radius)."""
        floor = MIN_RELATIVE_WIDTH * self.arena_scale / (2 if half else 1)
        if value < floor:
            raise SpecError(
                f"{field}: expected at least {MIN_RELATIVE_WIDTH:g} × {_SCALE}{' / 2' if half else ''} = "
                f"{floor:.3g} (coordinates of initial, target and the obstacles: {what} is below their "
                "resolution)"
            )

    def _check_obstacle_scales(self) -> None:
        """Obstacle sizes, ``tube.d_u``, path steps and speeds on the arena's scale and on t_c
        (:data:`MIN_RELATIVE_WIDTH`, :data:`MIN_RELATIVE_TIME`)."""
        if not self.unsafe:
            return
        step = MIN_RELATIVE_TIME * self.t_c
        speed = self.arena_scale / step
        at_most = (
            f"expected a speed of at most {_SCALE} / ({MIN_RELATIVE_TIME:g} × t_c) = {speed:.3g} per s "
            "(faster, the obstacle crosses the arena in less than the shortest time a tube resolves)"
        )
        self._check_length(f"tube.d_u={number(self.tube.d_u)}", self.tube.d_u, "a smaller clearance")
        for u in self.unsafe:
            if u.is_box:
                for i, (a, b) in enumerate(zip(u.lo, u.hi)):
                    field = f"{u.name}: hi - lo = {b - a:.3g} in x{i + 1}"
                    self._check_length(field, b - a, "a thinner obstacle")
            else:
                self._check_length(
                    f"{u.name}.radius={number(u.radius)}", u.radius, "a smaller disk", half=True
                )
            for i, v in enumerate(u.velocity or ()):
                if abs(v) > speed:
                    raise SpecError(f"{u.name}.velocity (x{i + 1})={number(v)}: {at_most}")
            rows = u.path or ()
            for j in range(1, len(rows)):
                dt = rows[j][0] - rows[j - 1][0]
                if dt < step:
                    raise SpecError(
                        f"{u.name}.path[{j}] (t)={number(rows[j][0])}: {dt:.3g} s after path[{j - 1}]; "
                        f"expected a step of at least {MIN_RELATIVE_TIME:g} × t_c = {step:.3g} s (a shorter "
                        "segment has no distinct times at this t_c)"
                    )
                for i in range(u.k):
                    dd = rows[j][i + 1] - rows[j - 1][i + 1]
                    if abs(dd) / dt > speed:
                        raise SpecError(
                            f"{u.name}.path[{j}] (d_{i + 1})={number(rows[j][i + 1])}: moves {dd:.3g} in "
                            f"{dt:.3g} s after path[{j - 1}] ({abs(dd) / dt:.3g} per s); {at_most}"
                        )

    @property
    def t_end(self) -> float:
        """End of a closed-loop run [s]: ``simulation.horizon`` × t_c (every simulation's default)."""
        return self.simulation.horizon * self.t_c

    @property
    def n(self) -> int:
        return self.initial.n

    @property
    def x0_array(self) -> np.ndarray:
        return np.array(self.x0)

    @property
    def d_s(self) -> np.ndarray:
        """Half-widths d_S of Ŝ, the largest box centred at x0 inside S (paper eq. (initial reg)).

        Where that box is at least twice as wide as T̂ (d_S ≥ 2 d_T), the tube's width
        w = 2 min(d_S, d_T) = 2 d_T cannot hold x0 strictly inside Γ(0) = [x0 − d_S, x0 − d_S + w]:
        Ŝ is then the box of half-width d_T around x0 (still inside S), so that x0 is the centre
        of Γ(0). Elsewhere Ŝ is the paper's (docs/design.md §2.2)."""
        x0 = self.x0_array
        d = np.minimum(x0 - self.initial.lo_array, self.initial.hi_array - x0)
        d_t = self.d_t
        return np.where(d >= 2 * d_t, d_t, d)

    @property
    def eta(self) -> np.ndarray:
        """Reference point η of T̂: the centre of T."""
        return self.target.center

    @property
    def d_t(self) -> np.ndarray:
        """Half-widths d_T of T̂ (T's half-width less ``tube.target_margin``)."""
        half = 0.5 * (self.target.hi_array - self.target.lo_array)
        return (1.0 - self.tube.target_margin) * half

    @property
    def width(self) -> np.ndarray:
        """Tube width w_i = 2 min(d_S,i, d_T,i) (paper eq. (gamma_add)), capped at 2
        ``tube.max_half_width``."""
        w = 2.0 * np.minimum(self.d_s, self.d_t)
        caps = self.tube.max_half_width
        return w if not caps else np.minimum(w, 2.0 * np.broadcast_to(np.asarray(caps, dtype=float), w.shape))

    @property
    def s_hat_lo(self) -> np.ndarray:
        return self.x0_array - self.d_s

    @property
    def t_hat_lo(self) -> np.ndarray:
        return self.eta - self.d_t

    @cached_property
    def obstacle_boxes(self) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
        """Per obstacle one box holding it at every time of a run, [0, simulation.horizon · t_c].

        Exact for a static box; a ball becomes its bounding box and a moving obstacle the box it
        sweeps (:meth:`stt_sym.task.obstacles.Obstacle.static_box`). Stages that reason about
        static boxes only (the detour planner, the paper's tubes) use these, which is sound.
        """
        return tuple(u.static_box(self.simulation.horizon * self.t_c) for u in self.unsafe)

    @property
    def has_moving_obstacles(self) -> bool:
        return any(u.moving for u in self.unsafe)

    def for_sampled_design(self) -> Spec:
        """The spec a sampled-data design (a control period) builds its tube for: ``tube.width =
        "auto"`` resolved to ``"constant"``, the width the held-loop and input-box designs are
        measured on (docs/design.md §8); otherwise the spec itself."""
        return self.with_options(width="constant") if self.tube.width == "auto" else self

    def with_options(self, **tube_options: Any) -> Spec:
        """A copy with some tube settings replaced (e.g. ``kind="circumvent"``)."""
        return replace(self, tube=replace(self.tube, **tube_options))


# --- TOML --------------------------------------------------------------------------------------

_TOP_KEYS = (
    "t_c",
    "x0",
    "name",
    "initial",
    "target",
    "unsafe",
    "system",
    "tube",
    "controller",
    "disturbance",
    "simulation",
)
_BOX_KEYS = ("lo", "hi", "name")
_TARGET_KEYS = ("lo", "hi", "name", "heading")
_UNSAFE_KEYS = ("lo", "hi", "name", "shape", "center", "radius", "velocity", "path")
_SECTIONS = {
    "system": SystemSettings,
    "tube": TubeSettings,
    "controller": ControllerSettings,
    "disturbance": DisturbanceSettings,
    "simulation": SimulationSettings,
}


def _check_keys(where: str, table: Any, allowed: tuple[str, ...]) -> dict:
    if not isinstance(table, dict):
        raise SpecError(f"{where}: expected a table, got {table!r}")
    for key in table:
        if key not in allowed:
            near = difflib.get_close_matches(key, allowed, n=1)
            hint = f"; did you mean {near[0]!r}?" if near else f"; expected one of {', '.join(allowed)}"
            label = f"{where}.{key}" if where else key
            raise SpecError(f"unknown key {label!r}{hint}")
    return table


def _box(where: str, table: Any, *, allow_inf: bool, keys: tuple[str, ...] = _BOX_KEYS) -> Box:
    table = _check_keys(where, table, keys)
    if "name" in table:
        string(f"{where}.name", table["name"])
    for key in ("lo", "hi"):
        if key not in table:
            raise SpecError(f"{where}.{key}: missing; expected a list of numbers")
    return Box(table["lo"], table["hi"], name=where, allow_inf=allow_inf)


def _as_obstacle(u: Any, where: str, n: int) -> Obstacle:
    """An obstacle of an n-dimensional task from an :class:`Obstacle` or a :class:`Box`."""
    if isinstance(u, Box):
        u = Obstacle("box", u.lo, u.hi, name=where)
    if not isinstance(u, Obstacle):
        raise SpecError(f"{where}: expected an obstacle (Obstacle or Box), got {type(u).__name__}")
    if u.name != where or u.n != n:
        if u.shape == "box" and len(u.lo) != n:
            raise SpecError(f"{where}: has {len(u.lo)} dimensions, initial has {n}")
        u = replace(u, name=where, n=n)
    return u


def _obstacle(where: str, table: Any, n: int) -> Obstacle:
    table = _check_keys(where, table, _UNSAFE_KEYS)
    if "name" in table:
        string(f"{where}.name", table["name"])
    shape = table.get("shape", "box")
    if shape == "box":
        for key in ("lo", "hi"):
            if key not in table:
                raise SpecError(f"{where}.{key}: missing; expected a list of numbers (a box)")
    elif shape == "disk":
        for key in ("center", "radius"):
            if key not in table:
                raise SpecError(f"{where}.{key}: missing; a disk needs center and radius")
    path = table.get("path")
    if path is not None and (isinstance(path, (str, bytes)) or not isinstance(path, list)):
        raise SpecError(f"{where}.path={shown(path)}: expected rows [t, d_1, ..., d_k]")
    return Obstacle(
        shape=shape,
        lo=table.get("lo", ()),
        hi=table.get("hi", ()),
        center=table.get("center", ()),
        radius=table.get("radius", 0.0),
        velocity=table.get("velocity"),
        path=None if path is None else tuple(tuple(r) if isinstance(r, list) else r for r in path),
        name=where,
        n=n,
    )


def spec_from_dict(data: dict, *, name: str = "task") -> Spec:
    """Build a :class:`Spec` from the parsed TOML table (see ``stt_sym/data/paper_case.toml``)."""
    data = _check_keys("", data, _TOP_KEYS)
    for key in ("t_c", "initial", "target"):
        if key not in data:
            raise SpecError(f"{key}: missing; every task needs t_c, [initial] and [target]")
    unsafe_tables = data.get("unsafe", [])
    if not isinstance(unsafe_tables, list):
        raise SpecError("unsafe: expected an array of tables ([[unsafe]])")
    kwargs: dict[str, Any] = {}
    for section, cls in _SECTIONS.items():
        table = _check_keys(section, data.get(section, {}), tuple(f.name for f in fields(cls)))
        try:
            kwargs[section] = cls(**table)
        except TypeError as exc:  # pragma: no cover - keys are checked above
            raise SpecError(f"{section}: {exc}") from None
    initial = _box("initial", data["initial"], allow_inf=False)
    x0, state0 = data.get("x0"), None
    if kwargs["system"].robot and isinstance(x0, list):  # a robot's whole state; x0 its position
        x0, state0 = x0[: initial.n], x0
    return Spec(
        t_c=data["t_c"],
        initial=initial,
        target=_box("target", data["target"], allow_inf=False, keys=_TARGET_KEYS),
        unsafe=tuple(_obstacle(f"U{j + 1}", u, initial.n) for j, u in enumerate(unsafe_tables)),
        x0=x0,
        name=string("name", data.get("name", name)),
        state0=state0,
        target_heading=data["target"].get("heading") if isinstance(data["target"], dict) else None,
        **kwargs,
    )


def load_spec(path: str | Path) -> Spec:
    """Load and validate a task file; raises :class:`SpecError` with a one-line message."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SpecError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SpecError(f"{path}: cannot read ({exc.__class__.__name__})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"{path}: malformed TOML: {exc}") from None
    return spec_from_dict(data, name=path.stem)


def builtin_specs() -> list[str]:
    """Names of the task files that ship with the package."""
    return sorted(p.name[:-5] for p in resources.files("stt_sym.data").iterdir() if p.name.endswith(".toml"))


def builtin_spec_path(name: str = "paper_case") -> Path:
    """Path of a built-in task file (``paper_case`` is the paper's case study)."""
    names = builtin_specs()
    _choice("builtin spec", name, tuple(names))
    return Path(str(resources.files("stt_sym.data") / f"{name}.toml"))
