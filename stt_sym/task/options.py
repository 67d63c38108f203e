"""The problem and the options of each stage, as frozen values read from a spec.

A :class:`~stt_sym.task.spec.Spec` holds what a task file says: the problem (S, T, the obstacles,
t_c, x0), the model's declarations and the options of every stage. The classes here split it:
:class:`Problem` is the problem alone, nothing about how it is solved; :class:`PlanOptions`,
:class:`TubeOptions`, :class:`LawOptions` and :class:`SimOptions` are what the planner, the tube,
the law design and a run read of the options (each field named as its key in the file). Each is
made from a spec (or a task) in one call, ``PlanOptions.of(spec)``, and is hashable: a cache keys
a stage's result by the problem and that stage's options, so two tasks that differ only in what a
stage never reads share its result. :func:`spec_of` puts the parts together again.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np

from stt_sym.task.obstacles import Obstacle
from stt_sym.task.spec import (
    Box,
    ControllerSettings,
    SimulationSettings,
    Spec,
    SystemSettings,
    TubeSettings,
    half_width_range,
)

__all__ = ["LawOptions", "PlanOptions", "Problem", "SimOptions", "TubeOptions", "spec_of", "spec_with"]


def _spec(spec: Any) -> Spec:
    """The spec of a spec or a :class:`~stt_sym.task.task.Task`."""
    return spec if isinstance(spec, Spec) else spec.spec


def _values(cls, section) -> dict:
    return {f.name: getattr(section, f.name) for f in fields(cls) if hasattr(section, f.name)}


@dataclass(frozen=True)
class Problem:
    """The reach-avoid-stay problem: reach ``target`` from ``x0`` in ``initial`` by ``t_c``
    avoiding ``unsafe``, and stay."""

    t_c: float
    initial: Box
    target: Box
    unsafe: tuple[Obstacle, ...]
    x0: tuple[float, ...]
    #: A robot's whole initial state and heading target (:mod:`stt_sym.task.robots`); None elsewhere.
    state0: tuple[float, ...] | None = None
    target_heading: tuple[float, float] | None = None

    @classmethod
    def of(cls, spec: Spec) -> Problem:
        s = _spec(spec)
        return cls(s.t_c, s.initial, s.target, s.unsafe, s.x0, s.state0, s.target_heading)

    @property
    def n(self) -> int:
        return self.initial.n


@dataclass(frozen=True)
class PlanOptions:
    """What planning reads (``[tube]``, and ``simulation.horizon``, over which a moving obstacle
    sweeps the box the detours clear): the dimension rule, the transitions Δ, δt and v (the
    closed-form tube a candidate is certified on), the clearance d_U, the target margin, the
    forced sides and the cap on the half-width (it caps the width w the plan is made for)."""

    rule: str
    delta: float
    delta_t: float
    v: float
    d_u: float
    target_margin: float
    sides: tuple[str, ...]
    max_half_width: tuple[float, ...]
    horizon: float

    @classmethod
    def of(cls, spec: Spec, *, rule: str | None = None) -> PlanOptions:
        """The plan options of ``spec``; ``rule`` overrides ``tube.rule``."""
        s = _spec(spec)
        values = {**_values(cls, s.tube), "horizon": s.simulation.horizon}
        return cls(**{**values, "rule": rule or values["rule"]})


@dataclass(frozen=True)
class TubeOptions:
    """What a tube on a plan reads beyond the plan (``[tube]``): the kind, the smooth tube's mode,
    and the minimum-effort program's speed bound and width options."""

    kind: str
    mode: str
    max_speed: float
    width: str
    min_half_width: float | tuple[float, ...] | None
    max_width_rate: float
    width_reward: float
    max_width_factor: float
    max_accel: float = float("inf")
    start_velocity: tuple[float, ...] = ()

    @classmethod
    def of(cls, spec: Spec) -> TubeOptions:
        return cls(**_values(cls, _spec(spec).tube))

    def half_width_range(self, width, max_half_width: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
        """(r_min, r_max) per dimension of the minimum-effort tube's half-width on a plan of width
        ``width`` capped at ``max_half_width`` (:attr:`~stt_sym.task.spec.Spec.half_width_range`)."""
        return half_width_range(width, self.width, self.min_half_width, self.max_width_factor, max_half_width)


@dataclass(frozen=True)
class LawOptions:
    """The law and its design (``[controller]``): the gain, the saturation of |e|, the control
    period, the law's shape, the input box and the input map."""

    kappa: float
    e_max: float
    period: float | None
    law: str
    u_max: float | tuple[float, ...]
    input_map: str
    u_min: float | tuple[float, ...] | None = None

    @classmethod
    def of(cls, spec: Spec) -> LawOptions:
        return cls(**_values(cls, _spec(spec).controller))


@dataclass(frozen=True)
class SimOptions:
    """A run's length (a multiple of t_c) and output step (``[simulation]``)."""

    horizon: float
    dt: float

    @classmethod
    def of(cls, spec: Spec) -> SimOptions:
        return cls(**_values(cls, _spec(spec).simulation))


def spec_of(
    problem: Problem,
    plan: PlanOptions,
    tube: TubeOptions,
    law: LawOptions,
    sim: SimOptions,
    system: SystemSettings | None = None,
) -> Spec:
    """The spec of a problem, the options of every stage and the model's declarations (no
    disturbance; the default name)."""
    if plan.horizon != sim.horizon:
        raise ValueError(f"spec_of: plan horizon {plan.horizon:g}, run horizon {sim.horizon:g}; expected one")
    planned = {f.name: getattr(plan, f.name) for f in fields(plan) if f.name != "horizon"}
    return Spec(
        t_c=problem.t_c,
        initial=problem.initial,
        target=problem.target,
        unsafe=problem.unsafe,
        x0=problem.x0,
        state0=problem.state0,
        target_heading=problem.target_heading,
        system=system if system is not None else SystemSettings(),
        tube=TubeSettings(**planned, **_values(TubeOptions, tube)),
        controller=ControllerSettings(**_values(LawOptions, law)),
        simulation=SimulationSettings(**_values(SimOptions, sim)),
    )


def spec_with(
    spec: Spec,
    *,
    plan: PlanOptions | None = None,
    tube: TubeOptions | None = None,
    law: LawOptions | None = None,
    sim: SimOptions | None = None,
    unsafe: tuple[Obstacle, ...] | None = None,
) -> Spec:
    """``spec`` with the options of the stages given stated in it (checked as a task file's
    are), the rest as they are; ``spec`` itself when they are already its own. A stage given
    options that differ from its spec's states them so: what it carries forward (a plan's spec,
    its width and margins) then says what it was made with. ``unsafe``: other obstacles (e.g.
    the static ones only), with the plan options' forced sides stated for them."""
    tube_values: dict = {}
    if plan is not None:
        tube_values.update({f.name: getattr(plan, f.name) for f in fields(plan) if f.name != "horizon"})
    if tube is not None:
        tube_values.update(_values(TubeOptions, tube))
    horizon = {plan.horizon} if plan is not None else set()
    if sim is not None:
        horizon.add(sim.horizon)
    if len(horizon) > 1:
        raise ValueError(
            f"spec_with: plan horizon {plan.horizon:g}, run horizon {sim.horizon:g}; expected one"
        )
    changes: dict = {} if unsafe is None else {"unsafe": unsafe}
    if tube_values and any(getattr(spec.tube, k) != v for k, v in tube_values.items()):
        changes["tube"] = replace(spec.tube, **tube_values)
    if law is not None and LawOptions.of(spec) != law:
        changes["controller"] = replace(spec.controller, **_values(LawOptions, law))
    sim_values = _values(SimOptions, sim) if sim is not None else {}
    if horizon:
        sim_values["horizon"] = horizon.pop()
    if sim_values and any(getattr(spec.simulation, k) != v for k, v in sim_values.items()):
        changes["simulation"] = replace(spec.simulation, **sim_values)
    return replace(spec, **changes) if changes else spec
