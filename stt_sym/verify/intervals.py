"""Interval arithmetic over CasADi SX Functions: sound enclosures of an expression over a box.

:class:`IntervalFunction` replays the instruction list of an SX ``Function`` with every work
variable replaced by an interval ``[lo, hi]`` (two NumPy arrays, one entry per box, so thousands
of boxes are evaluated in one pass). Each elementary operation returns an interval that contains
every value the operation takes on its input intervals (its *natural extension*), so by induction
every output interval contains every value the expression takes when its inputs range over the
given boxes. This is the enclosure the certifier (:mod:`stt_sym.verify.certify`) and the run metrics
(:mod:`stt_sym.sim.metrics`) build their soundness arguments on (docs/design.md, "Sound certificates").

Rounding: every result is widened outward by a few units in the last place (one for the correctly
rounded + - × / √, four for the library functions such as tanh, exp, log, sin), so floating-point
rounding cannot shrink an enclosure below the true range. NaN never appears in an enclosure: an
operation whose result is undefined somewhere on its input (log of a negative number, 0 · ∞) gives
the whole real line or the limit value, never NaN.

Only elementary SX operations are supported; a Function that uses anything else (calls, MX-only
nodes) is refused on construction with the operation's name.
"""

from __future__ import annotations

from collections.abc import Sequence

import casadi as ca
import numpy as np

__all__ = ["Interval", "IntervalFunction", "hull", "mul_rows", "picard", "widen"]

Interval = tuple[np.ndarray, np.ndarray]

_INF = np.inf


def widen(lo: np.ndarray, hi: np.ndarray, ulps: int = 1) -> Interval:
    """[lo, hi] widened outward by ``ulps`` units in the last place (and past ±0 to the subnormals)."""
    if ulps == 0:
        return lo, hi
    # One ulp of a normal x is at most 2^-52 |x|; the absolute term covers the subnormals.
    with np.errstate(invalid="ignore", over="ignore"):
        return _widen(lo, hi, ulps)


def _widen(lo: np.ndarray, hi: np.ndarray, ulps: int = 1) -> Interval:
    """:func:`widen` without its floating-point error state (callers set it)."""
    rel, tiny = ulps * 2.3e-16, ulps * 5e-324
    return lo - (np.abs(lo) * rel + tiny), hi + (np.abs(hi) * rel + tiny)


def hull(a: Interval, b: Interval) -> Interval:
    return np.minimum(a[0], b[0]), np.maximum(a[1], b[1])


def _clean(lo, hi) -> Interval:
    """Replace NaN ends by the whole line (an undefined value bounds nothing): fmax/fmin return
    the other operand where one is NaN, and the number itself otherwise."""
    return np.fmax(lo, -_INF), np.fmin(hi, _INF)


def _mul(a: Interval, b: Interval) -> Interval:
    # (Error state: set by the callers, IntervalFunction.__call__ and mul_rows.)
    p = (a[0] * b[0], a[0] * b[1], a[1] * b[0], a[1] * b[1])
    lo = np.minimum(np.minimum(p[0], p[1]), np.minimum(p[2], p[3]))
    hi = np.maximum(np.maximum(p[0], p[1]), np.maximum(p[2], p[3]))
    if np.isnan(lo).any() or np.isnan(hi).any():  # 0 · ±inf somewhere: real factors, product 0
        c = np.where(np.isnan(np.stack(p)), 0.0, np.stack(p))
        lo, hi = c.min(0), c.max(0)
    return _widen(lo, hi)


def _inv(a: Interval) -> Interval:
    lo, hi = a
    with np.errstate(divide="ignore", over="ignore"):
        rlo, rhi = 1.0 / hi, 1.0 / lo
    spans_zero = (lo <= 0) & (hi >= 0)
    rlo = np.where(spans_zero, -_INF, rlo)
    rhi = np.where(spans_zero, _INF, rhi)
    return widen(rlo, rhi)


def _monotone(fn, a: Interval, ulps: int = 4, lo_clip=-_INF, hi_clip=_INF) -> Interval:
    with np.errstate(all="ignore"):
        lo, hi = fn(a[0]), fn(a[1])
    lo, hi = _clean(lo, hi)
    lo, hi = widen(lo, hi, ulps)
    return np.clip(lo, lo_clip, hi_clip), np.clip(hi, lo_clip, hi_clip)


