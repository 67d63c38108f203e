"""MPC baseline: settings, grid, tube radius, covers, LQ optimum, per-row slacks, retries, cache;
offset-free MPC: the observer, the moved error box, the input share, and the nominal MPC kept."""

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
    offset_free,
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


# --- offset-free MPC ----------------------------------------------------------------------------


def _biased_integrator_spec(*, t_c: float = 1000.0, bound: float = 0.3, seed: int = 1) -> Spec:
    return Spec(
        t_c=t_c,
        initial=Box((-0.2, -0.2), (0.2, 0.2)),
        target=Box((4.0, 2.0), (5.0, 3.0)),
        x0=(0.05, -0.1),
        system=SystemSettings("integrator"),
        disturbance=DisturbanceSettings(kind="bias", bound=bound, seed=seed),
    )


def _paper_run(paper_spec, token: str, *, seed: int, kind: str, t_end=None, period: float = 0.1):
    """A study's run of ``token`` on the case study (x0, w, plant gains and model from the seed),
    under |u_i| <= 1, w̄ = 0.5 and the declared gain range [0.8, 1.25]."""
    from stt_sym.study.engine import RunTask, task_model, task_plant, task_spec
    from stt_sym.study.methods import make_method

    task = RunTask(
        paper_spec, token, seed, period=period, bound=0.5, u_max=1.0, disturbance=kind, gain_scale=(0.8, 1.25)
    )
    spec = task_spec(task)
    model = task_model(task, spec)
    method = make_method(token, spec, system=model, w_max=0.5, period=period, u_max=1.0)
    res = simulate(spec, method, system=task_plant(task, spec, model), sampled=True, dt=period, t_end=t_end)
    return method, res


def test_offset_free_settings_and_the_observer_time_constant(paper_spec):
    with pytest.raises(SpecError, match="observer_periods"):
        MPCSettings(observer_periods=0.0)
    assert offset_free(0.1) == {
        "observer": True,
        "tighten_gain": True,
        "tighten_inputs": True,
        "solve_period": 0.1,
        "first_interval": 0.1,  # the nominal's grid
        "feedback_gain": 10.0,  # deadbeat: K δ = 1
    }
    assert offset_free(0.02)["solve_period"] == 0.02 and offset_free(0.02)["first_interval"] == 0.02
    # T is a multiple of the decision period max(solve_period, control period), not a number of seconds
    for solve, call, periods, T in [
        (0.1, 0.1, 3.0, 0.3),
        (0.1, 0.02, 3.0, 0.3),
        (0.02, 0.02, 3.0, 0.06),
        (0.2, 0.1, 2.0, 0.4),
    ]:
        st = MPCSettings(
            solve_period=solve, control_period=call, observer=True, observer_periods=periods, **FAST
        )
        np.testing.assert_allclose(MPCController(paper_spec, st).observer_time, T, rtol=1e-12)
    # the estimate is a parameter: controllers of one structure share the NLP (and one compiled solver)
    a = MPCController(paper_spec, MPCSettings(observer=True, **FAST))
    b = MPCController(paper_spec, MPCSettings(observer=True, observer_periods=5.0, r=5.0, **FAST))
    assert a._nlp is b._nlp and a._nlp is not MPCController(paper_spec, MPCSettings(**FAST))._nlp
    assert a.name == "MPC, offset-free"


@pytest.mark.parametrize("period", [0.1, 0.02])
def test_the_next_decision_state_is_a_constrained_node_of_the_plan(paper_spec, period):
    """The tightening holds the state where the next solve measures it only if the plan constrains
    that state: the next call's time τ = δ must be one of the plan's rows (a node), tightened by
    r(δ). With a coarser first interval the states at the calls in between are free, and the next
    solve's node 0 (the measured state, which no decision moves) can lie inside the margin."""
    st = MPCSettings(**offset_free(period), control_period=period, u_max=1.0, **FAST)
    mpc = MPCController(paper_spec, st)
    assert mpc.decision_period == pytest.approx(period)
    np.testing.assert_allclose(mpc.tau[1], mpc.decision_period, rtol=1e-9)
    assert np.isclose(mpc._row_times(), mpc.decision_period, rtol=0, atol=1e-12).any()


