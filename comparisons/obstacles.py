"""The one obstacle model of the baselines: a smooth superellipse that covers a box.

MPC, the CLF-CBF-QP and the minimum-energy reference all replace an axis-aligned box obstacle by
the same corner-covering superellipse

    h(x) = ‖((x_i - c_i) / a_i)_{i ∈ dims}‖_p - 1 ≥ 0  outside,

over the box's bounded dimensions, with a_i = d_i + e + margin: every half-width d_i is extended
by the common amount e solving Σ_i (d_i / (d_i + e))^p = 1, so the 2^|dims| corners lie exactly on
the margin-free superellipse, and ``margin`` keeps the cover that far beyond it (in every axis).
Unbounded dimensions (±inf) are left out: the obstacle is a cylinder along them.

A disk is covered by itself: the circle (p = 2) of radius r + margin in its own dimensions. A
moving obstacle's cover moves with it: its centre is c + d(t) (:meth:`Superellipse.center_at`),
the shape's cover at t = 0 displaced by the obstacle's motion, in NumPy and in CasADi (t a number
or a symbol), so a baseline sees the obstacle where it is at each prediction time.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from stt_sym.task.obstacles import Obstacle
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
    #: The obstacle when it moves (its cover's centre follows it), else None.
    obstacle: Obstacle | None = field(default=None, repr=False)
    #: True for a disk's own circle (no corners to cover).
    round: bool = False

    @property
    def moving(self) -> bool:
        return self.obstacle is not None

    def center_at(self, t):
        """The cover's centre at time(s) t, shape t.shape + (len(dims),) (NumPy)."""
        if self.obstacle is None:
            return np.broadcast_to(self.center, (*np.shape(t), len(self.dims)))
        d = self.obstacle.displacement(t)
        return self.center + d[..., list(self.dims)]

    def center_expr(self, t):
        """The centre as CasADi expressions of t (a list over dims)."""
        if self.obstacle is None:
            return [float(c) for c in self.center]
        d = self.obstacle.displacement_expr(t)
        return [float(c) + d[i] for c, i in zip(self.center, self.dims)]

    def expr(self, x, t=0.0, center=None):
        """h(x) at time t for a CasADi column x (smooth for even p: (s^2)^(p/2) has no kink).

        ``center``: the centre as given expressions (e.g. solver parameters) instead of c(t).
        """
        cs = self.center_expr(t) if center is None else [center[j] for j in range(len(self.dims))]
        s = 0
        for i, c, a in zip(self.dims, cs, self.axes):
            s = s + (((x[i] - c) / float(a)) ** 2) ** (self.p / 2)
        return (s + _EPS_ROOT) ** (1.0 / self.p) - 1.0

    def __call__(self, x: np.ndarray, t=0.0) -> np.ndarray:
        """h at states x (..., n) at times t (broadcast over x's leading shape), in NumPy."""
        x = np.asarray(x, dtype=float)
        c = self.center_at(np.broadcast_to(np.asarray(t, dtype=float), x.shape[:-1]))
        d = np.abs((x[..., list(self.dims)] - c) / self.axes)
        return (np.sum(d**self.p, axis=-1) + _EPS_ROOT) ** (1.0 / self.p) - 1.0

    def inflated(self, radius: float, margin: float) -> Superellipse:
        """The cover of the obstacle grown by ``radius`` in every axis (L∞), + margin.

        A box's half-widths grow by ``radius`` and its corner extension is recomputed; a disk's
        circle grows by radius·sqrt(k) (the Minkowski sum of a disk and a square of half-side
        ``radius`` lies inside it).
        """
        idx = list(self.dims)
        if self.round:
            r0 = 0.5 * (self.box_hi[idx] - self.box_lo[idx])
            grown = r0 + radius * np.sqrt(len(idx)) + margin
            return dataclasses.replace(self, axes=np.asarray(grown, dtype=float))
        half = 0.5 * (self.box_hi[idx] - self.box_lo[idx]) + radius
        e = superellipse_extension(half, self.p)
        return dataclasses.replace(self, axes=half + e + margin)


def obstacle_covers(spec: Spec, *, margin: float, p: float = 8) -> list[Superellipse]:
    """One cover per obstacle with at least one bounded dimension (module docstring).

    A box gets its corner-covering superellipse of exponent ``p``, a disk its circle; a moving
    obstacle's cover is its shape's cover at t = 0 and moves with it.
    """
    if not (p >= 2 and np.isfinite(p)):
        raise ValueError(f"p={p!r}: expected a finite exponent >= 2")
    if not (margin >= 0 and np.isfinite(margin)):
        raise ValueError(f"margin={margin!r}: expected a finite margin >= 0")
    out = []
    for j, u in enumerate(spec.unsafe):
        lo, hi = u.box_at(0.0)
        moving = u if u.moving else None
        dims = tuple(int(i) for i in np.flatnonzero(np.isfinite(lo) & np.isfinite(hi)))
        if not dims:
            continue
        idx = list(dims)
        half = 0.5 * (hi[idx] - lo[idx])
        centre = 0.5 * (lo[idx] + hi[idx])
        if u.shape == "disk":
            axes = np.full(len(idx), u.radius + margin)
            out.append(Superellipse(f"U{j + 1}", dims, centre, axes, 2.0, lo, hi, moving, True))
            continue
        e = superellipse_extension(half, p)
        out.append(Superellipse(f"U{j + 1}", dims, centre, half + e + margin, p, lo, hi, moving))
    return out


def nearest_row(rows):
    """(h, ∇h, β) of the candidate row with the smallest h, as symbolic CasADi expressions (a fold
    of ``if_else``): the barrier a state-feedback worst push acts on. ``rows``: (h, ∇h, β) triples,
    at least one."""
    best = None
    for row in rows:
        if best is None:
            best = row
            continue
        lower = row[0] < best[0]
        best = tuple(ca.if_else(lower, a, b) for a, b in zip(row, best))
    return best
