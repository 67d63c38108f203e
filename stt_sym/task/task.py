"""A task as every stage takes it: the problem and its resolved plant model, made once.

:class:`~stt_sym.task.spec.Spec` is what a task file says (S, T, the obstacles, t_c, x0, the
model's name and declarations, and the options of each stage). A :class:`Task` adds the *resolved*
model: the :class:`~stt_sym.task.systems.ControlAffineSystem` object, built-in or the user's own.
It is made once, where a run, a study, an export or a benchmark starts (:func:`as_task`, the one
place a built-in model is built from a spec); every later stage takes the system object from the
task, the plan or the synthesis, never from the spec again.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from stt_sym.errors import SpecError
from stt_sym.task.options import Problem
from stt_sym.task.planar_arm import planar_arm_for
from stt_sym.task.robots import Robot, metric_spec, output_spec, unicycle_for
from stt_sym.task.second_order import second_order_for
from stt_sym.task.spec import Spec, load_spec
from stt_sym.task.systems import ControlAffineSystem, system_for

__all__ = ["Task", "as_task", "load_task"]


@dataclass(frozen=True)
class Task:
    """The problem (``spec``: sets, deadline, start and the file's options) and its model.

    Equal tasks have equal specs and equal systems (a built-in model compares by value, a user's
    own by identity: :class:`~stt_sym.task.systems.ControlAffineSystem`)."""

    spec: Spec
    system: ControlAffineSystem
    #: A robot task (:mod:`stt_sym.task.robots`): the robot itself; ``spec`` and ``system`` are
    #: then its output's task and loop (what every design stage takes), ``stated_spec`` the task as
    #: stated (the robot's own state, its box, the sets over its position).
    robot: Robot | None = None
    stated_spec: Spec | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.spec, Spec):
            raise SpecError(f"task: spec is a {type(self.spec).__name__}; expected a Spec")
        if not isinstance(self.system, ControlAffineSystem):
            raise SpecError(f"task: system is a {type(self.system).__name__}; expected a ControlAffineSystem")
        if self.system.n != self.spec.n:
            raise SpecError(
                f"task: system {self.system.name!r} has {self.system.n} states; the sets have {self.spec.n}"
            )

    @property
    def n(self) -> int:
        return self.spec.n

    @property
    def stated(self) -> Spec:
        """The task as its file states it (for a robot, over its position; else ``spec``)."""
        return self.stated_spec if self.stated_spec is not None else self.spec

    @property
    def metrics_spec(self) -> Spec:
        """What a run is judged against: the stated task, a robot's obstacles grown by its body."""
        return self.spec if self.robot is None else metric_spec(self.stated_spec, self.robot)

    @property
    def t_c(self) -> float:
        return self.spec.t_c

    @property
    def problem(self) -> Problem:
        """The problem alone (S, T, the obstacles, t_c, x0): :class:`~stt_sym.task.options.Problem`."""
        return Problem.of(self.spec)


#: The robot models and what makes each robot from its task (``system.model``).
_ROBOTS = {"unicycle": unicycle_for, "double_integrator": second_order_for, "planar_arm": planar_arm_for}


def robot_for(spec: Spec) -> Robot:
    """The robot a robot task names, with its body, offset and input box (one line on bad values)."""
    return _ROBOTS[spec.system.model](spec)


def as_task(spec: Spec | Task, system: ControlAffineSystem | None = None) -> Task:
    """The task of ``spec`` on ``system`` (default: the built-in model the spec names, with its
    ``[system]`` declarations and ``controller.input_map``). A :class:`Task` is returned as it
    is, or on ``system`` when one is given."""
    if isinstance(spec, Task):
        if system is None or system == spec.system:
            return spec
        if spec.robot is not None:
            raise SpecError("task: a robot task's loop is its robot's; expected no other system")
        return Task(spec.spec, system)
    if spec.system.robot:
        if system is not None:
            raise SpecError(
                f"task: model {spec.system.model!r} is a built-in robot; expected no system object beside it"
            )
        robot = robot_for(spec)
        return Task(output_spec(spec, robot), robot.loop, robot, spec)
    return Task(spec, system if system is not None else system_for(spec))


def load_task(path: str | Path, system: ControlAffineSystem | None = None) -> Task:
    """A task file (:func:`~stt_sym.task.spec.load_spec`) as a :class:`Task`."""
    return as_task(load_spec(path), system)
