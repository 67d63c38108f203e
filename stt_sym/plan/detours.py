"""Avoidance plan: where the reachability tube meets each obstacle and how to bend it around.

Pure numbers, no CasADi (the geometry is evaluated through :mod:`stt_sym.task.geometry` with NumPy).
For each obstacle U^(j) the plan computes

* the per-dimension intersection intervals I_i in closed form (docs/design.md §2.3),
* [t_lower, t_upper] = ∩_i I_i (paper eq. (time_bounds)); empty means no detour is needed,
* the *detour*: dimension k, side M ∈ {L, U}, level ψ (the value of γ_L,k on the hold) and the
  times t1 < t_on ≤ t_off < t2 of the transitions and the hold.

The default *safe* dimension rule (docs/design.md §2.4) holds dimension k clear of U over
J_k = ∩_{i≠k} I_i, the whole time every other dimension overlaps U. The paper's argmax/argmin rule
(eq. (argmin_argmax)) is selectable with ``rule="paper"``; it holds only over [t_lower, t_upper] and
is shown to fail on the paper's own case study (paper/NOTES.md).

Detours interact (docs/design.md §2.6), so the safe rule enumerates the alternatives (eligible
dimensions, sides, a shorter Δ, merging holds of one dimension), best first, with each combined
closed-form tube's clearance on a grid (:func:`detour_candidates`). Which candidate is kept is
decided above this layer, by the route search that certifies them
(:mod:`stt_sym.synthesis.routes`).
"""

from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass

import numpy as np

from stt_sym.errors import PlanError
from stt_sym.task import geometry as geo
from stt_sym.task.geometry import signed_gap
from stt_sym.task.options import PlanOptions
from stt_sym.task.spec import Spec
from stt_sym.task.systems import ControlAffineSystem

__all__ = [
    "Detour",
    "ObstacleAnalysis",
    "Plan",
    "bare_plan",
    "detour_candidates",
    "grid_proves_clearance",
    "overlap_interval",
    "reindexed",
]

Interval = tuple[float, float]


@dataclass(frozen=True)
class Detour:
    """One hold of γ_L,k at level ψ, for one or several (merged) obstacles.

    γ_L,k leaves ρ_k at ``t1``, reaches ψ at ``t_on`` (paper: t_lower), holds it until ``t_off``
    (paper: t_upper) and is back on ρ_k at ``t2``. ``side="L"`` keeps the tube above U
    (γ_L,k ≥ Uhi_k + d_U, paper ψ_L); ``side="U"`` keeps it below (γ_U,k ≤ Ulo_k - d_U, paper ψ_U).
    """

    obstacles: tuple[int, ...]
    dim: int
    side: str
    psi: float
    t1: float
    t_on: float
    t_off: float
    t2: float

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class ObstacleAnalysis:
    """Intervals of one obstacle: I_i per dimension, their intersection, hold windows J_k."""

    index: int
    intervals: tuple[Interval | None, ...]
    window: Interval | None
    hold_windows: tuple[Interval | None, ...]
    eligible: tuple[int, ...]
    paper_dim: int | None

    @property
    def needs_detour(self) -> bool:
        return self.window is not None


def overlap_interval(
    s_lo: float, t_lo: float, w: float, u_lo: float, u_hi: float, t_c: float
) -> Interval | None:
    """Closed-form I = {t ∈ [0, t_c] : ρ(t) < u_hi and ρ(t) + w > u_lo} (docs/design.md §2.3).

    ρ = s_lo + (t_lo - s_lo) r(t) is monotone in t, so I is an interval whose ends are the times
    at which ρ crosses the levels u_lo - w and u_hi, obtained from the inverse warp. The returned
    closed interval contains the open one (conservative at the ends); ``None`` when empty.
    """
    if np.isinf(u_lo) and np.isinf(u_hi):
        return (0.0, t_c)
    d = t_lo - s_lo
    lo_level, hi_level = u_lo - w, u_hi
    if d == 0.0:
        return (0.0, t_c) if lo_level < s_lo < hi_level else None
    r_a, r_b = sorted(((lo_level - s_lo) / d, (hi_level - s_lo) / d))
    if np.isnan(r_a) or np.isnan(r_b):  # pragma: no cover - inf/inf cannot occur above
        return (0.0, t_c)
    if r_b <= 0.0 or r_a >= 1.0:
        return None
    return (geo.warp_inverse(r_a, t_c), geo.warp_inverse(r_b, t_c))


