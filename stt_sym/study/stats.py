"""Statistics of a group of rows: the one aggregation a study's summary and the scenario matrix
both use.

Rows of runs that failed (status "error") count as runs that did not meet the task and as errors;
every metric is taken over the other rows, with missing values (None, NaN: an undecided clearance,
an error row's outcome) left out in the same way everywhere. Compute per decision is pooled: the
median and p99 of every decision of every run together (from the runs' time histograms,
:func:`stt_sym.sim.metrics.pooled_quantile`), not a quantile of per-run quantiles.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np

from stt_sym.sim.metrics import pooled_quantile
from stt_sym.study.report import Row

__all__ = ["Z95", "finite", "finite_min", "group_stats", "median", "p90", "summarise", "wilson_interval"]

#: z of the two-sided 95 % normal quantile, Φ⁻¹(0.975).
Z95 = 1.959963984540054


def wilson_interval(successes: int, runs: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion k/n (95 % by default).

    (p̂ + z²/2n ± z √(p̂(1 - p̂)/n + z²/4n²)) / (1 + z²/n): unlike p̂ ± z √(p̂(1-p̂)/n) it is never
    empty at k = 0 or k = n and stays inside [0, 1].
    """
    if runs <= 0:
        return (0.0, 1.0)
    p = successes / runs
    d = 1 + z * z / runs
    centre = (p + z * z / (2 * runs)) / d
    half = z * math.sqrt(p * (1 - p) / runs + z * z / (4 * runs * runs)) / d
    # At k = 0 (k = n) the lower (upper) end is exactly 0 (1); the subtraction would leave rounding.
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == runs else min(1.0, centre + half)
    return lo, hi


def finite(values: Iterable) -> np.ndarray:
    """The values that are numbers and finite (None and NaN left out; ±inf too)."""
    return np.array([v for v in values if v is not None and np.isfinite(v)], dtype=float)


def median(values: Iterable) -> float | None:
    v = finite(values)
    return float(np.median(v)) if v.size else None


def p90(values: Iterable) -> float | None:
    v = finite(values)
    return float(np.percentile(v, 90)) if v.size else None


def finite_min(values: Iterable) -> float | None:
    """The least value that is a number (None and NaN left out; -inf, a collision into an
    unbounded obstacle, and +inf, no obstacle at all, kept): the same whatever the rows' order."""
    v = [float(x) for x in values if x is not None and not math.isnan(x)]
    return min(v) if v else None


def _count(rows: Sequence[Row], attr: str):
    """How many rows have ``attr`` True; None when no row states it."""
    vals = [getattr(r, attr) for r in rows]
    return sum(v is True for v in vals) if any(v is not None for v in vals) else None


