"""Minimum-effort tube: an optimised C² cubic spline centre with a spline half-width of its own.

    Γ(t) = Π_i [c_i(t) - r_i(t), c_i(t) + r_i(t)],   r_min ≤ r_i(t) ≤ r_max

c and r are uniform cubic B-splines on the same K segments of [0, t_c] (knots τ_i = i t_c / K),
with control points Q and R, held at their last values after t_c. ``tube.width = "constant"``
fixes R = w/2 (w = 2 min(d_S, d_T), paper eq. (gamma_add)); ``"variable"`` (and ``"auto"``, the
default, except for a sampled-data design, :meth:`stt_sym.task.spec.Spec.for_sampled_design`) lets r
be wide where the space allows and narrow at the obstacles' corners, down to
``tube.min_half_width``. As an expression, every knot interval's cubics are evaluated by Horner's
rule in their own local time and a chain of ``if_else`` on t selects the value of the interval t
lies in. The last three control points are equal, so ċ = c̈ = ṙ = r̈ = 0 at t_c and c, r are C² on
the whole real line. The expression is elementary (+, *, comparisons, if_else), so the control
law, the certifier and the derivatives use it as they use every other tube. The exported
controller evaluates the same numbers segment by segment (:meth:`OptimalTube.pieces`): the
segment of t is looked up and only its cubics are evaluated, with the coefficients read from a
table.

Synthesis (see docs/design.md, "minimum-effort tube"):

* **Route.** For a fixed arrival time, ∫₀^{t_c}‖ċ‖² ≥ ℓ²/t_c for a centre path of length ℓ, with
  equality at constant speed, so the cheapest route is the shortest path of the *centre* of the
  narrowest tube from x0 to the box of its admissible final centres [T̂lo + r_min, T̂hi - r_min]
  around the obstacles inflated by r_min + d_U. In the position plane (omni: x1, x2; any 2-D
  model; an n-D task whose obstacles are all unbounded outside two dimensions) that path is
  exact, from the visibility graph of :mod:`stt_sym.plan.bounds`; otherwise, and as a fallback,
  the routes come from the planner's certified closed-form tubes (one per forced side of every
  detoured obstacle).
* **Program.** The route, traversed at constant speed with r = r_min, is the initial guess of a
  convex QP over (Q, R), solved through CasADi's ``conic`` interface by HiGHS (active set: the
  linear constraints hold to rounding; the QP is assembled as matrices, so building it costs next
  to nothing): minimise

      ∫‖ċ‖² + β ∫‖ṙ‖² + λ ∫(‖c̈‖² + ‖r̈‖²) - μ ∫ Σ_i r_i

  (exact quadratic and linear forms of (Q, R); λ = 10⁻² h², h = t_c/K, a smoothness term small
  against the effort; β = 0.1: a width that changes costs the law, since ṙ enters the
  certificates' lumped disturbance; μ = α E_ref / (t_c Σ_i (r_max,i - r_min,i)), α =
  ``tube.width_reward``, E_ref = max(dist(x0, T)², ‖w/2‖²)/t_c) subject to
  c(0) = x0 and r(0) ≤ d_S (so Γ(0) ⊂ Ŝ ⊂ S), Q_K - R_K ≥ T̂lo and Q_K + R_K ≤ T̂hi (so Γ(t) ⊂ T̂ ⊂ T
  for t ≥ t_c), r_min ≤ R_p ≤ r_max, |Q_{p+1} - Q_p| ≤ v_max h (so |ċ_i| ≤ v_max,
  ``tube.max_speed``), |R_{p+1} - R_p| ≤ ρ h (so |ṙ_i| ≤ ρ, ``tube.max_width_rate``), Q_p ± R_p
  inside the model's region, and, for every segment i and obstacle j, one *separating*
  half-space on all four points (Q_p, R_p), p = i..i+3, of the segment: Q_k + R_k ≤ Ulo_k - d_U
  (below U in dimension k), Q_k - R_k ≥ Uhi_k + d_U (above), or for a ball a tangent plane
  ν·Q - Σ_i |ν_i| R_i ≥ b (the support function of the tube's box). c ± r is the B-spline with
  control points Q ± R, and ν·c - Σ|ν_i| r_i is one with control points ν·Q_p - Σ|ν_i| R_p,i: by
  the convex-hull property of B-splines the segment then lies in that half-space for every t in
  the segment, not only at sample times, so the tube keeps d_U from every obstacle in continuous
  time. Comparing with the tube r = r_min of the same separating choice, the reward can raise the
  centre's effort by at most α E_ref over the least effort of a tube of half-width ≥ r_min.
* **Re-timing.** The separating (dimension, side) of every (segment, obstacle) is the one with the
  largest clearance of the current solution; after each solve it is re-chosen and the QP solved
  again until the choice is stable. The current solution stays feasible for the new choice, so the
  objective never increases, and the times at which the tube passes each obstacle move freely.
* **Certification.** The route search above this layer (:func:`stt_sym.synthesis.routes.optimal_tube`)
  certifies every candidate with :func:`stt_sym.verify.certify.certify`, keeps the cheapest certified
  one, and raises :class:`PlanError`, naming the obstacles, when none is.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import cached_property

import casadi as ca
import numpy as np
import scipy.sparse as sp

from stt_sym.memo import memo
from stt_sym.plan.bounds import shortest_path_to_box
from stt_sym.plan.detours import Plan
from stt_sym.task.options import TubeOptions
from stt_sym.tubes.base import Pieces, Tube

__all__ = [
    "CentreSpline",
    "OptimalTube",
    "centre_effort_floor",
    "fit_centre",
    "half_width_bounds",
    "required_speed",
    "route_guess",
    "shortest_route",
]

#: Uniform cubic B-spline basis: segment value = [1, s, s², s³] @ _M @ Q[i:i+4], s ∈ [0, 1].
_M = np.array([[1, 4, 1, 0], [-3, 0, 3, 0], [3, -6, 3, 0], [-1, 3, -3, 1]], dtype=float) / 6.0
#: ∫₀¹ b'(s) b'(s)ᵀ ds and ∫₀¹ b''(s) b''(s)ᵀ ds for the monomials b = [1, s, s², s³].
_G1 = np.array([[j * k / (j + k - 1) if j and k else 0.0 for k in range(4)] for j in range(4)])
_G2 = np.array(
    [
        [j * (j - 1) * k * (k - 1) / (j + k - 3) if j > 1 and k > 1 else 0.0 for k in range(4)]
        for j in range(4)
    ]
)
#: Weight of ∫‖c̈‖² relative to ∫‖ċ‖², in units of h² (module docstring).
_SMOOTH_WEIGHT = 1e-2
#: Re-timing rounds at most (each round can only lower the effort; the choice settles in a few).
_MAX_ROUNDS = 8


@dataclass(frozen=True, eq=False)
class CentreSpline:
    """A solved tube: control points ``points`` Q (K+3, n) of the centre and ``radii`` R (K+3, n)
    of the half-width, both uniform cubic B-splines on [0, t_c] on the same knots.

    ``effort`` is ∫₀^{t_c}‖ċ‖² of the centre (the nominal effort of a perfectly tracking run),
    ``route`` names where the initial guess came from, ``rounds`` the QP solves, ``status`` the QP
    solver's last return status. Compared by identity (it holds arrays).
    """

    points: np.ndarray = field(repr=False)
    radii: np.ndarray = field(repr=False)
    t_c: float
    effort: float
    route: str
    rounds: int
    status: str

    @property
    def segments(self) -> int:
        return self.points.shape[0] - 3

    @property
    def knots(self) -> np.ndarray:
        return np.linspace(0.0, self.t_c, self.segments + 1)

    @property
    def stacked(self) -> np.ndarray:
        """[Q | R] (K+3, 2n): the centre's and the half-width's control points side by side."""
        return np.hstack([self.points, self.radii])

    def coefficients(self, which: str = "centre") -> np.ndarray:
        """Per-segment monomial coefficients in s = (t - τ_i)/h, shape (K, 4, n) (``which``:
        "centre", "half-width" or "both", the latter (K, 4, 2n) as :attr:`stacked`)."""
        P = {"centre": self.points, "half-width": self.radii, "both": None}[which]
        P = self.stacked if P is None else P
        return np.stack([_M @ P[i : i + 4] for i in range(self.segments)])

    def evaluate(self, t: np.ndarray, derivative: int = 0, which: str = "centre") -> np.ndarray:
        """c(t) (or r(t), ``which="half-width"``), or a first/second derivative, with NumPy, shape
        (N, n); held after t_c."""
        t = np.asarray(t, dtype=float)
        K, h = self.segments, self.t_c / self.segments
        i = np.clip(np.floor(t / h).astype(int), 0, K - 1)
        s = np.clip(t / h - i, None, 1.0)
        s = np.where(t >= self.t_c, 1.0, s)
        A = self.coefficients(which)[i]  # (N, 4, n)
        if derivative == 0:
            b = np.stack([np.ones_like(s), s, s**2, s**3], axis=1)
        elif derivative == 1:
            b = np.stack([0 * s, np.ones_like(s), 2 * s, 3 * s**2], axis=1) / h
        else:
            b = np.stack([0 * s, 0 * s, 2 * np.ones_like(s), 6 * s], axis=1) / h**2
        out = np.einsum("nk,nkd->nd", b, A)
        if derivative:
            out[t >= self.t_c] = 0.0
        return out

    @property
    def half_width_range(self) -> tuple[np.ndarray, np.ndarray]:
        """(min, max) over the control points R per dimension: bounds of r(t) for every t."""
        return self.radii.min(axis=0), self.radii.max(axis=0)


class OptimalTube(Tube):
    """Tube Γ(t) = Π_i [c_i(t) - r_i(t), c_i(t) + r_i(t)] of an optimised spline centre and
    half-width (module docstring).

    Build it with :func:`stt_sym.synthesis.routes.optimal_tube` (route search, QP, certification);
    the constructor only turns a solved :class:`CentreSpline` into CasADi expressions.
    """

    kind = "optimal"

    def __init__(
        self, plan: Plan, centre: CentreSpline, certificate=None, options: TubeOptions | None = None
    ):
        super().__init__(plan)
        self.centre = centre
        self.certificate = certificate
        #: The tube options it was synthesised with (default: its plan's spec's).
        self.options = options if options is not None else TubeOptions.of(plan.spec)
        self._built: list = []

    def _key_parts(self) -> tuple:
        c = self.centre  # the solved spline is the tube (its certificate is derived from it)
        return (c.points.shape, c.points.tobytes(), c.radii.tobytes(), float(c.t_c))

    @property
    def t_rest(self) -> float:
        return self.t_c

    def describe(self) -> str:
        """One line on the solved tube (used by ``stt-sym check``)."""
        c = self.centre
        lo, hi = c.half_width_range
        if np.array_equal(lo, hi):
            width = f"half-width r = {np.array2string(lo, precision=4)}"
        else:
            lo, hi = (np.array2string(v, precision=4) for v in (lo, hi))
            width = f"half-width r(t) from {lo} to {hi}"
        return (
            f"optimal tube: {c.segments} cubic segments (C², knots every {c.t_c / c.segments:.4g} s), route "
            f"from the {c.route}, {c.rounds} QP solve(s) ({c.status}), centre effort ∫‖ċ‖² = {c.effort:.4g}, "
            + width
        )

    def feature_times(self) -> np.ndarray:
        return self.centre.knots

    _share_graph = False  # the centre is built once per time symbol (_centre_expr)

    def _centre_expr(self, t):
        """(c(t), r(t)) as (n, 1) expressions; built once per time symbol (γ_L and γ_U share them)."""
        for sym, expr in self._built:
            if ca.is_equal(sym, t):
                return expr
        expr = self._build_centre(t)
        self._built.append((t, expr))
        return expr

    @cached_property
    def _moving(self) -> list[int]:
        """Columns of [Q | R] (:attr:`CentreSpline.stacked`) whose control points are not all equal:
        the centre's and the half-width's dimensions that vary (the others are constants)."""
        P = self.centre.stacked
        return [d for d in range(P.shape[1]) if np.any(P[:, d] != P[0, d])]

    @cached_property
    def _local_coefficients(self) -> np.ndarray:
        """Per-segment coefficients in the local time u = t - τ_i of the moving columns, (K, 4, m).

        In u rather than s = u/h: a product of constants such as (s = u/h) · a_3 would be folded
        into one constant when the expression is built, so the table form of :meth:`pieces`, whose
        coefficients are symbols, could not perform the same operations.
        """
        c = self.centre
        h = c.t_c / c.segments
        scale = (1.0 / h) ** np.arange(4)
        return c.coefficients("both")[:, :, self._moving] * scale[None, :, None]

    def _segment(self, t, knot, coef):
        """A segment's cubics in the moving columns by Horner's rule in u = t - knot.

        ``coef``: the four coefficient vectors, numbers (the chain) or symbols (the table form of
        :meth:`pieces`, which so performs the same operations in the same order).
        """
        u = t - knot
        return coef[0] + u * (coef[1] + u * (coef[2] + u * coef[3]))

    def _numeric_segment(self, t, i: int):
        return self._segment(t, self.centre.knots[i], [ca.DM(a) for a in self._local_coefficients[i]])

    def _entries(self, moving_values):
        """(c, r) as (n, 1) expressions: constants where the centre or the half-width does not vary."""
        P = self.centre.stacked
        entries = [ca.SX(P[0, d]) for d in range(P.shape[1])]
        for m, d in enumerate(self._moving):
            entries[d] = moving_values[m]
        return ca.vertcat(*entries[: self.n]), ca.vertcat(*entries[self.n :])

    def _build_centre(self, t):
        # One cubic per knot interval, each in its own local time u_i = t - τ_i, selected by a
        # chain of comparisons. Selecting *values* (not coefficients) keeps interval enclosures
        # tight: on a time cell that straddles a knot the enclosure is the hull of the two
        # neighbouring pieces, which agree there (C²), instead of a mix of their coefficients.
        # A column with equal control points is the constant it is.
        c = self.centre
        knots = c.knots
        out = ca.DM(c.stacked[-1, self._moving])  # held after t_c (the last piece's value at u = h)
        for i in range(c.segments - 1, -1, -1):
            out = ca.if_else(t < knots[i + 1], self._numeric_segment(t, i), out)
        # Held before 0 too, at the first cubic's value at u = 0: an extrapolated half-width would
        # leave [r_min, r_max] (and overflow towards t = -inf, where c - r is inf - inf).
        out = ca.if_else(t < 0.0, ca.DM(self._local_coefficients[0, 0]), out)
        return self._entries(out)

    def _lower(self, t, z):
        c, r = self._centre_expr(t)
        return c - r

    def _upper(self, t, z):
        c, r = self._centre_expr(t)
        return c + r

    def pieces(self) -> Pieces | None:
        """One piece per segment, one for the hold before 0 and one for the hold after t_c (and
        for NaN), in one table form.

        The pieces are the intervals the ``if_else`` chain selects (t < 0, τ_i ≤ t < τ_{i+1},
        t ≥ t_c or NaN), looked up in O(1) since the knots are equally spaced. Every piece
        evaluates the one form: Horner's rule on (τ_i, b_0..b_3) read from a table, the operations
        of the chain's own piece, for the centre's and the half-width's moving columns alike. The
        holds evaluate a row of zero slopes at a fixed τ, so that value and time derivatives are the
        chain's constants: before 0 the row (0, b_0, 0, 0, 0) of the first segment's value b_0 at
        τ = 0, after t_c the row (t_c, [c(t_c), r(t_c)], 0, 0, 0) at τ = t_c, for a NaN t too. Constant
        coefficients that are exactly zero are folded away in the chain but not in the table;
        that changes nothing, since the local time u of a piece that is not held is finite.
        """
        c = self.centre
        moving = self._moving
        m = len(moving)
        if not m:
            return None
        K = c.segments
        coef = self._local_coefficients  # (K, 4, m)
        rows = np.zeros((K + 2, 1 + 4 * m))
        rows[1 : K + 1, 0] = c.knots[:K]
        rows[1 : K + 1, 1:] = coef.reshape(K, 4 * m)
        rows[0, 1 : 1 + m] = coef[0, 0]  # before 0: (0, b_0, 0, 0, 0), the held value, ∂/∂t = 0
        rows[K + 1, 0] = c.t_c
        rows[K + 1, 1 : 1 + m] = c.stacked[-1, moving]
        hold = np.full(K + 2, np.nan)
        hold[0], hold[K + 1] = 0.0, c.t_c

        def bounds(values):
            centre, r = self._entries(values)
            return centre - r, centre + r

        def table(t, p):
            return bounds(self._segment(t, p[0], [p[1 + k * m : 1 + (k + 1) * m] for k in range(4)]))

        return Pieces(c.knots.copy(), (table,), np.zeros(K + 2, dtype=int), rows, hold)


# --- synthesis ---------------------------------------------------------------------------------

#: Relative shrink of r = w/2. With x0 near a side of S, r = d_S and Γ(0) touches ∂S; the guard
#: keeps Γ(0) ⊂ S through the rounding of c(0) = x0 (the QP meets it to rounding, not exactly).
_WIDTH_GUARD = 1e-9
#: Weight β of ∫‖ṙ‖² relative to ∫‖ċ‖² (module docstring): a width that changes costs the law
#: (ṙ enters the certificates' lumped disturbance), so it changes slowly where nothing forces it.
_RATE_WEIGHT = 0.1


def half_width(width) -> np.ndarray:
    """The constant tube's half-width r = (1 - 10⁻⁹) w/2 of the tube width w = 2 min(d_S, d_T)
    (a plan's ``width``), as every tube's."""
    return 0.5 * np.asarray(width, dtype=float) * (1.0 - _WIDTH_GUARD)


def half_width_bounds(plan: Plan, options: TubeOptions | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(r_min, r_max) the program keeps r(t) in: the half-width range of the tube ``options``
    (default: the plan's spec's) on the plan's width and cap, with r_min at most the guarded w/2
    (:func:`half_width`); both equal it for ``width = "constant"``."""
    options = options if options is not None else TubeOptions.of(plan.spec)
    lo, hi = options.half_width_range(plan.width, plan.options.max_half_width)
    lo = np.minimum(lo, half_width(plan.width))
    if options.width == "constant":
        return lo, lo.copy()
    return lo, np.maximum(hi, lo)


def _sparse_dm(M) -> ca.DM:
    M = sp.csc_matrix(M)
    M.sort_indices()
    return ca.DM(ca.Sparsity(M.shape[0], M.shape[1], M.indptr.tolist(), M.indices.tolist()), M.data)


@dataclass(frozen=True)
class _Structure:
    """The QP's matrices for a segment length h: Hessian, the effort's quadratic form, the
    integral of Σ_i r_i (a linear form), the fixed rows and the sparsity of the obstacle rows (one
    row per (segment, obstacle, control point), 2n entries)."""

    H: ca.DM
    H_effort: np.ndarray
    width_integral: np.ndarray
    fixed_rows: sp.csr_matrix
    obs_rows: np.ndarray
    obs_cols: np.ndarray
    solver: ca.Function
    a_sparsity: ca.Sparsity


@dataclass(frozen=True)
class _Pattern:
    """What depends only on the integers (n, K, m): the Hessian's parts before scaling by h, the
    constraint rows, their sparsity and the QP solver built on it."""

    H1: np.ndarray  # ∫‖ċ‖² = xᵀ H1 x / h
    H1r: np.ndarray  # ∫‖ṙ‖² = xᵀ H1r x / h
    H2: np.ndarray  # the smoothing term ∫‖c̈‖² + ‖r̈‖² = xᵀ H2 x / h³
    w1: np.ndarray  # ∫₀^{t_c} Σ_i r_i = h w1 · x
    h_sparsity: ca.Sparsity
    fixed_rows: sp.csr_matrix
    obs_rows: np.ndarray
    obs_cols: np.ndarray
    solver: ca.Function
    a_sparsity: ca.Sparsity


def _pattern(n: int, K: int, m: int, extra: tuple[bool, bool] = (False, False)) -> _Pattern:
    """Build (once per n, K, m; bounded cache) the parts of the QP that do not depend on h.

    Variables x = (Q_0, R_0, Q_1, R_1, …, Q_K, R_K) (x[2 n p + d] = Q_{p,d}, x[2 n p + n + d] =
    R_{p,d}); Q_{K+1} = Q_{K+2} = Q_K and likewise R. Fixed rows, in order: c(0) (n), r(0) (n),
    Q_{p+1} - Q_p (n K), R_{p+1} - R_p (n K), Q_K - R_K and Q_K + R_K (2n), Q_p - R_p and
    Q_p + R_p for every p (2n (K+1)); ``extra`` (start velocity, acceleration) adds
    Q_2 - Q_0 (n: ċ(0) = (Q_2 - Q_0)/(2h)) and the second differences Q_p - 2 Q_{p+1} + Q_{p+2},
    p < K (n K: c̈ at the knots, times h²); then the obstacle rows.
    """
    extra = (bool(extra[0]), bool(extra[1]))
    return _STRUCTURES.get_or_make((int(n), int(K), int(m), extra), lambda: _new_pattern(n, K, m, extra))


def _new_pattern(n: int, K: int, m: int, extra: tuple[bool, bool] = (False, False)) -> _Pattern:
    sel = np.zeros((K + 3, K + 1))
    sel[np.arange(K + 3), np.minimum(np.arange(K + 3), K)] = 1.0
    G1 = np.zeros((K + 1, K + 1))
    G2 = np.zeros((K + 1, K + 1))
    w1 = np.zeros(K + 1)
    mean = np.array([1.0, 1 / 2, 1 / 3, 1 / 4])  # ∫₀¹ [1, s, s², s³] ds
    for i in range(K):
        C = _M @ sel[i : i + 4]  # monomial coefficients of segment i from the free points
        G1 += C.T @ _G1 @ C
        G2 += C.T @ _G2 @ C
        w1 += mean @ C
    eye, zero = np.eye(n), np.zeros((n, n))
    Pq, Pr = np.hstack([eye, zero]), np.hstack([zero, eye])  # Q_p, R_p out of point p's block
    Pm, Pp = np.hstack([eye, -eye]), np.hstack([eye, eye])  # Q_p - R_p, Q_p + R_p
    H1 = np.kron(G1, Pq.T @ Pq)
    H1r = np.kron(G1, Pr.T @ Pr)
    H2 = np.kron(G2, np.eye(2 * n))
    start = np.zeros((1, K + 1))
    start[0, :3] = np.array([1.0, 4.0, 1.0]) / 6.0  # c(0) = (Q_0 + 4 Q_1 + Q_2) / 6
    D = np.zeros((K, K + 1))
    D[np.arange(K), np.arange(K)] = -1.0
    D[np.arange(K), np.arange(K) + 1] = 1.0
    last = np.zeros((1, K + 1))
    last[0, K] = 1.0
    every = np.eye(K + 1)
    blocks = [
        np.kron(start, Pq),
        np.kron(start, Pr),
        np.kron(D, Pq),
        np.kron(D, Pr),
        np.kron(last, Pm),
        np.kron(last, Pp),
        np.kron(every, Pm),
        np.kron(every, Pp),
    ]
    if extra[0]:  # ċ(0) = (Q_2 - Q_0) / (2h)
        slope = np.zeros((1, K + 1))
        slope[0, 0], slope[0, 2] = -1.0, 1.0
        blocks.append(np.kron(slope, Pq))
    if extra[1]:  # h² c̈(τ_p) = Q_p - 2 Q_{p+1} + Q_{p+2} on the extended points (Q_{K+1} = Q_K)
        D2 = sel[:K] - 2.0 * sel[1 : K + 1] + sel[2 : K + 2]
        blocks.append(np.kron(D2, Pq))
    fixed = sp.csr_matrix(np.vstack(blocks))
    rows, cols = [], []
    r = fixed.shape[0]
    for i in range(K):
        for _j in range(m):
            for p in range(i, i + 4):
                q = min(p, K)
                rows.extend([r] * (2 * n))
                cols.extend(q * 2 * n + d for d in range(2 * n))
                r += 1
    rows, cols = np.array(rows, dtype=int), np.array(cols, dtype=int)
    N = 2 * n * (K + 1)
    pattern = sp.vstack(
        [
            fixed,
            sp.csr_matrix((np.ones(rows.size), (rows - fixed.shape[0], cols)), shape=(r - fixed.shape[0], N)),
        ]
    )
    a_sp = _sparse_dm(pattern).sparsity()
    h_sp = _sparse_dm(((H1 != 0) | (H1r != 0) | (H2 != 0)).astype(float)).sparsity()
    opts = {"error_on_fail": False, "highs": {"output_flag": False, "log_to_console": False}}
    tag = "".join("va"[i] for i in range(2) if extra[i])
    solver = ca.conic(f"optimal_tube_qp_{n}_{K}_{m}{tag}", "highs", {"h": h_sp, "a": a_sp}, opts)
    w1 = np.kron(w1, np.r_[np.zeros(n), np.ones(n)])  # on the R entries only
    return _Pattern(H1, H1r, H2, w1, h_sp, fixed, rows, cols, solver, a_sp)


def _structure(n: int, K: int, m: int, h: float, extra: tuple[bool, bool] = (False, False)) -> _Structure:
    """The QP of the module docstring in matrix form, for segments of length h (:func:`_pattern`)."""
    pat = _pattern(n, K, m, extra)
    lam = _SMOOTH_WEIGHT * h**2
    H_effort = pat.H1 / h  # ∫‖ċ‖² = xᵀ H_effort x
    H = 2.0 * (H_effort + _RATE_WEIGHT * pat.H1r / h + lam * pat.H2 / h**3)
    rows, cols = pat.h_sparsity.get_triplet()
    H_dm = ca.DM(pat.h_sparsity, H[np.array(rows), np.array(cols)])
    return _Structure(
        H_dm, H_effort, h * pat.w1, pat.fixed_rows, pat.obs_rows, pat.obs_cols, pat.solver, pat.a_sparsity
    )


#: QP patterns by (n, K, m).
_STRUCTURES = memo("qp-patterns", 32, "minimum-effort QP sparsity patterns and solvers by (n, K, m)")


@dataclass(frozen=True)
class _Problem:
    """Numbers of one task's QP (everything but the separating choice)."""

    n: int
    K: int
    h: float
    x0: np.ndarray
    r_min: np.ndarray  # bounds of every R_p
    r_max: np.ndarray
    r_start: np.ndarray  # r(0) ≤ d_S (guarded): Γ(0) ⊂ Ŝ with c(0) = x0
    t_lo: np.ndarray  # T̂: Q_K - R_K ≥ t_lo, Q_K + R_K ≤ t_hi
    t_hi: np.ndarray
    end_lo: np.ndarray  # admissible final centres of the narrowest tube (routes, required speed)
    end_hi: np.ndarray
    region_lo: np.ndarray  # the model's region, a rounding-size distance inside
    region_hi: np.ndarray
    v_max: float
    rate_max: float
    mu: float  # reward per unit of ∫ Σ_i r_i (module docstring)
    obstacles: tuple  # per obstacle a _Keepout: its per-segment sets inflated by d_U
    route_boxes: tuple  # (lo, hi, is a ball) of the static obstacles' boxes inflated by r_min + d_U
    a_max: float = np.inf  # |c̈_i| ≤ a_max (tube.max_accel)
    v_start: np.ndarray | None = None  # ċ(0) (tube.start_velocity), None: free

    @property
    def extra(self) -> tuple[bool, bool]:
        """Which optional rows the QP has: (ċ(0) fixed, |c̈| bounded) (:func:`_pattern`)."""
        return (self.v_start is not None, bool(np.isfinite(self.a_max)))


@dataclass(frozen=True, eq=False)
class _Keepout:
    """One obstacle as segment i's spline must avoid it over the segment's time window.

    ``lo``, ``hi`` (K, n): the box the obstacle sweeps over the window, inflated by d_U (its
    axis half-spaces); for a ball also ``clo``, ``chi`` (K, k): the box of its centre over the
    window, and ``reach`` = radius + d_U (its tangent half-space, module docstring).
    """

    lo: np.ndarray
    hi: np.ndarray
    clo: np.ndarray | None = None
    chi: np.ndarray | None = None
    reach: float = 0.0

    @property
    def ball(self) -> bool:
        return self.clo is not None


def _problem(plan: Plan, K: int, options: TubeOptions | None = None) -> _Problem:
    """The QP's numbers for K segments on ``plan`` with the tube ``options`` (default: the plan's
    spec's); the clearance d_U and the run's horizon are the plan's."""
    options = options if options is not None else TubeOptions.of(plan.spec)
    spec, system = plan.spec, plan.system
    r_min, r_max = half_width_bounds(plan, options)
    d_u = plan.options.d_u
    # Admissible final centres of the narrowest tube: |c - η| ≤ d_T - r_min (≥ 0, since r_min ≤ d_T).
    slack = np.maximum(spec.d_t - r_min, 0.0)
    end_lo, end_hi = spec.eta - slack, spec.eta + slack
    # The region is open: keep the tube a rounding-size distance inside it.
    lo = np.array(system.region[0], dtype=float)
    hi = np.array(system.region[1], dtype=float)
    with np.errstate(invalid="ignore"):
        lo = np.where(np.isfinite(lo), lo + 1e-9 * np.maximum(1.0, np.abs(lo)), -np.inf)
        hi = np.where(np.isfinite(hi), hi - 1e-9 * np.maximum(1.0, np.abs(hi)), np.inf)
    h = spec.t_c / K
    # Segment i spans [i h, (i+1) h]; the last one also holds the centre after t_c, to the run's end.
    a = np.arange(K) * h
    b = np.r_[np.arange(1, K) * h, max(plan.options.horizon, 1.0) * spec.t_c]
    keepouts = []
    for u in spec.unsafe:
        slo, shi = u.swept_box(a, b)
        inflated = (slo - d_u, shi + d_u)
        if u.is_box:
            keepouts.append(_Keepout(*inflated))
        else:
            dlo, dhi = u.displacement_range(a, b)
            c = np.array(u.center)
            keepouts.append(_Keepout(*inflated, c + dlo, c + dhi, u.radius + d_u))
    route_boxes = tuple(
        (lo - r_min - d_u, hi + r_min + d_u, not u.is_box)
        for u, (lo, hi) in zip(spec.unsafe, spec.obstacle_boxes)
        if not u.moving
    )
    # The width's reward μ: with R at its cap everywhere it would be α E_ref, E_ref the effort of
    # the straight line from x0 to T (at least that of one half-width), so it can buy at most
    # that much centre effort (module docstring).
    x0 = spec.x0_array
    room = float(np.sum(r_max - r_min))
    to_target = x0 - np.clip(x0, spec.target.lo_array, spec.target.hi_array)
    e_ref = max(float(np.sum(to_target**2)), float(np.sum((0.5 * spec.width) ** 2))) / spec.t_c
    mu = options.width_reward * e_ref / (spec.t_c * room) if room > 0 else 0.0
    return _Problem(
        spec.n,
        K,
        h,
        x0,
        r_min,
        r_max,
        np.maximum(spec.d_s * (1.0 - _WIDTH_GUARD), r_min),
        spec.eta - spec.d_t * (1.0 - _WIDTH_GUARD),  # guarded as r(0) ≤ d_S: met to rounding
        spec.eta + spec.d_t * (1.0 - _WIDTH_GUARD),
        end_lo,
        end_hi,
        lo,
        hi,
        options.max_speed,
        options.max_width_rate,
        mu,
        tuple(keepouts),
        route_boxes,
        options.max_accel,
        np.array(options.start_velocity, dtype=float) if options.start_velocity else None,
    )


def _choice(pr: _Problem, Q: np.ndarray, R: np.ndarray):
    """The best half-space per (segment, obstacle): (index (K, m), AQ, AR (K, m, n), b (K, m)).

    The candidates aQ·Q_p + aR·R_p ≤ b that keep segment i (control points p = i..i+3) off an
    obstacle: the axis half-spaces of its swept box (2n, in this order: below / above in each
    dimension, c_k + r_k ≤ lo_k or c_k - r_k ≥ hi_k; none on an unbounded side), and for a ball
    one tangent half-space whose normal ν points from the ball's centre box to the mean of the
    segment's control points (module docstring): ν·c - Σ|ν_i| r_i ≥ ν·m + Σ|ν_i| half_i + reach,
    the tube box's support function. Each candidate's clearance at (Q, R) is the minimum over the
    segment's four points of (b - aQ·Q_p - aR·R_p) / ‖aQ‖; the candidate of largest clearance is
    kept (the first maximum, so the choice is deterministic). Every segment at once (a reference
    one segment at a time is in the tests)."""
    K, m, n = pr.K, len(pr.obstacles), pr.n
    idx = np.zeros((K, m), dtype=int)
    AQ = np.zeros((K, m, n))
    AR = np.zeros((K, m, n))
    b = np.zeros((K, m))
    seg = np.lib.stride_tricks.sliding_window_view(Q[: K + 3], 4, axis=0).transpose(0, 2, 1)  # (K, 4, n)
    rad = np.lib.stride_tricks.sliding_window_view(R[: K + 3], 4, axis=0).transpose(0, 2, 1)
    eye = np.eye(n)
    for j, ko in enumerate(pr.obstacles):
        options = 2 * n + (1 if ko.ball else 0)
        oq = np.zeros((K, options, n))
        orr = np.zeros((K, options, n))
        ob = np.zeros((K, options))
        oq[:, 0 : 2 * n : 2], orr[:, 0 : 2 * n : 2] = eye, eye  # Q_k + R_k ≤ lo_k: below
        oq[:, 1 : 2 * n : 2], orr[:, 1 : 2 * n : 2] = -eye, eye  # Q_k - R_k ≥ hi_k: above
        ob[:, 0 : 2 * n : 2], ob[:, 1 : 2 * n : 2] = ko.lo[:K], -ko.hi[:K]
        if ko.ball:
            kd = ko.clo.shape[1]
            mid, half = 0.5 * (ko.clo[:K] + ko.chi[:K]), 0.5 * (ko.chi[:K] - ko.clo[:K])
            g = seg[:, :, :kd].mean(axis=1) - mid
            norm = np.sqrt(np.einsum("kd,kd->k", g, g))
            safe = np.where(norm > 1e-12, norm, 1.0)[:, None]
            nrm = np.where(norm[:, None] > 1e-12, g / safe, np.eye(kd)[0])
            oq[:, -1, :kd] = -nrm
            orr[:, -1, :kd] = np.abs(nrm)
            support = np.einsum("kd,kd->k", nrm, mid) + np.einsum("kd,kd->k", np.abs(nrm), half)
            ob[:, -1] = -(support + ko.reach)
        with np.errstate(invalid="ignore"):
            lhs = np.einsum("kon,kpn->kop", oq, seg) + np.einsum("kon,kpn->kop", orr, rad)
            clear = (ob[:, :, None] - lhs).min(axis=2) / np.linalg.norm(oq, axis=2)
        clear = np.where(np.isfinite(ob), clear, -np.inf)
        best = np.argmax(clear, axis=1)  # first maximum: deterministic
        rows = np.arange(K)
        idx[:, j], AQ[:, j], AR[:, j], b[:, j] = best, oq[rows, best], orr[rows, best], ob[rows, best]
    return idx, AQ, AR, b


def _same_choice(a, b) -> bool:
    """Settled: the same half-space kinds, and tangent normals that moved by less than 1e-9."""
    return bool(np.array_equal(a[0], b[0]) and np.allclose(a[1], b[1], rtol=0.0, atol=1e-9))


def _constraints(pr: _Problem, st: _Structure, choice):
    """A (with the fixed sparsity), lbA, ubA for a choice of half-spaces (:func:`_choice`)."""
    K, m, n = pr.K, len(pr.obstacles), pr.n
    _idx, AQ, AR, levels = choice
    rows = np.concatenate([AQ, AR], axis=2)  # (K, m, 2n): the row of each of a segment's points
    vals = np.repeat(rows[:, :, None, :], 4, axis=2).ravel()
    b = np.repeat(levels[:, :, None], 4, axis=2).ravel()
    nf = st.fixed_rows.shape[0]
    obs = sp.csr_matrix((vals, (st.obs_rows - nf, st.obs_cols)), shape=(K * m * 4, 2 * n * (K + 1)))
    lo_x, hi_x = [], []  # the optional rows (_pattern's extra), after the fixed ones
    if pr.v_start is not None:
        lo_x.append(2.0 * pr.h * pr.v_start)
        hi_x.append(2.0 * pr.h * pr.v_start)
    if np.isfinite(pr.a_max):
        ah = pr.a_max * pr.h**2
        lo_x.append(np.full(n * K, -ah))
        hi_x.append(np.full(n * K, ah))
    A = sp.vstack([st.fixed_rows, obs]).tocsc()
    A.sort_indices()
    # The explicit zeros of the pattern must stay: rebuild the values on the fixed sparsity.
    dense_vals = _values_on(st.a_sparsity, A)
    vh, rh = pr.v_max * pr.h, pr.rate_max * pr.h
    inf = np.full(n, np.inf)
    lba = np.concatenate(
        [
            pr.x0,  # c(0) = x0
            -inf,  # r(0) ≤ d_S
            np.full(n * K, -vh),
            np.full(n * K, -rh),
            pr.t_lo,  # Q_K - R_K ≥ T̂lo
            -inf,  # Q_K + R_K ≤ T̂hi
            np.tile(pr.region_lo, K + 1),
            np.tile(-inf, K + 1),
            *lo_x,
            np.full(K * m * 4, -np.inf),
        ]
    )
    uba = np.concatenate(
        [
            pr.x0,
            pr.r_start,
            np.full(n * K, vh),
            np.full(n * K, rh),
            inf,
            pr.t_hi,
            np.tile(inf, K + 1),
            np.tile(pr.region_hi, K + 1),
            *hi_x,
            b,
        ]
    )
    return ca.DM(st.a_sparsity, dense_vals), lba, uba


def _values_on(sparsity: ca.Sparsity, A: sp.spmatrix) -> np.ndarray:
    """Values of A at the nonzeros of ``sparsity`` (column-major), zeros where A has none."""
    A = sp.csc_matrix(A)
    colind, row = np.array(sparsity.colind()), np.array(sparsity.row())
    col = np.repeat(np.arange(sparsity.size2()), np.diff(colind))
    return np.asarray(A[row, col]).ravel()


def _finite(v: np.ndarray) -> np.ndarray:
    """HiGHS reads |bounds| ≥ 1e20 as infinite."""
    return np.clip(v, -1e20, 1e20)


def _solve(pr: _Problem, Q0: np.ndarray, R0: np.ndarray, choice):
    """One QP solve with a fixed separating choice from a (clipped) starting point (Q0, R0)."""
    K, n, m = pr.K, pr.n, len(pr.obstacles)
    st = _structure(n, K, m, pr.h, pr.extra)
    lbx = np.hstack([np.full((K + 1, n), -np.inf), np.tile(pr.r_min, (K + 1, 1))])
    ubx = np.hstack([np.full((K + 1, n), np.inf), np.tile(pr.r_max, (K + 1, 1))])
    A, lba, uba = _constraints(pr, st, choice)
    x0 = np.clip(np.hstack([Q0[: K + 1], R0[: K + 1]]), lbx, ubx).ravel()
    sol = st.solver(
        h=st.H,
        g=-pr.mu * st.width_integral,
        a=A,
        lba=_finite(lba),
        uba=_finite(uba),
        lbx=_finite(lbx.ravel()),
        ubx=_finite(ubx.ravel()),
        x0=x0,
    )
    stats = st.solver.stats()
    x = sol["x"].full().ravel()
    X = x.reshape(K + 1, 2 * n)
    X = np.vstack([X, X[K], X[K]])
    effort = float(x @ st.H_effort @ x)
    return X[:, :n], X[:, n:], effort, bool(stats.get("success", False)), str(stats.get("return_status", ""))


#: Factor by which the acceleration bound is tightened per step of :func:`_optimise`'s homotopy.
_ACCEL_STEP = 0.6


def _optimise(pr: _Problem, Q0: np.ndarray, R0: np.ndarray):
    """Solve, re-choose the separating half-spaces from the solution, repeat until stable.

    With an acceleration bound the sides chosen from a constant-speed guess (which turns its
    corners at once) may leave no room to turn within the bound. The program is then solved
    first without it and the bound tightened in steps (``_ACCEL_STEP``) from the solution's own
    max |c̈| down to ``a_max``, each step's sides chosen from the previous smoother solution; only
    the last step's solution, which meets ``a_max``, is returned."""
    if not np.isfinite(pr.a_max):
        return _optimise_fixed(pr, Q0, R0)
    out = _optimise_fixed(replace(pr, a_max=np.inf), Q0, R0)
    rounds, a, bounded = out[5], _max_accel(out[0], pr.h), False
    while out[3] and (a > pr.a_max or not bounded):
        a, bounded = max(pr.a_max, a * _ACCEL_STEP), True
        out = _optimise_fixed(replace(pr, a_max=a), out[0], out[1])
        rounds += out[5]
    return (*out[:5], rounds)


def _max_accel(Q: np.ndarray, h: float) -> float:
    """max |c̈_i| of the spline with control points Q: the largest second difference over h²."""
    return float(np.max(np.abs(Q[2:] - 2.0 * Q[1:-1] + Q[:-2]))) / h**2 if len(Q) > 2 else 0.0


def _optimise_fixed(pr: _Problem, Q0: np.ndarray, R0: np.ndarray):
    """:func:`_optimise` at the problem's own bounds: solve, re-choose, until the choice is stable."""
    choice = _choice(pr, Q0, R0)
    Q, R, status, ok, effort = Q0, R0, "", False, np.inf
    rounds = 0
    while rounds < _MAX_ROUNDS:
        rounds += 1
        Q, R, effort, ok, status = _solve(pr, Q, R, choice)
        if not ok:
            break
        new = _choice(pr, Q, R)
        if _same_choice(new, choice):
            break
        choice = new
    return Q, R, effort, ok, status, rounds


def _meet_ends(pr: _Problem, Q: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(Q, R) with the start and end rows met to rounding, not to the solver's tolerance.

    HiGHS meets its rows to its feasibility tolerance (1e-7), far more than the guard that keeps
    Γ(0) ⊂ S and Γ(t_c) ⊂ T open (1e-9 relative): a solution with r(0) = d_S in full was seen,
    Γ(0) ⊄ S by 2.5e-14. Here c(0) = (Q_0 + 4 Q_1 + Q_2)/6 is moved onto x0 and r(0) onto
    r(0) ≤ r_start by shifting the first three control points (the curve moves by the same small
    amount on the first segment only), and Q_K into [t_lo + R_K, t_hi - R_K] (the end is Q_K, held
    after t_c). A change of the order of the tolerance; the certifier checks the result as always.
    """
    Q, R = Q.copy(), R.copy()
    K = pr.K

    # Only what the solver left unmet beyond rounding moves: a solution met to rounding stays.
    def beyond_rounding(miss, scale):
        return np.where(np.abs(miss) > 4 * np.spacing(1.0 + np.abs(scale)), miss, 0.0)

    Q[:3] += beyond_rounding(pr.x0 - (Q[0] + 4.0 * Q[1] + Q[2]) / 6.0, pr.x0)
    R[:3] -= beyond_rounding(np.maximum((R[0] + 4.0 * R[1] + R[2]) / 6.0 - pr.r_start, 0.0), pr.r_start)
    end = np.minimum(np.maximum(Q[K], pr.t_lo + R[K]), pr.t_hi - R[K])
    Q[K:] += beyond_rounding(end - Q[K], Q[K])  # Q_{K+1} = Q_{K+2} = Q_K
    return Q, R


def _snap_constant(Q: np.ndarray) -> np.ndarray:
    """Columns whose control points agree to 1e-12 (e.g. a heading that need not turn, a width at
    its bound throughout) are set exactly equal, so they are constants in the expression, not a
    chain."""
    Q = Q.copy()
    spread = Q.max(axis=0) - Q.min(axis=0)
    scale = np.maximum(1.0, np.abs(Q).max(axis=0))
    for d in np.flatnonzero(spread <= 1e-12 * scale):
        Q[:, d] = Q[0, d]
    return Q


def _guess_points(path_t: Callable, K: int, t_c: float) -> np.ndarray:
    """Control points from a timed path: Q_p ≈ path(τ_{p-1}) (Greville abscissae), clipped to [0, t_c]."""
    h = t_c / K
    ts = np.clip((np.arange(K + 3) - 1) * h, 0.0, t_c)
    return path_t(ts)


def _constant_speed(waypoints: np.ndarray, t_c: float, timing: float = 1.0) -> Callable:
    """The route traversed with progress (t/t_c)^timing: 1 constant speed, < 1 early, > 1 late."""
    w = np.asarray(waypoints, dtype=float)
    arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(w, axis=0), axis=1))]
    total = arc[-1] if arc[-1] > 0 else 1.0

    def path(ts):
        s = np.clip(np.asarray(ts) / t_c, 0.0, 1.0) ** timing * total
        return np.column_stack([np.interp(s, arc, w[:, i]) for i in range(w.shape[1])])

    return path


def _plane(spec) -> tuple[int, int] | None:
    """Two dimensions outside which every obstacle is unbounded (the position plane), if any."""
    n = spec.n
    if n < 2:
        return None
    if spec.system.model == "omni":
        pairs = [(0, 1)]
    else:
        pairs = list(itertools.combinations(range(n), 2))
    for pr in pairs:
        others = [k for k in range(n) if k not in pr]
        if all(np.isinf(lo[k]) and np.isinf(hi[k]) for lo, hi in spec.obstacle_boxes for k in others):
            return pr
    return None


def _visibility_route(spec, pr: _Problem, balls: bool = True):
    """The shortest centre path (module docstring) as waypoints in all n dimensions, or None.

    Moving obstacles are left to the program (it times the passage); static balls count as their
    bounding boxes, or not at all without ``balls`` (the tangent half-spaces then bend the route).
    """

    dims = _plane(spec)
    if dims is None:
        return None
    sel = list(dims)
    obstacles = [(lo[sel], hi[sel]) for lo, hi, ball in pr.route_boxes if balls or not ball]
    length, path = shortest_path_to_box(pr.x0[sel], pr.end_lo[sel], pr.end_hi[sel], obstacles)
    if not np.isfinite(length):
        return None
    path = np.array(path)
    # Other dimensions: straight from x0 to their nearest admissible final value, in step.
    arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))]
    frac = arc / arc[-1] if arc[-1] > 0 else np.linspace(0, 1, arc.size)
    end = np.clip(pr.x0, pr.end_lo, pr.end_hi)
    full = np.outer(1 - frac, pr.x0) + np.outer(frac, end)
    full[:, sel] = path
    return full


def centre_effort_floor(plan: Plan, options: TubeOptions | None = None) -> float | None:
    """ℓ²/t_c, ℓ the shortest centre path (module docstring): no tube of half-width r(t) ≥ r_min
    (w/2 for a constant width) that keeps d_U from the obstacles has ∫₀^{t_c}‖ċ‖² below it (its
    centre keeps r_min + d_U from them and ends within d_T - r_min of η; Cauchy–Schwarz, as in
    :mod:`stt_sym.plan.bounds`). ``None`` when the task has no position plane.

    Its ratio to :func:`stt_sym.plan.bounds.effort_lower_bound` is the price of the tube's width alone.
    ``None`` also for a task with a ball or a moving obstacle: its route is a guess there, not a
    shortest path.
    """
    spec = plan.spec
    if any(u.moving or not u.is_box for u in spec.unsafe):
        return None
    route = _visibility_route(spec, _problem(plan, 16, options))
    if route is None:
        return None
    length = float(np.sum(np.linalg.norm(np.diff(route, axis=0), axis=1)))
    return length**2 / spec.t_c


def _segments(plan: Plan, options: TubeOptions | None, length: float) -> int:
    """K: the centre moves at most about r_min / 2 per segment, 16 ≤ K ≤ 64.

    The per-segment half-spaces are conservative by about the distance travelled in a segment,
    and the expression (certification, C code) grows linearly in K, hence the cap.
    """
    r_min = float(np.min(half_width_bounds(plan, options)[0]))
    return int(np.clip(np.ceil(2.0 * length / r_min), 16, 64))


def route_guess(
    plan: Plan,
    waypoints: np.ndarray,
    segments: int | None = None,
    timing: float = 1.0,
    options: TubeOptions | None = None,
) -> tuple[int, np.ndarray]:
    """(K, Q0): the spline size for a route and its control points along it.

    ``waypoints`` is the route's centre path as points in all n dimensions (rows); K defaults to
    :func:`_segments` of its length. ``timing`` 1 traverses it at constant speed; below 1 the
    guess is ahead of that schedule early on, above 1 behind it (passing a moving obstacle before
    or after it crosses the route). ``options``: the tube options (default: the plan's spec's).
    """
    length = float(np.sum(np.linalg.norm(np.diff(waypoints, axis=0), axis=1)))
    K = segments or _segments(plan, options, length)
    t_c = plan.spec.t_c
    return K, _guess_points(_constant_speed(waypoints, t_c, timing), K, t_c)


def shortest_route(
    plan: Plan, *, balls: bool = True, options: TubeOptions | None = None
) -> tuple[np.ndarray | None, str | None]:
    """The shortest centre path (module docstring) as waypoints, or (None, why) without one.

    ``why`` is None when the task simply has no position plane (other routes may still serve).
    Without ``balls`` static balls are ignored (:func:`_visibility_route`).
    """
    spec = plan.spec
    route = _visibility_route(spec, _problem(plan, 16, options), balls)
    if route is None and _plane(spec) is not None:
        return None, (
            "no path for the tube's centre: the obstacles inflated by the least half-width + d_U close every "
            "way to T̂"
        )
    return route, None


def required_speed(plan: Plan, options: TubeOptions | None = None) -> float:
    """The least max|ċ| that reaches T̂ by t_c: the largest distance per dimension over t_c."""
    pr = _problem(plan, 16, options)
    return float(np.max(np.maximum(pr.end_lo - pr.x0, pr.x0 - pr.end_hi).clip(0.0))) / plan.spec.t_c


def fit_centre(
    plan: Plan,
    K: int,
    Q0: np.ndarray,
    label: str,
    R0: np.ndarray | None = None,
    options: TubeOptions | None = None,
) -> tuple[CentreSpline | None, str]:
    """Solve the program (module docstring) from the guess (Q0, R0): (tube, status); None if it
    failed. Without R0 the guess is the narrowest tube, r = r_min (the routes are made for it).
    ``options``: the tube options (default: the plan's spec's)."""
    pr = _problem(plan, K, options)
    Q0 = np.asarray(Q0, dtype=float)
    R0 = np.tile(pr.r_min, (Q0.shape[0], 1)) if R0 is None else np.asarray(R0, dtype=float)
    Q, R, effort, ok, status, rounds = _optimise(pr, Q0, R0)
    if not ok:
        return None, status
    Q, R = _meet_ends(pr, Q, R)
    P = _snap_constant(np.hstack([Q, R]))
    n = plan.spec.n
    return CentreSpline(P[:, :n], P[:, n:], plan.spec.t_c, effort, label, rounds, status), status