def _intersect(intervals) -> Interval | None:
    out = (-np.inf, np.inf)
    for iv in intervals:
        if iv is None:
            return None
        out = (max(out[0], iv[0]), min(out[1], iv[1]))
    return out if out[0] < out[1] else None


@dataclass(frozen=True)
class Plan:
    """The avoidance plan of a task: reachability margin, per-obstacle analysis and detours.

    ``clearance`` is the smallest signed gap between the combined closed-form tube and any
    obstacle, sampled on the search grid; :func:`stt_sym.verify.certify.certify` certifies it properly.
    """

    spec: Spec
    rule: str
    delta: float
    s_lo: tuple[float, ...]
    t_lo: tuple[float, ...]
    width: tuple[float, ...]
    analyses: tuple[ObstacleAnalysis, ...]
    detours: tuple[Detour, ...]
    clearance: float
    candidates_tried: int
    #: The plant the plan was made for (its region bounds every level); every later stage (tube
    #: synthesis, certificates, baselines) takes it from here. Required (the planner passes the
    #: task's system; a default only keeps the field order).
    system: ControlAffineSystem | None = None
    #: Moving obstacles the detours do not clear (indices): the plan holds the static ones only,
    #: and only a tube that handles moving obstacles itself (``optimal``) may be built on it.
    unplanned: tuple[int, ...] = ()
    #: Why the detour planner left obstacles unplanned (its failure), for the table.
    why: str = ""
    #: What planning read of the options (``rule`` resolved; default: the spec's): the tubes on the
    #: plan read the transitions' δt and v, the clearance d_U and the run's horizon from here.
    options: PlanOptions | None = None

    def __post_init__(self):
        if not isinstance(self.system, ControlAffineSystem):
            raise TypeError("Plan: system is required (the task's ControlAffineSystem)")
        if self.options is None:
            object.__setattr__(self, "options", PlanOptions.of(self.spec, rule=self.rule))

    @property
    def t_end(self) -> float:
        """End of a closed-loop run [s]: the horizon the plan was made for × t_c."""
        return self.options.horizon * self.spec.t_c

    @property
    def n(self) -> int:
        return len(self.s_lo)

    def rho(self, t, ops=geo.NUMPY, r=None):
        """ρ_i(t) for every dimension, as a list, on one progress r(t) (given, or computed once)."""
        if r is None:
            r = geo.progress_on(t, self.spec.t_c, ops)
        return [geo.rho(t, self.s_lo[i], self.t_lo[i], self.spec.t_c, ops, r) for i in range(self.n)]

    def time_features(self, t, ops=geo.NUMPY) -> tuple:
        """The functions of t alone that the closed-form tube is built from: the progress r(t)
        and each detour's bump b_j(t). Built once and passed to :meth:`closed_form_lower`, they
        are shared by every dimension and by both copies of the bounds (one tanh each in the
        generated code instead of one per use)."""
        r = geo.progress_on(t, self.spec.t_c, ops)
        bumps = tuple(geo.bump(t, d.t1, d.t_on, d.t_off, d.t2, ops) for d in self.detours)
        return r, bumps

    def closed_form_lower(self, t, ops=geo.NUMPY, features=None):
        """γ_L,i(t) of the closed-form tube (docs/design.md §2.8): ρ_k + Σ b_j (ψ_j - ρ_k) per
        dimension, on :meth:`time_features` (given, or computed here)."""
        r, bumps = self.time_features(t, ops) if features is None else features
        lower = self.rho(t, ops, r)
        for d, b in zip(self.detours, bumps):
            rk = lower[d.dim]
            lower[d.dim] = rk + b * (d.psi - rk)
        return lower

    def bent_dims(self) -> tuple[int, ...]:
        return tuple(sorted({d.dim for d in self.detours}))

    def to_dict(self) -> dict:
        return {
            "unplanned": [f"U{j + 1}" for j in self.unplanned],
            "rule": self.rule,
            "delta": self.delta,
            "s_hat_lo": list(self.s_lo),
            "t_hat_lo": list(self.t_lo),
            "width": list(self.width),
            "obstacles": [
                {
                    "index": a.index,
                    "intervals": [list(iv) if iv else None for iv in a.intervals],
                    "window": list(a.window) if a.window else None,
                    "hold_windows": [list(iv) if iv else None for iv in a.hold_windows],
                    "eligible": list(a.eligible),
                    "paper_dim": a.paper_dim,
                }
                for a in self.analyses
            ],
            "detours": [d.to_dict() for d in self.detours],
            "clearance": self.clearance,
        }

    def table(self) -> str:
        """The plan as readable text (used by ``stt-sym check``)."""
        sp = self.spec

        def iv(x):
            return "-" if x is None else f"[{x[0]:6.2f}, {x[1]:6.2f}]"

        lines = [
            f"task {sp.name!r}: n={self.n}, t_c={sp.t_c:g} s, {len(sp.unsafe)} obstacle(s), "
            f"rule={self.rule}, Δ={self.delta:g} s, d_U={self.options.d_u:g}",
            "dimension   Ŝlo       T̂lo       width",
        ]
        for i in range(self.n):
            lines.append(f"x{i + 1:<10d} {self.s_lo[i]:<9.4g} {self.t_lo[i]:<9.4g} {self.width[i]:<.4g}")
        lines.append("")
        head = "obstacle  " + "  ".join(f"I_{i + 1:<17d}" for i in range(self.n)) + "  [t_lower, t_upper]"
        lines.append(head)
        for a in self.analyses:
            row = f"U{a.index + 1:<8d} " + "  ".join(f"{iv(x):<19s}" for x in a.intervals)
            lines.append(row + "  " + (iv(a.window) if a.window else "no intersection"))
        for j, u in enumerate(sp.unsafe):
            if j not in self.unplanned and (u.moving or not u.is_box):
                lines.append(
                    f"U{j + 1}: {u.describe()}; the detours keep clear of the box it covers over the run "
                    "(sound, larger than the obstacle)"
                )
        lines.append("")
        if self.unplanned and self.why:
            lines.append(
                f"no detour plan ({self.why}); the minimum-effort tube keeps clear of every obstacle"
            )
        elif self.unplanned:
            names = ", ".join(f"U{j + 1}" for j in self.unplanned)
            lines.append(
                f"{names}: moving where no detour hold clears the box it sweeps; not planned here "
                "(the minimum-effort tube times its passage)"
            )
        planned = len(sp.unsafe) - len(set(self.unplanned))
        if not self.detours and (planned or not sp.unsafe):
            others = " of the planned obstacles" if self.unplanned else ""
            lines.append(f"no detour needed: the reachability tube avoids every obstacle{others}")
        elif self.detours:
            lines.append("detour  obstacles  dim  side  ψ         t1       t_on     t_off    t2")
            for m, d in enumerate(self.detours):
                obs = ",".join(f"U{j + 1}" for j in d.obstacles)
                lines.append(
                    f"{m + 1:<7d} {obs:<10s} x{d.dim + 1:<3d} {d.side:<5s} {d.psi + 0.0:<9.4f} "
                    f"{d.t1:<8.3f} {d.t_on:<8.3f} {d.t_off:<8.3f} {d.t2:<8.3f}"
                )
        if np.isfinite(self.clearance):
            lines.append(f"closed-form tube clearance (search grid): {self.clearance:.4g}")
        return "\n".join(lines)


