"""A robot's run: its own state simulated in the held loop, judged at its position and body.

The robot (:mod:`stt_sym.task.robots`) is simulated in its own coordinates (the unicycle's x, y, θ
with inputs v, ω): held on every tick at the controller's period, or in continuous time (CVODES)
for a continuous-time design, sampled every ``simulation.dt``. The
disturbance acts on every state (‖w‖∞ ≤ w̄); a state-feedback one (push, worst) is evaluated at
every RK4 stage of the tick, as the plant loop does (continuous in x, u held), and inside the
right-hand side in continuous time; w(t_k, x_k) is recorded. The run is judged as every run is
(:func:`stt_sym.sim.metrics.evaluate`), at the robot's *position* against the task's sets, every
obstacle grown by the body radius (:func:`stt_sym.task.robots.metric_spec`).

**Between samples** (proven, not sampled). On a tick of length h the position moves at most
h (s̄ |v_k| + √2 w̄) (Euclidean; v_k the held forward speed, s̄ the declared gain range's top) and
an obstacle at most h times its largest speed. Every signed distance is 1-Lipschitz in the
position (a box's L∞ gap, a disk's Euclidean gap), so the clearance on the tick is at least
(c_k + c_{k+1} − L h)/2 with L the two speeds' sum; the same bound of the inner margin to T's
faces proves staying in T from the first sample (at t_c at the latest) after which every tick
is shown inside. In continuous time v between samples is bounded only by the
actuator's clip (the box; without one nothing is proven between samples). Staying in the tube
between samples is not decided here (the certificate proves it; the run's samples are audited
against it).
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import casadi as ca
import numpy as np

from stt_sym.sim.metrics import evaluate
from stt_sym.sim.simulate import SimulationResult, Trajectory, check_sample_count, integrate_segments
from stt_sym.task.disturbances import robot_disturbance_of
from stt_sym.task.options import SimOptions
from stt_sym.verify.intersample import InterSample
from stt_sym.verify.intervals import IntervalFunction, mul_rows, point, widen

__all__ = [
    "arm_tick_rates",
    "robot_between",
    "second_order_limits",
    "simulate_robot",
    "write_robot_trajectory",
]


def _obstacle_speed(u, t_end: float) -> float:
    """The largest speed of an obstacle's displacement (Euclidean) over [0, t_end]."""
    if not u.moving:
        return 0.0
    if u.velocity is not None:
        return float(np.linalg.norm(u.velocity))
    rows = np.asarray(u.path, dtype=float)
    if rows.shape[0] < 2:
        return 0.0
    dt = np.diff(rows[:, 0])
    dd = np.linalg.norm(np.diff(rows[:, 1:], axis=0), axis=1)
    return float(np.max(dd / dt))


