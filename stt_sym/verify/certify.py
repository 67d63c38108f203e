"""Sound certification of a built tube against Theorem 1 (i)–(iv), Lemma 1 and the model's region.

The point conditions (i) Γ(0) ⊂ S and (ii) Γ(t_c) ⊂ T are evaluated exactly. The conditions over
time — (iii) Γ(t) ∩ U = ∅, (iv) γ_L < γ_U and Γ(t) inside the model's region — are decided on
*cells* [a, b] that cover [0, t_c], each with an enclosure of (γ_L, γ_U) over the whole cell
(docs/design.md, "Sound certificates"):

* closed-form tubes (z empty): the mean-value form γ([a, b]) ⊂ γ(m) + γ̇([a, b]) · [-h/2, h/2]
  (m the midpoint, h = b - a), intersected with the natural extension γ([a, b]); γ̇([a, b]) and
  γ([a, b]) come from interval arithmetic on the tube's own CasADi expressions
  (:class:`stt_sym.verify.intervals.IntervalFunction`), so a ramp narrower than the cell cannot hide;
* adaptive tubes (z from the tube ODE): a Picard enclosure Z ⊇ z([a, b]), found by iterating
  Z ← z(a) + [0, h] · ż([a, b], Z) until it maps into itself, then γ([a, b]) ⊂ γ([a, b], Z). The
  value z(a) comes from CVODES at a tight tolerance, widened by :data:`Z_TOLERANCE`.

A cell is *clear* for a condition when its enclosure proves it, *violated* when the exact value
at its midpoint breaks it, and *undecided* otherwise; undecided cells are split into
:data:`SPLIT` parts until every cell is decided or the budget ``max_cells`` (or the floating-point
resolution of t) is exhausted. The initial cells start at the tube's feature times; they only
affect how much work is needed, never the verdict. A certificate is issued only when every cell
is decided in its favour; an exhausted budget yields the status "undecided" with the time window
that could not be decided, never a certificate.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from stt_sym.task.systems import ControlAffineSystem
from stt_sym.tubes.base import Tube
from stt_sym.verify.intervals import IntervalFunction, hull, mul_rows, picard, widen
from stt_sym.verify.pieces import PieceIntervals, by_pieces

__all__ = ["Certificate", "Condition", "certify"]

#: Undecided cells are split into this many equal parts per refinement round.
SPLIT = 8
#: Relative accuracy assumed of CVODES' z(t) at the cell ends: 10⁴ × its requested rtol of 1e-10
#: (two integration schemes of the case-study tube differ by 3e-8 m on |z| ≤ 7 m).
Z_TOLERANCE = 1e-6
#: Picard iterations tried per cell before the cell is split instead.
_PICARD_ITERATIONS = 3


@dataclass(frozen=True)
class Condition:
    """One condition: its worst sampled margin (≥ 0 holds, < 0 violated), where, and a verdict.

    ``status`` is "holds", "violated" or "undecided"; ``bound`` is the proven lower bound of the
    margin over all cells (NaN where no bound applies), ``window`` the time window left undecided.
    """

    name: str
    description: str
    margin: float
    at_time: float
    holds: bool
    detail: str = ""
    status: str = ""
    bound: float = np.nan
    window: tuple[float, float] | None = None

    def __post_init__(self):
        if not self.status:
            object.__setattr__(self, "status", "holds" if self.holds else "violated")

    def line(self) -> str:
        mark = {"holds": "ok  ", "violated": "FAIL", "undecided": "UNDECIDED"}[self.status]
        where = f" at t={self.at_time:.6g} s" if np.isfinite(self.at_time) else ""
        extra = f" ({self.detail})" if self.detail else ""
        # An unbounded margin (a model whose region is the whole space) is said, not printed as inf.
        margin = (
            f"margin {self.margin:+.4g}"
            if np.isfinite(self.margin)
            else "no bound to keep"
            if self.margin == np.inf
            else "margin not decided"
        )
        return f"{mark} {self.name:<10s} {self.description:<44s} {margin}{where}{extra}"


@dataclass(frozen=True)
class Certificate:
    """Report of :func:`certify`. ``certified`` is True when every condition holds.

    ``status`` is "certified", "not certified" (some condition is violated) or "undecided" (none
    is violated, but the cell budget ran out before every cell was decided).
    ``max_abs_dgamma`` is a proven bound of |γ̇_L,i| over [0, t_c]; ``max_abs_ddgamma`` the largest
    |γ̈_L,i| at the cell midpoints (a sample, not a bound).
    """

    tube: str
    conditions: tuple[Condition, ...]
    samples: int
    max_abs_dgamma: tuple[float, ...]
    max_abs_ddgamma: tuple[float, ...]
    drift_at_tc: tuple[float, ...]
    extras: dict = field(default_factory=dict)

    @property
    def certified(self) -> bool:
        return all(c.holds for c in self.conditions)

    @property
    def status(self) -> str:
        if self.certified:
            return "certified"
        if any(c.status == "violated" for c in self.conditions):
            return "not certified"
        return "undecided"

    @property
    def reason(self) -> str:
        """One line: why the tube is not certified (empty when it is)."""
        bad = [c for c in self.conditions if not c.holds]
        if not bad:
            return ""
        c = bad[0]
        if c.status == "undecided" and not c.window:
            return f"{c.name} {c.description}: undecided ({c.detail})"
        if c.status == "undecided":
            return (
                f"{c.name} {c.description}: undecided on t ∈ [{c.window[0]:.9g}, {c.window[1]:.9g}] s "
                f"after {self.samples} cells (cell budget exhausted)"
            )
        return f"{c.name} {c.description}: violated, margin {c.margin:+.4g} at t={c.at_time:.6g} s" + (
            f" ({c.detail})" if c.detail else ""
        )

    def condition(self, name: str) -> Condition:
        return next(c for c in self.conditions if c.name == name)

    def summary(self) -> str:
        label = {"certified": "CERTIFIED", "not certified": "NOT certified", "undecided": "UNDECIDED"}
        head = f"tube {self.tube}: {label[self.status]} ({self.samples} cells)"
        return "\n".join([head] + ["  " + c.line() for c in self.conditions])

    def to_dict(self) -> dict:
        return {
            "tube": self.tube,
            "certified": self.certified,
            "status": self.status,
            "reason": self.reason,
            "samples": self.samples,
            "conditions": {
                c.name: {
                    "holds": c.holds,
                    "status": c.status,
                    "margin": c.margin,
                    "bound": c.bound,
                    "at_time": c.at_time,
                    "window": list(c.window) if c.window else None,
                    "detail": c.detail,
                }
                for c in self.conditions
            },
            "max_abs_dgamma": list(self.max_abs_dgamma),
            "max_abs_ddgamma": list(self.max_abs_ddgamma),
            "drift_at_tc": list(self.drift_at_tc),
            "intersected": {
                k: {"margin": m, "at_time": t} for k, (m, t) in self.extras.get("intersected", {}).items()
            },
        }


def _box_margin(lo, hi, box_lo, box_hi) -> tuple[float, int]:
    m = np.minimum(lo - box_lo, box_hi - hi)
    i = int(np.argmin(m))
    return float(m[i]), i


class _Enclosures:
    """Interval arithmetic on one tube's expressions, built once per tube."""

    def __init__(self, tube: Tube):
        self.tube = tube
        t, z = tube._t, tube._z
        lo, zdot, dlo, _ = tube._exprs
        up = tube.upper_expr(t, z)
        self.point = ca.Function("tube_point", [t, z], [lo, up, tube._exprs[3]])
        # γ_U = γ_L + w by construction: enclose γ_L and its derivative only, add w exactly after.
        constant = type(tube)._upper is Tube._upper
        self.width = np.asarray(tube.width, dtype=float)[:, None] if constant else None
        self.box = self.pieces = None
        self.rhs = IntervalFunction(ca.Function("tube_rhs_box", [t, z], [zdot])) if tube.nz else None
        if by_pieces(tube):  # a spline tube: each cell by its own segment's form (verify.pieces)
            if self.width is not None:
                build = lambda tt, lo, up: [lo, ca.jacobian(lo, tt)]  # noqa: E731
            else:
                build = lambda tt, lo, up: [lo, up, ca.jacobian(lo, tt), ca.jacobian(up, tt)]  # noqa: E731
            self.pieces = PieceIntervals(tube, build, "tube_box")
        elif self.width is not None:
            self.box = IntervalFunction(ca.Function("tube_box", [t, z], [lo, dlo]))
        else:
            dup = ca.jacobian(up, t) + (ca.jtimes(up, z, zdot) if tube.nz else 0)
            self.box = IntervalFunction(ca.Function("tube_box", [t, z], [lo, up, dlo, dup]))

    def _box(self, t_box, z_box):
        if self.pieces is not None:
            return self.pieces(t_box[0], t_box[1])
        return self.box(t_box, z_box)

    def _boxes(self, t_box, z_box):
        """Enclosures (lo, up, dlo, dup) of γ_L, γ_U and their time derivatives over the boxes."""
        if self.width is None:
            return self._box(t_box, z_box)
        lo, dlo = self._box(t_box, z_box)
        return lo, widen(lo[0] + self.width, lo[1] + self.width), dlo, dlo

    def z_at(self, ts: np.ndarray) -> np.ndarray:
        """z at the sorted times ``ts`` (nz, N), integrated from z(0)."""
        return z_at(self.tube, ts)

    def evaluate(self, a: np.ndarray, b: np.ndarray):
        """Enclosures over the cells [a, b] and exact values at their midpoints.

        Returns (lo_box, up_box, dlo_box, mid_lo, mid_up, mid_dd, ok) where ``*_box`` are (lo, hi)
        pairs of shape (n, N), ``mid_*`` (n, N), and ``ok`` (N,) is False for cells whose Picard
        iteration did not close (their enclosures are the whole line).
        """
        m = 0.5 * (a + b)
        N = a.size
        t_box = (a, b)  # the cell ends are exact floats: the cell itself needs no widening
        z_box, z_mid, ok = z_enclosures(self.tube, self.rhs, a, b)
        lo_n, up_n, dlo, dup = self._boxes(t_box, z_box)
        mid_lo, mid_up, mid_dd = (np.asarray(v.full()) for v in self.point.map(N)(m[None, :], z_mid))
        if not self.tube.nz:  # mean-value form, intersected with the natural extension
            # The midpoint values are enclosed too (a floating-point evaluation of a long
            # expression can be off by more than a few ulps), then the increments added.
            at_lo, at_up, _, _ = self._boxes((m, m), z_box)
            lo_n = intersect(lo_n, mean_value(at_lo, dlo, a, b))
            up_n = intersect(up_n, mean_value(at_up, dup, a, b))
        return lo_n, up_n, dlo, mid_lo, mid_up, mid_dd, ok


