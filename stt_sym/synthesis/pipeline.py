"""The whole data flow in one call: spec → plan → tube → certificate → controller.

Spec ──plan_for──▶ Plan ──build_tube──▶ Tube ──certify──▶ Certificate
                                          ├──certify_sampled──▶ SampledCertificate (a period h)
                                          └──STTController──▶ u(t, x, z) ──▶ simulate / C code

The plant is one :class:`~stt_sym.task.systems.ControlAffineSystem` object that flows through every
stage (planning checks its region, certification its region and stated bounds, simulation and
the C export its dynamics); by default the task's built-in model, or a user's own.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from stt_sym.control.law import STTController
from stt_sym.errors import InputBoxError, PlanError, SpecError
from stt_sym.plan.detours import Plan
from stt_sym.synthesis.law_design import design_law
from stt_sym.synthesis.routes import build_tube, plan_for, plan_for_kind, resolve_kind
from stt_sym.task.checks import check_period, check_u_max
from stt_sym.task.options import LawOptions, PlanOptions, TubeOptions, spec_with
from stt_sym.task.spec import Spec
from stt_sym.task.systems import ControlAffineSystem
from stt_sym.task.task import Task, as_task
from stt_sym.tubes import Tube
from stt_sym.tubes.optimal import required_speed
from stt_sym.verify.certify import Certificate, certify
from stt_sym.verify.kinematics import kinematics
from stt_sym.verify.sampled import SampledCertificate

__all__ = ["Synthesis", "synthesize"]

#: Transition lengths tried, as multiples of the task's Δ, when a period does not certify.
DELTA_FACTORS = (1.25, 1.5, 1.75, 2.0, 2.5, 3.0)


@dataclass(frozen=True)
class Synthesis:
    #: The task as the caller stated it (with the options given to :func:`synthesize` stated in
    #: it); what a design resolved (a sampled design's width, a longer Δ, a narrower tube) is
    #: stated by its plan's and tube's specs (``syn.tube.plan.spec``).
    spec: Spec
    plan: Plan
    tube: Tube
    controller: STTController
    certificate: Certificate | None
    system: ControlAffineSystem | None = None
    sampled: SampledCertificate | None = None
    notes: tuple[str, ...] = ()
    #: Set by a caller that asked for an input box no design fits and took the design without it.
    box_refusal: str | None = None

    @property
    def label(self) -> str:
        return self.tube.label

    @property
    def period(self) -> float | None:
        return self.controller.period


def synthesize(
    spec: Spec | Task,
    *,
    kind: str | None = None,
    mode: str | None = None,
    rule: str | None = None,
    plan: Plan | PlanOptions | None = None,
    check: bool = True,
    system: ControlAffineSystem | None = None,
    period: float | None = None,
    w_max: float | None = None,
    fit: bool = True,
    u_max: float | None = None,
    wide: bool = True,
    tube: TubeOptions | None = None,
    law: LawOptions | None = None,
) -> Synthesis:
    """Plan, build, (optionally) certify a tube and wrap it in the STT controller.

    Parameters
    ----------
    spec : Spec or Task
        The task (a :class:`~stt_sym.task.task.Task` carries its resolved model).
    plan : Plan or PlanOptions, optional
        A plan to build on, or the planning options (default: the spec's, ``PlanOptions.of(spec)``).
    tube, law : TubeOptions, LawOptions, optional
        The options of the tube and of the law and its design (default: the spec's). Options
        given are stated in the synthesis's spec (:func:`~stt_sym.task.options.spec_with`): the
        result is the one of a spec that states them.
    system : ControlAffineSystem, optional
        The plant (default: the task's, or for a spec its built-in model with its ``[system]``
        declarations).
    period : float, optional
        Control period h (default: the law options' ``period``). With a period the law and its gain
        are designed for (h, w̄) (:func:`stt_sym.synthesis.law_design.design_law`) and the sampled-data
        certificate is attached; without, the paper's law with the task's κ (continuous time).
    w_max : float, optional
        Disturbance bound of the design (default: ``spec.disturbance.bound``).
    fit : bool
        When the period does not certify, let the planner lengthen the transitions Δ (slower
        bends, smaller max|ċ|) and keep the first plan that certifies; ``notes`` says what it did.
    u_max : float, optional
        Input box |u_i| ≤ u_max (default: the law options' ``u_max``). With a period, only laws whose
        certified peak |u_i| fits the box are admissible (:func:`design_law`), and the
        minimum-effort tube's speed is chosen from the box's budget (:func:`_speed_budget`).

    wide : bool
        With a period, a disturbance and ``tube.width = "auto"``, also try the wide variable width
        of the minimum-effort tube (:func:`_wide_design`); False keeps the width w/2 (the variable
        width only where w/2 leaves no room).

    Raises
    ------
    PlanError
        With a finite u_max: when no controller can hold a tube against the disturbance
        (u_max·g_min ≤ w̄ + drift bound), or when no design fits the box (the line gives the
        smallest certified peak |u| found).
    """
    task = as_task(spec, system)
    planning = plan if isinstance(plan, PlanOptions) else None
    plan = None if planning is not None else plan
    if plan is not None and tube is not None:  # a given plan, restated on the tube options given
        plan = dataclasses.replace(plan, spec=spec_with(plan.spec, tube=tube))
    stated = spec_with(task.spec, plan=planning, tube=tube, law=law)
    if stated is not task.spec:
        task = dataclasses.replace(task, spec=stated)
    spec, system = task.spec, task.system
    # The options of every stage, read once: the law's here, the plan's and the tube's of the spec
    # a design is made on (a given plan's tube keeps the tube options its spec states).
    c, asked_tube = LawOptions.of(spec), TubeOptions.of(spec)
    if task.robot is not None:  # a robot: its output's loop, told the loop's disturbance bound
        if task.stated_spec.target_heading is not None:
            raise PlanError(
                "target.heading: the look-ahead law leaves the heading free, and no certificate bounds "
                "it at t_c; expected no target.heading"
            )
        w_max = None if w_max is None else float(w_max) * task.robot.w_gain
    period = period if period is not None else c.period
    u_max = float(c.u_max if u_max is None else check_u_max(u_max))
    if period is None:
        shape = "paper" if c.law in ("auto", "paper") else c.law
        given = plan is not None
        plan = plan or plan_for_kind(task, kind, rule=rule, options=PlanOptions.of(spec))
        tube = build_tube(plan, kind, mode=mode, options=TubeOptions.of(plan.spec) if given else asked_tube)
        cert = _certificate(tube, system) if check else None
        ctrl = STTController(tube, kappa=c.kappa, e_max=c.e_max, law=shape)
        return Synthesis(spec, plan, tube, ctrl, cert, system, notes=_kind_note(asked_tube, kind, plan, tube))
    check_period(period, "period", t_end=spec.t_end)
    w = spec.disturbance.bound if w_max is None else w_max
    asked, plan0 = kind or asked_tube.kind, plan
    # The minimum-effort tube's width "auto" is constant for a sampled-data design (and, under a
    # disturbance, the wide variable width when its law is weaker: _wide_design).
    auto_width = asked_tube.width == "auto"
    plan, tube, design, width_note = _sampled_tube(spec, asked_tube, plan, kind, mode, rule, system)
    notes = [*_kind_note(asked_tube, kind, plan, tube), *width_note]
    po = PlanOptions.of(design)  # the options of the spec the design is made on (its width resolved)
    kind = tube.kind  # "auto" resolved once: every variant below is of this kind
    if math.isfinite(u_max):
        _hold_condition(tube, system, w, u_max)
    law, scert = design_law(tube, system, period, w, c.law, c.kappa, u_max=u_max)
    if not scert.certified and math.isfinite(u_max) and scert.status != "refused":
        found = _fit_input_box(
            design, po, TubeOptions.of(design), c, plan, tube, kind, mode, rule, system, period, w, u_max
        )
        if found is not None:
            plan, tube, law, scert, note = found
            notes.append(note)
    if not scert.certified and fit and scert.status != "refused" and tube.kind != "optimal":
        # (The minimum-effort tube does not follow the plan's transitions: Δ shapes only its
        # fallback routes, and its speed is set by tube.max_speed, which the box fitting lowers.)
        found = _lengthen_transitions(
            design, po, c, plan, tube, scert, kind, mode, rule, system, period, w, u_max
        )
        if found is not None:
            plan, tube, law, scert, note = found
            notes.append(note)
    if not scert.certified and asked == "auto" and kind != "optimal" and plan0 is None:
        # tube.kind auto: the tube that has a design. The detour tube's held loop is not certified
        # at this period (or in this box); the minimum-effort tube, which keeps its own speed, may be.
        try:
            alt = synthesize(
                task,
                kind="optimal",
                mode=mode,
                rule=rule,
                check=check,
                system=system,
                period=period,
                w_max=w,
                fit=fit,
                u_max=u_max,
                wide=wide,
            )
        except PlanError as exc:
            alt = None
            notes.append(f"tube.kind auto: the minimum-effort tube was tried too: {exc}")
        if alt is not None and alt.sampled is not None and alt.sampled.certified:
            note = (
                f"tube.kind auto: the {tube.label} tube's held loop is not certified at h = {period:g} s "
                f"({scert.reason}); took the minimum-effort tube"
            )
            return dataclasses.replace(alt, notes=(*notes, *alt.notes, note))
    if math.isfinite(u_max) and not scert.certified and "u_needed" in scert.extras:
        raise InputBoxError(
            f"controller.u_max={u_max:g}: no certified design of the {tube.label} tube at h = {period:g} s, "
            f"w̄ = {w:g} fits the input box; the smallest certified peak |u| found is "
            f"{scert.extras['u_needed']:.3g}"
            + ("" if tube.kind == "optimal" else "; the minimum-effort tube (--tube optimal) slows to fit")
        )
    widened = None
    if auto_width and wide:
        widened = _wide_design(
            design, po, c, plan, tube, law, scert, kind, mode, rule, system, period, w, u_max
        )
    if widened is not None:
        plan, tube, law, scert, note = widened
        notes.append(note)
    cert = _certificate(tube, system) if check else None
    ctrl = STTController(
        tube, kappa=law.kappa, e_max=c.e_max, law=law.shape, period=period, interior=law.interior
    )
    return Synthesis(spec, plan, tube, ctrl, cert, system, scert, tuple(notes))


def _sampled_tube(spec: Spec, asked: TubeOptions, plan: Plan | None, kind, mode, rule, system):
    """The tube a sampled-data design starts from: (plan, tube, the spec it is designed on, notes).

    ``tube.width = "auto"`` (of the tube options ``asked``) is the constant width w/2 there
    (:meth:`Spec.for_sampled_design`). Where that width leaves the minimum-effort tube no room
    (obstacles closer together than w, a crowd of moving disks), the design is made on the
    variable width, which narrows to pass, and says so; the held-loop certificate covers either
    width. Any other failure is raised as it is.
    """
    auto_width = asked.width == "auto"
    constant = spec.for_sampled_design()
    width = TubeOptions.of(constant).width
    given = TubeOptions.of(plan.spec) if plan is not None else None
    if given is not None and given.width != width:
        given = TubeOptions.of(plan.spec.for_sampled_design())
    plan = plan or plan_for_kind(constant, kind, rule=rule, system=system)
    options = given if given is not None else TubeOptions.of(constant)
    try:
        tube = build_tube(plan, kind, mode=mode, options=options)
        return tube.plan, tube, constant, ()  # the tube's plan states the options it was built with
    except PlanError:
        if not auto_width or resolve_kind(plan, kind, options) != "optimal":
            raise
    variable = spec.with_options(width="variable")
    tube = build_tube(plan, kind, mode=mode, options=dataclasses.replace(options, width="variable"))
    plan = tube.plan
    note = (
        "tube.width auto: the constant width w/2 leaves the minimum-effort tube no room; "
        "designed on the variable width"
    )
    return plan, tube, variable, (note,)


#: The wide variable width a sampled design under a disturbance also tries for the minimum-effort
#: tube with ``tube.width = "auto"`` (docs/design.md §8): half-widths up to WIDE_FACTOR · w/2
#: where the space allows, at the largest width reward (the centre's effort may double).
WIDE_FACTOR = 6.0
WIDE_REWARD = 1.0


def mean_interior_gain(tube: Tube, law) -> float:
    """The law's small-signal gain at the tube's centre (:meth:`Law.interior_gain`), averaged over
    the kinematics windows and dimensions: the part of a slow zero-mean push the law cancels."""
    kin = kinematics(tube)
    return float(np.mean(law.interior_gain(0.5 * (kin.r_min + kin.r_max))))


def _wide_design(
    spec, po: PlanOptions, c: LawOptions, plan, tube0, law0, cert0, kind, mode, rule, system, period, w, u_max
):
    """A wide variable-width minimum-effort tube, when it certifies (inside the box) with a law of
    smaller mean interior gain than the constant-width design's: (plan, tube, law, certificate,
    note), else None.

    Only for ``tube.width = "auto"`` (the caller's test) with a disturbance bound w̄ > 0: a wider
    tube lets more of a zero-mean push pass, but only a weaker law lets it (a dead-beat law on a
    wide tube cancels as much). In the dimensions the model's gain bounds depend on (a robot's
    heading, under the identity input map) the width stays w/2, so the coupling is what the
    constant tube has.
    """
    if tube0.kind != "optimal" or not w > 0:
        return None
    args = _gain_arguments(tube0, system)
    half = 0.5 * np.asarray(spec.width, dtype=float)
    caps = tuple(float(half[j]) if j in args else math.inf for j in range(spec.n))
    opts = {"width": "variable", "max_width_factor": WIDE_FACTOR, "width_reward": WIDE_REWARD}
    if args:
        old = po.max_half_width
        if old:
            caps = tuple(min(a, b) for a, b in zip(caps, np.broadcast_to(np.asarray(old, float), (spec.n,))))
        opts["max_half_width"] = caps
    try:
        wide_spec = spec.with_options(**opts)
        p = plan_for_kind(wide_spec, kind, rule=rule, system=system)
        tube = build_tube(p, kind, mode=mode)
    except (PlanError, SpecError):
        return None
    # Under "auto" only the soft law is tried there: the other shapes are designed near their
    # dead-beat gain, about 1/h inside the tube whatever its width, so they never come out weaker.
    shape = "soft" if c.law == "auto" else c.law
    law, scert = design_law(tube, system, period, w, shape, c.kappa, u_max=u_max)
    if not scert.certified:
        return None
    before = mean_interior_gain(tube0, law0) if cert0.certified else math.inf
    after = mean_interior_gain(tube, law)
    if not after < before:
        return None
    note = (
        f"took the wide variable-width tube (up to {WIDE_FACTOR:g}× w/2 where the space allows): its "
        f"certified law's mean interior gain is {after:.3g} against {before:.3g} on the constant width"
    )
    return p, tube, law, scert, note


def _kind_note(asked: TubeOptions, kind: str | None, plan: Plan, tube: Tube) -> tuple[str, ...]:
    """What ``tube.kind = "auto"`` (of the tube options ``asked``) chose, when it is not the smooth tube."""
    if (kind or asked.kind) != "auto" or tube.kind == "smooth":
        return ()
    why = f" ({plan.why})" if plan.why else ""
    return (f"tube.kind auto: no detour clears every obstacle{why}; took the minimum-effort tube",)


def _certificate(tube, system: ControlAffineSystem):
    """The tube's certificate. A tube certified while it was synthesised (kind "optimal", on the
    model of its plan) carries it; on any other model it is certified again."""
    own = getattr(tube, "certificate", None)
    return own if own is not None and tube.plan.system == system else certify(tube, system=system)


def _box_bounds(tube: Tube, system: ControlAffineSystem, *, centre: bool = False):
    """The model's stated bounds over the box the tube visits, per tick window of the kinematics
    grid (``centre``: over the centre's path only); None when the model states none."""
    kin = kinematics(tube)
    r = 0.0 if centre else kin.r_max
    return system.model_bounds(kin.c_min - r, kin.c_max + r)


def _hold_condition(tube: Tube, system: ControlAffineSystem, w: float, u_max: float) -> None:
    """Refuse when the box cannot hold the state even on the tube's centre line: u_max·g_ii,min ≤
    w̄ + F̄_i there (the worst disturbance then pushes x_i outward faster than any admissible u_i
    can push back, whatever the tube's width)."""
    mb = _box_bounds(tube, system, centre=True)
    if mb is None or mb.u_of_v is not None:  # through ĝ⁻¹ the box bounds u, not v: no quick test
        return
    spare = u_max * mb.g_diag_lo - (w + mb.drift)  # (W, n)
    k, i = np.unravel_index(int(np.argmin(spare)), spare.shape)
    if spare[k, i] <= 0:
        raise InputBoxError(
            f"controller.u_max={u_max:g}: u_max·g_min = {u_max * mb.g_diag_lo[k, i]:.3g} ≤ w̄ + drift bound "
            f"= {w + mb.drift[k, i]:.3g} in x{i + 1}: no controller holds any tube against the "
            "worst disturbance"
        )


def _gain_arguments(tube: Tube, system: ControlAffineSystem) -> list[int]:
    """Dimensions j on which the model's stated input-gain bounds of *other* dimensions depend
    (a robot's heading): narrowing the tube in j tightens g_ii and the coupling |g_ij| elsewhere."""
    kin = kinematics(tube)
    lo, hi = (kin.c_min - kin.r_max).min(axis=0), (kin.c_max + kin.r_max).max(axis=0)
    base = system.model_bounds(lo[None], hi[None])
    if base is None:
        return []
    out = []
    for j in range(tube.n):
        lo_j, hi_j = lo.copy(), hi.copy()
        lo_j[j] = hi_j[j] = 0.5 * (lo[j] + hi[j])
        mb = system.model_bounds(lo_j[None], hi_j[None])
        others = np.arange(tube.n) != j
        if np.any(mb.g_diag_lo[0, others] > base.g_diag_lo[0, others] * (1 + 1e-9)) or np.any(
            mb.g_off[0, others] < base.g_off[0, others] * (1 - 1e-9)
        ):
            out.append(j)
    return out


def _speed_budget(tube: Tube, system: ControlAffineSystem, w: float, u_max: float) -> float:
    """What the box leaves for the tube's own motion: min u_max·g_ii,min - w̄ - F̄_i - coupling.

    The feedforward laws apply ċ_i plus feedback that must dominate w̄, the drift and the
    coupling; the part of the box the worst case does not need is the most the tube may move at."""
    mb = _box_bounds(tube, system)
    if mb is None:
        return u_max
    if mb.u_of_v is not None:  # |u| ≤ u_of_v |v|: the law's output v may use u_max / (row sum)
        u_max = u_max / float(mb.u_of_v.sum(axis=-1).max())
    spare = u_max * mb.g_diag_lo - u_max * mb.g_off.sum(axis=2) - w - mb.drift
    return float(spare.min())


#: Caps of the tube's half-width in the gain's argument dimensions, as fractions of the task's
#: half-width, and fractions of the box's speed budget for the minimum-effort tube's max|ċ_i|.
WIDTH_FRACTIONS = (1.0, 0.5, 0.25, 0.12)
SPEED_FRACTIONS = (None, 0.8, 0.5, 0.3)


def _fit_input_box(
    spec,
    po: PlanOptions,
    to: TubeOptions,
    c: LawOptions,
    plan,
    tube0,
    kind,
    mode,
    rule,
    system,
    period,
    w,
    u_max,
):
    """A tube whose certified law fits the input box: narrower in the dimensions the input gain
    depends on (less coupling, a larger g_min), and for the minimum-effort tube slower (more of the
    box left to the feedback). Variants are tried from the least change on; None: none fits.
    ``spec`` is the spec the design is made on, ``po`` and ``to`` its plan and tube options,
    ``c`` the law options.
    """
    args = _gain_arguments(tube0, system)
    half = 0.5 * np.asarray(spec.width, dtype=float)
    speeds = SPEED_FRACTIONS if tube0.kind == "optimal" else (None,)
    need = required_speed(plan) if tube0.kind == "optimal" else 0.0
    for fw in WIDTH_FRACTIONS if args else (1.0,):
        caps = tuple(float(half[j] * fw) if j in args else math.inf for j in range(spec.n))
        for fs in speeds:
            if fw == 1.0 and fs is None:
                continue  # the task's own tube: already tried
            opts = {"max_half_width": caps} if fw < 1.0 else {}
            budget = None
            if fs is not None:
                budget = _speed_budget(tube0, system, w, u_max)
                v = min(fs * budget, to.max_speed)
                if v <= need * 1.05:
                    continue
                opts["max_speed"] = v
            try:
                p = plan_for_kind(spec.with_options(**opts), kind, rule=rule, system=system)
                tube = build_tube(p, kind, mode=mode)
            except PlanError:
                continue
            law, scert = design_law(tube, system, period, w, c.law, c.kappa, u_max=u_max)
            if scert.certified:
                what = []
                if fw < 1.0:
                    dims = ", ".join(f"x{j + 1}" for j in args)
                    what.append(
                        f"narrowed the tube to {fw:g}× the task's half-width in {dims} (the gain's arguments)"
                    )
                if fs is not None:
                    what.append(
                        f"limited its speed to max|ċ_i| ≤ {opts['max_speed']:.3g} ({fs:g} of the budget)"
                    )
                return (
                    p,
                    tube,
                    law,
                    scert,
                    " and ".join(what) + f" so that the certified law fits |u_i| ≤ {u_max:g}",
                )
    return None


def _lengthen_transitions(
    spec,
    po: PlanOptions,
    c: LawOptions,
    plan,
    tube0,
    cert0,
    kind,
    mode,
    rule,
    system,
    period,
    w,
    u_max=math.inf,
):
    """The first longer Δ whose plan's tube certifies at the period (None: none does).

    The search stops as soon as a longer Δ leaves the failure where it was (same dimension,
    condition and time): a longer Δ moves and slows every transition, so a failure it does not
    move is not caused by one (e.g. a held step that overshoots where the tube is narrow).
    """
    if not plan.detours:
        return None
    tried = {plan.delta}
    where = cert0.extras.get("where")
    for f in DELTA_FACTORS:
        delta = po.delta * f
        try:
            longer = plan_for(spec.with_options(delta=delta), rule=rule, system=system)
        except (PlanError, SpecError):  # no plan, or a Δ too long for this task's t_c
            continue
        if longer.delta in tried:  # the planner fell back to a Δ already tried
            continue
        tried.add(longer.delta)
        try:  # a longer Δ may leave a moving obstacle that no hold clears: no tube of this kind
            tube = build_tube(longer, kind, mode=mode)
        except PlanError:
            continue
        law, scert = design_law(tube, system, period, w, c.law, c.kappa, u_max=u_max)
        if scert.certified:
            before = float(kinematics(tube0).cdot.max())
            after = float(kinematics(tube).cdot.max())
            note = (
                f"lengthened the transitions Δ from {plan.delta:g} s to {longer.delta:g} s "
                f"(max tube speed {before:.3g} → {after:.3g}) so that h = {period:g} s certifies"
            )
            return longer, tube, law, scert, note
        at = scert.extras.get("where")
        if at is not None and at == where:
            return None
        where = at
    return None