@pytest.mark.slow
def test_offset_free_mpc_keeps_its_slacks_at_zero_without_a_disturbance_at_50_hz(paper_spec):
    """No disturbance, nominal gains, 50 Hz: every accepted plan has all slacks zero while the robot
    passes the first obstacle at its margin (6.3–6.7 s from the task's x0)."""
    from comparisons.methods import SLACK_TOL

    period = 0.02
    spec = dataclasses.replace(
        paper_spec,
        simulation=dataclasses.replace(paper_spec.simulation, dt=period),
        disturbance=DisturbanceSettings(kind="none", bound=0.0),
    )
    mpc = MPCController(spec, MPCSettings(**offset_free(period), control_period=period, **FAST))
    simulate(spec, mpc, sampled=True, dt=period, t_end=7.0)
    assert mpc.failures == 0 and len(mpc.decisions) >= 350
    assert max(mpc.max_slack) <= SLACK_TOL


def test_observer_converges_to_a_constant_bias():
    w_bar, period = 0.3, 0.1
    spec = _biased_integrator_spec(bound=w_bar)
    st = MPCSettings(intervals=6, horizon=6.0, observer=True, reference="target", guess="line", **FAST)
    mpc = MPCController(spec, st)
    T = mpc.observer_time
    assert T == pytest.approx(3 * period)
    res = simulate(spec, mpc, t_end=10 * T, dt=period, sampled=True)
    w = res.trajectory.w[0]  # the bias, a corner of the box
    assert np.allclose(np.abs(w), w_bar)
    t = np.array([e[0] for e in mpc.estimates])
    d = np.array([e[1] for e in mpc.estimates])
    # the integrator's one-tick residual is exactly w (the plant's and the model's RK4 are exact
    # for a held input and a constant w): the estimate is the first-order filter's step response
    np.testing.assert_allclose(d, np.outer(1 - np.exp(-t / T), w), atol=1e-9)
    late = t >= 5 * T - 1e-9
    assert late.any() and np.all(np.abs(d[late] - w) <= 0.01 * w_bar)  # within 1 % of w̄ after 5 T


def test_the_lumped_estimate_holds_the_plant_gain_error_and_removes_the_offset():
    from stt_sym.task.systems import make_system

    spec = _biased_integrator_spec(bound=0.3)
    model = make_system("integrator", 2).with_gain_range(0.8, 1.25)
    s = np.array([1.2, 0.85])  # the plant's per-input gains, inside the declared range
    plant = make_system("integrator", 2).with_input_scale(s)
    common = dict(intervals=6, horizon=6.0, reference="target", guess="line", **FAST)
    rows = {}
    for observer in (False, True):
        mpc = MPCController(spec, MPCSettings(observer=observer, **common), system=model)
        res = simulate(spec, mpc, system=plant, t_end=40.0, dt=0.1, sampled=True)
        rows[observer] = (mpc, res)
    w = rows[True][1].trajectory.w[0]
    # at rest s u + w = 0, so the lumped d = w + (s − 1) u = w / s
    np.testing.assert_allclose(rows[True][0].dhat, w / s, atol=1e-3)
    offset = {k: np.abs(r.trajectory.x[-1] - spec.target.center).max() for k, (_, r) in rows.items()}
    assert offset[True] < 1e-2 < 0.5 < offset[False]  # the nominal settles where its pull balances w


