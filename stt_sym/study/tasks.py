"""The tasks of a study: methods × seeds × sweep points on one task, each a :class:`RunTask`.

Each run draws, from its seed, an initial state x0 in the central half of S (a tube needs room
around x0: d_S > 0) and a disturbance realisation of the study's class (``random``, ``bias``,
``gust``, ``bang-bang``, ``push`` or ``worst``, :mod:`stt_sym.task.disturbances`; ‖w‖∞ ≤ ``bound``);
the realisation is a function of the seed only (its shape) times the bound, so at a given seed
every method, every control period and every input bound sees the same w(t) (the push class:
the same rule w(t, x); the worst class: each method's own push). Optionally model mismatch is
applied to the *plant*: a gain range ``gain_scale = (lo, hi)`` (g scaled per input by factors
drawn per seed in [lo, hi], and the range declared to every method as the task's
``system.gain_range``), and, told to no method, a gain error (g scaled by 1 + gain_error) and an
unmodelled drift.

A task is what is run, nothing of how: :mod:`stt_sym.study.execution` runs it, and
:mod:`stt_sym.study.rows` makes its row.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from stt_sym.errors import SpecError
from stt_sym.study.methods import check_robot_methods, method_info, stt_synthesis
from stt_sym.synthesis.routes import plan_for_kind, resolve_kind
from stt_sym.task.checks import BOUND, PERIOD, U_MAX, check_bound, check_period, check_u_max
from stt_sym.task.spec import DisturbanceSettings, Spec, disturbance_kind
from stt_sym.task.systems import ControlAffineSystem
from stt_sym.task.task import Task, as_task

__all__ = [
    "DEFAULT_METHODS",
    "DEFAULT_METHODS_NO_DETOURS",
    "DEFAULT_ROBOT_METHODS",
    "DISTURBANCE_CLASSES",
    "ROBOT_DISTURBANCES",
    "SWEEP_KEYS",
    "RunTask",
    "check_disturbance",
    "check_robot_study",
    "default_methods",
    "design_info",
    "gain_factors",
    "make_tasks",
    "mass_scale",
    "mismatched_plant",
    "parse_gain_scale",
    "parse_key_values",
    "parse_sweep",
    "quantity_value",
    "seeded_spec",
    "task_case",
    "task_gain_factors",
    "task_model",
    "task_plant",
    "task_spec",
    "task_synthesis",
]

#: The methods of ``stt-sym compare`` by default, on a task whose detour plan clears every obstacle.
DEFAULT_METHODS = ("stt-smooth", "stt-closed-form", "stt-circumvent", "mpc", "cbf-qp")
#: ... and on a task it does not clear (no detour plan, a moving obstacle no hold clears): there the
#: detour tubes have no design, and the minimum-effort tube is the one ``tube.kind = "auto"`` takes.
DEFAULT_METHODS_NO_DETOURS = ("stt-optimal", "mpc", "cbf-qp")


def default_methods(spec: Spec) -> tuple[tuple[str, ...], str | None]:
    """The methods ``compare`` runs when none are named, and a note when they are not
    :data:`DEFAULT_METHODS`: the STT tubes that have a design for the task (the choice of
    ``tube.kind = "auto"``, :func:`stt_sym.synthesis.routes.resolve_kind`), MPC and the CBF-QP
    (a robot task: :data:`DEFAULT_ROBOT_METHODS`)."""
    if spec.system.robot:
        from stt_sym.study.methods import check_robot_methods  # (methods imports this module)

        check_robot_methods(spec, DEFAULT_ROBOT_METHODS)  # one line where the model has none of them
        return DEFAULT_ROBOT_METHODS, (
            f"a {spec.system.model} task: the methods are {','.join(DEFAULT_ROBOT_METHODS)} "
            "(--methods names others)"
        )
    plan = plan_for_kind(spec.with_options(kind="auto"), "auto")
    if resolve_kind(plan, "auto") == "smooth":
        return DEFAULT_METHODS, None
    why = f" ({plan.why})" if plan.why else ""
    return DEFAULT_METHODS_NO_DETOURS, (
        f"no detour plan clears every obstacle{why}: the detour tubes have no design, so the "
        f"methods are {','.join(DEFAULT_METHODS_NO_DETOURS)} (--methods names others)"
    )


#: The methods of ``compare`` on a robot task by default (:mod:`stt_sym.task.robots`): the STT
#: on the robot's output loop (its minimum-effort tube) and the baselines on the robot's own model.
DEFAULT_ROBOT_METHODS = ("stt-optimal", "mpc", "cbf-qp")
#: The disturbance classes a robot run takes: functions of time on every state, and the
#: state-feedback push (the position's, :class:`~stt_sym.task.disturbances.RobotPush`) and worst
#: (each method's own on the robot's state) on the unicycle and the double integrator.
ROBOT_DISTURBANCES = ("random", "bias", "gust", "bang-bang", "push", "worst")
#: The classes of time only (every robot model).
ROBOT_TIME_DISTURBANCES = ("random", "bias", "gust", "bang-bang")
#: The robot models that take the state-feedback classes (push, worst).
ROBOT_PUSH_MODELS = ("unicycle", "double_integrator")


def check_robot_study(
    spec: Spec,
    *,
    u_maxes=(math.inf,),
    disturbance: str = "random",
    gain_scale=(1.0, 1.0),
    gain_error: float = 0.0,
    drift: float = 0.0,
    periods=(),
) -> None:
    """On a robot task, refuse in one line what a robot study does not take: a study-wide input
    bound (the robot's box is its task's, per input), a gain range or mismatch of the plant (a
    planar arm takes a mass range ``gain_scale`` inside its declared ``gain_range``: its plant's
    masses, :func:`mass_scale`), a disturbance that depends on the state (push, worst) on a model
    other than :data:`ROBOT_PUSH_MODELS`, and for a double integrator that states its
    ``[controller] period`` another period (its design is certified at its own)."""
    if not spec.system.robot:
        return
    model = spec.system.model
    own = spec.controller.period
    if model == "double_integrator" and own is not None:
        for h in periods:
            if not math.isclose(float(h), float(own), rel_tol=1e-9):
                raise SpecError(
                    f"--period={h:g}: a double-integrator task is designed and certified at its own "
                    f"[controller] period = {own:g} s, and every method runs at it; expected --period {own:g}"
                )
    if any(math.isfinite(u) for u in u_maxes):
        raise SpecError(
            f"--u-max: a {model}'s box is its task's own ([controller] u_min, u_max per input); "
            "expected no --u-max"
        )
    classes = ROBOT_DISTURBANCES if model in ROBOT_PUSH_MODELS else ROBOT_TIME_DISTURBANCES
    if disturbance not in classes:
        what = "a disturbance of time only" if model not in ROBOT_PUSH_MODELS else "one of its classes"
        raise SpecError(
            f"--disturbance={disturbance!r}: a {model} run takes {what}; expected one of {', '.join(classes)}"
        )
    scale = parse_gain_scale(gain_scale)
    if model == "planar_arm" and scale != (1.0, 1.0) and not (gain_error or drift):
        lo, hi = (float(v) for v in spec.system.gain_range)
        if not (lo * (1 - 1e-12) <= scale[0] and scale[1] <= hi * (1 + 1e-12)):
            raise SpecError(
                f"--gain-scale={scale[0]:g},{scale[1]:g}: a planar arm's plant masses are drawn inside its "
                f"declared mass range [system] gain_range = [{lo:g}, {hi:g}]; expected LO,HI inside it"
            )
        return
    if scale != (1.0, 1.0) or gain_error or drift:
        raise SpecError(
            f"--gain-scale/--gain-error/--drift: the {model} plant is simulated on its stated model; "
            "expected none of them on a robot task"
        )


#: The disturbance classes of a study (``--disturbance``), :mod:`stt_sym.task.disturbances`.
DISTURBANCE_CLASSES = ("random", "bias", "gust", "bang-bang", "push", "worst")
#: Keys ``--sweep`` accepts, and what each value must be.
SWEEP_KEYS = {"period": PERIOD.expected, "bound": BOUND.expected, "u_max": U_MAX.expected}


#: The validator of each sweep key.
_QUANTITY = {"period": PERIOD, "bound": BOUND, "u_max": U_MAX}


def quantity_value(option: str, key: str, text: str, item: str) -> float:
    """One value of a run quantity (period, bound, u_max) in ``option``'s ``item``: a number its
    validator accepts, else a one-line SpecError."""
    expected = _QUANTITY[key].expected
    try:
        v = float(text)
    except ValueError:
        raise SpecError(f"{option} {item}: {text!r} is not a number; expected {expected}") from None
    if not _QUANTITY[key].valid(v):
        raise SpecError(f"{option} {item}: {key}={text}; expected {expected}")
    return v


def _sweep_value(key: str, text: str, item: str) -> float:
    return quantity_value("--sweep", key, text, item)


def parse_key_values(
    items: Sequence[str], option: str, keys: Mapping[str, str], value: Callable[[str, str, str], Any]
) -> dict[str, tuple]:
    """``["KEY=v1,v2", ...]`` of a command-line ``option`` → {KEY: (v1, v2)}: each key of ``keys``
    (name → what a value is) at most once, values parsed by ``value(key, text, item)`` in the given
    order, distinct. Bad input is a one-line :class:`SpecError` naming the option and the item."""
    out: dict[str, tuple] = {}
    for item in items:
        key, sep, values = item.partition("=")
        key = key.strip().replace("-", "_")
        if not sep:
            raise SpecError(f"{option} {item!r}: expected KEY=v1,v2,... with KEY one of {', '.join(keys)}")
        if key not in keys:
            raise SpecError(f"{option} {item}: unknown key {key!r}; expected one of {', '.join(keys)}")
        if key in out:
            raise SpecError(f"{option} {item}: {key} is given twice; expected each key once")
        texts = [v.strip() for v in values.split(",") if v.strip()]
        if not texts:
            raise SpecError(f"{option} {item}: no values; expected {key}=v1,v2,...")
        vals = tuple(value(key, v, item) for v in texts)
        if len(set(vals)) != len(vals):
            raise SpecError(f"{option} {item}: repeated value; expected distinct values")
        out[key] = vals
    return out


def parse_sweep(items: Sequence[str]) -> dict[str, tuple[float, ...]]:
    """``["period=0.01,0.02", "u_max=inf,3"]`` → {"period": (0.01, 0.02), "u_max": (inf, 3.0)}.

    Each key at most once; values in the given order, duplicates refused.
    """
    return parse_key_values(items, "--sweep", SWEEP_KEYS, _sweep_value)


@dataclass(frozen=True)
class RunTask:
    """One simulation: a method on the task from a seeded x0 and disturbance, at one sweep point.

    ``seed`` None: the spec's own x0 and disturbance (``bound`` unused). ``case``: the row's case
    label (default: the sweep point, :func:`task_case`). ``certify``: fill the row's ``certified``
    (the tube's certificate, and for a sampled row the held loop's). ``keep``: return the whole
    :class:`~stt_sym.sim.simulate.SimulationResult` with the row (trajectories, figures).
    """

    spec: Spec
    method: str
    seed: int | None
    bound: float = 0.0
    gain_error: float = 0.0
    drift: float = 0.0
    period: float = 0.02
    u_max: float = math.inf
    settings: tuple[tuple[str, object], ...] = ()
    case: str | None = None
    certify: bool = False
    keep: bool = False
    disturbance: str = "random"
    gain_scale: tuple[float, float] = (1.0, 1.0)
    #: Time the generated C call of this STT run's law in the process that ran it (the study
    #: marks the first task of each method and sweep point, :func:`stt_sym.study.timing.time_native_stt`).
    native: bool = False
    #: The model (None: the built-in model the spec names). A user's own system runs as given;
    #: in worker processes it must pickle (a built-in model pickles as its key).
    system: ControlAffineSystem | None = None
    #: The disturbance bound w̄ every method's design is told (None: the bound of the task's
    #: disturbance; ``stt-sym run --w-max`` designs for another).
    w_max: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "disturbance", disturbance_kind(self.disturbance))


def mismatched_plant(
    system: ControlAffineSystem, gain_error: float, drift: float, factors: Sequence[float] | None = None
) -> ControlAffineSystem:
    """The plant: g(x) diag(``factors``) scaled by (1 + gain_error), and an unmodelled drift
    ``drift``·sin(x) added (``factors`` None or all 1: no per-input scaling)."""
    scale = (
        None if factors is None or all(f == 1 for f in factors) else ca.diag(ca.DM(list(map(float, factors))))
    )
    if gain_error == 0 and drift == 0 and scale is None:
        return system
    return dataclasses.replace(
        system,
        name=f"{system.name}+mismatch",
        f=lambda x: system.f(x) + drift * ca.sin(x),
        g=lambda x: (1 + gain_error) * (system.g(x) if scale is None else ca.mtimes(system.g(x), scale)),
    )


def gain_factors(seed: int | None, n: int, gain_scale: tuple[float, float]) -> tuple[float, ...]:
    """The plant's per-input gain factors of one seed, uniform in [lo, hi] (all 1 for (1, 1)).

    Drawn from the seed's own stream, so x0 and the disturbance do not depend on the range."""
    lo, hi = map(float, gain_scale)
    if (lo, hi) == (1.0, 1.0) or seed is None:
        return (1.0,) * n
    rng = np.random.default_rng([seed, 7])
    return tuple(rng.uniform(lo, hi, size=n).tolist())


