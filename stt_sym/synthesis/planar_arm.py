"""The planar arm's model-free design and its certificate (docs/design.md §13).

:func:`design_arm` makes the output's task (y = q, the sets unchanged: β = 0), builds the
minimum-effort tube on it (started at the arm's joint rates, its speed and acceleration capped),
certifies the tube's continuous conditions, and bounds the model over the joint box the tube
allows (the hull of its proven per-window kinematics, every |e_i| < 1) and the declared mass
range (:func:`stt_sym.task.planar_arm.arm_bounds`). The law is the first-order feedforward law
on the joint tube and τ = K_v (v − q′), no M, C, G; :func:`stt_sym.verify.arm.check_arm` proves,
in continuous time, the joint tube, the joint-rate box and the torque box for a pair (κ, K_v).
The design takes the gentlest torque gain K_v of a geometric ladder that some κ certifies (the
stiffest loop a digital implementation must then sample), and among the κ that certify at that
K_v the one with the smallest torque bound relative to the box. Where none does, the refusal is
one line with the bounds of the best pair tried. A held (sampled) torque loop is refused: its
inner loop is stable only for K_v h / λ_min(M) < 2.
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
from stt_sym.task.planar_arm import ArmBounds, PlanarArm, arm_bounds, planar_arm_for
from stt_sym.task.second_order import output_task
from stt_sym.task.spec import Spec
from stt_sym.task.task import Task
from stt_sym.verify.arm import ArmCheck, check_arm
from stt_sym.verify.certify import certify
from stt_sym.verify.kinematics import kinematics

__all__ = ["ArmDesign", "design_arm"]

#: The feedforward law's gains κ [1/s] tried.
KAPPAS = (0.5, 1.0, 2.0, 3.0, 5.0, 8.0)
#: The torque gains K_v [N m s/rad] tried, gentlest first.
K_VS = tuple(float(v) for v in np.geomspace(10.0, 3.0e4, 29))
#: Tube caps as fractions of v_max (speed) and of v_max per second (acceleration), tried in turn.
RUNGS = ((0.3, 0.3), (0.5, 0.5), (0.8, 1.0))


@dataclass(frozen=True)
class ArmDesign:
    """The arm's design: its tube and law (when a tube was built), the model's bounds over the
    tube's joint box, the certificate (:class:`~stt_sym.verify.arm.ArmCheck`) and the verdict."""

    spec: Spec
    robot: PlanarArm | None
    tube: object | None
    controller: STTController | None
    bounds: ArmBounds | None
    box: tuple[tuple[float, ...], tuple[float, ...]] | None
    check: ArmCheck | None
    certified: bool
    reason: str
    time_s: float
    tried: int = 0

    def summary(self) -> str:
        b = self.bounds
        if b is None:
            return f"planar arm: no tube ({self.reason})"
        lo, hi = self.box
        head = (
            f"planar arm over the tube's joint box [{lo[0]:.3f}, {hi[0]:.3f}] x [{lo[1]:.3f}, "
            f"{hi[1]:.3f}] rad, "
            f"masses x[{self.spec.system.gain_range[0]:g}, {self.spec.system.gain_range[1]:g}]: eig M in "
            f"[{b.lam_min:.4g}, {b.lam_max:.4g}] kg m^2, |G| <= ({b.gravity[0]:.4g}, "
            f"{b.gravity[1]:.4g}) N m, |C| <= {math.sqrt(3) * b.coriolis:.4g} |q'|"
        )
        return head + ("" if self.check is None else f"\n{self.check.summary()}")

    @property
    def task(self) -> Task:
        return Task(self.spec, self.robot)


def _refuse(spec, reason, t0, **kw) -> ArmDesign:
    base = dict(robot=None, tube=None, controller=None, bounds=None, box=None, check=None)
    base.update(kw)
    return ArmDesign(spec, certified=False, reason=reason, time_s=time.perf_counter() - t0, **base)


def _choose(tube, arm, box, x0, t_end) -> tuple[ArmCheck, int]:
    """The certified (κ, K_v) of the module docstring, or the best refusal (the smallest largest
    |τ_i|/u_max,i among the pairs whose bounds close); and the number of pairs checked."""
    u_max = np.asarray(arm.u_max, dtype=float)
    best, best_score, tried = None, math.inf, 0
    for k_v in K_VS:
        passed = []
        for kappa in KAPPAS:
            chk = check_arm(tube, arm, box, kappa, k_v, x0, t_end)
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


def design_arm(spec: Spec, *, rule: str | None = None, law: LawOptions | None = None) -> ArmDesign:
    """The arm's design and verdict (module docstring); never certifies what is not proven.
    ``law``: the law options (default: the spec's; their period is the design's)."""
    t0 = time.perf_counter()
    base_robot = planar_arm_for(spec)
    period = (law if law is not None else LawOptions.of(spec)).period
    y_spec = output_task(spec, base_robot).for_sampled_design()
    v_max = min(base_robot.v_max)
    tube, plan, why = None, None, "no tube"
    for fv, fa in RUNGS:
        try:
            s = y_spec.with_options(max_speed=fv * v_max, max_accel=fa * v_max)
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
        return _refuse(spec, f"planar_arm: {why}", t0)
    t_end = spec.t_end
    kin = kinematics(tube, t_end)
    lo = tuple((kin.c_min - kin.r_max).min(axis=0).tolist())
    hi = tuple((kin.c_max + kin.r_max).max(axis=0).tolist())
    arm = base_robot
    b = arm_bounds(lo, hi, arm.lengths, arm.masses, arm.gravity, arm.mass_range)
    chk, tried = _choose(tube, arm, (lo, hi), spec.state0, t_end)
    k_v, kappa = chk.k_v, chk.kappa
    arm = dataclasses.replace(arm, k_v=k_v, to_input=lambda x, vv, k=k_v: k * (vv - x[2:]),
                              key=(*arm.key, "k_v", k_v))  # fmt: skip
    ctrl = STTController(tube, kappa=kappa, law="feedforward", period=None)
    kw = dict(robot=arm, tube=tube, controller=ctrl, bounds=b, box=(lo, hi), check=chk, tried=tried)
    if period is not None:
        return _refuse(
            spec,
            f"planar_arm at h = {period:g} s: a held model-free torque loop has no certificate here (its "
            f"inner loop is stable only for K_v h / lambda_min(M) < 2, K_v < {2 * b.lam_min / period:.3g} "
            f"N m s/rad, against the continuous design's K_v = {k_v:.4g}); expected no [controller] period",
            t0, **kw,
        )  # fmt: skip
    if not chk.certified:
        return _refuse(
            spec,
            f"planar_arm: no gain pair certifies the model-free law ({tried} tried, K_v up to {K_VS[-1]:.3g} "
            f"N m s/rad); the closest, κ = {kappa:g}, K_v = {k_v:.4g}: {chk.reason}",
            t0, **kw,
        )  # fmt: skip
    return ArmDesign(spec, certified=True, reason="", time_s=time.perf_counter() - t0, **kw)