def test_the_error_box_follows_the_estimate():
    w_bar = 0.3
    spec = _biased_integrator_spec(bound=w_bar)
    common = dict(
        intervals=6,
        horizon=6.0,
        feedback_gain=10.0,
        control_period=0.1,
        reference="target",
        guess="line",
        **FAST,
    )
    nominal = MPCController(spec, MPCSettings(**common))
    mpc = MPCController(spec, MPCSettings(observer=True, **common))
    X = mpc._unpack(mpc.cold_guess(0.0, spec.x0_array))[0]
    rho = np.minimum(mpc.tau, 0.1)  # min(τ, 1/K)
    N, n = mpc.N, mpc.n
    # no estimate: the box is ±w̄, the nominal tightening exactly
    terms = mpc._robust_terms(0.0, X)
    np.testing.assert_allclose(terms["a"], -w_bar)
    np.testing.assert_allclose(terms["b"], w_bar)
    size = (N + 1) * n
    np.testing.assert_allclose(terms["bounds"][: 2 * size], nominal._p_static[mpc._sl_bounds][: 2 * size])
    # an estimate at the box's corner: on the push's side nothing is left to add, the other side
    # may lose the whole push and more (2 w̄); the box's width stays 2 w̄
    mpc.dhat = np.array([w_bar, -w_bar])
    terms = mpc._robust_terms(0.0, X)
    np.testing.assert_allclose(terms["a"], np.tile([-2 * w_bar, 0.0], (N + 1, 1)))
    np.testing.assert_allclose(terms["b"], np.tile([0.0, 2 * w_bar], (N + 1, 1)))
    t_lo, t_hi = terms["bounds"][:size].reshape(N + 1, n), terms["bounds"][size : 2 * size].reshape(N + 1, n)
    half = 0.5 * (spec.target.hi_array - spec.target.lo_array)
    shrink_lo, shrink_hi = t_lo - spec.target.lo_array, spec.target.hi_array - t_hi
    margin = mpc.settings.target_margin * half
    np.testing.assert_allclose(shrink_lo, margin + np.outer(rho, [2 * w_bar, 0.0]))
    np.testing.assert_allclose(shrink_hi, margin + np.outer(rho, [0.0, 2 * w_bar]))
    # called at 50 Hz between 10 Hz solves: the estimate may move by β before the next solve
    fast = MPCController(spec, MPCSettings(observer=True, **{**common, "control_period": 0.02}))
    fast.dhat = np.array([0.1, 0.0])
    terms = fast._robust_terms(0.0, X)
    beta = (1 - np.exp(-0.08 / fast.observer_time)) * (w_bar + np.abs(fast.dhat))
    np.testing.assert_allclose(terms["beta"], beta)
    np.testing.assert_allclose(terms["a"][0], -w_bar - np.minimum(fast.dhat + beta, w_bar))
    np.testing.assert_allclose(terms["b"][0], w_bar - np.maximum(fast.dhat - beta, -w_bar))


def test_input_tightening_keeps_the_applied_input_in_the_box_without_the_clip():
    # re-solved at 10 Hz, called at 50 Hz: between solves the ancillary law adds K e and the
    # estimate's change to the plan's input; the box far from the start makes ū saturate
    spec = _biased_integrator_spec(t_c=8.0, bound=0.2)
    common = dict(
        intervals=8,
        horizon=4.0,
        u_max=1.0,
        feedback_gain=10.0,
        control_period=0.02,
        observer=True,
        tighten_gain=True,
        reference="target",
        guess="line",
        **FAST,
    )
    out = {}
    for tighten_inputs in (False, True):
        mpc = MPCController(spec, MPCSettings(tighten_inputs=tighten_inputs, **common))
        res = simulate(spec, mpc, dt=0.02, sampled=True)
        out[tighten_inputs] = (mpc, res)
    loose, tight = out[False][0], out[True][0]
    assert loose.clipped > 0  # the NLP's box at full size: the ancillary law pushes past u_max
    assert tight.clipped == 0 and "MPC: the clip to u_max acted at 0 calls" in tight.notes()
    assert tight._largest["share"] > 0.2  # the share was reserved ...
    assert np.abs(out[True][1].trajectory.u).max() > 0.9  # ... and the box was used
    assert all(r.metrics.satisfied for _, r in out.values())
    # one solve per call: no call between two solves, no share (u = ū₀)
    every = MPCController(spec, MPCSettings(tighten_inputs=True, **{**common, "solve_period": 0.02}))
    simulate(spec, every, dt=0.02, sampled=True, t_end=2.0)
    assert every._largest["share"] == 0 and every.clipped == 0


#: The study token ``mpc`` before the offset-free MPC (now ``mpc-nominal``): its applied inputs on
#: the case study, seed 3, bias w̄ = 0.5, |u_i| <= 1, gain range [0.8, 1.25], 10 Hz (interpreted).
_NOMINAL_BEFORE = (
    (0.0, (0.26649567312600897, -0.007715626108002603, -0.007720619657250214)),
    (1.0, (0.2977391351656405, 0.24356145486438863, 0.100882296966361)),
    (2.0, (0.20556793124464035, 0.47101972959813054, 0.18690784794958196)),
    (3.0, (0.05728312980851169, 0.5706362808727864, 0.2531447601717992)),
    (4.0, (-0.0951720722266862, 0.6475512145730782, 0.3031482634201625)),
    (5.0, (-0.2252662431912585, 0.6541591523631877, 0.34214956414141384)),
)


def test_mpc_nominal_is_the_mpc_before(paper_spec):
    method, res = _paper_run(paper_spec, "mpc-nominal", seed=3, kind="bias", t_end=6.0)
    ctrl = method.method.controller
    assert ctrl.name == "MPC" and not ctrl.robust
    assert ctrl.settings == dataclasses.replace(MPCSettings(), u_max=1.0, control_period=0.1)
    t, u = res.trajectory.t, res.trajectory.u
    for when, expected in _NOMINAL_BEFORE:
        np.testing.assert_allclose(u[np.argmin(np.abs(t - when))], expected, rtol=0, atol=1e-7)
    np.testing.assert_allclose(
        res.trajectory.x[-1], (0.2595417401886174, -1.049312843944407, -1.447903722687851), atol=1e-7
    )
    assert not any("offset-free" in n for n in ctrl.notes())