def _even(fn, a: Interval, ulps: int) -> Interval:
    """An even function increasing in |x| (x², |x|, cosh)."""
    lo, hi = a
    with np.errstate(all="ignore"):
        flo, fhi = fn(lo), fn(hi)
    top = np.maximum(flo, fhi)
    f0 = fn(np.zeros_like(lo))  # the minimum, exact (0 for x², |x|; 1 for cosh)
    bottom = np.where(lo >= 0, flo, np.where(hi <= 0, fhi, f0))
    lo_out, hi_out = widen(*_clean(bottom, top), ulps)
    return np.maximum(lo_out, f0), hi_out


def _pow_const(a: Interval, p: float) -> Interval:
    lo, hi = a
    if p == 0:
        return np.ones_like(lo), np.ones_like(hi)
    if float(p).is_integer():
        k = int(p)
        if k > 0 and k % 2 == 0:
            return _even(lambda x: x**k, a, 4)
        if k > 0:
            return _monotone(lambda x: x**k, a)
        pos = _pow_const(a, -k)
        return _inv(pos)
    # Non-integer exponent: defined for x >= 0 only (x < 0 gives NaN, i.e. the whole line).
    neg = lo < 0
    with np.errstate(all="ignore"):
        if p > 0:
            rlo, rhi = np.maximum(lo, 0.0) ** p, np.maximum(hi, 0.0) ** p
        else:
            rlo, rhi = np.maximum(hi, 0.0) ** p, np.maximum(lo, 0.0) ** p
    rlo, rhi = widen(*_clean(rlo, rhi), 4)
    return np.where(neg, -_INF, rlo), np.where(neg, _INF, rhi)


def _pow(a: Interval, b: Interval) -> Interval:
    const = (b[0] == b[1]) & np.all(b[0] == b[0].flat[0]) if b[0].size else np.array(True)
    if np.all(const):
        return _pow_const(a, float(b[0].flat[0]) if b[0].size else 1.0)
    # x^y = exp(y log x) for x > 0; anything else is not bounded here.
    return _monotone(np.exp, _mul(b, _monotone(np.log, a)))


def _trig(a: Interval, shift: float) -> Interval:
    """sin(x + shift) over [lo, hi]: the end values, and ±1 where a crest or trough lies inside."""
    lo, hi = a[0] + shift, a[1] + shift
    with np.errstate(all="ignore"):
        slo, shi = np.sin(lo), np.sin(hi)
    rlo, rhi = np.minimum(slo, shi), np.maximum(slo, shi)
    two_pi = 2 * np.pi
    # crest at π/2 + 2kπ, trough at -π/2 + 2kπ: is there an integer k with the point in [lo, hi]?
    crest = np.floor((hi - np.pi / 2) / two_pi) >= np.ceil((lo - np.pi / 2) / two_pi)
    trough = np.floor((hi + np.pi / 2) / two_pi) >= np.ceil((lo + np.pi / 2) / two_pi)
    wide = ~np.isfinite(lo) | ~np.isfinite(hi) | (hi - lo >= two_pi)
    rhi = np.where(crest | wide, 1.0, rhi)
    rlo = np.where(trough | wide, -1.0, rlo)
    rlo, rhi = widen(rlo, rhi, 4)
    # The shift itself is rounded: widen by its rounding error relative to the argument.
    pad = 4 * np.spacing(np.maximum(np.abs(lo), np.abs(hi)))
    pad = np.where(np.isfinite(pad), pad, 0.0)
    return np.clip(rlo - pad, -1.0, 1.0), np.clip(rhi + pad, -1.0, 1.0)


def _truth(a: Interval) -> Interval:
    """Truth value of a number as an interval in {0, 1}: 1 when nonzero, 0 when zero."""
    lo, hi = a
    sure_true = (lo > 0) | (hi < 0)
    maybe_true = (lo != 0) | (hi != 0)  # not surely false
    return sure_true.astype(float), maybe_true.astype(float)


