"""Closed-loop simulation shared by every method, returning a :class:`SimulationResult`.

Two paths, one result type and one metrics module:

* **continuous** (STT controllers): the closed loop [ẋ; ż] = [f(x) + g(x) u(t, x, z) + w(t); ż(t, z)]
  is one CasADi expression integrated by CVODES (BDF, rtol 1e-8), sampled every ``dt``;
* **sampled-data** (any controller with the call signature (t, x) → u, e.g. MPC, CBF-QP): u is held
  for ``dt`` while the plant is integrated by RK4 with 4 substeps.

Controller compute time per step is measured on the same calls in both paths.
"""

from __future__ import annotations

import dataclasses
import io
import itertools
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from stt_sym.control.law import STTController
from stt_sym.errors import SpecError
from stt_sym.ode import FALLBACK_SUBSTEPS, first_line, rk4_on_grid, solve_on_grid
from stt_sym.sim.metrics import Metrics, evaluate
from stt_sym.task.disturbances import Disturbance, disturbance_of
from stt_sym.task.options import SimOptions
from stt_sym.task.spec import Spec
from stt_sym.task.systems import ControlAffineSystem
from stt_sym.task.task import Task, as_task
from stt_sym.verify.intersample import check_between_samples

__all__ = [
    "MAX_SAMPLES",
    "SimulationResult",
    "Trajectory",
    "check_sample_count",
    "simulate",
    "trajectory_header",
    "with_disturbance",
    "write_trajectory",
]


