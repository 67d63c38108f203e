"""The fixed-step fallback where CVODES gives up: RK4 on the caller's grid, and the closed-loop
integration that switches to it from the failing segment on and says so."""

from __future__ import annotations

import casadi as ca
import numpy as np

from stt_sym.ode import rk4_on_grid
from stt_sym.sim.simulate import integrate_segments


def _decay():
    x, t = ca.SX.sym("x", 2), ca.SX.sym("t")
    return {"x": x, "t": t, "ode": ca.vertcat(-x[0], ca.cos(t))}


def test_rk4_on_grid_follows_the_exact_solution():
    ts = np.linspace(0.1, 2.0, 20)
    out = rk4_on_grid(_decay(), 0.0, ts, [1.0, 0.0])
    exact = np.c_[np.exp(-ts), np.sin(ts)]
    assert np.max(np.abs(out - exact)) < 1e-10


def test_rk4_on_grid_stops_at_a_non_finite_state():
    x, t = ca.SX.sym("x"), ca.SX.sym("t")
    out = rk4_on_grid({"x": x, "t": t, "ode": x**3}, 0.0, np.linspace(0.5, 5.0, 10), [10.0])
    assert np.isnan(out[-1]).all() and np.all(np.isfinite(out[np.isfinite(out[:, 0])]))


def test_a_segment_cvodes_gives_up_on_is_finished_by_rk4_and_noted():
    ts = np.linspace(0.0, 2.0, 41)
    edges = [0.0, 1.0, 2.0]

    def starved(lo, hi):  # CVODES may take 3 steps only: it gives up on the first segment
        return {"max_num_steps": 3, "disable_internal_warnings": True}

    out, notes = integrate_segments(_decay(), ts, np.array([1.0, 0.0]), edges, starved, "starved")
    assert len(notes) == 1 and "integration failed after t=0 s" in notes[0] and "fixed-step RK4" in notes[0]
    exact = np.c_[np.exp(-ts), np.sin(ts)]
    assert np.max(np.abs(out - exact)) < 1e-9
