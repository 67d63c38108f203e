"""The baselines as :class:`stt_sym.study.methods.Method`: MPC, CBF-QP and the minimum-energy reference.

:func:`register` is this package's ``stt_sym.study.methods`` entry point (pyproject.toml): it registers
``mpc``, ``cbf-qp`` (OSQP), ``cbf-qp-cvxpy``, ``cbf-qp-nominal`` (the CBF-QP with its earlier
absolute constants, :data:`comparisons.cbf_qp.NOMINAL`) and ``reference``. Each factory builds the controller
with its own constructor (``MPCController(spec, ...)``, ``CBFQPController(spec, backend=...)``,
the reference solved for the run's own x0) from its settings dataclass, with the run's input
bound u_max, the task's model, the control period and the disturbance bound ``w_max``. The
:class:`Baseline` adapter gives every controller the one interface: ``settings``, ``decisions``
(MPC: one per NLP solve; CBF-QP: one per call; the reference: its offline solve) and ``notes()``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from stt_sym.study.methods import Decision, MethodReport, register_method, settings_dict, unknown_settings

__all__ = ["Baseline", "register"]


class Baseline:
    """A baseline controller behind the :class:`~stt_sym.study.methods.Method` interface.

    ``records`` maps the controller to its own decision records (MPC's NLP solves); without it,
    every call is a decision and is timed here, and ``native`` reads from the controller the
    compiled solver's own time of the call just made (None: not known). ``native_what`` says what
    that time is. ``deadlocked`` tells from the controller whether its run ended stuck (the
    CBF-QP's deadlock); without it, never. ``guarantee`` gives, from the controller, (what it
    guarantees of itself, whether the run kept it, its solver failures).
    """

    def __init__(
        self,
        controller,
        settings,
        records: Callable[[Any], list[Decision]] | None = None,
        deadlocked: Callable[[Any], bool] | None = None,
        native: Callable[[Any], float | None] | None = None,
        native_what: str | None = None,
        guarantee: Callable[[Any], tuple[str, bool, int]] | None = None,
    ):
        self.controller = controller
        self.name = controller.name
        self._settings = settings
        self._records = records
        self._deadlocked = deadlocked
        self._native = native
        self.native_what = native_what
        self._guarantee = guarantee
        self._calls: list[Decision] = []
        push = getattr(controller, "worst_push", None)
        if push is not None:  # the controller's own worst case (disturbance 'worst')
            self.worst_push, self.worst_key = push, controller.worst_key

    @property
    def settings(self):
        return self._settings

    @property
    def decisions(self) -> list[Decision]:
        return self._records(self.controller) if self._records else self._calls

    def reset(self) -> None:
        self.controller.reset()
        self._calls = []

    def __call__(self, t: float, x) -> np.ndarray:
        if self._records:
            return self.controller(t, x)
        c0 = time.perf_counter()
        u = self.controller(t, x)
        dt = time.perf_counter() - c0
        native = self._native(self.controller) if self._native else None
        if native is not None and not math.isfinite(native):
            native = None
        self._calls.append(Decision(float(t), dt, native_s=native))
        return u

    def notes(self) -> list[str]:
        notes = getattr(self.controller, "notes", None)
        if notes is None:
            return []
        return list(notes() if callable(notes) else notes)

    def report(self) -> MethodReport:
        stuck = bool(self._deadlocked(self.controller)) if self._deadlocked else False
        what, kept, failures = self._guarantee(self.controller) if self._guarantee else (None, None, None)
        return MethodReport(
            self.name,
            settings_dict(self.settings),
            tuple(self.decisions),
            deadlocked=stuck,
            native_what=self.native_what,
            guarantee=what,
            guarantee_kept=kept,
            solver_failures=failures,
        )


#: The robot models the robot baselines (``mpc``, ``mpc-nominal``, ``cbf-qp``) have designs for.
ROBOTS = ("unicycle", "double_integrator", "planar_arm")

#: Settings fields that mean "the control period the method is sampled at".
_PERIOD_FIELDS = ("control_period", "period")


def _build(
    cls, settings_cls, token: str, spec, *, system, w_max, period, u_max, overrides: dict, fixed: dict
):
    """``cls(spec, settings, system=..., w_max=...)`` with the run's model, input bound and period.

    The overrides replace fields of the controller's settings dataclass (an unknown one is a
    one-line error); a field naming the control period gets ``period``.
    """
    names = {f.name for f in dataclasses.fields(settings_cls)}
    unknown_settings(token, overrides, names - set(fixed))
    values = {**fixed, **overrides}
    if math.isfinite(u_max):
        values["u_max"] = u_max
    for name in _PERIOD_FIELDS:
        if name in names and name not in overrides:
            values[name] = period
    settings = dataclasses.replace(settings_cls(), **values)
    kwargs: dict[str, Any] = {"w_max": w_max}
    if system is not None:
        kwargs["system"] = system
    return cls(spec, settings, **kwargs), settings


def _records(controller) -> list[Decision]:
    """MPC's own decision records (one per NLP solve) as :class:`Decision`, with the solvers' own
    time of the solve (every attempt of it) as ``native_s``."""
    return [
        Decision(
            float(d.t),
            float(d.solve_time),
            str(d.status),
            float(d.native_time) if math.isfinite(d.native_time) else None,
        )
        for d in controller.decisions
    ]


#: A slack of an accepted MPC plan at most this large counts as zero (the interior-point solvers'
#: own tolerance on an inactive constraint).
SLACK_TOL = 1e-6


def _mpc_guarantee(c) -> tuple[str, bool, int]:
    """MPC's own guarantee: every solve succeeded and its plan kept the tightened constraints
    (every slack zero); and how many solves failed after their retries. With the input tightening
    (offset-free MPC) also: the clip to u_max never acted (the applied input stayed in the box)."""
    kept = c.failures == 0 and bool(c.decisions) and max(c.max_slack, default=0.0) <= SLACK_TOL
    if c.settings.tighten_inputs and c.settings.u_max is not None:
        kept = kept and c.clipped == 0
        return "tightened constraints respected, input never clipped", kept, int(c.failures)
    return "tightened constraints respected", kept, int(c.failures)


def _cbf_guarantee(c) -> tuple[str, bool, int]:
    """The CBF-QP's own guarantee: every barrier h_j ≥ 0 at every tick; and its infeasible QPs."""
    return "h >= 0 at every tick", bool(c.min_h >= 0), int(c.qp_failures)