def task_gain_factors(task: RunTask, spec: Spec) -> tuple[float, ...]:
    """The plant's gain factors of a task: per input (:func:`gain_factors`), or for a planar arm
    the one factor of its masses (:func:`mass_scale`)."""
    if spec.system.model == "planar_arm":
        return (mass_scale(task),)
    return gain_factors(task.seed, spec.n, task.gain_scale)


def mass_scale(task: RunTask) -> float:
    """A planar-arm run's plant masses ÷ the model's: uniform in the study's ``gain_scale`` range
    (LO = HI: that factor), drawn from the seed's own stream as :func:`gain_factors` draws a gain;
    1 without a range."""
    return gain_factors(task.seed, 1, task.gain_scale)[0] if task.seed is not None else 1.0


def seeded_spec(
    spec: Spec,
    seed: int,
    bound: float,
    kind: str = "random",
    gain_scale: tuple[float, float] = (1.0, 1.0),
) -> Spec:
    """The task of one seed: x0 uniform in the central half of S (a tube needs room around x0),
    a seeded disturbance of class ``kind`` with ‖w‖∞ ≤ ``bound`` (none when 0) and, when a gain
    range other than (1, 1) is studied, that range declared as ``system.gain_range``. The one draw
    every study, tuning search and test uses."""
    rng = np.random.default_rng(seed)
    lo, hi = spec.initial.lo_array, spec.initial.hi_array
    c, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    x0 = c + rng.uniform(-0.5, 0.5, size=spec.n) * half
    near = spec.disturbance.near
    dist = (
        DisturbanceSettings(kind=kind, bound=bound, seed=seed, near=near)
        if bound > 0
        else DisturbanceSettings()
    )
    if spec.system.robot:  # a robot's position drawn as above, its heading the task's
        state = (*x0.tolist(), *spec.state0[spec.n :])
        out = dataclasses.replace(spec, x0=tuple(x0.tolist()), state0=state, disturbance=dist)
    else:
        out = dataclasses.replace(spec, x0=tuple(x0.tolist()), disturbance=dist)
    if tuple(map(float, gain_scale)) != (1.0, 1.0) and spec.system.model != "planar_arm":
        # (a planar arm's declared mass range stays the task's: the drawn range lies inside it)
        system = dataclasses.replace(spec.system, gain_range=tuple(map(float, gain_scale)))
        out = dataclasses.replace(out, system=system)
    return out