# --- planning ----------------------------------------------------------------------------------


def _analyse(spec: Spec, j: int, s_lo, t_lo, w, d_u, delta) -> ObstacleAnalysis:
    ulo, uhi = spec.obstacle_boxes[j]
    n, t_c = spec.n, spec.t_c
    # d_U inflates every finite face; an infinite one stays infinite (a half-space keeps its face).
    ivs = tuple(overlap_interval(s_lo[i], t_lo[i], w[i], ulo[i] - d_u, uhi[i] + d_u, t_c) for i in range(n))
    window = _intersect(ivs)
    holds: list[Interval | None] = []
    eligible = []
    for k in range(n):
        jk = _intersect([ivs[i] for i in range(n) if i != k]) if n > 1 else (0.0, t_c)
        holds.append(jk)
        bounded = np.isfinite(ulo[k]) or np.isfinite(uhi[k])  # at least one face to pass
        if window is not None and bounded and jk is not None and jk[0] >= delta and jk[1] <= t_c - delta:
            eligible.append(k)
    paper_dim = None
    if window is not None:
        starts = [iv[0] for iv in ivs]
        ends = [iv[1] for iv in ivs]
        i1, i2 = int(np.argmax(starts)), int(np.argmin(ends))
        paper_dim = min((i1, i2), key=lambda k: ends[k] - starts[k])
    return ObstacleAnalysis(j, ivs, window, tuple(holds), tuple(eligible), paper_dim)


