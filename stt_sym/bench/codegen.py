"""Benchmark of one controller call: generated C, CasADi from Python, plain NumPy.

    python -m stt_sym.bench.codegen

Measured in one run on the paper's case study at a time when a detour is active (t = 30 s, the
tube bent in x2 over U2/U3): the closed-form and the smooth tube with the paper's law, and the
minimum-effort tube with its default law and with the feedforward law that the sampled-data design
picks at a 0.1 s tick. The C figure is the median over 9 loops of 10⁶ ``stt_control`` calls in a
compiled program, in CPU time of the thread (time-slicing with other jobs does not count; the
fastest loop beside it); Python figures are medians of wall time over repeated calls.
The code size is the machine code (``.text`` sections) of the compiled generated file
``sttgen.c``, which holds every exported function (controller, tick, tube, Jacobians, plant).
Each case is timed in double and in single precision (``codegen --precision single``: float
arithmetic and float libm calls; on a desktop x86-64 CPU both are hardware, so the figure shows
the libm and conversion costs, not the ~10x of an MCU that emulates double).

The unicycle (``python -m stt_sym.bench.codegen unicycle`` for this part alone): the public arena's
disks with a box wide enough for a certified 100 Hz design (v in [-1, 1] m/s, |ω| <= 10 rad/s; the
arena's own box certifies no held design), the minimum-effort tube of the look-ahead point; one
``stt_tick`` of the exported robot controller (the output's law, (v, ω) = G(θ)⁻¹ p̂, the clip) at
t = 5 s, the look-ahead point inside the tube, in double and in single precision, timed as above.

The double integrator (``python -m stt_sym.bench.codegen double_integrator``): the built-in
reach-avoid task held at 10 Hz, one ``stt_tick`` of the exported controller (y = q + β q′, the
output's law, u = (v − q′)/λ, the clip) at t = 7 s, the output inside the tube, timed as above.

The planar arm (``python -m stt_sym.bench.codegen planar_arm``): the built-in task's uncertified
model-free law (τ = K_v (v − q′), clipped to the torque box, ``codegen --force``) at its default
tick (:func:`stt_sym.export.robot.arm_default_step`), one ``stt_tick`` at t = 2 s, the joint angles
inside the tube, joint rates 0.2 rad/s, timed as above.
"""

from __future__ import annotations

import sys
import tempfile
import time
import tomllib

import numpy as np

from stt_sym import builtin_spec_path, load_spec, synthesize
from stt_sym.export import codegen
from stt_sym.task import geometry as geo


def numpy_controller(plan, kappa):
    """The same law on the closed-form tube, in plain NumPy (one call = one state)."""
    width = np.array(plan.width)

    def u(t, x):
        lo = np.array(plan.closed_form_lower(t, geo.NUMPY), dtype=float)
        gd = width
        e = (2 * x - (2 * lo + gd)) / gd
        e = np.clip(e, -(1 - 1e-9), 1 - 1e-9)
        return -kappa * 4.0 / (gd * (1 - e**2)) * np.log((1 + e) / (1 - e))

    return u


def c_call_ns(syn, t: float, x: np.ndarray, z: np.ndarray) -> float:
    """Median nanoseconds per ``stt_control`` call over 9 compiled 10⁶-call loops."""
    return float(np.median(codegen.call_times_ns(syn, t, x, z)))


def code_size(syn) -> dict[str, int]:
    """Bytes of the compiled generated file ``sttgen.c`` by kind of section (text, data)."""
    with tempfile.TemporaryDirectory() as d:
        code = codegen.generate(syn, d)
        return codegen.object_sizes(code)


