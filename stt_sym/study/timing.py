"""The compute of the generated C code of a study's STT rows: the C call of the law each ran, timed
once per method, settings, period and w̄ (:func:`time_native_stt`), by the worker that ran the
first task of each (:func:`mark_native`) or afterwards in the parent. A unicycle's row times the
robot's exported tick ((v, ω) from (x, y, θ), :func:`stt_sym.export.robot.robot_call_times_ns`), a
double integrator's its held design's (u from (q, q′) at the study's period); the planar arm has no
STT design at a period (a study gives its STT rows no design), so its rows are not timed."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from stt_sym.export.codegen import call_times_ns
from stt_sym.export.robot import robot_call_times_ns
from stt_sym.study.methods import is_stt_token, method_info
from stt_sym.study.report import Row
from stt_sym.study.tasks import RunTask, design_info, task_spec, task_synthesis
from stt_sym.synthesis.second_order import second_order_spec
from stt_sym.task.task import as_task

__all__ = ["mark_native", "native_timed", "time_native_stt", "timed_row"]

#: Loops × calls of the generated C code per STT method and sweep point of a study.
_NATIVE_LOOPS, _NATIVE_CALLS = 5, 200_000


def _native_point(syn):
    """(t, x, z) the C call is timed at: t_c / 2 (a detour is usually active), x inside the
    tube off its centre by a tenth of its width, z the tube state there."""
    tube = syn.tube
    t = 0.5 * syn.spec.t_c
    z = tube.integrate_z(np.array([0.0, t]))[-1] if tube.nz else np.zeros(0)
    lo, up = (np.asarray(a, dtype=float).ravel() for a in tube.bounds(t, z))
    return t, 0.5 * (lo + up) + 0.1 * (up - lo), z


def time_native_stt(tasks: Sequence[RunTask], rows: Sequence[Row], *, workers: int = 1) -> list[Row]:
    """``rows`` with the STT rows' ``compute_native_us``: the generated C call of the law each ran
    (:func:`stt_sym.export.codegen.call_times_ns`: ``stt_tick`` at the row's period, ``stt_control``
    for a continuous-time row), timed once per method, settings, period and w̄ of the study on the
    synthesis of its first task, in CPU time of the thread (median of 5 loops of 2·10⁵ calls).
    Not per run: the call's cost depends on the tube kind and law, not on the seed. Without a C
    compiler the rows say so in ``compute_native_what``."""
    groups = _native_groups(tasks, [r.status == "ok" for r in rows])
    if not groups:
        return list(rows)
    out = list(rows)
    todo = []
    for idx in groups.values():
        timed = next((out[k] for k in idx if tasks[k].native and out[k].compute_native_what), None)
        if timed is not None:  # timed by the worker that ran it, on that run's synthesis
            us, what = timed.compute_native_us, timed.compute_native_what
            for k in idx:
                out[k] = dataclasses.replace(out[k], compute_native_us=us, compute_native_what=what)
        elif not tasks[idx[0]].spec.system.robot:  # a robot's is timed by its worker only
            todo.append(idx)
    jobs = [_native_job(tasks[idx[0]]) for idx in todo]
    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:  # the compiler runs outside the GIL
        timed = list(pool.map(_time_native, jobs))
    for idx, (us, what) in zip(todo, timed):
        for k in idx:
            r = out[k]
            out[k] = dataclasses.replace(r, compute_native_us=us, compute_native_what=_clip_note(r, us, what))
    return out


def _native_groups(tasks: Sequence[RunTask], ok: Sequence[bool]) -> dict[tuple, list[int]]:
    """Task indices of the STT runs by (method, settings, period, w̄, design w̄, u_max): one C timing
    each."""
    groups: dict[tuple, list[int]] = {}
    for k, (t, good) in enumerate(zip(tasks, ok)):
        if good and is_stt_token(t.method) and native_timed(t.spec):
            groups.setdefault((t.method, t.settings, t.period, t.bound, t.w_max, t.u_max), []).append(k)
    return groups


def native_timed(spec) -> bool:
    """Whether an STT row of this task has its generated C timed: a plant of ẋ = f + g u + w, the
    unicycle or the double integrator (their robot export); not the planar arm (no held design)."""
    return not spec.system.robot or spec.system.model in ("unicycle", "double_integrator")


def mark_native(tasks: Sequence[RunTask]) -> list[RunTask]:
    """The tasks with the first of each group of :func:`_native_groups` marked ``native``: its
    worker times the generated C call on the synthesis it has just run (no second synthesis)."""
    out = list(tasks)
    for idx in _native_groups(tasks, [True] * len(tasks)).values():
        out[idx[0]] = dataclasses.replace(out[idx[0]], native=True)
    return out


def _native_job(task: RunTask, syn=None):
    """(synthesis, tick, t, x, z) of the C timing of an STT task's law: ``syn``, the synthesis
    the run was made from, or else the task's (memoised) synthesis."""
    if syn is None:
        syn = task_synthesis(task)
    tick = None if method_info(task.method).continuous else float(task.period)
    t, x, z = _native_point(syn)
    if task.spec.system.robot:  # the robot's tick, at its (seeded) initial state
        spec = task_spec(task)
        if spec.disturbance.kind in ("push", "worst"):  # the timed tick is the law's: w does not enter it
            spec = dataclasses.replace(spec, disturbance=dataclasses.replace(spec.disturbance, kind="none"))
        if spec.system.model == "double_integrator":  # the held design's robot (its β, λ at the period)
            spec = second_order_spec(spec, task.period, design_info(task, spec)["w_max"])
        robot_task = as_task(spec)
        return (syn, tick, t, np.asarray(robot_task.stated_spec.state0, dtype=float), z, robot_task)
    return (syn, tick, t, x, z, None)


