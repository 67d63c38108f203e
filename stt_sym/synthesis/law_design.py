"""Rate-aware law design: the law shape and gain κ for a period h and bound w̄, and the largest
period / disturbance a law certifies (:func:`stt_sym.verify.sampled.certify_sampled` decides)."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from stt_sym.control.law import Law
from stt_sym.task.checks import MAX_TICKS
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
    u_max: float = math.inf,
) -> tuple[Law, SampledCertificate]:
    """Choose the law and κ for a control period h, disturbance bound w̄ and input box u_max.

    Candidates (per shape, κ from the dead-beat gain down):

    * ``paper`` with κ = ``kappa0``, then around its small-signal dead-beat gain 4 κ h g/r² ≈ 1;
    * ``feedforward`` / ``bounded`` at κ h (g_lo + g_hi)/2 = 1 (the minimiser of the one-step
      contraction max|1 - κ h g| over the model range) and below;
    * ``soft`` (weak interior feedback) with the force κ = (fractions of) the bounded law's
      dead-beat push κ_dead r_min at the tube's narrowest.

    A candidate is admissible when the held-loop certificate holds *and* its certified peak
    |u_i| ≤ u_max, so the clip of the input box never acts on the certified loop. ``auto`` keeps
    the paper law with κ = ``kappa0`` when it is admissible and there is no disturbance; with a
    disturbance it takes the soft law at the smallest admissible gain (its feedback is weaker than
    the bounded law's at every |e| < 1, so a zero-mean push is left to average out inside the
    tube); else the admissible candidate with the smallest max ē. A fixed ``shape`` keeps the same
    rules within that shape. Returns the law and its certificate; when nothing is admissible, the
    most informative failure (``extras["u_needed"]``: the smallest certified peak |u| seen, when a
    candidate certified but needed more than u_max).
    """
    g_lo, g_hi = _gain_range(tube, system, t_end)
    kin = kinematics(tube, t_end)
    r = float(kin.r_min.min())
    k_dead = 2.0 / (period * (g_lo + g_hi))
    groups: list[list[Law]] = []
    if shape in ("auto", "paper"):
        k_star = r**2 / (4.0 * period * g_hi)
        groups.append([Law("paper", kappa0)] + [Law("paper", k_star * f) for f in (1.0, 0.5, 0.25)])
    for s_ in ("feedforward", "bounded"):
        if shape in ("auto", s_):
            groups.append([Law(s_, k_dead * f) for f in (1.0, 0.75, 0.5, 0.3)])
    if shape in ("auto", "soft"):
        # A force: the bounded law's dead-beat push at the tube's narrowest, and fractions of it.
        groups.append([Law("soft", k_dead * r * f) for f in (0.2, 0.3, 0.5, 0.75, 1.0)])
    admissible: list[SampledCertificate] = []
    report: SampledCertificate | None = None
    u_needed = math.inf
    if shape == "auto" and w_max > 0:
        # An admissible soft law is the answer whatever the other shapes give: try it first.
        for law in groups[-1]:
            cert = certify_sampled(tube, system, period, w_max, law, t_end=t_end)
            if cert.status == "refused":
                break  # reported below, by the first law of the usual order
            if cert.certified and max(cert.u_peak) <= u_max:
                return law, cert
    for group in groups:
        for law in group:
            cert = certify_sampled(tube, system, period, w_max, law, t_end=t_end)
            if cert.status == "refused":
                return law, cert
            if report is None or (law.shape != "paper" and report.law.shape == "paper"):
                report = cert  # reported when nothing certifies: the paper law, else the first variant
            if not cert.certified:
                continue
            peak = max(cert.u_peak)
            if peak > u_max:
                u_needed = min(u_needed, peak)
                continue
            admissible.append(cert)
            if law.shape == "paper" and law.kappa == kappa0 and (shape == "paper" or w_max == 0):
                return law, cert  # the paper's law as given is admissible: keep it
            if law.shape != "soft":
                # From the dead-beat gain down the one-step contraction only worsens: the first
                # admissible gain of a shape has its smallest ē.
                break
            # soft: gains are tried from the weakest up; the first admissible one is kept.
            break
    soft = [c for c in admissible if c.law.shape == "soft"]
    if soft and shape in ("auto", "soft") and w_max > 0:
        return soft[0].law, soft[0]
    if admissible:
        best = min(admissible, key=lambda c: max(c.e_bar))
        return best.law, best
    extras = dict(report.extras)
    if math.isfinite(u_needed):
        extras["u_needed"] = u_needed
        report = replace(
            report,
            status="not certified",
            reason=f"every certified law needs |u| up to {u_needed:.3g} > u_max = {u_max:g}",
            e_bar=(math.nan,) * tube.n,
            extras=extras,
        )
    return report.law, report


# --- largest period / disturbance ---------------------------------------------------------------


@dataclass(frozen=True)
class LimitResult:
    """Largest certified value found by a monotone-checked scan and bisection."""

    value: float
    certificate: SampledCertificate | None
    monotone: bool
    note: str
    #: False when no value of the range could be tried (every period has too many ticks).
    scanned: bool = True


def _largest(pred, lo: float, hi: float, *, geometric: bool, scan: int = 16, bisect: int = 10):
    """Largest x in [lo, hi] with pred(x) certified, assuming certified-below-the-limit.

    A scan over ``scan`` points checks monotonicity (a pass after a failure is reported); the
    limit is bisected between the last pass before the first failure and that failure.
    """
    xs = np.geomspace(lo, hi, scan) if geometric else np.linspace(lo, hi, scan)
    certs = [pred(float(x)) for x in xs]
    ok = [c.certified for c in certs]
    first_ok = next((j for j, v in enumerate(ok) if v), None)
    if first_ok is None:
        return LimitResult(0.0, None, True, f"not certified anywhere in the scan ({xs[0]:g} to {xs[-1]:g})")
    # Under an input box the smallest values may fail too (a short period's dead-beat gain needs
    # a larger peak): the limit is bracketed from the first certified value up.
    first_bad = next((j for j in range(first_ok, len(ok)) if not ok[j]), None)
    if first_bad is None:
        note = f"certified up to the scan's end {xs[-1]:g}"
        if first_ok:
            note += f" (not below {xs[first_ok]:g})"
        return LimitResult(float(xs[-1]), certs[-1], True, note)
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
    if first_ok:
        note = "; ".join(filter(None, [note, f"not certified at {xs[0]:g}, certified from {xs[first_ok]:g}"]))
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


def _in_box(cert: SampledCertificate, u_max: float) -> SampledCertificate:
    """A certificate as it holds under the input box |u_i| ≤ u_max: only where its certified peak
    stays inside the box (the clip then never acts on the certified loop), as :func:`design_law`
    admits a law."""
    if not cert.certified or max(cert.u_peak) <= u_max:
        return cert
    peak = max(cert.u_peak)
    why = f"the certified law needs |u| up to {peak:.3g} > u_max = {u_max:g}"
    return replace(cert, status="not certified", reason=why, e_bar=(math.nan,) * len(cert.e_bar))


def _pred(tube, system, law, kappa0, t_end, h, w, u_max=math.inf):
    if isinstance(law, Law):
        return _in_box(certify_sampled(tube, system, h, w, law, t_end=t_end), u_max)
    if callable(law):
        cert = None
        for cand in law(h):
            cert = _in_box(certify_sampled(tube, system, h, w, cand, t_end=t_end), u_max)
            if cert.certified:
                return cert
        return cert
    return design_law(tube, system, h, w, law, kappa0, t_end=t_end, u_max=u_max)[1]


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
    u_max: float = math.inf,
) -> LimitResult:
    """Largest certified control period for w̄.

    ``law``: a fixed :class:`Law`; a callable h ↦ candidate laws (certified when one is, e.g.
    :func:`scaled_family`, :func:`auto_family`); or a shape name, designed at every h. Under an
    input box ``u_max`` a period counts only where the certified peak |u_i| ≤ u_max. Periods
    with more than :data:`~stt_sym.task.checks.MAX_TICKS` ticks over the run are not scanned (a
    certificate over them would not fit in memory): a long deadline starts the scan there.
    """
    run = float(t_end if t_end is not None else tube.plan.t_end)
    h_min = max(h_min, run / MAX_TICKS)
    if not h_min < h_max:
        note = f"every period up to {h_max:g} s has over {MAX_TICKS:.0e} ticks"
        return LimitResult(0.0, None, True, note, scanned=False)
    return _largest(
        lambda h: _pred(tube, system, law, kappa0, t_end, h, w_max, u_max), h_min, h_max, geometric=True
    )


def largest_disturbance(
    tube: Tube,
    system: ControlAffineSystem,
    period: float,
    law="auto",
    *,
    w_hi: float = 20.0,
    kappa0: float = 1.0,
    t_end: float | None = None,
    u_max: float = math.inf,
) -> LimitResult:
    """Largest certified disturbance bound w̄ for a control period h (``law`` and the input box
    ``u_max`` as for :func:`largest_period`)."""
    return _largest(
        lambda w: _pred(tube, system, law, kappa0, t_end, period, w, u_max), 0.0, w_hi, geometric=False
    )
