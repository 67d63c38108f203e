"""The continuous-time design of a second-order robot's model-free rate loop (docs/design.md §13).

:func:`design_rate_loop` makes the output's task (y = q, the sets unchanged: β = 0), builds the
minimum-effort tube on it (started at the robot's rates, its speed and acceleration capped: the
robot's rungs, gentler after a failure), certifies the tube's continuous conditions, and bounds
the model over the joint box the tube allows (the hull of its proven per-cell kinematics, every
|e_i| < 1) through the robot's :class:`~stt_sym.verify.rate_loop.RateLoopModel`. The law is the
first-order feedforward law on the tube and u = K_v (v − q′), no model;
:func:`stt_sym.verify.rate_loop.check_rate_loop` proves, in continuous time, the tube, the rate
box and the input box for a pair (κ, K_v). The design takes the gentlest K_v of a geometric
ladder that some κ certifies (the stiffest loop a digital implementation must then sample), and
at that K_v the κ with the smallest input bound relative to the box. Where none does, the refusal
is one line with the bounds of the closest pair. A held (sampled) rate loop is refused: its inner
loop is stable only for K_v h / λ_min(M) < 2. The planar arm and the double integrator without a
period go this way (:mod:`stt_sym.synthesis.planar_arm`, :mod:`stt_sym.synthesis.second_order`).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np

from stt_sym.control.law import STTController
from stt_sym.errors import PlanError
from stt_sym.synthesis.routes import build_tube, plan_for_kind
from stt_sym.task.options import LawOptions
from stt_sym.task.second_order import output_task
from stt_sym.task.spec import Spec
from stt_sym.task.task import Task
from stt_sym.verify.certify import certify
from stt_sym.verify.kinematics import kinematics
from stt_sym.verify.rate_loop import RateLoopCheck, RateLoopModel, check_rate_loop

__all__ = ["RateLoopDesign", "design_rate_loop"]

#: The feedforward law's gains κ [1/s] tried.
KAPPAS = (0.5, 1.0, 2.0, 3.0, 5.0, 8.0)
#: The rate gains K_v tried, gentlest first (input units per rate unit).
K_VS = tuple(float(v) for v in np.geomspace(0.3, 3.0e4, 51))


@dataclass(frozen=True)
class RateLoopDesign:
    """A rate-loop design: its tube and law (when a tube was built), the model's bounds over the
    tube's joint box (``head``: one line of them; ``bounds``: the robot's own, e.g.
    :class:`~stt_sym.task.planar_arm.ArmBounds`), the certificate and the verdict."""

    spec: Spec
    robot: object | None
    tube: object | None
    controller: STTController | None
    bounds: object | None
    box: tuple[tuple[float, ...], tuple[float, ...]] | None
    check: RateLoopCheck | None
    certified: bool
    reason: str
    time_s: float
    tried: int = 0
    head: str = ""

    def summary(self) -> str:
        if self.box is None:
            return f"{self.spec.system.model}: no tube ({self.reason})"
        return self.head + ("" if self.check is None else f"\n{self.check.summary()}")

    @property
    def task(self) -> Task:
        return Task(self.spec, self.robot)


def _refuse(spec, reason, t0, **kw) -> RateLoopDesign:
    base = dict(robot=None, tube=None, controller=None, bounds=None, box=None, check=None)
    base.update(kw)
    return RateLoopDesign(spec, certified=False, reason=reason, time_s=time.perf_counter() - t0, **base)


def _choose(tube, model: RateLoopModel, x0, t_end) -> tuple[RateLoopCheck, int]:
    """The certified (κ, K_v) of the module docstring, or the best refusal (the smallest largest
    |u_i|/u_max,i among the pairs whose bounds close); and the number of pairs checked."""
    u_max = np.asarray(model.u_max, dtype=float)
    best, best_score, tried = None, math.inf, 0
    for k_v in K_VS:
        passed = []
        for kappa in KAPPAS:
            chk = check_rate_loop(tube, model, kappa, k_v, x0, t_end)
            tried += 1
            tau = np.asarray(chk.tau_bound, dtype=float)
            score = float(np.max(tau / u_max)) if np.all(np.isfinite(tau)) else math.inf
            if chk.certified:
                passed.append((score, kappa, chk))
            elif score < best_score or best is None:
                best, best_score = chk, score
        if passed:
            return min(passed, key=lambda p: (p[0], p[1]))[2], tried
    return best, tried


def design_rate_loop(
    spec: Spec,
    base_robot,
    model_for_box,
    rungs,
    *,
    rule: str | None = None,
    law: LawOptions | None = None,
    bounds_for_box=None,
    head_for_box=None,
) -> RateLoopDesign:
    """The design and verdict of module docstring; never certifies what is not proven.
    ``base_robot``: the robot (a :class:`~stt_sym.task.second_order.SecondOrderRobot` with β = 0,
    its ``loop`` the integrator the tube is designed on); ``model_for_box(lo, hi)``: its
    :class:`~stt_sym.verify.rate_loop.RateLoopModel` over a joint box; ``rungs``: the tube's
    (max_speed, max_accel) caps tried in turn; ``bounds_for_box`` / ``head_for_box``: the robot's
    own bounds and their one-line summary; ``law``: the law options (their period is refused)."""
    t0 = time.perf_counter()
    name = spec.system.model
    period = (law if law is not None else LawOptions.of(spec)).period
    y_spec = output_task(spec, base_robot).for_sampled_design()
    tube, plan, why = None, None, "no tube"
    for max_speed, max_accel in rungs:
        try:
            s = y_spec.with_options(max_speed=max_speed, max_accel=max_accel)
            plan = plan_for_kind(s, "optimal", rule=rule, system=base_robot.loop)
            tube = build_tube(plan, "optimal")
        except PlanError as exc:
            why = str(exc).split(";")[0]
            continue
        cert = getattr(tube, "certificate", None) or certify(tube, system=base_robot.loop)
        if cert.certified:
            break
        why, tube = f"the joint tube is not certified: {cert.reason}", None
    if tube is None:
        return _refuse(spec, f"{name}: {why}", t0)
    t_end = spec.t_end
    kin = kinematics(tube, t_end)
    lo = tuple((kin.c_min - kin.r_max).min(axis=0).tolist())
    hi = tuple((kin.c_max + kin.r_max).max(axis=0).tolist())
    model = model_for_box(lo, hi)
    chk, tried = _choose(tube, model, spec.state0, t_end)
    k_v, kappa = chk.k_v, chk.kappa
    k = base_robot.m
    robot = dataclasses.replace(base_robot, to_input=lambda x, vv, g=k_v: g * (vv - x[k:]),
                                key=(*base_robot.key, "k_v", k_v), k_v=k_v)  # fmt: skip
    ctrl = STTController(tube, kappa=kappa, law="feedforward", period=None)
    head = head_for_box(lo, hi) if head_for_box is not None else ""
    kw = dict(robot=robot, tube=tube, controller=ctrl, box=(lo, hi), check=chk, tried=tried, head=head,
              bounds=None if bounds_for_box is None else bounds_for_box(lo, hi))  # fmt: skip
    if period is not None:
        return _refuse(
            spec,
            f"{name} at h = {period:g} s: a held model-free rate loop has no certificate here (its inner "
            f"loop is stable only for K_v h / lambda_min(M) < 2, K_v < {2 * model.lam_min / period:.3g} "
            f"{model.gain_unit}, against the continuous design's K_v = {k_v:.4g}); expected no [controller] "
            "period",
            t0, **kw,
        )  # fmt: skip
    if not chk.certified:
        return _refuse(
            spec,
            f"{name}: no gain pair certifies the model-free law ({tried} tried, K_v up to {K_VS[-1]:.3g} "
            f"{model.gain_unit}); the closest, κ = {kappa:g}, K_v = {k_v:.4g}: {chk.reason}",
            t0, **kw,
        )  # fmt: skip
    return RateLoopDesign(spec, certified=True, reason="", time_s=time.perf_counter() - t0, **kw)
