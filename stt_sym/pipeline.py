"""The whole data flow in one call: spec → plan → tube → certificate → controller.

Spec ──plan_for──▶ Plan ──build_tube──▶ Tube ──certify──▶ Certificate
                                          └──STTController──▶ u(t, x, z) ──▶ simulate / C code
"""

from __future__ import annotations

from dataclasses import dataclass

from stt_sym.certify import Certificate, certify
from stt_sym.control import STTController
from stt_sym.plan import Plan, plan_for
from stt_sym.spec import Spec
from stt_sym.tubes import Tube, build_tube

__all__ = ["Synthesis", "synthesize"]


@dataclass
class Synthesis:
    spec: Spec
    plan: Plan
    tube: Tube
    controller: STTController
    certificate: Certificate | None

    @property
    def label(self) -> str:
        return self.tube.label


def synthesize(
    spec: Spec,
    *,
    kind: str | None = None,
    mode: str | None = None,
    rule: str | None = None,
    plan: Plan | None = None,
    check: bool = True,
) -> Synthesis:
    """Plan, build, (optionally) certify a tube and wrap it in the STT controller."""
    plan = plan or plan_for(spec, rule=rule)
    tube = build_tube(plan, kind, mode=mode)
    # A tube that was certified while it was synthesised (kind="optimal") carries its certificate.
    cert = (getattr(tube, "certificate", None) or certify(tube)) if check else None
    ctrl = STTController(tube, kappa=spec.controller.kappa, e_max=spec.controller.e_max)
    return Synthesis(spec, plan, tube, ctrl, cert)