def task_spec(task: RunTask) -> Spec:
    """The task's spec with the seed's x0 and disturbance (the spec itself without a seed)."""
    if task.seed is None:
        return task.spec
    return seeded_spec(task.spec, task.seed, task.bound, task.disturbance, task.gain_scale)


def task_model(task: RunTask, spec: Spec) -> ControlAffineSystem:
    """The model of a task's run: the task's own system, or the built-in one its spec names; a
    study's declared gain range (``gain_scale``) is declared on either."""
    model = as_task(spec, task.system).system
    declared = spec.system.gain_range
    if task.system is not None and declared != (1.0, 1.0) and model.gain_range != declared:
        model = model.with_gain_range(*declared)
    return model


def task_plant(task: RunTask, spec: Spec, model: ControlAffineSystem) -> ControlAffineSystem:
    """The plant a task's run is simulated on (the model itself when there is no mismatch)."""
    factors = gain_factors(task.seed, spec.n, task.gain_scale)
    return mismatched_plant(model, task.gain_error, task.drift, factors)


def design_info(task: RunTask, spec: Spec) -> dict:
    """What every method's design is told of a task: w̄, the control period and the input box."""
    w_max = spec.disturbance.bound if task.w_max is None else task.w_max
    return dict(w_max=w_max, period=task.period, u_max=task.u_max)


