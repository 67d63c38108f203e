"""Certification of a built tube against Theorem 1 (i)–(iv) and Lemma 1 of the paper.

``certify(tube)`` samples the tube on a grid and, between samples, bounds how far γ can move by its
derivative: on a cell of length h a function with |γ̇| ≤ L stays above (a + b)/2 - L h/2 when it is
a and b at the ends. L is taken as the larger end value of |γ̇| plus h/2 times a bound on |γ̈|
(twice the largest |γ̈| sampled at the cell and its neighbours). Cells that this bound cannot decide
are resolved by doubling the grid, up to ``max_samples``; a condition is reported as certified only
when every cell is decided in its favour, so a coarse grid cannot hide an intersection.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from stt_sym.plan import signed_gap
from stt_sym.systems import ControlAffineSystem, system_for
from stt_sym.tubes.base import Tube, TubeSamples

__all__ = ["Certificate", "Condition", "certify"]


@dataclass(frozen=True)
class Condition:
    """One condition: its worst margin (≥ 0 holds, < 0 violated), where, and a readable name."""

    name: str
    description: str
    margin: float
    at_time: float
    holds: bool
    detail: str = ""

    def line(self) -> str:
        mark = "ok  " if self.holds else "FAIL"
        where = f" at t={self.at_time:.3f} s" if np.isfinite(self.at_time) else ""
        extra = f" ({self.detail})" if self.detail else ""
        return f"{mark} {self.name:<10s} {self.description:<44s} margin {self.margin:+.4g}{where}{extra}"


@dataclass(frozen=True)
class Certificate:
    """Report of :func:`certify`. ``certified`` is True when every condition holds."""

    tube: str
    conditions: tuple[Condition, ...]
    samples: int
    max_abs_dgamma: tuple[float, ...]
    max_abs_ddgamma: tuple[float, ...]
    drift_at_tc: tuple[float, ...]
    extras: dict = field(default_factory=dict)

    @property
    def certified(self) -> bool:
        return all(c.holds for c in self.conditions)

    def condition(self, name: str) -> Condition:
        return next(c for c in self.conditions if c.name == name)

    def summary(self) -> str:
        head = (
            f"tube {self.tube}: {'CERTIFIED' if self.certified else 'NOT certified'} ({self.samples} samples)"
        )
        return "\n".join([head] + ["  " + c.line() for c in self.conditions])

    def to_dict(self) -> dict:
        return {
            "tube": self.tube,
            "certified": self.certified,
            "samples": self.samples,
            "conditions": {
                c.name: {"holds": c.holds, "margin": c.margin, "at_time": c.at_time, "detail": c.detail}
                for c in self.conditions
            },
            "max_abs_dgamma": list(self.max_abs_dgamma),
            "max_abs_ddgamma": list(self.max_abs_ddgamma),
            "drift_at_tc": list(self.drift_at_tc),
            "intersected": {
                k: {"margin": m, "at_time": t} for k, (m, t) in self.extras.get("intersected", {}).items()
            },
        }


def _box_margin(lo, hi, box_lo, box_hi) -> tuple[float, int]:
    m = np.minimum(lo - box_lo, box_hi - hi)
    i = int(np.argmin(m))
    return float(m[i]), i


def _cell_lower_bound(values: np.ndarray, dt: np.ndarray, speed: np.ndarray) -> np.ndarray:
    """Lower bound of a function on each cell from its end values and a bound on its speed."""
    return 0.5 * (values[:-1] + values[1:]) - 0.5 * speed * dt


def _speed_bounds(s: TubeSamples) -> np.ndarray:
    """Per cell and dimension, a bound on |γ̇| (see the module docstring). Shape (N-1, n)."""
    h = np.diff(s.t)[:, None]
    d = np.abs(s.dlower)
    dd = np.abs(s.ddlower)
    pad = np.vstack([dd[:1], dd, dd[-1:]])
    dd_cell = 2.0 * np.maximum.reduce([pad[:-3], pad[1:-2], pad[2:-1], pad[3:]])
    return np.maximum(d[:-1], d[1:]) + 0.5 * h * dd_cell


def _avoidance(s: TubeSamples, spec, speed) -> tuple[float, float, str, str, dict]:
    """(iii): worst sampled gap, where, status ("clear", "violated", "undecided"), obstacle,
    and every obstacle the tube intersects, with its deepest overlap and when."""
    h = np.diff(s.t)
    worst, when, status, which, hit = np.inf, np.nan, "clear", "", {}
    for j, u in enumerate(spec.unsafe):
        ulo, uhi = np.array(u.lo), np.array(u.hi)
        gap = signed_gap(s.lower, s.upper, ulo, uhi)
        k = int(np.argmin(gap))
        if gap[k] < worst:
            worst, when, which = float(gap[k]), float(s.t[k]), f"U{j + 1}"
        if gap[k] <= 0:
            status = "violated"
            hit[f"U{j + 1}"] = (float(gap[k]), float(s.t[k]))
            continue
        with np.errstate(invalid="ignore"):
            per_dim = np.maximum(ulo - s.upper, s.lower - uhi)
        per_dim = np.where(np.isnan(per_dim), -np.inf, per_dim)
        lb = np.max(
            [_cell_lower_bound(per_dim[:, i], h, speed[:, i]) for i in range(s.lower.shape[1])], axis=0
        )
        if np.any(lb <= 0) and status == "clear":
            status = "undecided"
    return worst, when, status, which, hit


def certify(
    tube: Tube, *, system: ControlAffineSystem | None = None, samples: int = 4001, max_samples: int = 64001
) -> Certificate:
    """Check Theorem 1 (i)–(iv), Lemma 1 and the model's region on a tube over [0, t_c].

    Parameters
    ----------
    tube : Tube
    samples : int
        Initial grid size; doubled while some cell is undecided, up to ``max_samples``.
    """
    spec = tube.plan.spec
    t_c = spec.t_c
    n_grid = samples
    while True:
        s = tube.sample(np.linspace(0.0, t_c, n_grid))
        speed = _speed_bounds(s)
        worst, when, status, which, hit = _avoidance(s, spec, speed)
        if status != "undecided" or n_grid >= max_samples:
            break
        n_grid = 2 * n_grid - 1
    finite = bool(
        np.all(np.isfinite(s.lower)) and np.all(np.isfinite(s.dlower)) and np.all(np.isfinite(s.ddlower))
    )
    conds = []
    m0, i0 = _box_margin(s.lower[0], s.upper[0], spec.initial.lo_array, spec.initial.hi_array)
    conds.append(Condition("(i)", "Γ(0) ⊂ S", m0, 0.0, m0 >= 0, f"dimension x{i0 + 1}"))
    m1, i1 = _box_margin(s.lower[-1], s.upper[-1], spec.target.lo_array, spec.target.hi_array)
    conds.append(Condition("(ii)", "Γ(t_c) ⊂ T", m1, t_c, m1 >= 0, f"dimension x{i1 + 1}"))
    if spec.unsafe:
        detail = {
            "clear": which,
            "violated": f"intersects {', '.join(hit)}; worst {which}",
            "undecided": f"{which}: undecided between samples",
        }[status]
        conds.append(Condition("(iii)", "Γ(t) ∩ U = ∅ on [0, t_c]", worst, when, status == "clear", detail))
    else:
        conds.append(Condition("(iii)", "Γ(t) ∩ U = ∅ on [0, t_c]", np.inf, np.nan, True, "no obstacles"))
    widths = s.upper - s.lower
    conds.append(
        Condition(
            "(iv)",
            "γ_L < γ_U",
            float(widths.min()),
            float(s.t[np.argmin(widths.min(1))]),
            bool(widths.min() > 0),
        )
    )
    max_d = np.abs(s.dlower).max(axis=0)
    max_dd = np.abs(s.ddlower).max(axis=0)
    conds.append(
        Condition(
            "Lemma 1",
            "γ, γ̇ continuous and bounded (γ̈ finite)",
            0.0 if finite else -np.inf,
            np.nan,
            finite,
            f"max|γ̇|={max_d.max():.3g}, max|γ̈|={max_dd.max():.3g}",
        )
    )
    system = system or system_for(spec)
    rlo, rhi = np.array(system.region_lo), np.array(system.region_hi)
    mr = np.minimum(s.lower - rlo, rhi - s.upper)
    kr = np.unravel_index(np.argmin(mr), mr.shape)
    mreg = float(mr[kr]) if np.isfinite(mr[kr]) else np.inf
    conds.append(
        Condition(
            "model",
            f"Γ(t) inside the region of {system.name!r}",
            mreg,
            float(s.t[kr[0]]) if np.isfinite(mreg) else np.nan,
            mreg > 0,
        )
    )
    drift = s.lower[-1] - np.array(tube.plan.t_lo)
    return Certificate(
        tube.label,
        tuple(conds),
        s.t.size,
        tuple(max_d.tolist()),
        tuple(max_dd.tolist()),
        tuple(drift.tolist()),
        {"intersected": hit},
    )
