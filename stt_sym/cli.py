"""Command-line interface: ``stt-sym check | run | demo | compare | methods | codegen | derivatives | specs``.

Exit codes: 0 success (tube certified and, for ``run``, task satisfied); 1 valid input but no
certified plan, the tube not certified (or undecided), the integration failed or the task not
met, or (``compare``) some runs ended in error; 2 invalid input. Every failure is one line on
stderr, and nothing is written (``compare`` keeps the journal of the runs that finished).
A SPEC argument is a TOML file or the name of a built-in task (``stt-sym specs`` lists them).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import shutil
import sys
import tempfile
from contextlib import contextmanager
from pathlib import Path

from stt_sym.errors import PlanError, SpecError
from stt_sym.study.report import write_json, write_trajectory
from stt_sym.task.checks import check_bound, check_period, check_u_max
from stt_sym.task.spec import (
    INPUT_MAPS,
    LAWS,
    SMOOTH_MODES,
    TUBE_KIND_CHOICES,
    DisturbanceSettings,
    Spec,
    builtin_spec_path,
    builtin_specs,
    load_spec,
)

EXIT_OK, EXIT_FAILED, EXIT_INVALID = 0, 1, 2

#: The variants of the demo: (kind, mode); the paper mode is reported, not guaranteed.
DEMO_VARIANTS = (
    ("smooth", "paper"),
    ("smooth", "guarded"),
    ("closed-form", None),
    ("circumvent", None),
    ("optimal", None),
)
#: Demo disturbance: seeded random, ‖w‖∞ ≤ 1 m/s (≈ 36 % of the tube's peak speed; paper/NOTES.md).
DEMO_DISTURBANCE = DisturbanceSettings(kind="random", bound=1.0, frequency=0.2, seed=1)
#: The baselines beside the STT variants (method tokens, registered by ``comparisons``): MPC
#: (fatrop, its solver compiled once and cached) and the CBF-QP (OSQP), with their tuned defaults,
#: in the same held loop as the sampled STT rows (same period, plant, x0 and disturbance
#: realisation, told the same w̄). They have no continuous-time form, so no "ideal" rows.
DEMO_BASELINES = ("mpc", "cbf-qp")


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit code 2
        self.exit(EXIT_INVALID, f"stt-sym: error: {message}\n")


def resolve_spec(arg: str) -> Spec:
    path = Path(arg)
    if not path.exists() and arg in builtin_specs():
        path = builtin_spec_path(arg)
    return load_spec(path)


#: What each robot model's tasks take (the refusal of :func:`_no_robot` names them).
_ROBOT_COMMANDS = {
    "unicycle": "`check`, `run`, `codegen` or `compare`",
    "double_integrator": "`check`, `run`, `codegen` or `compare`",
    "planar_arm": "`check`, `run`, `codegen --force` or `compare`",
}


def _no_robot(spec: Spec, command: str) -> Spec:
    """``spec``, refused in one line for a command that has no robot path yet."""
    if spec.system.robot:
        raise SpecError(
            f"system.model={spec.system.model!r}: `stt-sym {command}` does not take this robot's tasks yet; "
            f"expected {_ROBOT_COMMANDS.get(spec.system.model, '`check` or `run`')}"
        )
    return spec


@contextmanager
def staged_output(out: Path):
    """Write into a temporary folder and move the files into ``out`` only when all succeeded."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise SpecError(f"--out={out}: exists and is not a folder; expected a folder to write into")
    parent = out.resolve().parent
    parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=parent))
    try:
        yield tmp
        out.mkdir(parents=True, exist_ok=True)
        for item in tmp.iterdir():
            dest = out / item.name
            if dest.is_dir():
                shutil.rmtree(dest)
            elif dest.exists():
                dest.unlink()
            shutil.move(str(item), str(dest))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _progress_bar(total_label: str, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(
        total=100,
        desc=total_label,
        unit="%",
        leave=False,
        file=sys.stderr,
        bar_format="{desc}: {percentage:3.0f}%|{bar}| {elapsed}",
    )


def _run_task(spec: Spec, kind: str | None, mode: str | None, *, period: float | None, w_max: float | None):
    """The task of ``stt-sym run``, as a study states one of its rows: the STT token of the tube
    kind asked (``stt-auto`` for kind auto), held at ``period`` or, without one, its ``-ideal``
    twin in continuous time (output every ``simulation.dt``); the spec's own x0, disturbance and
    input box, designs told ``w_max`` (None: the disturbance's bound); certified, its result kept."""
    from stt_sym.study.tasks import RunTask

    return RunTask(
        spec,
        f"stt-{kind or spec.tube.kind}" + ("" if period is not None else "-ideal"),
        None,
        bound=spec.disturbance.bound,
        period=spec.simulation.dt if period is None else period,
        u_max=spec.controller.u_max,
        settings=(("mode", mode),) if mode else (),
        case=spec.name,
        certify=True,
        keep=True,
        w_max=w_max,
    )


def _run_one(task, *, show_progress: bool):
    """(method, output) of ``task`` run as a study runs a row (:func:`stt_sym.study.execution.run_one`:
    the method registry, the one loop, the row), with a progress bar. An input box no design fits
    is refused here (a study runs the design without the box, clipped)."""
    from stt_sym.errors import InputBoxError
    from stt_sym.study.execution import run_one
    from stt_sym.study.tasks import task_synthesis

    syn = task_synthesis(task)  # memoised: the run's method is made from this very synthesis
    if syn.box_refusal is not None:
        raise InputBoxError(syn.box_refusal)
    bar = _progress_bar(f"simulating {syn.label}", show_progress)
    try:
        return run_one(task, (lambda f: bar.update(round(100 * f) - bar.n)) if bar else None)
    finally:
        if bar:
            bar.close()


def _result_dict(spec: Spec, syn, cert, sampled, out) -> dict:
    """result.json of ``run``: the run's result, its synthesis ``syn`` with the tube's certificate
    ``cert`` and the held loop's ``sampled`` (None in continuous time), and what its row says of
    the certificate."""
    return out.result.to_dict(
        task=spec.name,
        tube=syn.tube.kind,
        tube_mode=getattr(syn.tube, "mode", None),
        tube_certified=cert.certified,
        certificate=cert.to_dict(),
        plan=syn.plan.to_dict(),
        disturbance=out.row.disturbance,
        kappa=syn.controller.kappa,
        law=syn.controller.law,
        period=syn.period,
        sampled_certificate=sampled.to_dict() if sampled else None,
        planner_notes=list(syn.notes),
        certificate_violated=out.row.certificate_violated,
    )


def _figures(spec, results, folder: Path) -> None:
    from stt_sym.study import plotting

    plotting.save(plotting.plot_plane(spec, results), folder / "plane")
    plotting.save(plotting.plot_dimensions(spec, results[0]), folder / "tube_per_dimension")
    plotting.save(plotting.plot_input_norms(spec, results), folder / "input_norm")


# --- commands ----------------------------------------------------------------------------------


def _period_args(args, spec: Spec) -> tuple[float | None, float]:
    """(period, w̄) from --period/--w-max, the spec's [controller] period and [disturbance] bound."""
    period = getattr(args, "period", None)
    if period is not None:
        check_period(period, "--period")
    w = getattr(args, "w_max", None)
    if w is not None:
        check_bound(w, "--w-max", t_end=spec.t_end)
    period = period if period is not None else spec.controller.period
    return period, (spec.disturbance.bound if w is None else w)


def _controller_args(args, spec: Spec) -> Spec:
    """The spec with --u-max / --law / --input-map / --no-period applied to its [controller] section."""
    changes = {}
    if getattr(args, "no_period", False):
        if getattr(args, "period", None) is not None:
            raise SpecError(f"--no-period with --period={args.period:g}: expected one of them")
        changes["period"] = None
    if getattr(args, "u_max", None) is not None:
        changes["u_max"] = check_u_max(args.u_max, "--u-max")
    if getattr(args, "law", None) is not None:
        changes["law"] = args.law
    if getattr(args, "input_map", None) is not None:
        changes["input_map"] = args.input_map
    return (
        dataclasses.replace(spec, controller=dataclasses.replace(spec.controller, **changes))
        if changes
        else spec
    )


def _box_needs_period(spec: Spec, period: float | None) -> None:
    if spec.system.robot:  # a robot's box is its actuators' (clipped); certified only with a period
        return
    if period is None and math.isfinite(spec.controller.u_max):
        raise SpecError(
            f"--u-max={spec.controller.u_max:g}: the input box is designed for the held loop; give --period H"
        )


def _note_sample_cap(spec: Spec) -> None:
    """check certifies a tube and simulates nothing; where `run` would refuse the task's sampling
    (more samples than the cap), it says so beside the certificate."""
    from stt_sym.sim.simulate import check_sample_count

    try:
        check_sample_count(spec.t_end, spec.simulation.dt)
    except SpecError as exc:
        print(f"note: run refuses this task's sampling: {exc}")


def cmd_check(args) -> int:
    from stt_sym.synthesis.pipeline import synthesize

    spec = _controller_args(args, resolve_spec(args.spec))
    if spec.system.model == "double_integrator" and _period_args(args, spec)[0] is not None:
        return _check_second_order(args, spec)
    if spec.system.model in ("planar_arm", "double_integrator"):
        return _check_rate_loop(args, spec)
    period, w = _period_args(args, spec)
    _box_needs_period(spec, period)
    syn = synthesize(spec, kind=args.tube, mode=args.mode, rule=args.rule, period=period, w_max=w)
    gain, loop_box = 1.0, None
    if spec.system.robot:  # the design's loop: its disturbance gain and its own box
        from stt_sym.task.task import as_task

        robot_task = as_task(spec)
        gain, loop_box = robot_task.robot.w_gain, robot_task.spec.controller.u_max
        print(_robot_line(robot_task.robot, w))
    print(syn.plan.table())
    cert = syn.certificate
    if hasattr(syn.tube, "centre"):
        print()
        print(syn.tube.describe())
    print()
    print(cert.summary())
    if not cert.certified:
        print(f"stt-sym: not certified: {cert.reason}", file=sys.stderr)
    _note_sample_cap(spec)
    if period is None:
        for note in syn.notes:
            print(f"planner: {note}")
        return EXIT_OK if cert.certified else EXIT_FAILED
    from stt_sym.synthesis.law_design import largest_disturbance, largest_period, scaled_family

    sc = syn.sampled
    print()
    for note in syn.notes:
        print(f"planner: {note}")
    print(sc.summary())
    if sc.status != "refused":
        # Limits of the law chosen at h: over periods its κ scales as designed (κ h fixed).
        law = syn.controller.law_spec
        # The same box as the certificate: a limit counts only where the certified peak fits it.
        box = spec.controller.u_max
        family = scaled_family(law, period, spec.controller.kappa)
        if loop_box is not None:
            box = loop_box
        lp = largest_period(syn.tube, syn.system, w * gain, family, u_max=box)
        ld = largest_disturbance(syn.tube, syn.system, period, law, u_max=box)
        ld = dataclasses.replace(ld, value=ld.value / gain)
        flag = {True: "", False: " (non-monotone)"}
        if not lp.scanned:  # a deadline too long to scan periods
            print(f"  largest certified period at w̄ = {w:g}: not scanned ({lp.note})")
        else:
            print(f"  largest certified period at w̄ = {w:g}: {lp.value:.4g} s{flag[lp.monotone]}")
        print(f"  largest certified w̄ at h = {period:g} s: {ld.value:.4g}{flag[ld.monotone]}")
    if not sc.certified:
        print(f"stt-sym: not certified at h = {period:g} s: {sc.reason}", file=sys.stderr)
    return EXIT_OK if cert.certified and sc.certified else EXIT_FAILED


def _second_order_design(args, spec: Spec):
    """(spec, design) of a double-integrator task with --period / --w-max applied; one line when
    it cannot be designed (SpecError: exit 2) or nothing is proven (PlanError: exit 1)."""
    from stt_sym.synthesis.second_order import design_second_order, second_order_spec

    if getattr(args, "tube", None) not in (None, "auto", "optimal"):
        raise SpecError(
            f"--tube={args.tube}: a double integrator's tube is the minimum-effort tube (started at its "
            "velocity, its acceleration bounded); expected optimal or auto"
        )
    period, w = _period_args(args, spec)
    spec = second_order_spec(spec, period, w)
    if spec.controller.period is None:
        raise SpecError(
            "system.model='double_integrator': this command takes the held design; expected [controller] "
            "period or --period H (`check` and `run` take the continuous rate-loop design without one)"
        )
    return spec, design_second_order(spec, rule=getattr(args, "rule", None))


def _second_order_line(robot, w: float) -> str:
    ell = ", ".join(f"{a:.4g}" for a in robot.ell)
    return (
        f"robot: double integrator over {robot.m} positions; the tube is over y = q + β q′ (β = h/2 = "
        f"{robot.beta:.4g} s), u = (v − q′)/λ (λ = h = {robot.lam:.4g} s): obstacles grown and T shrunk by "
        f"ℓ = β v_max = ({ell}) (+ body radius {robot.body_radius:g}), the loop's drift |δ| <= h "
        "u_max/2 + h w̄ = "
        f"{robot.drift:.4g}, its w̄_y = β w̄ = {w * robot.w_gain:.4g}, its box |v_i| <= v_max − λw̄ = "
        f"{robot.loop_u_max:.4g}"
    )


def _check_second_order(args, spec: Spec) -> int:
    """``stt-sym check`` on a double-integrator task: the tube, its certificates and the extra
    proven checks (velocity, input, offset), or the one-line refusal."""
    spec, design = _second_order_design(args, spec)
    robot = design.robot
    print(_second_order_line(robot, robot.w_bar))
    print(f"design: {design.tried} laws tried in {design.time_s:.3g} s")
    if not design.certified:
        print(f"stt-sym: not certified: {design.reason}", file=sys.stderr)
        return EXIT_FAILED
    syn = design.synthesis
    print(syn.plan.table())
    print()
    print(syn.tube.describe())
    print()
    print(syn.certificate.summary())
    print()
    for note in syn.notes:
        print(f"planner: {note}")
    print(syn.sampled.summary())
    print(design.check.summary())
    _note_sample_cap(spec)
    return EXIT_OK


def _simulate_robot(task, ctrl, label: str, quiet: bool):
    """The robot's held loop (:func:`stt_sym.sim.robot.simulate_robot`), with a progress bar unless
    ``quiet``."""
    from stt_sym.sim.robot import simulate_robot

    bar = _progress_bar(f"simulating {label}", not quiet)
    try:
        return simulate_robot(
            task, ctrl, progress=(lambda f: bar.update(round(100 * f) - bar.n)) if bar else None
        )
    finally:
        if bar:
            bar.close()


def _print_robot_run(result, errors: str) -> None:
    """The summary line of a robot's ``run`` (``errors`` from max |e| on) and the run's notes."""
    m = result.metrics
    print(
        f"{result.method}: task met: {'yes' if result.satisfied else 'no'}; reached T at "
        f"{'-' if m.reach_time is None else f'{m.reach_time:.4g} s'}; min clearance of the body "
        f"{m.min_clearance:.4g} m (between samples: {m.between_samples}); max |e| {errors}"
    )
    for note in result.notes:
        print(f"note: {note}")


def _run_second_order(args, spec: Spec) -> int:
    """``stt-sym run`` on a double-integrator task: the held design, the robot simulated in its own
    state (q, q′) at the period, judged at its position; an independent check that q′ and u stayed
    in their boxes (u from the law before the actuator's clip) and |e| within ē."""
    import numpy as np

    from stt_sym.control.robot import RobotController
    from stt_sym.sim.robot import write_robot_trajectory
    from stt_sym.sim.simulate import check_sample_count

    if args.continuous:
        raise SpecError("--continuous: a double integrator's bounds are proven for the held loop only")
    period, _ = _period_args(args, spec)
    check_sample_count(spec.t_end, period if period is not None else spec.simulation.dt)
    _check_out(Path(args.out))
    spec, design = _second_order_design(args, spec)
    robot = design.robot
    if not design.certified:
        print(_second_order_line(robot, robot.w_bar))
        print(f"stt-sym: not certified: {design.reason}", file=sys.stderr)
        return EXIT_FAILED
    syn, chk = design.synthesis, design.check
    task = design.task
    ctrl = RobotController(syn.controller, robot)
    result = _simulate_robot(task, ctrl, f"{syn.label} ({robot.name})", args.quiet)
    traj = result.trajectory
    k, h = robot.m, robot.period
    q, qd, u = traj.x[:, :k], traj.x[:, k:], traj.u
    # The law's command and the input before the clip, from the samples (independent of the sim).
    y = q + robot.beta * qd
    F = syn.controller.function.map(traj.t.size)
    v = np.asarray(F(traj.t[None, :], y.T, traj.z.T)[0].full()).T
    u_raw = (v - qd) / robot.lam
    # Between samples q′ is (1 − τ/h) q′_k + (τ/h)(q′_k + h u_k) + ∫w (a straight line plus ∫w).
    qd_between = np.maximum(np.abs(qd), np.abs(qd + h * u)) + h * robot.w_bar
    peak = {
        "velocity_samples": np.nanmax(np.abs(qd), axis=0).tolist(),
        "velocity_between_samples": np.nanmax(qd_between[:-1], axis=0).tolist(),
        "input_before_clip": np.nanmax(np.abs(u_raw), axis=0).tolist(),
        "input_applied": np.nanmax(np.abs(u), axis=0).tolist(),
        "offset": np.nanmax(np.abs(q - y), axis=0).tolist(),
        "e": np.nanmax(np.abs(traj.e), axis=0).tolist(),
    }
    v_max, u_max = np.asarray(robot.v_max), np.asarray(robot.u_max)
    violated = None
    checks = (
        ("|q'", peak["velocity_between_samples"], v_max, "v_max"),
        ("|u", peak["input_before_clip"], u_max, "u_max"),
        ("|u", peak["input_before_clip"], np.asarray(chk.u_bound) + 1e-9, "the certified ū"),
        ("|q'", peak["velocity_samples"], np.asarray(chk.v_bound) + 1e-9, "the certified v̄"),
        ("|e", peak["e"], np.asarray(syn.sampled.e_bar) + 1e-6, "ē"),
    )
    for name, got, bound, what in checks:
        for i, (g, b) in enumerate(zip(got, bound)):
            if not g <= b:
                violated = f"{name}{i + 1}| = {g:.4g} > {what} = {b:.4g}"
                break
        if violated:
            break
    data = result.to_dict(
        task=spec.name,
        robot=robot.name,
        period=h,
        beta=robot.beta,
        lam=robot.lam,
        ell=list(robot.ell),
        body_radius=robot.body_radius,
        tube=syn.tube.kind,
        tube_certified=syn.certificate.certified,
        certificate=syn.certificate.to_dict(),
        held_certificate=syn.sampled.summary(),
        held_certified=syn.sampled.certified,
        e_bar=list(syn.sampled.e_bar),
        second_order=chk.to_dict(),
        measured=peak,
        design_time_s=design.time_s,
        certificate_violated=violated,
    )
    with staged_output(Path(args.out)) as tmp:
        write_json(tmp / "result.json", data)
        write_robot_trajectory(tmp / "trajectory.csv", traj, robot)
        from stt_sym.study import plotting

        plotting.save(plotting.plot_second_order(spec, result, robot, chk), tmp / "plane")

    def f(xs):
        return "(" + ", ".join(f"{x:.3f}" for x in xs) + ")"

    print(_second_order_line(robot, robot.w_bar))
    print(design.check.summary())
    _print_robot_run(
        result,
        f"{f(peak['e'])} <= ē {f(syn.sampled.e_bar)}; max |q'| {f(peak['velocity_between_samples'])} "
        f"(between samples) <= {f(chk.v_bound)}; max |u| {f(peak['input_before_clip'])} <= {f(chk.u_bound)}",
    )
    if violated:
        print(f"stt-sym: certificate violated: {violated}", file=sys.stderr)
        return EXIT_FAILED
    if not result.satisfied:
        print(f"stt-sym: task not met: {_why_not(result)}", file=sys.stderr)
    return EXIT_OK if result.satisfied else EXIT_FAILED


def _rate_loop_design(args, spec: Spec):
    """(spec, design) of a continuous-time rate-loop task (a planar arm; a double integrator without
    a period) with --period / --w-max applied (docs/design.md §13)."""
    from stt_sym.synthesis.second_order import second_order_spec

    if getattr(args, "tube", None) not in (None, "auto", "optimal"):
        raise SpecError(
            f"--tube={args.tube}: a second-order robot's tube is the minimum-effort tube; expected optimal "
            "or auto"
        )
    _period_args(args, spec)
    spec = second_order_spec(spec, getattr(args, "period", None), getattr(args, "w_max", None))
    if spec.system.model == "planar_arm":
        from stt_sym.synthesis.planar_arm import design_arm

        return spec, design_arm(spec, rule=getattr(args, "rule", None))
    from stt_sym.synthesis.second_order import design_continuous

    return spec, design_continuous(spec, rule=getattr(args, "rule", None))


def _check_rate_loop(args, spec: Spec) -> int:
    """``stt-sym check`` on a rate-loop task: the model's bounds over the tube's joint box and
    the model-free certificate's verdict; a refusal is one line on stderr (exit 1)."""
    spec, design = _rate_loop_design(args, spec)
    if design.box is not None:
        print(design.summary())
    if not design.certified:
        print(f"stt-sym: not certified: {design.reason}", file=sys.stderr)
        return EXIT_FAILED
    print(f"certified: {design.robot.loop_note()}")
    return EXIT_OK


def _mass_scale(args, spec: Spec) -> float:
    """``--mass-scale`` of a planar-arm task (default 1), inside the declared mass range."""
    scale = getattr(args, "mass_scale", None)
    if scale is None:
        return 1.0
    check_bound(scale, "--mass-scale", t_end=spec.t_end)
    lo, hi = spec.system.gain_range
    if not lo <= scale <= hi:
        raise SpecError(
            f"--mass-scale={scale:g}: outside the declared mass range [{lo:g}, {hi:g}] (system.gain_range)"
        )
    return float(scale)


def _run_rate_loop(args, spec: Spec) -> int:
    """``stt-sym run`` on a rate-loop task: refused as ``check`` refuses, unless ``--force``; then
    the design's law on the robot (an arm: masses × ``--mass-scale``) in continuous time, judged
    at the samples (between them the certificate, where there is one, keeps the tube)."""
    if getattr(args, "mass_scale", None) is not None:
        check_bound(args.mass_scale, "--mass-scale", t_end=spec.t_end)
    _check_out(Path(args.out))
    spec, design = _rate_loop_design(args, spec)
    if design.robot is None or (not design.certified and not args.force):
        print(
            f"stt-sym: not certified: {design.reason}"
            + ("" if design.robot is None else " (--force to run anyway)"),
            file=sys.stderr,
        )
        return EXIT_FAILED
    from stt_sym.sim.arm import simulate_arm

    scale = 1.0 if args.mass_scale is None else float(args.mass_scale)
    if spec.system.model != "planar_arm" and scale != 1.0:
        raise SpecError(
            f"--mass-scale={scale:g}: only a planar arm has a mass range; expected no --mass-scale"
        )
    lo, hi = spec.system.gain_range
    if not lo <= scale <= hi:
        raise SpecError(
            f"--mass-scale={scale:g}: outside the declared mass range [{lo:g}, {hi:g}] (system.gain_range)"
        )
    out = simulate_arm(design, scale=scale, dt=spec.simulation.dt)
    data = {"task": spec.name, "certified": design.certified, "forced": not design.certified,
            "refusal": design.reason, "design": design.summary(),
            "certificate": None if design.check is None else design.check.to_dict(), **out}  # fmt: skip
    with staged_output(Path(args.out)) as tmp:
        write_json(tmp / "result.json", data)
    print(design.summary())
    reach = "-" if out["reach_time"] is None else f"{out['reach_time']:.4g} s"
    what = "certified run" if design.certified else "UNCERTIFIED run (--force)"
    u, unit, rate, _gain = design.check.units
    pos = rate.removesuffix("/s")
    plant = f", masses x{scale:g}" if spec.system.model == "planar_arm" else ""
    between = "the certificate keeps the tube between them" if design.certified else "not proven between them"
    print(
        f"{what}{plant}, {out['disturbance']}: task met at the samples (every "
        f"{out['dt']:g} s): {'yes' if out['met_at_samples'] else 'no'}; reached T at {reach}; min clearance "
        f"{out['min_clearance_at_samples']:.4g} {pos} (at the samples; {between}); max |{u}| "
        f"({', '.join(f'{a:.3g}' for a in out['max_abs_tau'])}) {unit}; max |q'| "
        f"({', '.join(f'{a:.3g}' for a in out['max_abs_qd'])}) {rate}; max |v - q'| "
        f"({', '.join(f'{a:.3g}' for a in out['max_abs_s_after_0_05s'])}) {rate} after 0.05 s"
    )
    if not design.certified:
        print(f"stt-sym: not certified: {design.reason}", file=sys.stderr)
    return EXIT_OK if out["met_at_samples"] else EXIT_FAILED


def _robot_line(robot, w: float) -> str:
    r = robot
    return (
        f"robot: {r.name}; the tube is over its look-ahead point p = (x, y) + ℓ (cos θ, sin θ), "
        f"ℓ = {r.offset:.4g} m: "
        f"obstacles grown by ℓ + body radius = {r.offset + r.body_radius:.4g} m, T shrunk by ℓ, the loop's "
        f"w̄_p = (1 + ℓ) w̄ = {w * r.w_gain:.4g}, its box |p̂_i| ≤ {r.loop_u_max:.4g} (inside v, ω limits "
        f"[{', '.join(f'{a:g}' for a in r.u_lo)}] … [{', '.join(f'{b:g}' for b in r.u_hi)}])"
    )


def _run_robot(args, spec: Spec) -> int:
    """``stt-sym run`` on a robot task: the design of its output's loop, the robot simulated in its
    own state (held at the period, else in continuous time), judged at its body."""
    import numpy as np

    from stt_sym.control.robot import RobotController
    from stt_sym.sim.robot import write_robot_trajectory
    from stt_sym.sim.simulate import check_sample_count
    from stt_sym.synthesis.pipeline import synthesize
    from stt_sym.task.task import as_task

    period, w = _period_args(args, spec)
    step = period if period is not None and not args.continuous else spec.simulation.dt
    check_sample_count(spec.t_end, step)
    _check_out(Path(args.out))
    task = as_task(spec)
    syn = synthesize(task, kind=args.tube, mode=args.mode, rule=args.rule, period=period, w_max=w)
    stt = syn.controller if not args.continuous else dataclasses.replace(syn.controller, period=None)
    ctrl = RobotController(stt, task.robot)
    result = _simulate_robot(task, ctrl, f"{syn.label} ({task.robot.name})", args.quiet)
    cert, sampled = syn.certificate, syn.sampled
    m = result.metrics
    peak = np.nanmax(np.abs(result.trajectory.u), axis=0)
    held_ok = period is None or (sampled is not None and sampled.certified)
    violated = None
    if sampled is not None and sampled.certified and m.max_abs_e_dims is not None and not args.continuous:
        for i, (got, bar_i) in enumerate(zip(m.max_abs_e_dims, sampled.e_bar)):
            if got > bar_i + 1e-6:
                violated = (
                    f"certificate violated: |e{i + 1}| = {got:.4g} > ē{i + 1} = {bar_i:.4g} at the samples"
                )
                break
    data = result.to_dict(
        task=spec.name,
        robot=task.robot.name,
        lookahead=task.robot.offset,
        body_radius=task.robot.body_radius,
        tube=syn.tube.kind,
        tube_certified=cert.certified,
        certificate=cert.to_dict(),
        held_certificate=None if sampled is None else sampled.summary(),
        held_certified=None if sampled is None else sampled.certified,
        certificate_violated=violated,
    )
    with staged_output(Path(args.out)) as tmp:
        write_json(tmp / "result.json", data)
        write_robot_trajectory(tmp / "trajectory.csv", result.trajectory, task.robot)
        from stt_sym.study import plotting

        plotting.save(plotting.plot_robot(spec, result, task.robot), tmp / "plane")
        if args.animate:
            plotting.animate_run(spec, result, tmp / "animation.gif", robot=task.robot)
    print(_robot_line(task.robot, w))
    _print_robot_run(
        result,
        f"{m.max_abs_e:.4g}; peak |v| {peak[0]:.4g}, |ω| {peak[1]:.4g}; "
        f"held loop: {'-' if sampled is None else sampled.status}",
    )
    if violated:
        print(f"stt-sym: {violated}", file=sys.stderr)
        return EXIT_FAILED
    if not cert.certified:
        print(f"stt-sym: tube not certified: {cert.reason}", file=sys.stderr)
    elif not held_ok:
        print(f"stt-sym: not certified at h = {period:g} s: {sampled.reason}", file=sys.stderr)
    elif not result.satisfied:
        print(f"stt-sym: task not met: {_why_not(result)}", file=sys.stderr)
    return EXIT_OK if result.satisfied and cert.certified and held_ok else EXIT_FAILED


def cmd_run(args) -> int:
    from stt_sym.sim.simulate import check_sample_count
    from stt_sym.study.methods import method_info
    from stt_sym.study.report import RUN_COLUMNS, to_markdown
    from stt_sym.study.rows import tube_certificate

    spec = _controller_args(args, resolve_spec(args.spec))
    if spec.system.robot:
        if args.rule:
            spec = spec.with_options(rule=args.rule)
        if spec.system.model == "double_integrator" and _period_args(args, spec)[0] is not None:
            return _run_second_order(args, spec)
        if spec.system.model in ("planar_arm", "double_integrator"):
            return _run_rate_loop(args, spec)
        return _run_robot(args, spec)
    if args.rule:
        spec = spec.with_options(rule=args.rule)
    period, _ = _period_args(args, spec)  # (--w-max checked there; None: the disturbance's bound)
    _box_needs_period(spec, period)
    step = period if period is not None and not args.continuous else spec.simulation.dt
    check_sample_count(spec.t_end, step)
    _check_out(Path(args.out))
    # --period is the [controller] period (as --u-max is its u_max): with --continuous, the law
    # designed for it is simulated in continuous time.
    spec = dataclasses.replace(spec, controller=dataclasses.replace(spec.controller, period=period))
    task = _run_task(spec, args.tube, args.mode, period=None if args.continuous else period, w_max=args.w_max)
    method, out = _run_one(task, show_progress=not args.quiet)
    row, result, syn = out.row, out.result, method.synthesis
    held = not method_info(task.method).continuous
    cert, sampled = tube_certificate(syn.tube), method.report().held_certificate
    with staged_output(Path(args.out)) as tmp:
        write_json(tmp / "result.json", _result_dict(spec, syn, cert, sampled, out))
        write_trajectory(tmp / "trajectory.csv", result.trajectory)
        _figures(spec, [result], tmp)
        if args.animate:
            from stt_sym.study import plotting

            plotting.animate_run(spec, result, tmp / "animation.gif")
    print(to_markdown([row], RUN_COLUMNS), end="")
    # Exit 0 only for what `check` would pass and the run then showed: the tube certified, with a
    # period the held loop too, and the task met.
    held_ok = not held or (sampled is not None and sampled.certified)
    if row.certificate_violated:  # a defect, never a success: the run measured more than it certified
        line = next(n for n in row.notes if n.startswith("certificate violated"))
        print(f"stt-sym: {line}", file=sys.stderr)
        return EXIT_FAILED
    if not cert.certified:
        print(f"stt-sym: tube not certified: {cert.reason}", file=sys.stderr)
    elif not held_ok:
        why = sampled.reason if sampled is not None else "no held-loop certificate"
        print(f"stt-sym: not certified at h = {syn.period:g} s: {why}", file=sys.stderr)
    elif not result.satisfied:
        print(f"stt-sym: task not met: {_why_not(result)}", file=sys.stderr)
    return EXIT_OK if result.satisfied and cert.certified and held_ok else EXIT_FAILED


def _check_out(out: Path) -> None:
    """Refuse an --out the command could not write, before any work: an existing file, or a path
    whose nearest existing folder is not writable."""
    if out.exists() and not out.is_dir():
        raise SpecError(f"--out={out}: exists and is not a folder; expected a folder to write into")
    base = out.resolve()
    while not base.exists():
        base = base.parent
    try:  # the real test: permissions alone say nothing for root, or on /proc
        if not base.is_dir():
            raise NotADirectoryError(20, "not a folder")
        os.rmdir(tempfile.mkdtemp(prefix=".stt-sym-probe.", dir=base))
    except OSError as exc:
        raise SpecError(
            f"--out={out}: cannot write in {base} ({exc.strerror}); expected a writable folder"
        ) from None


def _why_not(result) -> str:
    m = result.metrics
    if not m.finite:
        return "; ".join(result.notes) or "the state became non-finite"
    reasons = []
    if m.collided:
        reasons.append(f"collided (clearance {m.min_clearance:.3g})")
    if not m.reached:
        reasons.append("did not reach T by t_c")
    elif not m.stayed:
        reasons.append("did not stay in T")
    if m.between_samples == "undecided" and not any(n.startswith("between samples") for n in result.notes):
        reasons.append("undecided between samples")  # (the check's own note says where and why)
    return ", ".join(reasons + list(result.notes)) or "not satisfied"


def demo_tasks(spec: Spec, period: float):
    """The demo's runs, per case (nominal, disturbed): every STT variant sampled at ``period``
    (the headline), the baselines (:data:`DEMO_BASELINES`) in that same loop, then every variant
    in continuous time (ideal). Each keeps its result; the STT rows are certified."""
    from stt_sym.study.engine import RunTask

    cases = [("nominal", spec), ("disturbed", dataclasses.replace(spec, disturbance=DEMO_DISTURBANCE))]
    tasks = []
    for case, s in cases:
        for suffix in ("", "-ideal"):
            tasks += [
                RunTask(
                    s,
                    f"stt-{kind}{suffix}",
                    None,
                    bound=s.disturbance.bound,
                    period=period,
                    settings=(("mode", mode),) if mode else (),
                    case=case,
                    certify=True,
                    keep=True,
                )
                for kind, mode in DEMO_VARIANTS
            ]
            if not suffix:
                tasks += [
                    RunTask(s, token, None, bound=s.disturbance.bound, period=period, case=case, keep=True)
                    for token in DEMO_BASELINES
                ]
    return tasks


def _demo_key(row) -> tuple:
    """A demo row's key: (case, method token, smooth mode)."""
    return row.case, row.method, row.settings.get("mode")


def _demo_folder(row) -> str:
    """<case>/<method token>[-<smooth mode>], from the row's fields (e.g. nominal/stt-smooth-guarded,
    disturbed/stt-optimal-ideal)."""
    mode = row.settings.get("mode")
    return f"{row.case}/{row.method}" + (f"-{mode}" if mode else "")


def write_demo(folder: Path, study) -> None:
    """Per run: result.json and trajectory.csv in <case>/<method>/; summary.{md,csv,json}."""
    from stt_sym.study.report import DEMO_COLUMNS, write_table

    for row, result in zip(study.rows, study.results):
        sub = folder / _demo_folder(row)
        sub.mkdir(parents=True, exist_ok=True)
        if result is None:  # a run that failed: its row (status "error", the message), no samples
            write_json(sub / "result.json", row.to_dict())
            continue
        write_json(sub / "result.json", result.to_dict(**row.to_dict()))
        write_trajectory(sub / "trajectory.csv", result.trajectory)
    write_table(study.rows, folder, "summary", DEMO_COLUMNS)


def demo_figures(folder: Path, tasks, study, period: float, *, workers: int = 2, meanwhile=None) -> None:
    """Per run: plane and tube per dimension; per case and time model: every method's path on the
    plane (the guarded smooth tube and the optimal tube drawn; sampled: the baselines' paths too)
    and the input norms. ``meanwhile()`` is called while the figures are drawn in ``workers``
    processes."""
    from stt_sym.study import plotting

    jobs = []
    by_case: dict[tuple, tuple] = {}
    for task, row, result in zip(tasks, study.rows, study.results):
        if result is None:  # failed: nothing to draw
            continue
        sub = folder / _demo_folder(row)
        sub.mkdir(parents=True, exist_ok=True)
        jobs.append(("plot_plane", (task.spec, [result]), {}, sub / "plane"))
        jobs.append(("plot_dimensions", (task.spec, result), {}, sub / "tube_per_dimension"))
        group = by_case.setdefault((row.case, row.control_period_s == 0), (task.spec, [], []))
        group[1].append(result)
        if row.method in DEMO_BASELINES:
            group[2].append(row.label.split(" (")[0])  # "CBF-QP (osqp)": "CBF-QP" (the legend has it all)
    kinds = [k for k, _ in DEMO_VARIANTS]
    tubes = (1, kinds.index("optimal")) if "optimal" in kinds else 1
    for (case, ideal), (spec, results, baselines) in by_case.items():
        what = "ideal (continuous time)" if ideal else f"sampled every {period:g} s"
        stem = f"{case}{'_ideal' if ideal else ''}"
        title = f"{spec.name} ({case}, {what}): " + (
            f"STT, {', '.join(baselines)}" if baselines else "every tube variant"
        )
        jobs.append(
            ("plot_plane", (spec, results), {"tube_of": tubes, "title": title}, folder / f"{stem}_plane_all")
        )
        jobs.append(("plot_input_norms", (spec, results), {}, folder / f"{stem}_input_norms"))
    plotting.render(jobs, workers=workers, meanwhile=meanwhile)


def demo_report(rows, period: float, out) -> None:
    """The table, the control-effort ratio circumvent / smooth (guarded) and where the files are;
    on stderr, one line per run that ended in error (a baseline's among them: its row says
    status error, and the exit status does not follow it, :func:`demo_exit_code`)."""
    from stt_sym.study.report import DEMO_COLUMNS, to_markdown

    print(to_markdown(rows, DEMO_COLUMNS), end="")
    for r in rows:
        if r.status == "error":
            print(f"stt-sym: {r.case} {r.method} ended in error: {r.error}", file=sys.stderr)
    by = {_demo_key(r): r for r in rows}
    ideal, sampled = _effort_ratio(by, ideal=True), _effort_ratio(by, ideal=False)
    if ideal or sampled:
        parts = [f"{ideal:.2f}x ideal (continuous time)" if ideal else None]
        parts.append(f"{sampled:.3g}x sampled every {period:g} s" if sampled else None)
        print("control effort, circumvent / smooth (guarded), nominal: " + "; ".join(p for p in parts if p))
    print(f"results written to {out}/")


def demo_exit_code(rows) -> int:
    """The demo's claim is the STT's certificates, and the tube's guarantee is a continuous-time
    one: the exit status follows the ideal rows of the certified modes (every continuous-time STT
    row but the paper mode's). The sampled rows are measured and reported. So are the baselines
    (MPC, the CBF-QP): they certify nothing of the task, and a baseline that misses it, or whose run
    ends in error, is a result of the comparison, not a failure of the demo."""
    from stt_sym.study.methods import is_stt_token

    guaranteed = [
        r
        for r in rows
        if is_stt_token(r.method) and r.control_period_s == 0 and r.settings.get("mode") != "paper"
    ]
    return EXIT_OK if all(r.satisfied for r in guaranteed) else EXIT_FAILED


def _effort_ratio(by: dict, *, ideal: bool):
    """∫‖u‖² of circumvent ÷ smooth (guarded), nominal, from the rows by :func:`_demo_key`."""
    suffix = "-ideal" if ideal else ""
    a = by.get(("nominal", f"stt-circumvent{suffix}", None))
    b = by.get(("nominal", f"stt-smooth{suffix}", "guarded"))
    return a.effort_l2 / b.effort_l2 if a and b and b.effort_l2 > 0 else None


def cmd_demo(args) -> int:
    from tqdm import tqdm

    from stt_sym.study.engine import run_study

    spec = _no_robot(resolve_spec(args.spec), "demo")
    period = check_period(args.period, "--period")
    _check_out(Path(args.out))
    tasks = demo_tasks(spec, period)
    bar = tqdm(total=len(tasks), desc="demo runs", file=sys.stderr, leave=False, disable=args.quiet)
    study = run_study(tasks, workers=2, progress=lambda k, n: bar.update(k - bar.n))
    bar.close()
    with staged_output(Path(args.out)) as tmp:  # the files are written while the figures are drawn
        demo_figures(tmp, tasks, study, period, meanwhile=lambda: write_demo(tmp, study))
    demo_report(study.rows, period, args.out)
    return demo_exit_code(study.rows)


def cmd_codegen(args) -> int:
    from stt_sym.export import codegen
    from stt_sym.synthesis.pipeline import synthesize

    spec = _controller_args(args, resolve_spec(args.spec))
    if spec.system.model == "planar_arm":
        return _codegen_arm(args, spec)
    if args.mass_scale is not None:
        raise SpecError(
            f"--mass-scale={args.mass_scale:g}: only a planar arm's plant has a mass scale; expected no "
            "--mass-scale"
        )
    if spec.system.model == "double_integrator":
        if args.no_period or (spec.controller.period is None and args.step is None):
            return _codegen_arm(args, spec)  # the continuous rate-loop design, held at the tick
        return _codegen_second_order(args, spec)
    if args.no_period:
        raise SpecError("--no-period: only a double integrator's codegen takes it (its continuous design)")
    if args.step is None:
        args.step = 0.01
    if spec.system.robot:
        if spec.system.model != "unicycle":
            _no_robot(spec, "codegen")
        return _codegen_robot(args, spec)
    check_period(args.step, "--step")
    _check_out(Path(args.out))
    _, w = _period_args(args, spec)
    syn = synthesize(spec, kind=args.tube, mode=args.mode, rule=args.rule, period=args.step, w_max=w)
    if not syn.sampled.certified and not args.force:
        from stt_sym.synthesis.law_design import auto_family, largest_period

        fam = auto_family(syn.tube, syn.system, spec.controller.kappa)
        best = largest_period(syn.tube, syn.system, w, fam, u_max=spec.controller.u_max)
        limit = (
            f"the largest certified step of this tube is {best.value:.4g} s"
            if best.value > 0
            else "no step certifies this tube"
        )
        print(
            f"stt-sym: not certified at h = {args.step:g} s: the {syn.label} tube with |w| <= {w:g} "
            f"({syn.sampled.status}); {limit} (--force to export anyway)",
            file=sys.stderr,
        )
        return EXIT_FAILED
    single = args.precision == "single"
    with staged_output(Path(args.out)) as tmp:
        code = codegen.generate(syn, tmp, step=args.step, precision=args.precision)
        report = {
            "task": spec.name,
            "tube": syn.label,
            "tube_certified": syn.certificate.certified,
            "step": args.step,
            "precision": args.precision,
            "law": syn.controller.law,
            "kappa": syn.controller.kappa,
            "sampled_certificate": syn.sampled.to_dict(),
            "forced": bool(args.force and not syn.sampled.certified),
            "planner_notes": list(syn.notes),
            "files": [f.name for f in code.files],
        }
        if args.compile:
            codegen.compile_code(code)
            if single:
                study = codegen.single_precision_study(syn, code)
                outcome = study["closed_loop"]
                report.update(float_vs_double=study["vs_double"], float_error=study["error"])
            else:
                _rc, outcome = codegen.run_closed_loop(code)
            report.update(compiled=[" ".join(c) for c in code.compile_commands], closed_loop=outcome)
        write_json(tmp / "codegen.json", report)
    print(
        f"wrote {', '.join(report['files'])} to {args.out}/ ({syn.label}, tick {args.step:g} s, "
        f"{args.precision} precision)"
    )
    if args.compile:
        print("built libstt_controller.so and stt_closed_loop with: " + " ".join(code.cflags))
        print("stt_closed_loop: " + json.dumps(report["closed_loop"]))
        if single:
            for line in _float_summary(report["float_vs_double"], report["float_error"]):
                print(line)
        return EXIT_OK if report["closed_loop"]["satisfied"] else EXIT_FAILED
    return EXIT_OK


def _codegen_robot(args, spec: Spec) -> int:
    """``stt-sym codegen`` on a robot task: the robot's controller (the output's law through its
    input transform) in C, with its own model; ``--compile`` runs it against the model in C and
    compares with the robot's Python run (double) or measures the float error (single)."""
    from stt_sym.export.robot import robot_codegen, robot_disturbance
    from stt_sym.synthesis.law_design import auto_family, largest_period
    from stt_sym.synthesis.pipeline import synthesize
    from stt_sym.task.task import as_task

    check_period(args.step, "--step")
    _check_out(Path(args.out))
    _, w = _period_args(args, spec)
    task = as_task(spec)
    robot_disturbance(task)  # a disturbance of time only, refused before any work
    syn = synthesize(task, kind=args.tube, mode=args.mode, rule=args.rule, period=args.step, w_max=w)
    if not syn.sampled.certified and not args.force:
        fam = auto_family(syn.tube, syn.system, task.spec.controller.kappa)
        best = largest_period(
            syn.tube, syn.system, w * task.robot.w_gain, fam, u_max=task.spec.controller.u_max
        )
        limit = (
            f"the largest certified step of this tube is {best.value:.4g} s"
            if best.value > 0
            else "no step certifies this tube"
        )
        print(
            f"stt-sym: not certified at h = {args.step:g} s: the {syn.label} tube of the {task.robot.name}'s "
            f"look-ahead point with |w| <= {w:g} ({syn.sampled.status}); {limit} (--force to export anyway)",
            file=sys.stderr,
        )
        return EXIT_FAILED
    with staged_output(Path(args.out)) as tmp:
        code, robot_report = robot_codegen(
            syn, task, tmp, step=args.step, precision=args.precision, build=args.compile
        )
        forced = bool(args.force and not syn.sampled.certified)
        report = _robot_codegen_report(spec, syn, args.step, args.precision, forced, robot_report)
        write_json(tmp / "codegen.json", report)
    print(
        f"wrote {', '.join(report['files'])} to {args.out}/ ({syn.label}, {task.robot.name}, tick "
        f"{args.step:g} s, {args.precision} precision)"
    )
    print(_robot_line(task.robot, w))
    if not args.compile:
        return EXIT_OK
    loop = report["closed_loop"]
    _print_robot_loop(code, report, "(v, omega)")
    if not loop["satisfied"]:
        print("stt-sym: the compiled closed loop does not meet the task", file=sys.stderr)
    elif not loop["inside_tube"]:
        print(
            f"stt-sym: the compiled closed loop left the tube (max |e| = {loop['max_abs_e']:.4g})",
            file=sys.stderr,
        )
    return EXIT_OK if loop["satisfied"] and loop["inside_tube"] else EXIT_FAILED


def _robot_codegen_report(spec, syn, step, precision, forced: bool, robot_report: dict, **extra) -> dict:
    """``codegen.json`` of a robot's export: the design's entries, ``extra``, then the export's."""
    return {
        "task": spec.name,
        "tube": syn.label,
        "tube_certified": syn.certificate.certified,
        "step": step,
        "precision": precision,
        "law": syn.controller.law,
        "kappa": syn.controller.kappa,
        "sampled_certificate": syn.sampled.to_dict(),
        "forced": forced,
        "planner_notes": list(syn.notes),
        **extra,
        **robot_report,
    }


def _print_robot_loop(code, report: dict, inputs: str, extra: str = "") -> None:
    """The lines of a robot's ``codegen --compile``: the build, the compiled closed loop (``extra``
    ends its summary) and the Python run (double) or the float error in ``inputs`` (single)."""
    loop = report["closed_loop"]
    print("built libstt_controller.so and stt_closed_loop with: " + " ".join(code.cflags))
    print("stt_closed_loop: " + json.dumps(loop))
    print(
        f"compiled closed loop: task met: {'yes' if loop['satisfied'] else 'no'}; reached T at "
        f"{loop['reach_time']:.4g} s; min clearance of the body {loop['clearance_bound']:.4g} m (between "
        f"samples: {loop['between_samples']}); max |e| {loop['max_abs_e']:.4g}; inside the tube: "
        f"{'yes' if loop['inside_tube'] else 'no'}" + extra
    )
    if "vs_python" in report:
        vs = report["vs_python"]
        print(
            f"vs the Python run ({vs['ticks']} ticks): max |dx| = {vs['max_abs_dx']:.3g}, max |du| = "
            f"{vs['max_abs_du']:.3g}, max |de| = {vs['max_abs_de']:.3g}; Python: task met "
            f"{'yes' if vs['python_satisfied'] else 'no'}, min clearance {vs['python_min_clearance']:.4g} m"
        )
    else:
        _print_float_report(report, inputs, why=True)


def _print_float_report(report: dict, inputs: str, *, why: bool) -> None:
    """The float-vs-double lines of a robot's single-precision export (``why``: say why no bound is
    proven)."""
    vs, err = report["float_vs_double"], report["float_error"]
    print(
        f"float vs double closed loop: max |du| = {vs['max_abs_du']:.3g}, "
        f"max |de| = {vs['max_abs_de']:.3g}, max |dx| = {vs['max_abs_dx']:.3g}"
    )
    print(
        f"float error in {inputs} at the same state, MEASURED (not proven): "
        + ", ".join(f"{a:.2e}" for a in err["du_measured"])
        + "; sampled first-order estimate (not proven): "
        + ", ".join(f"{a:.2e}" for a in err["du_estimate"])
        + (f"; no proven bound: {err['why_not_proven']}" if why else "")
    )


def _codegen_arm(args, spec: Spec) -> int:
    """``stt-sym codegen`` on a rate-loop task (a planar arm; a double integrator's continuous
    design): the design's model-free law u = K_v (v − q′) (clipped to the input box) in C, with the
    robot's model (an arm's masses × ``--mass-scale``) at the tick
    ``--step`` (default: :func:`~stt_sym.export.robot.arm_default_step`). No certificate covers the
    held torque loop (the design's, where there is one, is of the continuous-time loop), so the export
    needs ``--force`` (without it: why, in one line, exit 2, nothing written) and says it is
    uncertified; ``--compile`` runs the compiled loop, judged at the samples, against the held loop in
    Python and the continuous run of ``run`` (double) or measures the float error (single)."""
    from stt_sym.export.robot import (
        arm_default_step,
        arm_export,
        arm_held_ratio,
        arm_uncertified_reason,
        robot_codegen,
        robot_disturbance,
    )

    if args.step is not None:
        check_period(args.step, "--step")
    scale = _mass_scale(args, spec)
    _check_out(Path(args.out))
    spec, design = _rate_loop_design(args, spec)
    if design.robot is None:
        print(f"stt-sym: not certified: {design.reason}; nothing exported (no law)", file=sys.stderr)
        return EXIT_FAILED
    step = float(args.step) if args.step is not None else arm_default_step(design)
    line = f"stt-sym: the exported law is UNCERTIFIED: {arm_uncertified_reason(design, step)}"
    if not args.force:  # no certificate covers a held torque loop
        print(f"{line} (--force to export anyway); nothing written", file=sys.stderr)
        return EXIT_INVALID
    syn, task = arm_export(design, scale)
    robot_disturbance(task)  # a disturbance of time only, refused before any work
    with staged_output(Path(args.out)) as tmp:
        code, robot_report = robot_codegen(
            syn, task, tmp, step=step, precision=args.precision, build=args.compile, check=design
        )
        ratio = arm_held_ratio(design, step)
        report = {
            "task": spec.name,
            "tube": syn.label,
            "tube_certified": bool(syn.certificate is not None and syn.certificate.certified),
            "step": step,
            "precision": args.precision,
            "law": syn.controller.law,
            "kappa": syn.controller.kappa,
            "sampled_certificate": None,
            "forced": True,
            "design": design.summary(),
            "held_ratio": ratio,
            **robot_report,
        }
        write_json(tmp / "codegen.json", report)
    print(line, file=sys.stderr)
    robot = task.robot
    print(
        f"wrote {', '.join(report['files'])} to {args.out}/ ({syn.label}, {robot.name}, tick {step:g} s, "
        f"{args.precision} precision; UNCERTIFIED)"
    )
    u, unit, rate, gain = design.check.units
    pos = rate.removesuffix("/s")
    print(
        f"{spec.system.model}: {u} = K_v (v - q'), K_v = {robot.k_v:.4g} {gain}, clipped to |{u}_i| <= "
        f"{', '.join(f'{b:g}' for b in robot.u_max)} {unit}; plant masses x{scale:g}; at h = {step:g} s "
        f"the held rate loop has K_v h / lambda_min(M) = {ratio:.3g} "
        f"({'< 2' if ratio < 2 else '>= 2: its linear part is unstable'}; not a certificate)"
    )
    if not args.compile:
        return EXIT_OK
    loop = report["closed_loop"]

    def f(xs):
        return "(" + ", ".join(f"{x:.3g}" for x in xs) + ")"

    print("built libstt_controller.so and stt_closed_loop with: " + " ".join(code.cflags))
    print("stt_closed_loop: " + json.dumps(loop))
    reach = f"{loop['reach_time']:.4g} s" if loop["reached"] else "-"
    print(
        "compiled closed loop (UNCERTIFIED): task met at the samples: "
        f"{'yes' if loop['satisfied'] else 'no'}; reached T at {reach}; min clearance "
        f"{loop['min_clearance']:.4g} {pos} at the samples (not proven between them); max |e| "
        f"{loop['max_abs_e']:.4g}; max |{u}| {f(loop['peak_abs_tau'])} {unit}, clipped on "
        f"{loop['clipped_ticks']} of {loop['ticks']} ticks; max |q'| {f(loop['peak_abs_qd'])} {rate}"
    )
    if "vs_python" in report:
        vs = report["vs_python"]
        c = vs["continuous"]
        print(
            f"vs the held loop in Python ({vs['ticks']} ticks): max |dx| = {vs['max_abs_dx']:.3g}, "
            f"max |du| = {vs['max_abs_du']:.3g}, max |de| = {vs['max_abs_de']:.3g}; vs the continuous run "
            f"(run): max |dq| = {c['max_abs_dq']:.3g} {pos}, max |dq'| = {c['max_abs_dqd']:.3g} {rate}"
        )
    else:
        _print_float_report(report, u, why=False)
    if not loop["satisfied"]:
        print("stt-sym: the compiled closed loop does not meet the task at the samples", file=sys.stderr)
    return EXIT_OK if loop["satisfied"] else EXIT_FAILED


def _codegen_second_order(args, spec: Spec) -> int:
    """``stt-sym codegen`` on a double-integrator task: the held design of ``check`` at the tick
    (``--step``, else the task's period), its controller u(t, q, q′) in C with the model; with
    ``--compile`` the compiled closed loop, its velocity and input checked against their boxes and
    the certified bounds, and the Python run (double) or the float error (single). A design that is
    not proven is not exported (there is no law to export)."""
    from stt_sym.export.robot import robot_codegen, robot_disturbance
    from stt_sym.synthesis.second_order import design_second_order, second_order_spec

    if args.step is not None:
        check_period(args.step, "--step")
    _check_out(Path(args.out))
    _, w = _period_args(args, spec)
    spec = second_order_spec(spec, args.step, w)
    if spec.controller.period is None:
        raise SpecError(
            "system.model='double_integrator': its controller is designed for the held loop; expected "
            "[controller] period or --step H"
        )
    step = float(spec.controller.period)
    from stt_sym.task.task import as_task

    robot_disturbance(as_task(spec))  # a disturbance of time only, refused before any work
    design = design_second_order(spec, rule=args.rule)
    robot = design.robot
    if not design.certified:
        print(f"stt-sym: not certified at h = {step:g} s: {design.reason}; nothing exported", file=sys.stderr)
        return EXIT_FAILED
    syn, chk, task = design.synthesis, design.check, design.task
    with staged_output(Path(args.out)) as tmp:
        code, robot_report = robot_codegen(
            syn, task, tmp, step=step, precision=args.precision, build=args.compile, check=chk
        )
        report = _robot_codegen_report(
            spec, syn, step, args.precision, False, robot_report, design_time_s=design.time_s
        )
        write_json(tmp / "codegen.json", report)
    print(
        f"wrote {', '.join(report['files'])} to {args.out}/ ({syn.label}, {robot.name}, tick {step:g} s, "
        f"{args.precision} precision)"
    )
    print(_second_order_line(robot, robot.w_bar))
    print(chk.summary())
    if not args.compile:
        return EXIT_OK
    loop = report["closed_loop"]

    def f(xs):
        return "(" + ", ".join(f"{x:.3f}" for x in xs) + ")"

    boxes = (
        f"; max |q'| {f(loop['peak_abs_qd_between'])} (between "
        f"samples) <= v_max {f(loop['v_max'])}: {'yes' if loop['velocity_in_box'] else 'NO'}; max |u| "
        f"{f(loop['peak_abs_u'])} <= certified {f(loop['u_bound'])} < u_max {f(loop['u_max'])}: "
        f"{'yes' if loop['input_within_certified'] and not loop['input_clipped'] else 'NO'}"
    )
    _print_robot_loop(code, report, "u", boxes)
    bad = None
    if not loop["satisfied"]:
        bad = "the compiled closed loop does not meet the task"
    elif not loop["inside_tube"]:
        bad = f"the compiled closed loop left the tube (max |e| = {loop['max_abs_e']:.4g})"
    elif not loop["velocity_in_box"]:
        bad = f"the compiled closed loop left the velocity box (max |q'| {f(loop['peak_abs_qd_between'])})"
    elif not loop["velocity_within_certified"]:
        bad = f"the compiled closed loop exceeded the certified |q'| bound {f(loop['v_bound'])}"
    elif loop["input_clipped"] or not loop["input_within_certified"]:
        bad = f"the compiled closed loop's input exceeded the certified bound {f(loop['u_bound'])}"
    if bad:
        print(f"stt-sym: {bad}", file=sys.stderr)
        return EXIT_FAILED
    return EXIT_OK


def _float_summary(vs: dict, err: dict) -> list[str]:
    """The float-vs-double lines of ``codegen --precision single --compile``."""

    def vec(v):
        return "[" + ", ".join(f"{a:.2e}" for a in v) + "]"

    lines = [
        f"float vs double closed loop: max |du| = {vs['max_abs_du']:.3g} (max |u| {vs['max_abs_u']:.3g}), "
        f"max |de| = {vs['max_abs_de']:.3g}, max |dx| = {vs['max_abs_dx']:.3g}"
        + (f", max |dz| = {vs['max_abs_dz']:.3g}" if vs["max_abs_dz_per_dim"] else ""),
        f"float error in u at the same state: proven bound {vec(err['du_proven'])}, "
        f"sampled (estimate) {vec(err['du_bound'])}, measured {vec(err['du_measured'])}",
        f"proven bound: {err['method_proven']}; "
        f"{err['proven']['time_s'] + err['proven'].get('call', {}).get('time_s', 0.0):.2f} s"
        + "".join(f"; {note}" for note in err["proven"]["notes"]),
    ]
    for key, label in (("certificate", "the sampled estimate"), ("certificate_proven", "the proven bound")):
        c = err[key]
        if "w_float" not in c:
            lines.append(f"held-loop certificate with {label}: {c['status']}")
        elif c["covered"]:
            lines.append(
                f"held-loop certificate with {label}, w = {c['w_max']:g} + {c['w_float']:.3g} (g du): "
                f"still certified, e_bar {', '.join(f'{v:.3f}' for v in c['e_bar'])}: the margin covers "
                "the float error"
            )
        else:
            lines.append(
                f"held-loop certificate with {label}, w = {c['w_max']:g} + {c['w_float']:.3g} (g du): NOT "
                f"certified; it certifies w up to {c['largest_certified_w']:.3g}, "
                f"short by {c['shortfall_w']:.3g}"
            )
    return lines


def cmd_derivatives(args) -> int:
    from stt_sym.export.derivatives import check_derivatives
    from stt_sym.synthesis.pipeline import synthesize

    spec = _no_robot(resolve_spec(args.spec), "derivatives")
    if args.points < 1:
        raise SpecError(f"--points={args.points}: expected a positive number of points")
    if args.seed < 0:
        raise SpecError(f"--seed={args.seed}: expected an integer >= 0")
    # The closed forms checked are the paper law's: derive in continuous time even with a period.
    continuous = dataclasses.replace(spec.controller, period=None, law="paper")
    spec = dataclasses.replace(spec, controller=continuous)
    syn = synthesize(spec, kind=args.tube, mode=args.mode, rule=args.rule, check=False)
    report = check_derivatives(syn, points=args.points, seed=args.seed)
    print(report.summary())
    return EXIT_OK if report.passed else EXIT_FAILED


def _compare_folder(args) -> tuple[Path, bool]:
    """The study's folder and whether it is resumed: ``--out DIR``, or ``--resume DIR`` (with an
    ``--out``, the same folder)."""
    if args.resume is None:
        if args.out is None:
            raise SpecError("--out: missing; expected the output folder (or --resume DIR)")
        return Path(args.out), False
    if args.out is not None and Path(args.out).resolve() != Path(args.resume).resolve():
        raise SpecError(f"--out={args.out} with --resume={args.resume}: expected one folder (or no --out)")
    return Path(args.resume), True


#: The file of a tuned study's search (``compare --tune``), beside results.json.
TUNING_FILE = "tuning.json"


def _tune_args(args, methods, tasks) -> tuple[int, int]:
    """``--tune-configs`` and ``--tune-runs``, checked (one line each, before any work): only with
    ``--tune``; the budget from 1 to the smallest whole grid of the methods, the runs >= 1."""
    from stt_sym.study.tuning import DEFAULT_BUDGET, DEFAULT_TUNING_RUNS, check_budget

    if not args.tune:
        for name, value in (("--tune-configs", args.tune_configs), ("--tune-runs", args.tune_runs)):
            if value is not None:
                raise SpecError(f"{name}: only with --tune; expected --tune {name} N")
        return DEFAULT_BUDGET, DEFAULT_TUNING_RUNS
    budget = DEFAULT_BUDGET if args.tune_configs is None else args.tune_configs
    runs = DEFAULT_TUNING_RUNS if args.tune_runs is None else args.tune_runs
    if runs < 1:
        raise SpecError(f"--tune-runs={runs}: expected an integer >= 1")
    return check_budget(methods, budget, tasks[0].spec, tasks[0].period), runs


def _compare_tuning(args, out: Path, resume: bool, tasks, budget: int, runs: int):
    """The study's tuning: read from ``out/tuning.json`` when a resumed study has the search of the
    same budget, runs and study points there, else searched now and written there at once (before
    the evaluation, so that a resumed study evaluates what this one chose)."""
    from tqdm import tqdm

    from stt_sym.study.tuning import Tuning, tune_study

    path = out / TUNING_FILE
    if resume and path.is_file():
        try:
            stored = Tuning.from_dict(json.loads(path.read_text()))
        except (ValueError, KeyError, TypeError):
            stored = None
        if stored is not None and (stored.budget, stored.runs) == (budget, runs) and stored.covers(tasks):
            return stored
    bar = tqdm(desc="tuning", file=sys.stderr, leave=False, disable=args.quiet)
    try:
        tuning = tune_study(
            tasks,
            budget=budget,
            runs=runs,
            workers=args.workers,
            dask_address=args.dask,
            progress=lambda k, n: (setattr(bar, "total", n), bar.update(k - bar.n)),
        )
    finally:
        bar.close()
    out.mkdir(parents=True, exist_ok=True)
    write_json(path, tuning.to_dict())
    return tuning


def cmd_compare(args) -> int:
    from tqdm import tqdm

    from stt_sym.study import matrix, plotting
    from stt_sym.study.execution import run_study
    from stt_sym.study.journal import StudyJournal, write_study
    from stt_sym.study.methods import method_info
    from stt_sym.study.report import SUMMARY_COLUMNS, to_markdown
    from stt_sym.study.tasks import check_disturbance, default_methods, make_tasks, parse_sweep

    args.disturbance = check_disturbance(args.disturbance)  # an earlier class name: the current one
    out, resume = _compare_folder(args)
    spec = _controller_args(argparse.Namespace(input_map=args.input_map), resolve_spec(args.spec))
    if args.methods is None:
        methods, note = default_methods(spec)
        methods = list(methods)
        if note:
            print(f"compare: {note}", file=sys.stderr)
    else:
        methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    if not methods:
        raise SpecError("--methods: expected a comma-separated list of methods")
    if spec.system.robot:  # what a robot study takes, in one line each, before any work
        from stt_sym.study.methods import check_robot_methods
        from stt_sym.study.tasks import check_robot_study

        check_robot_methods(spec, methods, None if args.matrix else args.disturbance)
        if not args.matrix:
            check_robot_study(
                spec, u_maxes=(args.u_max,), disturbance=args.disturbance, gain_scale=args.gain_scale,
                gain_error=args.gain_error, drift=args.drift,
            )  # fmt: skip
    if args.grid and not args.matrix:
        raise SpecError("--grid: only with --matrix; expected --matrix --grid KEY=v1,v2,...")
    if args.matrix:
        if args.sweep:
            raise SpecError("--sweep: not with --matrix; expected --grid KEY=v1,v2,... to change the matrix")
        runs = matrix.DEFAULT_RUNS if args.runs is None else args.runs
        for m in methods:
            method_info(m)
        if runs < 1:
            raise SpecError(f"--runs={runs}: expected at least 1")
        tasks = matrix.matrix_tasks(
            spec,
            methods,
            runs,
            grid=matrix.parse_grid(args.grid or [], robot=spec.system.robot),
            seed0=args.seed,
        )
    else:
        tasks = make_tasks(
            spec,
            methods,
            10 if args.runs is None else args.runs,
            period=args.period,
            bound=args.bound,
            u_max=args.u_max,
            sweep=parse_sweep(args.sweep or []),
            gain_error=args.gain_error,
            drift=args.drift,
            seed0=args.seed,
            disturbance=args.disturbance,
            gain_scale=args.gain_scale,
        )
    if args.save_trajectories:
        tasks = [dataclasses.replace(t, keep=True) for t in tasks]
    if args.workers < 1:
        raise SpecError(f"--workers={args.workers}: expected at least 1")
    budget, tune_runs = _tune_args(args, methods, tasks)
    _check_out(out)
    tuning = None
    if args.tune:
        tuning = _compare_tuning(args, out, resume, tasks, budget, tune_runs)
        tasks = tuning.apply(tasks)
    # What a resumed study must share with the stored one (how it runs may differ: workers, Dask).
    settings = {
        "spec": spec.name,
        "methods": methods,
        "runs": args.runs,
        "period": args.period,
        "bound": args.bound,
        "u_max": args.u_max,
        "sweep": {k: list(v) for k, v in parse_sweep(args.sweep or []).items()},
        "gain_error": args.gain_error,
        "drift": args.drift,
        "seed": args.seed,
        "save_trajectories": bool(args.save_trajectories),
        "disturbance": args.disturbance,
        "gain_scale": args.gain_scale,
        "matrix": bool(args.matrix),
        "grid": list(args.grid or []),
    }
    if spec.controller.input_map != "identity":  # (absent otherwise: older studies stay resumable)
        settings["input_map"] = spec.controller.input_map
    if tuning is not None:  # (absent otherwise, as input_map)
        settings["tune"] = {"configs": budget, "runs": tune_runs, "seeds": list(tuning.seeds)}
    if not resume:
        out.mkdir(parents=True, exist_ok=True)
    journal = StudyJournal(out, settings, tasks, resume=resume)
    bar = tqdm(total=len(tasks), desc="runs", file=sys.stderr, leave=False, disable=args.quiet)
    try:
        result = run_study(
            tasks,
            workers=args.workers,
            dask_address=args.dask,
            progress=lambda k, n: bar.update(k - bar.n),
            finished=journal.finished,
            on_unit=journal.record,
            native=not args.no_native_timing,
        )
    finally:
        bar.close()
        journal.close()
    result.results = [None] * len(result.rows)  # the journal wrote the kept trajectories already
    with staged_output(out) as tmp:
        write_study(result, tmp)
        if tuning is not None:
            write_json(tmp / TUNING_FILE, tuning.to_dict())
        plotting.write_study_figures(result, spec, tmp)
        if args.matrix:
            matrix.write_matrix(result.rows, tmp)
    if tuning is not None:
        from stt_sym.study.tuning import TUNING_COLUMNS

        print(
            f"tuning: {budget} configurations per method and study point, each on tuning seeds "
            f"{', '.join(map(str, tuning.seeds))}; chosen by {tuning.to_dict()['rule']} ({TUNING_FILE})"
        )
        print(to_markdown(tuning.table(), TUNING_COLUMNS))
    if args.matrix:
        print(to_markdown(matrix.matrix_table(result.rows), matrix.MATRIX_COLUMNS), end="")
    else:
        print(to_markdown(result.summary(), SUMMARY_COLUMNS), end="")
    again = f", {len(journal.finished)} of them from the journal" if resume else ""
    print(f"{len(tasks)} runs{again} in {result.wall_time_s:.1f} s on {result.executor}; results in {out}/")
    errors = [r for r in result.rows if r.status == "error"]
    refused = [r for r in errors if str(r.error).startswith("no design:")]
    failed = [r for r in errors if r not in refused]
    by_method: dict[str, list] = {}
    for r in refused:  # a method with no design for the task: one line per method, the others ran
        by_method.setdefault(r.method, []).append(r)
    for method, rs in by_method.items():
        print(
            f"stt-sym: {method}: no design for {len(rs)} of its runs (first, seed {rs[0].seed}: "
            f"{str(rs[0].error).removeprefix('no design: ')}); their rows have status error",
            file=sys.stderr,
        )
    if failed:
        e = failed[0]
        print(
            f"stt-sym: {len(failed)} of {len(tasks)} runs ended in error (first: {e.method}, seed {e.seed}: "
            f"{e.error}); their rows have status error (--resume {out} runs them again)",
            file=sys.stderr,
        )
    return EXIT_FAILED if errors else EXIT_OK


def cmd_methods(args) -> int:
    from stt_sym.study.methods import method_info, method_tokens

    for token in method_tokens():
        print(f"{token:<24s} {method_info(token).description}")
    return EXIT_OK


def cmd_specs(args) -> int:
    names = builtin_specs()
    width = max((len(n) for n in names), default=0)
    for name in names:
        print(f"{name:<{width}s}  {builtin_spec_path(name)}")
    return EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="stt-sym", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    def tube_opts(q):
        q.add_argument("--tube", choices=TUBE_KIND_CHOICES, help="tube variant (default: the spec's)")
        q.add_argument("--mode", choices=SMOOTH_MODES, help="smooth tube mode (default: the spec's)")
        q.add_argument("--rule", choices=("safe", "paper"), help="dimension rule (default: the spec's)")

    def period_opts(q, *, period: bool = True):
        if period:
            q.add_argument("--period", type=float, metavar="H", help="control period h [s] (held input)")
            q.add_argument(
                "--no-period",
                action="store_true",
                help="design for continuous time: ignore the task's [controller] period",
            )
        q.add_argument(
            "--w-max", type=float, metavar="W", help="disturbance bound w̄ (default: [disturbance] bound)"
        )
        q.add_argument(
            "--u-max",
            type=float,
            metavar="U",
            help="input box |u_i| <= U that the sampled-data design must fit (default: [controller] u_max)",
        )
        q.add_argument("--law", choices=LAWS, help="control law (default: [controller] law)")
        input_map_opt(q)

    def input_map_opt(q):
        q.add_argument(
            "--input-map",
            choices=INPUT_MAPS,
            help="u = v (identity, model-free) or u = ĝ(x)⁻¹ v through the model's input matrix "
            "(inverse; the heading no longer couples the positions) (default: [controller] input_map)",
        )

    q = sub.add_parser("check", help="print the avoidance plan and the tube's certificate")
    q.add_argument("spec")
    tube_opts(q)
    period_opts(q)
    q.set_defaults(func=cmd_check)

    q = sub.add_parser("run", help="simulate one task; write result.json and figures")
    q.add_argument("spec")
    q.add_argument("--out", required=True, help="output folder")
    q.add_argument("--quiet", action="store_true", help="no progress bar")
    tube_opts(q)
    period_opts(q)
    q.add_argument("--continuous", action="store_true", help="simulate in continuous time even with a period")
    q.add_argument(
        "--animate",
        action="store_true",
        help="also write animation.gif (robot, tube box, obstacles over time)",
    )
    q.add_argument(
        "--force", action="store_true", help="planar arm: run the law even when the design is not certified"
    )
    q.add_argument(
        "--mass-scale",
        type=float,
        default=None,
        help="planar arm: the plant's masses x this (in system.gain_range)",
    )
    q.set_defaults(func=cmd_run)

    q = sub.add_parser("demo", help="the paper's case study with every tube variant")
    q.add_argument("--spec", default="paper_case", help="task (default: the paper's case study)")
    q.add_argument("--period", type=float, default=0.02, help="control period of the sampled rows [s]")
    q.add_argument("--out", default="out/demo", help="output folder (default: out/demo)")
    q.add_argument("--quiet", action="store_true", help="no progress bar")
    q.set_defaults(func=cmd_demo)

    q = sub.add_parser("codegen", help="export the controller, tube and model as C99")
    q.add_argument("spec")
    q.add_argument("--out", required=True, help="output folder")
    q.add_argument(
        "--no-period",
        action="store_true",
        help="a double integrator: export its continuous-time rate-loop design, held at --step (uncertified "
        "there: needs --force)",
    )
    q.add_argument(
        "--step",
        "--period",
        dest="step",
        type=float,
        default=None,
        help="control tick of the generated loop [s] (default 0.01; a double integrator: its task's period)",
    )
    q.add_argument(
        "--compile",
        action="store_true",
        help="build the shared library and the closed-loop program, and run it",
    )
    q.add_argument(
        "--force",
        action="store_true",
        help="export even when the tick is not certified (a planar arm: its uncertified law)",
    )
    q.add_argument(
        "--mass-scale",
        type=float,
        default=None,
        help="planar arm: the exported plant's masses x this (in system.gain_range; default 1)",
    )
    q.add_argument(
        "--precision",
        choices=("double", "single"),
        default="double",
        help="arithmetic of the controller: double (default) or single (float, float libm calls)",
    )
    tube_opts(q)
    period_opts(q, period=False)
    q.set_defaults(func=cmd_codegen)

    q = sub.add_parser("derivatives", help="check AD Jacobians against finite differences and closed forms")
    q.add_argument("spec")
    q.add_argument("--points", type=int, default=200, help="random test points (default 200)")
    q.add_argument("--seed", type=int, default=0)
    tube_opts(q)
    q.set_defaults(func=cmd_derivatives)

    q = sub.add_parser(
        "compare",
        help="methods x seeds x sweep study: STT, MPC, CBF-QP on one task",
        description="Every method on the same seeded tasks in the same sampled loop. Without --tune "
        "every method runs its default settings, and the baselines' defaults were tuned on the paper's "
        "case study (random w̄ = 1, no input box, 50 Hz): elsewhere they are the case study's choice, not "
        "the task's. --tune searches each method's own settings at every study point first (the same "
        "number of configurations for every method, on tuning seeds 1000+ disjoint from the evaluation "
        "seeds, one rule: most runs meeting the task, then lower median effort) and evaluates the choice; "
        "tuning.json records every configuration's score.",
    )
    q.add_argument("spec")
    q.add_argument(
        "--methods",
        default=None,
        help="comma-separated method tokens (`stt-sym methods` lists them; default: "
        "stt-smooth,stt-closed-form,stt-circumvent,mpc,cbf-qp, or stt-optimal,mpc,cbf-qp on a task "
        "whose obstacles no detour plan clears)",
    )
    q.add_argument(
        "--runs",
        type=int,
        default=None,
        help="seeds per method (random x0 and disturbance; default 10, --matrix 20)",
    )
    q.add_argument("--out", help="output folder (its runs.jsonl journal is written as runs finish)")
    q.add_argument(
        "--resume",
        metavar="DIR",
        help="continue the study in DIR: skip the runs its journal holds (same settings, or exit 2)",
    )
    q.add_argument("--period", type=float, default=0.02, help="control period of every method [s]")
    q.add_argument("--bound", type=float, default=0.0, help="disturbance bound ‖w‖∞ (0: none)")
    q.add_argument("--u-max", type=float, default=math.inf, help="input box |u_i| <= u_max (default inf)")
    input_map_opt(q)
    q.add_argument(
        "--sweep",
        action="append",
        metavar="KEY=V1,V2,...",
        help="sweep period, bound or u_max (repeatable; the grid is their product)",
    )
    q.add_argument(
        "--disturbance",
        default="random",
        metavar="CLASS",
        help="disturbance class of every seed: random (default), bias, gust, bang-bang, push "
        "(a heuristic push, the same rule for all; 'adversarial' is its earlier name), "
        "worst (each method's own hardest push)",
    )
    q.add_argument(
        "--gain-scale",
        default="1,1",
        metavar="LO,HI",
        help="plant g scaled per input by a factor drawn per seed in [LO, HI], declared to every method",
    )
    q.add_argument(
        "--gain-error", type=float, default=0.0, help="plant g scaled by (1 + this), told to no method"
    )
    q.add_argument("--drift", type=float, default=0.0, help="unmodelled plant drift amplitude")
    q.add_argument(
        "--matrix",
        action="store_true",
        help="run every method over the scenario matrix (disturbance class x rate x u_max x gain range)",
    )
    q.add_argument(
        "--grid",
        action="append",
        metavar="KEY=V1,V2,...",
        help="with --matrix: replace an axis (disturbance, period, u_max, gain_scale as LO:HI, bound)",
    )
    q.add_argument("--seed", type=int, default=0, help="first seed")
    q.add_argument("--workers", type=int, default=2, help="local processes (default 2)")
    q.add_argument("--dask", metavar="ADDRESS", help="run on an existing Dask cluster instead")
    q.add_argument(
        "--save-trajectories",
        action="store_true",
        help="also write every run's samples to trajectories/<method>/<case>/seed<k>.csv",
    )
    q.add_argument(
        "--no-native-timing",
        action="store_true",
        help="do not time the generated C call of the STT rows (a C compile per STT method and sweep point)",
    )
    q.add_argument(
        "--tune",
        action="store_true",
        help="tune every method at every study point on tuning seeds before evaluating (tuning.json)",
    )
    q.add_argument(
        "--tune-configs",
        type=int,
        metavar="N",
        help="with --tune: configurations per method and study point, the same for every method (default 6)",
    )
    q.add_argument(
        "--tune-runs",
        type=int,
        metavar="K",
        help="with --tune: tuning seeds per configuration (default 3; from seed 1000, disjoint from the "
        "evaluation seeds)",
    )
    q.add_argument("--quiet", action="store_true", help="no progress bar")
    q.set_defaults(func=cmd_compare)

    q = sub.add_parser("methods", help="list the method tokens of demo/compare")
    q.set_defaults(func=cmd_methods)

    q = sub.add_parser("specs", help="list the built-in tasks")
    q.set_defaults(func=cmd_specs)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except PlanError as exc:  # valid input, but no certified plan exists
        print(f"stt-sym: no certified plan: {exc}", file=sys.stderr)
        return EXIT_FAILED
    except SpecError as exc:
        print(f"stt-sym: error: {exc}", file=sys.stderr)
        return EXIT_INVALID
    except BrokenPipeError:  # the reader of stdout went away (`stt-sym specs | head`): nothing to say
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_OK
    except OSError as exc:  # e.g. --out names a file, or a folder that cannot be written
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"stt-sym: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return EXIT_INVALID
    except KeyboardInterrupt:  # pragma: no cover
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