def _mpc(token: str, offset_free: bool):
    """The MPC factory: ``mpc`` is offset-free MPC (:func:`comparisons.mpc.offset_free` under the
    run's overrides), ``mpc-nominal`` the MPC without a disturbance model (the settings' defaults)."""

    def factory(spec, *, system, w_max, period, u_max, overrides):
        from comparisons import mpc

        if spec.system.robot:  # the robot's own model (comparisons.unicycle)
            return _unicycle_mpc(token, offset_free, spec, w_max, period, overrides)
        if offset_free:
            overrides = {**mpc.offset_free(period), **overrides}
        ctrl, settings = _build(
            mpc.MPCController,
            mpc.MPCSettings,
            token,
            spec,
            system=system,
            w_max=w_max,
            period=period,
            u_max=u_max,
            overrides=overrides,
            fixed={},
        )
        return _mpc_baseline(ctrl, settings)

    return factory


def _unicycle_mpc_guarantee(c) -> tuple[str, bool, int]:
    """The unicycle MPC's own guarantee: every solve succeeded with every slack zero."""
    kept = c.failures == 0 and bool(c.decisions) and max(c.max_slack, default=0.0) <= SLACK_TOL
    return "obstacle and terminal rows respected", kept, int(c.failures)


def _robot_classes(spec, kind: str):
    """The baseline classes of the robot model a task names: the unicycle's
    (:mod:`comparisons.unicycle`), the double integrator's (:mod:`comparisons.second_order`) or the
    planar arm's (:mod:`comparisons.planar_arm`)."""
    if spec.system.model == "double_integrator":
        from comparisons import second_order as mod

        prefix = "DoubleIntegrator"
    elif spec.system.model == "planar_arm":
        from comparisons import planar_arm as mod

        prefix = "Arm"
    else:
        from comparisons import unicycle as mod

        prefix = "Unicycle"
    if kind == "mpc":
        return getattr(mod, f"{prefix}MPC"), getattr(mod, f"{prefix}MPCSettings")
    return getattr(mod, f"{prefix}CBFQP"), getattr(mod, f"{prefix}CBFSettings")


