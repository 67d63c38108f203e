"""The one tube interface: bounds γ_L, γ_U as CasADi expressions of t and an internal state z.

A tube variant only says how γ_L is built (``_lower``) and, for adaptive tubes, how its internal
state evolves (``_rhs``); the upper bound is always γ_U = γ_L + w (paper eq. (gamma_add)), and the
derivatives along the tube's own flow, the sampling and the CasADi Functions are derived here once.

A variant may also describe itself piece by piece in time (:meth:`Tube.pieces`): on each piece a
*form* whose value equals the tube's expression bit for bit, with only that piece's operations
(no tanh where the tube does not bend, one spline segment instead of all). :func:`piecewise_function`
turns a law built on the bounds into one CasADi Function that looks the piece up and evaluates
only its form; the certifier and the sampled-data kinematics keep the tube's own expression.
"""

from __future__ import annotations

import itertools
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cached_property

import casadi as ca
import numpy as np

from stt_sym.ode import first_line, solve_on_grid
from stt_sym.plan.detours import Plan
from stt_sym.task.systems import rk4_states

__all__ = ["Pieces", "Piecewise", "Tube", "TubeSamples", "piecewise_function"]


@dataclass(frozen=True)
class TubeSamples:
    """A tube sampled on a time grid; arrays are (N, n) except ``t`` (N,) and ``z`` (N, nz)."""

    t: np.ndarray
    z: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    dlower: np.ndarray
    ddlower: np.ndarray


@dataclass(frozen=True, eq=False)
class Pieces:
    """A tube piece by piece in time: on piece i, (γ_L, γ_U) = ``forms[form_of[i]](τ, params[i])``.

    Piece 0 is t < breaks[0] (down to -inf), piece i is breaks[i-1] ≤ t < breaks[i], and the last
    piece is t ≥ breaks[-1] together with +inf and NaN. τ is t, or the constant ``hold[i]`` where
    that is finite (a piece on which the tube is at rest, so that a NaN t gives its values too).
    A form maps SX (τ, p) to the (n, 1) expressions (γ_L, γ_U); on its pieces it equals the tube's
    own expression in value, bit for bit (up to the sign of zeros), not only to rounding.
    Compared by identity (it holds arrays).
    """

    breaks: np.ndarray
    forms: tuple[Callable, ...]
    form_of: np.ndarray
    params: np.ndarray
    hold: np.ndarray

    @property
    def count(self) -> int:
        return int(self.form_of.size)

    def span(self, i: int) -> tuple[float, float]:
        """Piece i as [lo, hi) (-inf and inf at the ends; the last piece also holds NaN)."""
        b = np.asarray(self.breaks, dtype=float)
        return (float(b[i - 1]) if i else -np.inf, float(b[i]) if i < b.size else np.inf)


@dataclass(frozen=True, eq=False)
class Piecewise:
    """A Function built by :func:`piecewise_function` with what it is made of: ``forms[k]`` is the
    SX Function of form k, evaluated on the pieces ``pieces.form_of == k``."""

    function: ca.Function
    forms: tuple[ca.Function, ...]
    pieces: Pieces


