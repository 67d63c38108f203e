"""Tube variants behind one interface (:class:`Tube`).

The detour tubes follow from an avoidance plan directly (:func:`detour_tube`); the minimum-effort
tube's centre is a solved program (:class:`OptimalTube`), searched and certified above this layer
(:func:`stt_sym.synthesis.routes.build_tube` is the factory for every kind).
"""

from __future__ import annotations

from stt_sym.errors import SpecError
from stt_sym.plan.detours import Plan
from stt_sym.task.options import TubeOptions
from stt_sym.tubes.base import Tube, TubeSamples
from stt_sym.tubes.circumvent import CircumventTube
from stt_sym.tubes.closed_form import ClosedFormTube
from stt_sym.tubes.optimal import CentreSpline, OptimalTube
from stt_sym.tubes.smooth import SmoothTube

__all__ = [
    "CentreSpline",
    "CircumventTube",
    "ClosedFormTube",
    "OptimalTube",
    "SmoothTube",
    "Tube",
    "TubeSamples",
    "detour_tube",
]

DETOUR_KINDS = ("smooth", "closed-form", "circumvent")


def detour_tube(
    plan: Plan, kind: str, *, mode: str | None = None, options: TubeOptions | None = None
) -> Tube:
    """The detour tube of ``kind`` (smooth, closed-form or circumvent) on an avoidance plan; the
    smooth tube's ``mode`` defaults to that of the tube ``options`` (default: the plan's spec's)."""
    if kind == "smooth":
        return SmoothTube(plan, mode or (options if options is not None else TubeOptions.of(plan.spec)).mode)
    if kind == "closed-form":
        return ClosedFormTube(plan)
    if kind == "circumvent":
        return CircumventTube(plan)
    raise SpecError(f"tube.kind={kind!r}: expected one of {', '.join(map(repr, DETOUR_KINDS))}")
