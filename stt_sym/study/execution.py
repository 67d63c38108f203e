"""Running tasks: one task through the method registry and the one loop into its row
(:func:`run_task`; sampled tasks that share a grid in lock step, :func:`run_batch`), and a study's
tasks in units of work on a local process pool, serially or on a Dask cluster, with retries
(:func:`run_study`).

Every method runs through :func:`stt_sym.sim.simulate.simulate` on the sampled-data path (ZOH at the
control period, the same plant integration and output grid for all); the ``-ideal`` STT tokens are
the one exception, simulated in continuous time and labelled so. Every method sees the same input
box |u_i| ≤ u_max (:func:`stt_sym.study.methods.make_method`). Runs are independent and deterministic
given their task, so a local process pool and a Dask cluster give identical rows (timings aside).
"""

from __future__ import annotations

import dataclasses
import math
import multiprocessing
import os
import pickle
import signal
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from multiprocessing.connection import wait as wait_for

from stt_sym.errors import PlanError, SpecError
from stt_sym.sim.batch import simulate_batch
from stt_sym.sim.simulate import SimulationResult, simulate
from stt_sym.study.methods import Method, STTMethod, is_stt_token, make_method, method_info
from stt_sym.study.report import Row
from stt_sym.study.rows import RunOutput, error_row, make_row, plane_points, row_certified
from stt_sym.study.stats import summarise
from stt_sym.study.tasks import RunTask, design_info, task_model, task_plant, task_spec
from stt_sym.study.timing import mark_native, native_timed, time_native_stt, timed_row
from stt_sym.task.disturbances import robot_disturbance_of, worst_for
from stt_sym.task.spec import Spec
from stt_sym.task.systems import ControlAffineSystem

__all__ = [
    "ATTEMPTS",
    "StudyResult",
    "run_batch",
    "run_method",
    "run_one",
    "run_study",
    "run_task",
    "run_unit",
]


def _prepare(task: RunTask) -> tuple[Spec, ControlAffineSystem | None, Method, float]:
    """The task's spec, its plant, a fresh method, and the wall time its design took [s] (the
    synthesis or the solver build; near 0 where this process already made the same design)."""
    spec = task_spec(task)
    overrides = dict(task.settings)
    if spec.system.robot:  # the robot's model is its own (every design reads it from the spec)
        d0 = time.perf_counter()
        method = make_method(
            task.method, spec, system=None, settings_overrides=overrides, **design_info(task, spec)
        )
        return spec, None, method, time.perf_counter() - d0
    model = task_model(task, spec)
    plant = task_plant(task, spec, model)
    d0 = time.perf_counter()
    method = make_method(
        task.method, spec, system=model, settings_overrides=overrides, **design_info(task, spec)
    )
    return spec, plant, method, time.perf_counter() - d0


def _output(task: RunTask, spec: Spec, method: Method, result, wall: float, design_s: float) -> RunOutput:
    report = method.report()
    row = make_row(task, spec, result, report, wall_time_s=wall, certified=row_certified(task, report))
    row = dataclasses.replace(row, design_s=float(design_s))
    if task.native and is_stt_token(task.method) and native_timed(spec):  # the run's own synthesis
        row = timed_row(task, row, method.synthesis if isinstance(method, STTMethod) else None)
    xy = plane_points(result.trajectory, max(1, round(0.5 / task.period)))
    return RunOutput(row, xy, result if task.keep else None)


def run_one(task: RunTask, progress: Callable | None = None) -> tuple[Method, RunOutput]:
    """One task through the method registry (:func:`~stt_sym.study.methods.make_method`), the one
    loop (:func:`~stt_sym.sim.simulate.simulate`) and :func:`~stt_sym.study.rows.make_row`: the
    path of every row of a study run alone, of :func:`run_method` and of ``stt-sym run``.
    Returns the method as it ended the run (its report, its synthesis) and the output;
    ``progress(fraction)`` is called as the simulation advances."""
    t0 = time.perf_counter()
    spec, plant, method, design_s = _prepare(task)
    if spec.system.robot:
        result = _robot_run(task, spec, method, progress)
        return method, _output(task, spec, method, result, time.perf_counter() - t0, design_s)
    continuous = method_info(task.method).continuous
    # The worst case is each method's own: its push is made from the method (stt_sym.task.disturbances).
    dist = worst_for(method, spec) if spec.disturbance.kind == "worst" else None
    result = simulate(
        spec,
        method,
        system=plant,
        disturbance=dist,
        sampled=not continuous,
        dt=task.period,
        progress=progress,
    )
    return method, _output(task, spec, method, result, time.perf_counter() - t0, design_s)


