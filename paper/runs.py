"""Closed-loop runs shared by the figures and the table, computed once per invocation.

Every run goes through the method registry and the one loop (:func:`stt_sym.study.engine.run_method`):
every method sampled (ZOH) at :data:`paper.settings.PERIOD`, plus the STT variants in continuous
time as rows labelled "ideal (continuous time)" (the setting of the paper's theorem, and of the
figures).
"""

from __future__ import annotations

from paper.settings import BASELINES, PERIOD, STT_VARIANTS, Context
from stt_sym.study.engine import RunTask, run_method, time_native_stt


def _spec(ctx: Context, case: str):
    return ctx.case if case == "nominal" else ctx.disturbed(ctx.case)


def table_runs(ctx: Context, case: str = "nominal") -> list[tuple]:
    """[(method, SimulationResult, Row)]: sampled STT variants, baselines, then the ideal STT rows."""
    key = ("runs", case)
    if key not in ctx.cache:
        spec = _spec(ctx, case)
        runs = []
        for kind, mode in STT_VARIANTS:
            runs.append(_run(spec, f"stt-{kind}", mode, case))
        for token, settings in BASELINES:
            if token == "reference" and ctx.fast:
                settings = {**settings, "all_routes": False}  # fast: the planner's route only
            runs.append(run_method(spec, token, period=PERIOD, settings=settings, case=case))
        for kind, mode in STT_VARIANTS:
            runs.append(_run(spec, f"stt-{kind}-ideal", mode, case))
        if not ctx.fast:
            runs = _with_compiled_times(spec, runs)
        ctx.cache[key] = runs
    return ctx.cache[key]


def _with_compiled_times(spec, runs):
    """The STT rows with the time of their generated C call (the baselines' rows carry their
    solvers' own times already), so the table compares compiled code with compiled code."""
    tasks = [
        RunTask(spec, row.method, None, period=PERIOD, settings=tuple(sorted(_stt_settings(row).items())))
        for _m, _r, row in runs
    ]
    rows = time_native_stt(tasks, [row for _m, _r, row in runs])
    return [(m, r, row) for (m, r, _old), row in zip(runs, rows)]


def _stt_settings(row) -> dict:
    mode = row.settings.get("mode") if row.method.startswith("stt-") else None
    return {"mode": mode} if mode else {}


def _run(spec, token: str, mode: str | None, case: str):
    return run_method(
        spec, token, period=PERIOD, settings={"mode": mode} if mode else None, case=case, certify=True
    )


def stt_runs(ctx: Context, case: str = "nominal") -> dict[str, tuple]:
    """{tube label: (method, SimulationResult)} of the STT variants in continuous time (figures)."""
    return {
        method.tube.label: (method, result)
        for method, result, row in table_runs(ctx, case)
        if row.method.startswith("stt-") and row.control_period_s == 0
    }
