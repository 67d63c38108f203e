"""Sampled-data STT: a certificate for a control period h, the rate-aware law, held-input runs.

A deployed controller applies u_k = u(t_k, x_k) and holds it for h. Per dimension i, with the
tube's centre c_i, half-width r_i and normalised error e_i = (x_i - c_i)/r_i, the certificate decides
whether |e_i| ≤ ē_i < 1 is invariant for the held-input loop over the whole horizon, including
between ticks, for every plant with the model's *stated bounds* (g_ii ∈ [g_lo, g_hi],
|g_ij| ≤ ḡ_ij, |f_i| ≤ F̄_i over the box the tube visits) and every disturbance |w_i| ≤ w̄. The
argument is in docs/design.md; in short, over the tick [t_k, t_k + s], s ≤ h,

    y_i(t_k + s) = y_i(t_k) + u_i ∫ g_ii + ∫ d_i,   y = x - c,
    d_i = f_i + Σ_{j≠i} g_ij u_j + w_i - ċ_i,   |d_i| ≤ D_i = F̄_i + w̄ + max|ċ_i| + Σ_j ḡ_ij |u_j|max,

so with u_i = -sign(e) |u_i| and ∫ g_ii ∈ [g_lo s, g_hi s], y(t_k + s) lies in an interval whose
ends are affine in s; |y| ≤ ē r(t_k + s), with r(t_k + s) ≥ r(t_k) - max|ṙ| s, therefore holds on
the whole tick when it holds at s = h. Normalised by r(t_k), for e = |e_k| ∈ [0, ē] (the laws are
odd) it is the pair of one-dimensional conditions

    (A)  e - k_lo ψ(e) + δ ≤ ē,     (B)  e - k_hi ψ(e) - δ ≥ -ē,

with k = h g scale(r)/r and δ = h (D + ē max|ṙ|)/r, checked per tick window on an e-grid with a
Lipschitz margin. The coupling (|u_j|max and the box where g and f are bounded depend on ē) is a
fixed point in ē, searched from below; whatever the search finds is verified once more, and only
that verification decides.

The tube's motion (c, r, max|ċ|, max|ṙ|, max|c̈| per window) comes from interval enclosures of
the tube's CasADi expressions over the cells of a fine grid (:mod:`stt_sym.intervals`; Picard
enclosures of z for adaptive tubes, as in :mod:`stt_sym.certify`), so every bound holds over the
whole window, not only at samples.
"""

from __future__ import annotations

import itertools
import math
import time
import weakref
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from stt_sym.control import Law, STTController
from stt_sym.metrics import evaluate
from stt_sym.systems import ControlAffineSystem
from stt_sym.tubes.base import Tube

__all__ = [
    "HeldRun",
    "LimitResult",
    "SampledCertificate",
    "TubeKinematics",
    "auto_family",
    "certify_sampled",
    "design_law",
    "kinematics",
    "largest_disturbance",
    "largest_period",
    "scaled_family",
    "simulate_held",
]

#: Candidate invariant levels ē (the search grid; the check itself is exact up to its margin).
_E_GRID = np.concatenate([np.linspace(0.002, 0.1, 50), np.linspace(0.102, 0.998, 449)])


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


_KIN_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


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

    c = 0.5 * (lo + up)
    cd = along(c)
    if type(tube)._upper is Tube._upper:
        # γ_U = γ_L + w by construction: r = w/2 and ṙ = r̈ = 0 exactly, so the (large) expressions
        # of r and its derivatives are not evaluated at all.
        r = ca.DM(0.5 * np.asarray(tube.width, dtype=float).reshape(-1, 1))
        zero = ca.DM.zeros(tube.n, 1)
        cells = ca.Function("tube_kin", [t, z], [c, r, cd, zero, along(cd), zero])
        return cells, ca.Function("tube_kin_mid", [t, z], [c, r, zero])
    r = 0.5 * (up - lo)
    rd = along(r)
    outs = [c, r, cd, rd, along(cd)] + ([] if tube.nz else [along(rd)])
    return ca.Function("tube_kin", [t, z], outs), ca.Function("tube_kin_mid", [t, z], [c, r, rd])


#: Sub-cells per split and split levels of a cell whose Picard enclosure does not close.
_SPLIT, _SPLIT_LEVELS = 16, 4


