"""The design of a second-order robot's held loop (docs/design.md §13).

:func:`design_second_order` makes the output's task (:mod:`stt_sym.task.second_order`), builds the
minimum-effort tube on it, started at the robot's velocity with its speed and acceleration capped
(``tube.max_speed``, ``tube.max_accel``), certifies it (continuous conditions and the held loop)
and chooses the law: low-gain feedforward and soft laws, the admissible one with the smallest
certified peak |u| relative to the box (:func:`stt_sym.verify.second_order.check_second_order`).
The dead-beat gains of the first-order design (κ ≈ 1/h) would need |u| ≈ 2κD/... far above a
typical acceleration box, so the gains tried here are 0.3–2 s⁻¹. When a rung of caps gives no
admissible law, the next, slower and gentler, is tried. Every refusal is one line.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np

from stt_sym.control.law import Law, STTController
from stt_sym.errors import PlanError, SpecError
from stt_sym.synthesis.pipeline import Synthesis
from stt_sym.synthesis.routes import build_tube, plan_for_kind
from stt_sym.task.checks import check_period
from stt_sym.task.spec import Spec
from stt_sym.task.task import Task, as_task
from stt_sym.tubes.optimal import required_speed
from stt_sym.verify.certify import certify
from stt_sym.verify.sampled import certify_sampled
from stt_sym.verify.second_order import SecondOrderCheck, check_second_order

__all__ = ["SecondOrderDesign", "design_second_order", "second_order_spec"]

#: The tube's caps, as fractions of the speed budget v_max − λ w̄ and of u_max − w̄, tried in turn
#: (slower and gentler for the input bound; the last, harder one for a deadline the others miss).
RUNGS = ((0.9, 0.6), (0.75, 0.4), (0.6, 0.25), (0.95, 0.85))
#: Candidate laws (shape, κ): the feedforward law's κ [1/s], the soft law's force κ [m/s].
CANDIDATES = (
    ("feedforward", (0.3, 0.5, 0.8, 1.2, 2.0)),
    ("soft", (0.02, 0.05, 0.1, 0.2)),
)


@dataclass(frozen=True)
class SecondOrderDesign:
    """A certified (or refused) design: the output's task, its synthesis and the extra checks."""

    task: Task
    synthesis: Synthesis | None
    check: SecondOrderCheck | None
    reason: str
    time_s: float
    tried: int

    @property
    def certified(self) -> bool:
        return self.synthesis is not None and self.check is not None and self.check.certified

    @property
    def robot(self):
        return self.task.robot


def second_order_spec(spec: Spec, period: float | None, w_max: float | None) -> Spec:
    """``spec`` with the design's period and w̄ (the robot's loop is built from them)."""
    c, d = spec.controller, spec.disturbance
    if period is not None:
        check_period(period, "--period")
        c = dataclasses.replace(c, period=float(period))
    if w_max is not None:
        d = dataclasses.replace(d, bound=float(w_max))
    return dataclasses.replace(spec, controller=c, disturbance=d)


def _refuse_early(spec: Spec, robot) -> None:
    period = spec.controller.period
    if period is None:
        raise SpecError(
            "system.model='double_integrator': the held design needs a period; expected [controller] period "
            "or --period H (without one: the continuous rate-loop design, design_continuous)"
        )
    law = spec.controller.law
    if law not in ("auto", "feedforward", "soft"):
        raise SpecError(
            f"controller.law={law!r}: a double integrator's input bound needs a law with bounded ψ' "
            "(feedforward or soft); expected auto, feedforward or soft"
        )
    w = robot.w_bar
    for i, u in enumerate(robot.u_max):
        if not u > w:
            raise PlanError(
                f"u_max = {u:g} <= w̄ = {w:g}: the disturbance can out-push every input (u{i + 1})"
            )


#: The continuous design's tube caps: fractions of v_max (speed, at least 1.02 times what the
#: distance needs) and of u_max − w̄ (acceleration: |u_i| ≤ max(|u_i(0)|, |v̇_i| + w̄)), tried in turn.
CONTINUOUS_RUNGS = ((0.9, 0.9), (0.75, 0.7), (0.6, 0.5), (0.95, 0.95))


def design_continuous(spec: Spec, *, rule: str | None = None):
    """The continuous-time design of a double-integrator task (no period): the model-free rate
    loop u = K_v (v − q′) on the tube over y = q (:func:`stt_sym.synthesis.rate_loop.design_rate_loop`,
    M = I). Raises PlanError when the distance cannot be crossed within v_max by t_c."""
    from stt_sym.synthesis.rate_loop import design_rate_loop
    from stt_sym.task.second_order import double_integrator_rate_model, rate_loop_robot

    task = as_task(spec)
    robot = rate_loop_robot(task.robot)
    k, w = robot.m, robot.w_bar
    v_max = min(robot.v_max)
    from stt_sym.task.second_order import output_task

    probe = plan_for_kind(
        output_task(spec, robot).for_sampled_design(), "optimal", rule=rule, system=robot.loop
    )
    need = required_speed(probe)
    if need >= v_max:
        raise PlanError(
            f"v_max = {v_max:g} cannot cross {need * spec.t_c:.3g} m by t_c = {spec.t_c:g} s (needs a tube "
            f"speed of {need:.3g} >= v_max)"
        )
    a_budget = min(robot.u_max) - w
    if not a_budget > 0:
        raise PlanError(
            f"u_max = {min(robot.u_max):g} <= w̄ = {w:g}: the disturbance can out-push every input"
        )
    user_v, user_a = spec.tube.max_speed, spec.tube.max_accel
    rungs = tuple(
        (min(user_v, max(fv * v_max, 1.02 * need)), min(user_a, fa * a_budget)) for fv, fa in CONTINUOUS_RUNGS
    )
    model = double_integrator_rate_model(robot)
    return design_rate_loop(
        spec, robot, lambda lo, hi: model, rungs, rule=rule,
        head_for_box=lambda lo, hi: (
            f"double integrator over {k} positions in continuous time: the tube over y = q, u = K_v (v - q') "
            f"(no model), |w| <= {w:g} on the accelerations"
        ),
    )  # fmt: skip


