"""The control law at its singular points: never NaN or inf, violations flagged."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from stt_sym import STTController, build_tube
from stt_sym.control.law import control_law


@pytest.fixture(
    scope="module",
    params=[("closed-form", None), ("smooth", "guarded"), ("smooth", "paper"), ("circumvent", None)],
)
def ctrl(request, safe_plan):
    kind, mode = request.param
    return STTController(build_tube(safe_plan, kind, mode=mode))


def _eval(ctrl, t, x, z=None):
    z = ctrl.tube.z0 if z is None else z
    u, e, v = ctrl.function(t, np.asarray(x, float), z)
    return np.array(u).ravel(), np.array(e).ravel(), float(v)


def test_centre_of_tube_gives_zero_input(ctrl):
    lo, up = (np.array(a).ravel() for a in ctrl.tube.bounds(0.0, ctrl.tube.z0))
    u, e, v = _eval(ctrl, 0.0, 0.5 * (lo + up))
    assert np.allclose(u, 0, atol=1e-12) and np.allclose(e, 0, atol=1e-12) and v == 0


@pytest.mark.parametrize("t", [80.0, 80.0 - 1e-12, 80.0 + 1e-12, 88.0, 1e6, -1.0])
def test_time_at_and_beyond_t_c_is_finite(ctrl, t):
    u, e, _v = _eval(ctrl, t, [11.2, 7.2, 0.0])
    assert np.all(np.isfinite(u)) and np.all(np.isfinite(e))


@pytest.mark.parametrize("offset", [0.0, 1e-15, 1e-6, 0.3, 10.0, 1e12])
def test_on_and_beyond_the_boundary_is_finite_and_flagged(ctrl, offset):
    lo, up = (np.array(a).ravel() for a in ctrl.tube.bounds(0.0, ctrl.tube.z0))
    x = 0.5 * (lo + up)
    x[0] = up[0] + offset
    u, e, v = _eval(ctrl, 0.0, x)
    assert np.all(np.isfinite(u))
    assert v == 1.0 and e[0] >= 1.0
    assert u[0] < 0  # pushes back into the tube


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_state_is_flagged_not_propagated(ctrl, bad):
    u, e, v = _eval(ctrl, 10.0, [bad, 0.2, 0.0])
    # Every output is finite, the reported e too (clipped to ±1e300, far outside the tube).
    assert np.all(np.isfinite(u)) and np.all(np.isfinite(e)) and v == 1.0
    assert abs(float(np.ravel(e)[0])) >= 1.0


def test_nan_time_is_finite(ctrl):
    u, e, v = _eval(ctrl, np.nan, [0.2, 0.2, 0.0])
    assert np.all(np.isfinite(u)) and np.all(np.isfinite(e)) and v == 1.0


@pytest.mark.parametrize("width", [1e-3, 1e-9, 1e-15, 0.0, -1.0])
def test_tiny_or_collapsed_tube_width_is_finite(width):
    x, lo = ca.SX.sym("x"), ca.SX.sym("lo")
    u, e, v = control_law(x, lo, lo + width, 1.0, 1 - 1e-9)
    f = ca.Function("f", [x, lo], [u, e, v])
    for xv in (0.0, width / 2, width, 1.0):
        uu, _ee, _vv = (float(a) for a in f(xv, 0.0))
        assert np.isfinite(uu)


def test_law_matches_the_paper_formula():
    x, lo, up = ca.SX.sym("x"), ca.SX.sym("lo"), ca.SX.sym("up")
    u, *_ = control_law(x, lo, up, 2.0, 1 - 1e-9)
    f = ca.Function("f", [x, lo, up], [u])
    rng = np.random.default_rng(0)
    for _ in range(50):
        a, w = rng.uniform(-5, 5), rng.uniform(0.1, 2)
        xv = a + w * rng.uniform(0.01, 0.99)
        e = (2 * xv - (2 * a + w)) / w
        expected = -2.0 * 4 / (w * (1 - e**2)) * np.log((1 + e) / (1 - e))
        assert float(f(xv, a, a + w)) == pytest.approx(expected, rel=1e-12)


def test_stateful_call_advances_z_like_the_integrator(safe_plan):
    tube = build_tube(safe_plan, "smooth", mode="guarded")
    c = STTController(tube, tube_step=0.005)
    ts = np.linspace(0, 88, 177)
    zs = tube.integrate_z(ts)
    x = np.array([1.0, 0.3, 0.1])
    c.reset()
    for t, z in zip(ts, zs):
        u = c(t, x)
        # Trapezoidal steps, global error O(h²): measured 2.4e-5 at h = 0.01 and 2.3e-7 at h = 0.001
        # against CVODES (rtol 1e-10) over the case study, so 1e-5 at h = 0.005.
        assert np.abs(c._z - z).max() < 1e-5
        assert np.array_equal(u, np.array(c.function(t, x, c._z)[0]).ravel())


@pytest.mark.parametrize("t", [np.nan, np.inf, 1e12])
def test_stateful_call_at_extreme_times_is_finite_and_cheap(safe_plan, t):
    c = STTController(build_tube(safe_plan, "smooth", mode="guarded"))
    c(0.0, [0.25, 0.25, 0.0])
    u = c(t, [11.2, 7.2, 0.0])
    assert np.all(np.isfinite(u)) and np.all(np.isfinite(c._z))
    if np.isfinite(t):  # stepped only to t_rest, where z has reached its final value
        z_end = build_tube(safe_plan, "smooth", mode="guarded").integrate_z(np.array([0.0, c.tube.t_rest]))[
            -1
        ]
        assert np.allclose(c._z, z_end, atol=1e-4)