def _time_native(job) -> tuple[float | None, str]:
    syn, tick, t, x, z, robot_task = job
    if robot_task is not None:
        try:
            ns = robot_call_times_ns(
                syn, robot_task, t, x, z, tick=tick is not None, loops=_NATIVE_LOOPS, calls=_NATIVE_CALLS
            )
        except (RuntimeError, OSError) as exc:
            return None, f"generated C: not timed ({str(exc).splitlines()[0][:120]})"
        call = "stt_control" if tick is None else f"stt_tick (h = {tick:g} s)"
        return float(np.median(ns)) / 1e3, f"generated C {call} of the robot, once per study point"
    # The timed call is the law's (stt_control / stt_tick): the exported plant's disturbance does
    # not enter it, and a disturbance of the state (push, worst) has no exported form.
    d = syn.spec.disturbance
    if d.kind != "none":
        quiet = dataclasses.replace(d, kind="none")
        syn = dataclasses.replace(syn, spec=dataclasses.replace(syn.spec, disturbance=quiet))
    try:
        ns = call_times_ns(syn, t, x, z, tick=tick, loops=_NATIVE_LOOPS, calls=_NATIVE_CALLS)
    except (RuntimeError, OSError) as exc:  # no compiler, or it failed: say so, no number
        return None, f"generated C: not timed ({str(exc).splitlines()[0][:120]})"
    call = "stt_control" if tick is None else f"stt_tick (h = {tick:g} s)"
    return float(np.median(ns)) / 1e3, f"generated C {call}, once per study point"


def _clip_note(row: Row, us: float | None, what: str) -> str:
    return what + (" (without the u_max clip)" if us is not None and math.isfinite(row.u_max) else "")


def timed_row(task: RunTask, row: Row, syn=None) -> Row:
    """``row`` with the compute of the generated C call of its law, timed on ``syn``, the synthesis
    the run was made from (None: the task's own)."""
    us, what = _time_native(_native_job(task, syn))
    return dataclasses.replace(row, compute_native_us=us, compute_native_what=_clip_note(row, us, what))