# --- the cell enclosures shared with the tube kinematics (verify/kinematics.py) -------------------


def z_at(tube: Tube, ts: np.ndarray) -> np.ndarray:
    """The tube ODE's state z at the sorted times ``ts`` (nz, N), integrated from z(0)."""
    if not tube.nz:
        return np.zeros((0, ts.size))
    grid = np.concatenate([[0.0], ts]) if ts[0] > 0 else ts
    return tube.integrate_z(grid).T[:, -ts.size :]


def z_enclosures(tube: Tube, rhs: IntervalFunction | None, a: np.ndarray, b: np.ndarray):
    """Picard enclosures Z ⊇ z([a, b]) of the tube ODE over the cells, and z at their midpoints.

    z(a) comes from CVODES and is widened by :data:`Z_TOLERANCE`; the iteration
    Z ← z(a) + [0, h] · ż([a, b], Z) starts from the hull of z at a, the midpoint and b.
    Returns (z_box, z_mid, ok): ``ok`` (N,) is False where the iteration did not close (the
    enclosure is the whole line there). Tubes without ODE state get empty boxes, all ok.
    """
    N = a.size
    m = 0.5 * (a + b)
    if not tube.nz:
        empty = np.zeros((0, N))
        return (empty, empty), empty, np.ones(N, dtype=bool)
    times = np.unique(np.concatenate([a, m, b]))
    zs = z_at(tube, times)
    za, zm, zb = (zs[:, np.searchsorted(times, x)] for x in (a, m, b))
    pad_a = Z_TOLERANCE * (1 + np.abs(za))
    za_box = widen(za - pad_a, za + pad_a)
    guess = hull(hull(za_box, (zm, zm)), (zb, zb))
    pad = Z_TOLERANCE * (1 + np.abs(guess[0]))
    z_box, ok = picard(rhs, a, b, za_box, (guess[0] - pad, guess[1] + pad), iterations=_PICARD_ITERATIONS)
    return z_box, zm, ok