class Tube(ABC):
    """Spatiotemporal tube Γ(t) = Π_i [γ_L,i(t), γ_U,i(t)] (paper Definition 2).

    Attributes
    ----------
    plan : Plan
    kind : str
        ``"smooth"``, ``"closed-form"``, ``"circumvent"`` or ``"optimal"``.
    nz : int
        Size of the internal state z (0 for closed-form tubes: u depends on (t, x) only).
    """

    kind: str = ""

    # --- value: a tube is immutable, equal to any tube built the same way ------------------------

    def _key_parts(self) -> tuple:
        """What besides the class and the plan a tube is built from (a subclass's options)."""
        return ()

    @property
    def key(self) -> tuple:
        """The tube's value: (class, plan, options). Equal keys build equal tubes, so every cache
        of what is derived from a tube (kinematics, certificates, pieces) is keyed by it."""
        return (type(self).__name__, self.plan, *self._key_parts())

    def __eq__(self, other) -> bool:
        return self is other or (
            type(other) is type(self) and hash(self) == hash(other) and self.key == other.key
        )

    def __hash__(self) -> int:
        h = self.__dict__.get("_hash")
        if h is None:
            h = self.__dict__["_hash"] = hash(self.key)
        return h

    def __init__(self, plan: Plan):
        self.plan = plan
        self.n = plan.n
        self.t_c = plan.spec.t_c
        self.width = np.array(plan.width)
        self._t = ca.SX.sym("t")
        self._z = ca.SX.sym("z", self.nz)

    @property
    def label(self) -> str:
        return self.kind

    @property
    def nz(self) -> int:
        return 0

    @property
    def z0(self) -> np.ndarray:
        return np.zeros(self.nz)

    @property
    def t_rest(self) -> float:
        """A time after which ż = 0 to rounding: t_c and every detour's end, plus 40 v of tanh tails.

        ρ̇ = 0 from t_c on, and every α weight has settled within 40 v (tanh(40) == 1 in double).
        """
        o = self.plan.options
        ends = [self.t_c] + [d.t2 for d in self.plan.detours]
        return max(ends) + o.delta_t + 40 * o.v

    @abstractmethod
    def _lower(self, t: ca.SX, z: ca.SX) -> ca.SX:
        """γ_L(t, z) as an (n, 1) expression."""

    def _upper(self, t: ca.SX, z: ca.SX) -> ca.SX:
        """γ_U(t, z); γ_L + w (paper eq. (gamma_add)) unless a variant lets the width vary in time."""
        return self._lower(t, z) + ca.DM(self.width)

    def feature_times(self) -> np.ndarray:
        """Sorted times in [0, t_c] at which the tube changes shape (detour transitions, t_c).

        The certifier starts its cells there; soundness does not depend on them (every cell is
        bounded over its whole extent), only the work needed to decide the cells does.
        """
        o = self.plan.options
        times = [0.0, self.t_c]
        for d in self.plan.detours:
            for s in (d.t1, d.t_on, d.t_off, d.t2):
                times.extend((s - o.delta_t, s, s + o.delta_t))
        times = np.asarray(times, dtype=float)
        return np.unique(np.clip(times, 0.0, self.t_c))

    def _rhs(self, t: ca.SX, z: ca.SX) -> ca.SX:
        """ż(t, z) as an (nz, 1) expression."""
        return ca.SX.zeros(self.nz, 1)

    def pieces(self) -> Pieces | None:
        """The tube piece by piece in time (:class:`Pieces`), or None when it has no such form.

        Only static tubes (nz = 0) have one: a piece is a span of time, and an adaptive tube's
        bounds depend on its state as well.
        """
        return None

    # --- symbolic pieces, built once ----------------------------------------------------------

    def lower_expr(self, t: ca.SX, z: ca.SX) -> ca.SX:
        return self._on(self._sym[0], t, z, self._lower)

    def upper_expr(self, t: ca.SX, z: ca.SX) -> ca.SX:
        return self._on(self._sym[1], t, z, self._upper)

    def rhs_expr(self, t: ca.SX, z: ca.SX) -> ca.SX:
        return self._on(self._sym[2], t, z, self._rhs)

    #: Whether expressions on other symbols reuse the graph built on the tube's own (a variant
    #: that caches its expression per time symbol itself builds its own).
    _share_graph = True

    @cached_property
    def _sym(self):
        """(γ_L, γ_U, ż) on the tube's own symbols, each built once."""
        t, z = self._t, self._z
        lo = self._lower(t, z)
        # γ_U = γ_L + w reuses γ_L's graph unless the variant defines its own upper bound.
        up = lo + ca.DM(self.width) if type(self)._upper is Tube._upper else self._upper(t, z)
        return lo, up, self._rhs(t, z)

    def _on(self, expr, t, z, build):
        """``expr`` (on the tube's symbols) on symbols (t, z): the same graph with its leaves renamed,
        the same operations; built afresh for other arguments (numbers, expressions)."""
        if t is self._t and z is self._z:
            return expr
        if (
            self._share_graph
            and isinstance(t, ca.SX)
            and isinstance(z, ca.SX)
            and t.is_valid_input()
            and z.is_valid_input()
        ):
            if z.numel() == self.nz and t.numel() == 1:
                return ca.substitute(expr, ca.vertcat(self._t, self._z), ca.vertcat(t, z))
        return build(t, z)

    @cached_property
    def _exprs(self):
        t, z = self._t, self._z
        lo, _up, zdot = self._sym
        # Derivatives along the tube's own flow: d/dt γ = ∂γ/∂t + ∂γ/∂z ż, and again.
        dlo = ca.jacobian(lo, t) + (ca.jtimes(lo, z, zdot) if self.nz else 0)
        ddlo = ca.jacobian(dlo, t) + (ca.jtimes(dlo, z, zdot) if self.nz else 0)
        return lo, zdot, dlo, ddlo

    @cached_property
    def bounds(self) -> ca.Function:
        """``bounds(t, z) -> (gamma_l, gamma_u)``."""
        lo, up, _ = self._sym
        return ca.Function(
            "tube_bounds",
            [self._t, self._z],
            [lo, up],
            ["t", "z"],
            ["gamma_l", "gamma_u"],
        )

    @cached_property
    def rhs(self) -> ca.Function:
        """``rhs(t, z) -> zdot``: the tube's internal dynamics (empty for static tubes)."""
        return ca.Function("tube_rhs", [self._t, self._z], [self._sym[2]], ["t", "z"], ["zdot"])

    @cached_property
    def derivatives(self) -> ca.Function:
        """``derivatives(t, z) -> (gamma_l, dgamma_l, ddgamma_l)`` (γ̇_U = γ̇_L)."""
        lo, _, dlo, ddlo = self._exprs
        return ca.Function(
            "tube_derivatives",
            [self._t, self._z],
            [lo, dlo, ddlo],
            ["t", "z"],
            ["gamma_l", "dgamma_l", "ddgamma_l"],
        )

    @cached_property
    def is_affine(self) -> bool:
        """True when ż = A(t) + M(t) z with M diagonal (every built-in variant)."""
        if self.nz == 0:
            return True
        jac = ca.jacobian(self._exprs[1], self._z)
        off = jac - ca.diag(ca.diag(jac))
        return not ca.depends_on(jac, self._z) and ca.simplify(ca.sumsqr(off)).is_zero()

    @cached_property
    def stepper(self) -> ca.Function:
        """``tube_step(t, z, h) -> z_next``: one fixed step of the tube's internal dynamics.

        ż is affine in z with a diagonal, possibly very stiff, M(t) (the gains 1/(t_end - t) of the
        adaptive terms), so the step is the implicit trapezoidal rule solved in closed form,
        z⁺ = (z + h/2 (ż(t, z) + A(t+h))) / (1 - h/2 M(t+h)): second order and A-stable, where an
        explicit RK4 step would be unstable near t_lower and t₂. Non-affine tubes fall back to RK4.
        """
        t, h = ca.SX.sym("t"), ca.SX.sym("h")
        z = ca.SX.sym("z", self.nz)
        f = self.rhs
        if self.nz == 0:
            return ca.Function("tube_step", [t, z, h], [z], ["t", "z", "h"], ["z_next"])
        if self.is_affine:
            zs = self._z
            A = ca.Function("A", [self._t], [ca.substitute(self._exprs[1], zs, ca.DM.zeros(self.nz))])
            M = ca.Function("M", [self._t], [ca.diag(ca.jacobian(self._exprs[1], zs))])
            z_next = (z + h / 2 * (f(t, z) + A(t + h))) / (1 - h / 2 * M(t + h))
        else:  # pragma: no cover - no built-in tube takes this path
            z_next = rk4_states(f, t, z, h, 1)[-1]
        return ca.Function("tube_step", [t, z, h], [z_next], ["t", "z", "h"], ["z_next"])

    # --- numerics -----------------------------------------------------------------------------

    def integrate_z(self, ts: np.ndarray, *, rtol: float = 1e-10, atol: float = 1e-12) -> np.ndarray:
        """z(t) on the sorted grid ``ts`` (starting at ts[0] = 0 from z0), shape (N, nz).

        The α ramps are a few v wide and sit at the feature times: there the step is bounded by
        v/2 so that CVODES cannot jump over one unseen; between feature windows the ODE is ż = ρ̇
        and the step is free. So the work grows with the number of features, not with t_c / v.

        Raises
        ------
        RuntimeError
            When CVODES gives up (its message, one line).
        """
        ts = np.asarray(ts, dtype=float)
        if self.nz == 0:
            return np.zeros((ts.size, 0))
        o = self.plan.options
        pad = 40 * o.v + o.delta_t
        windows = _merge([(f - pad, f + pad) for f in self.feature_times()])
        cuts = sorted({x for w in windows for x in w if ts[0] < x < ts[-1]})
        bounds = [ts[0], *cuts, ts[-1]]
        out = [self.z0.astype(float)]
        z = self.z0.astype(float)
        for lo, hi in itertools.pairwise(bounds):
            if hi <= lo:
                continue
            inside = ts[(ts > lo) & (ts <= hi)]
            grid = inside.tolist() if inside.size and inside[-1] == hi else [*inside.tolist(), hi]
            stiff = any(a <= 0.5 * (lo + hi) <= b for a, b in windows)
            opts = {"reltol": rtol, "abstol": atol, "max_num_steps": 100000}
            opts["disable_internal_warnings"] = True
            if stiff:
                opts["max_step_size"] = 0.5 * o.v
            dae = {"x": self._z, "t": self._t, "ode": self._exprs[1]}
            try:
                zs = solve_on_grid(dae, lo, grid, z, opts, "tube_flow")
            except RuntimeError as exc:
                raise RuntimeError(
                    f"tube ODE integration failed on [{lo:.6g}, {hi:.6g}] s: {first_line(exc)}"
                ) from None
            out.extend(zs[: inside.size])
            z = zs[-1]
        return np.array(out[: ts.size])

    def sample(self, ts: np.ndarray) -> TubeSamples:
        """Evaluate γ_L, γ_U, γ̇_L, γ̈_L on a grid (integrating z for adaptive tubes)."""
        ts = np.asarray(ts, dtype=float)
        zs = self.integrate_z(ts)
        f = self.derivatives.map(ts.size)
        lo, dlo, ddlo = (np.asarray(a.full()).T for a in f(ts[None, :], zs.T))
        up = np.asarray(self.bounds.map(ts.size)(ts[None, :], zs.T)[1].full()).T
        return TubeSamples(ts, zs, lo, up, dlo, ddlo)


