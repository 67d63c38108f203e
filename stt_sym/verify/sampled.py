"""Sampled-data STT: a certificate for a control period h.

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
the tube's CasADi expressions over the cells of a fine grid (:mod:`stt_sym.verify.intervals`; Picard
enclosures of z for adaptive tubes, as in :mod:`stt_sym.verify.certify`), so every bound holds over the
whole window, not only at samples.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from stt_sym.control.law import Law
from stt_sym.memo import memo
from stt_sym.task.checks import check_bound, check_period
from stt_sym.task.systems import ControlAffineSystem
from stt_sym.tubes.base import Tube
from stt_sym.verify.kinematics import kinematics

__all__ = ["SampledCertificate", "certify_sampled"]

#: Candidate invariant levels ē (the search grid; the check itself is exact up to its margin).
_E_GRID = np.concatenate([np.linspace(0.002, 0.1, 50), np.linspace(0.102, 0.998, 449)])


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

    ψ is convex on [0, 1) for every law (the paper law's ψ = 4 atanh(e)/(1 - e²) is a power series
    with non-negative coefficients; the bounded law's ψ is linear there; the soft law's
    a e + (1 - a) e³ has ψ'' = 6 (1 - a) e ≥ 0), so q is concave: its minimum over an interval is
    at an end, and every tangent line lies above it. For the soft law the stationary point has a
    closed form and the maximum is exact; for the paper law the maximum is
    bounded by the tangent at any point a: max q ≤ q(a) + max(q'(a)(0 - a), q'(a)(ē - a)), exact
    when a is the stationary point; the smaller of the bounds at the two table points that bracket
    it (ψ'(a) = 1/k, a clipped to [0, ē]) is taken.
    """
    k = np.asarray(k, dtype=float)
    e_bar = np.broadcast_to(e_bar, k.shape)
    q_end = e_bar - k * law.psi(e_bar)
    q_min = np.minimum(0.0, q_end)
    if law.shape == "soft" and law.interior < 1:
        # ψ(e) = a e + (1 - a) e³: q'(e) = 1 - k (a + 3 (1 - a) e²) vanishes at one e* ≥ 0 (if
        # 1/k > a), where the concave q takes its maximum; clipped to [0, ē] it is exact.
        a = law.interior
        e_star = np.sqrt(np.maximum(1.0 / np.maximum(k, 1e-300) - a, 0.0) / (3.0 * (1.0 - a)))
        e_star = np.minimum(e_star, e_bar)
        q_star = e_star - k * law.psi(e_star)
        return np.maximum(0.0, np.maximum(q_star, q_end)), q_min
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


def _evaluate(
    e_bar: np.ndarray, win: _Window, system, law: Law, h: float, w_max: float, dim: int | None = None
) -> _Eval:
    """Conditions (A), (B) for candidate levels ``e_bar`` (C, n) on every window (W, n).

    With ``dim`` the conditions are decided for that dimension only (the other columns of ``ok``
    are False, of ``margin`` -inf): the search varies one level at a time and reads its column."""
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
    if mb is not None and mb.u_of_v is not None:
        v_max = u_max + (win.cdot[None] if law.feedforward else 0.0)
        mb = _held_bounds(system, mb, box_lo, box_hi, v_max, h, w_max)
    if law.feedforward:
        # u = ċ(t_k) - feedback: g_ii ċ_i(t_k) - ċ_i(t) = (g_ii - 1) ċ_i(t_k) + (ċ_i(t_k) - ċ_i(t)).
        u_max = u_max + win.cdot[None]
        gain_err = np.maximum(1.0 - mb.g_diag_lo, mb.g_diag_hi - 1.0)
        # |ċ_i(t_k) - ċ_i(t)| ≤ min(h max|c̈_i|, max ċ_i - min ċ_i) over the window.
        spread = np.minimum(h * win.cddot, win.cdot_hi - win.cdot_lo)
        with np.errstate(invalid="ignore"):  # 0 · inf where the tube's speed is not bounded
            chase = gain_err * win.cdot[None] + spread[None]
        chase = np.where(np.isnan(chase), np.inf, chase)  # unbounded: refused below
    else:
        chase = win.cdot[None]
    coupling = np.einsum("cwij,cwj->cwi", mb.g_off, u_max)
    d = mb.drift + w_max + chase + coupling + E * win.rdot[None]
    refuse = ""
    if not np.all(np.isfinite(d)):
        refuse = "the model's drift bound is unbounded over the tube"
    elif np.any(getattr(mb, "same_point_g_lo", mb.g_diag_lo) <= 0):
        refuse = "the model's input gain g_ii is not bounded away from 0 over the tube"
    # The applied input: the law's output itself, or ĝ⁻¹ of it under the input map "inverse".
    u_applied = u_max if mb.u_of_v is None else np.einsum("cwij,cwj->cwi", mb.u_of_v, u_max)
    u_peak, d_max = u_applied.max(axis=1), d.max(axis=1)
    cols = slice(None) if dim is None else slice(dim, dim + 1)
    gain_r = np.stack([law.scale(win.r_min) / win.r_min, law.scale(win.r_max) / win.r_max])[..., cols]
    k_lo = h * mb.g_diag_lo[..., cols] * gain_r.min(axis=0)[None]
    k_hi = h * mb.g_diag_hi[..., cols] * gain_r.max(axis=0)[None]
    Ec = E[..., cols]
    delta = h * d[..., cols] / win.r_min[None, :, cols]
    q_max, _ = _phi_windows(law, k_lo, Ec, up=False)
    _, q_min = _phi_windows(law, k_hi, Ec, up=True)
    m_a = Ec - (q_max + delta)  # (A): max q + δ ≤ ē
    # A held tick so long that the state's own motion turns the mapped gain to ≤ 0 (the heading
    # turning a quarter turn under ĝ(x_k)⁻¹): no feedback at all, the condition fails there.
    m_a = np.where(k_lo > 0, m_a, -np.inf)
    m_b = Ec - (delta - q_min)  # (B): min q - δ ≥ -ē
    m = np.minimum(m_a, m_b)
    where = np.argmin(m, axis=1)  # (C, n) or (C, 1)
    margin = np.take_along_axis(m, where[:, None, :], axis=1)[:, 0, :]
    cond = np.take_along_axis(m_a <= m_b, where[:, None, :], axis=1)[:, 0, :]
    if dim is not None:  # back to (C, n): the other dimensions undecided
        full = np.full(u_peak.shape, -np.inf)
        full[:, dim] = margin[:, 0]
        margin = full
        where = np.repeat(where, u_peak.shape[1], axis=1)
        cond = np.repeat(cond, u_peak.shape[1], axis=1)
    # 1e-12: floating-point slack of the few operations per margin (values of order 1).
    return _Eval(margin >= 1e-12, margin, where, cond, u_peak, d_max, refuse)