def mean_value(at_mid, slope, a: np.ndarray, b: np.ndarray):
    """Mean-value form over [a, b]: the enclosure of the value at m = (a + b)/2 (as computed)
    plus slope · [-r, r], r ≥ max(m - a, b - m) rounded up."""
    m = 0.5 * (a + b)
    r = np.maximum(m - a, b - m) * (1.0 + 1e-15)
    inc = mul_rows(slope, (-r, r))
    return widen(at_mid[0] + inc[0], at_mid[1] + inc[1])


def intersect(x, y):
    """The intersection of two enclosures of one quantity (both hold, so does their overlap)."""
    return np.maximum(x[0], y[0]), np.minimum(x[1], y[1])


@dataclass
class _Tally:
    """Running verdict of one time condition over the cells decided so far."""

    margin: float = np.inf
    at_time: float = np.nan
    bound: float = np.inf
    violated: bool = False
    window: tuple[float, float] | None = None
    where: str = ""

    def sample(self, values: np.ndarray, times: np.ndarray, labels=None) -> None:
        if values.size == 0:
            return
        k = int(np.argmin(values))
        if values[k] < self.margin:
            self.margin, self.at_time = float(values[k]), float(times[k])
            if labels is not None:
                self.where = labels[k]
        if np.any(values <= 0):
            self.violated = True

    def proven(self, bounds: np.ndarray) -> None:
        if bounds.size:
            self.bound = min(self.bound, float(bounds.min()))

    def leave_undecided(self, a: np.ndarray, b: np.ndarray) -> None:
        if a.size:
            lo, hi = float(a.min()), float(b.max())
            self.window = (
                (lo, hi) if self.window is None else (min(lo, self.window[0]), max(hi, self.window[1]))
            )


