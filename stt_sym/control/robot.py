"""The STT controller of a robot: the loop's law at the robot's output, through its input map.

u(t, x) = clip(to_input(x, v(t, h(x), z))), with v the STT law of the output's loop
(:class:`~stt_sym.control.law.STTController` on the tube of the output) and ``to_input`` the
robot's input transform (the unicycle's (v, ω) = G(θ)⁻¹ v, :mod:`stt_sym.task.robots`). One
CasADi ``Function`` of (t, x, z), as for every STT controller: simulated, differentiated, exported.
The clip to the robot's box is the actuator's own limit; a certified design never reaches it.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import casadi as ca
import numpy as np

from stt_sym.control.law import STTController

__all__ = ["RobotController"]


@dataclass(eq=False)
class RobotController:
    """The robot's controller around the STT controller ``stt`` of its output's loop."""

    stt: STTController
    robot: object  # stt_sym.task.robots.Robot

    def __post_init__(self) -> None:
        what = "offset" if hasattr(self.robot, "loop_note") else "look-ahead"
        self.name = f"{self.stt.name} ({self.robot.name}, {what} {self.robot.offset:.3g} m)"
        self.decisions: list = []

    @property
    def tube(self):
        return self.stt.tube

    @property
    def period(self) -> float | None:
        return self.stt.period

    @property
    def settings(self):
        return self.stt.settings

    def notes(self) -> list[str]:
        r = self.robot
        law = [n for n in self.stt.notes() if not n.startswith("u = ĝ(x)⁻¹ v")]  # the loop's map is 1
        if hasattr(r, "loop_note"):  # a robot that states its own loop (a second-order robot)
            return [*law, r.loop_note()]
        return [
            *law,
            f"{r.name}: tube over the look-ahead point at ℓ = {r.offset:.4g} m; (v, ω) = G(θ)⁻¹ v, "
            "clipped to "
            f"the box [{', '.join(f'{a:g}' for a in r.u_lo)}] … [{', '.join(f'{b:g}' for b in r.u_hi)}]",
        ]

    @cached_property
    def symbols(self):
        """(t, x, z, u, e, violation): the composed law on symbols (x the robot's state)."""
        t, z = ca.SX.sym("t"), ca.SX.sym("z", self.stt.tube.nz)
        x = ca.SX.sym("x", self.robot.n)
        tube = self.stt.tube
        u, e, viol = self.law_on(t, x, z, tube.lower_expr(t, z), tube.upper_expr(t, z), tube.rhs_expr(t, z))
        return t, x, z, u, e, viol

    def law_on(self, t, x, z, lo, up, zdot):
        """(u, e, violation) of the composed law on tube bounds ``lo``, ``up`` given as expressions
        of (t, z), x the robot's state: :attr:`symbols` applies it to the tube's own expressions,
        the C export (:mod:`stt_sym.export.robot`) to the tube piece by piece, with the same
        operations (:meth:`stt_sym.control.law.STTController.law_on`)."""
        r, stt = self.robot, self.stt
        finite = float(np.finfo(float).max)
        x_safe = ca.if_else(ca.fabs(x) <= finite, x, 0.0)  # false for NaN: the law flags y instead
        y = ca.if_else(ca.fabs(x[: r.k]) <= finite, r.output(x_safe), x[: r.k])
        v, e, viol = stt.law_on(t, y, z, lo, up, zdot)
        u = r.to_input(x_safe, v)
        u = ca.fmin(ca.fmax(u, ca.DM(r.u_lo)), ca.DM(r.u_hi))
        u = ca.fmin(ca.fmax(u, -finite), finite)
        return u, e, viol

    @cached_property
    def function(self) -> ca.Function:
        """``stt_robot_controller(t, x, z) -> (u, e, violation)``."""
        t, x, z, u, e, viol = self.symbols
        return ca.Function(
            "stt_robot_controller", [t, x, z], [u, e, viol], ["t", "x", "z"], ["u", "e", "violation"]
        )

    # --- the worst-case disturbance for this method (stt_sym.task.disturbances.Worst) ----------

    def worst_push(self, t, x):
        """The STT's hardest push on the robot's state: the w that drives the output's normalised
        error e = (y − c)/r outward fastest, v = B_wᵀ (∂y/∂x)ᵀ (sign(e_i)/r_i)_i — the held-loop
        certificate's worst case (outward in every output dimension) carried through the output
        map and the way w enters the state (B_w, :meth:`~stt_sym.task.robots.Robot.disturbance_map`).
        The unicycle: sign(e) on x, y and the heading's turn that moves the look-ahead point
        outward, ℓ (−sin θ, cos θ)·(sign(e_i)/r_i); the double integrator: sign(e) on the
        accelerations (ẏ gains β w), 0 on the positions (where w does not act). The plant's
        :meth:`~stt_sym.control.law.STTController.worst_push` is the case y = x, B_w = I."""
        return self._worst_function(t, x)

    @cached_property
    def _worst_function(self) -> ca.Function:
        r = self.robot
        ts, xs = ca.SX.sym("t"), ca.SX.sym("x", r.n)
        y = r.output(xs)
        lo, up = self.stt.tube_bounds_at(ts)
        rate = ca.sign(y - 0.5 * (lo + up)) / ca.fmax(0.5 * (up - lo), 1e-12)
        v = ca.mtimes(ca.mtimes(r.disturbance_map(xs).T, ca.jacobian(y, xs).T), rate)
        return ca.Function("stt_robot_worst_push", [ts, xs], [v])

    def worst_key(self) -> tuple:
        return ("stt robot tube wall", self.stt.tube, self.robot.key or id(self.robot))

    def reset(self) -> None:
        self.decisions = []
        self.stt.reset()

    def advance(self, t: float) -> np.ndarray:
        return self.stt.advance(t)

    def __call__(self, t: float, x) -> np.ndarray:
        z = self.stt.advance(float(t))
        return self.function(t, np.asarray(x, dtype=float), z)[0].full().ravel()
