"""Comparison studies: methods × seeds × sweep points on one task, through one loop and one row schema.

Each run draws, from its seed, an initial state x0 in the central half of S (a tube needs room
around x0: d_S > 0) and a disturbance realisation (seeded random, ‖w‖∞ ≤ ``bound``); the
realisation is a function of the seed only (its shape) times the bound, so at a given seed every
method, every control period and every input bound sees the same w(t). Optionally model mismatch
is applied to the *plant* (a gain error in g and an unmodelled drift), which no method is told.

Every method runs through :func:`stt_sym.sim.simulate.simulate` on the sampled-data path (ZOH at the
control period, the same plant integration and output grid for all); the ``-ideal`` STT tokens are
the one exception, simulated in continuous time and labelled so. Every method sees the same input
box |u_i| ≤ u_max (:func:`stt_sym.study.methods.make_method`). Runs are independent and deterministic
given their task, so a local process pool and a Dask cluster give identical rows (timings aside).

Success rates come with 95 % Wilson score intervals (:func:`wilson_interval`); efforts are divided
by the per-x0 lower bound L*²/t_c (``stt_sym.plan.bounds.effort_lower_bound``) and reported beside
∫‖w‖² of the realisation.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import casadi as ca
import numpy as np

from stt_sym.errors import SpecError
from stt_sym.plan.bounds import effort_lower_bound
from stt_sym.sim.batch import simulate_batch
from stt_sym.sim.simulate import simulate
from stt_sym.study import plotting
from stt_sym.study.methods import Method, make_method, method_info
from stt_sym.study.report import ROW_COLUMNS, SUMMARY_COLUMNS, TIMING_FIELDS, Row, write_json, write_table
from stt_sym.task.checks import BOUND, PERIOD, U_MAX, check_bound, check_period, check_u_max
from stt_sym.task.disturbances import disturbance_for
from stt_sym.task.spec import DisturbanceSettings, Spec
from stt_sym.task.systems import ControlAffineSystem, system_for
from stt_sym.verify.certify import certify as certify_tube

__all__ = [
    "DEFAULT_METHODS",
    "SWEEP_KEYS",
    "TIMING_FIELDS",
    "RunTask",
    "StudyResult",
    "make_row",
    "make_tasks",
    "mismatched_plant",
    "parse_sweep",
    "run_batch",
    "run_method",
    "run_study",
    "run_task",
    "run_unit",
    "seeded_spec",
    "summarise",
    "task_spec",
    "wilson_interval",
    "write_study",
]

#: The methods of ``stt-sym compare`` by default.
DEFAULT_METHODS = ("stt-smooth", "stt-closed-form", "stt-circumvent", "mpc", "cbf-qp")
#: Keys ``--sweep`` accepts, and what each value must be.
SWEEP_KEYS = {"period": PERIOD.expected, "bound": BOUND.expected, "u_max": U_MAX.expected}
#: z of the two-sided 95 % normal quantile, Φ⁻¹(0.975).
Z95 = 1.959963984540054
#: Relative tolerance of "at the bound" when counting saturated ticks: the optimisers' own
#: tolerance (1e-6) on a hard bound; a clipped input is exactly at the bound.
_SATURATION_RTOL = 1e-6


def wilson_interval(successes: int, runs: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion k/n (95 % by default).

    (p̂ + z²/2n ± z √(p̂(1 - p̂)/n + z²/4n²)) / (1 + z²/n): unlike p̂ ± z √(p̂(1-p̂)/n) it is never
    empty at k = 0 or k = n and stays inside [0, 1].
    """
    if runs <= 0:
        return (0.0, 1.0)
    p = successes / runs
    d = 1 + z * z / runs
    centre = (p + z * z / (2 * runs)) / d
    half = z * math.sqrt(p * (1 - p) / runs + z * z / (4 * runs * runs)) / d
    # At k = 0 (k = n) the lower (upper) end is exactly 0 (1); the subtraction would leave rounding.
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == runs else min(1.0, centre + half)
    return lo, hi


