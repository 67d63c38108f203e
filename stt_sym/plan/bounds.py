"""A lower bound on the control effort of any run that solves a task: ∫₀^{t_c} ‖u‖² ≥ L*²/t_c.

Hypothesis (stated once, checked per model): the plant is drift-free, ẋ = g(x) u, and on a
*position block* P of the state ‖(g(x) u)_P‖ ≤ ‖u_P‖ for every x and u, where the rows of g in P
only involve u_P. Then for any run that enters T at some τ ≤ t_c, by Cauchy–Schwarz

    ∫₀^{t_c} ‖u_P‖² ≥ ∫₀^τ ‖ẋ_P‖² ≥ (∫₀^τ ‖ẋ_P‖)² / τ ≥ L*² / t_c,

where L* is the length of the shortest path, in the coordinates P, from x0 to the projection of T
that avoids the projection of every obstacle unbounded in all dimensions outside P (such an
obstacle is a prism over its projection, so the run's projection must avoid it). Obstacles bounded
outside P are ignored, which only shortens L* and keeps the bound valid. Every coordinate k outside
P with its own input (g = I there) adds its straight distance d_k from x0_k to [T.lo_k, T.hi_k]:
∫ u_k² ≥ d_k²/t_c by the same argument, on disjoint inputs.

**Second order** (``system.model = "double_integrator"``, q″ = u per position, from rest). Along
the run's path of arc length s(t), |s̈| ≤ ‖q̈‖ = ‖u‖; the least ∫ s̈² that moves s from 0 to L at
rest at both ends in t_c is 12 L²/t_c³ (the cubic of the rest-to-rest minimum-energy transfer),
so 12 (L*² + Σ d_k²)/t_c³ bounds the effort of a run that is at rest when it arrives. With the end
velocity free the least is 3 L²/t_c³, a quarter: a run that enters T still moving may go below
the bound, and the ratio says so. Not a bound when the robot starts moving (``valid=False``).

Models (see :mod:`stt_sym.task.systems`):

* ``integrator`` (g = I): every pair of dimensions is a valid position block; n = 1 uses the
  straight distance, n = 2 the exact planar shortest path, n ≥ 3 the largest bound over all pairs
  (each pair's planar path plus the other dimensions' distances). For n ≥ 3 the pair bound ignores
  obstacles bounded in three or more dimensions, so it is weaker than the n-D shortest path.
* ``omni`` (g = blockdiag(R(x3), 1), R a rotation): P = (x1, x2), heading x3 adds d_3.
* ``skewed-integrator`` (‖g‖ > 1 possible) and ``van-der-pol`` (drift f ≠ 0): the hypothesis
  fails; the geometric quantity is still returned, with ``valid=False`` and the reason.

The planar shortest path among open axis-aligned boxes is computed exactly by a visibility graph:
its interior vertices are obstacle corners, and its last segment ends at the target box either at
the nearest point of T to the last vertex or at a corner of T (if that nearest point is hidden, the
segment is cut by a corner, which is then the last vertex). Segments may run along box edges
(the obstacles are open); an obstacle unbounded in a planar dimension is a wall and contributes
only its finite corners. Rounding only ever lets a segment pass (a tolerance in the segment test),
which shortens L* and keeps the bound valid.
"""

from __future__ import annotations

import heapq
import itertools
from dataclasses import dataclass

import numpy as np

from stt_sym.task.spec import Spec

__all__ = ["EffortBound", "effort_lower_bound", "segment_blocked", "shortest_path_to_box"]

#: Relative length of a segment's overlap with an open box below which it is not counted as blocked.
_BLOCK_TOL = 1e-12


@dataclass(frozen=True)
class EffortBound:
    """``effort`` ≤ ∫₀^{t_c}‖u‖² for every run that solves the task, when ``valid``.

    Attributes
    ----------
    length : float
        L*, the shortest obstacle-free path from x0 to T in the position plane ``dims``.
    effort : float
        (L*² + Σ_{k ∉ dims} d_k²) / t_c (= L*²/t_c when every other dimension starts inside T).
    valid : bool
        Whether the model satisfies the hypothesis of the module docstring.
    reason : str
        Which hypothesis holds (or fails) and which bound was used.
    path : tuple of tuple of float
        Vertices of the shortest path in ``dims`` (x0 first, the point reached in T last).
    dims : tuple of int
        The position block P.
    yardstick : bool
        ``effort`` is not a lower bound but a stated yardstick the effort is divided by (the planar
        arm's 12 L*²/t_c³ in joint space).
    """

    length: float
    effort: float
    valid: bool
    reason: str
    path: tuple[tuple[float, ...], ...]
    dims: tuple[int, ...]
    yardstick: bool = False