def _less(a: Interval, b: Interval, strict: bool) -> Interval:
    if strict:
        yes, no = a[1] < b[0], a[0] >= b[1]
    else:
        yes, no = a[1] <= b[0], a[0] > b[1]
    return np.where(yes, 1.0, 0.0), np.where(no, 0.0, 1.0)


def _equal(a: Interval, b: Interval) -> Interval:
    point = (a[0] == a[1]) & (b[0] == b[1]) & (a[0] == b[0])
    apart = (a[1] < b[0]) | (b[1] < a[0])
    return np.where(point, 1.0, 0.0), np.where(apart, 0.0, 1.0)


def _if_else_zero(c: Interval, x: Interval) -> Interval:
    tlo, thi = _truth(c)
    lo = np.where(thi == 0, 0.0, np.where(tlo == 1, x[0], np.minimum(x[0], 0.0)))
    hi = np.where(thi == 0, 0.0, np.where(tlo == 1, x[1], np.maximum(x[1], 0.0)))
    return lo, hi


def _add(a, b):
    return _widen(*_clean(a[0] + b[0], a[1] + b[1]))


def _sub(a, b):
    return _widen(*_clean(a[0] - b[1], a[1] - b[0]))


_UNARY = {
    ca.OP_ASSIGN: lambda a: a,
    ca.OP_NEG: lambda a: (-a[1], -a[0]),
    ca.OP_EXP: lambda a: _monotone(np.exp, a, lo_clip=0.0),
    ca.OP_EXPM1: lambda a: _monotone(np.expm1, a, lo_clip=-1.0),
    ca.OP_LOG: lambda a: _monotone(lambda x: np.log(np.where(x < 0, np.nan, x)), a),
    ca.OP_LOG1P: lambda a: _monotone(lambda x: np.log1p(np.where(x < -1, np.nan, x)), a),
    ca.OP_SQRT: lambda a: _monotone(lambda x: np.sqrt(np.where(x < 0, np.nan, x)), a, 1, lo_clip=0.0),
    ca.OP_SQ: lambda a: _even(np.square, a, 1),
    ca.OP_TWICE: lambda a: (2.0 * a[0], 2.0 * a[1]),
    ca.OP_SIN: lambda a: _trig(a, 0.0),
    ca.OP_COS: lambda a: _trig(a, np.pi / 2),
    ca.OP_TANH: lambda a: _monotone(np.tanh, a, lo_clip=-1.0, hi_clip=1.0),
    ca.OP_SINH: lambda a: _monotone(np.sinh, a),
    ca.OP_COSH: lambda a: _even(np.cosh, a, 4),
    ca.OP_ATAN: lambda a: _monotone(np.arctan, a, lo_clip=-np.pi / 2, hi_clip=np.pi / 2),
    ca.OP_ASINH: lambda a: _monotone(np.arcsinh, a),
    ca.OP_ATANH: lambda a: _monotone(lambda x: np.arctanh(np.clip(x, -1.0, 1.0)), a),
    ca.OP_ERF: lambda a: _monotone(lambda x: np.vectorize(__import__("math").erf)(x), a, 8, -1.0, 1.0),
    ca.OP_FABS: lambda a: _even(np.abs, a, 0),
    ca.OP_INV: _inv,
    ca.OP_SIGN: lambda a: (np.sign(a[0]), np.sign(a[1])),
    ca.OP_FLOOR: lambda a: (np.floor(a[0]), np.floor(a[1])),
    ca.OP_CEIL: lambda a: (np.ceil(a[0]), np.ceil(a[1])),
    ca.OP_NOT: lambda a: (1.0 - _truth(a)[1], 1.0 - _truth(a)[0]),
}

