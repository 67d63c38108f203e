"""Validated numeric values of a task file: one-line errors that name the field and the entry."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from stt_sym.errors import SpecError

__all__ = ["MAX_COORDINATE", "vector"]

#: Largest |coordinate| of a finite set bound (beyond it a tube's width has too few bits).
MAX_COORDINATE = 1e12


def vector(name: str, value: Any, *, allow_inf: bool) -> tuple[float, ...]:
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__"):
        raise SpecError(f"{name}: expected a list of numbers, got {value!r}")
    out = []
    for i, v in enumerate(value):
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
            raise SpecError(f"{name} (x{i + 1}): expected a number, got {v!r}")
        v = float(v)
        if math.isnan(v):
            raise SpecError(f"{name} (x{i + 1}): NaN is not a valid bound")
        if math.isinf(v) and not allow_inf:
            raise SpecError(f"{name} (x{i + 1})={v}: expected a finite number")
        if math.isfinite(v) and abs(v) > MAX_COORDINATE:
            raise SpecError(
                f"{name} (x{i + 1})={v:g}: expected |value| <= {MAX_COORDINATE:g} (beyond it doubles lose "
                f"the resolution a tube needs)"
            )
        out.append(v)
    if not out:
        raise SpecError(f"{name}: expected at least one entry, got an empty list")
    return tuple(out)
