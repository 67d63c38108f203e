"""Additive disturbances w(t) with a stated bound ‖w‖∞ ≤ bound, as CasADi expressions of t.

Each is smooth in t (so variable-step integrators see no jumps) and deterministic: the random
kind is a seeded random Fourier series normalised so that the bound holds exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from stt_sym.task.spec import DisturbanceSettings

__all__ = ["Disturbance", "disturbance_for"]


@dataclass(frozen=True)
class Disturbance:
    """w(t) = bound · Σ_k a_ik sin(ω_k t + φ_ik) / Σ_k |a_ik| per dimension i."""

    kind: str
    bound: float
    amplitudes: np.ndarray  # (n, K)
    omegas: np.ndarray  # (K,)
    phases: np.ndarray  # (n, K)

    @property
    def n(self) -> int:
        return self.amplitudes.shape[0]

    def expr(self, t):
        """w(t) as an (n, 1) CasADi expression."""
        if self.kind == "none":
            return ca.DM.zeros(self.n, 1)
        # One matrix expression (n, K): built in a few CasADi calls whatever n and K are.
        a = ca.DM(self.amplitudes)
        arg = ca.repmat(ca.DM(self.omegas).T, self.n, 1) * t + ca.DM(self.phases)
        scale = ca.DM(self.bound / np.abs(self.amplitudes).sum(axis=1))
        return scale * ca.sum2(a * ca.sin(arg))

    def __call__(self, t) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        if self.kind == "none":
            return np.zeros((*t.shape, self.n))
        s = np.sin(t[..., None, None] * self.omegas + self.phases)  # (..., n, K)
        return self.bound * (s * self.amplitudes).sum(-1) / np.abs(self.amplitudes).sum(-1)


def disturbance_for(settings: DisturbanceSettings, n: int) -> Disturbance:
    """Build the disturbance a task asks for (``none``, ``sinusoidal`` or seeded ``random``)."""
    omega0 = 2 * np.pi * settings.frequency
    if settings.kind in ("none", "sinusoidal"):
        amps = np.ones((n, 1))
        phases = np.arange(n, dtype=float)[:, None] * (np.pi / 2)
        return Disturbance(settings.kind, settings.bound, amps, np.array([omega0]), phases)
    rng = np.random.default_rng(settings.seed)
    k = 6
    amps = rng.uniform(0.2, 1.0, size=(n, k))
    omegas = omega0 * rng.uniform(0.2, 2.0, size=k)
    phases = rng.uniform(0, 2 * np.pi, size=(n, k))
    return Disturbance("random", settings.bound, amps, omegas, phases)
