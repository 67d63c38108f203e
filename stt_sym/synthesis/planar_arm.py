"""The planar arm's model-free design and its certificate's verdict (docs/design.md §13).

:func:`design_arm` makes the output's task (y = q, the sets unchanged: β = 0), builds the
minimum-effort tube on it (started at the arm's joint rates, its speed and acceleration capped),
certifies the tube's continuous conditions, and bounds the model over the joint box the tube
allows (the hull of its proven per-window kinematics, every |e_i| < 1) and the declared mass
range (:func:`stt_sym.task.planar_arm.arm_bounds`). The certificate of the model-free torque loop
(:mod:`stt_sym.task.planar_arm`) states |τ_i| ≤ K_v S with K_v S ≥ √(λ_max/λ_min) (‖Ḡ‖ + ‖w̄‖)
for every gain: where that exceeds u_max the design is refused in one line with the numbers.

Where it does not, the rest of the certificate (ē of the output loop with the disturbance S, the
bound of v̇ along the loop, the fixed point S = √cond Φ(S)/(K_v − √3 c_C v̄(S))) is not built: the
design says so and certifies nothing. A held (sampled) torque loop has no certificate here.

The design still chooses a gain, K_v = √3 c_C v̄ + √cond Φ/S* for |s| ≤ S* = 0.2 rad/s with
Φ from the tube's acceleration and the law's feedback (not a proof), so the law can be run
uncertified (``stt-sym run --force``, :func:`stt_sym.sim.arm.simulate_arm`).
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
from stt_sym.verify.certify import certify
from stt_sym.verify.kinematics import kinematics

__all__ = ["ArmDesign", "design_arm"]

#: The inner loop's target |s| ≤ S* [rad/s] the run's gain is chosen for.
S_TARGET = 0.2
#: The output law (feedforward, κ [1/s]) of the run.
KAPPA = 2.0
#: Tube caps as fractions of v_max (speed) and of v_max per second (acceleration), tried in turn.
RUNGS = ((0.3, 0.3), (0.5, 0.5), (0.8, 1.0))


@dataclass(frozen=True)
class ArmDesign:
    """The arm's design: its tube and law (when a tube was built), the model's bounds over the
    tube's joint box, the certificate's least torque bound, and the verdict."""

    spec: Spec
    robot: PlanarArm | None
    tube: object | None
    controller: STTController | None
    bounds: ArmBounds | None
    box: tuple[tuple[float, ...], tuple[float, ...]] | None
    torque_floor: float  # √cond (‖Ḡ‖ + ‖w̄‖): no gain gives the certificate a smaller |τ| bound
    certified: bool
    reason: str
    time_s: float

    def summary(self) -> str:
        b = self.bounds
        if b is None:
            return f"planar arm: no tube ({self.reason})"
        lo, hi = self.box
        return (
            f"planar arm over the tube's joint box [{lo[0]:.3f}, {hi[0]:.3f}] x [{lo[1]:.3f}, "
            f"{hi[1]:.3f}] rad, "
            f"masses x[{self.spec.system.gain_range[0]:g}, {self.spec.system.gain_range[1]:g}]: eig M in "
            f"[{b.lam_min:.4g}, {b.lam_max:.4g}] kg m^2 (cond {b.cond:.4g}), |G| <= ({b.gravity[0]:.4g}, "
            f"{b.gravity[1]:.4g}) N m, |C| <= {math.sqrt(3) * b.coriolis:.4g} |q'|; the model-free "
            "certificate's "
            f"torque bound is at least sqrt(cond) (|G| + |w|) = {self.torque_floor:.4g} N m for every gain; "
            f"run gain K_v = {self.robot.k_v:.4g} N m s/rad (for |s| <= {S_TARGET:g} rad/s, not proven)"
        )

    @property
    def task(self) -> Task:
        return Task(self.spec, self.robot)


def _refuse(spec, reason, t0, **kw) -> ArmDesign:
    base = dict(robot=None, tube=None, controller=None, bounds=None, box=None, torque_floor=math.nan)
    base.update(kw)
    return ArmDesign(spec, certified=False, reason=reason, time_s=time.perf_counter() - t0, **base)


def design_arm(spec: Spec, *, rule: str | None = None, law: LawOptions | None = None) -> ArmDesign:
    """The arm's design and verdict (module docstring); never certifies what is not proven.
    ``law``: the law options (default: the spec's; their period is the design's)."""
    t0 = time.perf_counter()
    base_robot = planar_arm_for(spec)
    period = (law if law is not None else LawOptions.of(spec)).period
    y_spec = output_task(spec, base_robot).for_sampled_design()
    v_max = min(base_robot.v_max)
    np.asarray(spec.state0[2:], dtype=float)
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
    c_min, c_max, _r_min, r_max, cdot, _rdot, cddot, *_ = kin.windows(t_end / 64, 64)
    lo = tuple((c_min - r_max).min(axis=0).tolist())
    hi = tuple((c_max + r_max).max(axis=0).tolist())
    arm = base_robot
    b = arm_bounds(lo, hi, arm.lengths, arm.masses, arm.gravity, arm.mass_range)
    w = arm.w_bar
    g_norm = math.hypot(*b.gravity)
    floor = math.sqrt(b.cond) * (g_norm + math.sqrt(2.0) * w)
    # The run's gain (not a proof): v̄ = max|ċ| + κ r, |v̇| ≤ c̈ + κ (κ r + S*).
    r = float(r_max.max())
    v_bar = cdot.max(axis=0) + KAPPA * r + S_TARGET
    vdot = float(cddot.max()) + KAPPA * (KAPPA * r + S_TARGET)
    phi = b.lam_max * vdot + math.hypot(*b.coriolis_torque(v_bar)) + g_norm + math.sqrt(2.0) * w
    c_c = math.sqrt(3.0) * b.coriolis * float(np.linalg.norm(v_bar))
    k_v = float(c_c + math.sqrt(b.cond) * phi / S_TARGET)
    arm = dataclasses.replace(arm, k_v=k_v, to_input=lambda x, vv, k=k_v: k * (vv - x[2:]),
                              key=(*arm.key, "k_v", k_v))  # fmt: skip
    ctrl = STTController(tube, kappa=KAPPA, law="feedforward", period=None)
    u_max = min(arm.u_max)
    kw = dict(robot=arm, tube=tube, controller=ctrl, bounds=b, box=(lo, hi), torque_floor=floor)
    if period is not None:
        return _refuse(
            spec,
            f"planar_arm at h = {period:g} s: a held model-free torque loop has no certificate here (its "
            f"inner loop is stable only for K_v h / lambda_min(M) < 2, K_v < {2 * b.lam_min / period:.3g} "
            f"N m s/rad, against K_v = {k_v:.4g} for |s| <= {S_TARGET:g} rad/s); expected no "
            "[controller] period",
            t0, **kw,
        )  # fmt: skip
    if floor > u_max:
        return _refuse(
            spec,
            f"planar_arm: the model-free certificate's torque bound is at least sqrt(cond M) (|G| + |w|) = "
            f"{floor:.4g} N m for every gain > u_max = {u_max:g} N m (cond M = {b.cond:.4g} over the tube's "
            f"joint box and masses x[{arm.mass_range[0]:g}, {arm.mass_range[1]:g}], |G| <= "
            f"({b.gravity[0]:.3g}, "
            f"{b.gravity[1]:.3g}) N m)",
            t0, **kw,
        )  # fmt: skip
    return _refuse(
        spec,
        f"planar_arm: the torque floor {floor:.4g} N m fits u_max = {u_max:g} N m, but the rest of the "
        "model-free certificate (the output loop's e-bound with |s| <= S, the bound of v' along the loop, "
        "the fixed point of S) is not built; nothing is certified",
        t0, **kw,
    )  # fmt: skip
