"""MPC baseline: settings, grid, tube radius, covers, LQ optimum, per-row slacks, retries, cache."""

from __future__ import annotations

import dataclasses
import itertools
import json
import os

import numpy as np
import pytest

from comparisons.mpc import (
    MPCController,
    MPCSettings,
    prediction_grid,
    robust_covers,
    tube_radius,
)
from comparisons.obstacles import obstacle_covers
from stt_sym.errors import SpecError
from stt_sym.sim.simulate import simulate
from stt_sym.task.spec import Box, DisturbanceSettings, Spec, SystemSettings

SOLVERS = ("fatrop", "ipopt")
TIGHT = {"fatrop": {"fatrop": {"tol": 1e-9}}, "ipopt": {"ipopt": {"tol": 1e-10}}}
FAST = {"jit": False}  # interpreted functions: no compile step in the unit tests


def _integrator_spec(**kw) -> Spec:
    return Spec(
        t_c=1000.0,  # far beyond the horizon: no deadline constraint is active
        initial=Box((-0.2, -0.2), (0.2, 0.2)),
        target=Box((3.0, 2.0), (4.0, 3.0)),
        x0=(0.05, -0.1),
        system=SystemSettings("integrator"),
        **kw,
    )


def _omni_far_obstacle_spec() -> Spec:
    return Spec(
        t_c=1000.0,
        initial=Box((-0.2, -0.2, -0.2), (0.2, 0.2, 0.2)),
        target=Box((3.0, 2.0, -0.5), (4.0, 3.0, 0.5)),
        unsafe=(Box((50.0, 50.0, -np.inf), (51.0, 51.0, np.inf), name="far", allow_inf=True),),
        x0=(0.05, -0.1, 0.0),
        system=SystemSettings("omni"),
    )


def _lq_inputs(e0: np.ndarray, h: np.ndarray, q: float, r: float, qf: float) -> np.ndarray:
    """Minimiser of Σ_{k<N} h_k (q‖e_k‖² + r‖u_k‖²) + qf‖e_N‖² s.t. e_{k+1} = e_k + h_k u_k.

    Unconstrained linear least squares in U (N, n): e_k = e0 + Σ_{j<k} h_j u_j (e_0 is fixed and
    its cost term is a constant), solved per dimension with numpy.
    """
    N = h.size
    L = np.tril(np.ones((N, N))) * h[None, :]  # row k-1: Σ_{j<k} h_j u_j for k = 1..N
    w = np.append(h[1:] * q, qf)  # weights of e_1 .. e_N
    sw = np.sqrt(w)[:, None]
    A = np.vstack([sw * L, np.diag(np.sqrt(h * r))])
    U = np.zeros((N, e0.size))
    for i, e in enumerate(e0):
        b = np.concatenate([-sw[:, 0] * e, np.zeros(N)])
        U[:, i] = np.linalg.lstsq(A, b, rcond=None)[0]
    return U


# --- settings and construction helpers ----------------------------------------------------------


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("intervals", 0),
        ("intervals", 2.5),
        ("solve_period", 0.0),
        ("horizon", -1.0),
        ("feedback_gain", -1.0),
        ("r", 0.0),
        ("target_margin", 1.0),
        ("superellipse_p", 1.5),
        ("solver", "osqp"),
        ("guess", "zeros"),
        ("reference", "nowhere"),
        ("arrival", 0.0),
        ("u_max", float("nan")),
        ("state_weights", (1.0, -1.0)),
    ],
)
def test_settings_are_validated_with_one_line_errors(field, value):
    with pytest.raises(SpecError) as err:
        MPCSettings(**{field: value})
    msg = str(err.value)
    assert f"MPCSettings.{field}=" in msg and "expected" in msg and "\n" not in msg


def test_feedback_gain_must_fit_the_control_period():
    MPCSettings(feedback_gain=50.0, control_period=0.02)  # K δ = 1 is allowed
    with pytest.raises(SpecError, match="feedback_gain"):
        MPCSettings(feedback_gain=20.0, control_period=0.1)


def test_settings_are_frozen_and_plain_data():
    st = MPCSettings()
    with pytest.raises(dataclasses.FrozenInstanceError):
        st.intervals = 3
    assert json.loads(json.dumps(st.to_dict()))["intervals"] == st.intervals