class _Checks:
    """The time conditions as functions of cell enclosures: proven margins and midpoint margins."""

    def __init__(self, tube: Tube, system: ControlAffineSystem):
        spec = tube.plan.spec
        self.obstacles = spec.unsafe
        self.rlo = np.array(system.region[0], dtype=float)[:, None]
        self.rhi = np.array(system.region[1], dtype=float)[:, None]

    def avoidance(self, lo, up, a, b):
        """Per obstacle: a lower bound over the cell [a, b] of the tube box's distance to it, (n_obs, N).

        The tube box of a cell is [min γ_L, max γ_U]; the obstacle is enclosed over the cell's
        times (:meth:`stt_sym.task.obstacles.Obstacle.separation`: box–box in the best dimension,
        box–ball by Euclidean distance).
        """
        return self._separations(lo[0].T, up[1].T, a, b)

    def avoidance_point(self, lo, up, t):
        return self._separations(lo.T, up.T, t, t)

    def _separations(self, blo, bhi, a, b):
        out = np.empty((len(self.obstacles), blo.shape[0]))
        with np.errstate(invalid="ignore"):
            for j, u in enumerate(self.obstacles):
                out[j] = u.separation(blo, bhi, a, b)
        return np.where(np.isnan(out), -np.inf, out)

    def width(self, lo, up):
        return (up[0] - lo[1]).min(axis=0)

    def region(self, lo, up):
        with np.errstate(invalid="ignore"):
            m = np.minimum(lo[0] - self.rlo, self.rhi - up[1])
        return np.where(np.isnan(m), np.inf, m).min(axis=0)


def certify(
    tube: Tube,
    *,
    system: ControlAffineSystem | None = None,
    samples: int = 257,
    max_samples: int = 200_000,
) -> Certificate:
    """Check Theorem 1 (i)–(iv), Lemma 1 and the model's region on a tube over [0, t_c].

    Parameters
    ----------
    tube : Tube
    system : ControlAffineSystem, optional
        The model whose region (Assumption 2) the tube must stay in (default: the plan's system).
    samples : int
        Initial number of cell edges (uniform over [0, t_c], plus the tube's feature times).
    max_samples : int
        Budget: the total number of cells evaluated before the remaining ones are declared
        undecided.
    """
    spec = tube.plan.spec
    system = system or tube.plan.system
    enc = _Enclosures(tube)
    try:
        return _certify(tube, spec, system, enc, samples, max_samples)
    except RuntimeError as exc:  # the tube ODE could not be integrated: nothing is proven
        return _failed(tube, system, str(exc).splitlines()[0])


def _failed(tube: Tube, system: ControlAffineSystem, why: str) -> Certificate:
    nan = (np.nan,) * tube.n
    conds = tuple(
        Condition(name, desc, np.nan, np.nan, False, why, "undecided")
        for name, desc in (
            ("(i)", "Γ(0) ⊂ S"),
            ("(ii)", "Γ(t_c) ⊂ T"),
            ("(iii)", "Γ(t) ∩ U = ∅ on [0, t_c]"),
            ("(iv)", "γ_L < γ_U"),
            ("Lemma 1", "γ, γ̇ continuous and bounded (γ̈ finite)"),
            ("model", f"Γ(t) inside the region of {system.name!r}"),
        )
    )
    return Certificate(tube.label, conds, 0, nan, nan, nan, {"intersected": {}, "error": why})