@pytest.mark.slow
def test_offset_free_mpc_meets_the_biased_case_study_task_the_nominal_misses(paper_spec):
    rows = {tok: _paper_run(paper_spec, tok, seed=0, kind="bias") for tok in ("mpc", "mpc-nominal")}
    (of, of_res), (nom, nom_res) = rows["mpc"], rows["mpc-nominal"]
    assert of_res.metrics.satisfied and of_res.metrics.reach_time < paper_spec.t_c
    assert not nom_res.metrics.satisfied
    report = of.report()
    assert report.guarantee == "tightened constraints respected, input never clipped"
    assert report.guarantee_kept and of.method.controller.clipped == 0
    assert nom.report().guarantee == "tightened constraints respected"


def test_the_ancillary_law_follows_the_estimate_between_solves():
    spec = _biased_integrator_spec(bound=0.3)
    st = MPCSettings(
        intervals=6,
        horizon=6.0,
        feedback_gain=10.0,
        control_period=0.02,
        observer=True,
        reference="target",
        guess="line",
        **FAST,
    )
    mpc = MPCController(spec, st)
    x = spec.x0_array
    mpc(0.0, x)  # a solve: the plan's estimate is the current one
    beta = mpc._beta
    assert np.all(beta > 0)  # four calls until the next solve: the estimate may move
    u0 = mpc._tracked(0.0, x)
    step = np.array([0.5, -0.5]) * beta
    mpc.dhat = mpc._dhat_plan + step
    # at the plan's own state and time the law adds −g⁻¹ Δ (g = I): the estimate's change
    np.testing.assert_allclose(mpc._tracked(0.0, x), u0 - step, atol=1e-12)
    mpc.dhat = mpc._dhat_plan + 10 * step  # beyond what the filter can move: Δ clipped to ±β
    np.testing.assert_allclose(mpc._tracked(0.0, x), u0 - np.sign(step) * beta, atol=1e-12)


# --- the worst case: the push toward the nearest tightened constraint, else up the cost-to-go ---------

MPC_TOKENS = ("mpc", "mpc-nominal")


def _worst(token: str, spec, bound: float = 0.5, period: float = 0.1):
    """The token's method and the ``worst`` disturbance made from it (as a run makes it)."""
    from stt_sym.study.methods import make_method
    from stt_sym.task.disturbances import worst_for

    method = make_method(token, spec, w_max=bound, period=period)
    worst = dataclasses.replace(spec, disturbance=dataclasses.replace(spec.disturbance, bound=bound))
    return method, worst_for(method, worst)