@dataclass(frozen=True)
class _HeldBounds:
    """The mapped loop's bounds over a held tick, with the same-point lower gain kept for the
    refusal (a gain that is ≤ 0 only because the tick is long is a failure, not a refusal)."""

    g_diag_lo: np.ndarray
    g_diag_hi: np.ndarray
    g_off: np.ndarray
    drift: np.ndarray
    u_of_v: np.ndarray
    same_point_g_lo: np.ndarray


def _held_bounds(system, mb, box_lo, box_hi, v_max, h: float, w_max: float) -> _HeldBounds:
    """Bounds of M(t) = g(x(t)) diag(s) ĝ(x(t_k))⁻¹ over a held tick of length ≤ h.

    The input u = ĝ(x_k)⁻¹ v is fixed on the tick while the state moves, so M is not the
    same-point M(x) = g(x) diag(s) ĝ(x)⁻¹ (the identity for the nominal omni robot): it is
    bounded over every pair of states in the box a step apart. The step is the plant's own speed
    times h: |ẋ_l| ≤ F̄_l + Σ_j |g_lj| |u_j| + w̄ with g's stated bounds over the box (gain
    range folded in) and the applied input's bound |u| ≤ u_of_v |v| (docs/design.md §7)."""
    u_applied = np.einsum("...ij,...j->...i", mb.u_of_v, v_max)
    gb = system.input_bounds(box_lo, box_hi)
    g_abs = np.abs(gb.g_off).copy()
    diag = np.maximum(np.abs(gb.g_diag_lo), np.abs(gb.g_diag_hi))
    idx = np.arange(g_abs.shape[-1])
    g_abs[..., idx, idx] = diag
    speed = gb.drift + w_max + np.einsum("...ij,...j->...i", g_abs, u_applied)
    step = h * speed if system.held_step is None else system.held_step(h, w_max, u_applied)
    held = system.model_bounds(box_lo, box_hi, step=step)
    return _HeldBounds(held.g_diag_lo, held.g_diag_hi, held.g_off, held.drift, mb.u_of_v, mb.g_diag_lo)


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
    return _evaluate(trial, win, system, law, h, w_max, dim=i)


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
            # The coarse pass's level when the fine pass decides its candidates on another table
            # of gains (_phi_windows) and none passes there; the final verification decides.
            e_bar[i] = fine[passing[0]] if passing.size else cands[p]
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
        Any tube (its continuous-time conditions are :func:`stt_sym.verify.certify.certify`'s).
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
    law = law or Law()
    check_period(period)
    t_end = float(t_end if t_end is not None else tube.plan.t_end)
    check_bound(w_max, "w_max", t_end=t_end)
    # The certificate is a function of its arguments' values (a tube's is its plan and options);
    # designs that try the same candidate twice get it once.
    key = (tube, system, float(period), float(w_max), law, t_end)
    return _CERTIFICATES.get_or_make(
        key, lambda: _certify_sampled(tube, system, float(period), float(w_max), law, t_end)
    )


#: Held-loop certificates by (tube, system, h, w̄, law, horizon).
_CERTIFICATES = memo(
    "held-certificates", 2048, "held-loop certificates by (tube, system, h, w̄, law, horizon)"
)


def _certify_sampled(tube, system, period: float, w_max: float, law: Law, t_end: float) -> SampledCertificate:
    c0 = time.perf_counter()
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