def segment_blocked(p: np.ndarray, q: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> bool:
    """True when the segment [p, q] meets the open box (lo, hi) in more than a rounding-size piece.

    Slab test: on each axis the parameters s ∈ [0, 1] with lo < p + s (q - p) < hi form an open
    interval; the segment enters the open box when their intersection has positive length.
    """
    d = q - p
    s_lo, s_hi = 0.0, 1.0
    for i in range(p.size):
        if d[i] == 0.0:
            if not (lo[i] < p[i] < hi[i]):
                return False
            continue
        a, b = (lo[i] - p[i]) / d[i], (hi[i] - p[i]) / d[i]
        if a > b:
            a, b = b, a
        s_lo, s_hi = max(s_lo, a), min(s_hi, b)
        if s_hi - s_lo <= _BLOCK_TOL:
            return False
    return s_hi - s_lo > _BLOCK_TOL


def shortest_path_to_box(
    start, target_lo, target_hi, obstacles: list[tuple[np.ndarray, np.ndarray]]
) -> tuple[float, list[np.ndarray]]:
    """Shortest planar path from ``start`` to the closed box [target_lo, target_hi] avoiding open boxes.

    Returns ``(length, vertices)``; ``(inf, [])`` when the target cannot be reached (walls).
    Dijkstra on the visibility graph of the start, the finite obstacle corners and, as end points,
    the target's corners and the nearest target point of every vertex (module docstring).
    """
    start = np.asarray(start, dtype=float)
    t_lo, t_hi = np.asarray(target_lo, dtype=float), np.asarray(target_hi, dtype=float)
    obs = [(np.asarray(a, dtype=float), np.asarray(b, dtype=float)) for a, b in obstacles]
    nodes = [start]
    for lo, hi in obs:
        for c in itertools.product(*zip(lo, hi)):
            c = np.array(c)
            if np.all(np.isfinite(c)) and not any(np.all((a < c) & (c < b)) for a, b in obs):
                nodes.append(c)
    t_corners = [np.array(c) for c in itertools.product(*zip(t_lo, t_hi))]

    def free(p, q):
        return not any(segment_blocked(p, q, a, b) for a, b in obs)

    n_nodes = len(nodes)
    dist = [np.inf] * n_nodes
    prev: list[int | None] = [None] * n_nodes
    dist[0] = 0.0
    heap = [(0.0, 0)]
    best, best_path = np.inf, []
    done = [False] * n_nodes
    while heap:
        dv, v = heapq.heappop(heap)
        if done[v] or dv >= best:
            continue
        done[v] = True
        p = nodes[v]
        # Try to finish from v: its nearest target point, then the target's corners.
        for end in [np.clip(p, t_lo, t_hi), *t_corners]:
            total = dv + float(np.linalg.norm(end - p))
            if total < best and free(p, end):
                best = total
                chain, k = [end], v
                while k is not None:
                    chain.append(nodes[k])
                    k = prev[k]
                best_path = chain[::-1]
        for u in range(n_nodes):
            if done[u]:
                continue
            du = dv + float(np.linalg.norm(nodes[u] - p))
            if du < dist[u] and du < best and free(p, nodes[u]):
                dist[u], prev[u] = du, v
                heapq.heappush(heap, (du, u))
    return best, best_path


def _distance_to_interval(x: float, lo: float, hi: float) -> float:
    return max(lo - x, 0.0, x - hi)


def _static_inner_boxes(spec: Spec) -> list[tuple[np.ndarray, np.ndarray]]:
    """Boxes inside the static obstacles: a static box itself, the square inscribed in a static disk.

    A path that must avoid a set is at least as long as one that avoids a subset of it, so L*
    computed among these boxes bounds the path among the true obstacles from below. Moving
    obstacles are left out (ignoring an obstacle can only shorten the path).
    """
    out = []
    for u in spec.unsafe:
        if u.moving:
            continue
        if u.is_box:
            out.append((np.array(u.lo), np.array(u.hi)))
            continue
        if u.k != 2:
            continue  # a ball in 1 or 3+ dimensions: left out, which keeps the bound valid
        half = u.radius / np.sqrt(2.0) * (1.0 - 1e-12)
        lo, hi = np.full(spec.n, -np.inf), np.full(spec.n, np.inf)
        lo[:2], hi[:2] = np.array(u.center) - half, np.array(u.center) + half
        out.append((lo, hi))
    return out


def _obstacle_note(spec: Spec) -> str:
    moving = sum(u.moving for u in spec.unsafe)
    disks = sum(not u.moving and not u.is_box for u in spec.unsafe)
    parts = []
    if disks:
        parts.append(f"{disks} static disk(s) as their inscribed squares")
    if moving:
        parts.append(f"{moving} moving obstacle(s) ignored")
    return f"; {', '.join(parts)} (a lower bound still)" if parts else ""


def _planar_bound(spec: Spec, dims: tuple[int, int]) -> tuple[float, list[np.ndarray], float]:
    """(L* in ``dims``, its path, Σ d_k² over the other dimensions)."""
    x0 = spec.x0_array
    others = [k for k in range(spec.n) if k not in dims]
    obstacles = []
    for lo, hi in _static_inner_boxes(spec):
        if all(np.isinf(lo[k]) and np.isinf(hi[k]) for k in others):
            obstacles.append((lo[list(dims)], hi[list(dims)]))
    sel = list(dims)
    length, path = shortest_path_to_box(
        x0[sel], spec.target.lo_array[sel], spec.target.hi_array[sel], obstacles
    )
    rest = sum(_distance_to_interval(x0[k], spec.target.lo[k], spec.target.hi[k]) ** 2 for k in others)
    return length, path, rest


def effort_lower_bound(spec: Spec, system=None) -> EffortBound:
    """The effort lower bound L*²/t_c of a task, 12 L*²/t_c³ for a double integrator (module
    docstring for the hypothesis and the models).

    Parameters
    ----------
    spec : Spec
    system : ControlAffineSystem, optional
        Only its ``name`` is used (default: the spec's model); the bound's validity depends on the
        model, which the code knows by name.
    """
    model = system.name if system is not None else spec.system.model
    n, t_c = spec.n, spec.t_c
    x0 = spec.x0_array
    if n == 1:
        d = _distance_to_interval(x0[0], spec.target.lo[0], spec.target.hi[0])
        end = float(np.clip(x0[0], spec.target.lo[0], spec.target.hi[0]))
        length, path, rest, dims = d, [x0[:1], np.array([end])], 0.0, (0,)
        how = "straight distance (1-D, obstacles ignored)"
    elif model == "omni":
        length, path, rest = _planar_bound(spec, (0, 1))
        dims = (0, 1)
        how = "visibility graph in (x1, x2), heading distance added"
    else:
        pairs = list(itertools.combinations(range(n), 2))
        scored = [(_planar_bound(spec, pr), pr) for pr in pairs]
        (length, path, rest), dims = max(scored, key=lambda s: s[0][0] ** 2 + s[0][2])
        how = (
            "visibility graph in the plane"
            if n == 2
            else f"best pair of dimensions (x{dims[0] + 1}, x{dims[1] + 1}): planar path among the "
            "obstacles unbounded in the others, plus their straight distances"
        )
    effort = (length**2 + rest) / t_c
    second = spec.system.model in ("double_integrator", "planar_arm")
    if second:  # q'' = u: the rest-to-rest bound 12 L²/t_c³ (module docstring)
        effort = 12.0 * (length**2 + rest) / t_c**3
        qd0 = np.asarray(spec.state0[n:], dtype=float) if spec.state0 is not None else np.zeros(0)
    if second and np.any(qd0 != 0):
        valid = False
        reason = (
            "double_integrator: the robot starts moving (q'(0) != 0); the rest-to-rest bound does not apply"
        )
    elif second and spec.system.model == "planar_arm":
        valid = False
        reason = (
            "planar_arm: the double integrator's 12 L*²/t_c³ over the joint angles as a yardstick, not a "
            "lower bound of ∫‖τ‖² (τ = M q″ + C q′ + G: holding against gravity costs ‖G‖² per second, "
            f"and M is not the identity); {how}"
        )
    elif second:
        valid = True
        reason = (
            "double_integrator: q'' = u from rest, |s''| <= ‖q''‖ along the path (s its arc length), so "
            "∫‖u‖² >= 12 L*²/t_c³ for a run at rest on arrival (a run still moving when it enters T can "
            f"spend down to a quarter of it, 3 L*²/t_c³); {how}"
        )
    elif model in ("integrator", "omni"):
        valid = True
        reason = f"{model}: drift-free, ‖g u‖ ≤ ‖u‖ on the position block; {how}"
    elif model == "skewed-integrator":
        valid = False
        reason = "skewed-integrator: ‖g(x)‖ exceeds 1, so ‖ẋ‖ ≤ ‖u‖ fails; not a lower bound"
    elif model == "van-der-pol":
        valid = False
        reason = "van-der-pol: the drift f(x) ≠ 0 can move the state for free; not a lower bound"
    else:
        valid = False
        reason = f"{model}: the bound's hypothesis (drift-free, ‖g‖ ≤ 1) is not established for this model"
    reason += _obstacle_note(spec)
    if not np.isfinite(length):
        reason += "; no obstacle-free path reaches the target"
    return EffortBound(
        length=float(length),
        effort=float(effort),
        valid=valid,
        yardstick=spec.system.model == "planar_arm",
        reason=reason,
        path=tuple(tuple(float(v) for v in p) for p in path),
        dims=tuple(dims),
    )