def _cell_enclosures(tube: Tube, a: np.ndarray, b: np.ndarray, depth: int = 0):
    """Interval enclosures of (c, r, ċ, ṙ, c̈, r̈) over every cell [a_i, b_i], six (lo, hi) pairs (n, N).

    The natural interval extension of the CasADi expressions (:mod:`stt_sym.intervals`) with
    t ranging over the cell and, for adaptive tubes, z over a Picard enclosure of the tube ODE's
    solution from the integrated z(a) (the certifier's construction, :mod:`stt_sym.certify`);
    c, r and ṙ are also enclosed in mean-value form (value at the midpoint ± half the cell times
    the derivative's enclosure) and the two are intersected. Cells whose Picard iteration does
    not close are split in ``_SPLIT`` (16), up to 4 levels (a 65536-fold refinement: the adaptive
    tube's gains grow without bound towards its singular times); what still does not close is the
    whole line.
    """
    from stt_sym.certify import _PICARD_ITERATIONS, Z_TOLERANCE
    from stt_sym.intervals import hull, mul_rows, picard, widen

    n_cells = a.size
    fun, at = _interval_flow(tube)
    mid = 0.5 * (a + b)
    ok = np.ones(n_cells, dtype=bool)
    if tube.nz:
        rhs = _interval_rhs(tube)
        times = np.unique(np.concatenate([a, mid, b]))
        zs = tube.integrate_z(np.concatenate([[0.0], times]) if times[0] > 0 else times).T[:, -times.size :]
        za, zm, zb = (zs[:, np.searchsorted(times, x)] for x in (a, mid, b))
        pad_a = Z_TOLERANCE * (1 + np.abs(za))
        za_box = widen(za - pad_a, za + pad_a)
        guess = hull(hull(za_box, (zm, zm)), (zb, zb))
        pad = Z_TOLERANCE * (1 + np.abs(guess[0]))
        z_box, ok = picard(rhs, a, b, za_box, (guess[0] - pad, guess[1] + pad), iterations=_PICARD_ITERATIONS)
        z_mid = (zm, zm)
    else:
        z_box = z_mid = (np.zeros((0, n_cells)), np.zeros((0, n_cells)))
    out = list(fun(widen(a, b), z_box))
    if len(out) == 5:  # r̈ not enclosed (see _flow_functions)
        out.append((np.full_like(out[1][0], -np.inf), np.full_like(out[1][1], np.inf)))
    if not tube.nz:  # mean-value form at the exact midpoint (z is exact there only without ODE)
        at_mid = at(widen(mid, mid), z_mid)  # (c, r, ṙ)
        half = (-0.5 * (b - a), 0.5 * (b - a))
        for j, dj, k in ((0, 2, 0), (1, 3, 1), (3, 5, 2)):  # c via ċ, r via ṙ, ṙ via r̈
            inc = mul_rows(out[dj], half)
            mv = widen(at_mid[k][0] + inc[0], at_mid[k][1] + inc[1], 2)
            out[j] = (np.maximum(out[j][0], mv[0]), np.minimum(out[j][1], mv[1]))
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


_IFUN_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _interval_rhs(tube: Tube):
    """The interval extension of the tube ODE's right-hand side ż(t, z) (cached per tube)."""
    from stt_sym.intervals import IntervalFunction

    if tube not in _RHS_CACHE:
        t, z = ca.SX.sym("t"), ca.SX.sym("z", tube.nz)
        _RHS_CACHE[tube] = IntervalFunction(ca.Function("tube_rhs_box", [t, z], [tube.rhs_expr(t, z)]))
    return _RHS_CACHE[tube]


_RHS_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _interval_flow(tube: Tube):
    """Interval extensions of :func:`_flow_functions` (cached per tube)."""
    from stt_sym.intervals import IntervalFunction

    if tube not in _IFUN_CACHE:
        _IFUN_CACHE[tube] = tuple(IntervalFunction(f) for f in _flow_functions(tube))
    return _IFUN_CACHE[tube]


def kinematics(tube: Tube, t_end: float | None = None) -> TubeKinematics:
    """Proven per-cell bounds of the tube's centre, half-width and speeds (cached per tube).

    The grid spacing τ is an eighth of the tube's shortest time scale (v, δt), at most 0.02 s:
    small cells keep the interval enclosures (:func:`_cell_enclosures`) tight. Every bound holds
    over its whole cell, so a window's bound is the extreme over the cells it touches.
    """
    spec = tube.plan.spec
    t_end = float(t_end if t_end is not None else spec.simulation.horizon * spec.t_c)
    cached = _KIN_CACHE.get(tube)
    if cached is not None and cached.t[-1] >= t_end:
        return cached
    c0 = time.perf_counter()
    o = spec.tube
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
    _KIN_CACHE[tube] = kin
    return kin


# --- the certificate ---------------------------------------------------------------------------