_BINARY = {
    ca.OP_ADD: _add,
    ca.OP_SUB: _sub,
    ca.OP_MUL: _mul,
    ca.OP_DIV: lambda a, b: _mul(a, _inv(b)),
    ca.OP_POW: _pow,
    ca.OP_CONSTPOW: _pow,
    ca.OP_FMIN: lambda a, b: (np.minimum(a[0], b[0]), np.minimum(a[1], b[1])),
    ca.OP_FMAX: lambda a, b: (np.maximum(a[0], b[0]), np.maximum(a[1], b[1])),
    ca.OP_LT: lambda a, b: _less(a, b, True),
    ca.OP_LE: lambda a, b: _less(a, b, False),
    ca.OP_EQ: _equal,
    ca.OP_NE: lambda a, b: (1.0 - _equal(a, b)[1], 1.0 - _equal(a, b)[0]),
    ca.OP_AND: lambda a, b: (np.minimum(_truth(a)[0], _truth(b)[0]), np.minimum(_truth(a)[1], _truth(b)[1])),
    ca.OP_OR: lambda a, b: (np.maximum(_truth(a)[0], _truth(b)[0]), np.maximum(_truth(a)[1], _truth(b)[1])),
    ca.OP_IF_ELSE_ZERO: _if_else_zero,
    ca.OP_HYPOT: lambda a, b: _monotone(np.sqrt, _add(_even(np.square, a, 1), _even(np.square, b, 1)), 1),
}

_NAMES = {getattr(ca, k): k[3:].lower() for k in dir(ca) if k.startswith("OP_")}