def _held(robot, controller, dist, ts, x0, progress):
    step = robot.step_function(dist.expr)
    F = controller.function
    xs = np.zeros((ts.size, robot.n))
    us = np.zeros((ts.size, robot.m))
    es = np.zeros((ts.size, robot.k))
    zs = np.zeros((ts.size, controller.tube.nz))
    times = np.zeros(ts.size)
    xs[0] = x0
    every = max(1, ts.size // 50)
    for k in range(ts.size):
        c0 = time.thread_time()
        z = controller.advance(float(ts[k]))
        u, e, _ = F(ts[k], xs[k], z)
        times[k] = time.thread_time() - c0
        us[k], es[k], zs[k] = u.full().ravel(), e.full().ravel(), z
        if k + 1 < ts.size:
            xs[k + 1] = step(ts[k], xs[k], us[k], ts[k + 1] - ts[k]).full().ravel()
        if progress and k % every == 0:
            progress(k / (ts.size - 1))
    return xs, us, es, zs, times


def _held_method(robot, method, dist, ts, x0, progress):
    """The held loop of a method without a tube (a baseline): u_k = method(t_k, x_k), clipped to
    the robot's box (the actuator's own limit), held on the tick; each call timed in CPU time."""
    step = robot.step_function(dist.expr)
    lo, hi = np.asarray(robot.u_lo, dtype=float), np.asarray(robot.u_hi, dtype=float)
    xs = np.zeros((ts.size, robot.n))
    us = np.zeros((ts.size, robot.m))
    raw = np.zeros((ts.size, robot.m))
    times = np.zeros(ts.size)
    xs[0] = x0
    every = max(1, ts.size // 50)
    for k in range(ts.size):
        c0 = time.thread_time()
        u = np.asarray(method(float(ts[k]), xs[k].copy()), dtype=float).reshape(-1)
        times[k] = time.thread_time() - c0
        if u.shape != (robot.m,):
            raise ValueError(f"controller returned shape {u.shape}, expected ({robot.m},)")
        raw[k] = u
        us[k] = np.clip(np.where(np.isfinite(u), u, 0.0), lo, hi)
        if k + 1 < ts.size:
            xs[k + 1] = step(ts[k], xs[k], us[k], ts[k + 1] - ts[k]).full().ravel()
        if progress and k % every == 0:
            progress(k / (ts.size - 1))
    return xs, us, times, raw


def _imul(a, b):
    """The interval product of [a] and [b] elementwise (widened outward by one ulp)."""
    p = np.stack([a[0] * b[0], a[0] * b[1], a[1] * b[0], a[1] * b[1]])
    p = np.where(np.isnan(p), 0.0, p)  # 0 · inf: the exact product of a zero end is 0
    return widen(p.min(axis=0), p.max(axis=0))


class _ArmRHS:
    """An enclosure of the arm's (q′, q″) over a box of states and the torque disturbance: the
    intersection of the natural interval extension with the mean-value form
    F(ŷ, τ, 0) + J_y(B) (B − ŷ) + J_w(B) W (ŷ the box's centre), which stays tight on a tick's small
    box where the natural extension overestimates the gravity and inertia terms many times."""

    def __init__(self, robot):
        t, y, tau, w = ca.SX.sym("t"), ca.SX.sym("y", 4), ca.SX.sym("tau", 2), ca.SX.sym("w", 2)
        M, cq, G = robot.dynamics(y[:2], y[2:])  # the plant's (its masses); M⁻¹ in closed form
        r = tau + w - cq - G
        det = M[0, 0] * M[1, 1] - M[0, 1] ** 2
        qdd = ca.vertcat(M[1, 1] * r[0] - M[0, 1] * r[1], M[0, 0] * r[1] - M[0, 1] * r[0]) / det
        f = ca.vertcat(y[2:], qdd) + 0 * t
        self.F = IntervalFunction(ca.Function("arm_rhs", [t, y, tau, w], [f]))
        jac = ca.Function("arm_rhs_jac", [t, y, tau, w], [ca.jacobian(f, y), ca.jacobian(f, w)])
        self.J = IntervalFunction(jac)

    def __call__(self, tb, box, taus, wb):
        with np.errstate(invalid="ignore", over="ignore"):  # a column not closed is ±inf
            return self._enclose(tb, box, taus, wb)

    def _enclose(self, tb, box, taus, wb):
        (nat,) = self.F(tb, box, taus, wb)
        mid = 0.5 * (box[0] + box[1])
        zero = np.zeros_like(wb[0])
        (f0,) = self.F(tb, point(mid), taus, point(zero))
        jy, jw = self.J(tb, box, taus, wb)
        n = box[0].shape[1]
        lo, hi = f0[0].copy(), f0[1].copy()
        dy = (box[0] - mid, box[1] - mid)
        for j in range(4):  # column j of ∂f/∂y (CasADi's column-major entries)
            term = _imul((jy[0].reshape(4, 4, n)[j], jy[1].reshape(4, 4, n)[j]), (dy[0][j], dy[1][j]))
            lo, hi = widen(lo + term[0], hi + term[1])
        for j in range(2):
            term = _imul((jw[0].reshape(2, 4, n)[j], jw[1].reshape(2, 4, n)[j]), (wb[0][j], wb[1][j]))
            lo, hi = widen(lo + term[0], hi + term[1])
        return (np.maximum(lo, nat[0]), np.minimum(hi, nat[1]))


def _a_priori(F, tb, start, taus, wb, hs: float, sign: float, iterations: int = 30):
    """A box that holds the solution on a sub-step of length ``hs`` from ``start`` (forward in
    time, ``sign`` = −1: backward): the a-priori enclosure theorem of
    :func:`stt_sym.verify.intervals.picard` (start ± [0, hs] F(B) ⊆ B), iterated from ``start``
    widened by 10 % and 1e-9 each round. Returns (box, ok) per column."""
    n = start[0].shape[1]
    box = start
    ok = np.zeros(n, dtype=bool)
    out = (np.full_like(start[0], -np.inf), np.full_like(start[1], np.inf))
    step = (np.zeros(n), np.full(n, hs)) if sign > 0 else (np.full(n, -hs), np.zeros(n))
    for _ in range(iterations):
        inc = mul_rows(F(tb, box, taus, wb), step)
        new = widen(start[0] + inc[0], start[1] + inc[1])
        fin = np.all(np.isfinite(new[0]) & np.isfinite(new[1]), axis=0)
        inside = np.all((new[0] >= box[0]) & (new[1] <= box[1]), axis=0) & fin & ~ok
        out[0][:, inside], out[1][:, inside] = new[0][:, inside], new[1][:, inside]
        ok |= inside
        if ok.all():
            break
        pad = 0.1 * (new[1] - new[0]) + 1e-9
        grown = (np.where(fin, new[0] - pad, -np.inf), np.where(fin, new[1] + pad, np.inf))
        box = (np.where(ok, out[0], grown[0]), np.where(ok, out[1], grown[1]))
    return out, ok


def _arm_chain(F, a, b, start, taus, wb, substeps: int, sign: float):
    """Enclosures of the state on each of ``substeps`` equal sub-steps of every tick, chained from
    ``start`` (x_k forward, or x_{k+1} backward: ``sign`` = −1): on a sub-step the state lies in the
    a-priori box E_j, and at its far end in X ± hs F(E_j) (the mean value of f over the path lies in
    the hull of its values). Returns the list of E_j in time order and the columns proven."""
    hs = float((b - a)[0]) / substeps
    X, boxes = point(start), []
    ok = np.ones(start.shape[1], dtype=bool)
    for _ in range(substeps):
        E, good = _a_priori(F, (a, b), X, taus, wb, hs, sign)
        ok &= good
        E = (np.where(good, E[0], -np.inf), np.where(good, E[1], np.inf))
        boxes.append(E)
        d = F((a, b), (np.where(good, E[0], 0.0), np.where(good, E[1], 0.0)), taus, wb)
        X = widen(
            X[0] + sign * hs * (d[0] if sign > 0 else d[1]), X[1] + sign * hs * (d[1] if sign > 0 else d[0])
        )
    return (boxes if sign > 0 else boxes[::-1]), ok


def arm_tick_rates(robot, ts, xs, us, w_bar: float, substeps: int = 8) -> np.ndarray:
    """Per tick of a held planar-arm run, proven bounds of |q′_i| on it, shape (N − 1, 2) (inf
    where nothing is proven). The plant's own model (its masses) with τ_k held and every
    |w_i| ≤ w̄ on the torques: the tick is cut into ``substeps`` equal sub-steps, the state
    enclosed on each by a validated chain forward from x_k and another backward from x_{k+1}
    (:func:`_arm_chain`, :class:`_ArmRHS`); the true solution lies in both, so in their
    intersection, whose largest |q′_i| over the sub-steps is the tick's bound. (One box over the
    whole tick does not close at w̄ = 1 N m: the light distal link's q″ spans ±6 rad/s².)"""
    n = xs.shape[0] - 1
    if n < 1:
        return np.zeros((0, 2))
    h = np.diff(np.asarray(ts, dtype=float))
    if not np.allclose(h, h[0], rtol=1e-9):
        raise ValueError("arm_tick_rates: expected equal ticks")
    F = _ArmRHS(robot)
    a, b = np.asarray(ts[:-1], dtype=float), np.asarray(ts[1:], dtype=float)
    x0, x1 = np.asarray(xs[:-1], dtype=float).T, np.asarray(xs[1:], dtype=float).T
    good = np.all(np.isfinite(x0), axis=0) & np.all(np.isfinite(x1), axis=0)
    x0, x1 = np.where(good, x0, 0.0), np.where(good, x1, 0.0)
    taus = point(np.where(np.isfinite(us[:-1]), us[:-1], 0.0).T)
    wb = (np.full((2, n), -w_bar), np.full((2, n), w_bar))
    fwd, ok_f = _arm_chain(F, a, b, x0, taus, wb, substeps, 1.0)
    bwd, ok_b = _arm_chain(F, a, b, x1, taus, wb, substeps, -1.0)
    out = np.zeros((2, n))
    for (flo, fhi), (blo, bhi) in zip(fwd, bwd):
        lo, hi = np.maximum(flo[2:], blo[2:]), np.minimum(fhi[2:], bhi[2:])
        out = np.maximum(out, np.maximum(np.abs(lo), np.abs(hi)))
    out = out.T
    out[~((ok_f | ok_b) & good)] = np.inf
    return out * (1 + 1e-12)


def second_order_limits(robot, ts, xs, us_raw, w_bar: float, held: bool, us=None) -> dict | None:
    """A second-order robot's limits as run, the same count for every method (None for another
    robot or a run in continuous time). On a held tick q′(t_k + τ) = q′_k + τ u_k + ∫₀^τ w, which
    departs from the straight line between its two samples by at most h w̄/2 (2τ(1 − τ/h) w̄), so
    max_tick |q′_i| ≤ max(|q′_k,i|, |q′_k+1,i|) + h w̄/2: a tick counts as a *velocity violation*
    when that proven bound exceeds v_max,i for some i (it may count a tick that stayed inside by
    less than h w̄/2; never misses one). An *input violation* is a tick whose commanded input
    (the method's output, before the actuator's clip to the box) has some |u_i| > u_max,i. The
    planar arm's rates on a tick are bounded by :func:`arm_tick_rates` (from the applied torques
    ``us``) instead."""
    if not held or not hasattr(robot, "v_max") or not robot.v_max:
        return None
    k = robot.m
    qd = np.abs(xs[:, k:])
    h = np.diff(ts)[:, None]
    v_max, u_max = np.asarray(robot.v_max, dtype=float), np.asarray(robot.u_max, dtype=float)
    if robot.name == "planar_arm" and us is not None:
        tick = arm_tick_rates(robot, ts, xs, np.asarray(us, dtype=float), w_bar)
    else:
        tick = np.maximum(qd[:-1], qd[1:]) + 0.5 * h * w_bar
    tol = 1 + 1e-9
    vel = np.any(tick > v_max * tol, axis=1) | ~np.all(np.isfinite(tick), axis=1)
    raw = np.abs(np.asarray(us_raw, dtype=float)[:-1])
    inp = np.any(raw > u_max * tol, axis=1) | ~np.all(np.isfinite(raw), axis=1)
    return {
        "velocity_violations": int(vel.sum()),
        "input_violations": int(inp.sum()),
        "peak_velocity_between": float(np.nanmax(tick)) if tick.size else 0.0,
        "peak_velocity_samples": float(np.nanmax(qd)),
        "peak_input_commanded": float(np.nanmax(raw)) if raw.size else 0.0,
        "v_max": v_max.tolist(),
        "u_max": u_max.tolist(),
    }


def _commanded(controller, ts, xs, zs) -> np.ndarray | None:
    """An STT robot controller's input before the actuator's clip, from the samples: the law's
    command v at the output and the robot's own map (second-order robots: u = (v − q′)/λ)."""
    robot = getattr(controller, "robot", None)
    if robot is None or not hasattr(robot, "lam") or zs is None:
        return None
    k = robot.m
    q, qd = xs[:, :k], xs[:, k:]
    y = q + robot.beta * qd
    F = controller.stt.function.map(ts.size)
    v = np.asarray(F(ts[None, :], np.nan_to_num(y).T, np.nan_to_num(zs).T)[0].full()).T
    return (v - qd) / robot.lam


def _continuous(robot, controller, dist, ts, x0, progress):
    """The closed loop (x, z) by CVODES on 20 segments (the progress bar's)."""
    t, x, z, u, *_ = controller.symbols
    tube = controller.tube
    ode = ca.vertcat(robot.xdot(x, u, dist.expr(t, x)), tube.rhs_expr(t, z))
    dae = {"x": ca.vertcat(x, z), "t": t, "ode": ode}
    X0 = np.concatenate([np.asarray(x0, dtype=float), tube.z0])
    cuts = {float(ts[c[-1]]) for c in np.array_split(np.arange(1, ts.size), 20) if c.size}
    edges = sorted(cuts | {0.0})
    opts = {"reltol": 1e-8, "abstol": 1e-10, "max_num_steps": 500000, "disable_internal_warnings": True}
    out, notes = integrate_segments(dae, ts, X0, edges, lambda lo, hi: opts, "robot_closed_loop", progress)
    return out[:, : robot.n], out[:, robot.n :], notes


def robot_between(spec, t, pos, v_fwd, w_bar: float, gain_hi: float) -> InterSample:
    """The proven between-sample check of a held robot run (module docstring): ``spec`` the metric
    task (obstacles grown by the body), ``pos`` (N, k) the positions, ``v_fwd`` (N,) the held
    forward speed of each tick."""
    n_int = t.size - 1
    if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(v_fwd))):
        return InterSample(True, False, False, False, -np.inf, None, t.size, 0, (float(t[0]), float(t[-1])))
    h = np.diff(t)
    speed = gain_hi * np.abs(v_fwd[:-1]) + math.sqrt(2.0) * w_bar
    if spec.unsafe:
        clear = np.min([u.distance(pos, t) for u in spec.unsafe], axis=0)
        obs = max(_obstacle_speed(u, float(t[-1])) for u in spec.unsafe)
    else:
        clear, obs = np.full(t.size, np.inf), 0.0
    lower = 0.5 * (clear[:-1] + clear[1:] - (speed + obs) * h) if n_int else clear
    min_clear = float(clear.min())
    collided = bool(min_clear <= 0)
    proven = bool(not collided and np.all(lower > 0))
    bound = float(min(min_clear, lower.min())) if proven else None
    undecided = None
    if not proven and not collided:
        k = int(np.argmin(lower))
        undecided = (float(t[k]), float(t[k + 1]))
    # Staying in T: from the first sample after which every sample is in T.
    lo, hi = spec.target.lo_array, spec.target.hi_array
    margin = np.min(np.minimum(pos - lo, hi - pos), axis=1)
    out = np.flatnonzero(margin < 0)
    settle = 0 if out.size == 0 else int(out[-1]) + 1
    stay = None
    if settle < t.size:  # proven from the first sample after which every tick is shown inside T
        m = margin[settle:]
        ok = 0.5 * (m[:-1] + m[1:] - speed[settle:] * h[settle:]) > 0
        bad = np.flatnonzero(~ok)
        start = settle if bad.size == 0 else settle + int(bad[-1]) + 1
        stay = bool(start < t.size and t[start] <= spec.t_c + 1e-12)
    return InterSample(
        collided, False, proven, False, min_clear, None, t.size, 0, undecided,
        why="the Lipschitz bound of the held tick" if undecided else "", clearance_bound=bound,
        stay_proven=stay, left_target=False,
    )  # fmt: skip