def _certify(tube, spec, system, enc, samples, max_samples) -> Certificate:
    t_c = spec.t_c
    checks = _Checks(tube, system)
    edges = np.unique(np.concatenate([np.linspace(0.0, t_c, max(int(samples), 2)), tube.feature_times()]))
    a, b = edges[:-1], edges[1:]
    tallies = {"(iii)": _Tally(), "(iv)": _Tally(), "model": _Tally()}
    per_obstacle = [_Tally() for _ in spec.unsafe]
    n = tube.n
    dmax, ddmax = np.zeros(n), np.zeros(n)
    cells = 0
    # The smallest cell on which t still has distinct floating-point values to split.
    h_min = 64 * np.spacing(max(t_c, 1.0))
    while a.size:
        cells += a.size
        lo, up, dlo, mlo, mup, mdd, ok = enc.evaluate(a, b)
        mid = 0.5 * (a + b)
        ddmax = np.maximum(ddmax, np.abs(mdd).max(axis=1))
        undecided = ~ok
        # (iii): proven clear when some dimension separates over the whole cell.
        if per_obstacle:
            proven = checks.avoidance(lo, up, a, b)
            at_mid = checks.avoidance_point(mlo, mup, mid)
            for j, tal in enumerate(per_obstacle):
                tal.sample(at_mid[j], mid)
                clear = ok & (proven[j] > 0)
                tal.proven(proven[j][clear])
                undecided |= ~clear & (at_mid[j] > 0)
        for name, fn in (("(iv)", checks.width), ("model", checks.region)):
            tal = tallies[name]
            proven = fn(lo, up)
            at_mid = fn((mlo, mlo), (mup, mup))
            tal.sample(at_mid, mid)
            clear = ok & (proven > 0)
            tal.proven(proven[clear])
            undecided |= ~clear & (at_mid > 0)
        decided = ~undecided
        with np.errstate(invalid="ignore"):
            bound = np.maximum(np.abs(dlo[0]), np.abs(dlo[1]))
        bound = np.where(np.isnan(bound), np.inf, bound)
        if decided.any():
            dmax = np.maximum(dmax, bound[:, decided].max(axis=1))
        if not undecided.any():
            break
        ua, ub = a[undecided], b[undecided]
        small = (ub - ua) <= h_min * SPLIT
        over_budget = cells + SPLIT * int((~small).sum()) > max_samples
        if over_budget or small.all():
            for tal in [*per_obstacle, *tallies.values()]:
                tal.leave_undecided(ua, ub)
            dmax = np.maximum(dmax, bound[:, undecided].max(axis=1))
            break
        for tal in [*per_obstacle, *tallies.values()]:
            tal.leave_undecided(ua[small], ub[small])
        if small.any():
            dmax = np.maximum(dmax, bound[:, undecided][:, small].max(axis=1))
        ua, ub = ua[~small], ub[~small]
        frac = np.linspace(0.0, 1.0, SPLIT + 1)
        pts = ua[:, None] + (ub - ua)[:, None] * frac[None, :]
        pts[:, -1] = ub
        a, b = pts[:, :-1].ravel(), pts[:, 1:].ravel()

    conds = []
    z_ends = enc.z_at(np.array([0.0, t_c]))
    lo_ends, up_ends, _ = (np.asarray(v.full()) for v in enc.point.map(2)(np.array([[0.0, t_c]]), z_ends))
    m0, i0 = _box_margin(lo_ends[:, 0], up_ends[:, 0], spec.initial.lo_array, spec.initial.hi_array)
    conds.append(Condition("(i)", "Γ(0) ⊂ S", m0, 0.0, m0 >= 0, f"dimension x{i0 + 1}"))
    m1, i1 = _box_margin(lo_ends[:, 1], up_ends[:, 1], spec.target.lo_array, spec.target.hi_array)
    conds.append(Condition("(ii)", "Γ(t_c) ⊂ T", m1, t_c, m1 >= 0, f"dimension x{i1 + 1}"))
    _stay_phase(spec, tube.plan.t_end, lo_ends[:, 1], up_ends[:, 1], per_obstacle)
    conds.append(_avoidance_condition(per_obstacle, spec.has_moving_obstacles))
    conds.append(_time_condition("(iv)", "γ_L < γ_U", tallies["(iv)"]))
    finite = bool(np.all(np.isfinite(dmax)))
    conds.append(
        Condition(
            "Lemma 1",
            "γ, γ̇ continuous and bounded (γ̈ finite)",
            0.0 if finite else -np.inf,
            np.nan,
            finite,
            f"max|γ̇| ≤ {dmax.max():.4g} (proven), max|γ̈| = {ddmax.max():.4g} (sampled)",
            status="holds" if finite else "undecided",
        )
    )
    conds.append(_time_condition("model", f"Γ(t) inside the region of {system.name!r}", tallies["model"]))
    drift = lo_ends[:, 1] - np.array(tube.plan.t_lo)
    hit = {f"U{j + 1}": (tal.margin, tal.at_time) for j, tal in enumerate(per_obstacle) if tal.violated}
    return Certificate(
        tube.label,
        tuple(conds),
        cells,
        tuple(dmax.tolist()),
        tuple(ddmax.tolist()),
        tuple(drift.tolist()),
        {"intersected": hit},
    )


