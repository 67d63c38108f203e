"""The whole data flow in one call: spec → plan → tube → certificate → controller.

Spec ──plan_for──▶ Plan ──build_tube──▶ Tube ──certify──▶ Certificate
                                          ├──certify_sampled──▶ SampledCertificate (a period h)
                                          └──STTController──▶ u(t, x, z) ──▶ simulate / C code

The plant is one :class:`~stt_sym.task.systems.ControlAffineSystem` object that flows through every
stage (planning checks its region, certification its region and stated bounds, simulation and
the C export its dynamics); by default the task's built-in model, or a user's own.
"""

from __future__ import annotations

from dataclasses import dataclass

from stt_sym.control.law import STTController
from stt_sym.errors import PlanError
from stt_sym.plan.detours import Plan
from stt_sym.synthesis.law_design import design_law
from stt_sym.synthesis.routes import build_tube, plan_for, plan_for_kind
from stt_sym.task.spec import Spec
from stt_sym.task.systems import ControlAffineSystem, system_for
from stt_sym.tubes import Tube
from stt_sym.verify.certify import Certificate, certify
from stt_sym.verify.kinematics import kinematics
from stt_sym.verify.sampled import SampledCertificate

__all__ = ["Synthesis", "synthesize"]

#: Transition lengths tried, as multiples of the task's Δ, when a period does not certify.
DELTA_FACTORS = (1.25, 1.5, 1.75, 2.0, 2.5, 3.0)


@dataclass
class Synthesis:
    spec: Spec
    plan: Plan
    tube: Tube
    controller: STTController
    certificate: Certificate | None
    system: ControlAffineSystem | None = None
    sampled: SampledCertificate | None = None
    notes: tuple[str, ...] = ()

    @property
    def label(self) -> str:
        return self.tube.label

    @property
    def period(self) -> float | None:
        return self.controller.period


def synthesize(
    spec: Spec,
    *,
    kind: str | None = None,
    mode: str | None = None,
    rule: str | None = None,
    plan: Plan | None = None,
    check: bool = True,
    system: ControlAffineSystem | None = None,
    period: float | None = None,
    w_max: float | None = None,
    fit: bool = True,
) -> Synthesis:
    """Plan, build, (optionally) certify a tube and wrap it in the STT controller.

    Parameters
    ----------
    system : ControlAffineSystem, optional
        The plant (default: the task's built-in model with its ``[system]`` declarations).
    period : float, optional
        Control period h (default: ``spec.controller.period``). With a period the law and its gain
        are designed for (h, w̄) (:func:`stt_sym.synthesis.law_design.design_law`) and the sampled-data
        certificate is attached; without, the paper's law with the task's κ (continuous time).
    w_max : float, optional
        Disturbance bound of the design (default: ``spec.disturbance.bound``).
    fit : bool
        When the period does not certify, let the planner lengthen the transitions Δ (slower
        bends, smaller max|ċ|) and keep the first plan that certifies; ``notes`` says what it did.
    """
    own_model = system is None
    system = system or system_for(spec)
    period = period if period is not None else spec.controller.period
    c = spec.controller
    if period is None:
        shape = "paper" if c.law in ("auto", "paper") else c.law
        plan = plan or plan_for_kind(spec, kind, rule=rule, system=system)
        tube = build_tube(plan, kind, mode=mode)
        cert = _certificate(tube, system, own_model) if check else None
        ctrl = STTController(tube, kappa=c.kappa, e_max=c.e_max, law=shape)
        return Synthesis(spec, plan, tube, ctrl, cert, system)
    w = spec.disturbance.bound if w_max is None else w_max
    plan = plan or plan_for_kind(spec, kind, rule=rule, system=system)
    tube = build_tube(plan, kind, mode=mode)
    law, scert = design_law(tube, system, period, w, c.law, c.kappa)
    notes: list[str] = []
    if not scert.certified and fit and scert.status != "refused":
        found = _lengthen_transitions(spec, plan, tube, scert, kind, mode, rule, system, period, w)
        if found is not None:
            plan, tube, law, scert, note = found
            notes.append(note)
    cert = _certificate(tube, system, own_model) if check else None
    ctrl = STTController(tube, kappa=law.kappa, e_max=c.e_max, law=law.shape, period=period)
    return Synthesis(spec, plan, tube, ctrl, cert, system, scert, tuple(notes))


def _certificate(tube, system: ControlAffineSystem, own_model: bool):
    """The tube's certificate. A tube certified while it was synthesised (kind "optimal", on the
    task's own model) carries it; on any other model it is certified again."""
    own = getattr(tube, "certificate", None)
    return own if own is not None and own_model else certify(tube, system=system)


def _lengthen_transitions(spec, plan, tube0, cert0, kind, mode, rule, system, period, w):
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
        delta = spec.tube.delta * f
        try:
            longer = plan_for(spec.with_options(delta=delta), rule=rule, system=system)
        except PlanError:
            continue
        if longer.delta in tried:  # the planner fell back to a Δ already tried
            continue
        tried.add(longer.delta)
        tube = build_tube(longer, kind, mode=mode)
        law, scert = design_law(tube, system, period, w, spec.controller.law, spec.controller.kappa)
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
