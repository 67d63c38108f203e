"""One row schema for every closed-loop run, and one writer for Markdown, CSV and JSON.

The demo (``stt-sym demo``), the study (``stt-sym compare``) and the paper table (``python -m
paper``) all produce :class:`Row` records and write them with :func:`write_table`; summaries of a
study are plain dicts written by the same functions. A table is a selection of :class:`Column`
(key, header, format); JSON always holds every key of every record.

Conventions of the schema:

* ``control_period_s`` is the ZOH period every method is sampled at; ``0.0`` marks a run in
  continuous time (the "ideal" STT rows, labelled so);
* ``u_max`` is the componentwise input box |u_i| ≤ u_max applied to every method alike (``inf``:
  none; JSON writes non-finite numbers as ``null``);
* ``effort_l2`` = ∫_0^{t_c} ‖u‖² dt and ``w_energy`` = ∫_0^{t_c} ‖w‖² dt of the disturbance
  realisation, both on the output grid; ``effort_bound`` is the per-x0 lower bound L*²/t_c of the
  nominal task (None when no bound applies) and ``effort_ratio`` = ``effort_l2 / effort_bound``.
  Under a disturbance the bound is not a bound of the disturbed effort (w moves x too), which is
  why ``w_energy`` is reported beside it;
* ``saturated_fraction`` is the fraction of control ticks with some |u_i| at u_max;
* ``decision_time_median_us`` / ``_p99_us``: compute per decision as called from Python (the
  call the simulator makes: STT law evaluation, CBF-QP call, MPC re-solve with its retries);
  ``compute_native_us``: the median per decision of the same work in compiled code, as the
  compiled code itself measures it, and ``compute_native_what`` says what was timed (STT: the
  generated C ``stt_tick``, timed once per method and sweep point of a study; CBF-QP: OSQP's own
  update + solve time; MPC: fatrop's own ``time_total`` or IPOPT's ``t_wall_total``);
* ``status``: "ok", or "error" for a run whose unit of work failed twice (its worker process died
  or it raised); ``error`` holds the message and the outcome fields hold no result (False, NaN);
* ``satisfied`` is the task, one rule for every method: reached T by t_c, stayed, no collision
  (at the samples and, proven, between them), finite (:mod:`stt_sym.sim.metrics`);
* ``between_samples``: "proven", "violated" (a collision) or "undecided" for the obstacles between
  samples (:mod:`stt_sym.verify.intersample`); a run is ``satisfied`` only when proven;
* ``min_clearance``: the proven lower bound of the clearance over the whole run, between samples
  too (a "violated" run: the colliding point's; an "undecided" run: none, NaN, written as a
  missing value); ``min_clearance_samples`` the minimum over the output samples;
* ``guarantee`` / ``guarantee_kept``: what the method guarantees of itself and whether this run
  kept it, apart from the task — STT: "stayed in the tube" (|e| < 1 at every point checked; None
  when not decided between samples, ``tube_between`` says which); MPC: "tightened constraints
  respected" (every solve succeeded with its slacks at zero); CBF-QP: "h >= 0 at every tick";
  ``solver_failures``: MPC solves failed after retries, CBF-QP QPs infeasible (None otherwise);
* ``gain_scale`` is the studied gain range [lo, hi] declared to the methods and ``gain_factors``
  the plant's per-input factors drawn from it for the seed;
* ``held_certificate``: for a sampled STT row, the status of the sampled-data certificate of the
  law it ran (:func:`stt_sym.verify.sampled.certify_sampled` at the row's period and w̄: "certified",
  "not certified" or "refused"); None for the baselines and the continuous-time rows. It comes
  with the synthesis, so it costs a study nothing extra.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from stt_sym.sim.simulate import trajectory_header, write_trajectory

__all__ = [
    "DEMO_COLUMNS",
    "PAPER_COLUMNS",
    "ROW_COLUMNS",
    "RUN_COLUMNS",
    "SUMMARY_COLUMNS",
    "TIMING_FIELDS",
    "Column",
    "Row",
    "json_safe",
    "to_csv",
    "to_markdown",
    "trajectory_header",
    "write_json",
    "write_table",
    "write_trajectory",
]

#: Row fields that depend on the machine's load, excluded when two executions are compared.
TIMING_FIELDS = (
    "decision_time_median_us",
    "decision_time_p99_us",
    "decision_time_hist",
    "tick_cpu_median_us",
    "tick_cpu_p99_us",
    "tick_cpu_hist",
    "cpu_per_control_s",
    "design_s",
    "compute_native_us",
    "wall_time_s",
)


@dataclass(frozen=True)
class Row:
    """Outcome of one run of one method (module docstring for the conventions)."""

    method: str
    label: str
    case: str
    seed: int | None
    x0: tuple[float, ...]
    control_period_s: float
    bound: float
    u_max: float
    gain_error: float
    drift: float
    disturbance: dict
    satisfied: bool
    reached: bool
    reach_time: float | None
    stayed: bool
    collided: bool
    between_samples: str
    min_clearance: float
    max_abs_e: float | None
    inside_tube: bool | None
    deadlock: bool
    late: bool
    effort_l2: float
    effort_bound: float | None
    effort_ratio: float | None
    w_energy: float
    peak_u: float
    saturated_fraction: float
    decisions: int
    decision_time_median_us: float | None
    decision_time_p99_us: float | None
    wall_time_s: float
    certified: bool | None = None
    held_certificate: str | None = None
    settings: dict = field(default_factory=dict)
    notes: tuple[str, ...] = ()
    compute_native_us: float | None = None
    compute_native_what: str | None = None
    status: str = "ok"
    error: str | None = None
    gain_scale: tuple[float, float] = (1.0, 1.0)
    gain_factors: tuple[float, ...] = ()
    guarantee: str | None = None
    guarantee_kept: bool | None = None
    solver_failures: int | None = None
    tube_between: str | None = None
    #: The run measured more than its held-loop certificate allows (|e_i| > ē_i or |u_i| above the
    #: certified peak; :mod:`stt_sym.verify.audit`): a defect, never a success. None where no
    #: certificate speaks of the run.
    certificate_violated: bool | None = None
    #: First entry into T at a sample, at any time (None: never); ``late`` split into a run that
    #: arrived after t_c (``arrived_late``) and one that never did (``never_arrived``).
    arrival_time: float | None = None
    arrived_late: bool = False
    never_arrived: bool = False
    #: One clock for every method: the thread CPU time of each call of the controller by the
    #: simulator in the sampled loop — everything it does in that tick (an MPC solve or its
    #: ancillary law between solves, a CBF-QP's data and solve, the STT law) — per tick (median,
    #: p99, histogram) and per second of control (mean per tick ÷ period); None in continuous time.
    tick_cpu_median_us: float | None = None
    tick_cpu_p99_us: float | None = None
    tick_cpu_hist: tuple[tuple[int, int], ...] = ()
    cpu_per_control_s: float | None = None
    #: Wall time the method's design took for this run [s]: the synthesis, or the solver build
    #: (near 0 where the process already held the same design).
    design_s: float | None = None
    #: The smallest clearance at the output samples (``min_clearance`` is the run's, proven
    #: between samples; :class:`stt_sym.sim.metrics.Metrics`). None where not given.
    min_clearance_samples: float | None = None
    #: Every decision's compute time as a log-scale histogram ((bin, count), …;
    #: :func:`stt_sym.sim.metrics.time_histogram`), pooled by the study's statistics.
    decision_time_hist: tuple[tuple[int, int], ...] = ()
    #: A second-order robot's limits (:func:`stt_sym.sim.robot.second_order_limits`): ticks whose
    #: proven between-sample |q′| exceeds v_max, ticks whose commanded input left the box, and the
    #: largest proven |q′|; None for every other run.
    velocity_violations: int | None = None
    input_violations: int | None = None
    peak_velocity: float | None = None

    def to_dict(self) -> dict:
        out = dataclasses.asdict(self)
        out["decision_time_hist"] = [list(p) for p in self.decision_time_hist]
        out["tick_cpu_hist"] = [list(p) for p in self.tick_cpu_hist]
        out["x0"] = list(self.x0)
        out["notes"] = list(self.notes)
        out["gain_scale"] = list(self.gain_scale)
        out["gain_factors"] = list(self.gain_factors)
        return out


@dataclass(frozen=True)
class Column:
    """A table column: record key, header and number format (``"pct"``: a fraction as percent)."""

    key: str
    header: str
    fmt: str = ".3g"


#: One row per run (the study's results table).
ROW_COLUMNS = (
    Column("method", "method"),
    Column("label", "label"),
    Column("seed", "seed"),
    Column("status", "status"),
    Column("control_period_s", "period [s]"),
    Column("bound", "w̄"),
    Column("u_max", "u_max"),
    Column("satisfied", "task met"),
    Column("reach_time", "reach time [s]"),
    Column("collided", "collided"),
    Column("between_samples", "between samples"),
    Column("min_clearance", "min clearance"),
    Column("guarantee", "own guarantee"),
    Column("guarantee_kept", "kept"),
    Column("max_abs_e", "max abs e"),
    Column("held_certificate", "held-loop certificate"),
    Column("certificate_violated", "certificate violated"),
    Column("solver_failures", "solver failures"),
    Column("effort_l2", "∫‖u‖²dt"),
    Column("effort_bound", "L*²/t_c"),
    Column("effort_ratio", "÷ bound"),
    Column("w_energy", "∫‖w‖²dt"),
    Column("peak_u", "peak ‖u‖"),
    Column("saturated_fraction", "saturated", "pct"),
    Column("decision_time_median_us", "from Python median [µs]"),
    Column("decision_time_p99_us", "from Python p99 [µs]"),
    Column("compute_native_us", "compiled median [µs]"),
    Column("compute_native_what", "compiled: what"),
    Column("tick_cpu_median_us", "tick CPU median [µs]"),
    Column("tick_cpu_p99_us", "tick CPU p99 [µs]"),
    Column("error", "error"),
)
#: The demo: every STT variant, sampled at the control period and ideal, nominal and disturbed.
DEMO_COLUMNS = (
    Column("case", "case"),
    Column("label", "method"),
    Column("control_period_s", "period [s]"),
    Column("satisfied", "task met"),
    Column("reach_time", "reach time [s]"),
    Column("min_clearance", "min clearance"),
    Column("inside_tube", "stayed in tube"),
    Column("max_abs_e", "max abs e"),
    Column("effort_l2", "∫‖u‖²dt"),
    Column("effort_ratio", "÷ L*²/t_c"),
    Column("w_energy", "∫‖w‖²dt"),
    Column("peak_u", "peak ‖u‖"),
    Column("certified", "certified (tube; sampled rows: and the held loop)"),
    Column("decision_time_median_us", "decision [µs]"),
)
#: ``stt-sym run``: the demo's columns and the held loop's certificate (sampled runs).
RUN_COLUMNS = (
    *DEMO_COLUMNS[:-1],
    Column("held_certificate", "held-loop certificate"),
    Column("certificate_violated", "certificate violated"),
    DEMO_COLUMNS[-1],
)
#: The paper's results table.
PAPER_COLUMNS = (
    Column("case", "case"),
    Column("label", "method"),
    Column("control_period_s", "period [s]"),
    Column("satisfied", "task met"),
    Column("reach_time", "reach time [s]"),
    Column("collided", "collided"),
    Column("min_clearance", "min clearance [m]"),
    Column("guarantee_kept", "own guarantee kept"),
    Column("effort_l2", "∫‖u‖²dt"),
    Column("effort_bound", "L*²/t_c"),
    Column("effort_ratio", "÷ bound"),
    Column("w_energy", "∫‖w‖²dt"),
    Column("peak_u", "peak ‖u‖"),
    Column("decision_time_median_us", "decision median [µs] (from Python)"),
    Column("decision_time_p99_us", "decision p99 [µs] (from Python)"),
    Column("compute_native_us", "compiled [µs]"),
    Column("compute_native_what", "compiled: what is timed"),
    Column("notes", "notes"),
)
#: One line per method and sweep point (see :func:`stt_sym.study.engine.summarise`).
SUMMARY_COLUMNS = (
    Column("label", "method"),
    Column("control_period_s", "period [s]"),
    Column("bound", "w̄"),
    Column("u_max", "u_max"),
    Column("disturbance", "w class"),
    Column("gain_range", "gain range"),
    Column("runs", "runs"),
    Column("success_rate", "task met", "pct"),
    Column("wilson_lo", "95% lo", "pct"),
    Column("wilson_hi", "95% hi", "pct"),
    Column("collisions", "collisions"),
    Column("guarantee", "own guarantee"),
    Column("guarantee_kept", "kept it"),
    Column("held_certified", "held loop certified"),
    Column("certificate_violations", "certificate violated"),
    Column("solver_failures", "solver failures"),
    Column("undecided", "undecided"),
    Column("deadlocks", "deadlocks"),
    Column("arrived_late", "arrived late"),
    Column("never_arrived", "never arrived"),
    Column("effort_median", "effort median"),
    Column("effort_ratio_median", "÷ L*²/t_c median"),
    Column("w_energy_median", "∫‖w‖² median"),
    Column("peak_u_mean", "peak ‖u‖ mean"),
    Column("velocity_violations", "|q′| > v_max ticks"),
    Column("input_violations", "|u| > u_max ticks"),
    Column("saturated_fraction_mean", "saturated", "pct"),
    Column("min_clearance_min", "min clearance"),
    Column("decision_time_median_us", "from Python median [µs]"),
    Column("decision_time_p99_us", "from Python p99 [µs]"),
    Column("compute_native_us", "compiled median [µs]"),
    Column("compute_native_what", "compiled: what"),
    Column("tick_cpu_median_us", "tick CPU median [µs]"),
    Column("tick_cpu_p99_us", "tick CPU p99 [µs]"),
    Column("cpu_per_control_s_mean", "CPU per s of control"),
    Column("design_s_max", "design [s]"),
    Column("errors", "errors"),
    Column("wall_time_per_run_s", "wall per run [s]"),
)


def _record(r: Row | Mapping) -> Mapping:
    return r.to_dict() if isinstance(r, Row) else r


def format_value(v: Any, fmt: str = ".3g") -> str:
    """A cell: – for None and NaN (no value: an error row's outcome), yes/no for booleans, ``fmt``
    for numbers (±inf as such: no obstacle is infinitely far), ``; ``-joined sequences."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        if isinstance(v, float) and not math.isfinite(v):
            return "inf" if v > 0 else "-inf"
        if fmt == "pct":
            return f"{100 * v:.1f}%"
        if isinstance(v, int):
            return str(v)
        return format(v, fmt) if abs(v) < 1e5 else format(v, ".3e")
    if isinstance(v, (list, tuple)):
        return "; ".join(format_value(x, fmt) for x in v)
    if isinstance(v, dict):
        return json.dumps(json_safe(v), sort_keys=True)
    return str(v)


def to_markdown(records: Sequence[Row | Mapping], columns: Sequence[Column]) -> str:
    """A Markdown table of ``records`` with ``columns`` (``|`` in cells escaped)."""
    lines = ["| " + " | ".join(c.header for c in columns) + " |", "|" + "---|" * len(columns)]
    for r in map(_record, records):
        cells = (format_value(r.get(c.key), c.fmt).replace("|", "\\|") for c in columns)
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def to_csv(records: Sequence[Row | Mapping], columns: Sequence[Column] | None = None) -> str:
    """CSV with one column per key (all keys of the first record if ``columns`` is None).

    Numbers are written in full precision (``repr``), sequences and dicts as JSON, a missing
    value (None, NaN) as an empty cell.
    """
    recs = [_record(r) for r in records]
    keys = [c.key for c in columns] if columns is not None else list(recs[0]) if recs else []
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(keys)
    for r in recs:
        w.writerow(
            [
                json.dumps(json_safe(v)) if isinstance(v, (list, tuple, dict)) else _csv_cell(v)
                for v in (r.get(k) for k in keys)
            ]
        )
    return buf.getvalue()


def _csv_cell(v):
    """A CSV cell: empty for None and NaN (no value), the value otherwise (±inf as ``inf``)."""
    return "" if v is None or (isinstance(v, float) and math.isnan(v)) else v


def json_safe(obj):
    """JSON-ready copy: non-finite floats → None, numpy scalars → Python, tuples → lists."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Row):
        return json_safe(obj.to_dict())
    if isinstance(obj, Mapping):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if hasattr(obj, "item") and not isinstance(obj, (str, bytes)):
        return json_safe(obj.item())
    return obj


def write_json(path: Path, data) -> None:
    """Write ``data`` as indented, strict JSON (see :func:`json_safe`)."""
    Path(path).write_text(json.dumps(json_safe(data), indent=2, allow_nan=False) + "\n")


def write_table(
    records: Sequence[Row | Mapping],
    folder: Path,
    stem: str,
    columns: Sequence[Column],
    *,
    formats: Sequence[str] = ("md", "csv", "json"),
) -> list[Path]:
    """``stem.md`` (``columns``), ``stem.csv`` (every key) and ``stem.json`` (every key) in ``folder``."""
    folder = Path(folder)
    written = []
    for fmt in formats:
        path = folder / f"{stem}.{fmt}"
        if fmt == "md":
            path.write_text(to_markdown(records, columns))
        elif fmt == "csv":
            path.write_text(to_csv(records))
        elif fmt == "json":
            write_json(path, [_record(r) for r in records])
        else:
            raise ValueError(f"format={fmt!r}: expected md, csv or json")
        written.append(path)
    return written