def task_synthesis(task: RunTask, spec: Spec | None = None):
    """The synthesis an STT task runs on (``spec``: its spec, :func:`task_spec`), from the method
    registry (:func:`~stt_sym.study.methods.stt_synthesis`, memoised by value: the task's method,
    made for its run, is made from this very synthesis)."""
    spec = task_spec(task) if spec is None else spec
    return stt_synthesis(
        task.method,
        spec,
        system=task_model(task, spec),
        overrides=dict(task.settings),
        **design_info(task, spec),
    )


def task_case(task: RunTask) -> str:
    parts = [f"period={task.period:g}", f"bound={task.bound:g}", f"u_max={task.u_max:g}"]
    if task.disturbance != "random" and task.bound > 0:
        parts.append(f"disturbance={task.disturbance}")
    if tuple(task.gain_scale) != (1.0, 1.0):
        parts.append(f"gain_scale={task.gain_scale[0]:g},{task.gain_scale[1]:g}")
    if task.gain_error or task.drift:
        parts += [f"gain_error={task.gain_error:g}", f"drift={task.drift:g}"]
    return " ".join(parts)


def check_disturbance(kind: str, name: str = "--disturbance") -> str:
    """A study's disturbance class (an earlier name mapped to the current one,
    :data:`~stt_sym.task.spec.DISTURBANCE_ALIASES`), or a one-line SpecError listing the classes."""
    kind = disturbance_kind(kind)
    if kind not in DISTURBANCE_CLASSES:
        raise SpecError(f"{name}={kind!r}: expected one of {', '.join(DISTURBANCE_CLASSES)}")
    return kind