def _robot_run(task: RunTask, spec: Spec, method: Method, progress: Callable | None):
    """A robot task's run (:func:`stt_sym.sim.robot.simulate_robot`): an STT method drives the
    robot's output loop through its input map (:class:`~stt_sym.control.robot.RobotController`),
    a baseline the robot's own inputs; both held at the task's period (an ``-ideal`` STT token in
    continuous time), under the same disturbance on every state (the state-feedback kinds: the
    push of :func:`~stt_sym.task.disturbances.robot_disturbance_of`, the same rule for all, or
    the method's own worst push), judged at the body."""
    from stt_sym.control.robot import RobotController
    from stt_sym.sim.robot import simulate_robot
    from stt_sym.task.task import as_task

    if spec.system.model == "double_integrator":  # the robot held at the study's period
        from stt_sym.synthesis.second_order import second_order_spec

        spec = second_order_spec(spec, task.period, None)
    robot_task = as_task(spec)
    if spec.system.model == "planar_arm":  # the plant's masses: the model's × the run's scale
        from stt_sym.study.tasks import mass_scale

        scale = mass_scale(task)
        if scale != 1.0:
            robot_task = dataclasses.replace(robot_task, robot=robot_task.robot.with_plant(scale))
    ctrl = method
    if isinstance(method, STTMethod):
        design = getattr(method, "second_order", None)  # the held design's own robot (its β, λ, w̄)
        ctrl = RobotController(method, robot_task.robot if design is None else design.robot)
    # push: one rule on the position for every method; worst: the method's own push on the state
    worst = spec.disturbance.kind == "worst"
    dist = worst_for(ctrl, spec, robot_task.robot.n) if worst else robot_disturbance_of(robot_task)
    if isinstance(method, STTMethod) and not method_info(task.method).continuous:
        return simulate_robot(robot_task, ctrl, disturbance=dist, progress=progress)
    return simulate_robot(robot_task, ctrl, disturbance=dist, dt=task.period, progress=progress)


def run_task(task: RunTask) -> RunOutput:
    """Run one task (picklable in and out, for process pools and Dask). A method that cannot be
    designed for the task (a :class:`PlanError`: no plan, no law that fits) gives its error row;
    the study goes on with the other methods."""
    try:
        return run_one(task)[1]
    except PlanError as exc:
        return _no_design(task, exc)


def _no_design(task: RunTask, exc: PlanError) -> RunOutput:
    return RunOutput(error_row(task, f"no design: {exc}"), ())


def run_batch(tasks: Sequence[RunTask]) -> list[RunOutput]:
    """Run sampled tasks that share a time grid in lock step (:mod:`stt_sym.sim.batch`).

    The rows are those :func:`run_task` gives, task by task (timings aside); ``wall_time_s`` is
    the batch's wall time shared equally.
    """
    if any(t.disturbance == "worst" or t.spec.system.robot for t in tasks):  # one by one
        return [run_task(t) for t in tasks]
    t0 = time.perf_counter()
    # Made method by method and seed by seed: the runs of one seed under several disturbance
    # classes (a scenario matrix) follow each other and share one design (methods.design_key).
    order = sorted(range(len(tasks)), key=lambda i: _design_order(tasks[i], i))
    prepared: list = [None] * len(tasks)
    out: list[RunOutput | None] = [None] * len(tasks)
    for i in order:
        try:
            prepared[i] = _prepare(tasks[i])
        except PlanError as exc:  # no design for this task: its error row (run_task)
            out[i] = _no_design(tasks[i], exc)
    ready = [i for i in range(len(tasks)) if prepared[i] is not None]
    if ready:
        specs, plants, methods = ([prepared[i][k] for i in ready] for k in range(3))
        results = simulate_batch(specs, methods, dt=tasks[0].period, systems=plants)
        share = (time.perf_counter() - t0) / len(ready)
        for i, r in zip(ready, results):
            spec, _, method, design_s = prepared[i]
            out[i] = _output(tasks[i], spec, method, r, share, design_s)
    return out


def _design_order(task: RunTask, i: int) -> tuple:
    return task.method, str(task.settings), -1 if task.seed is None else int(task.seed), i