def simulate_robot(
    task,
    controller,
    *,
    disturbance=None,
    dt: float | None = None,
    progress=None,
    options: SimOptions | None = None,
) -> SimulationResult:
    """Simulate ``controller`` (a :class:`~stt_sym.control.robot.RobotController`, or any method
    ``u = method(t, x)`` of the robot's state, held at ``dt``: a baseline) on the robot of ``task``
    (module docstring); the result's trajectory holds the robot's whole state and inputs, its e
    and tube bounds those of the output (None for a method without a tube). ``options``: the run's
    horizon and output step (default: the stated task's, ``SimOptions.of(task.stated_spec)``)."""
    robot, problem = task.robot, task.stated_spec
    dist = disturbance or robot_disturbance_of(task)
    tubed = hasattr(controller, "tube") and hasattr(controller, "function")
    held = not tubed or controller.period is not None
    options = options if options is not None else SimOptions.of(problem)
    h = dt or getattr(controller, "period", None) or options.dt
    t_end = options.horizon * problem.t_c
    n_steps = max(1, round(t_end / h))
    check_sample_count(t_end, h)
    ts = np.linspace(0.0, n_steps * h, n_steps + 1)
    controller.reset()
    t0 = time.perf_counter()
    notes: list[str] = []
    if not tubed:
        xs, us, times, raw = _held_method(robot, controller, dist, ts, problem.state0, progress)
        w = _realised(dist, ts, xs)
        return _robot_result(
            task, controller, ts, xs, us, None, None, None, None, w, times, held, h, notes, t0, dist.bound,
            raw,
        )  # fmt: skip
    F = controller.function
    if held:
        xs, us, es, zs, times = _held(robot, controller, dist, ts, problem.state0, progress)
    else:
        xs, zs, notes = _continuous(robot, controller, dist, ts, problem.state0, progress)
        good = np.all(np.isfinite(xs), axis=1)
        u_all, e_all, _ = F.map(ts.size)(ts[None, :], np.nan_to_num(xs).T, np.nan_to_num(zs).T)
        us, es = np.asarray(u_all.full()).T.copy(), np.asarray(e_all.full()).T.copy()
        us[~good], es[~good] = np.nan, np.nan
        times = np.zeros(ts.size)
        for k in range(0, ts.size, 25):  # the law timed on single calls, as a continuous run is
            c0 = time.thread_time()
            F(ts[k], np.nan_to_num(xs[k]), np.nan_to_num(zs[k]))
            times[k] = time.thread_time() - c0
        times = times[::25]
    f = controller.tube.bounds.map(ts.size)
    lo, up = (np.asarray(a.full()).T for a in f(ts[None, :], zs.T))
    w = _realised(dist, ts, xs)
    return _robot_result(
        task, controller, ts, xs, us, lo, up, es, zs, w, times, held, h, notes, t0, dist.bound
    )