def _level(spec: Spec, j: int, k: int, side: str, w, d_u: float) -> float:
    ulo, uhi = spec.obstacle_boxes[j]
    if side == "L":
        return round(float(uhi[k] + d_u), 12) + 0.0  # no -1e-17 from cancellation
    return round(float(ulo[k] - w[k] - d_u), 12) + 0.0


def _candidate(spec, a: ObstacleAnalysis, k, side, hold, delta, s_lo, t_lo, w, region, d_u):
    psi = _level(spec, a.index, k, side, w, d_u)
    if not np.isfinite(psi) or not (region[0][k] < psi and psi + w[k] < region[1][k]):
        return None
    d = Detour((a.index,), k, side, psi, hold[0] - delta, hold[0], hold[1], hold[1] + delta)
    r = [geo.rho(t, s_lo[k], t_lo[k], spec.t_c) for t in (d.t1, d.t_on, d.t_off, d.t2)]
    cost = max(abs(psi - r[1]), abs(psi - r[2]))
    return cost, d


def _combine(detours: list[Detour], n: int):
    """Merge holds of one dimension closer than 2Δ (same side, extreme ψ); None if impossible."""
    out: list[Detour] = []
    conflict = None
    for k in range(n):
        ds = sorted((d for d in detours if d.dim == k), key=lambda d: d.t_on)
        merged: list[Detour] = []
        for d in ds:
            if merged and d.t1 < merged[-1].t2:
                p = merged[-1]
                if p.side != d.side:
                    conflict = (p.obstacles, d.obstacles, k)
                    return None, conflict
                psi = max(p.psi, d.psi) if d.side == "L" else min(p.psi, d.psi)
                merged[-1] = Detour(
                    p.obstacles + d.obstacles,
                    k,
                    d.side,
                    psi,
                    p.t1,
                    p.t_on,
                    max(p.t_off, d.t_off),
                    max(p.t2, d.t2),
                )
            else:
                merged.append(d)
        out.extend(merged)
    return out, conflict


def _grid(spec: Spec, detours, n_grid: int = 2001) -> np.ndarray:
    knots = [x for d in detours for x in (d.t1, d.t_on, d.t_off, d.t2)]
    return np.unique(np.concatenate([np.linspace(0.0, spec.t_c, n_grid), knots]))


def _clearance(plan_like: Plan, spec: Spec, t: np.ndarray) -> tuple[float, list[int]]:
    lower = np.array(plan_like.closed_form_lower(t))  # (n, N)
    upper = lower + np.array(plan_like.width)[:, None]
    worst, bad = np.inf, []
    for j, (ulo, uhi) in enumerate(spec.obstacle_boxes):
        gap = signed_gap(lower.T, upper.T, ulo, uhi).min()
        worst = min(worst, float(gap))
        if gap <= 0:
            bad.append(j)
    return worst, bad


#: 1 - b(t) on a hold is at most ½(1 - tanh(24.49)) < 1e-21 (σ is clamped at τ = 0.98); bounded by this.
_HOLD_RESIDUE = 1e-12