def test_prediction_grid_is_geometric_and_reaches_the_horizon():
    for N, horizon, first in [(12, 16.0, 0.1), (20, 80.0, 0.1), (5, 3.0, 0.05)]:
        h = prediction_grid(N, horizon, first)
        assert h.size == N
        np.testing.assert_allclose(h.sum(), horizon, rtol=1e-12)
        np.testing.assert_allclose(h[0], first, rtol=1e-9)  # bisection tolerance
        ratios = h[1:] / h[:-1]
        np.testing.assert_allclose(ratios, ratios[0], rtol=1e-12)  # one growth factor
        assert ratios[0] > 1
    # a horizon the first intervals already cover: uniform, no interval longer than the first
    np.testing.assert_allclose(prediction_grid(10, 0.5, 0.1), np.full(10, 0.05))


def test_tube_radius_formula():
    tau = np.array([0.0, 0.05, 0.1, 0.5, 5.0])
    np.testing.assert_allclose(tube_radius(tau, 1.0, 10.0, 0.1), [0, 0.05, 0.1, 0.1, 0.1])
    np.testing.assert_allclose(
        tube_radius(tau, 2.0, 0.0, 0.1), [0, 0.1, 0.2, 0.2, 0.2]
    )  # K = 0: one re-solve


def test_robust_covers_contain_the_inflated_boxes(paper_spec):
    # radius 0: exactly the baselines' common cover
    for a, b in zip(
        robust_covers(paper_spec, 0.0, margin=0.05, p=8), obstacle_covers(paper_spec, margin=0.05, p=8)
    ):
        np.testing.assert_array_equal(a.axes, b.axes)
    for radius, p in itertools.product((0.05, 0.3), (4, 8)):
        for c in robust_covers(paper_spec, radius, margin=0.0, p=p):
            idx = list(c.dims)
            half = 0.5 * (c.box_hi[idx] - c.box_lo[idx]) + radius
            corners = np.array(list(itertools.product(*[(-v, v) for v in half]))) + c.center
            x = np.zeros((len(corners), paper_spec.n))
            x[:, idx] = corners
            # the corners of the box inflated by `radius` lie on the cover (bisection tolerance)
            np.testing.assert_allclose(c(x), 0.0, atol=1e-9)
        # the plain margin (axes + radius) would leave those corners outside: the reason for the rule
        plain = obstacle_covers(paper_spec, margin=radius, p=p)[2]
        idx = list(plain.dims)
        corner = np.zeros(paper_spec.n)
        corner[idx] = plain.center + 0.5 * (plain.box_hi[idx] - plain.box_lo[idx]) + radius
        assert plain(corner[None, :])[0] > 1e-3


# --- optimisation -------------------------------------------------------------------------------


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("case", ["integrator", "omni"])
def test_first_input_matches_the_unconstrained_lq_optimum(solver, case):
    spec = _integrator_spec() if case == "integrator" else _omni_far_obstacle_spec()
    q, r = 1.0, 3.0
    st = MPCSettings(
        intervals=8,
        horizon=6.0,
        q=q,
        r=r,
        solver=solver,
        solver_options=TIGHT[solver],
        reference="target",
        guess="line",
        **FAST,
    )
    mpc = MPCController(spec, st)
    u0 = mpc(0.0, spec.x0_array)
    rec = mpc.decisions[-1]
    assert rec.success and rec.retries == 0 and not mpc.fallbacks, rec
    U = _lq_inputs(spec.x0_array - spec.target.center, mpc.h, q, r, np.sqrt(q * r))
    # tolerances: the solvers' KKT tolerance (1e-9 / 1e-10) on a problem of order one
    np.testing.assert_allclose(u0, U[0], atol=1e-6)
    np.testing.assert_allclose(mpc.plan[1], U, atol=1e-6)


def test_deadline_flags_follow_the_time_to_go(paper_spec):
    mpc = MPCController(paper_spec, MPCSettings(solver="ipopt", **FAST))
    assert mpc._active(0.0).sum() == 0
    t_last = paper_spec.t_c - mpc.tau[-1]  # the last node lands exactly on t_c
    flags = mpc._active(t_last)
    assert flags[-1] == 1 and flags[:-1].sum() == 0
    assert mpc._active(paper_spec.t_c + 1.0).all()


def _wall_spec(**kw) -> Spec:
    # a wall above the robot; the target straight ahead along the wall
    return Spec(
        t_c=1000.0,
        initial=Box((-0.2, -0.2), (0.2, 0.2)),
        target=Box((4.0, 0.7), (5.0, 0.99)),
        unsafe=(Box((-3.0, 1.0), (8.0, 2.0), name="wall"),),
        x0=(0.0, 0.0),
        system=SystemSettings("integrator"),
        **kw,
    )