@dataclass(frozen=True)
class SampledCertificate:
    """Result of :func:`certify_sampled`.

    Attributes
    ----------
    status : {"certified", "not certified", "refused"}
        ``refused``: the model states no (finite) bounds, or the input gain is not positive there.
    reason : str
        One line: what holds, or which condition fails where.
    e_bar : tuple of float
        Invariant levels ē_i (certified: |e_i(t)| ≤ ē_i for all t); NaN when not certified.
    u_peak : tuple of float
        Certified bound of |u_i| (the law at ē_i on the narrowest tube).
    d_bound : tuple of float
        The lumped bound D_i of drift, disturbance, tube speed and coupling.
    max_tube_speed : tuple of float
        max |ċ_i| over the horizon (the part of D that the tube's own motion contributes).
    """

    status: str
    reason: str
    period: float
    w_max: float
    law: Law
    e_bar: tuple[float, ...]
    u_peak: tuple[float, ...]
    d_bound: tuple[float, ...]
    max_tube_speed: tuple[float, ...]
    ticks: int
    time_s: float
    extras: dict = field(default_factory=dict)

    @property
    def certified(self) -> bool:
        return self.status == "certified"

    @property
    def u_peak_norm(self) -> float:
        return float(np.linalg.norm(self.u_peak))

    def summary(self) -> str:
        head = (
            f"sampled-data, h = {self.period:g} s, w̄ = {self.w_max:g}: {self.status.upper()} "
            f"({self.law.describe()})"
        )
        lines = [head, f"  {self.reason}"]
        if self.certified:
            lines.append("  ē       " + "  ".join(f"x{i + 1}: {v:.3f}" for i, v in enumerate(self.e_bar)))
            lines.append(
                "  |u|max  "
                + "  ".join(f"x{i + 1}: {v:.3g}" for i, v in enumerate(self.u_peak))
                + f"  (‖u‖ ≤ {self.u_peak_norm:.3g})"
            )
        speeds = "  ".join(f"x{i + 1}: {v:.3g}" for i, v in enumerate(self.max_tube_speed))
        lines.append("  max|ċ|  " + speeds)
        return "\n".join(lines)

    def to_dict(self) -> dict:
        return {
            "status": self.status,
            "certified": self.certified,
            "reason": self.reason,
            "period": self.period,
            "w_max": self.w_max,
            "law": self.law.shape,
            "kappa": self.law.kappa,
            "e_bar": list(self.e_bar),
            "u_peak": list(self.u_peak),
            "d_bound": list(self.d_bound),
            "max_tube_speed": list(self.max_tube_speed),
            "ticks": self.ticks,
            **self.extras,
        }


@dataclass(frozen=True)
class _Window:
    """Per tick window, (W, n) arrays; constant over candidate ē."""

    c_min: np.ndarray
    c_max: np.ndarray
    r_min: np.ndarray
    r_max: np.ndarray
    cdot: np.ndarray
    rdot: np.ndarray
    cddot: np.ndarray
    cdot_lo: np.ndarray
    cdot_hi: np.ndarray


_PAPER_E = np.linspace(0.0, 0.99999, 20001)
_PAPER_DPSI = Law("paper").dpsi_max(_PAPER_E)  # ψ' of the paper law, increasing in e