def closed_form_speed_bound(plan: Plan, t: np.ndarray) -> np.ndarray | None:
    """Proven bounds L_ik ≥ |γ̇_L,i| of the combined closed-form tube on each grid step [t_k, t_k+1].

    γ_L,i = ρ_i + b (ψ - ρ_i) on the support of each bump b of dimension i (the supports of one
    dimension are disjoint: closer holds are merged), ρ_i elsewhere, so
    |γ̇_L,i| ≤ (1 - b)|ρ̇_i| + |ḃ| |ψ - ρ_i|, with

    * ρ̇_i = (T̂lo_i - Ŝlo_i) r'(t), r' = (1 + a)² sech²(a) / t_c for a = t / (t_c - t) (0 where the
      argument is clamped): cosh a ≥ 1 + a²/2 gives (1 + a)/cosh a ≤ (√3 + 1)/2, so r' ≤ 1.87 / t_c;
    * ḃ = 0 outside the transitions [t1, t_on] and [t_off, t2]; on them σ' = ½ sech²(u) u' with
      s = τ(1 - τ) ≤ ¼, u' = (1 - 2s)/(2s²) and sech² u ≤ 1/(1 + u²), so σ' ≤ 1/(1 - 2s) ≤ 2 and
      |ḃ| ≤ 2 / (the transition's length);
    * on the hold 1 - b < 1e-21 (:data:`_HOLD_RESIDUE` bounds it), elsewhere 1 - b ≤ 1;
    * ρ_i is monotone between Ŝlo_i and T̂lo_i, so |ψ - ρ_i| ≤ max(|ψ - Ŝlo_i|, |ψ - T̂lo_i|).

    Returns an (n, len(t) - 1) array, or ``None`` when the plan is not of that form (overlapping
    bumps of one dimension, or a transition of zero length): nothing is claimed then.
    """
    t_c = plan.spec.t_c
    s_lo, t_lo = np.array(plan.s_lo, dtype=float), np.array(plan.t_lo, dtype=float)
    a, b = t[:-1], t[1:]
    rho_dot = np.abs(t_lo - s_lo) * (2.0 / t_c)  # 1.87 / t_c, rounded up
    out = np.empty((plan.n, a.size))
    for k in range(plan.n):
        ds = sorted((d for d in plan.detours if d.dim == k), key=lambda d: d.t1)
        if any(d.t1 < prev.t2 for prev, d in itertools.pairwise(ds)):
            return None
        flow = np.ones(a.size)  # bound of 1 - b
        bend = np.zeros(a.size)  # bound of |ḃ| |ψ - ρ|
        for d in ds:
            rise, fall = d.t_on - d.t1, d.t2 - d.t_off
            if not (rise > 0 and fall > 0 and d.t_on <= d.t_off):
                return None
            reach = max(abs(d.psi - s_lo[k]), abs(d.psi - t_lo[k]))
            for lo, hi, length in ((d.t1, d.t_on, rise), (d.t_off, d.t2, fall)):
                meets = (a < hi) & (b > lo)
                bend = np.where(meets, np.maximum(bend, 2.0 / length * reach), bend)
            flow = np.where((a >= d.t_on) & (b <= d.t_off), _HOLD_RESIDUE, flow)
        out[k] = flow * rho_dot[k] + bend
    return out * (1.0 + 1e-9)


