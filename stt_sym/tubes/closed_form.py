"""Closed-form smooth tube (ours, docs/design.md §2.8): no ODE, no drift, a static controller u(t, x).

γ_L,k(t) = ρ_k(t) + b(t) (ψ - ρ_k(t)), with b a C^∞ bump (0 before t1, 1 on the hold, 0 after t2)
whose transitions use the symmetric tanh warp of :func:`stt_sym.task.geometry.smooth_step`. Theorem 1
(i), (ii), (iv) hold by construction; (iii) whenever the plan is sound, which the plan search and
:func:`stt_sym.verify.certify.certify` check.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from stt_sym.task import geometry as geo
from stt_sym.tubes.base import Pieces, Tube


class ClosedFormTube(Tube):
    kind = "closed-form"

    def _lower(self, t, z, ops=geo.CASADI, features=None):
        return ca.vertcat(*self.plan.closed_form_lower(t, ops, features))

    def pieces(self) -> Pieces:
        """Pieces between the times at which a warp starts or stops being constant in double.

        Those are the ends of every transition's tanh ramp (:func:`stt_sym.task.geometry.smooth_step_breaks`)
        and the time from which ρ is constant (:func:`stt_sym.task.geometry.progress_saturation_time`);
        on each piece γ_L is built with :func:`stt_sym.task.geometry.casadi_on`, so a bump that is 0
        there costs nothing, and one that is 1 costs a product with the piece's parameter 1.0 (a
        constant 1 would be simplified away, see there). Pieces with the same expression share a form.
        """
        breaks = [geo.progress_saturation_time(self.t_c)]
        for d in self.plan.detours:
            breaks.extend((*geo.smooth_step_breaks(d.t1, d.t_on), *geo.smooth_step_breaks(d.t_off, d.t2)))
        breaks = np.unique(breaks)
        spans = zip([-np.inf, *breaks], [*breaks, np.inf])
        width = ca.DM(self.width)
        one = ca.SX.sym("one")
        exprs, forms, form_of = [], [], []
        for a, b in spans:
            lower = self._lower(self._t, None, geo.casadi_on(a, b, one))
            same = [k for k, e in enumerate(exprs) if ca.is_equal(e, lower, 64)]
            if same:
                form_of.append(same[0])
                continue
            form_of.append(len(exprs))
            exprs.append(lower)

            def form(t, p, a=a, b=b):
                # Two graphs, as lower_expr and upper_expr are: γ_U - γ_L in the law is then
                # evaluated as the tube's own expression evaluates it, not simplified to w.
                # ... on one set of the time features (r(t), the bumps): their tanh once.
                ops = geo.casadi_on(a, b, p[0])
                feats = self.plan.time_features(t, ops)
                return self._lower(t, None, ops, feats), self._lower(t, None, ops, feats) + width

            forms.append(form)
        n = len(form_of)
        return Pieces(breaks, tuple(forms), np.array(form_of), np.ones((n, 1)), np.full(n, np.nan))