def design_second_order(spec: Spec, *, rule: str | None = None) -> SecondOrderDesign:
    """The held-loop design of a double-integrator task (module docstring); the task's period and
    w̄ are its ``[controller] period`` and ``[disturbance] bound`` (:func:`second_order_spec`).

    Raises SpecError when the task cannot be designed as stated (no period, a law without a
    bounded slope) and PlanError when no design is proven (one line: the first reason)."""
    t0 = time.perf_counter()
    task = as_task(spec)
    robot = task.robot
    _refuse_early(spec, robot)
    h, w = robot.period, robot.w_bar
    base = task.spec
    budget = robot.loop_u_max
    a_budget = min(robot.u_max) - w
    t_c = base.t_c
    plain = base.for_sampled_design()
    # Reachable at all within the speed budget: the largest distance per position over t_c.
    probe = plan_for_kind(plain, "optimal", rule=rule, system=robot.loop)
    need = required_speed(probe)
    dist = need * t_c
    if need >= budget:
        raise PlanError(
            f"v_max = {min(robot.v_max):g} cannot cross {dist:.3g} m by t_c = {t_c:g} s (needs a tube "
            f"speed of {need:.3g} >= v_max − λw̄ = {budget:.3g})"
        )
    if not np.any(np.asarray(spec.state0[robot.m :])) and 4 * dist / t_c**2 >= a_budget:
        raise PlanError(
            f"u_max = {min(robot.u_max):g} cannot reach: {dist:.3g} m in {t_c:g} s needs a tube "
            "acceleration of "
            f"{4 * dist / t_c**2:.3g} >= {a_budget:.3g} = u_max − w̄ (rest to rest: 4L/t_c²)"
        )
    wy = w * robot.w_gain
    qd0 = np.asarray(spec.state0[robot.m :], dtype=float)
    shapes = [(s, ks) for s, ks in CANDIDATES if spec.controller.law in ("auto", s)]
    best_fail: tuple[float, str] | None = None
    tried = 0
    user_v, user_a = spec.tube.max_speed, spec.tube.max_accel
    for fv, fa in RUNGS:
        v_cap = min(user_v, max(fv * budget, 1.02 * need))
        if v_cap >= budget:
            v_cap = 0.5 * (need + budget)
        a_cap = min(user_a, fa * a_budget)
        y_spec = plain.with_options(max_speed=v_cap, max_accel=a_cap)
        try:
            plan = plan_for_kind(y_spec, "optimal", rule=rule, system=robot.loop)
            tube = build_tube(plan, "optimal")
        except PlanError as exc:
            why = "QP infeasible" if "Infeasible" in str(exc) else str(exc).split(";")[0]
            msg = (
                f"u_max = {min(robot.u_max):g}, v_max = {min(robot.v_max):g}: no minimum-effort tube with "
                f"|ċ| <= {v_cap:.3g} and |c̈| <= {a_cap:.3g} from the robot's start reaches T̂ by "
                f"t_c = {t_c:g} s "
                f"({why})"
            )
            if best_fail is None or best_fail[0] == math.inf:
                best_fail = (math.inf, msg)
            continue
        cert = getattr(tube, "certificate", None) or certify(tube, system=robot.loop)
        if not cert.certified:
            best_fail = best_fail or (math.inf, f"output tube not certified: {cert.reason}")
            continue
        found = None
        for shape, kappas in shapes:
            for kappa in kappas:
                law = Law(shape, kappa)
                tried += 1
                sc = certify_sampled(tube, robot.loop, h, wy, law)
                if not sc.certified:
                    if best_fail is None or (best_fail[0] == math.inf and sc.status != "refused"):
                        best_fail = (math.inf, f"output loop at h = {h:g} s not certified: {sc.reason}")
                    continue
                ctrl = STTController(tube, kappa=kappa, law=shape, period=h, interior=law.interior)
                v0 = ctrl.function(0.0, np.asarray(y_spec.x0, dtype=float), tube.z0)[0].full().ravel()
                chk = check_second_order(tube, robot, law, sc, v0, qd0)
                ratio = float(np.max(np.asarray(chk.u_bound) / np.asarray(robot.u_max)))
                ratio = max(ratio, float(np.max(np.asarray(chk.v_bound) / np.asarray(robot.v_max))))
                if chk.certified:
                    if found is None or ratio < found[0]:
                        found = (ratio, law, sc, chk, ctrl)
                elif best_fail is None or ratio < best_fail[0]:
                    best_fail = (ratio, chk.reason)
        if found is not None:
            _, law, sc, chk, ctrl = found
            notes = (
                f"second order: tube capped at |ċ| <= {v_cap:.3g}, |c̈| <= {a_cap:.3g}, started at q'(0); "
                f"law {law.describe()} (the smallest certified |u| of {tried} candidates)",
            )
            syn = Synthesis(y_spec, plan, tube, ctrl, cert, robot.loop, sc, notes)
            return SecondOrderDesign(task, syn, chk, "", time.perf_counter() - t0, tried)
    reason = best_fail[1] if best_fail else "no candidate"
    return SecondOrderDesign(task, None, None, reason, time.perf_counter() - t0, tried)