#: The validator of each sweep key.
_QUANTITY = {"period": PERIOD, "bound": BOUND, "u_max": U_MAX}


def _sweep_value(key: str, text: str, item: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise SpecError(f"--sweep {item}: {text!r} is not a number; expected {SWEEP_KEYS[key]}") from None
    if not _QUANTITY[key].valid(v):
        raise SpecError(f"--sweep {item}: {key}={text}; expected {SWEEP_KEYS[key]}")
    return v


def parse_sweep(items: Sequence[str]) -> dict[str, tuple[float, ...]]:
    """``["period=0.01,0.02", "u_max=inf,3"]`` → {"period": (0.01, 0.02), "u_max": (inf, 3.0)}.

    Each key at most once; values in the given order, duplicates refused.
    """
    out: dict[str, tuple[float, ...]] = {}
    for item in items:
        key, sep, values = item.partition("=")
        key = key.strip().replace("-", "_")
        if not sep:
            raise SpecError(
                f"--sweep {item!r}: expected KEY=v1,v2,... with KEY one of {', '.join(SWEEP_KEYS)}"
            )
        if key not in SWEEP_KEYS:
            raise SpecError(f"--sweep {item}: unknown key {key!r}; expected one of {', '.join(SWEEP_KEYS)}")
        if key in out:
            raise SpecError(f"--sweep {item}: {key} is swept twice; expected each key once")
        texts = [v.strip() for v in values.split(",") if v.strip()]
        if not texts:
            raise SpecError(f"--sweep {item}: no values; expected {key}=v1,v2,...")
        vals = tuple(_sweep_value(key, v, item) for v in texts)
        if len(set(vals)) != len(vals):
            raise SpecError(f"--sweep {item}: repeated value; expected distinct values")
        out[key] = vals
    return out


@dataclass(frozen=True)
class RunTask:
    """One simulation: a method on the task from a seeded x0 and disturbance, at one sweep point."""

    spec: Spec
    method: str
    seed: int
    bound: float = 0.0
    gain_error: float = 0.0
    drift: float = 0.0
    period: float = 0.02
    u_max: float = math.inf
    settings: tuple[tuple[str, object], ...] = ()


@dataclass(frozen=True)
class RunOutput:
    """A run's row and its plane trajectory every 0.5 s (for the figures only)."""

    row: Row
    xy: tuple[tuple[float, float], ...]


def mismatched_plant(system: ControlAffineSystem, gain_error: float, drift: float) -> ControlAffineSystem:
    """The plant with g scaled by (1 + gain_error) and an unmodelled drift ``drift``·sin(x) added."""
    if gain_error == 0 and drift == 0:
        return system
    return dataclasses.replace(
        system,
        name=f"{system.name}+mismatch",
        f=lambda x: system.f(x) + drift * ca.sin(x),
        g=lambda x: (1 + gain_error) * system.g(x),
    )


def seeded_spec(spec: Spec, seed: int, bound: float) -> Spec:
    """The task of one seed: x0 uniform in the central half of S (a tube needs room around x0)
    and a seeded random disturbance with ‖w‖∞ ≤ ``bound`` (none when 0). The one draw every study,
    tuning search and test uses."""
    rng = np.random.default_rng(seed)
    lo, hi = spec.initial.lo_array, spec.initial.hi_array
    c, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    x0 = c + rng.uniform(-0.5, 0.5, size=spec.n) * half
    dist = DisturbanceSettings(kind="random", bound=bound, seed=seed) if bound > 0 else DisturbanceSettings()
    return dataclasses.replace(spec, x0=tuple(x0.tolist()), disturbance=dist)


def task_spec(task: RunTask) -> Spec:
    """The task's spec with the seed's x0 and disturbance."""
    return seeded_spec(task.spec, task.seed, task.bound)


@lru_cache(maxsize=256)
def _effort_bound(spec: Spec, gain_error: float, drift: float) -> tuple[float | None, str | None]:
    """(L*²/t_c, None) for the run's x0 and plant, or (None, why not)."""
    plant = mismatched_plant(system_for(spec), gain_error, drift)
    b = effort_lower_bound(spec, system=plant)
    if not b.valid:
        return None, f"effort bound: {b.reason}"
    return float(b.effort), None


def _w_energy(spec: Spec, t: np.ndarray) -> float:
    """∫_0^{t_c} ‖w‖² dt of the spec's disturbance realisation on the output grid ``t``."""
    if spec.disturbance.kind == "none":
        return 0.0
    m = t <= spec.t_c + 1e-12
    w = disturbance_for(spec.disturbance, spec.n)(t[m])
    return float(np.trapezoid(np.sum(w**2, axis=1), t[m]))


def _decision_times(method: Method, result) -> tuple[int, float | None, float | None]:
    """(count, median µs, p99 µs) of compute per decision: one law evaluation, QP or NLP solve."""
    records = list(method.decisions)
    if records:
        dec = np.array([d.compute_s for d in records]) * 1e6
        return len(records), float(np.median(dec)), float(np.percentile(dec, 99))
    st = result.metrics.step_time_us
    return int(result.trajectory.t.size), st["median"], st["p99"]


def _inner(method):
    """The controller behind the wrappers (:class:`~stt_sym.study.methods.Saturated`, adapters)."""
    while True:
        nxt = getattr(method, "method", None) or getattr(method, "controller", None)
        if nxt is None:
            return method
        method = nxt


def make_row(
    spec: Spec,
    token: str,
    method: Method,
    result,
    *,
    period: float,
    u_max: float,
    case: str = "",
    seed: int | None = None,
    gain_error: float = 0.0,
    drift: float = 0.0,
    wall_time_s: float | None = None,
    certified: bool | None = None,
) -> Row:
    """The :class:`~stt_sym.study.report.Row` of a finished run of ``method`` (token ``token``)."""
    m = result.metrics
    info = method_info(token)
    n_dec, dec_med, dec_p99 = _decision_times(method, result)
    bound_value, bound_note = _effort_bound(spec, float(gain_error), float(drift))
    tr = result.trajectory
    if math.isfinite(u_max) and tr.u.shape[0] > 1:
        at_bound = np.max(np.abs(tr.u[:-1]), axis=1) >= u_max * (1 - _SATURATION_RTOL)
        saturated = float(np.mean(at_bound))
    else:
        saturated = 0.0
    notes = list(result.notes) + ([bound_note] if bound_note else [])
    settings = method.settings
    settings = dataclasses.asdict(settings) if dataclasses.is_dataclass(settings) else dict(settings or {})
    ratio = m.effort_l2 / bound_value if bound_value and math.isfinite(m.effort_l2) else None
    held = getattr(_inner(method), "sampled_certificate", None)
    return Row(
        method=token,
        label=method.name,
        case=case,
        seed=seed,
        x0=tuple(float(v) for v in spec.x0),
        control_period_s=0.0 if info.continuous else float(period),
        bound=float(spec.disturbance.bound),
        u_max=float(u_max),
        gain_error=float(gain_error),
        drift=float(drift),
        disturbance=dataclasses.asdict(spec.disturbance),
        satisfied=m.satisfied,
        reached=m.reached,
        reach_time=m.reach_time,
        stayed=m.stayed,
        collided=m.collided,
        between_samples=m.between_samples,
        min_clearance=m.min_clearance,
        max_abs_e=m.max_abs_e,
        inside_tube=m.inside_tube,
        deadlock=bool(getattr(_inner(method), "deadlocked", False)),
        late=bool(m.reached is False or (m.reach_time is not None and m.reach_time > spec.t_c)),
        effort_l2=m.effort_l2,
        effort_bound=bound_value,
        effort_ratio=ratio,
        w_energy=_w_energy(spec, tr.t),
        peak_u=m.peak_u,
        saturated_fraction=saturated,
        decisions=n_dec,
        decision_time_median_us=dec_med,
        decision_time_p99_us=dec_p99,
        wall_time_s=result.wall_time_s if wall_time_s is None else wall_time_s,
        certified=certified,
        held_certificate=None if held is None or info.continuous else held.status,
        settings=settings,
        notes=tuple(notes),
    )


def run_method(
    spec: Spec,
    token: str,
    *,
    period: float = 0.02,
    u_max: float = math.inf,
    plant: ControlAffineSystem | None = None,
    settings: dict | None = None,
    case: str = "",
    seed: int | None = None,
    gain_error: float = 0.0,
    drift: float = 0.0,
    certify: bool = False,
    progress: Callable | None = None,
):
    """Make method ``token`` and run it on ``spec`` (x0 and disturbance as given) in the one loop.

    Returns (method, SimulationResult, Row). Sampled-data ZOH at ``period`` for every method but
    the ``-ideal`` ones (continuous time, output every ``period``).
    """

    info = method_info(token)
    t0 = time.perf_counter()
    method = make_method(
        token,
        spec,
        w_max=spec.disturbance.bound,
        period=period,
        u_max=u_max,
        settings_overrides=settings,
    )
    result = simulate(spec, method, system=plant, sampled=not info.continuous, dt=period, progress=progress)
    cert = None
    if certify:
        tube = getattr(_inner(method), "tube", None)
        if tube is not None:
            # A tube certified while it was synthesised (kind "optimal") carries its certificate.
            cert = (getattr(tube, "certificate", None) or certify_tube(tube)).certified
            # A sampled row is certified only when the held loop is too (the law's certificate).
            held = getattr(_inner(method), "sampled_certificate", None)
            if held is not None and not info.continuous:
                cert = cert and held.certified
    row = make_row(
        spec,
        token,
        method,
        result,
        period=period,
        u_max=u_max,
        case=case,
        seed=seed,
        gain_error=gain_error,
        drift=drift,
        wall_time_s=time.perf_counter() - t0,
        certified=cert,
    )
    return method, result, row


def run_task(task: RunTask) -> RunOutput:
    """Run one task (picklable in and out, for process pools and Dask)."""
    spec = task_spec(task)
    nominal = system_for(spec)
    plant = mismatched_plant(nominal, task.gain_error, task.drift)
    _method, result, row = run_method(
        spec,
        task.method,
        period=task.period,
        u_max=task.u_max,
        plant=None if plant is nominal else plant,
        settings=dict(task.settings),
        case=_case(task),
        seed=task.seed,
        gain_error=task.gain_error,
        drift=task.drift,
    )
    every = max(1, round(0.5 / task.period))
    xy = tuple(map(tuple, result.trajectory.x[::every, :2].tolist()))
    return RunOutput(row, xy)


def run_batch(tasks: Sequence[RunTask]) -> list[RunOutput]:
    """Run tasks of one sampled method and sweep point in lock step (:mod:`stt_sym.sim.batch`).

    The rows are those :func:`run_task` gives, task by task (timings aside); ``wall_time_s`` is
    the batch's wall time shared equally.
    """

    t0 = time.perf_counter()
    task = tasks[0]
    specs = [task_spec(t) for t in tasks]
    plants = []
    for spec in specs:
        nominal = system_for(spec)
        plant = mismatched_plant(nominal, task.gain_error, task.drift)
        plants.append(None if plant is nominal else plant)
    methods = [
        make_method(
            task.method,
            spec,
            w_max=spec.disturbance.bound,
            period=task.period,
            u_max=task.u_max,
            settings_overrides=dict(task.settings),
        )
        for spec in specs
    ]
    results = simulate_batch(specs, methods, dt=task.period, systems=plants)
    share = (time.perf_counter() - t0) / len(tasks)
    every = max(1, round(0.5 / task.period))
    return [
        RunOutput(
            make_row(
                spec,
                t.method,
                m,
                r,
                period=t.period,
                u_max=t.u_max,
                case=_case(t),
                seed=t.seed,
                gain_error=t.gain_error,
                drift=t.drift,
                wall_time_s=share,
            ),
            tuple(map(tuple, r.trajectory.x[::every, :2].tolist())),
        )
        for t, spec, m, r in zip(tasks, specs, methods, results)
    ]


def run_unit(tasks: Sequence[RunTask]) -> list[RunOutput]:
    """A unit of work of :func:`run_study`: one task, or the seeds of a sweep point for every
    sampled method, each method's runs in lock step (outputs in the unit's order).

    Running a seed's methods in one process lets them share the task's plan (one route for all,
    :func:`stt_sym.synthesis.routes.plan_for` is memoised per process).
    """
    if len(tasks) == 1:
        return [run_task(tasks[0])]
    groups: dict[tuple, list[int]] = {}
    for i, t in enumerate(tasks):
        groups.setdefault((t.method, t.settings), []).append(i)
    out: list[RunOutput | None] = [None] * len(tasks)
    for idx in groups.values():
        part = [tasks[i] for i in idx]
        res = run_batch(part) if len(part) > 1 else [run_task(part[0])]
        for i, o in zip(idx, res):
            out[i] = o
    return out


def _units(tasks: Sequence[RunTask], batch: int) -> list[list[int]]:
    """Task indices grouped into units: the sampled tasks of one sweep point (every method), in
    chunks of at most ``batch`` seeds; continuous-time tasks alone. Deterministic (same units
    everywhere).

    Each group's last chunk is cut into pieces of ``batch // 5``: a pool runs the longest units
    first, so the small pieces come last and the workers finish together.
    """
    units: list[list[int]] = []
    open_: dict[tuple, list[int]] = {}
    for i, t in enumerate(tasks):
        if batch <= 1 or method_info(t.method).continuous:
            units.append([i])
            continue
        key = (t.spec, t.period, t.bound, t.u_max, t.gain_error, t.drift)
        cur = open_.get(key)
        if cur is None or len({tasks[j].seed for j in cur} | {t.seed}) > batch:
            cur = []
            open_[key] = cur
            units.append(cur)
        cur.append(i)
    piece = max(1, batch // 5)
    last = {id(u) for u in open_.values()}
    out: list[list[int]] = []
    for u in units:
        if id(u) not in last:
            out.append(u)
            continue
        seeds = sorted({tasks[j].seed for j in u})
        for j in range(0, len(seeds), piece):
            keep = set(seeds[j : j + piece])
            out.append([k for k in u if tasks[k].seed in keep])
    return out


def _case(task: RunTask) -> str:
    parts = [f"period={task.period:g}", f"bound={task.bound:g}", f"u_max={task.u_max:g}"]
    if task.gain_error or task.drift:
        parts += [f"gain_error={task.gain_error:g}", f"drift={task.drift:g}"]
    return " ".join(parts)


def make_tasks(
    spec: Spec,
    methods: Sequence[str],
    runs: int,
    *,
    period: float = 0.02,
    bound: float = 0.0,
    u_max: float = math.inf,
    sweep: dict[str, Sequence[float]] | None = None,
    gain_error: float = 0.0,
    drift: float = 0.0,
    seed0: int = 0,
    settings: dict[str, dict] | None = None,
) -> list[RunTask]:
    """Every (sweep point, seed, method) task; ``sweep`` values replace the scalar of their key.

    ``settings`` maps a method token to its settings overrides. Bad input: one-line SpecError.
    """
    for m in methods:
        method_info(m)  # unknown token: one line listing the tokens
    if runs < 1:
        raise SpecError(f"--runs={runs}: expected at least 1")
    check_period(period, "--period")
    check_bound(bound, "--bound", t_end=spec.t_end)
    check_u_max(u_max, "--u-max")
    for name, v in (("--gain-error", gain_error), ("--drift", drift)):
        if not math.isfinite(v) or v < 0 or (name == "--gain-error" and v >= 1):
            raise SpecError(
                f"{name}={v!r}: expected a finite value >= 0" + (" and < 1" if name == "--gain-error" else "")
            )
    sweep = dict(sweep or {})
    periods = tuple(sweep.get("period", (period,)))
    bounds = tuple(sweep.get("bound", (bound,)))
    for b in bounds:  # the upper limit depends on the task's horizon
        check_bound(b, "--sweep bound" if "bound" in sweep else "--bound", t_end=spec.t_end)
    u_maxes = tuple(sweep.get("u_max", (u_max,)))
    settings = settings or {}
    return [
        RunTask(
            spec,
            m,
            seed0 + i,
            bound=float(b),
            gain_error=gain_error,
            drift=drift,
            period=float(h),
            u_max=float(um),
            settings=tuple(sorted(settings.get(m, {}).items())),
        )
        for h, b, um in itertools.product(periods, bounds, u_maxes)
        for i in range(runs)
        for m in methods
    ]


@dataclass
class StudyResult:
    """Rows in task order, the figures' plane trajectories, total wall time and where it ran."""

    rows: list[Row]
    xy: list[tuple]
    wall_time_s: float
    executor: str

    def summary(self) -> list[dict]:
        return summarise(self.rows)


def run_study(
    tasks: Sequence[RunTask],
    *,
    workers: int = 2,
    dask_address: str | None = None,
    batch: int = 25,
    progress: Callable[[int, int], None] | None = None,
) -> StudyResult:
    """Run every task on a local process pool (default), serially, or on an existing Dask cluster.

    Tasks of a sampled method that differ only in their seed run in lock step, ``batch`` at a
    time (1: every task alone); the rows are the same either way.
    Work is handed out in units (:func:`_units`), the same on every executor.
    """
    t0 = time.perf_counter()
    units = _units(tasks, batch)
    unit_tasks = [[tasks[i] for i in u] for u in units]
    outs: list[RunOutput | None] = [None] * len(tasks)
    done_count = 0

    def collect(u: list[int], res: list[RunOutput]) -> None:
        nonlocal done_count
        for i, o in zip(u, res):
            outs[i] = o
        done_count += len(u)
        if progress:
            progress(done_count, len(tasks))

    if dask_address:
        from distributed import Client, as_completed

        with Client(dask_address) as client:
            futures = client.map(run_unit, unit_tasks, pure=False)
            index = {f.key: k for k, f in enumerate(futures)}
            for fut in as_completed(futures):
                collect(units[index[fut.key]], fut.result())
        executor = f"dask ({dask_address})"
    elif workers <= 1:
        for u, ts in zip(units, unit_tasks):
            collect(u, run_unit(ts))
        executor = "serial"
    else:
        # Longest units first: a batch of STT runs or an MPC run should not start last.
        order = sorted(range(len(units)), key=lambda k: -len(units[k]))
        with ProcessPoolExecutor(max_workers=workers) as pool:
            for k, res in zip(order, pool.map(run_unit, [unit_tasks[k] for k in order], chunksize=1)):
                collect(units[k], res)
        executor = f"process pool ({workers} workers)"
    done = [o for o in outs if o is not None]
    return StudyResult([o.row for o in done], [o.xy for o in done], time.perf_counter() - t0, executor)


def _median(values) -> float | None:
    v = np.array([x for x in values if x is not None and np.isfinite(x)], dtype=float)
    return float(np.median(v)) if v.size else None


def _p90(values) -> float | None:
    v = np.array([x for x in values if x is not None and np.isfinite(x)], dtype=float)
    return float(np.percentile(v, 90)) if v.size else None


def summarise(rows: Sequence[Row]) -> list[dict]:
    """One line per method and sweep point: success with its 95 % Wilson interval, failures,
    effort (and ÷ L*²/t_c), ∫‖w‖², saturation, clearance and compute per decision."""
    groups: dict[tuple, list[Row]] = {}
    for r in rows:
        key = (r.method, r.control_period_s, r.bound, r.u_max, r.gain_error, r.drift)
        groups.setdefault(key, []).append(r)
    out = []
    for (method, period, bound, u_max, ge, dr), rs in groups.items():
        k = sum(r.satisfied for r in rs)
        lo, hi = wilson_interval(k, len(rs))
        reach = [r.reach_time for r in rs if r.reach_time is not None]
        dec_med = [r.decision_time_median_us for r in rs if r.decision_time_median_us is not None]
        dec_p99 = [r.decision_time_p99_us for r in rs if r.decision_time_p99_us is not None]
        out.append(
            {
                "method": method,
                "label": rs[0].label,
                "control_period_s": period,
                "bound": bound,
                "u_max": u_max,
                "gain_error": ge,
                "drift": dr,
                "runs": len(rs),
                "successes": k,
                "success_rate": k / len(rs),
                "wilson_lo": lo,
                "wilson_hi": hi,
                "collisions": sum(r.collided for r in rs),
                # Sampled STT rows: how many runs' held loop (law, κ, h, w̄) was certified.
                "held_certified": (
                    sum(r.held_certificate == "certified" for r in rs)
                    if any(r.held_certificate is not None for r in rs)
                    else None
                ),
                "undecided": sum(r.between_samples == "undecided" for r in rs),
                "deadlocks": sum(r.deadlock for r in rs),
                "late_or_missed": sum(r.late for r in rs),
                "effort_median": _median(r.effort_l2 for r in rs),
                "effort_p90": _p90(r.effort_l2 for r in rs),
                "effort_ratio_median": _median(r.effort_ratio for r in rs),
                "w_energy_median": _median(r.w_energy for r in rs),
                "peak_u_mean": float(np.mean([r.peak_u for r in rs if np.isfinite(r.peak_u)] or [np.inf])),
                "saturated_fraction_mean": float(np.mean([r.saturated_fraction for r in rs])),
                "min_clearance_min": min(r.min_clearance for r in rs),
                "reach_time_mean": float(np.mean(reach)) if reach else None,
                "decision_time_median_us": float(np.median(dec_med)) if dec_med else None,
                "decision_time_p99_us": float(np.percentile(dec_p99, 99)) if dec_p99 else None,
                "wall_time_per_run_s": float(np.mean([r.wall_time_s for r in rs])),
            }
        )
    return out


def write_study(study: StudyResult, folder, spec: Spec | None = None) -> list[str]:
    """results.{md,csv,json}, summary.{md,csv,json}, study.json and the figures into ``folder``."""

    folder = Path(folder)
    summary = summarise(study.rows)
    written = write_table(study.rows, folder, "results", ROW_COLUMNS)
    written += write_table(summary, folder, "summary", SUMMARY_COLUMNS)
    write_json(
        folder / "study.json",
        {
            "executor": study.executor,
            "wall_time_s": study.wall_time_s,
            "runs": len(study.rows),
            "wall_time_per_method_s": {
                m: sum(r.wall_time_s for r in study.rows if r.method == m)
                for m in dict.fromkeys(r.method for r in study.rows)
            },
        },
    )
    written.append(folder / "study.json")
    written += write_figures(study, summary, spec, folder)
    return [p.name for p in written]


def write_figures(study: StudyResult, summary: list[dict], spec: Spec | None, folder: Path) -> list[Path]:
    """Trajectories (first seed and sweep point); success vs w̄ per control period with Wilson
    intervals (one panel per u_max); effort ÷ L*²/t_c against success (Pareto); compute per decision."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = study.rows
    methods = list(dict.fromkeys(r.method for r in rows))
    color = {m: plotting.COLORS[k % len(plotting.COLORS)] for k, m in enumerate(methods)}
    periods = sorted({r.control_period_s for r in rows})
    marker = {h: "osD^v<>"[k % 7] for k, h in enumerate(periods)}
    style = {h: ("-", "--", "-.", ":")[k % 4] for k, h in enumerate(periods)}
    written = []

    fig, ax = plt.subplots(figsize=(7, 5.2), constrained_layout=True)
    if spec is not None:
        plotting.draw_sets(ax, spec)
    r0 = rows[0]
    first = [(r, xy) for r, xy in zip(rows, study.xy) if r.case == r0.case and r.seed == r0.seed]
    for k, (r, xy) in enumerate(first):
        xy = np.array(xy)
        ax.plot(
            xy[:, 0], xy[:, 1], color=color[r.method], lw=1.3, label=r.label, ls=("-", "--", "-.", ":")[k % 4]
        )
    ax.legend(fontsize=8, loc="upper left")
    ax.set_title(f"trajectories of every method (seed {r0.seed}, {r0.case})")
    plotting.save(fig, folder / "trajectories")
    written.append(folder / "trajectories.png")

    u_maxes = sorted({s["u_max"] for s in summary})
    fig, axes = plt.subplots(
        1, len(u_maxes), figsize=(5.5 * len(u_maxes), 4.2), squeeze=False, constrained_layout=True
    )
    for ax, um in zip(axes[0], u_maxes):
        for m in methods:
            for h in periods:
                pts = sorted(
                    (s["bound"], s["success_rate"], s["wilson_lo"], s["wilson_hi"])
                    for s in summary
                    if s["method"] == m and s["control_period_s"] == h and s["u_max"] == um
                )
                if not pts:
                    continue
                b, p, lo, hi = map(np.array, zip(*pts))
                period = "continuous" if h == 0 else f"h={h:g} s"
                ax.errorbar(
                    b,
                    p,
                    yerr=[p - lo, hi - p],
                    color=color[m],
                    ls=style[h],
                    marker=marker[h],
                    capsize=3,
                    lw=1.1,
                    ms=4,
                    label=f"{m} ({period})",
                )
        ax.set_xlabel("disturbance bound w̄ = ‖w‖∞")
        ax.set_ylabel("success rate (95 % Wilson interval)")
        ax.set_ylim(-0.03, 1.03)
        ax.set_title(f"u_max = {um:g}")
        ax.grid(alpha=0.3)
    axes[0][-1].legend(fontsize=7, loc="best")
    plotting.save(fig, folder / "success_vs_bound")
    written.append(folder / "success_vs_bound.png")

    fig, ax = plt.subplots(figsize=(7, 4.8), constrained_layout=True)
    use_ratio = any(s["effort_ratio_median"] is not None for s in summary)
    key = "effort_ratio_median" if use_ratio else "effort_median"
    for s in summary:
        y = s[key]
        if y is None or not np.isfinite(y):
            continue
        ax.scatter(s["success_rate"], y, color=color[s["method"]], marker=marker[s["control_period_s"]], s=30)
    for m in methods:
        ax.scatter([], [], color=color[m], label=m)
    ax.set_yscale("log")
    ax.set_xlabel("success rate")
    ax.set_ylabel("median ∫‖u‖²dt ÷ L*²/t_c" if use_ratio else "median ∫‖u‖²dt")
    ax.set_title("effort against success, one point per method and sweep point")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    plotting.save(fig, folder / "pareto")
    written.append(folder / "pareto.png")

    fig, ax = plt.subplots(figsize=(max(6, 1.2 * len(methods) * len(periods)), 4.2), constrained_layout=True)
    data, labels = [], []
    for m in methods:
        for h in periods:
            v = [r.decision_time_median_us for r in rows if r.method == m and r.control_period_s == h]
            v = [x for x in v if x is not None and np.isfinite(x) and x > 0]
            if v:
                data.append(v)
                labels.append(f"{m}\n{'continuous' if h == 0 else f'h={h:g}'}")
    if data:
        ax.boxplot(data, tick_labels=labels)
    ax.set_yscale("log")
    ax.set_ylabel("compute per decision [µs] (median per run)")
    ax.set_title("compute per decision (MPC: per NLP solve; CBF-QP: per QP; STT: per law evaluation)")
    ax.tick_params(axis="x", labelsize=7)
    ax.grid(alpha=0.3, which="both")
    plotting.save(fig, folder / "compute_per_decision")
    written.append(folder / "compute_per_decision.png")
    return written