def _phi(law: Law, k: np.ndarray, e_bar: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sound bounds over e ∈ [0, ē] of q(e) = e - k ψ(e): (upper bound of max q, lower bound of min q).

    ψ is convex on [0, 1) for both laws (the paper law's ψ = 4 atanh(e)/(1 - e²) is a power series
    with non-negative coefficients; the bounded law's ψ is linear there), so q is concave: its
    minimum over an interval is at an end, and every tangent line lies above it. The maximum is
    bounded by the tangent at any point a: max q ≤ q(a) + max(q'(a)(0 - a), q'(a)(ē - a)), exact
    when a is the stationary point; the smaller of the bounds at the two table points that bracket
    it (ψ'(a) = 1/k, a clipped to [0, ē]) is taken.
    """
    k = np.asarray(k, dtype=float)
    e_bar = np.broadcast_to(e_bar, k.shape)
    q_end = e_bar - k * law.psi(e_bar)
    q_min = np.minimum(0.0, q_end)
    if law.shape != "paper":  # ψ(e) = e: q is linear, its maximum is at an end
        return np.maximum(0.0, q_end), q_min
    j = np.searchsorted(_PAPER_DPSI, 1.0 / np.maximum(k, 1e-300))
    q_max = np.full(k.shape, np.inf)
    for jj in (j - 1, j):  # the two table points around the stationary point: each bound holds
        a = np.minimum(_PAPER_E[np.clip(jj, 0, _PAPER_E.size - 1)], e_bar)
        qa = a - k * law.psi(a)
        slope = 1.0 - k * law.dpsi_max(a)
        q_max = np.minimum(q_max, qa + np.maximum(slope * (0.0 - a), slope * (e_bar - a)))
    return q_max, q_min


@dataclass(frozen=True)
class _Eval:
    ok: np.ndarray  # (C, n): every window passes for dimension i at candidate c
    margin: np.ndarray  # (C, n): worst margin over windows
    where: np.ndarray  # (C, n): window of the worst margin
    cond: np.ndarray  # (C, n): True where condition (A) is the worst
    u_peak: np.ndarray  # (C, n)
    d_max: np.ndarray  # (C, n)
    refuse: str


_K_RES = 1e-4  # relative resolution of the gains k in the tabulated one-step bounds


def _phi_windows(law: Law, k: np.ndarray, E: np.ndarray, *, up: bool) -> tuple[np.ndarray, np.ndarray]:
    """_phi for k of shape (C, W, n), tabulated over the few distinct gains of each (C, n).

    k is rounded on a log grid of relative step ``_K_RES`` towards the harder side (down for
    condition (A), whose bound decreases in k; up for (B), whose bound also decreases in k, so
    the lower bound of min q needs the larger k): the bounds stay sound, within 1e-4 of exact.
    Falls back to the direct evaluation when the gains spread over many grid steps.
    """
    lk = np.log(np.maximum(k, 1e-300)) / _K_RES
    idx = np.ceil(lk) if up else np.floor(lk)
    base = idx.min(axis=1, keepdims=True)
    off = (idx - base).astype(np.int64)
    span = int(off.max()) + 1
    if span > 256:
        return _phi(law, k, np.broadcast_to(E, k.shape))
    levels = np.exp((base + np.arange(span)[None, :, None]) * _K_RES)  # (C, span, n)
    q_max, q_min = _phi(law, levels, np.broadcast_to(E, levels.shape))
    return np.take_along_axis(q_max, off, axis=1), np.take_along_axis(q_min, off, axis=1)


def _evaluate(e_bar: np.ndarray, win: _Window, system, law: Law, h: float, w_max: float) -> _Eval:
    """Conditions (A), (B) for candidate levels ``e_bar`` (C, n) on every window (W, n)."""
    E = np.asarray(e_bar, dtype=float)[:, None, :]  # (C, 1, n)
    # The box is inflated by a hair so that the state cannot leave it within a tick unseen (the
    # first-exit argument of docs/design.md needs the invariant set strictly inside the box).
    box_lo = win.c_min[None] - E * win.r_max[None]
    box_hi = win.c_max[None] + E * win.r_max[None]
    pad = 1e-9 * (1.0 + np.maximum(np.abs(box_lo), np.abs(box_hi)))
    box_lo, box_hi = box_lo - pad, box_hi + pad
    mb = system.model_bounds(box_lo, box_hi)
    s_w = np.maximum(law.scale(win.r_min), law.scale(win.r_max))[None]  # (1, W, n)
    u_max = s_w * law.psi(E)  # (C, W, n)
    if law.feedforward:
        # u = ċ(t_k) - feedback: g_ii ċ_i(t_k) - ċ_i(t) = (g_ii - 1) ċ_i(t_k) + (ċ_i(t_k) - ċ_i(t)).
        u_max = u_max + win.cdot[None]
        gain_err = np.maximum(1.0 - mb.g_diag_lo, mb.g_diag_hi - 1.0)
        # |ċ_i(t_k) - ċ_i(t)| ≤ min(h max|c̈_i|, max ċ_i - min ċ_i) over the window.
        spread = np.minimum(h * win.cddot, win.cdot_hi - win.cdot_lo)
        chase = gain_err * win.cdot[None] + spread[None]
    else:
        chase = win.cdot[None]
    coupling = np.einsum("cwij,cwj->cwi", mb.g_off, u_max)
    d = mb.drift + w_max + chase + coupling + E * win.rdot[None]
    refuse = ""
    if not np.all(np.isfinite(d)):
        refuse = "the model's drift bound is unbounded over the tube"
    elif np.any(mb.g_diag_lo <= 0):
        refuse = "the model's input gain g_ii is not bounded away from 0 over the tube"
    gain_r = np.stack([law.scale(win.r_min) / win.r_min, law.scale(win.r_max) / win.r_max])
    k_lo = h * mb.g_diag_lo * gain_r.min(axis=0)[None]
    k_hi = h * mb.g_diag_hi * gain_r.max(axis=0)[None]
    delta = h * d / win.r_min[None]
    q_max, _ = _phi_windows(law, k_lo, E, up=False)
    _, q_min = _phi_windows(law, k_hi, E, up=True)
    m_a = E - (q_max + delta)  # (A): max q + δ ≤ ē
    m_b = E - (delta - q_min)  # (B): min q - δ ≥ -ē
    m = np.minimum(m_a, m_b)
    where = np.argmin(m, axis=1)  # (C, n)
    margin = np.take_along_axis(m, where[:, None, :], axis=1)[:, 0, :]
    cond = np.take_along_axis(m_a <= m_b, where[:, None, :], axis=1)[:, 0, :]
    # 1e-12: floating-point slack of the few operations per margin (values of order 1).
    return _Eval(margin >= 1e-12, margin, where, cond, u_max.max(axis=1), d.max(axis=1), refuse)


def _grouped(win: _Window, groups: int) -> tuple[_Window, int]:
    """Windows merged into at most ``groups`` consecutive blocks, each with the union's bounds.

    A block's parameters bound every member's (min of minima, max of maxima), and conditions
    (A), (B) only get harder with them, so passing on the blocks implies passing on the windows.
    """
    W = win.c_min.shape[0]
    size = max(1, math.ceil(W / groups))
    if size == 1:
        return win, 1
    idx = np.arange(0, W, size)
    red = {
        "c_min": np.minimum,
        "c_max": np.maximum,
        "r_min": np.minimum,
        "r_max": np.maximum,
        "cdot": np.maximum,
        "rdot": np.maximum,
        "cddot": np.maximum,
        "cdot_lo": np.minimum,
        "cdot_hi": np.maximum,
    }
    return _Window(**{k: f.reduceat(getattr(win, k), idx, axis=0) for k, f in red.items()}), size


def _trial(e_bar, i, cands, win, system, law, h, w_max) -> _Eval:
    trial = np.repeat(e_bar[None, :], cands.size, axis=0)
    trial[:, i] = cands
    return _evaluate(trial, win, system, law, h, w_max)


def _search(e_start: np.ndarray, win: _Window, system, law, h, w_max):
    """Least fixed point of "each dimension's smallest passing level given the others" on _E_GRID.

    Returns (levels, None, "") or (None, (dimension, window, condition, margin), "") for the first
    dimension that has no passing level, or (None, None, reason) to refuse. The levels only ever
    grow, so the iteration ends on the finite grid. Soundness does not rest on this search: the
    levels it returns are verified on every window by the caller.
    """
    e_bar = e_start.copy()
    n = e_bar.size
    for _ in range(4 * _E_GRID.size):
        prev = e_bar.copy()
        for i in range(n):
            cands = _E_GRID[_E_GRID >= e_bar[i] - 1e-15]
            if cands.size == 0:
                return None, (i, 0, "B", -np.inf), ""
            # Coarse pass over every 16th candidate, then the fine ones just below the first pass.
            coarse = cands[::16]
            ev = _trial(e_bar, i, coarse, win, system, law, h, w_max)
            if ev.refuse:
                return None, None, ev.refuse
            passing = np.flatnonzero(ev.ok[:, i])
            if passing.size == 0:
                c = int(np.argmax(ev.margin[:, i]))
                return None, (i, int(ev.where[c, i]), "A" if ev.cond[c, i] else "B", ev.margin[c, i]), ""
            p = int(passing[0]) * 16
            fine = cands[max(0, p - 15) : p + 1]
            ev = _trial(e_bar, i, fine, win, system, law, h, w_max)
            passing = np.flatnonzero(ev.ok[:, i])
            cands = fine
            e_bar[i] = cands[passing[0]]
        if np.array_equal(e_bar, prev):
            return e_bar, None, ""
    return None, (0, 0, "A", -np.inf), ""  # pragma: no cover - monotone on a finite grid


def certify_sampled(
    tube: Tube,
    system: ControlAffineSystem,
    period: float,
    w_max: float = 0.0,
    law: Law | None = None,
    *,
    t_end: float | None = None,
) -> SampledCertificate:
    """Decide whether |e_i| ≤ ē_i < 1 is invariant for the held-input loop with period h.

    Parameters
    ----------
    tube : Tube
        Any tube (its continuous-time conditions are :func:`stt_sym.certify.certify`'s).
    system : ControlAffineSystem
        Only its stated bounds (:meth:`ControlAffineSystem.model_bounds`) are used.
    period : float
        Control period h > 0 [s]; u is held constant over each tick.
    w_max : float
        Disturbance bound w̄ ≥ 0 (per dimension, |w_i(t)| ≤ w̄).
    law : Law, optional
        The law and gain (default: the paper law with κ = 1).
    t_end : float, optional
        Horizon (default: the task's simulation horizon).
    """
    c0 = time.perf_counter()
    law = law or Law()
    spec = tube.plan.spec
    if not (math.isfinite(period) and period > 0):
        raise ValueError(f"period={period!r}: expected a finite period > 0")
    if not (math.isfinite(w_max) and w_max >= 0):
        raise ValueError(f"w_max={w_max!r}: expected a finite bound >= 0")
    t_end = float(t_end if t_end is not None else spec.simulation.horizon * spec.t_c)
    n = tube.n
    kin = kinematics(tube, t_end)
    n_ticks = max(1, round(t_end / period))
    win = _Window(*kin.windows(period, n_ticks))
    speed = tuple(win.cdot.max(axis=0).tolist())
    nan = (math.nan,) * n

    def result(status, reason, e_bar=nan, u=nan, d=nan, **extra):
        return SampledCertificate(
            status, reason, period, w_max, law, tuple(e_bar), tuple(u), tuple(d), speed, n_ticks,
            time.perf_counter() - c0, extra,
        )  # fmt: skip

    if system.bounds_on is None:
        why = f"model {system.name!r} states no bounds of g and f; declare them in [system]"
        return result("refused", why)
    if np.any(win.r_min <= 0):
        return result("not certified", "the tube's width reaches 0")
    e_start = np.maximum(kin.e0 + 1e-12, _E_GRID[0])
    if np.any(e_start > _E_GRID[-1]):
        return result("not certified", "x0 is not inside the tube by a margin (|e(0)| too close to 1)")
    # Search on merged windows (cheap, conservative; finer blocks if that fails); verify on all.
    for groups in (128, 1024):
        w_s, size = _grouped(win, groups)
        e_bar, fail, refuse = _search(e_start, w_s, system, law, period, w_max)
        if refuse:
            return result("refused", refuse)
        # Finer blocks can only recover what merging lost: not a failure by a wide margin.
        if e_bar is not None or size == 1 or fail[3] < -0.1:
            break
    if e_bar is None:
        i_, w_, cond, _ = fail
        t_w = w_ * size * period
        what = "feedback cannot dominate the disturbance" if cond == "A" else "the held step overshoots"
        why = f"no invariant level ē < 1 for x{i_ + 1}: {what} (condition {cond}) near t={t_w:.2f} s"
        # margin: how far the failing condition is from holding (< 0; larger is closer).
        return result("not certified", why, margin=float(fail[3]), where=(int(i_), cond, float(t_w)))
    ev = _evaluate(e_bar[None, :], win, system, law, period, w_max)  # the check that decides
    if not ev.ok.all():  # pragma: no cover - blocks bound their windows
        return result("not certified", "the final verification failed")
    i_ = int(np.argmin(ev.margin[0]))
    w_, cond, margin = int(ev.where[0, i_]), "A" if ev.cond[0, i_] else "B", float(ev.margin[0, i_])
    reason = (
        f"|e_i| ≤ ē_i invariant over {n_ticks} ticks, between ticks too; tightest: x{i_ + 1} "
        f"condition {cond} near t={w_ * period:.2f} s (margin {margin:.2g})"
    )
    return result("certified", reason, e_bar.tolist(), ev.u_peak[0].tolist(), ev.d_max[0].tolist())


# --- rate-aware design -------------------------------------------------------------------------


def _gain_range(tube: Tube, system: ControlAffineSystem, t_end: float | None) -> tuple[float, float]:
    kin = kinematics(tube, t_end)
    lo, hi = kin.c_min - kin.r_max, kin.c_max + kin.r_max
    mb = system.model_bounds(lo.min(axis=0)[None, :], hi.max(axis=0)[None, :])
    if mb is None:
        return 1.0, 1.0
    return float(max(mb.g_diag_lo.min(), 1e-3)), float(mb.g_diag_hi.max())


def design_law(
    tube: Tube,
    system: ControlAffineSystem,
    period: float,
    w_max: float = 0.0,
    shape: str = "auto",
    kappa0: float = 1.0,
    *,
    t_end: float | None = None,
) -> tuple[Law, SampledCertificate]:
    """Choose the law and κ for a control period h and disturbance bound w̄ (rate-aware law).

    ``auto`` keeps the paper law with κ = ``kappa0`` when it certifies, else takes the bounded-gain
    law; ``paper``/``bounded`` fix the shape. κ is searched around the dead-beat gain of the shape
    (bounded: κ h (g_lo + g_hi)/2 = 1, the minimiser of the one-step contraction max|1 - κ h g|;
    paper: 4 κ h g/r² ≈ 1, the same small-signal step) and the certified candidate with the
    smallest max ē is kept. Returns the law and its certificate (not certified when none is).
    """
    g_lo, g_hi = _gain_range(tube, system, t_end)
    kin = kinematics(tube, t_end)
    r = float(kin.r_min.min())
    candidates: list[Law] = []
    if shape in ("auto", "paper"):
        candidates.append(Law("paper", kappa0))
    k_dead = 2.0 / (period * (g_lo + g_hi))
    for s in ("feedforward", "bounded"):
        if shape in ("auto", s):
            candidates += [Law(s, k_dead * f) for f in (1.0, 0.75, 0.5, 0.3)]
    if shape in ("auto", "paper"):
        k_star = r**2 / (4.0 * period * g_hi)
        candidates += [Law("paper", k_star * f) for f in (1.0, 0.5, 0.25)]
    best, report = None, None
    done: set[str] = set()  # shapes whose best gain is found
    for j, law in enumerate(candidates):
        if law.shape in done and j > 0:
            continue
        cert = certify_sampled(tube, system, period, w_max, law, t_end=t_end)
        if cert.status == "refused":
            return law, cert
        if j == 0 or (law.shape != "paper" and report.law.shape == "paper"):
            report = cert  # reported when nothing certifies: the paper law, else the first variant
        if cert.certified and shape == "auto" and j == 0:
            return law, cert  # the paper's law as given certifies: keep it
        if cert.certified and j > 0:
            # A shape's gains are tried from the dead-beat one down: the one-step contraction
            # max|1 - κ h g| only worsens below it, so the first certified gain has the smallest ē
            # of its shape and the lower ones are skipped.
            done.add(law.shape)
        if cert.certified and (best is None or max(cert.e_bar) < max(best.e_bar)):
            best = cert
    if best is not None:
        return best.law, best
    return report.law, report


# --- largest period / disturbance ---------------------------------------------------------------


@dataclass(frozen=True)
class LimitResult:
    """Largest certified value found by a monotone-checked scan and bisection."""

    value: float
    certificate: SampledCertificate | None
    monotone: bool
    note: str


def _largest(pred, lo: float, hi: float, *, geometric: bool, scan: int = 16, bisect: int = 10):
    """Largest x in [lo, hi] with pred(x) certified, assuming certified-below-the-limit.

    A scan over ``scan`` points checks monotonicity (a pass after a failure is reported); the
    limit is bisected between the last pass before the first failure and that failure.
    """
    xs = np.geomspace(lo, hi, scan) if geometric else np.linspace(lo, hi, scan)
    certs = [pred(float(x)) for x in xs]
    ok = [c.certified for c in certs]
    if not ok[0]:
        return LimitResult(0.0, None, not any(ok), f"not certified at {xs[0]:g}")
    first_bad = next((j for j, v in enumerate(ok) if not v), None)
    if first_bad is None:
        return LimitResult(float(xs[-1]), certs[-1], True, f"certified up to the scan's end {xs[-1]:g}")
    monotone = not any(ok[first_bad:])
    a, b, best = float(xs[first_bad - 1]), float(xs[first_bad]), certs[first_bad - 1]
    for _ in range(bisect):
        m = math.sqrt(a * b) if geometric and a > 0 else 0.5 * (a + b)
        c = pred(m)
        if c.certified:
            a, best = m, c
        else:
            b = m
    later = xs[first_bad:][np.asarray(ok[first_bad:])]
    note = "" if monotone else f"also certified at larger values in the scan ({later})"
    return LimitResult(a, best, monotone, note)


def scaled_family(law: Law, period: float, kappa0: float | None = None):
    """h ↦ the law's shape with κ rescaled as designed at ``period`` (κ h fixed), for limit scans.

    The designed gains are dead-beat multiples (κ ∝ 1/h); the paper law with its given κ
    (``kappa0``) keeps κ. Used to scan periods with one certificate per h instead of a design.
    """
    if law.shape == "paper" and kappa0 is not None and law.kappa == kappa0:
        return lambda h: [law]
    return lambda h: [Law(law.shape, law.kappa * period / h, law.e_max)]


def auto_family(tube: Tube, system: ControlAffineSystem, kappa0: float = 1.0, t_end: float | None = None):
    """h ↦ [paper law with κ0, feedforward law at its dead-beat gain]: the cheap form of ``auto``."""
    g_lo, g_hi = _gain_range(tube, system, t_end)
    return lambda h: [Law("paper", kappa0), Law("feedforward", 2.0 / (h * (g_lo + g_hi)))]


def _pred(tube, system, law, kappa0, t_end, h, w):
    if isinstance(law, Law):
        return certify_sampled(tube, system, h, w, law, t_end=t_end)
    if callable(law):
        cert = None
        for cand in law(h):
            cert = certify_sampled(tube, system, h, w, cand, t_end=t_end)
            if cert.certified:
                return cert
        return cert
    return design_law(tube, system, h, w, law, kappa0, t_end=t_end)[1]


def largest_period(
    tube: Tube,
    system: ControlAffineSystem,
    w_max: float = 0.0,
    law="auto",
    *,
    h_min: float = 1e-3,
    h_max: float = 0.5,
    kappa0: float = 1.0,
    t_end: float | None = None,
) -> LimitResult:
    """Largest certified control period for w̄.

    ``law``: a fixed :class:`Law`; a callable h ↦ candidate laws (certified when one is, e.g.
    :func:`scaled_family`, :func:`auto_family`); or a shape name, designed at every h.
    """
    return _largest(lambda h: _pred(tube, system, law, kappa0, t_end, h, w_max), h_min, h_max, geometric=True)


def largest_disturbance(
    tube: Tube,
    system: ControlAffineSystem,
    period: float,
    law="auto",
    *,
    w_hi: float = 20.0,
    kappa0: float = 1.0,
    t_end: float | None = None,
) -> LimitResult:
    """Largest certified disturbance bound w̄ for a control period h (``law`` as for
    :func:`largest_period`)."""
    return _largest(lambda w: _pred(tube, system, law, kappa0, t_end, period, w), 0.0, w_hi, geometric=False)


# --- held-input simulation with inter-sample checks ----------------------------------------------


@dataclass(frozen=True)
class HeldRun:
    """A held-input run checked at every RK4 substep: max |e_i| over the run and the task outcome."""

    max_abs_e: np.ndarray
    satisfied: bool
    collided: bool
    reached: bool
    finite: bool


_STEP_CACHE: dict = {}


def _held_step(system: ControlAffineSystem, substeps: int, w_fun=None):
    """F(t, x, u, w, h) -> (n, substeps) states after each RK4 substep, u and w held (w_fun: w(t))."""
    from stt_sym.systems import rk4_states

    key = (id(system), substeps, id(w_fun))
    if key in _STEP_CACHE:
        return _STEP_CACHE[key][1]
    n = system.n
    t, h = ca.SX.sym("t"), ca.SX.sym("h")
    x, u, w = ca.SX.sym("x", n), ca.SX.sym("u", n), ca.SX.sym("w", n)

    def rhs(tt, xx):
        return system.xdot(xx, u, w if w_fun is None else w_fun(tt))

    states = rk4_states(rhs, t, x, h, substeps)
    f = ca.Function("held_step", [t, x, u, w, h], [ca.horzcat(*states)])
    _STEP_CACHE[key] = (system, f, w_fun)  # keep the objects alive so their ids stay unique
    return f


def simulate_held(
    spec,
    tube: Tube,
    law: Law,
    system: ControlAffineSystem,
    period: float,
    *,
    w_max: float = 0.0,
    disturbance="outward",
    substeps: int = 8,
    t_end: float | None = None,
) -> HeldRun:
    """Held-input loop of the law on the tube, checked between ticks at every RK4 substep.

    ``disturbance``: ``"outward"`` (bang-bang w_i = w̄ sign(e_i(t_k)) held over the tick, pushing
    away from the centre), ``"greedy"`` (per tick the sign pattern of ±w̄ that maximises
    max_i |e_i(t_{k+1})|, a one-step worst case), ``None``, or a
    :class:`stt_sym.disturbances.Disturbance` (w(t) varying within the tick).
    """
    t_end = float(t_end if t_end is not None else spec.simulation.horizon * spec.t_c)
    n = spec.n
    n_ticks = max(1, round(t_end / period))
    ctrl = STTController(tube, kappa=law.kappa, e_max=law.e_max, law=law.shape)
    smooth_w = disturbance if (disturbance is not None and not isinstance(disturbance, str)) else None
    step = _held_step(system, substeps, smooth_w.expr if smooth_w is not None else None)
    ts_fine = np.arange(n_ticks * substeps + 1) * (period / substeps)
    zs = tube.integrate_z(ts_fine) if tube.nz else np.zeros((ts_fine.size, 0))
    lo, up = (np.asarray(a.full()).T for a in tube.bounds.map(ts_fine.size)(ts_fine[None, :], zs.T))
    cen, rad = 0.5 * (lo + up), 0.5 * (up - lo)
    xs = np.zeros((ts_fine.size, n))
    us = np.zeros((ts_fine.size, n))
    xs[0] = spec.x0_array
    signs = np.array(list(itertools.product((-1.0, 1.0), repeat=n)))
    greedy = step.map(signs.shape[0]) if disturbance == "greedy" else None
    x = xs[0]
    for k in range(n_ticks):
        t = k * period
        u = ctrl(t, x)
        j = k * substeps
        e_k = (x - cen[j]) / rad[j]
        if disturbance == "outward":
            w = w_max * np.sign(e_k)
        elif disturbance == "greedy":
            ends = np.asarray(
                greedy(t, np.tile(x[:, None], signs.shape[0]), np.tile(u[:, None], signs.shape[0]),
                       (w_max * signs).T, period).full()
            )  # fmt: skip
            last = ends[:, substeps - 1 :: substeps]  # (n, combos)
            e_next = np.abs((last - cen[j + substeps][:, None]) / rad[j + substeps][:, None]).max(axis=0)
            w = w_max * signs[int(np.argmax(e_next))]
        else:
            w = np.zeros(n)
        states = np.asarray(step(t, x, u, w, period).full()).T  # (substeps, n)
        xs[j + 1 : j + substeps + 1] = states
        us[j : j + substeps] = u
        x = states[-1]
        if not np.all(np.isfinite(x)):
            xs[j + substeps + 1 :] = np.nan
            break
    us[-1] = us[-2]
    e = (xs - cen) / rad
    m = evaluate(spec, ts_fine, xs, us, e, np.zeros(0))
    max_e = np.nanmax(np.abs(e), axis=0) if m.finite else np.full(n, np.inf)
    return HeldRun(max_e, m.satisfied, m.collided, m.reached, m.finite)
