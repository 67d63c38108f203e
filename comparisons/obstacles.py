"""The one obstacle model of the baselines: a smooth superellipse that covers a box.

MPC, the CLF-CBF-QP and the minimum-energy reference all replace an axis-aligned box obstacle by
the same corner-covering superellipse

    h(x) = ‖((x_i - c_i) / a_i)_{i ∈ dims}‖_p - 1 ≥ 0  outside,

over the box's bounded dimensions, with a_i = d_i + e + margin: every half-width d_i is extended
by the common amount e solving Σ_i (d_i / (d_i + e))^p = 1, so the 2^|dims| corners lie exactly on
the margin-free superellipse, and ``margin`` keeps the cover that far beyond it (in every axis).
Unbounded dimensions (±inf) are left out: the obstacle is a cylinder along them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from stt_sym.task.spec import Spec

__all__ = ["Superellipse", "obstacle_covers", "superellipse_extension"]

_EPS_ROOT = 1e-16  # keeps ∇h finite at the obstacle centre (never visited); shifts h there only


def superellipse_extension(half: np.ndarray, p: float) -> float:
    """Common extension e ≥ 0 with Σ_i (d_i / (d_i + e))^p = 1: the box's corners on the superellipse."""
    half = np.asarray(half, dtype=float)
    if half.size <= 1:
        return 0.0

    def excess(e: float) -> float:
        return float(np.sum((half / (half + e)) ** p)) - 1.0

    lo, hi = 0.0, float(half.max() * (half.size ** (1.0 / p) - 1.0))  # excess(lo) > 0 >= excess(hi)
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if excess(mid) > 0:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-14 * max(1.0, hi):
            break
    return hi  # the side that covers the corners


@dataclass(frozen=True)
class Superellipse:
    """h(x) = ‖((x_i - c_i)/a_i)_{i ∈ dims}‖_p - 1: ≥ 0 outside the cover of one obstacle."""

    name: str
    dims: tuple[int, ...]
    center: np.ndarray
    axes: np.ndarray
    p: float
    box_lo: np.ndarray = field(repr=False)
    box_hi: np.ndarray = field(repr=False)

    def expr(self, x):
        """h(x) for a CasADi column x (smooth for even p: (s^2)^(p/2) has no kink)."""
        s = 0
        for i, c, a in zip(self.dims, self.center, self.axes):
            s = s + (((x[i] - float(c)) / float(a)) ** 2) ** (self.p / 2)
        return (s + _EPS_ROOT) ** (1.0 / self.p) - 1.0

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """h at states x (..., n), in NumPy."""
        x = np.asarray(x, dtype=float)
        d = np.abs((x[..., list(self.dims)] - self.center) / self.axes)
        return (np.sum(d**self.p, axis=-1) + _EPS_ROOT) ** (1.0 / self.p) - 1.0


def obstacle_covers(spec: Spec, *, margin: float, p: float = 8) -> list[Superellipse]:
    """One corner-covering superellipse per obstacle with at least one bounded dimension.

    It covers the obstacle's static box (:attr:`stt_sym.task.spec.Spec.obstacle_boxes`): the box
    itself, a disk's bounding box, or the box a moving obstacle sweeps over the run.
    """
    if not (p >= 2 and np.isfinite(p)):
        raise ValueError(f"p={p!r}: expected a finite exponent >= 2")
    if not (margin >= 0 and np.isfinite(margin)):
        raise ValueError(f"margin={margin!r}: expected a finite margin >= 0")
    out = []
    for j, (lo, hi) in enumerate(spec.obstacle_boxes):
        dims = tuple(int(i) for i in np.flatnonzero(np.isfinite(lo) & np.isfinite(hi)))
        if not dims:
            continue
        idx = list(dims)
        half = 0.5 * (hi[idx] - lo[idx])
        e = superellipse_extension(half, p)
        out.append(Superellipse(f"U{j + 1}", dims, 0.5 * (lo[idx] + hi[idx]), half + e + margin, p, lo, hi))
    return out
