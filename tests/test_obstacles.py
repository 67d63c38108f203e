"""The obstacle model: validation, motion, exact swept sets, distances in NumPy and CasADi."""

from __future__ import annotations

import tomllib

import casadi as ca
import numpy as np
import pytest

from stt_sym.errors import SpecError
from stt_sym.task.obstacles import Obstacle
from stt_sym.task.spec import spec_from_dict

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
        ({"shape": "disk", "center": (0.0, float("nan")), "radius": 1.0}, "center (x2): NaN"),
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


ARENA = """
name = "arena"
t_c = 5.0
x0 = [0.25, 0.25, 0.0]
[initial]
lo = [0.0, 0.0, -0.5]
hi = [0.5, 0.5, 0.5]
[target]
lo = [2.5, 2.5, -0.5]
hi = [3.0, 3.0, 0.5]
[tube]
delta = 1.0
delta_t = 0.1
[[unsafe]]
lo = [1.5, 0.5, -inf]
hi = [2.0, 1.0, inf]
[[unsafe]]
shape = "disk"
center = [1.0, 1.5]
radius = 0.25
[[unsafe]]
shape = "disk"
center = [0.95, 0.35]
radius = 0.25
velocity = [0.0, 0.2]
[[unsafe]]
name = "cart"
lo = [2.2, 0.2, -inf]
hi = [2.4, 0.4, inf]
path = [[0.0, 0.0, 0.0, 0.0], [2.0, 0.0, 0.5, 0.0], [4.0, -0.5, 0.5, 0.0]]
"""


def _arena(**replace):
    text = ARENA
    for old, new in replace.items():
        text = text.replace(old, new)
    return spec_from_dict(tomllib.loads(text))


def test_the_task_format_states_boxes_disks_and_moving_obstacles():
    spec = _arena()
    kinds = [(u.shape, u.motion) for u in spec.unsafe]
    assert kinds == [("box", "static"), ("disk", "static"), ("disk", "velocity"), ("box", "path")]
    assert all(u.n == 3 for u in spec.unsafe) and spec.has_moving_obstacles
    lo, hi = spec.obstacle_boxes[2]  # the moving disk over [0, horizon · t_c]
    t_end = spec.simulation.horizon * spec.t_c
    np.testing.assert_allclose(lo[:2], [0.7, 0.1])
    np.testing.assert_allclose(hi[:2], [1.2, 0.6 + 0.2 * t_end])
    assert np.isinf(lo[2]) and np.isinf(hi[2])


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ("radius = 0.25\nvelocity", "radius = -0.25\nvelocity", "U3.radius=-0.25"),
        ("[2.0, 0.0, 0.5, 0.0]", "[-1.0, 0.0, 0.5, 0.0]", "U4.path[1]: t=-1 after t=0"),
        ("[2.0, 0.0, 0.5, 0.0]", "[2.0, 0.0, 0.5]", "U4.path[1]: has 3 entries, expected 4"),
        ("[4.0, -0.5, 0.5, 0.0]", "[4.0, -0.5, 0.5, 0.1]", "U4: moves in x3, where it is unbounded"),
        (
            "velocity = [0.0, 0.2]",
            "velocity = [0.0, 0.2]\npath = [[0.0, 0.0, 0.0]]",
            "both velocity and path",
        ),
        ("velocity = [0.0, 0.2]", "velocity = [0.0, nan]", "U3.velocity (x2): NaN"),
        ('shape = "disk"\ncenter = [1.0, 1.5]', 'shape = "disc"\ncenter = [1.0, 1.5]', "U2.shape='disc'"),
        ("radius = 0.25\n[[unsafe]]", "[[unsafe]]", "U2.radius: missing"),
        ('name = "cart"', 'name = "cart"\nradius = 1.0', "U4: center/radius given for a box"),
        ("center = [1.0, 1.5]", "center = [0.3, 0.3]", "U2: meets the initial set at t=0"),
        ("center = [1.0, 1.5]", "center = [2.75, 2.75]", "U2: meets the target set at t_c=5 s"),
        ("velocity = [0.0, 0.2]", "velocity = [0.36, 0.48]", "U3: meets the target set at t_c=5 s"),
        ("velocity = [0.0, 0.2]", "speed = [0.0, 0.2]", "unknown key 'U3.speed'"),
    ],
)
def test_bad_obstacles_in_a_task_file(old, new, message):
    assert old in ARENA
    with pytest.raises(SpecError) as err:
        _arena(**{old: new})
    assert message in str(err.value) and "\n" not in str(err.value)


def test_an_obstacle_that_leaves_the_target_before_t_c_is_a_valid_task():
    # The cart starts on the target and leaves it: only the target at t_c matters.
    spec = _arena(
        **{"lo = [2.2, 0.2, -inf]": "lo = [2.6, 2.6, -inf]", "hi = [2.4, 0.4, inf]": "hi = [2.8, 2.8, inf]"}
    )
    assert spec.unsafe[3].moving