def _robot_build(kind: str, token, spec, w_max, period, overrides, fixed):
    """(controller, settings) of the robot baseline ``kind`` ("mpc" or "cbf") on ``spec``; the
    robot's input box is the task's (no study-wide bound)."""
    cls, settings_cls = _robot_classes(spec, kind)
    return _build(
        cls,
        settings_cls,
        token,
        spec,
        system=None,
        w_max=w_max,
        period=period,
        u_max=math.inf,
        overrides=overrides,
        fixed=fixed,
    )


def _unicycle_mpc(token, offset_free, spec, w_max, period, overrides) -> Baseline:
    fixed = {"observer": True} if offset_free else {}
    ctrl, settings = _robot_build("mpc", token, spec, w_max, period, overrides, fixed)
    solver = getattr(ctrl, "solver_name", settings.solver)
    what = "fatrop's own time_total" if solver == "fatrop" else "IPOPT t_wall_total"
    return Baseline(
        ctrl,
        settings,
        records=_records,
        native_what=f"{what} per solve (retries included)",
        guarantee=_unicycle_mpc_guarantee,
    )


def _unicycle_cbf(token, spec, w_max, period, overrides) -> Baseline:
    ctrl, settings = _robot_build("cbf", token, spec, w_max, period, overrides, {})
    return Baseline(
        ctrl,
        settings,
        deadlocked=lambda c: c.deadlocked,
        native=lambda c: c.qp_time,
        native_what="OSQP update + solve",
        guarantee=_cbf_guarantee,
    )


def _mpc_baseline(ctrl, settings) -> Baseline:
    what = "fatrop's own time_total" if settings.solver == "fatrop" else "IPOPT t_wall_total"
    return Baseline(
        ctrl,
        settings,
        records=_records,
        native_what=f"{what} per solve (retries included)",
        guarantee=_mpc_guarantee,
    )


def _cbf(backend: str, token: str, preset: str | None = None):
    """The CBF-QP factory; ``preset="nominal"``: :data:`comparisons.cbf_qp.NOMINAL` under the
    run's overrides (the earlier absolute constants, named apart in the tables)."""

    def factory(spec, *, system, w_max, period, u_max, overrides):
        from comparisons import cbf_qp

        if spec.system.robot and backend == "osqp" and preset is None:  # the look-ahead CBF-QP
            return _unicycle_cbf(token, spec, w_max, period, overrides)
        if preset == "nominal":
            overrides = {**cbf_qp.NOMINAL, **overrides}
        ctrl, settings = _build(
            cbf_qp.CBFQPController,
            cbf_qp.CBFQPSettings,
            token,
            spec,
            system=system,
            w_max=w_max,
            period=period,
            u_max=u_max,
            overrides=overrides,
            fixed={"backend": backend},
        )
        what = "OSQP update + solve" if backend == "osqp" else f"{settings.cvxpy_solver} solve_time (cvxpy)"
        if preset == "nominal":
            ctrl.name = f"CBF-QP nominal ({backend})"
        return Baseline(
            ctrl,
            settings,
            deadlocked=lambda c: c.deadlocked,
            native=lambda c: c.qp_time,
            native_what=what,
            guarantee=_cbf_guarantee,
        )

    return factory


