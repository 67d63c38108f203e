"""The effort lower bound L*²/t_c: exact planar shortest paths on hand-computed cases."""

import itertools
import math

import numpy as np
import pytest

from stt_sym.plan.bounds import effort_lower_bound, segment_blocked, shortest_path_to_box
from stt_sym.task.spec import Box, Spec, SystemSettings, builtin_spec_path, load_spec


def _spec(obstacles, *, t_c=20.0, model="integrator", x0=(0.0, 0.0), target=((10, -0.5), (11, 0.5))):
    return Spec(
        t_c=t_c,
        initial=Box((x0[0] - 0.5, x0[1] - 0.5), (x0[0] + 0.5, x0[1] + 0.5)),
        target=Box(*target),
        unsafe=tuple(Box(lo, hi, allow_inf=True) for lo, hi in obstacles),
        system=SystemSettings(model),
    )


def test_no_obstacle_is_the_straight_distance_to_the_box():
    b = effort_lower_bound(_spec([], target=((10, 3), (11, 4))))
    # Nearest point of T to x0 = (0, 0) is its corner (10, 3).
    assert b.valid
    assert b.length == pytest.approx(math.hypot(10, 3), rel=1e-14)
    assert b.effort == pytest.approx(109 / 20, rel=1e-14)
    assert b.path[-1] == (10.0, 3.0)


def test_one_box_in_the_way_goes_round_its_nearer_corners():
    # Below U: (0,0) → (4,-1) → (6,-1) → nearest point of T (10,-0.5); above is longer (√20 > √17).
    b = effort_lower_bound(_spec([((4, -1), (6, 2))]))
    expected = math.sqrt(17) + 2 + math.sqrt(16.25)
    assert b.length == pytest.approx(expected, rel=1e-14)
    assert b.path == ((0.0, 0.0), (4.0, -1.0), (6.0, -1.0), (10.0, -0.5))


def test_a_path_may_run_along_an_edge_of_an_open_box():
    lo, hi = np.array([0.0, 0.0]), np.array([1.0, 1.0])
    assert not segment_blocked(np.array([0.0, 0.0]), np.array([1.0, 0.0]), lo, hi)  # along the edge
    assert not segment_blocked(np.array([-1.0, 1.0]), np.array([1.0, 1.0]), lo, hi)
    assert segment_blocked(np.array([0.0, 0.0]), np.array([1.0, 1.0]), lo, hi)  # the diagonal


def test_a_wall_across_the_plane_makes_the_target_unreachable():
    length, path = shortest_path_to_box(
        [0.0, 0.0], [10.0, -0.5], [11.0, 0.5], [(np.array([4.0, -np.inf]), np.array([5.0, np.inf]))]
    )
    assert length == np.inf and path == []


def test_a_half_wall_is_passed_round_its_finite_end():
    b = effort_lower_bound(_spec([((4, -np.inf), (5, 2))]))
    # (0,0) → (4,2) → (5,2) → (10, 0.5)
    assert b.length == pytest.approx(math.sqrt(20) + 1 + math.sqrt(25 + 2.25), rel=1e-14)


def test_heading_distance_adds_for_the_omni_robot_and_bounded_obstacles_are_ignored():
    spec = Spec(
        t_c=10.0,
        initial=Box((-0.5, -0.5, -0.1), (0.5, 0.5, 0.1)),
        target=Box((5, -0.5, 0.6), (6, 0.5, 1.0)),
        unsafe=(Box((2, -1, -0.1), (3, 1, 0.1)),),  # bounded in heading: can be passed by turning
        system=SystemSettings("omni"),
    )
    b = effort_lower_bound(spec)
    assert b.valid and b.dims == (0, 1)
    assert b.length == pytest.approx(5.0, rel=1e-14)
    assert b.effort == pytest.approx((25 + 0.6**2) / 10, rel=1e-14)


def test_models_outside_the_hypothesis_are_flagged():
    for name in ("skewed_integrator", "van_der_pol"):
        b = effort_lower_bound(load_spec(builtin_spec_path(name)))
        assert not b.valid and b.reason
        assert np.isfinite(b.length)


def test_case_study_bound():
    b = effort_lower_bound(load_spec(builtin_spec_path("paper_case")))
    # Round U1's top-left corner and over the wall U3 to T's nearest corner (11, 7.5).
    pts = np.array([(0.25, 0.25), (1.5, 3.0), (7.0, 8.0), (8.0, 8.0), (11.0, 7.5)])
    expected = float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1)))
    assert b.valid and b.length == pytest.approx(expected, rel=1e-14)
    assert b.effort == pytest.approx(expected**2 / 80, rel=1e-14)


def test_bound_is_below_every_random_obstacle_free_polyline():
    # Any obstacle-free path to T is at least L* long: random detours through free points.
    spec = _spec([((4, -1), (6, 2)), ((7, -3), (8, 0.2))])
    b = effort_lower_bound(spec)
    rng = np.random.default_rng(0)
    obs = list(spec.obstacle_boxes)
    checked = 0
    for _ in range(300):
        mids = rng.uniform([-2, -6], [12, 6], size=(rng.integers(1, 4), 2))
        end = rng.uniform(spec.target.lo_array, spec.target.hi_array)
        pts = np.vstack([spec.x0_array, mids, end])
        if any(segment_blocked(p, q, lo, hi) for p, q in itertools.pairwise(pts) for lo, hi in obs):
            continue
        checked += 1
        assert np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1)) >= b.length - 1e-12
    assert checked > 20
