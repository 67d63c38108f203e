"""One validator per run quantity: the control period h, the disturbance bound w̄ and the input box u_max.

Every entry point (the command line, the study engine, the method registry, the sampled-data
certificate, the baselines) checks these quantities here, so a bad value gets the same one-line
:class:`~stt_sym.errors.SpecError` wherever it enters: ``FIELD=VALUE: expected ...``.

The disturbance bound has an upper limit besides w̄ ≥ 0. Over a run of t_end seconds the
disturbance alone may move the state by up to w̄ · t_end (ẋ = f + g u + w, ‖w‖∞ ≤ w̄). Beyond
:data:`~stt_sym.task.spec.MAX_COORDINATE` (the largest coordinate a task may have: past it doubles
lose the resolution a tube needs) no run can be meaningful, and its squares (∫‖w‖², the integrator's
error norms) overflow long before w̄ reaches the largest double. So w̄ ≤ MAX_COORDINATE / t_end
(:func:`max_disturbance`); for the paper's case study (t_end = 1.1 · 80 s) that is about 1.1e10.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from stt_sym.errors import SpecError
from stt_sym.task.spec import MAX_COORDINATE, max_disturbance

__all__ = [
    "BOUND",
    "MAX_TICKS",
    "PERIOD",
    "U_MAX",
    "Quantity",
    "check_bound",
    "check_period",
    "check_u_max",
    "max_disturbance",
]


def _number(value) -> float | None:
    if isinstance(value, bool):
        return None
    try:
        return float(value)
    except (TypeError, ValueError):
        return None


@dataclass(frozen=True)
class Quantity:
    """A run quantity: its name, what a valid value is (in words) and the test of one."""

    name: str
    expected: str

    def valid(self, v: float) -> bool:
        if self.name == "period":
            return math.isfinite(v) and v > 0
        if self.name == "bound":
            return math.isfinite(v) and v >= 0
        return v > 0  # u_max: inf means none; refuses NaN

    def check(self, value, field: str | None = None) -> float:
        """``value`` as a float, or a one-line SpecError naming ``field`` (default: the name)."""
        v = _number(value)
        if v is None or not self.valid(v):
            raise SpecError(f"{field or self.name}={value!r}: expected {self.expected}")
        return v


PERIOD = Quantity("period", "a finite control period > 0 [s]")
BOUND = Quantity("bound", "a finite disturbance bound >= 0")
U_MAX = Quantity("u_max", "an input bound > 0 (inf: none)")


#: Most control ticks a held-loop design is certified over (the run's own sample cap): beyond it
#: the certificate's per-tick windows alone would take gigabytes.
MAX_TICKS = 2_000_000


def check_period(value, field: str = "period", *, t_end: float | None = None) -> float:
    """A control period h: finite and > 0 [s]; over a run of ``t_end`` s at most :data:`MAX_TICKS`
    ticks."""
    v = PERIOD.check(value, field)
    if t_end is not None and not t_end / v <= MAX_TICKS:
        raise SpecError(
            f"{field}={value!r}: {t_end:.6g} s / {v:g} s = {t_end / v:.3g} ticks exceeds the cap of "
            f"{MAX_TICKS:.0e}; expected a longer period or a shorter simulation.horizon · t_c"
        )
    return v


def check_u_max(value, field: str = "u_max") -> float:
    """An input box |u_i| ≤ u_max: > 0, ``inf`` for none."""
    return U_MAX.check(value, field)


def check_bound(value, field: str = "bound", *, t_end: float | None = None) -> float:
    """A disturbance bound w̄: finite, ≥ 0 and, over a run of ``t_end`` s, ≤ :func:`max_disturbance`."""
    v = BOUND.check(value, field)
    if t_end is not None and v > max_disturbance(t_end):
        raise SpecError(
            f"{field}={value!r}: expected a disturbance bound <= {max_disturbance(t_end):.3g} "
            f"({MAX_COORDINATE:g} / {t_end:g} s: beyond it the disturbance alone moves the state farther "
            f"than any coordinate of a task)"
        )
    return v
