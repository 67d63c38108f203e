"""Interval enclosures of a tube's expressions piece by piece in time.

A tube with :meth:`~stt_sym.tubes.Tube.pieces` (the closed-form and the minimum-effort tube) is,
on piece i, the form ``forms[form_of[i]](τ, params[i])`` — in value the tube's own expression
there. The natural interval extension of the whole expression evaluates every piece's branch on
every cell (the spline tube: all its segments, then the ``if_else`` chain keeps one), so its cost
grows with the number of pieces. Here each cell is enclosed by the forms of the pieces it meets
only: a cell inside one piece by that piece's form with its parameters (exact reals, so a point
interval), a cell that a break cuts into sub-cells, one per piece, and their hull. A held piece
(the tube at rest, τ = hold) has the form's value at τ = hold and time derivatives exactly 0.

Soundness: on the closure of a piece the form equals the tube (the tubes with pieces are
continuous, and each form is the tube's expression with what is constant on the piece folded),
so an enclosure of the form over a sub-cell encloses the tube there, and the hull over the
sub-cells encloses it over the cell.
"""

from __future__ import annotations

import weakref
from collections.abc import Callable, Sequence

import casadi as ca
import numpy as np

from stt_sym.tubes.base import Pieces, Tube
from stt_sym.verify.intervals import Interval, IntervalFunction

__all__ = ["PieceIntervals", "by_pieces"]


def by_pieces(tube: Tube) -> bool:
    """Whether enclosures piece by piece pay: a tube without ODE state whose pieces share one
    table-driven form (the spline tube: one segment's polynomial instead of all of them per cell).
    A tube with a form per piece (the closed-form tube) costs about the same either way and keeps
    the whole expression."""
    if tube not in _BY_PIECES:  # (pieces() builds the forms: decided once per tube)
        pieces = None if tube.nz else tube.pieces()
        _BY_PIECES[tube] = pieces is not None and len(pieces.forms) == 1 and pieces.count > 2
    return _BY_PIECES[tube]


_BY_PIECES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


class PieceIntervals:
    """Enclosures over cells of ``build(t, γ_L, γ_U)``, evaluated piece by piece.

    Parameters
    ----------
    tube : Tube
        A tube without ODE state whose :meth:`~stt_sym.tubes.Tube.pieces` is not None.
    build : callable(t, lo, up) -> list of SX
        The outputs as expressions of the SX time ``t`` and the tube's bounds on it.
    rates : sequence of bool
        Which outputs are time derivatives (0 on a held piece).
    """

    def __init__(self, tube: Tube, build: Callable, rates: Sequence[bool], name: str = "pieces"):
        pieces = tube.pieces()
        if pieces is None or tube.nz:
            raise ValueError(f"{tube.kind} tube: no pieces to enclose piece by piece")
        self.pieces: Pieces = pieces
        self.rates = tuple(bool(r) for r in rates)
        params = np.asarray(pieces.params, dtype=float).reshape(pieces.count, -1)
        self._params = params
        t = ca.SX.sym("t")
        p = ca.SX.sym("p", params.shape[1])
        self.funs = []
        for k, form in enumerate(pieces.forms):
            lo, up = form(t, p)
            outs = list(build(t, lo, up))
            if len(outs) != len(self.rates):
                raise ValueError("rates: one flag per output expected")
            self.funs.append(IntervalFunction(ca.Function(f"{name}_form{k}", [t, p], outs)))
        self._numel = [self.funs[0].function.numel_out(i) for i in range(len(self.rates))]

    def __call__(self, a: np.ndarray, b: np.ndarray) -> list[Interval]:
        """One (lo, hi) pair per output, each (numel, N), enclosing the output over [a_i, b_i]."""
        a = np.asarray(a, dtype=float)
        b = np.asarray(b, dtype=float)
        N = a.size
        breaks = np.asarray(self.pieces.breaks, dtype=float)
        # Piece of a (breaks[i-1] <= a < breaks[i]) and the piece whose closure ends at or after b.
        pa = np.searchsorted(breaks, a, side="right")
        pb = np.searchsorted(breaks, b, side="left")
        first, last = np.minimum(pa, pb), np.maximum(pa, pb)
        count = last - first + 1
        cell = np.repeat(np.arange(N), count)
        piece = np.repeat(first, count) + (np.arange(cell.size) - np.repeat(np.cumsum(count) - count, count))
        lo_edge = np.concatenate([[-np.inf], breaks])[piece]
        hi_edge = np.concatenate([breaks, [np.inf]])[piece]
        sa = np.maximum(a[cell], lo_edge)
        sb = np.minimum(b[cell], hi_edge)
        sb = np.maximum(sa, sb)  # a point cell on a break: both pieces at that point
        out = [(np.full((m, N), np.inf), np.full((m, N), -np.inf)) for m in self._numel]
        form_of = np.asarray(self.pieces.form_of)[piece]
        hold = np.asarray(self.pieces.hold, dtype=float)[piece]
        held = np.isfinite(hold)
        for k, fun in enumerate(self.funs):
            for on_hold in (False, True):
                sel = np.flatnonzero((form_of == k) & (held == on_hold))
                if not sel.size:
                    continue
                P = self._params[piece[sel]].T
                ta, tb = (hold[sel], hold[sel]) if on_hold else (sa[sel], sb[sel])
                res = fun((ta, tb), (P, P))
                for j, (lo, hi) in enumerate(res):
                    if on_hold and self.rates[j]:  # the tube is at rest on a held piece
                        lo, hi = np.zeros_like(lo), np.zeros_like(hi)
                    np.minimum.at(out[j][0].T, cell[sel], lo.T)
                    np.maximum.at(out[j][1].T, cell[sel], hi.T)
        return out
