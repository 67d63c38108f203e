"""The closed-form, approximation-free control law u = -κ ξ(x, t) ε(x, t) (paper eq. (control)).

    e_i = (2 x_i - (γ_U,i + γ_L,i)) / (γ_U,i - γ_L,i),   ε_i = ln((1 + e_i) / (1 - e_i)),
    ξ = 4 diag(1 / (γ_d,i (1 - e_i²))),   γ_d,i = γ_U,i - γ_L,i.

The law uses neither f nor g: only the tube and the measured state. Singular points (docs/design.md §2.10):
|e_i| ≥ 1 means the state has left the tube and the guarantee is already lost; the law then
saturates e at ±e_max (default 1 - 1e-9) so u stays finite, and raises the output ``violation``.
A non-finite input (NaN, ±inf) is mapped to the saturated value the same way and also flagged, and
γ_d is floored at 1e-12, so no NaN or inf can leave the Function for any input.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import casadi as ca
import numpy as np

from stt_sym.tubes.base import Tube

__all__ = ["STTController", "STTSettings", "control_law"]

_GAMMA_D_MIN = 1e-12


def control_law(x, gamma_l, gamma_u, kappa: float, e_max: float):
    """Symbolic u, e (unsaturated) and the violation flag for column expressions x, γ_L, γ_U."""
    gamma_d = ca.fmax(gamma_u - gamma_l, _GAMMA_D_MIN)
    e = (2 * x - (gamma_u + gamma_l)) / gamma_d
    # fmin/fmax return the non-NaN operand, so a NaN e saturates too (and is flagged below).
    e_sat = ca.fmin(ca.fmax(e, -e_max), e_max)
    eps = ca.log((1 + e_sat) / (1 - e_sat))
    xi = 4.0 / (gamma_d * (1 - e_sat**2))
    u = -kappa * xi * eps
    inside = ca.fabs(e) < 1  # false for NaN
    violation = 1 - ca.mmin(inside) if x.numel() else ca.DM(0)
    return u, e, violation


@dataclass(frozen=True)
class STTSettings:
    """What defines an STT controller: the tube variant and the gains of the law."""

    kind: str
    mode: str | None
    kappa: float
    e_max: float
    tube_step: float


@dataclass
class STTController:
    """STT controller on a tube: a CasADi ``Function`` u(t, x, z) plus a stateful (t, x) → u.

    ``function`` is the one expression that is simulated, differentiated and exported to C.
    Calling the object as ``controller(t, x)`` advances the tube state z to t (fixed steps of at
    most ``tube_step`` seconds with :attr:`Tube.stepper`, the scheme the generated C code uses;
    nothing to do for closed-form tubes) and returns u: the calling convention every method
    shares in :func:`stt_sym.simulate.simulate` (the method interface of :mod:`stt_sym.methods`:
    ``settings``, ``decisions`` — empty, a decision is one evaluation of the law and the simulator
    times those calls — and ``notes()``).
    """

    tube: Tube
    kappa: float = 1.0
    e_max: float = 1.0 - 1e-9
    tube_step: float = 0.01

    def __post_init__(self):
        self.name = f"STT {self.tube.label}"
        self.reset()

    @cached_property
    def symbols(self):
        n, nz = self.tube.n, self.tube.nz
        t, x, z = ca.SX.sym("t"), ca.SX.sym("x", n), ca.SX.sym("z", nz)
        lo = self.tube.lower_expr(t, z)
        up = self.tube.upper_expr(t, z)
        u, e, viol = control_law(x, lo, up, self.kappa, self.e_max)
        return t, x, z, u, e, viol, lo, up

    @cached_property
    def function(self) -> ca.Function:
        """``stt_controller(t, x, z) -> (u, e, violation)``."""
        t, x, z, u, e, viol, _, _ = self.symbols
        return ca.Function(
            "stt_controller", [t, x, z], [u, e, viol], ["t", "x", "z"], ["u", "e", "violation"]
        )

    @cached_property
    def _u_only(self) -> ca.Function:
        t, x, z, u, *_ = self.symbols
        return ca.Function("stt_u", [t, x, z], [u])

    @property
    def settings(self) -> STTSettings:
        return STTSettings(
            self.tube.kind, getattr(self.tube, "mode", None), self.kappa, self.e_max, self.tube_step
        )

    def notes(self) -> list[str]:
        return []

    def reset(self) -> None:
        self.decisions: list = []
        self._t = 0.0
        self._z = np.array(self.tube.z0, dtype=float)

    def advance(self, t: float) -> np.ndarray:
        """Advance the tube state from the last call's time to ``t`` (never backwards).

        A non-finite t leaves z as it is; beyond :attr:`Tube.t_rest` z is at rest, so the steps
        stop there (a call at t = 1e12 costs no more than one at t_rest).
        """
        if not np.isfinite(t):
            return self._z
        t = min(t, max(self._t, self.tube.t_rest))
        if self.tube.nz and t > self._t:
            steps = int(np.ceil((t - self._t) / self.tube_step - 1e-9))
            h = (t - self._t) / steps
            z = self._z
            for k in range(steps):
                z = self.tube.stepper(self._t + k * h, z, h).full().ravel()
            self._z, self._t = z, t
        return self._z

    def __call__(self, t: float, x) -> np.ndarray:
        z = self.advance(float(t))
        return self._u_only(t, np.asarray(x, dtype=float), z).full().ravel()