def _grad(fun, x: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    return np.array([(fun(x + eps * e) - fun(x - eps * e)) / (2 * eps) for e in np.eye(x.size)])


def _tightened_rows(ctrl, t: float):
    """The first node's rows at t, built here from the settings: (margin function of x, name)."""
    st = ctrl.settings
    r1 = tube_radius(ctrl.tau[1], ctrl.w_max, ctrl.K, st.solve_period) if st.tighten else 0.0
    rows = []
    for c in robust_covers(ctrl.spec, float(r1), margin=st.obstacle_margin, p=st.superellipse_p):
        rows.append((lambda y, c=c: float(c(y, t)), c.name))
    lo, hi = ctrl.system.region_lo, ctrl.system.region_hi
    for i in range(ctrl.n):
        if np.isfinite(lo[i]):
            rows.append((lambda y, i=i: y[i] - (lo[i] + st.region_margin + r1), f"region lo {i}"))
        if np.isfinite(hi[i]):
            rows.append((lambda y, i=i: hi[i] - st.region_margin - r1 - y[i], f"region hi {i}"))
    if t >= ctrl.spec.t_c:
        half = 0.5 * (ctrl.spec.target.hi_array - ctrl.spec.target.lo_array)
        shrink = np.minimum(st.target_margin * half + r1, 0.95 * half)
        tlo, thi = ctrl.spec.target.lo_array + shrink, ctrl.spec.target.hi_array - shrink
        for i in range(ctrl.n):
            rows.append((lambda y, i=i: y[i] - tlo[i], f"T lo {i}"))
            rows.append((lambda y, i=i: thi[i] - y[i], f"T hi {i}"))
    return rows


def _nearest(ctrl, t: float, x: np.ndarray):
    """(μ, its margin function, its name) of the row of smallest μ = m / ‖∂m/∂x‖₁."""
    best = None
    for fun, name in _tightened_rows(ctrl, t):
        mu = fun(x) / max(np.abs(_grad(fun, x)).sum(), 1e-12)
        if best is None or mu < best[0]:
            best = (mu, fun, name)
    return best


@pytest.mark.parametrize("token", MPC_TOKENS)
def test_the_worst_push_lowers_the_nearest_tightened_constraints_margin(paper_spec, token):
    """Within ν = r̄ + w̄ P of its nearest tightened row (covers inflated by r(τ₁) + margin, region
    and, from t_c on, T's faces) w = −w̄ sign(∂m/∂x): ∂m·w = −w̄ ‖∂m‖₁ and m falls to first order."""
    method, dist = _worst(token, paper_spec)
    ctrl = method.controller
    assert ctrl.worst_near == pytest.approx(ctrl.radius(ctrl.tau[-1]) + 0.5 * ctrl.decision_period)
    u2 = robust_covers(paper_spec, float(ctrl.radius(ctrl.tau[1])), margin=0.02, p=8.0)[1]
    face = float(u2.center[1] - u2.axes[1])
    t_c = paper_spec.t_c
    cases = [
        (0.0, np.array([6.0, face - 0.02, 0.3]), "U2"),  # just below U2's tightened cover
        (3.0, np.r_[u2.center - 1.01 * u2.axes / 2 ** (1 / 8), -0.2], "U2"),  # by its lower-left corner
        (0.0, np.array([6.0, face + 0.05, 0.0]), "U2"),  # inside the cover: pushed deeper
        (1.0, np.array([3.0, 5.0, np.pi / 2 - 0.1 - 0.05]), "region hi 2"),  # at the heading's face
        (t_c + 1.0, np.array([11.12, 7.25, 0.0]), "T lo 0"),  # in T after t_c, by its left face
    ]
    for t, x, name in cases:
        mu, fun, got = _nearest(ctrl, t, x)
        assert got == name and mu < ctrl.worst_near
        w = dist(np.array([t]), x[None])[0]
        dm = _grad(fun, x)
        assert float(w @ dm) == pytest.approx(-0.5 * np.abs(dm).sum(), rel=1e-6)
        eps = 1e-4
        assert fun(x + eps * w) < fun(x) - 0.5 * eps * 0.5 * np.abs(dm).sum()
        assert np.all(w[np.abs(dm) < 1e-9] == 0.0)  # no push where the row does not depend on x


def test_the_worst_push_follows_a_moving_obstacle_where_it_is_at_t():
    """A disk moving across the arena: beside its cover at t the push goes into it where it is at t,
    not where it started."""
    spec = _moving_disk_spec()
    method, dist = _worst("mpc", spec, bound=0.3, period=0.02)
    ctrl = method.controller
    (cover,) = robust_covers(spec, float(ctrl.radius(ctrl.tau[1])), margin=0.02, p=8.0)
    assert cover.moving
    for t in (0.5, 1.5, 2.5):
        c = cover.center_at(t)
        x = np.array([c[0] + cover.axes[0] + 0.01, c[1] + 0.02, 0.0])
        mu, _fun, name = _nearest(ctrl, t, x)
        assert name == cover.name and mu < ctrl.worst_near
        w = dist(np.array([t]), x[None])[0]
        assert w[0] == -0.3 and float(cover(x + 1e-4 * w, t)) < float(cover(x, t))
        x0 = np.array([cover.center[0] + cover.axes[0] + 0.01, cover.center[1] + 0.02, 0.0])
        if float(cover(x0, t)) > 1.0:  # where it started it is gone by t: no push toward that place
            w0 = dist(np.array([t]), x0[None])[0]
            goal = ctrl.reference_at(np.array([t + ctrl.tau[-1]]))[0]
            np.testing.assert_array_equal(w0, 0.3 * np.sign(x0 - goal))


@pytest.mark.parametrize("token", MPC_TOKENS)
def test_far_from_every_constraint_the_worst_push_raises_the_cost_to_go(paper_spec, token):
    """Where no tightened row is within ν, w = w̄ sign(W (x − x_ref(t + τ_N))): the distance to the
    reference at the horizon's end (the route, then c) rises to first order along w."""
    method, dist = _worst(token, paper_spec)
    ctrl = method.controller
    rng = np.random.default_rng(4)
    checked = 0
    for _ in range(150):
        t = float(rng.uniform(0.0, paper_spec.t_end))
        x = rng.uniform([0.0, 0.0, -0.5], [12.0, 9.0, 0.5])
        if _nearest(ctrl, t, x)[0] < ctrl.worst_near:
            continue
        goal = ctrl.reference_at(np.array([t + ctrl.tau[-1]]))[0]
        V = lambda y, g=goal: float(np.sum(ctrl.W * (y - g) ** 2))  # noqa: E731
        dV = _grad(V, x)
        w = dist(np.array([t]), x[None])[0]
        assert float(w @ dV) == pytest.approx(0.5 * np.abs(dV).sum(), rel=1e-6)
        assert V(x + 1e-4 * w) > V(x)
        checked += 1
    assert checked > 100


def test_the_worst_push_is_finite_everywhere_and_at_the_bound(paper_spec):
    """Finite for every (t, x): at a cover's centre, inside and outside covers, moving or not, at
    times before 0 and beyond the horizon; ‖w‖∞ ≤ w̄; the key is hashable and the method's."""
    import casadi as ca

    for spec in (paper_spec, _moving_disk_spec()):
        for token in MPC_TOKENS:
            method, dist = _worst(token, spec, bound=0.4)
            ctrl = method.controller
            rng = np.random.default_rng(0)
            t = rng.uniform(-1.0, 2 * spec.t_end, 300)
            x = rng.uniform(-5.0, 15.0, (300, spec.n))
            covers = robust_covers(spec, 0.0, margin=0.0, p=8.0)
            centres = [np.r_[c.center_at(tk), 0.0] for c in covers for tk in (0.0, 1.0)]
            t = np.r_[t, np.tile([0.0, 1.0], len(covers))]
            x = np.vstack([x, centres])
            w = dist(t, x)
            assert np.all(np.isfinite(w)) and np.max(np.abs(w)) <= 0.4
            ts, xs = ca.SX.sym("t"), ca.SX.sym("x", spec.n)
            push = ca.Function("v", [ts, xs], [ctrl.worst_push(ts, xs)])
            assert np.all(np.isfinite(np.asarray(push.map(t.size)(t[None, :], x.T).full())))
            assert method.worst_key() == ctrl.worst_key() and hash(ctrl.worst_key()) is not None
    key = lambda tok: _worst(tok, paper_spec)[0].worst_key()  # noqa: E731
    assert key("mpc") != key("mpc-nominal")  # their tightenings and decision periods differ


@pytest.mark.parametrize("token", MPC_TOKENS)
def test_a_worst_run_of_mpc_completes_and_reports_its_own_guarantee(token):
    """The moving-disk arena under MPC's own worst push at 10 Hz: an ok row with its guarantee
    stated and judged, and the push recorded at every sample is w̄ sign(v(t, x))."""
    from stt_sym.study import engine as st

    spec = _moving_disk_spec()
    (task,) = st.make_tasks(spec, [token], 1, period=0.1, bound=0.3, disturbance="worst")
    out = st.run_task(dataclasses.replace(task, keep=True))
    r, tr = out.row, out.result.trajectory
    assert r.status == "ok" and r.guarantee.startswith("tightened constraints respected")
    assert isinstance(r.guarantee_kept, bool)
    _, dist = _worst(token, st.task_spec(task), bound=0.3)
    assert np.allclose(tr.w, dist(tr.t, tr.x), rtol=0, atol=1e-12)
    assert np.all(np.abs(tr.w).max(axis=1) > 0)


def _moving_disk_spec():
    """One disk crossing a 3 m arena (t_c = 5 s) from right to left."""
    from stt_sym import spec_from_dict

    data = {
        "t_c": 5.0,
        "x0": [0.3, 0.3, 0.0],
        "initial": {"lo": [0.1, 0.1, -0.5], "hi": [0.5, 0.5, 0.5]},
        "target": {"lo": [2.5, 2.5, -0.5], "hi": [2.9, 2.9, 0.5]},
        "system": {"model": "omni"},
        "tube": {"delta": 1.0, "delta_t": 0.2},
        "simulation": {"dt": 0.02},
        "unsafe": [{"shape": "disk", "center": [2.6, 1.4], "radius": 0.25, "velocity": [-0.4, 0.0]}],
    }
    return spec_from_dict(data, name="one_moving_disk")