def group_stats(every: Sequence[Row]) -> dict:
    """The statistics of one group of rows (one method at one study point or matrix cell)."""
    k = sum(r.satisfied for r in every)
    lo, hi = wilson_interval(k, len(every))
    rs = [r for r in every if r.status != "error"]
    hists = [r.decision_time_hist for r in rs if r.decision_time_hist]
    ticks = [r.tick_cpu_hist for r in rs if r.tick_cpu_hist]
    return {
        "runs": len(every),
        "successes": k,
        "success_rate": k / len(every) if every else 0.0,
        "wilson_lo": lo,
        "wilson_hi": hi,
        "errors": len(every) - len(rs),
        "collisions": sum(r.collided for r in rs),
        "undecided": sum(r.between_samples == "undecided" for r in rs),
        "deadlocks": sum(r.deadlock for r in rs),
        "late_or_missed": sum(r.late for r in rs),
        "arrived_late": sum(r.arrived_late for r in rs),
        "never_arrived": sum(r.never_arrived for r in rs),
        "arrival_time_max": max((r.arrival_time for r in rs if r.arrival_time is not None), default=None),
        "held_certified": (
            sum(r.held_certificate == "certified" for r in rs)
            if any(r.held_certificate is not None for r in rs)
            else None
        ),
        "certificate_violations": _count(rs, "certificate_violated"),
        "guarantee": rs[0].guarantee if rs else None,
        "guarantee_kept": sum(r.guarantee_kept is True for r in rs) if any(r.guarantee for r in rs) else None,
        "solver_failures": (
            sum(r.solver_failures for r in rs if r.solver_failures is not None)
            if any(r.solver_failures is not None for r in rs)
            else None
        ),
        "effort_median": median(r.effort_l2 for r in rs),
        "effort_p90": p90(r.effort_l2 for r in rs),
        "effort_ratio_median": median(r.effort_ratio for r in rs),
        "effort_ratio_p90": p90(r.effort_ratio for r in rs),
        "w_energy_median": median(r.w_energy for r in rs),
        "min_clearance_min": finite_min(r.min_clearance for r in rs),
        "decision_time_median_us": (
            pooled_quantile(hists, 0.5) if hists else median(r.decision_time_median_us for r in rs)
        ),
        "decision_time_p99_us": pooled_quantile(hists, 0.99) if hists else None,
        "tick_cpu_median_us": pooled_quantile(ticks, 0.5) if ticks else None,
        "tick_cpu_p99_us": pooled_quantile(ticks, 0.99) if ticks else None,
        "cpu_per_control_s_mean": float(np.mean(cpu))
        if (cpu := finite(r.cpu_per_control_s for r in rs)).size
        else None,
        "design_s_max": max((r.design_s for r in rs if r.design_s is not None), default=None),
        "velocity_violations": _total(rs, "velocity_violations"),
        "input_violations": _total(rs, "input_violations"),
        "peak_velocity_max": max(
            (r.peak_velocity for r in rs if getattr(r, "peak_velocity", None) is not None), default=None
        ),
    }


def _total(rs: Sequence[Row], key: str) -> int | None:
    """The sum of a count over the rows that have it (None where none has)."""
    vals = [getattr(r, key, None) for r in rs]
    vals = [v for v in vals if v is not None]
    return int(sum(vals)) if vals else None


def summarise(rows: Sequence[Row]) -> list[dict]:
    """One line per method and study point (sweep point, disturbance class, gain range): success
    (the task, the one rule) with its 95 % Wilson interval, failures, the method's own guarantee
    (runs that kept it; solver failures), effort (and ÷ L*²/t_c), ∫‖w‖², saturation, clearance
    and compute per decision, by :func:`group_stats` (the matrix's too).

    A run in error (:func:`~stt_sym.study.rows.error_row`) counts as a run that did not succeed
    and in ``errors``; the metrics are those of the other runs."""
    groups: dict[tuple, list[Row]] = {}
    for r in rows:
        kind = r.disturbance.get("kind", "none")
        key = (r.method, r.control_period_s, r.bound, r.u_max, r.gain_error, r.drift, kind, r.gain_scale)
        groups.setdefault(key, []).append(r)
    out = []
    for (method, period, bound, u_max, ge, dr, kind, gs), every in groups.items():
        rs = [r for r in every if r.status != "error"]
        reach = [r.reach_time for r in rs if r.reach_time is not None]
        native = [r.compute_native_us for r in rs if r.compute_native_us is not None]
        out.append(
            {
                "method": method,
                "label": (rs or every)[0].label,
                "control_period_s": period,
                "bound": bound,
                "u_max": u_max,
                "gain_error": ge,
                "drift": dr,
                "disturbance": kind,
                "gain_scale": gs,
                "gain_range": "nominal" if tuple(gs) == (1.0, 1.0) else f"[{gs[0]:g}, {gs[1]:g}]",
                **group_stats(every),
                "peak_u_mean": (
                    float(np.mean([r.peak_u for r in rs if np.isfinite(r.peak_u)] or [np.inf]))
                    if rs
                    else None
                ),
                "saturated_fraction_mean": float(np.mean([r.saturated_fraction for r in rs])) if rs else None,
                "reach_time_mean": float(np.mean(reach)) if reach else None,
                "compute_native_us": float(np.median(native)) if native else None,
                "compute_native_what": next((r.compute_native_what for r in rs if r.compute_native_us), None),
                "wall_time_per_run_s": float(np.mean([r.wall_time_s for r in rs])) if rs else None,
            }
        )
    return out