@dataclass(frozen=True)
class Trajectory:
    """Sampled closed-loop run; arrays are (N, n) except ``t`` (N,). Tube fields None if no tube.

    ``w``: the disturbance's realisation w(t_k, x_k) at the samples (None when not recorded).
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    gamma_l: np.ndarray | None
    gamma_u: np.ndarray | None
    e: np.ndarray | None
    z: np.ndarray | None
    w: np.ndarray | None = None


@dataclass(frozen=True)
class SimulationResult:
    """One closed-loop run: the samples (:class:`Trajectory`), the task's verdict and measures
    (:class:`~stt_sym.sim.metrics.Metrics`), how it was simulated and its notes.

    The forms other tools read: :meth:`to_dict` (``result.json``), :meth:`to_csv` (``trajectory.csv``
    as ``stt-sym run`` writes it), :meth:`plot` (the plane and the tube per dimension, one
    matplotlib Figure) and :meth:`to_timeresponse` (python-control's ``TimeResponseData``).
    ``spec``: the task the run was simulated on, set by :func:`simulate`; None where the result
    was made elsewhere (then :meth:`plot` takes the spec as an argument).
    """

    method: str
    trajectory: Trajectory
    metrics: Metrics
    wall_time_s: float
    path: str
    notes: tuple[str, ...] = ()
    spec: Spec | None = dataclasses.field(default=None, repr=False, compare=False)
    #: A second-order robot's limits as run (:func:`stt_sym.sim.robot.second_order_limits`): ticks
    #: with |q′| over v_max between samples, ticks whose commanded input left the box, peaks; None
    #: for every other run.
    limits: dict | None = dataclasses.field(default=None, compare=False)

    @property
    def satisfied(self) -> bool:
        return self.metrics.satisfied

    def to_dict(self, **extra: Any) -> dict:
        out = {
            "method": self.method,
            **self.metrics.to_dict(),
            "final_state": self.trajectory.x[-1].tolist(),
            "simulation": {
                "path": self.path,
                "wall_time_s": self.wall_time_s,
                "samples": int(self.trajectory.t.size),
            },
            "notes": list(self.notes),
        }
        out.update(extra)
        return out

    def to_csv(self, path: str | Path) -> Path:
        """Write the samples to ``path`` as ``stt-sym run`` writes ``trajectory.csv``
        (:func:`write_trajectory`: ``t, x1.., u1.., e1.., gamma_l1.., gamma_u1..``, full
        precision); returns the path."""
        path = Path(path)
        write_trajectory(path, self.trajectory)
        return path

    def plot(self, spec: Spec | None = None, *, dims: Sequence[int] | None = None):
        """The run as one matplotlib Figure, drawn as ``stt-sym run`` draws ``plane.png`` and
        ``tube_per_dimension.png``: the plane with S, T, U, the path and the tube's boxes on the
        left, γ_L, γ_U and x_i against t per dimension of ``dims`` (default: all) on the right
        (:func:`stt_sym.sim.figures.plot_run`). ``spec``: the task (default: the one it ran)."""
        from stt_sym.sim.figures import plot_run

        spec = spec if spec is not None else self.spec
        if spec is None:
            raise ValueError("plot: this result does not carry its spec; expected plot(spec)")
        return plot_run(spec, self, dims=dims)

    def to_timeresponse(self):
        """The run as python-control's :class:`control.TimeResponseData` (one trace), so its own
        tools (``.plot()``, ``.to_pandas()``, indexing by signal name) apply.

        * ``time``: the output samples t_k;
        * ``outputs``: the state the task is about, ``x1..xn``, followed for a tube method by its
          normalised position in the tube ``e1..en`` (|e_i| < 1 inside);
        * ``states``: the plant's state ``x1..xn`` (a tube's own state z stays in
          ``trajectory.z``: it is the controller's);
        * ``inputs``: the control ``u1..um``, followed by the disturbance realisation
          ``w1..wn`` at the samples where it was recorded (it always is by :func:`simulate`; a
          result without it has u alone);
        * ``success``: the samples are finite (the integration did not fail; the task's verdict is
          ``metrics.satisfied``), ``message`` the notes otherwise; ``title``: task and method.
        """
        import control

        tr = self.trajectory
        n, m = tr.x.shape[1], tr.u.shape[1]
        outputs, out_labels = [tr.x], [f"x{i + 1}" for i in range(n)]
        if tr.e is not None:
            outputs.append(tr.e)
            out_labels += [f"e{i + 1}" for i in range(n)]
        inputs, in_labels = [tr.u], [f"u{i + 1}" for i in range(m)]
        if tr.w is not None:
            inputs.append(tr.w)
            in_labels += [f"w{i + 1}" for i in range(tr.w.shape[1])]
        finite = bool(np.all(np.isfinite(tr.x)))
        task = f"{self.spec.name}: " if self.spec is not None else ""
        return control.TimeResponseData(
            np.asarray(tr.t, dtype=float),
            np.vstack([np.asarray(a, dtype=float).T for a in outputs]),
            np.asarray(tr.x, dtype=float).T,
            np.vstack([np.asarray(a, dtype=float).T for a in inputs]),
            output_labels=out_labels,
            state_labels=[f"x{i + 1}" for i in range(n)],
            input_labels=in_labels,
            title=f"{task}{self.method}",
            sysname=self.method,
            issiso=False,
            success=finite,
            message=None if finite else "; ".join(self.notes) or "the state became non-finite",
        )


def trajectory_header(n: int, m: int) -> list[str]:
    """``t, x1..xn, u1..um, e1..en, gamma_l1..gamma_ln, gamma_u1..gamma_un``."""
    groups = (("x", n), ("u", m), ("e", n), ("gamma_l", n), ("gamma_u", n))
    return ["t"] + [f"{name}{i + 1}" for name, k in groups for i in range(k)]


def write_trajectory(path: str | Path, traj: Trajectory) -> None:
    """A run's samples as CSV, one row per output sample (:func:`trajectory_header`).

    Numbers in full precision (``repr``: the last row's x is ``final_state`` of result.json
    exactly); the e and γ cells are empty for a method without a tube.
    """
    t, x, u = traj.t, traj.x, traj.u
    n, m = x.shape[1], u.shape[1]
    blocks = [t[:, None], x, u]
    fields = ["%r"] * (1 + n + m)
    for a in (traj.e, traj.gamma_l, traj.gamma_u):
        if a is None:
            fields += [""] * n  # empty cells: no tube
        else:
            blocks.append(a)
            fields += ["%r"] * n
    row = ",".join(fields) + "\n"
    values = np.hstack([np.asarray(b, dtype=float) for b in blocks]).tolist()  # Python floats: repr
    buf = io.StringIO()
    buf.write(",".join(trajectory_header(n, m)) + "\n")
    buf.writelines(row % tuple(r) for r in values)
    Path(path).write_text(buf.getvalue())


def simulate(
    spec: Spec | Task,
    controller: STTController | Callable,
    *,
    system: ControlAffineSystem | None = None,
    disturbance: Disturbance | None = None,
    t_end: float | None = None,
    dt: float | None = None,
    sampled: bool | None = None,
    method: str | None = None,
    progress: Callable | None = None,
    rtol: float = 1e-8,
    atol: float = 1e-10,
    options: SimOptions | None = None,
) -> SimulationResult:
    """Simulate ``controller`` on the task's plant from ``spec.x0`` to ``t_end`` (default horizon·t_c).

    Parameters
    ----------
    controller : STTController or callable (t, x) -> u
    system, disturbance : optional overrides of the task's plant and disturbance
        (e.g. model mismatch): the controller is never told.
    sampled : bool, optional
        Force the sampled-data path for an STT controller (default: continuous for STT).
    options : SimOptions, optional
        The run's horizon (a multiple of t_c) and output step ``dt`` (default: the spec's,
        ``SimOptions.of(spec)``); ``t_end`` and ``dt`` override them.
    progress : callable(fraction), optional
        Called as the run advances (for progress bars).
    """
    task = as_task(spec, system)
    spec, system = task.spec, task.system
    disturbance = disturbance or disturbance_of(spec)
    options = options if options is not None else SimOptions.of(spec)
    t_end = t_end if t_end is not None else options.horizon * spec.t_c
    dt = dt or options.dt
    n_steps = max(1, round(t_end / dt))
    check_sample_count(t_end, dt)
    ts = np.linspace(0.0, n_steps * dt, n_steps + 1)
    is_stt = isinstance(controller, STTController)
    use_sampled = (not is_stt) if sampled is None else sampled
    name = method or getattr(controller, "name", type(controller).__name__)
    t0 = time.perf_counter()
    if use_sampled:
        traj, step_times, notes = _sampled(spec, controller, system, disturbance, ts, progress)
        path = "sampled-data (ZOH, RK4)"
    else:
        traj, step_times, notes = _continuous(spec, controller, system, disturbance, ts, progress, rtol, atol)
        path = "continuous (CVODES)"
    traj = with_disturbance(traj, disturbance)
    between = check_between_samples(spec, system, disturbance, controller, traj, sampled=use_sampled)
    if between.note() is not None and np.all(np.isfinite(traj.x)):
        notes.append(between.note())
    wall = time.perf_counter() - t0
    metrics = evaluate(spec, traj.t, traj.x, traj.u, traj.e, step_times, between=between)
    return SimulationResult(name, traj, metrics, wall, path, tuple(notes), spec=spec)


def with_disturbance(traj: Trajectory, disturbance: Disturbance) -> Trajectory:
    """``traj`` with its disturbance realisation w(t_k, x_k) at every sample (a state-dependent
    kind: NaN where x is not finite)."""
    if not disturbance.state_dependent:
        return dataclasses.replace(traj, w=np.asarray(disturbance(traj.t), dtype=float).reshape(traj.x.shape))
    good = np.all(np.isfinite(traj.x), axis=1)
    w = np.full(traj.x.shape, np.nan)
    if good.any():
        w[good] = disturbance(traj.t[good], traj.x[good])
    return dataclasses.replace(traj, w=w)


#: Continuous-time runs time the law on every TIMING_EVERY-th sample (its values come from one call).
TIMING_EVERY = 25

#: Largest number of output samples of one run (memory: ~(3n + nz) · 8 bytes each, plus the tube).
MAX_SAMPLES = 2_000_000


def check_sample_count(t_end: float, dt: float) -> None:
    """Refuse, before allocating anything, a run with more than :data:`MAX_SAMPLES` samples."""
    count = t_end / dt
    if not np.isfinite(count) or count > MAX_SAMPLES:
        raise SpecError(
            f"simulation: {t_end:.6g} s / dt={dt:.6g} s = {count:.3g} samples exceeds the cap of "
            f"{MAX_SAMPLES:.0e}; expected a larger simulation.dt or a shorter simulation.horizon"
        )


def _tube_fields(controller: STTController, ts, zs):
    f = controller.tube.bounds.map(ts.size)
    lo, up = (np.asarray(a.full()).T for a in f(ts[None, :], zs.T))
    return lo, up


def integrate_segments(dae: dict, ts: np.ndarray, X0: np.ndarray, edges, opts_of, name: str, progress=None):
    """(states at the samples ``ts``, notes): ``dae`` from X0 at ts[0] by CVODES, segment by segment
    between consecutive ``edges`` (options ``opts_of(lo, hi)``); where CVODES gives up, fixed-step
    RK4 (:func:`stt_sym.ode.rk4_on_grid`) from there on, and a note says where; after a non-finite
    state the rest stays NaN and a note says where. The closed loops of plants and robots."""
    out = np.full((ts.size, X0.size), np.nan)
    out[0] = X0
    cur, notes, fixed = X0, [], False
    for lo, hi in itertools.pairwise(edges):
        idx = np.flatnonzero((ts > lo) & (ts <= hi))
        grid = ts[idx].tolist()
        if not grid or grid[-1] < hi:
            grid.append(hi)
        res = None
        if not fixed:
            try:
                res = solve_on_grid(dae, lo, grid, cur, opts_of(lo, hi), name)
            except RuntimeError as exc:  # CVODES gave up: fixed-step RK4 from here on, and said so
                notes.append(
                    f"integration failed after t={lo:.6g} s ({first_line(exc)}); the rest is fixed-step "
                    f"RK4 ({FALLBACK_SUBSTEPS} steps per sample interval, error not controlled)"
                )
                fixed = True
        if res is None:
            res = rk4_on_grid(dae, lo, grid, cur)
        if not np.all(np.isfinite(res)):
            notes.append(f"integration produced non-finite states after t={lo:.6g} s")
            break
        out[idx] = res[: idx.size]
        cur = res[-1]
        if progress:
            progress(hi / ts[-1])
    return out, notes


def _continuous(spec, ctrl: STTController, system, dist, ts, progress, rtol, atol):
    t, x, z, u, *_ = ctrl.symbols
    tube = ctrl.tube
    xdot = system.xdot(x, u, dist.expr(t, x))
    zdot = tube.rhs_expr(t, z)
    X = ca.vertcat(x, z)
    dae = {"x": X, "t": t, "ode": ca.vertcat(xdot, zdot)}
    X0 = np.concatenate([spec.x0_array, tube.z0])
    n = spec.n
    # Segments: 20 for the progress bar, cut again at the tube's feature windows. Inside a window
    # the step is bounded by v/2 (a tanh ramp cannot be stepped over); outside it is free.
    o = tube.plan.options
    pad = 40 * o.v + o.delta_t
    windows = [(f - pad, f + pad) for f in tube.feature_times()]
    cuts = {float(ts[c[-1]]) for c in np.array_split(np.arange(1, ts.size), 20) if c.size}
    cuts |= {w for win in windows for w in win if ts[0] < w < ts[-1]}
    edges = sorted(cuts | {float(ts[0]), float(ts[-1])})

    def opts_of(lo, hi):
        opts = {"reltol": rtol, "abstol": atol, "max_num_steps": 500000, "disable_internal_warnings": True}
        if any(a <= 0.5 * (lo + hi) <= b for a, b in windows):  # stiff: a feature window
            opts["max_step_size"] = 0.5 * o.v
        return opts

    out, notes = integrate_segments(dae, ts, X0, edges, opts_of, "closed_loop", progress)
    xs, zs = out[:, :n], out[:, n:]
    F = ctrl.function
    # u and e at every sample in one mapped call (the same Function, column by column); the law's
    # compute per call is timed on single calls at every TIMING_EVERY-th sample.
    u_all, e_all, *_ = F.map(ts.size)(ts[None, :], np.nan_to_num(xs).T, np.nan_to_num(zs).T)
    us, es = np.asarray(u_all.full()).T.copy(), np.asarray(e_all.full()).T.copy()
    times = np.zeros(len(range(0, ts.size, TIMING_EVERY)))
    for j, k in enumerate(range(0, ts.size, TIMING_EVERY)):
        c0 = time.thread_time()
        F(ts[k], xs[k], zs[k])
        times[j] = time.thread_time() - c0
    bad = ~np.all(np.isfinite(xs), axis=1)
    us[bad] = np.nan
    es[bad] = np.nan
    lo, up = _tube_fields(ctrl, ts, np.where(np.isfinite(zs), zs, 0.0))
    return Trajectory(ts, xs, us, lo, up, es, zs), times, notes


def _sampled(spec, ctrl, system, dist, ts, progress):
    step = system.step_function(dist.expr)
    is_stt = isinstance(ctrl, STTController)
    if hasattr(ctrl, "reset"):
        ctrl.reset()
    n = spec.n
    xs = np.zeros((ts.size, n))
    us = np.zeros((ts.size, n))
    times = np.zeros(ts.size)
    zs = np.zeros((ts.size, ctrl.tube.nz)) if is_stt else None
    xs[0] = spec.x0_array
    notes = []
    every = max(1, ts.size // 50)
    for k in range(ts.size):
        c0 = time.thread_time()
        uk = np.asarray(ctrl(ts[k], xs[k]), dtype=float).reshape(-1)
        times[k] = time.thread_time() - c0
        if uk.shape != (n,):
            raise ValueError(f"controller returned shape {uk.shape}, expected ({n},)")
        us[k] = uk
        if is_stt:
            zs[k] = ctrl.advance(ts[k])  # already advanced by the call: returns the state at ts[k]
        if k + 1 < ts.size:
            xs[k + 1] = step(ts[k], xs[k], uk, ts[k + 1] - ts[k]).full().ravel()
        if progress and k % every == 0:
            progress(k / (ts.size - 1))
    e = lo = up = None
    if is_stt:
        lo, up = _tube_fields(ctrl, ts, zs)
        e = (2 * xs - (lo + up)) / (up - lo)
    note = getattr(ctrl, "notes", None)
    if note:
        notes.extend(note() if callable(note) else note)
    return Trajectory(ts, xs, us, lo, up, e, zs), times, notes