def run_method(
    spec: Spec,
    token: str,
    *,
    period: float = 0.02,
    u_max: float = math.inf,
    settings: dict | None = None,
    case: str = "",
    certify: bool = False,
    progress: Callable | None = None,
):
    """Make method ``token`` and run it on ``spec`` (x0 and disturbance as given) in the one loop.

    Returns (method, SimulationResult, Row). Sampled-data ZOH at ``period`` for every method but
    the ``-ideal`` ones (continuous time, output every ``period``).
    """
    task = RunTask(
        spec,
        token,
        None,
        period=period,
        u_max=u_max,
        settings=tuple(sorted((settings or {}).items())),
        case=case,
        certify=certify,
        keep=True,
    )
    method, out = run_one(task, progress)
    return method, out.result, out.row


def run_unit(tasks: Sequence[RunTask]) -> list[RunOutput]:
    """A unit of work of :func:`run_study`: one task, or the seeds of a sweep point for every
    sampled method, each method's runs in lock step (outputs in the unit's order).

    Running a seed's methods in one process lets them share the task's plan (one route for all,
    :func:`stt_sym.synthesis.routes.plan_for` is memoised per process); the methods of one family
    (:class:`~stt_sym.study.methods.MethodInfo`) run in one lock step.
    """
    if len(tasks) == 1:
        return [run_task(tasks[0])]
    groups: dict[tuple, list[int]] = {}
    for i, t in enumerate(tasks):
        family = method_info(t.method).family  # the sampled STT variants advance together
        groups.setdefault((family,) if family else (t.method, t.settings), []).append(i)
    out: list[RunOutput | None] = [None] * len(tasks)
    for idx in groups.values():
        part = [tasks[i] for i in idx]
        res = run_batch(part) if len(part) > 1 else [run_task(part[0])]
        for i, o in zip(idx, res):
            out[i] = o
    return out


def _units(tasks: Sequence[RunTask], batch: int) -> list[list[int]]:
    """Task indices grouped into units: the sampled tasks of one sweep point (every method and
    disturbance class), in chunks of at most ``batch`` seeds; continuous-time tasks alone.
    Deterministic (same units everywhere).

    Each group's last chunk is cut into pieces of ``batch // 5``: a pool runs the longest units
    first, so the small pieces come last and the workers finish together.
    """
    units: list[list[int]] = []
    open_: dict[tuple, list[int]] = {}
    for i, t in enumerate(tasks):
        if batch <= 1 or method_info(t.method).continuous:
            units.append([i])
            continue
        # Not the disturbance class: the runs of a seed under every class share a unit (and so
        # its designs, which see the bound only).
        key = (t.spec, t.period, t.bound, t.u_max, t.gain_error, t.drift, t.gain_scale)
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


@dataclass
class StudyResult:
    """Rows in task order, the figures' plane trajectories, total wall time, where it ran and
    the whole results of the tasks that kept theirs (None for the others)."""

    rows: list[Row]
    xy: list[tuple]
    wall_time_s: float
    executor: str
    results: list[SimulationResult | None] = dataclasses.field(default_factory=list)

    def summary(self) -> list[dict]:
        return summarise(self.rows)


#: Attempts of a unit of work (one retry) before its tasks are run one by one, each as a unit
#: of its own with the same attempts; a task that fails on both of its own becomes an error row.
ATTEMPTS = 2


@dataclass(frozen=True)
class _Work:
    """Task indices run as one unit, and the attempts it has left."""

    indices: tuple[int, ...]
    tries: int = ATTEMPTS


def _one_line(exc: BaseException) -> str:
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    return f"{type(exc).__name__}: {lines[-1] if lines else 'no message'}"[:300]


def _died(code: int | None) -> str:
    """What became of a worker process that closed its pipe, from its exit code."""
    if code is not None and code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        return f"worker process killed by {name}"
    return f"worker process exited with code {code} before returning its unit"