def _lower_bound_between(values: np.ndarray, speed: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Lower bound of an L-Lipschitz function on [t_k, t_k+1] from its values at both ends."""
    with np.errstate(invalid="ignore"):
        out = 0.5 * (values[..., :-1] + values[..., 1:] - speed * h)
    return np.where(np.isnan(out), -np.inf, out)


def grid_proves_clearance(plan: Plan) -> bool:
    """Whether the search grid alone proves the combined closed-form tube clear of every obstacle.

    Each dimension's signed distance to an obstacle face (and to the model's region) changes at
    most at the rate L_ik of :func:`closed_form_speed_bound` on a grid step of length h_k, so on
    that step it is at least the mean of its two end values minus L_ik h_k / 2. When for every
    obstacle and step some dimension's bound is positive (with a margin for the rounding of the
    grid values), condition (iii) holds on all of [0, t_c]; likewise the model's region. (i) and
    (ii) are checked at t = 0 and t_c (grid points); (iv) holds by construction (constant
    positive width). False when the margins are too small to tell: the certifier decides those.
    """
    spec = plan.spec
    t = _grid(spec, plan.detours)
    speed = closed_form_speed_bound(plan, t)
    if speed is None or min(plan.width) <= 0:
        return False
    h = np.diff(t)
    lower = np.array(plan.closed_form_lower(t))
    upper = lower + np.array(plan.width)[:, None]
    for i, box in ((0, spec.initial), (-1, spec.target)):  # (i) and (ii)
        if not (np.all(lower[:, i] >= box.lo_array) and np.all(upper[:, i] <= box.hi_array)):
            return False
    tol = 1e-9 * (1.0 + float(np.abs(upper).max()))
    for box_lo, box_hi in spec.obstacle_boxes:  # each obstacle's box over the run (sound)
        ulo, uhi = np.asarray(box_lo, dtype=float)[:, None], np.asarray(box_hi, dtype=float)[:, None]
        with np.errstate(invalid="ignore"):
            sep = np.maximum(ulo - upper, lower - uhi)  # (n, N): > 0 where dimension i separates
        if not np.all(_lower_bound_between(sep, speed, h).max(axis=0) > tol):
            return False
    rlo = np.array(plan.system.region[0], dtype=float)[:, None]
    rhi = np.array(plan.system.region[1], dtype=float)[:, None]
    inside = np.minimum(lower - rlo, rhi - upper)  # +inf where the region is unbounded
    return bool(np.all(_lower_bound_between(inside, speed, h).min(axis=0) > tol))


def detour_candidates(
    spec: Spec, options: PlanOptions, system: ControlAffineSystem, failures: list[PlanError]
):
    """Candidate plans of a task, best first, each with the obstacles its grid clearance meets.

    ``options`` is what planning reads of the options (its ``rule`` the dimension rule); ``spec``
    states them (its width, margins and obstacle boxes are made with them).

    Yields ``(plan, hit)``: the plan of one combination of per-obstacle detours (eligible
    dimensions, sides, a shorter Δ, merged holds; docs/design.md §2.4–2.6) with its clearance on
    the search grid, and the obstacles the combined closed-form tube meets on that grid ([] when
    none). Pure numbers: deciding a candidate soundly is the route search's job
    (:func:`stt_sym.synthesis.routes.plan_for`). Why a candidate or a Δ had no plan is appended to
    ``failures`` (the last entry is the most specific reason).

    Raises
    ------
    SpecError
        When S or T leaves the model's region of Assumption 2, or the dimensions differ.
    PlanError
        When Assumption 3 fails (no dimension of Ŝ or T̂ clear of every obstacle).
    """
    system.check_spec(spec)
    n = spec.n
    s_lo, t_lo, w = spec.s_hat_lo, spec.t_hat_lo, spec.width
    _check_assumption_3(spec)
    region = system.region
    # Plain floats: NumPy scalars would make every CasADi operation of the tubes built on the plan
    # go through NumPy's array conversion (several times slower).
    rule = options.rule
    base = dict(
        spec=spec,
        rule=rule,
        options=options,
        s_lo=tuple(map(float, s_lo)),
        t_lo=tuple(map(float, t_lo)),
        width=tuple(map(float, w)),
        system=system,
    )
    sides_forced = options.sides or ("auto",) * len(spec.unsafe)
    d_u = options.d_u

    deltas = [options.delta * f for f in (1.0, 0.5, 0.25)]
    deltas = [d for d in deltas if d > options.delta_t] or [options.delta]
    tried = 0
    for delta in deltas if rule == "safe" else deltas[:1]:
        analyses = [_analyse(spec, j, s_lo, t_lo, w, d_u, delta) for j in range(len(spec.unsafe))]
        options: list[list[tuple[float, Detour]]] = []
        for a in analyses:
            if not a.needs_detour:
                continue
            sides = ("L", "U") if sides_forced[a.index] == "auto" else (sides_forced[a.index],)
            if rule == "paper":
                dims, hold_of = [a.paper_dim], lambda k, a=a: a.window
            else:
                dims, hold_of = list(a.eligible), lambda k, a=a: a.hold_windows[k]
            cands = [
                c
                for k in dims
                for s in sides
                if (c := _candidate(spec, a, k, s, hold_of(k), delta, s_lo, t_lo, w, region, d_u))
            ]
            if not cands:
                failures.append(
                    PlanError(
                        f"U{a.index + 1}: no dimension can hold the tube clear of it with Δ={delta:g} s "
                        f"(every other dimension overlaps it during the hold window, or the window "
                        f"leaves no room Δ inside (0, t_c)); expected a dimension in which it can be passed"
                    )
                )
                break
            # Prefer the shortest hold window, then the smaller displacement (docs/design.md §2.4–2.5).
            cands.sort(key=lambda c: (c[1].t_off - c[1].t_on, c[0]))
            options.append(cands)
        else:
            for combo in _ranked_product(options):
                tried += 1
                detours, conflict = _combine([d for _, d in combo], n)
                if detours is None:
                    a, b, k = conflict
                    failures.append(
                        PlanError(
                            f"U{a[0] + 1} and U{b[0] + 1}: detours in x{k + 1} overlap in time "
                            f"on opposite sides and cannot be merged; expected holds separated by 2Δ="
                            f"{2 * delta:g} s"
                        )
                    )
                    continue
                candidate = Plan(
                    delta=delta,
                    analyses=tuple(analyses),
                    detours=tuple(detours),
                    clearance=np.nan,
                    candidates_tried=tried,
                    **base,
                )
                gap, hit = _clearance(candidate, spec, _grid(spec, detours))
                yield dataclasses.replace(candidate, clearance=gap), hit


def bare_plan(spec: Spec, options: PlanOptions, system: ControlAffineSystem, why: str = "") -> Plan:
    """The plan without detours: reachability margins and width only, every obstacle ``unplanned``.

    For a tube that keeps clear of the obstacles by itself (the minimum-effort tube) when the
    detour planner has no plan for the task; ``why`` (the planner's reason) is kept for the table.
    ``options`` as for :func:`detour_candidates`.
    """
    system.check_spec(spec)
    return Plan(
        spec=spec,
        rule=options.rule,
        options=options,
        delta=options.delta,
        s_lo=tuple(spec.s_hat_lo),
        t_lo=tuple(spec.t_hat_lo),
        width=tuple(spec.width),
        analyses=(),
        detours=(),
        clearance=np.nan,
        candidates_tried=0,
        system=system,
        unplanned=tuple(range(len(spec.unsafe))),
        why=why,
    )


def reindexed(
    plan: Plan, spec: Spec, keep: list[int], unplanned: tuple[int, ...], options: PlanOptions
) -> Plan:
    """A plan made for ``spec`` restricted to the obstacles ``keep`` (in that order), stated for the
    full ``spec`` and its plan ``options``: obstacle indices mapped back, the others recorded as
    ``unplanned``."""
    analyses = tuple(dataclasses.replace(a, index=keep[a.index]) for a in plan.analyses)
    detours = tuple(
        dataclasses.replace(d, obstacles=tuple(keep[j] for j in d.obstacles)) for d in plan.detours
    )
    return dataclasses.replace(
        plan, spec=spec, options=options, analyses=analyses, detours=detours, unplanned=unplanned
    )


def _ranked_product(options, limit: int = 4096):
    """Combinations of per-obstacle candidates, best (smallest rank sum) first."""
    if not options:
        return [()]
    sizes = [len(o) for o in options]
    if int(np.prod(sizes)) > limit:
        options = [o[:2] for o in options]
    combos = list(itertools.product(*[list(enumerate(o)) for o in options]))
    combos.sort(key=lambda c: sum(r for r, _ in c))
    return [tuple(c for _, c in combo) for combo in combos[:limit]]


def _check_assumption_3(spec: Spec) -> None:
    """Assumption 3: some dimension of Ŝ (and of T̂) is clear of every obstacle."""
    if not spec.unsafe:
        return
    for label, lo, half in (("initial", spec.s_hat_lo, spec.d_s), ("target", spec.t_hat_lo, spec.d_t)):
        hi = lo + 2 * half
        clear = [
            all(hi[i] < ulo[i] or lo[i] > uhi[i] for ulo, uhi in spec.obstacle_boxes) for i in range(spec.n)
        ]
        if not any(clear):
            raise PlanError(
                f"{label}: no dimension of its inner box (Ŝ or T̂) is clear of every obstacle "
                f"(Assumption 3), so the target is unreachable under the method's assumptions"
            )