def _median_call(fn, repeat=20000) -> float:
    ts = []
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(repeat // 5):
            fn()
        ts.append((time.perf_counter() - t0) / (repeat // 5))
    return float(np.median(ts))


def _case(spec, t: float, **kw):
    syn = synthesize(spec, check=False, **kw)
    z = syn.tube.integrate_z(np.array([0.0, t]))[-1]
    lo, up = (np.asarray(a).ravel() for a in syn.tube.bounds(t, z))
    return syn, 0.5 * (lo + up) + 0.1 * (up - lo), z


def main() -> None:
    spec = load_spec(builtin_spec_path("paper_case"))
    t = 30.0
    print(f"one controller call on {spec.name} at t = {t:g} s (detour active)")
    cases = (
        ("closed-form", {"kind": "closed-form"}),
        ("smooth", {"kind": "smooth"}),
        ("optimal", {"kind": "optimal"}),
        ("optimal, 0.1 s tick", {"kind": "optimal", "period": 0.1}),
    )
    for name, kw in cases:
        syn, x, z = _case(spec, t, **kw)
        times = codegen.call_times_ns(syn, t, x, z)
        f = syn.controller.function
        ns_py = 1e9 * _median_call(lambda f=f, x=x, z=z: f(t, x, z))
        size = code_size(syn)
        ns = float(np.median(times))
        print(
            f"  {name:<20s} {syn.controller.law:<11s} C {ns:7.1f} ns (fastest loop {times.min():6.1f})   "
            f"CasADi from Python {ns_py / 1e3:6.2f} us ({ns_py / ns:5.0f}x C)   "
            f"sttgen.o text {size['text'] / 1024:5.1f} KB"
        )
        times_f = codegen.call_times_ns(syn, t, x, z, precision="single")
        ns_f = float(np.median(times_f))
        print(
            f"  {'':<20s} {'':<11s} C float {ns_f:7.1f} ns (fastest loop {times_f.min():6.1f}; "
            f"{ns_f / ns:4.2f}x double)"
        )
    syn, x, _ = _case(spec, t, kind="closed-form")
    np_u = numpy_controller(syn.plan, spec.controller.kappa)
    ns_np = 1e9 * _median_call(lambda: np_u(t, x))
    print(f"  closed-form          plain NumPy {ns_np / 1e3:7.2f} us")
    print("  targets: closed-form <= 60 ns; optimal (both laws) <= 150 ns and <= 32 KB of machine code")


def unicycle_design(period: float = 0.01):
    """(task, synthesis) of the unicycle case of this benchmark (module docstring)."""
    from stt_sym.task.spec import spec_from_dict
    from stt_sym.task.task import as_task

    data = tomllib.loads(builtin_spec_path("unicycle_arena").read_text())
    data["controller"] = {"u_min": [-1.0, -10.0], "u_max": [1.0, 10.0]}
    task = as_task(spec_from_dict(data, name="unicycle_arena (wide box)"))
    return task, synthesize(task, period=period, w_max=0.0)


def _robot_tick_times(
    whose: str, task, syn, t: float, x: np.ndarray, certified: bool, step: float | None = None
) -> None:
    """Print the C tick's time of a robot's controller at (t, x), in double and single precision,
    against the CasADi Function called from Python (``step``: the tick, default the design's period)."""
    from stt_sym.control.robot import RobotController
    from stt_sym.export import robot as rx

    z = np.zeros(0)
    step = syn.period if step is None else step
    f = RobotController(syn.controller, task.robot).function
    ns_py = 1e9 * _median_call(lambda: f(t, x, z))
    print(
        f"one stt_tick of {whose} controller on {task.stated_spec.name} at t = {t:g} s "
        f"({syn.label} tube, {syn.controller.law} law, h = {step:g} s, "
        f"held loop {'certified' if certified else 'NOT certified'})"
    )
    for precision in ("double", "single"):
        times = rx.robot_call_times_ns(syn, task, t, x, z, precision=precision, step=step)
        ns = float(np.median(times))
        print(
            f"  {precision:<7s} C {ns:7.1f} ns median per tick (fastest loop {times.min():6.1f}; thread CPU "
            f"time, 9 x 10^6 ticks)"
            + (f"   CasADi from Python {ns_py / 1e3:6.2f} us" if precision == "double" else "")
        )
    print("  target: <= 200 ns per tick")


def unicycle_main() -> None:
    task, syn = unicycle_design()
    t, theta, ell = 5.0, 0.7, task.robot.offset
    lo, up = (np.asarray(a).ravel() for a in syn.tube.bounds(t, np.zeros(0)))
    p = 0.5 * (lo + up) + 0.1 * (up - lo)
    x = np.array([p[0] - ell * np.cos(theta), p[1] - ell * np.sin(theta), theta])
    _robot_tick_times("the unicycle's", task, syn, t, x, syn.sampled.certified)


def double_integrator_design():
    """(task, design) of the double-integrator case of this benchmark: the built-in reach-avoid
    task held at its 10 Hz period (:func:`stt_sym.synthesis.second_order.design_second_order`)."""
    from stt_sym.synthesis.second_order import design_second_order

    design = design_second_order(load_spec(builtin_spec_path("double_integrator_reach_avoid")))
    return design.task, design


def double_integrator_main() -> None:
    task, design = double_integrator_design()
    syn, robot = design.synthesis, task.robot
    t = 7.0
    lo, up = (np.asarray(a).ravel() for a in syn.tube.bounds(t, np.zeros(0)))
    y = 0.5 * (lo + up) + 0.1 * (up - lo)
    qd = np.full(robot.m, 0.5)
    x = np.concatenate([y - robot.beta * qd, qd])
    _robot_tick_times("the double integrator's", task, syn, t, x, design.certified)


def planar_arm_main() -> None:
    from stt_sym.export import robot as rx
    from stt_sym.synthesis.planar_arm import design_arm

    design = design_arm(load_spec(builtin_spec_path("planar_arm")))
    syn, task = rx.arm_export(design)
    t = 2.0
    lo, up = (np.asarray(a).ravel() for a in syn.tube.bounds(t, np.zeros(0)))
    q = 0.5 * (lo + up) + 0.1 * (up - lo)
    x = np.concatenate([q, np.full(2, 0.2)])
    _robot_tick_times("the planar arm's", task, syn, t, x, False, step=rx.arm_default_step(design))


PARTS = {
    "unicycle": unicycle_main,
    "double_integrator": double_integrator_main,
    "planar_arm": planar_arm_main,
}

if __name__ == "__main__":
    part = sys.argv[1:]
    if len(part) == 1 and part[0] in PARTS:
        PARTS[part[0]]()
    else:
        main()
        for run in PARTS.values():
            run()
