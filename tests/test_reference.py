"""Minimum-energy reference: optimal, feasible for the true boxes, replayable through simulate."""

from __future__ import annotations

import numpy as np
import pytest

from comparisons.reference import OpenLoopController, min_energy_reference, tube_centre_guess
from stt_sym import simulate, synthesize
from stt_sym.task.geometry import signed_gap


@pytest.fixture(scope="module")
def ref(paper_spec):
    return min_energy_reference(paper_spec)


@pytest.fixture(scope="module")
def stt_run(paper_spec, safe_plan):
    syn = synthesize(paper_spec, kind="closed-form", plan=safe_plan, check=False)
    return simulate(paper_spec, syn.controller)


def test_solver_converged(ref):
    assert ref.success and ref.status == "Solve_Succeeded"
    assert np.all(np.isfinite(ref.x)) and np.all(np.isfinite(ref.u))
    assert ref.effort == pytest.approx(ref.dt * np.sum(ref.u**2), rel=1e-12)


def test_effort_is_at_most_that_of_the_stt_closed_form_controller(ref, stt_run):
    assert stt_run.metrics.satisfied
    assert ref.effort <= stt_run.metrics.effort_l2
    assert ref.effort < 0.5 * stt_run.metrics.effort_l2  # measured 2.78 vs 18.9


def test_trajectory_meets_the_target_at_t_c(ref, paper_spec):
    assert paper_spec.target.contains(ref.x[-1]) and paper_spec.target.contains(ref.x_fine[-1])
    assert ref.terminal_in_target
    np.testing.assert_allclose(ref.x[0], paper_spec.x0_array)
    np.testing.assert_allclose(ref.t[-1], paper_spec.t_c)


def test_trajectory_keeps_clear_of_the_true_boxes(ref, paper_spec):
    assert ref.min_clearance > 0
    gaps = [signed_gap(ref.x_fine, ref.x_fine, lo, hi) for lo, hi in paper_spec.obstacle_boxes]
    assert np.min(gaps) == pytest.approx(ref.min_clearance)
    assert ref.min_clearance <= 2 * ref.barrier_margin  # it does touch the (inflated) obstacles


def test_fine_reintegration_matches_the_shooting_nodes(ref):
    steps = (ref.x_fine.shape[0] - 1) // ref.u.shape[0]
    np.testing.assert_allclose(ref.x_fine[::steps], ref.x, atol=1e-6)


def test_open_loop_replay_through_simulate_is_satisfied(ref, paper_spec):
    res = simulate(paper_spec, ref.as_controller())
    m = res.metrics
    assert m.satisfied and not m.collided and m.min_clearance > 0
    assert m.effort_l2 == pytest.approx(ref.effort, rel=1e-3)  # trapezoid on the 0.02 s grid
    assert any("open-loop replay" in s for s in res.notes)


def test_open_loop_controller_is_piecewise_constant():
    u = np.arange(8.0).reshape(4, 2)
    c = OpenLoopController(u, 2.0, 0.0, "test")
    for k in range(4):
        np.testing.assert_array_equal(c(0.5 * k, None), u[k])
        np.testing.assert_array_equal(c(0.5 * k + 0.49, None), u[k])
    np.testing.assert_array_equal(c(2.0, None), 0.0)
    np.testing.assert_array_equal(c(5.0, None), 0.0)


def test_tube_centre_guess_follows_the_tube_route(paper_spec):
    g = tube_centre_guess(paper_spec, np.linspace(0, paper_spec.t_c, 401))
    assert np.all(np.isfinite(g))
    assert g[:, 1].max() > 8.0  # over the wall U3
    under_u1 = (g[:, 0] > 1.5) & (g[:, 0] < 2.0)
    assert np.all(g[under_u1, 1] < 0.5)  # under U1
    np.testing.assert_allclose(g[-1, :2], paper_spec.eta[:2], atol=1e-3)
