"""ODE solutions on a caller's output grid, for every grid a caller may pass.

CasADi's CVODES interface treats an output time closer than about 1e-9 to the current time (in
the integrator's own time unit) as reached and returns the current state for it, without stepping
and without an error; on a grid finer than that it never advances. A grid of 10⁶ points over
t_c = 4.8·10⁻⁴ s (spacing 4.8·10⁻¹⁰ s) so came back as z = 0. :func:`solve_on_grid` integrates
in the caller's time when every output is at least :data:`MIN_GAP` (relative to the end time)
after the previous one, and otherwise in the segment's normalised time τ = (t - t₀)/(t_end - t₀)
∈ [0, 1], where a grid of up to 10⁸ points has no such gap; an output still closer than
:data:`MIN_GAP` to the previous one (a near-duplicate time) is filled by one explicit Euler step
from it, whose error ½|ẍ| Δt² is far below the integration tolerance for such a Δt.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

__all__ = ["MIN_GAP", "first_line", "solve_on_grid"]

#: The smallest gap between output times, in normalised time, handed to the integrator.
MIN_GAP = 1e-8


def solve_on_grid(dae: dict, t0: float, grid, x0, opts: dict, name: str = "ode") -> np.ndarray:
    """x(t) at every time of the sorted ``grid`` (all > ``t0``), shape (len(grid), nx).

    ``dae`` is CasADi's {"x", "t", "ode"} (SX or MX); ``opts`` are CVODES options in the original
    time unit (``max_step_size`` is rescaled). A RuntimeError of the integrator propagates.
    """
    grid = np.asarray(grid, dtype=float)
    t0 = float(t0)
    span = float(grid[-1]) - t0
    if not span > 0.0:
        raise ValueError(f"solve_on_grid: expected output times after t0={t0:g}, got up to {grid[-1]:g}")
    x, t, ode = dae["x"], dae["t"], dae["ode"]
    gaps = np.diff(np.r_[t0, grid])
    if np.all(gaps >= MIN_GAP * max(1.0, abs(float(grid[-1])))):
        # Every output is far enough from the previous one: integrate in the caller's time.
        integ = ca.integrator(name, "cvodes", dae, t0, grid.tolist(), opts)
        return np.asarray(integ(x0=x0)["xf"].full()).T
    tau = type(t).sym("tau")
    scaled = {"x": x, "t": tau, "ode": span * ca.substitute(ode, t, t0 + span * tau)}
    opts = dict(opts)
    if "max_step_size" in opts:
        opts["max_step_size"] = opts["max_step_size"] / span
    taus = (grid - t0) / span
    keep = np.zeros(taus.size, dtype=bool)
    last = 0.0
    for k, s in enumerate(taus):
        if k == taus.size - 1 or (s - last >= MIN_GAP and taus[-1] - s >= MIN_GAP):
            keep[k] = True
            last = s
    integ = ca.integrator(name, "cvodes", scaled, 0.0, taus[keep].tolist(), opts)
    solved = np.asarray(integ(x0=x0)["xf"].full()).T
    out = np.empty((taus.size, solved.shape[1]))
    out[keep] = solved
    if not keep.all():
        f = ca.Function("f", [t, x], [ode])
        prev_t, prev_x = t0, np.asarray(x0, dtype=float).ravel()
        j = 0
        for k in range(taus.size):
            if keep[k]:
                prev_t, prev_x = float(grid[k]), solved[j]
                j += 1
            else:
                out[k] = prev_x + (float(grid[k]) - prev_t) * np.asarray(f(prev_t, prev_x)).ravel()
    return out


def first_line(exc: BaseException) -> str:
    """The line of a CVODES error that says what went wrong (its CV_ flag), or the last line."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    tail = [ln[ln.index("CVode returned") :] if "CVode returned" in ln else ln for ln in lines if "CV_" in ln]
    return (tail[-1] if tail else lines[-1] if lines else type(exc).__name__).strip()[:200]
