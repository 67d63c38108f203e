"""The obstacle model: validation, motion, exact swept sets, distances in NumPy and CasADi."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from stt_sym.errors import SpecError
from stt_sym.task.obstacles import Obstacle

INF = float("inf")


def _random_obstacle(rng, n=3):
    """A box (unbounded in x3) or a disk in (x1, x2), static or moving in (x1, x2)."""
    box = rng.random() < 0.5
    pad = (0.0,) if box else ()  # a box has a displacement per dimension: none in the unbounded x3
    motion = rng.choice(["static", "velocity", "path"])
    extra = {}
    if motion == "velocity":
        extra["velocity"] = (*rng.uniform(-0.5, 0.5, 2), *pad)
    elif motion == "path":
        times = np.cumsum(rng.uniform(0.2, 2.0, rng.integers(1, 5)))
        extra["path"] = tuple((t, *rng.uniform(-1, 1, 2), *pad) for t in times)
    if box:
        lo = rng.uniform(-1, 1, 2)
        hi = lo + rng.uniform(0.1, 1.0, 2)
        return Obstacle("box", (*lo, -INF), (*hi, INF), n=n, **extra)
    c, r = tuple(rng.uniform(-1, 1, 2)), float(rng.uniform(0.1, 0.6))
    return Obstacle("disk", center=c, radius=r, n=n, **extra)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"shape": "disk", "center": (0.0, 0.0), "radius": 0.0}, "radius=0.0: expected a positive"),
        ({"shape": "disk", "center": (0.0, 0.0), "radius": -1.0}, "radius=-1.0"),
        ({"shape": "disk", "center": (0.0, float("nan")), "radius": 1.0}, "center[1]=nan"),
        (
            {"shape": "disk", "center": (0.0, 0.0), "radius": 1.0, "path": ((1.0, 0, 0), (0.5, 1, 1))},
            "strictly increasing",
        ),
        ({"shape": "disk", "center": (0.0, 0.0), "radius": 1.0, "path": ((1.0, 0),)}, "expected 3"),
        (
            {"shape": "disk", "center": (0.0, 0.0), "radius": 1.0, "velocity": (1.0,)},
            "velocity: has 1 entries",
        ),
        (
            {
                "shape": "disk",
                "center": (0.0, 0.0),
                "radius": 1.0,
                "velocity": (1.0, 0),
                "path": ((0, 0, 0),),
            },
            "both velocity and path",
        ),
        ({"shape": "box", "lo": (0.0, -INF), "hi": (1.0, INF), "velocity": (0.0, 0.2)}, "moves in x2"),
        ({"shape": "box", "lo": (0.0, 0.0), "hi": (1.0, 1.0), "velocity": (INF, 0.0)}, "expected a finite"),
        ({"shape": "ellipse", "center": (0.0,), "radius": 1.0}, "shape='ellipse'"),
        ({"shape": "disk", "center": (0.0, 0.0, 0.0, 0.0), "radius": 1.0, "n": 3}, "has 4 entries"),
    ],
)
def test_invalid_obstacles_are_refused_with_one_line(kwargs, message):
    with pytest.raises(SpecError) as err:
        Obstacle(name="U1", **kwargs)
    assert message in str(err.value) and "\n" not in str(err.value)
    assert str(err.value).startswith("U1")


def test_motion_velocity_and_path():
    v = Obstacle("disk", center=(1.0, 1.0), radius=0.25, velocity=(0.0, 0.2), n=3)
    np.testing.assert_allclose(v.displacement([-1.0, 0.0, 2.0]), [[0, 0], [0, 0], [0, 0.4]])
    p = Obstacle(
        "box", (4.0, 1.0, -INF), (4.5, 1.5, INF), path=((0, 0, 0, 0), (10, 0, 4.75, 0), (20, 3.75, 4.75, 0))
    )
    np.testing.assert_allclose(
        p.displacement([-5.0, 5.0, 15.0, 30.0]), [[0, 0, 0], [0, 2.375, 0], [1.875, 4.75, 0], [3.75, 4.75, 0]]
    )
    lo, hi = p.box_at(15.0)
    np.testing.assert_allclose(lo[:2], [5.875, 5.75])
    np.testing.assert_allclose(hi[:2], [6.375, 6.25])
    assert p.moving and p.motion == "path" and not Obstacle("box", (0.0,), (1.0,)).moving


def test_displacement_range_is_exact_for_piecewise_linear_motion():
    rng = np.random.default_rng(0)
    for _ in range(200):
        ob = _random_obstacle(rng)
        a = rng.uniform(-1, 8)
        b = a + rng.uniform(0, 4)
        ts = np.r_[np.linspace(a, b, 2001), [t for t in ob.motion_times() if a <= t <= b]]
        d = ob.displacement(ts)
        lo, hi = ob.displacement_range(a, b)
        np.testing.assert_allclose(lo[0], d.min(axis=0), atol=1e-12)
        np.testing.assert_allclose(hi[0], d.max(axis=0), atol=1e-12)


def test_separation_is_a_lower_bound_of_the_distance_over_the_cell():
    rng = np.random.default_rng(1)
    for _ in range(300):
        ob = _random_obstacle(rng)
        blo = rng.uniform(-2, 2, 3)
        bhi = blo + rng.uniform(0.01, 0.5, 3)
        a = rng.uniform(0, 5)
        b = a + rng.uniform(0, 1)
        sep = ob.separation(blo, bhi, a, b)[0]
        ts = rng.uniform(a, b, 400)
        xs = rng.uniform(blo, bhi, (400, 3))
        corners = np.array(np.meshgrid(*zip(blo, bhi))).reshape(3, -1).T
        xs = np.r_[xs, corners]
        ts = np.r_[ts, np.full(len(corners), a)]
        assert sep <= ob.distance(xs, ts).min() + 1e-12


def test_ball_separation_is_tight_for_a_static_ball():
    ob = Obstacle("disk", center=(0.0, 0.0), radius=0.5, n=2)
    # A box whose nearest corner is at (1, 1): distance sqrt(2) - 0.5 exactly (to rounding).
    assert ob.separation([1.0, 1.0], [2.0, 2.0], 0.0, 1.0)[0] == pytest.approx(np.sqrt(2) - 0.5, rel=1e-14)
    # The bounding box would call a box at (0.4, 0.4) a collision; the ball does not.
    assert ob.separation([0.4, 0.4], [0.5, 0.5], 0.0, 0.0)[0] > 0
    assert ob.distance(np.array([0.3, 0.0]), 0.0) == pytest.approx(-0.2)


def test_casadi_distance_equals_numpy():
    rng = np.random.default_rng(2)
    x, t = ca.SX.sym("x", 3), ca.SX.sym("t")
    for _ in range(50):
        ob = _random_obstacle(rng)
        f = ca.Function("d", [x, t], [ob.distance_expr(x, t)])
        for _ in range(20):
            xi, ti = rng.uniform(-2, 2, 3), rng.uniform(-1, 9)
            assert float(f(xi, ti)) == pytest.approx(float(ob.distance(xi, ti)), abs=1e-12)


def test_swept_box_holds_the_obstacle_at_every_time():
    rng = np.random.default_rng(3)
    for _ in range(100):
        ob = _random_obstacle(rng)
        a = rng.uniform(0, 5)
        b = a + rng.uniform(0, 2)
        lo, hi = ob.static_box(b) if a == 0 else ob.swept_box(a, b)
        for t in np.linspace(a, b, 50):
            blo, bhi = ob.box_at(t)
            assert np.all(lo <= blo) and np.all(bhi <= hi)
