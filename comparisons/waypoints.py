"""Waypoints with per-leg deadlines from the avoidance plan, for the baselines that need a route.

The planner (:func:`stt_sym.synthesis.routes.plan_for`) states each detour as *which* dimension k is held, on
*which* side (``"L"``: above the obstacle, γ_L,k = ψ ≥ U_hi,k + d_U; ``"U"``: below it,
γ_U,k = ψ + w_k ≤ U_lo,k - d_U), and *when* (the hold [t_on, t_off], during which every other
dimension overlaps the obstacle). The closed-form tube's centre at t_on and at t_off is therefore
a point beyond the obstacle's entry and exit corners on the planned side; these two points per
detour, in time order, followed by the target's centre, are the waypoints.

A CLF-based controller has its own, larger obstacle model (a corner-covering superellipse plus
margins, :mod:`comparisons.obstacles`), so a tube-centre point may lie inside that cover; each
waypoint is then moved along the detour's dimension, on the planned side, just far enough to be
``clearance`` outside every cover (the smallest such move, found by a march and a bisection).

Deadlines: ``"plan"`` uses the plan's own times (t_on, t_off, t_c); ``"arc"`` splits t_c over the
legs in proportion to their straight-line length from x0, i.e. the constant-speed schedule along
the route, the minimum-energy timing of a polygonal path for ẋ = u.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from comparisons.obstacles import Superellipse
from stt_sym.plan.detours import Plan
from stt_sym.task.spec import Spec

__all__ = ["DEADLINE_POLICIES", "Waypoint", "plan_waypoints", "position_dims"]

DEADLINE_POLICIES = ("arc", "plan")


@dataclass(frozen=True)
class Waypoint:
    """A state to reach by ``deadline`` [s]; ``detour`` indexes the plan's detour (None: the target)."""

    x: np.ndarray
    deadline: float
    label: str
    detour: int | None = None
    dim: int | None = None
    side: str | None = None


def position_dims(spec: Spec, covers: Sequence[Superellipse] = ()) -> tuple[int, ...]:
    """Dimensions some obstacle bounds (the "position" of the task); every dimension if none."""
    dims = sorted({i for c in covers for i in c.dims})
    if not dims:
        dims = sorted(
            {
                int(i)
                for lo, hi in spec.obstacle_boxes
                for i in np.flatnonzero(np.isfinite(lo) & np.isfinite(hi))
            }
        )
    return tuple(dims) if dims else tuple(range(spec.n))


def _push_out(x: np.ndarray, dim: int, sign: float, covers, reach: float) -> np.ndarray:
    """x moved by the least s ≥ 0 along sign·e_dim with every cover's h ≥ 0 (x itself if none hit)."""
    if not covers or min(float(c(x)) for c in covers) >= 0:
        return x

    def ok(s: float) -> bool:
        y = x.copy()
        y[dim] += sign * s
        return min(float(c(y)) for c in covers) >= 0

    step = reach / 200.0
    s_hi = next((k * step for k in range(1, 201) if ok(k * step)), None)
    if s_hi is None:
        return x  # nothing clear within reach along this dimension: keep the plan's point
    s_lo = s_hi - step
    for _ in range(40):
        mid = 0.5 * (s_lo + s_hi)
        s_lo, s_hi = (s_lo, mid) if ok(mid) else (mid, s_hi)
    y = x.copy()
    y[dim] += sign * s_hi
    return y


def plan_waypoints(
    spec: Spec,
    plan: Plan,
    *,
    covers: Sequence[Superellipse] = (),
    deadlines: str = "arc",
    x0: np.ndarray | None = None,
) -> tuple[Waypoint, ...]:
    """The route of ``plan`` as waypoints (module docstring); the last one is the target's centre.

    Parameters
    ----------
    covers : superellipses the waypoints must lie outside (already inflated by the wanted clearance).
    deadlines : {"arc", "plan"}
        Per-leg deadlines: constant speed along the route, or the plan's own t_on / t_off.
    x0 : start state for the "arc" split (default ``spec.x0``).
    """
    if deadlines not in DEADLINE_POLICIES:
        raise ValueError(f"deadlines={deadlines!r}: expected one of {', '.join(DEADLINE_POLICIES)}")
    width = np.asarray(plan.width, dtype=float)
    reach = float(max(np.ptp(np.r_[spec.initial.lo_array, spec.target.hi_array]), 1.0)) * 2.0
    pts: list[tuple[float, Waypoint]] = []
    for m, d in enumerate(plan.detours):
        sign = 1.0 if d.side == "L" else -1.0
        for t, tag in ((d.t_on, "on"), (d.t_off, "off")):
            centre = np.array([float(v) for v in plan.closed_form_lower(t)]) + 0.5 * width
            centre = _push_out(centre, d.dim, sign, covers, reach)
            obs = ",".join(f"U{j + 1}" for j in d.obstacles)
            wp = Waypoint(centre, float(t), f"{obs} {tag} (x{d.dim + 1} {d.side})", m, d.dim, d.side)
            pts.append((float(t), wp))
    pts.sort(key=lambda p: p[0])
    route = [wp for _, wp in pts]
    route.append(Waypoint(np.asarray(spec.target.center, dtype=float).copy(), float(spec.t_c), "target"))
    if deadlines == "plan":
        return tuple(route)
    start = np.asarray(spec.x0_array if x0 is None else x0, dtype=float)
    pos = list(position_dims(spec, covers))
    legs = np.array(
        [np.linalg.norm((b.x - a)[pos]) for a, b in zip([start, *[w.x for w in route[:-1]]], route)]
    )
    arc = np.cumsum(legs)
    share = arc / arc[-1] if arc[-1] > 0 else np.linspace(1.0 / len(route), 1.0, len(route))
    return tuple(
        Waypoint(w.x, float(spec.t_c * s), w.label, w.detour, w.dim, w.side) for w, s in zip(route, share)
    )
