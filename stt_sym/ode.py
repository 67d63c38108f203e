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

from collections.abc import Callable

import casadi as ca
import numpy as np

__all__ = ["FALLBACK_SUBSTEPS", "MIN_GAP", "first_line", "rk4_on_grid", "rk4_states", "solve_on_grid"]

#: Classical RK4 sub-steps per output interval of :func:`rk4_on_grid`.
FALLBACK_SUBSTEPS = 8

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
    keep = _spaced(taus)
    integ = ca.integrator(name, "cvodes", scaled, 0.0, taus[keep].tolist(), opts)
    solved = np.asarray(integ(x0=x0)["xf"].full()).T
    out = np.empty((taus.size, solved.shape[1]))
    out[keep] = solved
    if not keep.all():
        # Each near-duplicate time from the last kept output before it (x0 at t0 if none), in one
        # mapped evaluation of the right-hand side.
        f = ca.Function("f", [t, x], [ode])
        last = np.maximum.accumulate(np.where(keep, np.arange(taus.size), -1))
        fill = np.flatnonzero(~keep)
        src = last[fill]
        base_t = np.where(src >= 0, grid[np.maximum(src, 0)], t0)
        x0v = np.asarray(x0, dtype=float).ravel()
        base_x = np.where((src >= 0)[:, None], out[np.maximum(src, 0)], x0v[None, :])
        slope = np.asarray(f.map(fill.size)(base_t[None, :], base_x.T).full()).T
        out[fill] = base_x + (grid[fill] - base_t)[:, None] * slope
    return out


def _spaced(taus: np.ndarray) -> np.ndarray:
    """Outputs to hand to the integrator: each at least MIN_GAP after the previous one kept (and
    after 0), the last always, none within MIN_GAP before it. Greedy in time order; an output
    already MIN_GAP after its predecessor is kept without a look back (it is at least that far from
    the last one kept), so the loop runs only over the near-duplicates."""
    n = taus.size
    keep = np.diff(np.r_[0.0, taus]) >= MIN_GAP
    keep &= taus[-1] - taus >= MIN_GAP
    keep[-1] = True
    # The last output kept so far before each index, among the ones kept without a look back.
    idx = np.maximum.accumulate(np.where(keep, np.arange(n), -1))
    added = -np.inf  # the last near-duplicate kept
    for k in np.flatnonzero(~keep):
        j = idx[k - 1] if k else -1
        last = max(taus[j] if j >= 0 else 0.0, added)
        if taus[k] - last >= MIN_GAP and taus[-1] - taus[k] >= MIN_GAP:
            keep[k] = True
            added = taus[k]
    return keep


def first_line(exc: BaseException) -> str:
    """The line of a CVODES error that says what went wrong (its CV_ flag), or the last line."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    tail = [ln[ln.index("CVode returned") :] if "CVode returned" in ln else ln for ln in lines if "CV_" in ln]
    return (tail[-1] if tail else lines[-1] if lines else type(exc).__name__).strip()[:200]


def rk4_states(f: Callable, t, x, h, substeps: int) -> list:
    """States after each of ``substeps`` classical RK4 steps of h/substeps for ẋ = f(t, x).

    The one fixed-step scheme of the project: the sampled-data plant, its C export, the MPC's
    prediction and the reference's shooting intervals all use it.
    """
    hs = h / substeps
    xk, out = x, []
    for i in range(substeps):
        tk = t + i * hs
        k1 = f(tk, xk)
        k2 = f(tk + hs / 2, xk + hs / 2 * k1)
        k3 = f(tk + hs / 2, xk + hs / 2 * k2)
        k4 = f(tk + hs, xk + hs * k3)
        xk = xk + hs / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        out.append(xk)
    return out


def rk4_on_grid(dae: dict, t0: float, grid, x0, substeps: int = FALLBACK_SUBSTEPS) -> np.ndarray:
    """x(t) at every time of the sorted ``grid`` (all > ``t0``) by classical RK4 with ``substeps``
    fixed steps per output interval: the fallback where CVODES gives up (a closed loop whose
    bounded but steep vector field, e.g. a barrier law at its clip, it cannot step through). Its
    error is not controlled; a caller says the run was integrated so. Rows after the first
    non-finite state are NaN."""
    x, t, ode = dae["x"], dae["t"], dae["ode"]
    f = ca.Function("rk4_rhs", [t, x], [ode])
    ta, xa, h = type(t).sym("ta"), type(x).sym("xa", x.numel()), type(t).sym("h")
    xk = rk4_states(f, ta, xa, h, substeps)[-1]
    step = ca.Function("rk4_interval", [xa, ta, h], [xk])
    grid = np.asarray(grid, dtype=float)
    starts = np.r_[float(t0), grid[:-1]]
    # One accumulated call over every interval (the state carried from one to the next).
    acc = step.mapaccum("rk4_grid", grid.size)
    out = np.asarray(
        acc(np.asarray(x0, dtype=float).ravel(), starts[None, :], (grid - starts)[None, :]).full()
    ).T
    bad = np.flatnonzero(~np.all(np.isfinite(out), axis=1))
    if bad.size:
        out[bad[0] :] = np.nan
    return out
