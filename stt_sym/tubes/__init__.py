"""Tube variants behind one interface (:class:`Tube`) and the factory :func:`build_tube`."""

from __future__ import annotations

from stt_sym.errors import SpecError
from stt_sym.plan import Plan
from stt_sym.spec import TUBE_KINDS
from stt_sym.tubes.base import Tube, TubeSamples
from stt_sym.tubes.circumvent import CircumventTube
from stt_sym.tubes.closed_form import ClosedFormTube
from stt_sym.tubes.optimal import OptimalTube, optimal_tube
from stt_sym.tubes.smooth import SmoothTube

__all__ = [
    "CircumventTube",
    "ClosedFormTube",
    "OptimalTube",
    "SmoothTube",
    "Tube",
    "TubeSamples",
    "build_tube",
    "optimal_tube",
]


def build_tube(plan: Plan, kind: str | None = None, *, mode: str | None = None) -> Tube:
    """The tube of ``kind`` (default: the spec's) on an avoidance plan."""
    kind = kind or plan.spec.tube.kind
    if kind == "smooth":
        return SmoothTube(plan, mode or plan.spec.tube.mode)
    if kind == "closed-form":
        return ClosedFormTube(plan)
    if kind == "circumvent":
        return CircumventTube(plan)
    if kind == "optimal":
        return optimal_tube(plan)
    raise SpecError(f"tube.kind={kind!r}: expected one of {', '.join(map(repr, TUBE_KINDS))}")
