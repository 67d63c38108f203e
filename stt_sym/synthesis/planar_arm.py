"""The planar arm's model-free design (docs/design.md §13): :func:`design_arm` is the rate-loop
design of :mod:`stt_sym.synthesis.rate_loop` with the arm's model bounds
(:func:`stt_sym.task.planar_arm.arm_rate_model`) over the tube's joint box and the declared mass
range; the tube's speed and acceleration caps are fractions of v_max (and of v_max per second).
"""

from __future__ import annotations

import math

from stt_sym.synthesis.rate_loop import RateLoopDesign, design_rate_loop
from stt_sym.task.options import LawOptions
from stt_sym.task.planar_arm import arm_bounds, arm_rate_model, planar_arm_for
from stt_sym.task.spec import Spec

__all__ = ["ArmDesign", "design_arm"]

#: The arm's design is a rate-loop design.
ArmDesign = RateLoopDesign
#: Tube caps as fractions of v_max (speed) and of v_max per second (acceleration), tried in turn.
RUNGS = ((0.3, 0.3), (0.5, 0.5), (0.8, 1.0))


def design_arm(spec: Spec, *, rule: str | None = None, law: LawOptions | None = None) -> RateLoopDesign:
    """The arm's design and verdict (module docstring; :func:`design_rate_loop`)."""
    arm = planar_arm_for(spec)
    v_max = min(arm.v_max)

    def bounds(lo, hi):
        return arm_bounds(lo, hi, arm.lengths, arm.masses, arm.gravity, arm.mass_range)

    def head(lo, hi):
        b = bounds(lo, hi)
        return (
            f"planar arm over the tube's joint box [{lo[0]:.3f}, {hi[0]:.3f}] x [{lo[1]:.3f}, {hi[1]:.3f}] "
            f"rad, masses x[{arm.mass_range[0]:g}, {arm.mass_range[1]:g}]: eig M in [{b.lam_min:.4g}, "
            f"{b.lam_max:.4g}] kg m^2, |G| <= ({b.gravity[0]:.4g}, {b.gravity[1]:.4g}) N m, |C| <= "
            f"{math.sqrt(3) * b.coriolis:.4g} |q'|"
        )

    return design_rate_loop(
        spec,
        arm,
        lambda lo, hi: arm_rate_model(arm, (lo, hi)),
        tuple((fv * v_max, fa * v_max) for fv, fa in RUNGS),
        rule=rule,
        law=law,
        bounds_for_box=bounds,
        head_for_box=head,
    )
