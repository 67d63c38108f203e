"""The row of a run: what was run (the task), what happened (the simulation) and what the method
was and proved (its report), in the one schema of :class:`~stt_sym.study.report.Row`.

One success rule for every method, the task's (:mod:`stt_sym.sim.metrics`); what each method
guarantees of itself is a separate column (the STT: stayed in its tube, and its held-loop
certificate, audited against the run where it speaks of it (:func:`_audit`); MPC: its tightened
constraints respected, solves failed; CBF-QP: h ≥ 0 at every tick, QPs infeasible). Efforts are
divided by the per-x0 lower bound L*²/t_c (``stt_sym.plan.bounds.effort_lower_bound``) and
reported beside ∫‖w‖² of the realisation. A task whose unit of work failed gets its
:func:`error_row`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from stt_sym.memo import memo
from stt_sym.plan.bounds import effort_lower_bound
from stt_sym.sim.metrics import time_histogram
from stt_sym.sim.simulate import SimulationResult
from stt_sym.study.methods import MethodReport, method_info
from stt_sym.study.report import Row
from stt_sym.study.tasks import (
    RunTask,
    mismatched_plant,
    task_case,
    task_gain_factors,
    task_model,
    task_spec,
)
from stt_sym.task.disturbances import disturbance_of
from stt_sym.task.spec import Spec
from stt_sym.task.systems import ControlAffineSystem
from stt_sym.tubes.optimal import OptimalTube
from stt_sym.verify.audit import CertificateAudit, audit_run, not_applicable
from stt_sym.verify.certify import Certificate
from stt_sym.verify.certify import certify as certify_tube

__all__ = [
    "RunOutput",
    "error_row",
    "make_row",
    "plane_points",
    "row_certified",
    "tube_certificate",
    "tube_certified",
]

#: Relative tolerance of "at the bound" when counting saturated ticks: the optimisers' own
#: tolerance (1e-6) on a hard bound; a clipped input is exactly at the bound.
_SATURATION_RTOL = 1e-6


@dataclass(frozen=True)
class RunOutput:
    """A run's row, its plane trajectory every 0.5 s (for the figures) and, when the task asked
    to keep it, its whole result."""

    row: Row
    xy: tuple[tuple[float, float], ...]
    result: SimulationResult | None = None

    def to_dict(self) -> dict:
        """The output as plain data (a study's journal line): the row and the plane points; the
        result is not (the trajectories a task kept are files of their own)."""
        return {"row": self.row.to_dict(), "xy": [list(p) for p in self.xy]}

    @classmethod
    def from_dict(cls, data: Mapping) -> RunOutput:
        """The output :meth:`to_dict` gave, exactly (with Python's JSON: non-finite numbers kept);
        row fields this version does not know are left out."""
        names = {f.name for f in dataclasses.fields(Row)}
        row = {key: v for key, v in data["row"].items() if key in names}
        for key in ("x0", "notes", "gain_scale", "gain_factors"):  # JSON lists back to tuples
            if key in row:
                row[key] = tuple(row[key])
        if "decision_time_hist" in row:
            row["decision_time_hist"] = tuple(map(tuple, row["decision_time_hist"]))
        return cls(Row(**row), tuple(map(tuple, data["xy"])))


def plane_points(trajectory, every: int) -> tuple[tuple[float, float], ...]:
    """Every ``every``-th point of a run on the plane its figures draw: (x1, x2), or (t, x1) for
    a task of one dimension."""
    x, t = trajectory.x[::every], trajectory.t[::every]
    pts = x[:, :2] if x.shape[1] >= 2 else np.column_stack([t, x[:, 0]])
    return tuple(map(tuple, pts.tolist()))


#: Whether each tube run in this process is certified (runs share tubes).
_TUBE_CERTIFICATES = memo("tube-certificates", 256, "continuous-time certificates by tube")
#: The effort lower bound of each (spec, model, mismatch) a row is made for.
_EFFORT_BOUNDS = memo(
    "effort-bounds", 256, "effort lower bounds by (spec, model, gain error, drift, factors)"
)


def _effort_bound(
    spec: Spec,
    model: ControlAffineSystem,
    gain_error: float,
    drift: float,
    factors: tuple[float, ...] | None = None,
) -> tuple[float | None, str | None]:
    return _EFFORT_BOUNDS.get_or_make(
        (spec, model, gain_error, drift, factors),
        lambda: _new_effort_bound(spec, model, gain_error, drift, factors),
    )


def _new_effort_bound(spec, model, gain_error, drift, factors) -> tuple[float | None, str | None]:
    """(L*²/t_c, None) for the run's x0 and plant, or (None, why not).

    Per-input gain factors s divide the bound by max(s)²: where the model's bound holds
    (drift-free, ‖g‖ ≤ 1 on the position block, so ‖ẋ‖ ≤ ‖u‖ there), the plant g diag(s) has
    ‖ẋ‖ ≤ ‖g‖ ‖diag(s) u‖ ≤ max(s) ‖u‖, hence ∫‖u‖² ≥ L*²/(max(s)² t_c)."""
    plant = mismatched_plant(model, gain_error, drift)
    b = effort_lower_bound(spec, system=plant)
    if b.yardstick:  # stated as such (the planar arm): the ratio is a yardstick, not a floor
        return float(b.effort), f"effort ratio: {b.reason}"
    if not b.valid:
        return None, f"effort bound: {b.reason}"
    scale = 1.0 if factors is None else max(factors) ** 2
    return float(b.effort) / scale, None


def _w_energy(spec: Spec, traj) -> float:
    """∫_0^{t_c} ‖w‖² dt of the run's disturbance realisation on its output grid (the recorded
    w(t_k, x_k); inf when the state became non-finite)."""
    if spec.disturbance.kind == "none":
        return 0.0
    t = traj.t
    m = t <= spec.t_c + 1e-12
    w = traj.w[m] if traj.w is not None else disturbance_of(spec)(t[m], traj.x[m])
    if not np.all(np.isfinite(w)):
        return math.inf
    return float(np.trapezoid(np.sum(w**2, axis=1), t[m]))


def _decision_times(report: MethodReport, result) -> tuple[int, float | None, float | None, tuple]:
    """(count, median µs, p99 µs, histogram) of compute per decision: one law evaluation, QP or
    NLP solve."""
    if report.decisions:
        dec = np.array([d.compute_s for d in report.decisions]) * 1e6
        return (
            len(report.decisions),
            float(np.median(dec)),
            float(np.percentile(dec, 99)),
            time_histogram(dec),
        )
    st = result.metrics.step_time_us
    return int(result.trajectory.t.size), st["median"], st["p99"], tuple(st.get("hist", ()))


def make_row(
    task: RunTask,
    spec: Spec,
    result,
    report: MethodReport,
    *,
    wall_time_s: float | None = None,
    certified: bool | None = None,
) -> Row:
    """The :class:`~stt_sym.study.report.Row` of a finished run: the task says what was run
    (``spec`` is its spec, :func:`task_spec`), the result what happened, the method's report
    what the method was and proved."""
    m = result.metrics
    info = method_info(task.method)
    u_max = float(task.u_max)
    n_dec, dec_med, dec_p99, dec_hist = _decision_times(report, result)
    native = [d.native_s for d in report.decisions if getattr(d, "native_s", None) is not None]
    factors = task_gain_factors(task, spec)
    bound_value, bound_note = _effort_bound(
        spec,
        task_model(task, spec),
        float(task.gain_error),
        float(task.drift),
        None if all(f == 1 for f in factors) or spec.system.model == "planar_arm" else factors,
    )
    tr = result.trajectory
    if math.isfinite(u_max) and tr.u.shape[0] > 1:
        at_bound = np.max(np.abs(tr.u[:-1]), axis=1) >= u_max * (1 - _SATURATION_RTOL)
        saturated = float(np.mean(at_bound))
    else:
        saturated = 0.0
    notes = list(result.notes) + ([bound_note] if bound_note else [])
    ratio = m.effort_l2 / bound_value if bound_value and math.isfinite(m.effort_l2) else None
    held = report.held_certificate
    audit = _audit(task, spec, result, held, info.continuous)
    if audit.violated:
        notes.append(audit.line)
    if report.tube is not None:  # a tube method's own guarantee: it stayed in its tube
        guarantee, kept = "stayed in the tube", m.inside_tube
        if m.tube_between == "undecided" and kept:
            kept = None  # inside at every point checked, not proven between samples
    else:
        guarantee, kept = report.guarantee, report.guarantee_kept
    if audit.violated:
        kept = False
    return Row(
        **_identity(task, spec),
        label=report.label,
        satisfied=m.satisfied,
        reached=m.reached,
        reach_time=m.reach_time,
        stayed=m.stayed,
        collided=m.collided,
        between_samples=m.between_samples,
        min_clearance=m.min_clearance,
        min_clearance_samples=m.min_clearance_samples,
        max_abs_e=m.max_abs_e,
        inside_tube=m.inside_tube,
        deadlock=report.deadlocked,
        late=bool(m.reached is False or (m.reach_time is not None and m.reach_time > spec.t_c)),
        **_arrival(spec, tr),
        effort_l2=m.effort_l2,
        effort_bound=bound_value,
        effort_ratio=ratio,
        w_energy=_w_energy(spec, tr),
        peak_u=m.peak_u,
        saturated_fraction=saturated,
        decisions=n_dec,
        decision_time_median_us=dec_med,
        decision_time_p99_us=dec_p99,
        decision_time_hist=dec_hist,
        wall_time_s=result.wall_time_s if wall_time_s is None else wall_time_s,
        certified=certified,
        held_certificate=None if held is None or info.continuous else held.status,
        settings=dict(report.settings),
        notes=tuple(notes),
        compute_native_us=float(np.median(native)) * 1e6 if native else None,
        compute_native_what=report.native_what if native else None,
        gain_factors=factors,
        guarantee=guarantee,
        guarantee_kept=kept,
        solver_failures=report.solver_failures,
        tube_between=m.tube_between,
        certificate_violated=audit.violated if audit.applies else None,
        **_tick_cpu(result, task.period, info.continuous),
        **_limits(result),
    )


def _limits(result) -> dict:
    """A second-order robot's limits as run (:func:`stt_sym.sim.robot.second_order_limits`)."""
    lim = getattr(result, "limits", None)
    if not lim:
        return {}
    return {
        "velocity_violations": lim["velocity_violations"],
        "input_violations": lim["input_violations"],
        "peak_velocity": lim["peak_velocity_between"],
    }


def _audit(task: RunTask, spec: Spec, result, held, continuous: bool) -> CertificateAudit:
    """The run against its held-loop certificate, where the certificate speaks of the run: a
    certified law at the row's period, on a plant inside the declared model (no unmodelled gain
    error or drift) and under a disturbance within the certified w̄."""
    tr = result.trajectory
    if held is None or continuous or not held.certified:
        return not_applicable("no certified held loop")
    if tr.e is None:
        return not_applicable("no tube error recorded")
    if task.gain_error or task.drift:
        return not_applicable("the plant is outside the declared model (gain error or drift)")
    gain = 1.0
    if spec.system.robot:  # the certificate's w̄ is the loop's: the robot's w̄ times its gain
        from stt_sym.task.task import as_task

        gain = as_task(spec).robot.w_gain
    if spec.disturbance.bound * gain > held.w_max * (1 + 1e-12):
        return not_applicable(f"the disturbance bound {spec.disturbance.bound:g} exceeds w̄ = {held.w_max:g}")
    if not math.isclose(float(task.period), float(held.period), rel_tol=1e-9):
        return not_applicable("the row's period is not the certificate's")
    between = getattr(result.metrics, "max_abs_e_dims", None)
    if spec.system.robot:  # the run's inputs are (v, ω), the certificate's peaks the loop's: e only
        return audit_run(held, tr.t, tr.e, np.zeros_like(tr.e), between_e=between)
    return audit_run(held, tr.t, tr.e, tr.u, between_e=between)


def _tick_cpu(result, period: float, continuous: bool) -> dict:
    """The simulator's one clock of the controller's ticks (thread CPU time; Row)."""
    st = result.metrics.step_time_us
    if continuous or st.get("median") is None:
        return {}
    mean = st.get("mean")
    return {
        "tick_cpu_median_us": st["median"],
        "tick_cpu_p99_us": st["p99"],
        "tick_cpu_hist": tuple(tuple(p) for p in st.get("hist", ())),
        "cpu_per_control_s": None if mean is None else float(mean) * 1e-6 / float(period),
    }


def _arrival(spec: Spec, tr) -> dict:
    """When the run first entered T at a sample, at any time (None: never): "late" split into a
    run that arrived after t_c and one that never arrived."""
    x = tr.x[:, : spec.n]  # a robot's position (its state adds the heading)
    in_t = np.all((x >= spec.target.lo_array) & (x <= spec.target.hi_array), axis=1) & np.all(
        np.isfinite(x), axis=1
    )
    hits = np.flatnonzero(in_t)
    first = float(tr.t[hits[0]]) if hits.size else None
    return {
        "arrival_time": first,
        "arrived_late": bool(first is not None and first > spec.t_c + 1e-12),
        "never_arrived": first is None,
    }


def error_row(task: RunTask, message: str) -> Row:
    """The row of a task whose unit of work failed on every attempt: what was to be run, status
    "error" and the message; no outcome (not satisfied, NaN metrics, no decisions)."""
    nan = math.nan
    return Row(
        **_identity(task, task_spec(task)),
        label=task.method,
        satisfied=False,
        reached=False,
        reach_time=None,
        stayed=False,
        collided=False,
        between_samples="not run",
        min_clearance=nan,
        max_abs_e=None,
        inside_tube=None,
        deadlock=False,
        late=False,
        effort_l2=nan,
        effort_bound=None,
        effort_ratio=None,
        w_energy=nan,
        peak_u=nan,
        saturated_fraction=nan,
        decisions=0,
        decision_time_median_us=None,
        decision_time_p99_us=None,
        wall_time_s=0.0,
        settings=dict(task.settings),
        notes=(message,),
        status="error",
        error=message,
    )


def _identity(task: RunTask, spec: Spec) -> dict:
    """The fields of a row that say what was run (the same for a finished run and an error)."""
    return dict(
        method=task.method,
        case=task_case(task) if task.case is None else task.case,
        seed=task.seed,
        x0=tuple(float(v) for v in spec.x0),
        control_period_s=0.0 if method_info(task.method).continuous else float(task.period),
        bound=float(spec.disturbance.bound),
        u_max=float(task.u_max),
        gain_error=float(task.gain_error),
        drift=float(task.drift),
        disturbance=dataclasses.asdict(spec.disturbance),
        gain_scale=tuple(map(float, task.gain_scale)),
    )


def tube_certificate(tube) -> Certificate:
    """The continuous-time certificate of ``tube`` on its plan's model, made once per tube and
    process. A tube certified while it was synthesised (kind "optimal") carries its certificate."""

    def make() -> Certificate:
        own = tube.certificate if isinstance(tube, OptimalTube) else None
        return own if own is not None else certify_tube(tube)

    return _TUBE_CERTIFICATES.get_or_make(tube, make)


def tube_certified(tube) -> bool:
    """Whether ``tube`` is certified (:func:`tube_certificate`)."""
    return tube_certificate(tube).certified


def row_certified(task: RunTask, report: MethodReport) -> bool | None:
    """The row's ``certified``: the tube's certificate and, for a sampled row, the held loop's."""
    if not task.certify or report.tube is None:
        return None
    cert = tube_certified(report.tube)
    held = report.held_certificate
    if held is not None and not method_info(task.method).continuous:
        cert = cert and held.certified
    return cert
