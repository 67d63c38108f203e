"""Proven per-cell bounds of a tube's motion: centre c, half-width r, ċ, ṙ, c̈ over a fine grid.

The bounds come from interval enclosures of the tube's CasADi expressions over the cells
(:mod:`stt_sym.verify.intervals`; Picard enclosures of z for adaptive tubes, as in
:mod:`stt_sym.verify.certify`), so every bound holds over the whole cell, not only at samples.
The sampled-data certificate (:mod:`stt_sym.verify.sampled`) reads its tick windows from them.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from stt_sym.memo import memo
from stt_sym.tubes.base import Tube
from stt_sym.verify.certify import intersect, mean_value, z_enclosures
from stt_sym.verify.intervals import IntervalFunction
from stt_sym.verify.pieces import PieceIntervals, by_pieces

# --- tube kinematics ---------------------------------------------------------------------------


@dataclass(frozen=True)
class TubeKinematics:
    """Per cell of a fine grid on [0, t_end]: bounds of the centre c, half-width r and their speeds.

    Arrays are (M, n) for M cells; ``e0`` is |e(0)| at the task's x0.
    """

    t: np.ndarray
    c_min: np.ndarray
    c_max: np.ndarray
    r_min: np.ndarray
    r_max: np.ndarray
    cdot: np.ndarray
    rdot: np.ndarray
    cddot: np.ndarray
    cdot_lo: np.ndarray
    cdot_hi: np.ndarray
    e0: np.ndarray
    build_time_s: float
    _window_cache: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def tau(self) -> float:
        return float(self.t[1] - self.t[0])

    def windows(self, period: float, n_ticks: int):
        """Per tick window [k h, (k+1) h], k < n_ticks: the fields of :class:`_Window` (cached)."""
        key = (float(period), int(n_ticks))
        if key not in self._window_cache:
            self._window_cache[key] = self._windows(period, n_ticks)
        return self._window_cache[key]

    def _windows(self, period: float, n_ticks: int):
        tau = self.tau
        m = math.ceil(period / tau) + 1  # cells a window can touch
        # Rounded down: a window may start in the cell before, never after (conservative).
        start = np.maximum(np.floor(np.arange(n_ticks) * period / tau - 1e-9).astype(int), 0)
        need = start[-1] + m
        out = []
        for arr, red in (
            (self.c_min, np.min),
            (self.c_max, np.max),
            (self.r_min, np.min),
            (self.r_max, np.max),
            (self.cdot, np.max),
            (self.rdot, np.max),
            (self.cddot, np.max),
            (self.cdot_lo, np.min),
            (self.cdot_hi, np.max),
        ):
            if need > arr.shape[0]:  # past the grid the tube is at rest: repeat the last cell
                arr = np.vstack([arr, np.repeat(arr[-1:], need - arr.shape[0], axis=0)])
            view = np.lib.stride_tricks.sliding_window_view(arr[:need], m, axis=0)  # (need-m+1, n, m)
            out.append(red(view[start], axis=-1))
        return tuple(out)


#: Proven tube motion by (tube, t_end): the grid's cells depend on t_end, so a grid built for a
#: longer horizon would give other (equally sound) bounds, and results would depend on call order.
_KIN = memo("kinematics", 64, "proven per-cell tube motion by (tube, horizon)")


def _flow_functions(tube: Tube) -> tuple[ca.Function, ca.Function]:
    """(over cells, at midpoints): the first gives (c, r, ċ, ṙ, c̈[, r̈]), the second (c, r, ṙ).

    r̈ only serves the mean-value form of ṙ, used only for tubes without ODE state; the others
    leave it out (their enclosure of r̈ is the whole line). The midpoint function has only what
    the mean-value form starts from, so it is a fraction of the cell function's work.
    """
    t, z = ca.SX.sym("t"), ca.SX.sym("z", tube.nz)
    lo, up, zd = tube.lower_expr(t, z), tube.upper_expr(t, z), tube.rhs_expr(t, z)

    def along(e):  # d/dt along the tube's own flow
        return ca.jacobian(e, t) + (ca.jtimes(e, z, zd) if tube.nz else 0)

    cells, mid = _flow(tube, lo, up, along)
    return ca.Function("tube_kin", [t, z], cells), ca.Function("tube_kin_mid", [t, z], mid)


def _flow(tube: Tube, lo, up, along) -> tuple[list, list]:
    """The outputs of :func:`_flow_functions` from γ_L, γ_U and ``along`` (d/dt of an expression):
    on the tube's own expressions, or on a piece's form (:func:`_flow_builders`)."""
    c = 0.5 * (lo + up)
    cd = along(c)
    if type(tube)._upper is Tube._upper:
        # γ_U = γ_L + w by construction: r = w/2 and ṙ = r̈ = 0 exactly, so the (large) expressions
        # of r and its derivatives are not evaluated at all.
        r = ca.DM(0.5 * np.asarray(tube.width, dtype=float).reshape(-1, 1))
        zero = ca.DM.zeros(tube.n, 1)
        return [c, r, cd, zero, along(cd), zero], [c, r, zero]
    r = 0.5 * (up - lo)
    rd = along(r)
    return [c, r, cd, rd, along(cd)] + ([] if tube.nz else [along(rd)]), [c, r, rd]


#: Sub-cells per split and split levels of a cell whose Picard enclosure does not close.
_SPLIT, _SPLIT_LEVELS = 16, 4


def _cell_enclosures(tube: Tube, a: np.ndarray, b: np.ndarray, depth: int = 0):
    """Interval enclosures of (c, r, ċ, ṙ, c̈, r̈) over every cell [a_i, b_i], six (lo, hi) pairs (n, N).

    The natural interval extension of the CasADi expressions (:mod:`stt_sym.verify.intervals`) with
    t ranging over the cell and, for adaptive tubes, z over a Picard enclosure of the tube ODE's
    solution from the integrated z(a) (the certifier's :func:`stt_sym.verify.certify.z_enclosures`);
    c, r and ṙ are also enclosed in mean-value form (value at the midpoint ± half the cell times
    the derivative's enclosure) and the two are intersected. Cells whose Picard iteration does
    not close are split in ``_SPLIT`` (16), up to 4 levels (a 65536-fold refinement: the adaptive
    tube's gains grow without bound towards its singular times); what still does not close is the
    whole line.
    """

    if by_pieces(tube):
        return _piece_enclosures(tube, a, b)
    fun, at = _interval_flow(tube)
    z_box, zm, ok = z_enclosures(tube, _interval_rhs(tube) if tube.nz else None, a, b)
    out = list(fun((a, b), z_box))  # the cell ends are exact floats: no widening needed
    if len(out) == 5:  # r̈ not enclosed (see _flow_functions)
        out.append((np.full_like(out[1][0], -np.inf), np.full_like(out[1][1], np.inf)))
    if not tube.nz:  # mean-value form at the exact midpoint (z is exact there only without ODE)
        mid = 0.5 * (a + b)
        at_mid = at((mid, mid), (zm, zm))  # (c, r, ṙ)
        for j, dj, k in ((0, 2, 0), (1, 3, 1), (3, 5, 2)):  # c via ċ, r via ṙ, ṙ via r̈
            out[j] = intersect(out[j], mean_value(at_mid[k], out[dj], a, b))
    bad = np.flatnonzero(~ok)
    if bad.size:
        if depth >= _SPLIT_LEVELS:
            for j in range(6):
                out[j][0][:, bad], out[j][1][:, bad] = -np.inf, np.inf
        else:
            edges = a[bad, None] + (b[bad] - a[bad])[:, None] * np.linspace(0, 1, _SPLIT + 1)[None, :]
            sub = _cell_enclosures(tube, edges[:, :-1].ravel(), edges[:, 1:].ravel(), depth + 1)
            for j in range(6):
                lo = sub[j][0].reshape(-1, bad.size, _SPLIT).min(axis=2)
                hi = sub[j][1].reshape(-1, bad.size, _SPLIT).max(axis=2)
                out[j][0][:, bad], out[j][1][:, bad] = lo, hi
    return out


def _flow_builders(tube: Tube):
    """:func:`_flow_functions` as builders on a piece's form (no ODE state: d/dt is ∂/∂t): for
    the cells, for the midpoint."""

    def cells(t, lo, up):
        return _flow(tube, lo, up, lambda e: ca.jacobian(e, t))[0]

    def mid(t, lo, up):
        return _flow(tube, lo, up, lambda e: ca.jacobian(e, t))[1]

    return cells, mid


def _piece_enclosures(tube: Tube, a: np.ndarray, b: np.ndarray):
    """:func:`_cell_enclosures` for a tube with pieces and no ODE state: each cell enclosed by the
    forms of the pieces it meets only (:class:`stt_sym.verify.pieces.PieceIntervals`), with the
    same mean-value intersection at the exact midpoint."""
    fun, at = _PIECE_FLOW.get_or_make(tube, lambda: _piece_flow(tube))
    out = list(fun(a, b))
    m = 0.5 * (a + b)
    at_mid = at(m, m)  # (c, r, ṙ)
    for j, dj, k in ((0, 2, 0), (1, 3, 1), (3, 5, 2)):  # c via ċ, r via ṙ, ṙ via r̈
        out[j] = intersect(out[j], mean_value(at_mid[k], out[dj], a, b))
    return out


def _piece_flow(tube: Tube):
    cells, mid = _flow_builders(tube)
    return PieceIntervals(tube, cells, "tube_kin"), PieceIntervals(tube, mid, "tube_kin_mid")


_PIECE_FLOW = memo("kinematics-pieces", 64, "piecewise interval flow functions by tube")
_INTERVAL_FLOW = memo("kinematics-flow", 64, "interval flow functions by tube")


def _interval_rhs(tube: Tube):
    """The interval extension of the tube ODE's right-hand side ż(t, z) (cached per tube)."""

    def make():
        t, z = ca.SX.sym("t"), ca.SX.sym("z", tube.nz)
        return IntervalFunction(ca.Function("tube_rhs_box", [t, z], [tube.rhs_expr(t, z)]))

    return _INTERVAL_RHS.get_or_make(tube, make)


_INTERVAL_RHS = memo("kinematics-rhs", 64, "interval tube-ODE right-hand sides by tube")


def _interval_flow(tube: Tube):
    """Interval extensions of :func:`_flow_functions` (cached per tube)."""

    return _INTERVAL_FLOW.get_or_make(tube, lambda: tuple(IntervalFunction(f) for f in _flow_functions(tube)))


def kinematics(tube: Tube, t_end: float | None = None) -> TubeKinematics:
    """Proven per-cell bounds of the tube's centre, half-width and speeds (cached per tube and t_end).

    The grid spacing τ is an eighth of the tube's shortest time scale (v, δt), at most 0.02 s:
    small cells keep the interval enclosures (:func:`_cell_enclosures`) tight. Every bound holds
    over its whole cell, so a window's bound is the extreme over the cells it touches.
    """
    t_end = float(t_end if t_end is not None else tube.plan.t_end)
    return _KIN.get_or_make((tube, t_end), lambda: _kinematics(tube, t_end))


def _kinematics(tube: Tube, t_end: float) -> TubeKinematics:
    spec = tube.plan.spec
    c0 = time.perf_counter()
    o = tube.plan.options
    scale = float(getattr(tube, "time_scale", min(o.v, o.delta_t)))
    t_cover = t_end + 1.0  # ticks may end past t_end (n_ticks = round(t_end/h)); beyond, at rest
    n_cells = int(min(max(math.ceil(t_cover / (scale / 8)), math.ceil(t_cover / 0.02)), 400_000))
    ts = np.linspace(0.0, t_cover, n_cells + 1)
    c, r, cd, rd, cdd, _ = _cell_enclosures(tube, ts[:-1], ts[1:])
    if type(tube)._upper is Tube._upper:  # γ_U = γ_L + w by construction: r = w/2, ṙ = 0 exactly
        half_w = np.broadcast_to(0.5 * np.asarray(tube.width, dtype=float)[:, None], r[0].shape)
        r, rd = (half_w, half_w), (0.0 * half_w, 0.0 * half_w)

    def mag(iv):  # sup |.| over the cell (inf where no enclosure closed)
        return np.maximum(np.abs(iv[0]), np.abs(iv[1])).T

    def ends(iv):
        return iv[0].T, iv[1].T

    c_min, c_max = ends(c)
    r_min, r_max = ends(r)
    z0 = np.asarray(tube.z0, dtype=float)
    lo0, up0 = (np.asarray(v).ravel() for v in tube.bounds(0.0, z0))
    e0 = np.abs((spec.x0_array - 0.5 * (lo0 + up0)) / (0.5 * (up0 - lo0)))
    cd_lo, cd_hi = ends(cd)
    kin = TubeKinematics(
        ts, c_min, c_max, r_min, r_max, mag(cd), mag(rd), mag(cdd), cd_lo, cd_hi, e0, time.perf_counter() - c0
    )
    return kin