class IntervalFunction:
    """Natural interval extension of an SX ``casadi.Function`` with dense column inputs.

    Parameters
    ----------
    function : casadi.Function
        Built from SX expressions (MX Functions are expanded first).

    Calling it with one ``(lo, hi)`` pair per input, each an array of shape (numel_i, N) (a 1-D
    array is N values of a scalar input, or one box of a vector input shared by all N), returns
    one ``(lo, hi)`` pair per output, each of shape (numel_o, N): for every column, the output
    interval contains f(x) for every x in the box.
    """

    def __init__(self, function: ca.Function):
        if not function.is_a("SXFunction"):
            function = function.expand()
        self.function = function
        self._code = []
        # Value identity of every instruction's result (inputs and constants by what they are),
        # to recognise two constructs whose parts are correlated (see _patterns).
        ident: list = []
        holder: dict[int, object] = {}
        for k in range(function.n_instructions()):
            op = function.instruction_id(k)
            if op not in _UNARY and op not in _BINARY and op not in (ca.OP_CONST, ca.OP_INPUT, ca.OP_OUTPUT):
                raise ValueError(
                    f"{function.name()}: operation {_NAMES.get(op, op)!r} has no interval extension here"
                )
            arg = tuple(function.instruction_input(k))
            res = tuple(function.instruction_output(k))
            const = function.instruction_constant(k) if op == ca.OP_CONST else None
            if op == ca.OP_INPUT:
                me = ("in", arg[0], arg[1])
            elif op == ca.OP_CONST:
                me = ("const", const)
            else:
                me = (op, *(holder.get(w) for w in arg)) if op != ca.OP_OUTPUT else None
            ident.append(me)
            self._code.append([op, arg, res, const, None])
            if op != ca.OP_OUTPUT:
                holder[res[0]] = k
        self._patterns(ident)
        self._n_work = function.sz_w()
        self._in_numel = [function.numel_in(i) for i in range(function.n_in())]
        self._in_nz = [function.sparsity_in(i).find() for i in range(function.n_in())]
        self._out_numel = [function.numel_out(i) for i in range(function.n_out())]
        self._out_nz = [function.sparsity_out(i).find() for i in range(function.n_out())]

    def _patterns(self, ident: list) -> None:
        """Mark the two correlated constructs CasADi builds, so their enclosures stay tight.

        * ``if_else(c, a, b)`` is ``if_else_zero(c, a) + if_else_zero(!c, b)``: the sum is a or b,
          so when c is undecided its enclosure is hull(a, b), not hull(0, a) + hull(0, b).
        * The derivative of fmin/fmax divides by ``(x <= y) + (y <= x)``, which is ≥ 1 for every
          real x, y (at least one comparison holds), not [0, 2].
        """

        def producer(k, w):
            return ident[k][1 + w] if ident[k] else None

        comparisons = (ca.OP_LE, ca.OP_LT)
        for k, (op, _arg, _res, _c, _tag) in enumerate(self._code):
            if op == ca.OP_MUL:  # a product with a constant factor is a scaling
                for side in (0, 1):
                    src = producer(k, side)
                    if src is not None and ident[src][0] == "const":
                        self._code[k][4] = ("scale", 1 - side, float(ident[src][1]))
                        break
            if op != ca.OP_ADD:
                continue
            i, j = producer(k, 0), producer(k, 1)
            if i is None or j is None:
                continue
            oi, oj = self._code[i][0], self._code[j][0]
            if oi == ca.OP_IF_ELSE_ZERO and oj == ca.OP_IF_ELSE_ZERO:
                ci, cj = producer(i, 0), producer(j, 0)
                negated = lambda x, y: self._code[y][0] == ca.OP_NOT and ident[producer(y, 0)] == ident[x]  # noqa: E731
                if ci is not None and cj is not None and (negated(ci, cj) or negated(cj, ci)):
                    self._code[i][4] = ("keep",)
                    self._code[j][4] = ("keep",)
                    self._code[k][4] = ("select", i, j)
            elif oi in comparisons and oj in comparisons and ca.OP_LE in (oi, oj):
                a_i, b_i = ident[i][1], ident[i][2]
                a_j, b_j = ident[j][1], ident[j][2]
                if a_i is not None and ident[a_i] == ident[b_j] and ident[b_i] == ident[a_j]:
                    self._code[k][4] = ("at_least_one",)

    @property
    def n_instructions(self) -> int:
        return len(self._code)

    def __call__(self, *inputs: Interval) -> list[Interval]:
        if len(inputs) != len(self._in_numel):
            raise ValueError(
                f"{self.function.name()}: expected {len(self._in_numel)} inputs, got {len(inputs)}"
            )
        cols = 1
        boxes = []
        for i, (lo, hi) in enumerate(inputs):
            lo = np.asarray(lo, dtype=float)
            hi = np.asarray(hi, dtype=float)
            if lo.ndim == 1:  # a scalar input over N boxes, or one box for a vector input
                shape = (1, lo.size) if self._in_numel[i] == 1 else (lo.size, 1)
                lo, hi = lo.reshape(shape), hi.reshape(shape)
            if lo.shape[0] != self._in_numel[i]:
                name, want = self.function.name(), self._in_numel[i]
                raise ValueError(f"{name}: input {i} has {lo.shape[0]} entries, expected {want}")
            cols = max(cols, lo.shape[1])
            boxes.append((lo, hi))
        work: list[Interval | None] = [None] * self._n_work
        outs = [
            (np.zeros((m, cols)), np.zeros((m, cols))) for m in self._out_numel
        ]  # structural zeros stay [0, 0]
        ones = np.ones(cols)
        kept: dict[int, tuple] = {}
        # One floating-point error state for the whole replay (every operation handles its own
        # infinities and NaN explicitly), instead of one per operation.
        with np.errstate(all="ignore"):
            self._replay(boxes, work, outs, ones, kept, cols)
        return outs

    def _replay(self, boxes, work, outs, ones, kept, cols) -> None:
        for k, (op, arg, res, const, tag) in enumerate(self._code):
            if op == ca.OP_CONST:
                work[res[0]] = (const * ones, const * ones)
            elif op == ca.OP_INPUT:
                lo, hi = boxes[arg[0]]
                row = self._in_nz[arg[0]][arg[1]]
                work[res[0]] = (np.broadcast_to(lo[row], (cols,)), np.broadcast_to(hi[row], (cols,)))
            elif op == ca.OP_OUTPUT:
                lo, hi = work[arg[0]]
                row = self._out_nz[res[0]][res[1]]
                outs[res[0]][0][row] = lo
                outs[res[0]][1][row] = hi
            elif op in _UNARY:
                work[res[0]] = _UNARY[op](work[arg[0]])
            elif tag is None:
                work[res[0]] = _BINARY[op](work[arg[0]], work[arg[1]])
            elif tag[0] == "scale":
                lo, hi = work[arg[tag[1]]]
                v = tag[2]
                lo, hi = (v * lo, v * hi) if v >= 0 else (v * hi, v * lo)
                work[res[0]] = _widen(*_clean(np.where(v == 0, 0.0, lo), np.where(v == 0, 0.0, hi)))
            elif tag[0] == "keep":  # if_else_zero of a selection: remember the condition and value
                kept[k] = (_truth(work[arg[0]]), work[arg[1]])
                work[res[0]] = _if_else_zero(work[arg[0]], work[arg[1]])
            elif tag[0] == "select":
                (ti, vi), (_tj, vj) = kept.pop(tag[1]), kept.pop(tag[2])
                total = _add(work[arg[0]], work[arg[1]])
                undecided = (ti[0] == 0) & (ti[1] == 1)
                work[res[0]] = (
                    np.where(undecided, np.minimum(vi[0], vj[0]), total[0]),
                    np.where(undecided, np.maximum(vi[1], vj[1]), total[1]),
                )
            else:  # at_least_one: a sum of complementary comparisons
                lo, hi = _add(work[arg[0]], work[arg[1]])
                work[res[0]] = (np.maximum(lo, 1.0), hi)