def test_per_row_slacks_push_a_state_out_of_the_margin():
    spec = _wall_spec()
    st = MPCSettings(intervals=8, horizon=4.0, obstacle_margin=0.3, reference="target", guess="line", **FAST)
    mpc = MPCController(spec, st)
    cover = mpc._row_covers(0.0)[0]
    x = np.array([0.0, 0.85])  # below the wall (face at y = 1), inside the 0.3 margin of its cover
    assert cover(x[None, :])[0] < 0
    u = mpc(0.0, x)
    assert mpc.decisions[-1].success
    # the free optimum moves along the wall (the target centre's y = 0.845 is the robot's: u_y ≈ 0);
    # every row inside the margin pays for its own depth, so the plan leaves the margin at once
    grad = np.array([0.0, -1.0])  # ∇h points away from the wall face
    assert u @ grad > 0.1
    X, _ = mpc.plan
    assert np.all(cover(X[2:]) > -1e-4)  # later nodes are outside the margin (solver tolerance)


def test_ancillary_feedback_keeps_the_error_inside_the_tube():
    w_max, K, dt = 1.0, 10.0, 0.02
    spec = _integrator_spec(disturbance=DisturbanceSettings(kind="random", bound=w_max, seed=3))
    # one solve (re-solve period longer than the run): the error to the plan grows undisturbed by re-plans
    st = MPCSettings(
        intervals=6,
        horizon=6.0,
        first_interval=1.0,
        solve_period=100.0,
        feedback_gain=K,
        control_period=dt,
        reference="target",
        guess="line",
        **FAST,
    )
    mpc = MPCController(spec, st)
    res = simulate(spec, mpc, t_end=3.0, dt=dt, sampled=True)
    X, U = mpc.plan
    t = res.trajectory.t
    xbar = np.array(
        [
            mpc._track(x, X[k], U[k], s - mpc.tau[k], K)[1].full().ravel()
            for x, s in zip(res.trajectory.x, t)
            for k in [int(np.clip(np.searchsorted(mpc.tau, s, side="right") - 1, 0, mpc.N - 1))]
        ]
    )
    err = np.max(np.abs(res.trajectory.x - xbar), axis=1)
    bound = tube_radius(t, w_max, K, st.solve_period)
    assert np.all(err <= bound + 1e-9)  # the plant's RK4 is exact for ẋ = u + w up to w's curvature
    assert err.max() > 0.3 * bound.max()  # the disturbance does use the tube


def test_failed_solves_retry_then_fall_back(paper_spec):
    x = paper_spec.x0_array
    # fatrop may not iterate: the warm and the cold fatrop attempts fail, IPOPT succeeds
    st = MPCSettings(solver_options={"fatrop": {"max_iter": 1}}, **FAST)
    mpc = MPCController(paper_spec, st)
    mpc(0.0, x)
    d = mpc.decisions[-1]
    assert d.success and d.retries == 1 and d.status.startswith("ipopt"), d  # no plan: cold, then IPOPT
    mpc(0.1, x)
    d = mpc.decisions[-1]
    assert d.success and d.retries == 2 and d.status.startswith("ipopt"), d  # warm, cold, IPOPT
    assert not mpc.fallbacks
    # without retries the failure is recorded and the previous plan is tracked
    no_retry = MPCController(paper_spec, dataclasses.replace(st, retry=False))
    u = no_retry(0.0, x)
    assert np.array_equal(u, np.zeros(3)) and no_retry.failures == 1 and len(no_retry.fallbacks) == 1
    assert "failed after retries" in no_retry.notes()[-3]


def test_re_solves_at_the_solve_period_and_tracks_in_between(paper_spec):
    mpc = MPCController(paper_spec, MPCSettings(**FAST))
    x = paper_spec.x0_array
    outs = [mpc(0.02 * k, x) for k in range(5)]  # 0 … 0.08 s: one solve period
    assert len(mpc.decisions) == 1
    # same x, later times: the ancillary feedback sees the plan move away and follows it
    assert not np.allclose(outs[0], outs[-1])
    mpc(0.1, x)
    assert len(mpc.decisions) == 2 and all(d.success for d in mpc.decisions)
    # the warm start maps the plan onto the grid of the new time: at the plan's own time, itself
    X, U = mpc.plan
    Xs, Us = mpc._unpack(mpc._shifted(mpc._t_plan, X[0]))
    np.testing.assert_allclose(Xs, X, atol=1e-12)
    np.testing.assert_array_equal(Us, U)
    # one period later: the states are the plan's, interpolated at the new node times
    Xs, _ = mpc._unpack(mpc._shifted(mpc._t_plan + 0.1, X[0]))
    np.testing.assert_allclose(Xs[1:, 0], np.interp(0.1 + mpc.tau[1:], mpc.tau, X[:, 0]), atol=1e-12)


