"""The paper's smooth adaptive tube (Section 3.3, eq. (gamma_U)): γ_L,k driven by an ODE.

For a bent dimension k with detours j (paper notation),

    γ̇_L,k = Π_j α1^(j) ρ̇_k + Σ_j (α2^(j) φ1^(j) + α3^(j) φ2^(j)),

with the α weights built from s(t) = 0.5 tanh(t/v) and the adaptive terms φ1, φ2 pulling γ_L,k
towards the references h1 (onto the hold level ψ by t_on) and h2 (back to ρ_k by t2). Other
dimensions follow ρ_i in closed form. Several detours in one dimension are combined by the product
of their α1 weights (each is 1 away from its own detour), which the paper leaves open.

Two modes (docs/design.md §2.7, paper/NOTES.md):

``paper``
    The equations as printed. The singular denominators (t_on - t) and (t2 - t) are kept with
    their sign and floored at ε = 1e-6 t_c in magnitude, the only change, so the ODE stays finite.
    Measured defects: α1(0) = 0.5, repulsive φ after t_on and t2, and γ_L not returning to ρ.
``guarded``
    α1 = 1 - s(t - t1 + δt) + s(t - t2 - δt) (so α1(0) = 1); h1, h2 are C^∞ blends between ρ_k
    and ψ (so ḣ is continuous); φ = ḣ + 2 (h - γ) / (t_end - t) before t_end and φ = ḣ after (no
    repulsion, and the error decays like (t_end - t)², so γ̇ stays continuous at t_end).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from stt_sym.errors import SpecError
from stt_sym.task import geometry as geo
from stt_sym.task.spec import SMOOTH_MODES
from stt_sym.tubes.base import Tube

_G = geo.CASADI
#: Gain c > 1 of the guarded prescribed-time terms: the error decays like (t_end - t)^c.
_GAIN = 2.0


def _floor_signed(d, eps):
    """d with its magnitude floored at eps, keeping its sign (d = 0 counts as positive)."""
    return ca.if_else(d >= 0, ca.fmax(d, eps), ca.fmin(d, -eps))


class SmoothTube(Tube):
    kind = "smooth"

    def __init__(self, plan, mode: str = "guarded"):
        if mode not in SMOOTH_MODES:
            raise SpecError(f"tube.mode={mode!r}: expected one of {', '.join(SMOOTH_MODES)}")
        self.mode = mode
        self._dims = plan.bent_dims()
        super().__init__(plan)

    def _key_parts(self) -> tuple:
        return (self.mode,)

    @property
    def label(self) -> str:
        return f"smooth ({self.mode})"

    @property
    def nz(self) -> int:
        return len(self._dims)

    @property
    def z0(self) -> np.ndarray:
        return np.array([self.plan.s_lo[k] for k in self._dims], dtype=float)

    def _lower(self, t, z):
        lower = self.plan.rho(t, _G)
        for m, k in enumerate(self._dims):
            lower[k] = z[m]
        return ca.vertcat(*lower)

    def _rhs(self, t, z):
        p, o = self.plan, self.plan.options
        eps = 1e-6 * p.spec.t_c
        s = lambda x: geo.tanh_step(x, o.v, _G)  # noqa: E731
        dt = o.delta_t
        out = []
        for m, k in enumerate(self._dims):
            gam = z[m]
            rho_k = geo.rho(t, p.s_lo[k], p.t_lo[k], p.spec.t_c, _G)
            rho_dot = ca.jacobian(rho_k, t)
            alpha1_prod, adaptive = 1.0, 0.0
            for d in (d for d in p.detours if d.dim == k):
                a2 = s(t - d.t1 + dt) - s(t - d.t_on - dt)
                a3 = s(t - d.t_off + dt) - s(t - d.t2 - dt)
                if self.mode == "paper":
                    a1 = s(t) - s(t - d.t1 + dt) + s(t - d.t2 - dt) + 0.5
                    r1 = float(geo.rho(d.t1, p.s_lo[k], p.t_lo[k], p.spec.t_c))
                    r2 = float(geo.rho(d.t2, p.s_lo[k], p.t_lo[k], p.spec.t_c))
                    h1 = (d.psi - r1) * geo.progress(t - d.t1, d.t_on - d.t1, _G) + r1
                    h2 = (r2 - d.psi) * geo.progress(t - d.t_off, d.t2 - d.t_off, _G) + d.psi
                    phi1 = (h1 - gam) / _floor_signed(d.t_on - t, eps)
                    phi2 = (h2 - gam) / _floor_signed(d.t2 - t, eps)
                else:
                    a1 = 1.0 - s(t - d.t1 + dt) + s(t - d.t2 - dt)
                    h1 = rho_k + geo.smooth_step((t - d.t1) / (d.t_on - d.t1), _G) * (d.psi - rho_k)
                    h2 = d.psi + geo.smooth_step((t - d.t_off) / (d.t2 - d.t_off), _G) * (rho_k - d.psi)
                    phi1 = ca.jacobian(h1, t) + ca.if_else(
                        t < d.t_on, _GAIN * (h1 - gam) / ca.fmax(d.t_on - t, eps), 0.0
                    )
                    phi2 = ca.jacobian(h2, t) + ca.if_else(
                        t < d.t2, _GAIN * (h2 - gam) / ca.fmax(d.t2 - t, eps), 0.0
                    )
                alpha1_prod = alpha1_prod * a1
                adaptive = adaptive + a2 * phi1 + a3 * phi2
            out.append(alpha1_prod * rho_dot + adaptive)
        return ca.vertcat(*out) if out else ca.SX.zeros(0, 1)

    def feature_times(self) -> np.ndarray:
        """The base feature times plus geometric sequences approaching t_on and t2 from the left.

        The adaptive gains 2/(t_end - t) grow without bound towards t_end (floored at 1e-6 t_c); a
        cell there is enclosed only when it is shorter than about (t_end - t)/2, so the cells start
        geometric instead of being found by splitting round after round.
        """
        eps = 1e-6 * self.t_c
        extra = []
        for d in self.plan.detours:
            for end, span in ((d.t_on, d.t_on - d.t1), (d.t2, d.t2 - d.t_off)):
                k = np.arange(1, int(np.ceil(np.log2(max(span / eps, 2.0)))) + 1)
                extra.extend(end - span * 0.5**k)
        times = np.concatenate([super().feature_times(), np.asarray(extra, dtype=float)])
        return np.unique(np.clip(times, 0.0, self.t_c))