def _column(table: np.ndarray, j: ca.MX) -> ca.MX:
    """Column j (an MX holding an integer in range) of a constant table: in generated C a pointer
    into the table, no copy and no loop."""
    return ca.MX(ca.DM(table))[:, j]


def _piece_index(t: ca.MX, breaks: np.ndarray) -> ca.MX:
    """The piece of t (:class:`Pieces`) as an MX expression: 0 … len(breaks), NaN in the last.

    Equally spaced breaks (a spline's knots) are looked up in O(1): a guess from t's position, off
    by at most one, is corrected by comparing t with the breaks on either side of it. Otherwise
    the count of breaks above t is subtracted from the last index (a NaN compares false), one
    comparison per break.
    """
    nb = breaks.size
    if nb == 0:
        return ca.MX(0.0)
    if nb >= 4:
        inv = 1.0 / ((breaks[-1] - breaks[0]) / (nb - 1))
        guess = (breaks - breaks[0]) * inv + 1.0  # index of the piece that starts at each break
        if np.all(np.abs(guess - np.arange(1, nb + 1)) <= 0.25):
            # fmin first: a NaN t goes to the last guess (fmin/fmax return the non-NaN operand).
            i0 = ca.floor(ca.fmax(ca.fmin((t - breaks[0]) * inv + 1.0, nb - 1.0), 0.0))
            near = _column(np.vstack([np.r_[-np.inf, breaks[:-1]], breaks]), i0)  # below, above
            return i0 + 1.0 - (t < near[1]) - (t < near[0])
    i = ca.MX(float(nb))
    for b in breaks:
        i = i - (t < float(b))
    return i