def parse_gain_scale(text, name: str = "--gain-scale") -> tuple[float, float]:
    """``"LO,HI"`` (or a pair) → (lo, hi) with 0 < lo <= hi, finite; else a one-line SpecError."""
    expected = "LO,HI: two finite numbers with 0 < LO <= HI (e.g. 0.8,1.25)"
    parts = text.split(",") if isinstance(text, str) else list(text)
    try:
        lo, hi = (float(v) for v in parts)
    except (TypeError, ValueError):
        raise SpecError(f"{name}={text!r}: expected {expected}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
        raise SpecError(f"{name}={text!r}: expected {expected}")
    if hi / lo > 1e6:
        raise SpecError(f"{name}={text!r}: expected HI / LO <= 1e6")
    return (lo, hi)


def make_tasks(
    spec: Spec,
    methods: Sequence[str],
    runs: int,
    *,
    period: float = 0.02,
    bound: float = 0.0,
    u_max: float = math.inf,
    sweep: dict[str, Sequence[float]] | None = None,
    gain_error: float = 0.0,
    drift: float = 0.0,
    seed0: int = 0,
    settings: dict[str, dict] | None = None,
    disturbance: str = "random",
    gain_scale: tuple[float, float] | str = (1.0, 1.0),
    system: ControlAffineSystem | None = None,
) -> list[RunTask]:
    """Every (sweep point, seed, method) task; ``sweep`` values replace the scalar of their key.

    ``settings`` maps a method token to its settings overrides; ``disturbance`` is the class of
    every seed's realisation, ``gain_scale`` the plant's gain range (declared to the methods).
    ``spec`` may be a :class:`~stt_sym.task.task.Task` and ``system`` a user's own model (the
    default: the built-in model the spec names). Bad input: one-line SpecError.
    """
    if isinstance(spec, Task) or system is not None:
        task = as_task(spec, system)
        own = task.system if (system is not None or not _is_builtin(task)) else None
        spec, system = task.spec, own
    disturbance = check_disturbance(disturbance)
    gain_scale = parse_gain_scale(gain_scale)
    for m in methods:
        method_info(m)  # unknown token: one line listing the tokens
    if runs < 1:
        raise SpecError(f"--runs={runs}: expected at least 1")
    if seed0 < 0:
        raise SpecError(f"--seed={seed0}: expected an integer >= 0")
    check_period(period, "--period")
    check_bound(bound, "--bound", t_end=spec.t_end)
    check_u_max(u_max, "--u-max")
    for name, v in (("--gain-error", gain_error), ("--drift", drift)):
        if not math.isfinite(v) or v < 0 or (name == "--gain-error" and v >= 1):
            raise SpecError(
                f"{name}={v!r}: expected a finite value >= 0" + (" and < 1" if name == "--gain-error" else "")
            )
    sweep = dict(sweep or {})
    periods = tuple(sweep.get("period", (period,)))
    bounds = tuple(sweep.get("bound", (bound,)))
    for b in bounds:  # the upper limit depends on the task's horizon
        check_bound(b, "--sweep bound" if "bound" in sweep else "--bound", t_end=spec.t_end)
    u_maxes = tuple(sweep.get("u_max", (u_max,)))
    check_robot_study(
        spec,
        u_maxes=u_maxes,
        disturbance=disturbance,
        gain_scale=gain_scale,
        gain_error=gain_error,
        drift=drift,
        periods=periods,
    )
    check_robot_methods(spec, methods, disturbance)
    settings = settings or {}
    return [
        RunTask(
            spec,
            m,
            seed0 + i,
            bound=float(b),
            gain_error=gain_error,
            drift=drift,
            period=float(h),
            u_max=float(um),
            settings=tuple(sorted(settings.get(m, {}).items())),
            disturbance=disturbance,
            gain_scale=gain_scale,
            system=system,
        )
        for h, b, um in itertools.product(periods, bounds, u_maxes)
        for i in range(runs)
        for m in methods
    ]


def _is_builtin(task: Task) -> bool:
    return task.system == as_task(task.spec).system
