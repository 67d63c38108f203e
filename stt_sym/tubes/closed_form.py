"""Closed-form smooth tube (ours, docs/design.md §2.8): no ODE, no drift, a static controller u(t, x).

γ_L,k(t) = ρ_k(t) + b(t) (ψ - ρ_k(t)), with b a C^∞ bump (0 before t1, 1 on the hold, 0 after t2)
whose transitions use the symmetric tanh warp of :func:`stt_sym.task.geometry.smooth_step`. Theorem 1
(i), (ii), (iv) hold by construction; (iii) whenever the plan is sound, which the plan search and
:func:`stt_sym.verify.certify.certify` check.
"""

from __future__ import annotations

import casadi as ca

from stt_sym.task import geometry as geo
from stt_sym.tubes.base import Tube


class ClosedFormTube(Tube):
    kind = "closed-form"

    def _lower(self, t, z):
        return ca.vertcat(*self.plan.closed_form_lower(t, geo.CASADI))