@dataclass(frozen=True)
class ReferenceSettings:
    """The minimum-energy reference: shooting intervals, and all certified routes or the planner's."""

    intervals: int = 250
    all_routes: bool = False


class _Reference:
    """The open-loop replay of the minimum-energy reference solved for this run's x0."""

    def __init__(self, spec, settings: ReferenceSettings, system, u_max: float):
        from comparisons.reference import min_energy_reference, minimum_energy_reference

        solve = minimum_energy_reference if settings.all_routes else min_energy_reference
        kw = {"intervals": settings.intervals}
        if system is not None:
            kw["system"] = system
        c0 = time.perf_counter()
        self.result = solve(spec, **kw)
        self.solve_s = time.perf_counter() - c0
        self.replay = self.result.as_controller()
        self.name = "min-energy reference (open loop)"
        self.settings = settings
        self.decisions = [Decision(0.0, self.solve_s, self.result.status)]
        self.u_max = u_max

    def reset(self) -> None:
        pass  # open loop: nothing to forget; the offline solve stays the one decision

    def __call__(self, t: float, x) -> np.ndarray:
        return self.replay(t, x)

    def report(self) -> MethodReport:
        return MethodReport(self.name, settings_dict(self.settings), tuple(self.decisions))

    def notes(self) -> list[str]:
        out = self.replay.notes()
        if math.isfinite(self.u_max) and self.result.peak_u > self.u_max:
            out.append(f"the reference ignores u_max: its peak ‖u‖ {self.result.peak_u:.3g} is clipped")
        return out


def _reference(spec, *, system, w_max, period, u_max, overrides):
    unknown_settings("reference", overrides, ("intervals", "all_routes"))
    return _Reference(spec, ReferenceSettings(**overrides), system, u_max)


def register() -> None:
    """Register the baselines with :mod:`stt_sym.study.methods` (the entry point of this package)."""
    register_method(
        "mpc",
        _mpc("mpc", True),
        description="offset-free tube MPC: disturbance observer, gain range, input share (comparisons.mpc); "
        "robots: offset-free nonlinear MPC of the unicycle (comparisons.unicycle), offset-free MPC of the "
        "double integrator (comparisons.second_order), nonlinear offset-free MPC of the planar arm "
        "(comparisons.planar_arm)",
        robot=ROBOTS,
        robot_worst=("unicycle", "double_integrator"),
    )
    register_method(
        "mpc-nominal",
        _mpc("mpc-nominal", False),
        description="receding-horizon NLP on the nominal model, no disturbance model (comparisons.mpc); "
        "robots: the unicycle's, the double integrator's and the planar arm's MPC without the estimate",
        robot=ROBOTS,
        robot_worst=("unicycle", "double_integrator"),
    )
    register_method(
        "cbf-qp",
        _cbf("osqp", "cbf-qp"),
        description="CLF-CBF-QP on the nominal model, OSQP (comparisons.cbf_qp); robots: the look-ahead "
        "CBF-QP of the unicycle (comparisons.unicycle), the HOCBF-QPs of the double integrator "
        "(comparisons.second_order) and of the planar arm (comparisons.planar_arm)",
        robot=ROBOTS,
        robot_worst=("unicycle", "double_integrator"),
    )
    register_method(
        "cbf-qp-cvxpy",
        _cbf("cvxpy", "cbf-qp-cvxpy"),
        description="CLF-CBF-QP on the nominal model, cvxpy/Clarabel (comparisons.cbf_qp)",
    )
    register_method(
        "cbf-qp-nominal",
        _cbf("osqp", "cbf-qp-nominal", preset="nominal"),
        description="CLF-CBF-QP with the earlier absolute constants (t_c = 80 s), no slack, nominal gain",
    )
    register_method(
        "reference",
        _reference,
        description="open-loop replay of the minimum-energy reference solved for the run's x0",
    )