def test_jit_solver_is_cached_and_equal(tmp_path, monkeypatch):
    monkeypatch.setenv("STT_SYM_CACHE", str(tmp_path))
    work = tmp_path / "cwd"
    work.mkdir()
    monkeypatch.chdir(work)

    def no_chdir(path):  # the working directory is process-wide: compiling must not change it
        raise AssertionError(f"os.chdir({path!r}) while building a solver")

    monkeypatch.setattr(os, "chdir", no_chdir)
    spec = _integrator_spec()
    st = MPCSettings(intervals=3, horizon=3.0, rk4_substeps=1, reference="target", guess="line", jit=True)
    a = MPCController(spec, st)
    b = MPCController(spec, st)
    plain = MPCController(spec, dataclasses.replace(st, jit=False))
    assert "compiled" in a.build_note and "cached" in b.build_note
    assert len(list(tmp_path.glob("*.casadi"))) == 2  # the cold-start and the warm-start solver
    assert list(work.iterdir()) == []  # nothing written to the working directory
    assert b._solver is a._solver and b._solver_fast is not a._solver_fast  # loaded once, own memory
    ua, ub, up = (m(0.0, spec.x0_array) for m in (a, b, plain))
    np.testing.assert_allclose(ua, up, atol=1e-9)  # same NLP, same iterations: rounding only
    np.testing.assert_array_equal(ua, ub)
    ua, ub, up = (m(0.1, spec.x0_array) for m in (a, b, plain))  # warm-started solves
    np.testing.assert_allclose(ua, up, atol=1e-9)
    np.testing.assert_array_equal(ua, ub)


def test_warm_starts_use_their_own_initialisation_and_reach_the_same_plan(paper_spec):
    x = paper_spec.x0_array
    shared = MPCController(paper_spec, MPCSettings(warm_solver_options={}, **FAST))
    assert shared._warm_solver is shared._solver
    ctrls = [MPCController(paper_spec, MPCSettings(**FAST)), shared]
    assert ctrls[0]._warm_solver is not ctrls[0]._solver
    for k in range(4):  # one cold solve, then three warm-started ones from the previous plan
        for c in ctrls:
            c(0.1 * k, x)
    for c in ctrls:
        assert all(d.success and d.retries == 0 for d in c.decisions) and not c.fallbacks
    # the same NLP to the same tolerance: the plans agree (to well below the tube radius)
    np.testing.assert_allclose(ctrls[0].plan[1], shared.plan[1], atol=1e-2)
    np.testing.assert_allclose(ctrls[0].plan[0], shared.plan[0], atol=1e-2)


@pytest.mark.slow
def test_paper_case_closed_loop_disturbed(paper_spec, record_property):
    spec = dataclasses.replace(paper_spec, disturbance=DisturbanceSettings(kind="random", bound=1.0, seed=0))
    mpc = MPCController(spec)
    res = simulate(spec, mpc)
    m = res.metrics
    times = np.array([d.solve_time for d in mpc.decisions])
    summary = {
        "satisfied": m.satisfied,
        "collided": m.collided,
        "min_clearance": m.min_clearance,
        "effort_l2": m.effort_l2,
        "peak_u": m.peak_u,
        "solves": len(mpc.decisions),
        "retried": sum(d.retries > 0 for d in mpc.decisions),
        "failures": mpc.failures,
        "solve_ms_median": 1e3 * float(np.median(times)),
        "solve_ms_p90": 1e3 * float(np.percentile(times, 90)),
    }
    record_property("mpc_paper_case", json.dumps(summary))
    print(json.dumps(summary))
    # Only what holds by construction; the outcome itself is reported, not asserted.
    assert m.finite
    assert len(mpc.decisions) == round(1.1 * paper_spec.t_c / mpc.settings.solve_period) + 1
    assert all(isinstance(d.status, str) and d.solve_time > 0 for d in mpc.decisions)
    assert any(n.startswith("MPC") for n in res.notes)


def test_controllers_of_one_structure_share_the_symbolic_nlp(paper_spec):
    a = MPCController(paper_spec, MPCSettings(**FAST))
    b = MPCController(paper_spec, MPCSettings(r=5.0, feedback_gain=10.0, **FAST))  # numbers: parameters
    c = MPCController(paper_spec, MPCSettings(u_max=2.0, **FAST))  # a hard bound: other rows
    assert b._nlp is a._nlp and c._nlp is not a._nlp
    assert not np.array_equal(a._p_static, b._p_static)
    assert c._ubg.size == a._ubg.size + 3 * c.N  # |u_i| <= u_max rows
