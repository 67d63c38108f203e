"""Circumvent-function tube: the step-like baseline the paper improves on (docs/design.md §2.9).

The paper gives no formula for the earlier method, so this is a reconstruction:
γ_L,k = ρ_k + c(t) (ψ - ρ_k) with c(t) = s(t - t_on + τ) - s(t - t_off - τ) and
s(t) = 0.5 tanh(t / v), v small. It switches the tube onto the hold level within a few v, which is
what makes the control effort large. The lead τ = max(δt, min(20 v, Δ/2)) makes c = 1 on the whole
hold (tanh(20) is 1 in double precision), so the tube keeps the full clearance d_U there; with the
lead δt alone c stays 1 - tanh-tail below 1 and the clearance falls short of d_U
(paper/NOTES.md).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from stt_sym.task import geometry as geo
from stt_sym.tubes.base import Tube


class CircumventTube(Tube):
    kind = "circumvent"

    def _lower(self, t, z):
        p, opts = self.plan, self.plan.options
        lower = p.rho(t, geo.CASADI)
        lead = max(opts.delta_t, min(20 * opts.v, 0.5 * p.delta))
        for d in p.detours:
            r = lower[d.dim]
            c = geo.tanh_step(t - d.t_on + lead, opts.v, geo.CASADI) - geo.tanh_step(
                t - d.t_off - lead, opts.v, geo.CASADI
            )
            lower[d.dim] = r + c * (d.psi - r)
        return ca.vertcat(*lower)

    def feature_times(self):
        opts = self.plan.options
        lead = max(opts.delta_t, min(20 * opts.v, 0.5 * self.plan.delta))
        extra = [x for d in self.plan.detours for x in (d.t_on - lead, d.t_off + lead)]
        return np.unique(np.clip(np.concatenate([super().feature_times(), extra]), 0.0, self.t_c))