#: Cells of the stay phase [t_c, t_end] on which a moving obstacle is enclosed (plus its path times).
STAY_CELLS = 512


def _stay_phase(spec, t_end: float, lo, up, per_obstacle: list[_Tally]) -> None:
    """After t_c the tube is Γ(t_c); a moving obstacle must keep off it until the run's end.

    Each moving obstacle is enclosed on STAY_CELLS cells of [t_c, simulation.horizon · t_c], cut
    also at its path times, and separated from the box Γ(t_c) like a cell of [0, t_c]; a static
    obstacle keeps off Γ(t_c) if it does at t_c.
    """
    t_c = spec.t_c
    t_end = max(t_end, t_c)  # the run's end (the plan's horizon × t_c), at least t_c
    for u, tal in zip(spec.unsafe, per_obstacle):
        if not u.moving or t_end <= t_c:
            continue
        cuts = u.motion_times()
        edges = np.unique(np.r_[np.linspace(t_c, t_end, STAY_CELLS + 1), cuts[(cuts > t_c) & (cuts < t_end)]])
        a, b = edges[:-1], edges[1:]
        box_lo, box_hi = np.tile(lo, (a.size, 1)), np.tile(up, (a.size, 1))
        with np.errstate(invalid="ignore"):
            sep = u.separation(box_lo, box_hi, a, b)
            at_start = u.separation(box_lo, box_hi, a, a)  # exact at a time: the margin
        sep = np.where(np.isnan(sep), -np.inf, sep)
        tal.sample(np.where(np.isnan(at_start), -np.inf, at_start), a)
        clear = sep > 0
        tal.proven(sep[clear])
        tal.leave_undecided(a[~clear], b[~clear])


def _time_condition(name: str, description: str, tal: _Tally, detail: str = "") -> Condition:
    if tal.violated:
        status = "violated"
    elif tal.window is not None:
        status = "undecided"
    else:
        status = "holds"
    margin = tal.margin if np.isfinite(tal.margin) else np.inf
    bound = tal.bound if status == "holds" else np.nan
    if status == "holds" and np.isfinite(bound):
        detail = (detail + "; " if detail else "") + f"proven ≥ {bound:.4g}"
    return Condition(
        name, description, margin, tal.at_time, status == "holds", detail, status, bound, tal.window
    )


def _avoidance_condition(per_obstacle: list[_Tally], moving: bool = False) -> Condition:
    desc = "Γ(t) ∩ U = ∅ on [0, t_c]" + (" and after (moving U)" if moving else "")
    if not per_obstacle:
        return Condition("(iii)", desc, np.inf, np.nan, True, "no obstacles")
    worst = min(range(len(per_obstacle)), key=lambda j: per_obstacle[j].margin)
    hit = [f"U{j + 1}" for j, tal in enumerate(per_obstacle) if tal.violated]
    open_ = [j for j, tal in enumerate(per_obstacle) if tal.window is not None and not tal.violated]
    merged = _Tally(
        margin=per_obstacle[worst].margin,
        at_time=per_obstacle[worst].at_time,
        bound=min(tal.bound for tal in per_obstacle),
        violated=bool(hit),
    )
    for j in open_:
        merged.leave_undecided(np.array([per_obstacle[j].window[0]]), np.array([per_obstacle[j].window[1]]))
    if hit:
        detail = f"intersects {', '.join(hit)}; worst U{worst + 1}"
    elif open_:
        detail = f"{', '.join(f'U{j + 1}' for j in open_)}: undecided"
    else:
        detail = f"closest U{worst + 1}"
    return _time_condition("(iii)", desc, merged, detail)
