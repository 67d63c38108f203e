"""The scenario matrix of ``stt-sym compare --matrix``: where each method wins.

Every method runs over a grid of scenario cells — disturbance class × control period × input box
u_max × declared gain range, at one disturbance bound — with the same seeds in every cell (so the
same x0, disturbance shape and plant gain factors). Per cell and method the table gives the task's
success with its 95 % Wilson interval, collisions, the median effort ÷ L*²/t_c, the smallest
clearance, the median compute per decision and how many runs kept the method's own guarantee;
the cell's best method is the one with the highest success, ties broken by the lower median
effort ÷ L*²/t_c (:func:`best_per_cell`). The default grid (:data:`DEFAULT_GRID`) is sized for the
default methods × 20 seeds on two cores.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Sequence
from pathlib import Path

from stt_sym.errors import SpecError
from stt_sym.study.plotting import COLORS, plot_matrix, save
from stt_sym.study.report import Column, Row, write_table
from stt_sym.study.stats import group_stats
from stt_sym.study.tasks import (
    DISTURBANCE_CLASSES,
    RunTask,
    check_disturbance,
    make_tasks,
    parse_gain_scale,
    parse_key_values,
    quantity_value,
)
from stt_sym.task.checks import BOUND, PERIOD, U_MAX
from stt_sym.task.spec import Spec

__all__ = [
    "DEFAULT_BOUND",
    "DEFAULT_GRID",
    "DEFAULT_RUNS",
    "GRID_KEYS",
    "MATRIX_COLUMNS",
    "ROBOT_GRID",
    "best_per_cell",
    "cell_label",
    "matrix_table",
    "matrix_tasks",
    "parse_grid",
    "write_matrix",
]

#: The default scenario grid: four disturbance classes (random, bias, bang-bang, push; gust and
#: worst by ``--grid``) × 50 Hz and 10 Hz × the input box |u_i| ≤ 1 × the declared gain range
#: [0.8, 1.25], at w̄ = 0.5: eight cells. Measured on the case study with the default methods (the
#: three detour tubes, the offset-free mpc and cbf-qp) × 20 seeds: 800 runs in 640 s of study
#: (10.7 min wall with start-up) on two mostly free cores, 0.80 s a run, as the 640 runs of four
#: methods before (8.2–9.1 min); much of it the per-seed design of the tubes under the box (one
#: per seed and rate: the disturbance classes share it, :func:`stt_sym.study.methods.design_key`)
#: and the offset-free MPC's solve at every 50 Hz call. Widen an axis with ``--grid`` (e.g.
#: ``u_max=inf,1``, ``gain_scale=1:1,0.8:1.25``).
DEFAULT_GRID: dict[str, tuple] = {
    "disturbance": ("random", "bias", "bang-bang", "push"),
    "period": (0.02, 0.1),
    "u_max": (1.0,),
    "gain_scale": ((0.8, 1.25),),
    "bound": (0.5,),
}
#: The default grid of a robot task (:mod:`stt_sym.task.robots`): the classes of time a robot run
#: takes × 10 Hz, the robot's own box (no study-wide u_max), its stated gain, at w̄ = 0.1.
ROBOT_GRID: dict[str, tuple] = {
    "disturbance": ("random", "bias", "gust", "bang-bang"),
    "period": (0.1,),
    "u_max": (math.inf,),
    "gain_scale": ((1.0, 1.0),),
    "bound": (0.1,),
}
#: The matrix's disturbance bound ‖w‖∞ ≤ w̄ (every cell) and seeds per cell by default.
DEFAULT_BOUND = 0.5
DEFAULT_RUNS = 20
#: Keys ``--grid`` accepts and what their values are.
GRID_KEYS = {
    "disturbance": f"one of {', '.join(DISTURBANCE_CLASSES)}",
    "period": PERIOD.expected,
    "u_max": U_MAX.expected,
    "gain_scale": "LO:HI with 0 < LO <= HI",
    "bound": BOUND.expected,
}


def _grid_value(key: str, text: str, item: str):
    if key == "disturbance":
        return check_disturbance(text, f"--grid {item}: disturbance")
    if key == "gain_scale":
        try:
            return parse_gain_scale(text.replace(":", ","))
        except SpecError:
            raise SpecError(
                f"--grid {item}: expected gain_scale=LO:HI,... with 0 < LO <= HI, finite, HI / LO <= 1e6"
            ) from None
    return quantity_value("--grid", key, text, item)


def parse_grid(items: Sequence[str], *, robot: bool = False) -> dict[str, tuple]:
    """The default grid (``robot``: :data:`ROBOT_GRID`) with the axes named in ``items``
    (``KEY=v1,v2,...``) replaced.

    ``gain_scale`` values are ``LO:HI``. Each key at most once, values distinct; bad input is a
    one-line :class:`SpecError`.
    """
    base = ROBOT_GRID if robot else DEFAULT_GRID
    return {**base, **parse_key_values(items, "--grid", GRID_KEYS, _grid_value)}


def _gain_text(g) -> str:
    return "nominal gain" if tuple(g) == (1.0, 1.0) else f"gain [{g[0]:g}, {g[1]:g}]"


def cell_label(kind: str, period: float, u_max: float, gain_scale, bound: float) -> str:
    """A cell's name: e.g. ``push w̄=0.5, 10 Hz, u_max=1, gain [0.7, 1.4]``."""
    return f"{kind} w̄={bound:g}, {1 / period:g} Hz, u_max={u_max:g}, {_gain_text(gain_scale)}"