def piecewise_function(
    name: str,
    pieces: Pieces,
    inputs: Sequence[ca.SX],
    build: Callable,
    names_in: Sequence[str],
    names_out: Sequence[str],
    *,
    cse: bool = False,
) -> Piecewise:
    """A Function of ``inputs`` (the first is t) that evaluates ``build(γ_L, γ_U)`` piece by piece.

    ``build`` maps the tube's bounds, expressions of the SX ``inputs[0]``, to a list of output
    expressions of ``inputs`` (the law, its derivatives, ...). Each form of ``pieces`` becomes one
    SX Function; the returned MX Function looks up the piece of t, takes that piece's column of a
    constant table (its parameters, its form, whether it holds t) and calls its form only (a
    ``switch`` in generated C when there are several forms). Its value is ``build`` applied to
    the tube's own expression, since every form equals that expression on its pieces.

    The forms are built without common-subexpression elimination by default: merging the two
    copies of γ_L that γ_L and γ_U are built from would let CasADi simplify (γ_L + w) - γ_L to w
    when the graph is rebuilt, which is not the double the tube's own expression evaluates (the
    C compiler merges repeated pure operations such as tanh by itself).
    """
    t = inputs[0]
    params = np.asarray(pieces.params, dtype=float).reshape(pieces.count, -1)
    m = params.shape[1]
    held = np.isfinite(pieces.hold)
    several = len(pieces.forms) > 1
    columns = [params]
    if several:
        columns.append(np.asarray(pieces.form_of, dtype=float)[:, None])
    if held.any():
        columns.append(np.column_stack([held, np.where(held, pieces.hold, 0.0)]))
    table = np.hstack(columns).T  # one column per piece
    w = table.shape[0]
    p = ca.SX.sym("p", w)
    forms = [
        ca.Function(f"{name}_form{k}", [*inputs, p], list(build(*form(t, p[:m]))), {"cse": cse})
        for k, form in enumerate(pieces.forms)
    ]
    mx = [ca.MX.sym(nm, v.sparsity()) for nm, v in zip(names_in, inputs)]
    T = mx[0]
    i = _piece_index(T, np.asarray(pieces.breaks, dtype=float))
    row = _column(table, i) if w else ca.MX(0, 1)
    if held.any():
        T = ca.if_else(row[w - 2], row[w - 1], T)
    args = [T, *mx[1:], row]
    if several:
        outs = ca.Function.conditional(f"{name}_switch", forms[:-1], forms[-1])(row[m], *args)
    else:
        outs = forms[0](*args)
    outs = [outs] if isinstance(outs, ca.MX) else list(outs)
    return Piecewise(ca.Function(name, mx, outs, list(names_in), list(names_out)), tuple(forms), pieces)


def _merge(intervals):
    """Union of closed intervals, as a sorted list of disjoint ones."""
    out: list[list[float]] = []
    for a, b in sorted(intervals):
        if out and a <= out[-1][1]:
            out[-1][1] = max(out[-1][1], b)
        else:
            out.append([a, b])
    return [tuple(w) for w in out]