def _worker_main(conn) -> None:
    """A pool process: run the units it is sent until told to stop (None) or its pipe closes.
    Ctrl-C is the parent's to handle (it stops the workers); a worker ignores it. A worker whose
    parent died (the study was killed) exits within a second instead of finishing its unit."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    parent = os.getppid()

    def orphaned() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=orphaned, daemon=True).start()
    while True:
        try:
            tasks = conn.recv()
        except (EOFError, OSError):
            return
        if tasks is None:
            return
        try:
            reply = ("ok", run_unit(tasks))
        except SpecError as exc:  # bad input (e.g. a method's settings): the study stops, exit 2
            reply = ("spec", str(exc))
        except Exception as exc:  # a failure of this unit: reported, retried by the parent
            reply = ("error", _one_line(exc))
        try:
            conn.send(reply)
        except Exception as exc:  # e.g. an output that does not pickle
            conn.send(("error", _one_line(exc)))


class _Retry:
    """The retry rule of :func:`run_study`: a failed unit is run again (in a fresh process on a
    pool); failing again, its tasks are run one by one, each with the same rule; a task that fails
    twice alone gives an error row. Retries go to the front of the queue."""

    def __init__(self, queue: deque, fail: Callable[[tuple[int, ...], str], None]):
        self.queue, self.fail = queue, fail

    def __call__(self, work: _Work, message: str) -> None:
        if work.tries > 1:
            self.queue.appendleft(_Work(work.indices, work.tries - 1))
        elif len(work.indices) > 1:
            self.queue.extendleft(_Work((i,)) for i in reversed(work.indices))
        else:
            self.fail(work.indices, f"{message} (failed on every attempt)")


def _run_serial(queue: deque, tasks, done: Callable, retry: _Retry) -> None:
    while queue:
        work = queue.popleft()
        try:
            res = run_unit([tasks[i] for i in work.indices])
        except SpecError:
            raise
        except Exception as exc:
            retry(work, _one_line(exc))
            continue
        done(work.indices, res)


def _run_pool(queue: deque, tasks, workers: int, done: Callable, retry: _Retry) -> None:
    """Units on ``workers`` processes of our own, one pipe each, so that a process that dies
    (SIGKILL, a segfault in a solver, the OOM killer) costs only the unit it was running: that
    unit is retried (:class:`_Retry`) and a fresh process takes the dead one's place (also the
    place of a process whose unit raised: its state is not trusted with the retry)."""
    ctx = multiprocessing.get_context()
    idle: list = []
    busy: dict = {}  # connection -> (process, work)
    procs: dict = {}  # connection -> process

    def spawn():
        parent, child = ctx.Pipe()
        proc = ctx.Process(target=_worker_main, args=(child,), daemon=True)
        proc.start()
        child.close()
        procs[parent] = proc
        return parent

    def retire(conn) -> None:
        proc = procs.pop(conn)
        conn.close()
        proc.join(timeout=5)

    def fill() -> None:
        while queue and len(busy) < workers:
            conn = idle.pop() if idle else spawn()
            work = queue.popleft()
            try:
                conn.send([tasks[i] for i in work.indices])
            except OSError:  # the idle process died in between: a fresh one takes the unit
                queue.appendleft(work)
                retire(conn)
                continue
            busy[conn] = (procs[conn], work)

    try:
        fill()
        while busy:
            for conn in wait_for(list(busy)):
                proc, work = busy.pop(conn)
                try:
                    kind, payload = conn.recv()
                except (EOFError, OSError):
                    proc.join(timeout=5)
                    message = _died(proc.exitcode)
                    retire(conn)
                    retry(work, message)
                    continue
                if kind == "spec":
                    raise SpecError(payload)
                if kind == "ok":
                    idle.append(conn)
                    done(work.indices, payload)
                else:  # it raised: the retry, too, gets a fresh process
                    try:
                        conn.send(None)
                    except OSError:
                        pass
                    retire(conn)
                    retry(work, payload)
            fill()
    finally:
        for conn in list(procs):
            try:
                conn.send(None)
            except OSError:
                pass
        for conn, proc in list(procs.items()):
            proc.join(timeout=2)
            if proc.is_alive():
                proc.kill()
                proc.join()
            conn.close()


def _run_dask(queue: deque, tasks, address: str, done: Callable, retry: _Retry) -> None:
    """Units on a Dask cluster: Dask's own ``retries=`` for the retry of a unit (and its
    scheduler for workers that die), then the same rule as the pool for what still fails."""
    from distributed import Client, as_completed

    with Client(address) as client:
        pending = as_completed()
        works: dict = {}

        def submit() -> None:
            while queue:
                work = queue.popleft()
                fut = client.submit(
                    run_unit, [tasks[i] for i in work.indices], pure=False, retries=work.tries - 1
                )
                works[fut.key] = work
                pending.add(fut)

        submit()
        for fut in pending:
            work = works.pop(fut.key)
            if fut.status == "finished":
                done(work.indices, fut.result())
                continue
            exc = fut.exception()
            if isinstance(exc, SpecError):
                raise SpecError(str(exc))
            retry(_Work(work.indices, 1), _one_line(exc))  # Dask used the unit's retries
            submit()


def _check_picklable(tasks: Sequence[RunTask]) -> None:
    """Worker processes receive their tasks pickled: a user's own system whose functions do not
    pickle (lambdas, closures) can only run in this process; one line says so."""
    seen = set()
    for t in tasks:
        if t.system is None or id(t.system) in seen:
            continue
        seen.add(id(t.system))
        try:
            pickle.dumps(t.system)
        except Exception as exc:  # pickling raises PicklingError, AttributeError or TypeError
            raise SpecError(
                f"system {t.system.name!r}: cannot be sent to worker processes ({type(exc).__name__}: its "
                "functions do not pickle); expected workers=1, or f and g defined at module level"
            ) from None


def run_study(
    tasks: Sequence[RunTask],
    *,
    workers: int = 2,
    dask_address: str | None = None,
    batch: int = 25,
    progress: Callable[[int, int], None] | None = None,
    finished: dict[int, RunOutput] | None = None,
    on_unit: Callable[[list[int], list[RunOutput]], None] | None = None,
    native: bool = False,
) -> StudyResult:
    """Run every task on a local process pool (default), serially, or on an existing Dask cluster.

    Tasks of a sampled method that differ only in their seed run in lock step, ``batch`` at a
    time (1: every task alone); the rows are the same either way.
    Work is handed out in units (:func:`_units`), the same on every executor.

    A unit that fails (its worker process dies, or it raises) is run once more, in a fresh
    process on the pool; failing again, its tasks are run one by one under the same rule, and a
    task that fails twice alone becomes an :func:`~stt_sym.study.rows.error_row` (status "error",
    the message): the study completes, and the other tasks of the unit keep their rows. A
    :class:`~stt_sym.errors.SpecError` (bad input) stops it. ``finished``: outputs by task index
    already at hand (a resumed study, :class:`~stt_sym.study.journal.StudyJournal`), not run
    again; ``on_unit(indices, outputs)`` is called as each unit completes (in the parent process).
    ``native``: time the generated C call of the STT rows
    (:func:`~stt_sym.study.timing.time_native_stt`).
    """
    t0 = time.perf_counter()
    if workers > 1 or dask_address:
        _check_picklable(tasks)
    if native:
        tasks = mark_native(tasks)
    outs: list[RunOutput | None] = [None] * len(tasks)
    for i, o in (finished or {}).items():
        outs[i] = o
    todo = [i for i in range(len(tasks)) if outs[i] is None]
    units = [tuple(todo[j] for j in u) for u in _units([tasks[i] for i in todo], batch)]
    done_count = len(tasks) - len(todo)
    if progress and done_count:
        progress(done_count, len(tasks))

    def collect(u: tuple[int, ...], res: list[RunOutput]) -> None:
        nonlocal done_count
        for i, o in zip(u, res):
            outs[i] = o
        done_count += len(u)
        if on_unit:
            on_unit(list(u), list(res))
        if progress:
            progress(done_count, len(tasks))

    def fail(u: tuple[int, ...], message: str) -> None:
        collect(u, [RunOutput(error_row(tasks[i], message), ()) for i in u])

    # Longest units first: a batch of STT runs or an MPC run should not start last.
    queue = deque(_Work(u) for u in sorted(units, key=len, reverse=True))
    retry = _Retry(queue, fail)
    if dask_address:
        _run_dask(queue, tasks, dask_address, collect, retry)
        executor = f"dask ({dask_address})"
    elif workers <= 1:
        _run_serial(queue, tasks, collect, retry)
        executor = "serial"
    else:
        _run_pool(queue, tasks, workers, collect, retry)
        executor = f"process pool ({workers} workers)"
    done = [o for o in outs if o is not None]
    rows = [o.row for o in done]
    if native:
        rows = time_native_stt([t for t, o in zip(tasks, outs) if o is not None], rows, workers=workers)
    return StudyResult(
        rows,
        [o.xy for o in done],
        time.perf_counter() - t0,
        executor,
        [o.result for o in done],
    )
