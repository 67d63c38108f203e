"""Rate-aware law design: the law shape and gain κ for a period h and bound w̄, and the largest
period / disturbance a law certifies (:func:`stt_sym.verify.sampled.certify_sampled` decides)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from stt_sym.control.law import Law
from stt_sym.task.systems import ControlAffineSystem
from stt_sym.tubes.base import Tube
from stt_sym.verify.kinematics import kinematics
from stt_sym.verify.sampled import SampledCertificate, certify_sampled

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