def matrix_tasks(
    spec: Spec,
    methods: Sequence[str],
    runs: int,
    *,
    grid: dict[str, tuple] | None = None,
    seed0: int = 0,
    settings: dict[str, dict] | None = None,
) -> list[RunTask]:
    """Every (cell, seed, method) task of the grid (default :data:`DEFAULT_GRID`), the cell's name
    as the rows' ``case``."""
    grid = {**(ROBOT_GRID if spec.system.robot else DEFAULT_GRID), **(grid or {})}
    tasks: list[RunTask] = []
    for kind, h, um, g, b in itertools.product(
        grid["disturbance"], grid["period"], grid["u_max"], grid["gain_scale"], grid["bound"]
    ):
        cell = make_tasks(
            spec,
            methods,
            runs,
            period=h,
            bound=b,
            u_max=um,
            disturbance=kind,
            gain_scale=g,
            seed0=seed0,
            settings=settings,
        )
        label = cell_label(kind, h, um, g, b)
        tasks += [_with_case(t, label) for t in cell]
    return tasks


def _with_case(task: RunTask, case: str) -> RunTask:
    return dataclasses.replace(task, case=case)


def _cell_key(r: Row) -> tuple:
    return (
        r.case,
        r.disturbance.get("kind", "none"),
        r.control_period_s,
        r.u_max,
        tuple(r.gain_scale),
        r.bound,
    )


#: The matrix table: one line per cell and method.
MATRIX_COLUMNS = (
    Column("cell", "cell"),
    Column("label", "method"),
    Column("success", "task met"),
    Column("wilson_lo", "95% lo", "pct"),
    Column("wilson_hi", "95% hi", "pct"),
    Column("collisions", "collisions"),
    Column("effort_ratio_median", "effort ÷ L*²/t_c (median)"),
    Column("min_clearance_min", "min clearance"),
    Column("decision_time_median_us", "decision median [µs]"),
    Column("tick_cpu_median_us", "tick CPU median [µs]"),
    Column("guarantee_kept", "own guarantee kept"),
    Column("certificate_violations", "certificate violated"),
    Column("best", "best"),
)


def matrix_table(rows: Sequence[Row]) -> list[dict]:
    """One record per cell and method (cells and methods in the rows' order), the best method of
    each cell marked (:func:`best_per_cell`)."""
    groups: dict[tuple, dict[str, list[Row]]] = {}
    for r in rows:
        groups.setdefault(_cell_key(r), {}).setdefault(r.method, []).append(r)
    out = []
    for (cell, kind, period, u_max, gain, bound), by_method in groups.items():
        recs = []
        for method, rs in by_method.items():
            st = group_stats(rs)
            recs.append(
                {
                    "cell": cell,
                    "disturbance": kind,
                    "control_period_s": period,
                    "u_max": u_max,
                    "gain_scale": list(gain),
                    "bound": bound,
                    "method": method,
                    "label": rs[0].label,
                    **st,
                    "success": f"{st['successes']}/{st['runs']}",
                    "guarantee_kept": (
                        f"{st['guarantee_kept']}/{st['runs'] - st['errors']}" if st["guarantee"] else None
                    ),
                }
            )
        best = _best(recs)
        for rec in recs:
            rec["best"] = rec["method"] == best
        out += recs
    return out


def _best(recs: Sequence[dict]) -> str | None:
    """Highest success, then the lower median effort ÷ L*²/t_c; None when no run met the task."""
    if not recs or max(r["successes"] for r in recs) == 0:
        return None

    def rank(r):
        effort = r["effort_ratio_median"]
        return (-r["success_rate"], math.inf if effort is None else effort)

    return min(recs, key=rank)["method"]


def best_per_cell(table: Sequence[dict]) -> list[dict]:
    """One record per cell: its axes, the best method (None if no run met the task) and its success."""
    cells: dict[str, dict] = {}
    for rec in table:
        c = cells.setdefault(
            rec["cell"],
            {k: rec[k] for k in ("cell", "disturbance", "control_period_s", "u_max", "gain_scale", "bound")}
            | {"best": None, "success_rate": 0.0},
        )
        if rec["best"]:
            c["best"] = rec["method"]
            c["success_rate"] = rec["success_rate"]
            c["effort_ratio_median"] = rec["effort_ratio_median"]
    return list(cells.values())


def write_matrix(rows: Sequence[Row], folder) -> list[str]:
    """``matrix.{md,csv,json}`` (the table) and ``matrix.png`` (the best method per cell) in ``folder``."""
    folder = Path(folder)
    table = matrix_table(rows)
    written = write_table(table, folder, "matrix", MATRIX_COLUMNS)
    methods = list(dict.fromkeys(r.method for r in rows))
    colors = {m: COLORS[k % len(COLORS)] for k, m in enumerate(methods)}
    save(plot_matrix(best_per_cell(table), methods, colors=colors), folder / "matrix")
    written.append(folder / "matrix.png")
    return [str(p.relative_to(folder)) for p in written]