def _realised(dist, ts, xs) -> np.ndarray:
    """w(t_k, x_k) at every sample (a state-feedback kind: NaN where x is not finite)."""
    if not dist.state_dependent:
        return np.asarray(dist(ts), dtype=float).reshape(xs.shape)
    good = np.all(np.isfinite(xs), axis=1)
    w = np.full(xs.shape, np.nan)
    if good.any():
        w[good] = dist(ts[good], xs[good])
    return w


def _robot_result(
    task, controller, ts, xs, us, lo, up, es, zs, w, times, held, h, notes, t0, dist_bound, raw=None
):
    """The run's result: judged at the position and body, proven between samples (module docstring)."""
    robot = task.robot
    limits = None
    if held and hasattr(robot, "v_max"):
        commanded = raw if raw is not None else _commanded(controller, ts, xs, zs)
        limits = second_order_limits(
            robot, ts, xs, us if commanded is None else commanded, dist_bound, held, us=us
        )
    traj = Trajectory(ts, xs, us, lo, up, es, zs, w)
    spec = task.metrics_spec
    pos = xs[:, : robot.k]
    w_between = dist_bound
    if held and robot.name == "planar_arm":  # the joints' rates by a validated enclosure of the tick
        rates = arm_tick_rates(robot, ts, xs, us, dist_bound)
        euc = np.linalg.norm(rates, axis=1)
        v_fwd, w_between = np.append(euc, euc[-1] if euc.size else 0.0), 0.0
    elif held and hasattr(robot, "tick_speed"):  # a robot that bounds its positions' speed itself
        v_fwd, w_between = robot.tick_speed(xs, us, dist_bound, h), 0.0
    elif held:
        v_fwd = us[:, 0]
    else:  # between samples the law's v is known only through the actuator's clip
        v_fwd = np.full(ts.size, max(-robot.u_lo[0], robot.u_hi[0]))
    between = robot_between(spec, ts, pos, v_fwd, w_between, robot.loop.gain_range[1])
    own = getattr(controller, "notes", None)
    notes = [*(own() if callable(own) else own or []), *notes]
    if between.note() is not None:
        notes.append(between.note())
    metrics = evaluate(spec, ts, pos, us, es, times, between=between)
    path = f"held input (RK4) at h = {h:g} s" if held else "continuous (CVODES)"
    name = getattr(controller, "name", type(controller).__name__)
    return SimulationResult(
        name, traj, metrics, time.perf_counter() - t0, path, tuple(notes), spec=spec, limits=limits
    )


def write_robot_trajectory(path, traj: Trajectory, robot) -> None:
    """A robot run's samples as CSV: t, the robot's state (x, y, theta), its inputs (v, omega),
    then e, gamma_l, gamma_u of its output (p1, p2), in full precision."""
    k = robot.k
    header = ["t", *robot.state_names, *robot.input_names]
    header += [f"{name}{i + 1}" for name in ("e", "gamma_l", "gamma_u") for i in range(k)]
    blocks = [traj.t[:, None], traj.x, traj.u, traj.e, traj.gamma_l, traj.gamma_u]
    values = np.hstack([np.asarray(b, dtype=float) for b in blocks])
    lines = [",".join(header)] + [",".join(repr(float(v)) for v in row) for row in values]
    Path(path).write_text("\n".join(lines) + "\n")
