"""One interface for every control method, and the registry of method tokens.

A *method* is anything that satisfies :class:`Method`: a ``name``, its ``settings`` (a
dataclass), ``reset()``, ``u = method(t, x)``, the ``decisions`` it recorded in the last run
(:class:`Decision`; may be empty when one call is one decision, then the simulator's timing of
the calls is the decision time) and ``notes()``. Every STT variant, MPC, the CBF-QP and the
minimum-energy reference are methods, made by :func:`make_method` from a *token*:

* the STT tokens are registered here: ``stt-smooth``, ``stt-closed-form``, ``stt-circumvent`` and
  each one's ``-ideal`` twin, simulated in continuous time (the law evaluated inside the ODE's
  right-hand side: an infinite control rate, an idealisation reported beside the sampled rows);
* other packages register theirs through the ``stt_sym.study.methods`` entry-point group (the
  ``comparisons`` package registers ``mpc``, ``cbf-qp``, ``cbf-qp-cvxpy`` and ``reference``; see
  pyproject.toml): the core never imports them. An entry point names a callable that takes no
  argument and calls :func:`register_method`.

Input bound. ``make_method(..., u_max=...)`` gives every method the same componentwise box
|u_i| ≤ u_max: the baselines receive it (their optimisers know the bound) and are clipped by
:class:`Saturated`; the STT law is clipped inside its CasADi expression
(:class:`SaturatedSTTController`), so the sampled and the continuous-time rows saturate alike.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from importlib import metadata
from typing import Any, Protocol, runtime_checkable

import casadi as ca
import numpy as np

from stt_sym.control.law import Law, STTController
from stt_sym.errors import InputBoxError, PlanError, SpecError
from stt_sym.memo import memo, memoised
from stt_sym.synthesis.pipeline import synthesize
from stt_sym.task.checks import check_bound, check_period, check_u_max
from stt_sym.task.options import LawOptions, PlanOptions, Problem, SimOptions, TubeOptions, spec_of
from stt_sym.task.spec import SMOOTH_MODES, TUBE_KINDS, Spec
from stt_sym.task.systems import ControlAffineSystem
from stt_sym.verify.sampled import certify_sampled

__all__ = [
    "ENTRY_POINT_GROUP",
    "Decision",
    "Method",
    "MethodInfo",
    "MethodReport",
    "STTMethod",
    "Saturated",
    "SaturatedSTTController",
    "check_robot_methods",
    "is_stt_token",
    "make_method",
    "method_info",
    "method_tokens",
    "register_method",
    "stt_synthesis",
    "unknown_settings",
]

#: The entry-point group other packages register their methods under.
ENTRY_POINT_GROUP = "stt_sym.methods"


@dataclass(frozen=True)
class Decision:
    """One decision of a method: when, the compute it took [s] as called from Python, and how it
    ended; ``native_s``: the part of it the compiled solver measured itself (None: not known)."""

    t: float
    compute_s: float
    status: str = "ok"
    native_s: float | None = None


@dataclass(frozen=True)
class MethodReport:
    """What a method reports of its last run besides the simulation: the source of a row's
    method fields (label, settings, decisions) and of what the method can prove or got stuck in.

    ``tube``: the tube of a tube method (None otherwise); ``held_certificate``: the sampled-data
    certificate of the law at the run's period (sampled STT runs; None in continuous time and for
    the baselines); ``deadlocked``: the method ended stuck (e.g. a CBF-QP at a saddle of its barriers);
    ``native_what``: what the decisions' ``native_s`` measure (e.g. "OSQP update + solve").
    ``guarantee`` / ``guarantee_kept``: what a method without a tube guarantees of itself, and
    whether the run kept it (MPC: its tightened constraints; CBF-QP: h ≥ 0 at every tick; a tube
    method's is judged from the run: stayed in the tube); ``solver_failures``: its optimiser's
    failures (MPC solves, CBF-QP QPs; None for a method without one).
    """

    label: str
    settings: dict
    decisions: tuple[Decision, ...] = ()
    tube: Any = None
    held_certificate: Any = None
    deadlocked: bool = False
    native_what: str | None = None
    guarantee: str | None = None
    guarantee_kept: bool | None = None
    solver_failures: int | None = None


def settings_dict(settings) -> dict:
    """A method's settings as a plain dict: the settings' own ``to_dict()`` where they define one
    (the one conversion of that type, e.g. MPC's, whose solver options it makes plain data), else
    the fields of a dataclass or the entries of a mapping."""
    if hasattr(settings, "to_dict"):
        return settings.to_dict()
    return dataclasses.asdict(settings) if dataclasses.is_dataclass(settings) else dict(settings or {})


@runtime_checkable
class Method(Protocol):
    """The calling convention every method shares in :func:`stt_sym.sim.simulate.simulate`."""

    name: str
    decisions: list

    @property
    def settings(self) -> Any: ...

    def reset(self) -> None: ...

    def __call__(self, t: float, x: np.ndarray) -> np.ndarray: ...

    def notes(self) -> list[str]: ...

    def report(self) -> MethodReport: ...


#: factory(spec, *, system, w_max, period, u_max, overrides) -> Method
Factory = Callable[..., Method]


@dataclass(frozen=True)
class MethodInfo:
    """A registered token: its factory, a one-line description and how it is simulated.

    ``continuous``: simulated in continuous time (the "ideal" rows). ``saturates``: the factory
    applies u_max itself (else :func:`make_method` wraps the method in :class:`Saturated`).
    Every sampled method may be advanced by a study in lock step with other runs of itself
    (:mod:`stt_sym.sim.batch`, same numbers); methods of one ``family`` (the sampled STT
    variants) also with each other's runs. ``tube_kind``: the STT tube a core STT token runs on
    ("auto": the one ``tube.kind = "auto"`` takes for the task; None for every other method).
    ``robot``: the robot models (``system.model``) the token has a design for
    (:mod:`stt_sym.task.robots`): the STT on the robot's output loop, or a baseline of the robot's
    own model (:mod:`comparisons.unicycle`); empty: none. ``robot_worst``: the robot models on
    which the method states its own worst push (``worst_push``, the ``worst`` class); a robot
    study under ``worst`` refuses any other in one line.
    """

    token: str
    factory: Factory
    description: str
    continuous: bool = False
    saturates: bool = False
    family: str | None = None
    tube_kind: str | None = None
    robot: tuple[str, ...] = ()
    robot_worst: tuple[str, ...] = ()


_REGISTRY: dict[str, MethodInfo] = {}
_PLUGINS_LOADED = False


def register_method(
    token: str,
    factory: Factory,
    *,
    description: str,
    continuous: bool = False,
    saturates: bool = False,
    family: str | None = None,
    tube_kind: str | None = None,
    robot: tuple[str, ...] = (),
    robot_worst: tuple[str, ...] = (),
) -> None:
    """Register (or replace) the method ``token`` (flags: :class:`MethodInfo`)."""
    if not token or token != token.strip().lower() or "," in token or " " in token:
        raise ValueError(f"token={token!r}: expected a lower-case name without commas or spaces")
    robot = (robot,) if isinstance(robot, str) else tuple(robot)
    robot_worst = (robot_worst,) if isinstance(robot_worst, str) else tuple(robot_worst)
    _REGISTRY[token] = MethodInfo(
        token, factory, description, continuous, saturates, family, tube_kind, robot, robot_worst
    )


def check_robot_methods(spec: Spec, methods, disturbance: str | None = None) -> None:
    """On a robot task, refuse in one line a method with no design for the task's robot model
    (:attr:`MethodInfo.robot`) and, under ``disturbance = "worst"``, one that states no worst
    push on it (:attr:`MethodInfo.robot_worst`)."""
    if not spec.system.robot:
        return
    model = spec.system.model
    for token in methods:
        if disturbance == "worst" and model in method_info(token).robot:
            if model not in method_info(token).robot_worst:
                ok = ", ".join(t for t in method_tokens() if model in _REGISTRY[t].robot_worst)
                raise SpecError(
                    f"method {token!r}: states no worst-case push (worst_push) on a {model}; expected "
                    f"one of {ok or 'none'}, or another disturbance kind"
                )
        if model not in method_info(token).robot:
            ok = ", ".join(t for t in method_tokens() if model in _REGISTRY[t].robot)
            expected = (
                f"expected one of {ok}" if ok else "no method has one yet (`stt-sym check` and `run` do)"
            )
            raise SpecError(
                f"method {token!r}: no design for a robot task (system.model={model!r}); {expected}"
            )


def _load_plugins() -> None:
    """Run every entry point's registration once; marked done only when all of them succeeded,
    so a plugin that failed to import is retried (and fails loudly) at the next lookup."""
    global _PLUGINS_LOADED
    if _PLUGINS_LOADED:
        return
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        ep.load()()
    _PLUGINS_LOADED = True


def method_tokens() -> tuple[str, ...]:
    """Every registered token (the core's STT tokens and the entry points' methods)."""
    _load_plugins()
    return tuple(_REGISTRY)


def method_info(token: str) -> MethodInfo:
    """The registration of ``token``; unknown tokens are a one-line :class:`SpecError`."""
    _load_plugins()
    try:
        return _REGISTRY[token]
    except KeyError:
        raise SpecError(f"method {token!r}: unknown; expected one of {', '.join(_REGISTRY)}") from None


def make_method(
    token: str,
    spec: Spec,
    *,
    system: ControlAffineSystem | None = None,
    w_max: float = 0.0,
    period: float = 0.02,
    u_max: float = math.inf,
    settings_overrides: Mapping[str, Any] | None = None,
) -> Method:
    """A fresh method ``token`` for ``spec``.

    Parameters
    ----------
    system : ControlAffineSystem, optional
        The model a model-based method may use (default: the task's nominal model); never the
        plant of a mismatch study.
    w_max : float
        The disturbance bound ‖w‖∞ ≤ w̄ of the run: the same information for every method (a
        method that cannot use it ignores it).
    period : float
        The control period the method will be sampled at [s].
    u_max : float
        Componentwise input bound |u_i| ≤ u_max (``inf``: none), the same for every method.
    settings_overrides : mapping, optional
        Method-specific settings (constructor keywords); unknown keys are a :class:`SpecError`.
    """
    info = method_info(token)
    check_period(period)
    check_u_max(u_max)
    check_bound(w_max, "w_max", t_end=spec.t_end)
    method = info.factory(
        spec,
        system=system,
        w_max=float(w_max),
        period=float(period),
        u_max=float(u_max),
        overrides=dict(settings_overrides or {}),
    )
    if math.isfinite(u_max) and not info.saturates:
        method = Saturated(method, u_max)
    return method


def unknown_settings(token: str, given: Mapping, allowed) -> None:
    """Raise a one-line :class:`SpecError` for setting keys of ``token`` not in ``allowed``."""
    extra = sorted(set(given) - set(allowed))
    if extra:
        raise SpecError(
            f"settings of {token!r}: unknown key(s) {', '.join(extra)}; expected some of "
            f"{', '.join(sorted(allowed))}"
        )


class Saturated:
    """``method`` with its input clipped to the box |u_i| ≤ ``u_max`` (the same for every method)."""

    def __init__(self, method: Method, u_max: float):
        self.method = method
        self.u_max = float(u_max)
        self.name = method.name
        push = getattr(method, "worst_push", None)
        if push is not None:  # the clip changes the input, not the method's own worst case
            self.worst_push, self.worst_key = push, method.worst_key

    @property
    def settings(self):
        return self.method.settings

    @property
    def decisions(self) -> list:
        return self.method.decisions

    def reset(self) -> None:
        self.method.reset()

    def __call__(self, t: float, x) -> np.ndarray:
        return np.clip(np.asarray(self.method(t, x), dtype=float), -self.u_max, self.u_max)

    def notes(self) -> list[str]:
        return self.method.notes()

    def report(self) -> MethodReport:
        return self.method.report()


@dataclass
class STTMethod(STTController):
    """The STT controller as a method: the controller and the held-loop certificate of its law
    (``sampled_certificate``, None in continuous time), reported with every run."""

    sampled_certificate: Any = None
    #: The synthesis the controller was made from (its tube, law and certificates), kept so that a
    #: study times the generated C code of the very design that ran.
    synthesis: Any = None
    #: The settings overrides the method was made with (a study's, a tuning search's), reported
    #: in its rows' settings beside the law and gain they gave.
    overrides: dict = dataclasses.field(default_factory=dict)

    def report(self) -> MethodReport:
        settings = settings_dict(self.settings)
        if self.overrides:
            settings["overrides"] = dict(self.overrides)
        return MethodReport(
            self.name,
            settings,
            tuple(self.decisions),
            tube=self.tube,
            held_certificate=self.sampled_certificate,
        )


@dataclass
class SaturatedSTTController(STTMethod):
    """The STT law clipped to |u_i| ≤ ``u_max`` inside its expression.

    The clip is part of the law's expression (:meth:`law_on`), so the sampled loop (``__call__``),
    the continuous-time closed loop (``symbols``) and the law applied to the tube piece by piece
    apply the same saturated law. Outside the box the tube's guarantee no longer holds; the runs
    measure what is left of it.
    """

    u_max: float = math.inf

    def law_on(self, t, x, z, lo, up, zdot):
        u, e, viol = STTMethod.law_on(self, t, x, z, lo, up, zdot)
        return ca.fmin(ca.fmax(u, -self.u_max), self.u_max), e, viol


#: Every tube kind the core builds is a method (a new kind registers itself).
_STT_KINDS = TUBE_KINDS
#: The settings overrides of an STT token (a study's ``settings={token: {...}}``): the smooth tube's
#: ``mode``, the plan's ``rule``, the paper law's ``kappa`` and ``e_max``, the tube's ``tube_step``;
#: and the knobs of the design a search tunes (:mod:`stt_sym.study.tuning`): ``law``, the law shape
#: asked of the design (``[controller] law``: auto, paper, bounded, feedforward, soft);
#: ``kappa_factor``, the designed gain κ scaled by this factor and the held loop certified again at
#: the scaled gain (its certificate, held or not, is the run's); ``width`` and
#: ``max_width_factor``, the minimum-effort tube's ``tube.width`` (auto, constant, variable) and
#: ``tube.max_width_factor`` (its widest half-width as a multiple of w/2 under the variable width).
_STT_SETTINGS = (
    "mode",
    "rule",
    "kappa",
    "e_max",
    "tube_step",
    "law",
    "kappa_factor",
    "width",
    "max_width_factor",
)


def is_stt_token(token: str) -> bool:
    """Whether ``token`` is one of the core's STT tokens (``stt-KIND`` or ``stt-KIND-ideal``)."""
    info = _REGISTRY.get(token)
    return info is not None and info.tube_kind is not None


def stt_synthesis(
    token: str,
    spec: Spec,
    *,
    system=None,
    w_max: float,
    period: float,
    overrides: Mapping,
    u_max: float = math.inf,
):
    """The synthesis an STT token runs on: its tube and the law designed for ``period``, w̄ and
    the input box (``-ideal`` tokens: the paper's law in continuous time); the one place the STT
    factories and a study's timing of the generated C code (:mod:`stt_sym.study.engine`) get it from.

    Sampled under a box, the law, κ and the tube are designed to fit it (certified peak
    |u_i| ≤ u_max). When no design fits, the design without the box (on the constant width, when
    the width is the design's to choose) is returned, to be run clipped, with the refusal in
    ``box_refusal`` (its held-loop certificate does not hold then)."""
    if not is_stt_token(token):
        raise SpecError(f"method {token!r}: not an STT token; expected stt-KIND or stt-KIND-ideal")
    unknown_settings(token, overrides, _STT_SETTINGS)
    key = tuple(sorted((str(k), v) for k, v in overrides.items()))
    syn = _stt_synthesis(token, design_key(spec), system, float(w_max), float(period), key, float(u_max))
    return syn if syn.spec == spec else dataclasses.replace(syn, spec=spec)


def design_key(spec: Spec) -> tuple:
    """What an STT design reads of a spec: the problem, the options of the plan, the tube, the law
    and the run, and the model's declarations (the minimum-effort tube reads the model's name).
    Not the disturbance realisation (kind, seed, frequency), which the design never sees (it is
    told the bound w̄ only), nor the task's name: runs of one seed under different disturbance
    classes — the cells of a scenario matrix — so share one design."""
    parts = (Problem, PlanOptions, TubeOptions, LawOptions, SimOptions)
    return (*(part.of(spec) for part in parts), spec.system)


@memoised("stt-syntheses", 8, "STT method designs by (token, design key, system, w̄, h, settings, u_max)")
def _stt_synthesis(token, design, system, w_max, period, overrides, u_max):
    """:func:`stt_synthesis` memoised by value (a synthesis is a pure function of its arguments
    and is not changed once returned), designed on the spec of its key (:func:`design_key`): a
    run and the study's timing of its generated C code in the same process share one design
    instead of repeating the search, and so do the runs of one seed in the disturbance classes of
    a unit."""
    overrides = dict(overrides)
    info = method_info(token)
    kind = info.tube_kind
    mode = overrides.get("mode")
    if mode is not None and mode not in SMOOTH_MODES:
        raise SpecError(f"settings of {token!r}: mode={mode!r}; expected one of {', '.join(SMOOTH_MODES)}")
    spec = _with_stt_settings(token, spec_of(*design), overrides)
    factor = _kappa_factor(token, overrides.get("kappa_factor", 1.0))
    # Sampled: the law and its gain are designed for this period, w̄ and box (the same
    # information every method gets); ideal: the paper's law in continuous time.
    common = dict(kind=kind, mode=mode, rule=overrides.get("rule"), system=system, w_max=w_max, check=False)
    if info.continuous:
        return _scaled_gain(synthesize(spec, period=None, **common), factor, None, w_max)
    if spec.system.robot and not math.isfinite(u_max):
        u_max = None  # a robot's box is its own: the loop's box the output spec states
    try:
        syn = synthesize(spec, period=period, u_max=u_max, **common)
    except InputBoxError as exc:
        if u_max is None or not math.isfinite(u_max):
            raise
        # The unboxed design runs clipped, without the wide width (a wide variable tube moves
        # faster and needs larger peaks, so it clips more).
        syn = synthesize(spec, period=period, u_max=math.inf, wide=False, **common)
        syn = dataclasses.replace(syn, box_refusal=str(exc))
    return _scaled_gain(syn, factor, period, w_max)


def _with_stt_settings(token: str, spec: Spec, overrides: Mapping) -> Spec:
    """The spec with the controller and tube settings an STT token's overrides name (``kappa``,
    ``e_max``, ``law``; ``width``, ``max_width_factor``), each checked as the spec checks it."""
    controller = {k: float(overrides[k]) for k in ("kappa", "e_max") if k in overrides}
    if "law" in overrides:
        controller["law"] = overrides["law"]
    tube = {k: overrides[k] for k in ("width", "max_width_factor") if k in overrides}
    try:
        if controller:
            spec = dataclasses.replace(spec, controller=dataclasses.replace(spec.controller, **controller))
        if tube:
            spec = spec.with_options(**tube)
    except (SpecError, TypeError, ValueError) as exc:
        raise SpecError(f"settings of {token!r}: {exc}") from None
    return spec


def _kappa_factor(token: str, value) -> float:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    if not (ok and math.isfinite(value) and 0 < value <= 1e3):
        raise SpecError(f"settings of {token!r}: kappa_factor={value!r}; expected a number in (0, 1000]")
    return float(value)


def _scaled_gain(syn, factor: float, period: float | None, w_max: float):
    """The synthesis with its law's gain κ scaled by ``factor`` (1: the synthesis itself). With a
    period the held loop is certified again at the scaled gain: the certificate is the scaled
    law's, held or not (a gain the design did not choose may leave the loop uncertified)."""
    if factor == 1.0:
        return syn
    base = syn.controller
    law = Law(base.law, base.kappa * factor, base.e_max, base.interior)
    ctrl = dataclasses.replace(base, kappa=law.kappa)
    note = f"kappa_factor {factor:g}: the designed gain κ = {base.kappa:.4g} scaled to {law.kappa:.4g}"
    if period is None or syn.sampled is None:
        return dataclasses.replace(syn, controller=ctrl, notes=(*syn.notes, note))
    cert = certify_sampled(syn.tube, syn.system, period, w_max, law)
    return dataclasses.replace(
        syn, controller=ctrl, sampled=cert, notes=(*syn.notes, f"{note} ({cert.status})")
    )


def _stt_factory(kind: str, continuous: bool) -> Factory:
    token = f"stt-{kind}" + ("-ideal" if continuous else "")

    def factory(spec, *, system, w_max, period, u_max, overrides) -> STTMethod:
        if spec.system.model == "double_integrator":
            return _second_order_stt(token, spec, w_max, period, overrides)
        if spec.system.model == "planar_arm":
            return _arm_stt(token, spec, period, overrides)
        syn = stt_synthesis(
            token, spec, system=system, w_max=w_max, period=period, u_max=u_max, overrides=overrides
        )
        base = syn.controller
        kw = {
            "kappa": base.kappa,
            "e_max": base.e_max,
            "tube_step": float(overrides.get("tube_step", 0.01)),
            "law": base.law,
            "period": base.period,
            "interior": base.interior,
        }
        held = _within_input_box(syn.sampled, u_max, syn.box_refusal)  # None in continuous time
        kw.update(sampled_certificate=held, synthesis=syn, overrides=dict(overrides))
        if math.isfinite(u_max):
            ctrl = SaturatedSTTController(syn.tube, u_max=u_max, **kw)
        else:
            ctrl = STTMethod(syn.tube, **kw)
        if continuous:
            ctrl.name = f"{ctrl.name}, ideal (continuous time)"
        return ctrl

    return factory


#: Held designs of double-integrator tasks by (design key, w̄, rule): the runs of one seed under
#: several disturbance classes share one design.
_SECOND_ORDER_DESIGNS = memo("second-order-study-designs", 16, "double-integrator designs of a study")


def _second_order_stt(token: str, spec: Spec, w_max: float, period: float, overrides: Mapping) -> STTMethod:
    """The STT of a double-integrator task in a study: the held design of
    :func:`stt_sym.synthesis.second_order.design_second_order` at the study's period, which must be
    the task's own ``[controller] period`` when it states one (the design `stt-sym run` makes);
    refused in one line in continuous time or at another period, a :class:`PlanError` (the row's
    "no design") when nothing is proven."""
    from stt_sym.synthesis.second_order import design_second_order, second_order_spec

    info = method_info(token)
    if info.continuous or info.tube_kind not in ("optimal", "auto"):
        raise SpecError(
            f"method {token!r}: a double integrator's design is the held minimum-effort tube; expected "
            "stt-optimal or stt-auto"
        )
    unknown_settings(token, overrides, ("rule",))
    own = spec.controller.period
    if own is not None and not math.isclose(float(period), float(own), rel_tol=1e-9):
        raise SpecError(
            f"--period={period:g}: a double-integrator task is designed and certified at its own "
            f"[controller] period = {own:g} s; expected --period {own:g}"
        )
    s2 = second_order_spec(spec, period, w_max)
    rule = overrides.get("rule")
    key = (design_key(s2), float(s2.disturbance.bound), rule)
    design = _SECOND_ORDER_DESIGNS.get_or_make(key, lambda: design_second_order(s2, rule=rule))
    if not design.certified:
        raise PlanError(design.reason)
    syn = design.synthesis
    base = syn.controller
    ctrl = STTMethod(
        syn.tube, kappa=base.kappa, e_max=base.e_max, law=base.law, period=base.period,
        interior=base.interior, sampled_certificate=syn.sampled, synthesis=syn, overrides=dict(overrides),
    )  # fmt: skip
    ctrl.second_order = design  # the run drives design.robot (its β, λ) through the robot loop
    return ctrl


#: Planar-arm designs of a study by (design key, period, rule).
_ARM_DESIGNS = memo("arm-study-designs", 16, "planar-arm designs of a study")


def _arm_stt(token: str, spec: Spec, period: float, overrides: Mapping) -> STTMethod:
    """The STT of a planar-arm task in a study: :func:`stt_sym.synthesis.planar_arm.design_arm` at
    the study's period. It certifies nothing (a held model-free torque loop has no certificate,
    docs/design.md §13), so its refusal is the row's one-line "no design" (a :class:`PlanError`);
    the other methods of the study run on."""
    from stt_sym.synthesis.planar_arm import design_arm

    info = method_info(token)
    if info.continuous or info.tube_kind not in ("optimal", "auto"):
        raise SpecError(
            f"method {token!r}: a planar arm's tube is the minimum-effort tube; expected stt-optimal or "
            "stt-auto"
        )
    unknown_settings(token, overrides, ("rule",))
    rule = overrides.get("rule")
    s = dataclasses.replace(spec, controller=dataclasses.replace(spec.controller, period=float(period)))
    key = (design_key(s), float(period), rule)
    design = _ARM_DESIGNS.get_or_make(key, lambda: design_arm(s, rule=rule))
    if not design.certified:
        raise PlanError(design.reason)
    raise AssertionError("a planar-arm design is never certified here")  # pragma: no cover


def _within_input_box(cert, u_max: float, why: str | None = None):
    """The held-loop certificate of the law as run under the input box |u_i| <= u_max.

    The certificate is of the unsaturated law; it carries over only when its proven peak |u_i|
    stays inside the box (then the saturation never acts). Otherwise the saturated loop is not
    what was certified, and the certificate says so.
    """
    if cert is None or not cert.certified or not math.isfinite(u_max):
        return cert
    if why is not None:
        return dataclasses.replace(cert, status="not certified", reason=why)
    peak = max(cert.u_peak)
    if peak <= u_max:
        return cert
    i = int(np.argmax(cert.u_peak))
    reason = (
        f"the certified law needs |u{i + 1}| up to {peak:.3g} > u_max = {u_max:g}; "
        "the saturated loop is not certified"
    )
    return dataclasses.replace(cert, status="not certified", reason=reason)


#: The tube of each STT token's description; ``auto`` is the kind ``stt-sym run`` takes by default.
_TUBE_OF = {
    **{kind: f"the {kind} tube" for kind in _STT_KINDS},
    "auto": 'the tube tube.kind = "auto" takes (smooth where the detours clear every obstacle, else optimal)',
}
for _kind in (*_STT_KINDS, "auto"):
    register_method(
        f"stt-{_kind}",
        _stt_factory(_kind, False),
        description=f"STT controller on {_TUBE_OF[_kind]}, sampled (ZOH) at the control period",
        saturates=True,
        family="stt",
        tube_kind=_kind,
        robot=("unicycle", "double_integrator", "planar_arm")
        if _kind in ("optimal", "auto")
        else ("unicycle",),
        robot_worst=("unicycle", "double_integrator"),  # RobotController.worst_push
    )
for _kind in (*_STT_KINDS, "auto"):
    register_method(
        f"stt-{_kind}-ideal",
        _stt_factory(_kind, True),
        description=f"STT controller on {_TUBE_OF[_kind]} in continuous time (ideal: infinite rate)",
        continuous=True,
        saturates=True,
        tube_kind=_kind,
        robot=("unicycle",),
        robot_worst=("unicycle",),
    )