def point(values: Sequence[float] | np.ndarray) -> Interval:
    """A degenerate interval [v, v]."""
    v = np.asarray(values, dtype=float)
    return v, v


def mul_rows(a: Interval, s: Interval) -> Interval:
    """Interval product of rows a = (lo, hi), shape (k, N), with scalar intervals s, shape (N,)."""
    with np.errstate(invalid="ignore", over="ignore"):
        return _mul(a, s)


def picard(rhs: IntervalFunction, a, b, start: Interval, guess: Interval, *extra, iterations: int = 3):
    """Enclosures of the solutions of ẏ = F(t, y, *extra) over [a, b] from y(a) ∈ ``start``.

    The a-priori enclosure theorem (Picard–Lindelöf): if ``start`` + [0, h]·F([a, b], B) ⊆ B for
    a box B, every solution from ``start`` stays in B on [a, b], hence in that image. B starts as
    ``guess`` (e.g. the hull of the computed solution's values) and is grown a few times.

    Parameters
    ----------
    rhs : IntervalFunction
        Inputs (t, y, *extra); output ẏ.
    a, b : (N,) arrays
        Cell ends.
    start, guess : (lo, hi) pairs of shape (m, N)

    Returns
    -------
    enclosure : (lo, hi) of shape (m, N), the whole line where ``ok`` is False
    ok : (N,) bool
    """
    h = b - a
    t_box = (a, b)  # the cell ends are exact floats: the cell itself needs no widening
    box = guess
    width = box[1] - box[0]
    box = (box[0] - width, box[1] + width)
    n = h.size
    ok = np.zeros(n, dtype=bool)
    out = (np.full_like(box[0], -np.inf), np.full_like(box[1], np.inf))
    step = (np.zeros_like(h), h)
    for it in range(iterations):
        # Only the cells still open are evaluated again (all of them in the first round).
        cols = slice(None) if it == 0 else np.flatnonzero(~ok)
        (dy,) = rhs(
            (t_box[0][cols], t_box[1][cols]),
            (box[0][:, cols], box[1][:, cols]),
            *(_columns(e, cols, n) for e in extra),
        )
        inc = mul_rows(dy, (step[0][cols], step[1][cols]))
        new = widen(start[0][:, cols] + inc[0], start[1][:, cols] + inc[1])
        inside = np.all((new[0] >= box[0][:, cols]) & (new[1] <= box[1][:, cols]), axis=0) & np.all(
            np.isfinite(new[0]) & np.isfinite(new[1]), axis=0
        )
        idx = np.arange(n)[cols][inside]
        out[0][:, idx], out[1][:, idx] = new[0][:, inside], new[1][:, inside]
        ok[idx] = True
        if ok.all():
            break
        grow = new[1] - new[0]
        grown = hull((box[0][:, cols], box[1][:, cols]), new)
        open_ = np.arange(n)[cols][~inside]
        box = (box[0].copy(), box[1].copy())
        box[0][:, open_] = (grown[0] - grow)[:, ~inside]
        box[1][:, open_] = (grown[1] + grow)[:, ~inside]
    return out, ok


def _columns(iv: Interval, cols, n: int) -> Interval:
    """The columns ``cols`` of an (m, n) interval argument (a shared 1-D box passes unchanged)."""
    lo, hi = iv
    if np.ndim(lo) == 2 and np.shape(lo)[1] == n:
        return lo[:, cols], hi[:, cols]
    return lo, hi
