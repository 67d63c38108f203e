"""C export of a robot's STT controller: the unicycle's (v, ω) from (t, x, y, θ) and the tube state.

The controller is :class:`~stt_sym.control.robot.RobotController`: the output's STT law at the
look-ahead point p = (x, y) + ℓ (cos θ, sin θ), through (v, ω) = G(θ)⁻¹ p̂, clipped to the robot's
box, finite for every input. The same CasADi expressions the robot's run simulates are written by
the code generator of the first-order export (:mod:`~stt_sym.export.templates`: strict C99, the
single-precision rewrite), behind the same API (``stt_api.h``) with the robot's dimensions:

* ``stt_control(t, x, z, u, e)``: x = (x, y, θ) (``STT_NX`` = 3), u = (v, ω) (``STT_NU`` = 2),
  e the normalised error of the output (``STT_NY`` = 2); returns the violation flag,
* ``stt_tick(t, x, z, h, u, e)``: u, then z advanced to t + h (h checked as for a plant),
* ``stt_tube``, ``stt_tube_rhs``, ``stt_jacobians`` (du_dx is STT_NU × STT_NX),
* ``stt_plant_step(t, x, u, h, x_next)``: the robot's own model held on a tick, RK4 with 4
  substeps and the task's disturbance (:meth:`stt_sym.task.robots.Robot.step_function`, the
  simulator's Function), in double in either precision,
* ``stt_clearance(t, x)``: the body's signed distance to the nearest obstacle (the obstacles grown
  by the body radius, :func:`stt_sym.task.robots.metric_spec`, as a run is judged).

For a tube with pieces the controller and the tick evaluate only the piece of t, by the rule of
the first-order export (:data:`~stt_sym.export.functions.PIECES_GAIN`), the composed law built on
each piece's form by :meth:`RobotController.law_on`, so the operations are the reference's.

``stt_closed_loop.c`` runs the robot's model in closed loop with the exported controller (held
input at the tick, the controller fed the state as ``stt_real``) and judges it as ``run`` does
(:func:`stt_sym.sim.robot.robot_between`): T reached by t_c and stayed in from some time ≤ t_c,
the body clear of every obstacle at the samples and, by the Lipschitz bound of a tick, between
them; staying in T proven between samples as well; every value finite.

Single precision: the float error in (v, ω) is measured (the compiled float controller against
the double expression) at the float run's ticks and at random points of the certified set with
every heading, beside a sampled first-order estimate (:func:`~stt_sym.export.precision.rounding_error_bound`,
times :data:`~stt_sym.export.precision.SAFETY`). Neither is a proof: the proven analysis of the
first-order export (:func:`~stt_sym.export.precision.proven_float_error`) needs a box of the
controller's inputs, and the certificate bounds the output p, not the heading θ, whose rounding
(≤ 2⁻²⁴ |θ|) grows with the turns the robot has made.

The double integrator (x = (q, q′), u = clip((v(t, q + β q′) − q′)/λ)) and the planar arm go the
same way. The arm's law τ = clip(K_v (v(t, q) − q′)) is its design's
(:func:`stt_sym.synthesis.planar_arm.design_arm`), whose certificate, where it has one, is of the
continuous-time loop; no certificate covers the held loop the C runs. :func:`arm_export` makes its
synthesis and task (the plant's masses scaled, :meth:`PlanarArm.with_plant`), the header and the
closed loop say the law is uncertified at the tick and why (:func:`arm_uncertified_reason`), and the
loop is judged at the samples only, as the arm's ``run`` judges it (docs/design.md §13).
"""

from __future__ import annotations

import math
import subprocess
import tempfile
from pathlib import Path

import casadi as ca
import numpy as np

from stt_sym.control.robot import RobotController
from stt_sym.errors import SpecError
from stt_sym.export.compile import c_controller, compile_code, find_compiler, time_calls
from stt_sym.export.functions import (
    _PREFIX,
    PIECES_GAIN,
    CallCost,
    _piecewise_cost,
    _piecewise_law,
    _size,
    check_precision,
    clearance_function,
    for_precision,
    law_functions,
    operation_counts,
    plant_step_function,
)
from stt_sym.export.precision import LIBM_ULPS, SAFETY, rounding_error_bound
from stt_sym.export.templates import (
    GeneratedCode,
    _api_declarations,
    _api_defines,
    _api_opening,
    _api_source,
    _c_array,
    _cost_comment,
    _law_comment,
    _plant_source,
    _precision_comment,
    _Real,
    _trace_c,
    write_casadi_sources,
)
from stt_sym.sim.robot import _obstacle_speed
from stt_sym.task.disturbances import disturbance_for
from stt_sym.tubes.base import Piecewise

__all__ = [
    "arm_default_step",
    "arm_export",
    "arm_held_python",
    "arm_uncertified_reason",
    "arm_vs_python",
    "robot_call_times_ns",
    "robot_controller",
    "robot_export_functions",
    "robot_float_error",
    "robot_generate",
    "robot_reference_functions",
    "robot_run_trace",
    "robot_vs_python",
]

#: Tolerance of the double C controller against the CasADi expression it is generated from:
#: |u_C − u_py| ≤ DOUBLE_TOLERANCE (1 + |u_py|) (the same operations, in the same order, the same libm).
DOUBLE_TOLERANCE = 1e-12


def robot_controller(syn, task, precision: str = "double") -> RobotController:
    """The robot's controller of ``syn`` as it is exported in ``precision`` (the single-precision
    law saturates e at the largest float below 1, :func:`~stt_sym.export.functions.for_precision`)."""
    return RobotController(for_precision(syn, precision).controller, task.robot)


def robot_disturbance(task):
    problem = task.stated_spec
    try:  # a kind that needs the task's sets (push) is one of those that depend on the state
        dist = disturbance_for(problem.disturbance, task.robot.n, spec=None)
    except SpecError:
        dist = None
    if dist is None or dist.state_dependent:
        raise SpecError(
            f"disturbance.kind={problem.disturbance.kind!r}: a robot's model takes a disturbance of time "
            "only (none, sinusoidal, random, bias, gust, bang-bang)"
        )
    return dist


def robot_reference_functions(syn, task, precision: str = "double") -> dict[str, ca.Function]:
    """The exported Functions as the composed law on the tube's own expressions, by C name (the
    controller is :attr:`RobotController.function`'s expression; the plant the simulator's step)."""
    rc = robot_controller(syn, task, precision)
    robot, tube = task.robot, syn.tube
    t, x, z, u, e, viol = rc.symbols
    plant = plant_step_function(robot.step_function(robot_disturbance(task).expr), robot.n, robot.m)
    fns = [
        *law_functions(tube, t, x, z, u, e, viol, tube.lower_expr(t, z), tube.upper_expr(t, z)),
        plant,
        clearance_function(task.metrics_spec.unsafe, robot.n, robot.k),
    ]
    return {f.name(): f for f in fns}


def _piecewise(rc: RobotController, pieces) -> dict[str, Piecewise]:
    return _piecewise_law(rc, rc.robot.n, pieces)


def _robot_exports(syn, task, precision: str = "double"):
    """(Functions, costs) written to C, by the first-order export's rule
    (:func:`stt_sym.export.functions.export_functions`): the piece of t only, where that is cheaper."""
    ref = robot_reference_functions(syn, task, precision)
    whole = {name: CallCost(None, (operation_counts(f),)) for name, f in ref.items()}
    pieces = syn.tube.pieces()
    if pieces is None:
        return ref, whole
    pw = _piecewise(robot_controller(syn, task, precision), pieces)
    control = f"{_PREFIX}controller"
    if max(_piecewise_cost(pw[control]).totals()) > PIECES_GAIN * sum(
        operation_counts(ref[control]).values()
    ):
        return ref, whole
    fns, costs = {}, {}
    for name, f in ref.items():
        p = pw.get(name)
        if p is not None and (name in (control, f"{_PREFIX}step") or _size(p) <= _size(f)):
            fns[name] = p.function
            costs[name] = costs[control] if name == f"{_PREFIX}step" else _piecewise_cost(p)
        else:
            fns[name], costs[name] = f, whole[name]
    return fns, costs


def robot_export_functions(syn, task, precision: str = "double") -> dict[str, ca.Function]:
    """The CasADi Functions the robot's C code is generated from, by C name."""
    return _robot_exports(syn, task, precision)[0]


# --- the pieces of both robots' stt_closed_loop.c ---------------------------------------------------


def _loop_opening(
    problem, spec, n_steps: int, step: float, dist, obs: float, size, before=(), after=()
) -> str:
    """The includes, the run's constants (``before`` and ``after``: more, as pairs of a name and its
    value, around the disturbance's and the obstacles' bounds) and the start and the target (arrays
    of ``size`` positions)."""
    lines = ["#include <math.h>", "#include <stdio.h>", "#include <string.h>", '#include "stt_api.h"', ""]
    lines += [f"#define N_STEPS {n_steps}L", f"#define PLANT_STEP {step!r}", f"#define T_C {problem.t_c!r}"]
    lines += [f"#define {name} {value}" for name, value in before]
    lines += [f"#define W_BAR {float(dist.bound)!r}", f"#define OBSTACLE_SPEED {float(obs)!r}"]
    lines += [f"#define {name} {value}" for name, value in after]
    lines += [
        "",
        f"static const double x0[STT_NX] = {_c_array(problem.state0)};",
        f"static const double target_lo[{size}] = {_c_array(spec.target.lo)};",
        f"static const double target_hi[{size}] = {_c_array(spec.target.hi)};",
    ]
    return "\n".join(lines) + "\n"


def _target_margin_c(size) -> str:
    return f"""/* The position's smallest margin to T's faces (< 0: outside T). */
static double target_margin(const double x[]) {{
  double m = INFINITY;
  int i;
  for (i = 0; i < {size}; ++i) {{
    if (!(x[i] - target_lo[i] >= m)) m = x[i] - target_lo[i];
    if (!(target_hi[i] - x[i] >= m)) m = target_hi[i] - x[i];
  }}
  return m;
}}
"""


#: main's locals both loops declare.
_LOOP_LOCALS = """  stt_real xc[STT_NX], z[STT_NZ_ALLOC], z_used[STT_NZ_ALLOC], u[STT_NU], e[STT_NY];
  const stt_real h = STT_STEP;
  const int trace = argc > 1 && strcmp(argv[1], "--trace") == 0;
  long k, settle = 0, stay_start = 0;
  int i, violated = 0, finite = 1, collided, between_proven, stay_proven, satisfied;
"""

#: The tick up to the controller's outputs: the state as the controller sees it, the tick, finiteness
#: and the largest |e|.
_TICK_HEAD = """  stt_reset(z);
  for (k = 0; k <= N_STEPS; ++k) {
    t = (double)k * PLANT_STEP;
    for (i = 0; i < STT_NX; ++i) xc[i] = (stt_real)x[i];
    for (i = 0; i < STT_NZ; ++i) z_used[i] = z[i];
    violated |= stt_tick((stt_real)t, xc, z, h, u, e) != 0;
    for (i = 0; i < STT_NU; ++i) {
      ud[i] = (double)u[i];
      if (!isfinite(ud[i])) finite = 0;
    }
    for (i = 0; i < STT_NX; ++i) if (!isfinite(x[i])) finite = 0;
    for (i = 0; i < STT_NY; ++i) if (fabs((double)e[i]) > max_e) max_e = fabs((double)e[i]);
"""


def _tick_judgement(speed: str, speed_line: str = "") -> str:
    """The tick's trace line, clearance and target margin, and the between-sample bounds with the
    positions' speed ``speed`` on the tick (``speed_line`` declares it)."""
    return f"""{_trace_c("STT_NU", "STT_NY")}    clear = (double)stt_clearance((stt_real)t, xc);
    if (!(clear >= min_clear)) min_clear = clear;
    margin = target_margin(x);
    if (k > 0) {{
{speed_line}      const double lower = 0.5 * (clear_prev + clear - ({speed} + OBSTACLE_SPEED) * PLANT_STEP);
      if (!(lower >= min_between)) min_between = lower;
      if (!(margin >= 0.0)) stay_start = k + 1;
      else if (!(0.5 * (margin_prev + margin - {speed} * PLANT_STEP) > 0.0)) stay_start = k;
    }} else if (!(margin >= 0.0)) {{
      stay_start = 1;
    }}
    if (!(margin >= 0.0)) settle = k + 1;
    if (margin >= 0.0 && reach_time < 0.0 && t <= T_C + 1e-12) reach_time = t;
    clear_prev = clear;
    margin_prev = margin;
"""


#: The plant's step to the next tick, closing the loop.
_TICK_STEP = """    stt_plant_step(t, x, ud, PLANT_STEP, xn);
    for (i = 0; i < STT_NX; ++i) x[i] = xn[i];
  }
"""

#: After the loop: the verdict and the JSON report up to the robot's own entries.
_VERDICT = """  if (settle <= N_STEPS && (double)settle * PLANT_STEP <= T_C + 1e-12)
    stay_time = (double)settle * PLANT_STEP;
  if (stay_start <= N_STEPS && (double)stay_start * PLANT_STEP <= T_C + 1e-12)
    stay_proven_time = (double)stay_start * PLANT_STEP;
  collided = !finite || !(min_clear > 0.0);
  between_proven = !collided && min_between > 0.0;
  stay_proven = stay_proven_time >= 0.0;
  satisfied = finite && reach_time >= 0.0 && stay_time >= 0.0 && !collided && between_proven && stay_proven;
  printf("{\\"final_state\\": [");
  for (i = 0; i < STT_NX; ++i) printf("%s%.17g", i ? ", " : "", x[i]);
  printf("], \\"t_end\\": %.17g, \\"satisfied\\": %s, \\"reached\\": %s, \\"reach_time\\": %.17g, ",
         t, satisfied ? "true" : "false", reach_time >= 0.0 ? "true" : "false", reach_time);
  printf("\\"stay_time\\": %.17g, \\"stay_proven\\": %s, \\"collided\\": %s, \\"min_clearance\\": %.17g, ",
         stay_time, stay_proven ? "true" : "false", collided ? "true" : "false", min_clear);
  printf("\\"between_samples\\": \\"%s\\", \\"clearance_bound\\": %.17g, ",
         between_proven ? "proven" : collided ? "violated" : "undecided",
         between_proven ? (min_between < min_clear ? min_between : min_clear) : -1.0);
  printf("\\"inside_tube\\": %s, \\"max_abs_e\\": %.17g, ", violated ? "false" : "true", max_e);
"""


def _header(syn, task, step: float, costs, real: _Real, check=None) -> str:
    robot, problem, tube = task.robot, task.stated_spec, syn.tube
    names, lo_hi = robot.input_names, zip(robot.u_lo, robot.u_hi)
    box = ", ".join(f"{n} in [{lo:g}, {hi:g}]" for n, (lo, hi) in zip(names, lo_hi))
    if _arm(robot):
        about = _comment_lines(
            f"The tube Gamma(t) = [gamma_l(t), gamma_u(t)] is over the positions y = q of the "
            f"{robot.description}. The output's law gives the rate command v; the input is the "
            f"model-free {robot.input_names[0].rstrip('0123456789')} = K_v (v - q'), K_v = {robot.k_v!r} "
            f"(no model terms), clipped to the input box ({box}). The plant model (stt_plant_step) has "
            "the model's masses x "
            f"{_plant_scale(robot):g}."
        ) + _comment_lines("UNCERTIFIED at this tick (exported with --force): " + _arm_reason(check, step))
        dims = """ * Dimensions: the state x = (q, q') has STT_NX entries (positions or joint angles, then
 * rates), the input u (torques or accelerations) STT_NU, e, gamma_l, gamma_u (the positions')
 * STT_NY; the tube state z has STT_NZ (0 for static tubes: pass NULL). Times in seconds, angles in
 * radians. No function allocates memory; all are reentrant apart from sharing read-only constants.
 * Every output is finite
 * for every input (NaN and infinities included).
"""
        apply = "tau = u"
    elif _second_order(robot):
        k = robot.k
        about = f""" * The tube Gamma(t) = [gamma_l(t), gamma_u(t)] is over the output y = q + beta q' of the
 * double integrator q'' = u + w ({k} positions), beta = h/2 = {robot.beta!r} s. The output's law
 * gives v; the input is u = (v - q') / lambda, lambda = h = {robot.lam!r} s, clipped to the box ({box}).
 * The obstacles of the output's task are the task's grown by l = beta v_max + body radius
 * ({robot.body_radius:g} m), its target shrunk by l.
"""
        dims = """ * Dimensions: the state x = (q, q') has STT_NX entries (positions, then velocities),
 * the input u (accelerations) STT_NU, e, gamma_l, gamma_u (the output's) STT_NY; the tube state z has STT_NZ
 * (0 for static tubes: pass NULL). Times in seconds. No function allocates memory; all are
 * reentrant apart from sharing read-only constants. Every output is finite for every input
 * (NaN and infinities included).
"""
        apply = "u"
    else:
        about = f""" * The tube Gamma(t) = [gamma_l(t), gamma_u(t)] is over the robot's look-ahead point
 * p = (x, y) + l (cos theta, sin theta), l = {robot.offset:.6g} m. The output's law gives p_hat; the input is
 * (v, omega) = G(theta)^-1 p_hat: v = cos(theta) p_hat_1 + sin(theta) p_hat_2,
 * omega = (-sin(theta) p_hat_1 + cos(theta) p_hat_2) / l, clipped to the robot's box ({box}).
 * The obstacles of the output's task are the task's grown by l + body radius ({robot.body_radius:g} m).
"""
        dims = """ * Dimensions: the state x = (x, y, theta) has STT_NX entries, the input
 * u = (v, omega) STT_NU, e, gamma_l, gamma_u (the look-ahead point's) STT_NY; the tube state z
 * has STT_NZ (0 for static tubes: pass NULL). Times in seconds, angles in radians. No function
 * allocates memory; all are reentrant apart from sharing read-only constants. Every output is
 * finite for every input (NaN and infinities included).
"""
        apply = "(v, omega) = u"
    opening = _api_opening(real, "STT_NU", "the point left the tube", apply)
    sizes = [("STT_NX", robot.n), ("STT_NU", robot.m), ("STT_NY", robot.k)]
    lookahead = [("STT_LOOKAHEAD", real.lit(robot.offset))]
    defines = _api_defines(real, sizes, tube.nz, problem.t_c, step, syn.controller.kappa, lookahead)
    declarations = _api_declarations(
        control="/* u at (t, x, z); e (STT_NY, may be NULL) receives the output's normalised error.\n",
        tube="/* The tube bounds (STT_NY each) at (t, z). */",
        rhs="/* The tube's internal dynamics zdot(t, z) (nothing for static tubes). */",
        jacobians="/* Exact derivatives: du_dx (STT_NU x STT_NX, column-major), du_dt "
        "(STT_NU, along the tube's own\n"
        " * flow) and dgamma_dt (STT_NY). Any output may be NULL. */",
        plant=f"/* The {robot.description}, with the task's disturbance on every state: "
        "one RK4 step (4 substeps)\n"
        " * from t to t + h with u held. For simulation only; in double in either precision. */",
        clearance="/* Signed distance of the robot's body (a ball of radius "
        f"{robot.body_radius:g} m around its position) to the\n"
        " * nearest obstacle at time t: the obstacles grown by the body radius "
        "(disks exactly, boxes by their\n"
        " * L-infinity gap). <= 0 is a collision. For simulation and monitoring. */",
    )
    return f"""/* stt_api.h: STT controller of the {robot.name} for task '{problem.name}'
 * (tube: {tube.label}), generated by stt_sym.
 *
{about}{_law_comment(syn, step)}{_precision_comment(real)} *
{dims} *
{_cost_comment(costs)} *
{opening}{defines}
{declarations}"""


def _closed_loop(syn, task, step: float, real: _Real) -> str:
    robot, problem = task.robot, task.stated_spec
    spec = task.metrics_spec
    t_end = problem.t_end
    n_steps = max(1, round(t_end / step))
    dist = robot_disturbance(task)
    obs = max((_obstacle_speed(u, float(n_steps * step)) for u in spec.unsafe), default=0.0)
    k = robot.k
    precision = "single" if real.single else "double"
    gain = [("GAIN_HI", repr(float(robot.loop.gain_range[1])))]
    opening = _loop_opening(problem, spec, n_steps, step, dist, obs, k, before=gain)
    speed = "      const double speed = GAIN_HI * fabs(v_prev) + sqrt(2.0) * W_BAR;\n"
    judgement = _tick_judgement("speed", speed)
    return f"""/* stt_closed_loop.c: the {robot.name} in closed loop with the generated controller, judged as
 * `stt-sym run` judges a robot's run (stt_sym.sim.robot): T reached at a sample by t_c and every
 * sample in T from some time <= t_c on; the body clear of every obstacle at the samples and, by the
 * Lipschitz bound of a tick (the position moves at most h (s_hi |v_k| + sqrt(2) w_bar), an obstacle
 * at most h times its speed), between them; staying in T proven between samples by the same bound;
 * every value finite. inside_tube: every sample strictly inside the tube (|e_i| < 1).
 * Prints the outcome as JSON; exit code 0 when the task was met inside the tube.
 * The robot's model runs in double; the controller sees the state and the time as stt_real.
 * With --trace, one line per tick before the JSON: k t x[STT_NX] u[STT_NU] e[STT_NY] z[STT_NZ]
 * (z as the tick used it). */
{opening}
{_target_margin_c(k)}
int main(int argc, char **argv) {{
  double x[STT_NX], ud[STT_NU], xn[STT_NX];
  double t = 0.0, reach_time = -1.0, max_e = 0.0, max_v = 0.0, max_w = 0.0;
  double clear, clear_prev = 0.0, min_clear = INFINITY, min_between = INFINITY;
  double margin, margin_prev = 0.0, v_prev = 0.0, stay_time = -1.0, stay_proven_time = -1.0;
{_LOOP_LOCALS}  for (i = 0; i < STT_NX; ++i) x[i] = x0[i];
{_TICK_HEAD}    if (fabs(ud[0]) > max_v) max_v = fabs(ud[0]);
    if (fabs(ud[1]) > max_w) max_w = fabs(ud[1]);
{judgement}    v_prev = ud[0];
    if (k == N_STEPS) break;
{_TICK_STEP}{_VERDICT}  printf("\\"peak_abs_v\\": %.17g, \\"peak_abs_omega\\": %.17g, ", max_v, max_w);
  printf("\\"finite\\": %s, \\"precision\\": \\"{precision}\\"}}\\n", finite ? "true" : "false");
  return satisfied && !violated ? 0 : 1;
}}
"""


def _second_order(robot) -> bool:
    """A second-order robot (:class:`~stt_sym.task.second_order.SecondOrderRobot`): state (q, q′),
    the input on the accelerations."""
    return hasattr(robot, "tick_speed") and hasattr(robot, "v_max")


def _closed_loop_second_order(syn, task, step: float, real: _Real, check) -> str:
    """``stt_closed_loop.c`` of a double integrator: the run's judgement (:func:`_closed_loop`) with
    the positions' speed on a tick from the robot's own bound (:meth:`SecondOrderRobot.tick_speed`),
    and the independent check that q′ and u stayed in their boxes and inside the certified bounds."""
    robot, problem = task.robot, task.stated_spec
    spec = task.metrics_spec
    n_steps = max(1, round(problem.t_end / step))
    dist = robot_disturbance(task)
    obs = max((_obstacle_speed(u, float(n_steps * step)) for u in spec.unsafe), default=0.0)
    k = robot.k
    precision = "single" if real.single else "double"
    v_bound = check.v_bound if check is not None else robot.v_max
    u_bound = check.u_bound if check is not None else robot.u_max
    opening = _loop_opening(problem, spec, n_steps, step, dist, obs, "NQ", after=[("NQ", k)])
    return f"""/* stt_closed_loop.c: the {robot.name} in closed loop with the generated controller, judged as
 * `stt-sym run` judges a robot's run (stt_sym.sim.robot): T reached at a sample by t_c and every
 * sample in T from some time <= t_c on; the body clear of every obstacle at the samples and, by the
 * Lipschitz bound of a tick, between them; staying in T proven between samples by the same bound;
 * every value finite. inside_tube: every sample strictly inside the tube (|e_i| < 1).
 * On a tick of length h with u_k held, q'(t_k + tau) = q'_k + tau u_k + int w, so per position
 * |q'_i| <= max(|q'_k,i|, |q'_k,i + h u_k,i|) + h w_bar on the whole tick (proven, not sampled): that
 * bounds the positions' speed (Euclidean) for the clearance, and is checked against v_max
 * (velocity_in_box). The applied input is checked against the certified bound u_bar < u_max
 * (input_within_certified: then the actuator's clip never acted) and the sampled velocity against the
 * certified v_bar (velocity_within_certified).
 * Prints the outcome as JSON; exit code 0 when the task was met inside the tube with q' and u in their
 * boxes. The robot's model runs in double; the controller sees the state and the time as stt_real.
 * With --trace, one line per tick before the JSON: k t x[STT_NX] u[STT_NU] e[STT_NY] z[STT_NZ]
 * (z as the tick used it). */
{opening}static const double v_max[NQ] = {_c_array(robot.v_max)};
static const double u_max[NQ] = {_c_array(robot.u_max)};
static const double v_bound[NQ] = {_c_array(v_bound)};
static const double u_bound[NQ] = {_c_array(u_bound)};

{_target_margin_c("NQ")}
/* Per position, the bound of |q'_i| on the tick from x with u held (module comment). */
static double tick_velocity(const double x[], const double u[], int i) {{
  const double a = fabs(x[NQ + i]), b = fabs(x[NQ + i] + PLANT_STEP * u[i]);
  return (a > b ? a : b) + PLANT_STEP * W_BAR;
}}

static void print_array(const char *name, const double a[]) {{
  int i;
  printf("\\"%s\\": [", name);
  for (i = 0; i < NQ; ++i) printf("%s%.17g", i ? ", " : "", a[i]);
  printf("], ");
}}

int main(int argc, char **argv) {{
  double x[STT_NX], ud[STT_NU], xn[STT_NX];
  double t = 0.0, reach_time = -1.0, max_e = 0.0, speed_prev = 0.0;
  double max_u[NQ], max_qd[NQ], max_qd_between[NQ];
  double clear, clear_prev = 0.0, min_clear = INFINITY, min_between = INFINITY;
  double margin, margin_prev = 0.0, stay_time = -1.0, stay_proven_time = -1.0;
{_LOOP_LOCALS}  int v_in_box = 1, v_certified = 1, u_certified = 1, clipped = 0;
  for (i = 0; i < STT_NX; ++i) x[i] = x0[i];
  for (i = 0; i < NQ; ++i) max_u[i] = max_qd[i] = max_qd_between[i] = 0.0;
{_TICK_HEAD}    for (i = 0; i < NQ; ++i) {{
      if (!(fabs(ud[i]) <= max_u[i])) max_u[i] = fabs(ud[i]);
      if (!(fabs(x[NQ + i]) <= max_qd[i])) max_qd[i] = fabs(x[NQ + i]);
      if (!(fabs(ud[i]) < u_max[i])) clipped = 1;
    }}
{_tick_judgement("speed_prev")}    if (k == N_STEPS) break;
    speed_prev = 0.0;
    for (i = 0; i < NQ; ++i) {{
      const double b = tick_velocity(x, ud, i);
      speed_prev += b * b;
      if (!(b <= max_qd_between[i])) max_qd_between[i] = b;
    }}
    speed_prev = sqrt(speed_prev);
{_TICK_STEP}  for (i = 0; i < NQ; ++i) {{
    if (!(max_qd_between[i] <= v_max[i])) v_in_box = 0;
    if (!(max_qd[i] <= v_bound[i] + 1e-9)) v_certified = 0;
    if (!(max_u[i] <= u_bound[i] + 1e-9)) u_certified = 0;
  }}
{_VERDICT}  print_array("peak_abs_u", max_u);
  print_array("peak_abs_qd", max_qd);
  print_array("peak_abs_qd_between", max_qd_between);
  print_array("v_max", v_max);
  print_array("u_max", u_max);
  print_array("v_bound", v_bound);
  print_array("u_bound", u_bound);
  printf("\\"velocity_in_box\\": %s, \\"velocity_within_certified\\": %s, ", v_in_box ? "true" : "false",
         v_certified ? "true" : "false");
  printf("\\"input_within_certified\\": %s, \\"input_clipped\\": %s, ", u_certified ? "true" : "false",
         clipped ? "true" : "false");
  printf("\\"finite\\": %s, \\"precision\\": \\"{precision}\\"}}\\n", finite ? "true" : "false");
  return satisfied && !violated && v_in_box && v_certified && u_certified && !clipped ? 0 : 1;
}}
"""


# --- the planar arm (uncertified: exported only with --force) ----------------------------------------


def _arm(robot) -> bool:
    """A rate-loop robot (the planar arm, :class:`~stt_sym.task.planar_arm.PlanarArm`; a double
    integrator of the continuous design): u = K_v (v − q′), no model."""
    return float(getattr(robot, "k_v", 0.0) or 0.0) > 0.0


def _plant_scale(robot) -> float:
    """The plant's mass scale of a rate-loop robot (1: the model's; a double integrator has none)."""
    return float(getattr(robot, "plant_scale", 1.0))


def _lam_min(design) -> float:
    """λ_min(M) over the design's joint box and declared masses (M = I for a double integrator)."""
    return float(design.bounds.lam_min) if design.bounds is not None else 1.0


def _arm_reason(check, step: float) -> str:
    """Why the arm's exported law is not certified at tick ``step`` (``check``: the
    :class:`~stt_sym.synthesis.planar_arm.ArmDesign`; :func:`arm_uncertified_reason`)."""
    if check is None:
        return "the held rate loop has no certificate"
    return arm_uncertified_reason(check, step)


def arm_uncertified_reason(design, step: float) -> str:
    """Why the arm's law held at tick ``step`` is not certified, in one line: the design's own
    reason when it certifies nothing; else its certificate is of the continuous-time loop and a held
    torque loop has none (its inner loop is stable only for K_v h / λ_min(M) < 2, the ratio at h)."""
    if not design.certified:
        return design.reason
    r = arm_held_ratio(design, step)
    return (
        f"{design.spec.system.model}: the design is certified in continuous time only; held at "
        f"h = {step:g} s the rate loop has no certificate (K_v h / lambda_min(M) = {r:.3g}"
        + (": its inner loop is unstable" if r >= 2 else "")
        + ")"
    )


def _comment_lines(text: str, width: int = 96) -> str:
    """``text`` as lines of a C block comment (" * ...")."""
    import textwrap

    text = text.replace("*/", "* /")
    return "".join(f" * {line}\n" for line in textwrap.wrap(text, width, break_on_hyphens=False))


def arm_export(design, scale: float = 1.0):
    """(synthesis, task) of the planar arm's export from its design
    (:func:`stt_sym.synthesis.planar_arm.design_arm`): the design's tube and output law
    (its certificate, if any, is of the continuous-time loop), the design's robot (its K_v) on the plant whose
    masses are the model's × ``scale`` (:meth:`PlanarArm.with_plant`). Requires a design with a
    law (``design.robot`` not None)."""
    from stt_sym.synthesis.pipeline import Synthesis
    from stt_sym.task.second_order import output_task
    from stt_sym.task.task import Task

    if design.robot is None or design.controller is None:
        raise SpecError(f"{design.spec.system.model}: no law to export ({design.reason})")
    robot = design.robot if float(scale) == 1.0 else design.robot.with_plant(float(scale))
    tube = design.tube
    y_spec = output_task(design.spec, robot)
    syn = Synthesis(tube.plan.spec, tube.plan, tube, design.controller, getattr(tube, "certificate", None),
                    robot.loop, None, (design.reason,))  # fmt: skip
    return syn, Task(y_spec, robot.loop, robot, design.spec)


def arm_default_step(design) -> float:
    """The arm's default tick: the largest h of 1, 2 or 5 × 10^k at which the held torque loop's
    linear part is stable over the design's mass range, K_v h / λ_min(M) < 2 (λ_min over the tube's
    joint box and the declared masses, :class:`~stt_sym.task.planar_arm.ArmBounds`). Not a
    certificate: the clip, the Coriolis and gravity torques and the tube's motion are left out."""
    limit = 2.0 * _lam_min(design) / design.robot.k_v
    k = math.floor(math.log10(limit))
    for mant in (5.0, 2.0, 1.0):
        h = float(f"{mant:g}e{k}")
        if h < limit:
            return h
    return float(f"5e{k - 1}")


def arm_held_ratio(design, step: float) -> float:
    """K_v h / λ_min(M) of the held torque loop at tick ``step`` (< 2: its linear part is stable)."""
    return float(design.robot.k_v * step / _lam_min(design))


def _closed_loop_arm(syn, task, step: float, real: _Real, check) -> str:
    """``stt_closed_loop.c`` of the planar arm: the arm's model (masses × the plant's scale, RK4,
    τ held on the tick) with the exported law, judged as ``stt-sym run --force`` judges the arm's
    run (:func:`stt_sym.sim.arm.simulate_arm`): at the samples, nothing proven between them."""
    robot, problem = task.robot, task.stated_spec
    spec = task.metrics_spec
    n_steps = max(1, round(problem.t_end / step))
    dist = robot_disturbance(task)
    k = robot.k
    precision = "single" if real.single else "double"
    opening = _loop_opening(problem, spec, n_steps, step, dist, 0.0, "NQ", after=[("NQ", k)])
    return f"""/* stt_closed_loop.c: the {robot.name} in closed loop with the generated controller
 * (UNCERTIFIED at this tick, exported with --force: stt_api.h says why), judged as
 * `stt-sym run --force` judges the arm's run (stt_sym.sim.arm): at the samples only, T reached at a
 * sample by t_c and every sample in T from some time <= t_c on, no sample inside an obstacle, every
 * value finite; nothing is proven between samples. inside_tube: every sample strictly inside the tube
 * (|e_i| < 1). The plant is the robot's model (masses x {_plant_scale(robot):g} of the model's), u held
 * on each tick (RK4, 4 substeps). Prints the outcome as JSON; exit code 0 when the task was met at
 * the samples. The arm's model runs in double; the controller sees the state and the time as
 * stt_real. With --trace, one line per tick before the JSON: k t x[STT_NX] u[STT_NU] e[STT_NY]
 * z[STT_NZ] (z as the tick used it). */
{opening}static const double v_max[NQ] = {_c_array(robot.v_max)};
static const double u_max[NQ] = {_c_array(robot.u_max)};

{_target_margin_c("NQ")}
static void print_array(const char *name, const double a[]) {{
  int i;
  printf("\\"%s\\": [", name);
  for (i = 0; i < NQ; ++i) printf("%s%.17g", i ? ", " : "", a[i]);
  printf("], ");
}}

int main(int argc, char **argv) {{
  double x[STT_NX], ud[STT_NU], xn[STT_NX];
  double t = 0.0, reach_time = -1.0, max_e = 0.0, stay_time = -1.0;
  double max_u[NQ], max_qd[NQ];
  double clear, min_clear = INFINITY, margin;
  stt_real xc[STT_NX], z[STT_NZ_ALLOC], z_used[STT_NZ_ALLOC], u[STT_NU], e[STT_NY];
  const stt_real h = STT_STEP;
  const int trace = argc > 1 && strcmp(argv[1], "--trace") == 0;
  long k, settle = 0, clipped = 0;
  int i, violated = 0, finite = 1, collided, satisfied, v_in_box = 1;
  for (i = 0; i < STT_NX; ++i) x[i] = x0[i];
  for (i = 0; i < NQ; ++i) max_u[i] = max_qd[i] = 0.0;
{_TICK_HEAD}    for (i = 0; i < NQ; ++i) {{
      if (!(fabs(ud[i]) <= max_u[i])) max_u[i] = fabs(ud[i]);
      if (!(fabs(x[NQ + i]) <= max_qd[i])) max_qd[i] = fabs(x[NQ + i]);
    }}
    for (i = 0; i < NQ; ++i) {{
      if (!(fabs(ud[i]) < u_max[i] * (1.0 - 1e-12))) {{
        ++clipped;
        break;
      }}
    }}
{_trace_c("STT_NU", "STT_NY")}    clear = (double)stt_clearance((stt_real)t, xc);
    if (!(clear >= min_clear)) min_clear = clear;
    margin = target_margin(x);
    if (!(margin >= 0.0)) settle = k + 1;
    if (margin >= 0.0 && reach_time < 0.0 && t <= T_C + 1e-12) reach_time = t;
    if (k == N_STEPS) break;
{_TICK_STEP}  for (i = 0; i < NQ; ++i)
    if (!(max_qd[i] <= v_max[i])) v_in_box = 0;
  if (settle <= N_STEPS && (double)settle * PLANT_STEP <= T_C + 1e-12)
    stay_time = (double)settle * PLANT_STEP;
  collided = !finite || !(min_clear > 0.0);
  satisfied = finite && reach_time >= 0.0 && stay_time >= 0.0 && !collided;
  printf("{{\\"final_state\\": [");
  for (i = 0; i < STT_NX; ++i) printf("%s%.17g", i ? ", " : "", x[i]);
  printf("], \\"t_end\\": %.17g, \\"satisfied\\": %s, \\"reached\\": %s, \\"reach_time\\": %.17g, ",
         t, satisfied ? "true" : "false", reach_time >= 0.0 ? "true" : "false", reach_time);
  printf("\\"stay_time\\": %.17g, \\"collided\\": %s, \\"min_clearance\\": %.17g, ", stay_time,
         collided ? "true" : "false", min_clear);
  printf("\\"between_samples\\": \\"not proven\\", \\"certified\\": false, ");
  printf("\\"inside_tube\\": %s, \\"max_abs_e\\": %.17g, ", violated ? "false" : "true", max_e);
  print_array("peak_abs_tau", max_u);
  print_array("peak_abs_qd", max_qd);
  print_array("v_max", v_max);
  print_array("u_max", u_max);
  printf("\\"velocity_in_box\\": %s, \\"clipped_ticks\\": %ld, \\"ticks\\": %ld, ",
         v_in_box ? "true" : "false", clipped, (long)N_STEPS + 1L);
  printf("\\"mass_scale\\": %.17g, ", {_plant_scale(robot)!r});
  printf("\\"finite\\": %s, \\"precision\\": \\"{precision}\\"}}\\n", finite ? "true" : "false");
  return satisfied ? 0 : 1;
}}
"""


def arm_held_python(task, syn, step: float) -> dict[str, np.ndarray]:
    """The arm's held loop in Python, tick by tick as ``stt_closed_loop.c`` runs it: the run's
    controller Function (:class:`RobotController`) and the robot's step Function (RK4, τ held, the
    task's disturbance) composed into one tick and accumulated (``mapaccum``), so a run of 10⁵ ticks
    takes a fraction of a second. Returns ``t``, ``x`` (N, 4), ``u``, ``e`` per tick."""
    robot, problem = task.robot, task.stated_spec
    if syn.tube.nz:
        raise SpecError(f"{robot.name}: a tube with a state has no accumulated Python loop here")
    n_steps = max(1, round(problem.t_end / step))
    F = RobotController(syn.controller, robot).function
    plant = robot.step_function(robot_disturbance(task).expr)
    t, x = ca.SX.sym("t"), ca.SX.sym("x", robot.n)
    z0 = ca.DM.zeros(0, 1)
    u, e, _ = F(t, x, z0)
    tick = ca.Function("tick", [x, t], [plant(t, x, u, step), ca.vertcat(x, u, e)])
    ts = np.arange(n_steps + 1) * step
    _, rows = tick.mapaccum("loop", n_steps + 1)(np.asarray(problem.state0, dtype=float), ts[None, :])
    rows = np.asarray(rows.full()).T
    n, m = robot.n, robot.m
    return {"t": ts, "x": rows[:, :n], "u": rows[:, n : n + m], "e": rows[:, n + m :]}


def arm_vs_python(design, task, syn, step: float, trace: dict[str, np.ndarray]) -> dict:
    """The compiled arm loop against Python: tick by tick against the held loop in Python
    (:func:`arm_held_python`: the same Functions), and at the ticks against the continuous-time
    run of ``stt-sym run --force`` (:func:`stt_sym.sim.arm.simulate_arm`, CVODES, sampled at the
    ticks), whose difference is the hold's."""
    from stt_sym.sim.arm import simulate_arm

    py = arm_held_python(task, syn, step)
    n = min(py["t"].size, trace["t"].size)

    def worst(a, b, k=n):
        return float(np.max(np.abs(np.asarray(a)[:k] - np.asarray(b)[:k]))) if k else 0.0

    cont = simulate_arm(design, scale=_plant_scale(task.robot), dt=step, states=True)
    k = task.robot.m
    nc = min(cont["states"].shape[0], trace["t"].size)
    return {
        "ticks": int(n),
        "same_ticks": bool(py["t"].size == trace["t"].size),
        "max_abs_dx": worst(trace["x"], py["x"]),
        "max_abs_du": worst(trace["u"], py["u"]),
        "max_abs_de": worst(trace["e"], py["e"]),
        "continuous": {
            "max_abs_dq": worst(trace["x"][:, :k], cont["states"][:, :k], nc),
            "max_abs_dqd": worst(trace["x"][:, k:], cont["states"][:, k:], nc),
            "met_at_samples": cont["met_at_samples"],
            "reach_time": cont["reach_time"],
            "min_clearance_at_samples": cont["min_clearance_at_samples"],
            "max_abs_tau": cont["max_abs_tau"],
        },
    }


def _arm_float_error(trace_s, samples, measured, du_run, du_set, estimate, dz) -> dict:
    """:func:`robot_float_error`'s report for the planar arm: the torque error, measured and
    estimated; no certified set, so the random states are over the tube at |e_i| <= 1/2."""
    return {
        **_measured_and_estimated(measured, du_run, du_set, estimate),
        "method": (
            f"measured: the compiled float stt_control against the double expression at {trace_s['t'].size} "
            f"ticks of the float run and {samples} random states (q in the tube at |e_i| <= 0.5, "
            f"|q'_i| <= v_max,i); estimate: {SAFETY:g} x the first-order rounding bound (u = 2^-24, libm "
            f"{LIBM_ULPS:g} ulp) of the code the C runs at the same points. Measured and estimated, "
            "not proven"
        ),
        "proven": None,
        "why_not_proven": "the arm's held loop is not certified; there is no certified set to bound over",
        "z_drift": dz.tolist(),
    }


def robot_generate(
    syn, task, out_dir, *, step: float, precision: str = "double", check=None
) -> GeneratedCode:
    """Write the C sources of the robot's controller of ``syn`` (designed on ``task``'s output)
    into ``out_dir`` (created): the files of :func:`stt_sym.export.codegen.generate`. ``check``: a
    second-order robot's proven bounds (:class:`~stt_sym.verify.second_order.SecondOrderCheck`),
    which its closed loop checks the run against."""
    check_precision(precision)
    real = _Real(precision == "single")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    fns, costs = _robot_exports(syn, task, precision)
    fns = dict(fns)
    names = ["sttgen.c", "sttgen.h", "stt_api.h", "stt_api.c"]
    if real.single:  # the robot's model stays double, in files of its own
        write_casadi_sources([fns.pop(f"{_PREFIX}plant_step")], out, name="sttplant")
        (out / "stt_plant.c").write_text(_plant_source())
        names += ["sttplant.c", "sttplant.h", "stt_plant.c"]
    write_casadi_sources(fns.values(), out, _cost_comment(costs), precision=precision)
    (out / "stt_api.h").write_text(_header(syn, task, step, costs, real, check))
    (out / "stt_api.c").write_text(_api_source(syn, real))
    if _arm(task.robot):
        loop = _closed_loop_arm(syn, task, step, real, check)
    elif _second_order(task.robot):
        loop = _closed_loop_second_order(syn, task, step, real, check)
    else:
        loop = _closed_loop(syn, task, step, real)
    (out / "stt_closed_loop.c").write_text(loop)
    return GeneratedCode(out, [out / n for n in [*names, "stt_closed_loop.c"]], step, precision=precision)


def robot_run_trace(code: GeneratedCode, robot) -> tuple[int, dict, dict[str, np.ndarray]]:
    """Run the robot's closed-loop program with ``--trace``: (exit code, JSON report, per-tick
    arrays ``t``, ``x`` (N, n), ``u`` (N, m), ``e`` (N, k), ``z`` (N, nz))."""
    import json

    r = subprocess.run([str(code.program), "--trace"], capture_output=True, text=True, check=False)
    lines = r.stdout.strip().splitlines()
    report = json.loads(lines[-1])
    data = np.array([[float(v) for v in line.split()] for line in lines[:-1]])
    n, m, k = robot.n, robot.m, robot.k
    cols = {"t": data[:, 1], "x": data[:, 2 : 2 + n], "u": data[:, 2 + n : 2 + n + m]}
    cols["e"] = data[:, 2 + n + m : 2 + n + m + k]
    cols["z"] = data[:, 2 + n + m + k :]
    return r.returncode, report, cols


def robot_vs_python(task, syn, trace: dict[str, np.ndarray]) -> dict:
    """The compiled closed loop against the robot's Python run (:func:`stt_sym.sim.robot.simulate_robot`,
    the same design, model, tick and disturbance): the largest differences of x, u, e over the
    ticks and the Python run's verdict."""
    from stt_sym.sim.robot import simulate_robot

    result = simulate_robot(task, RobotController(syn.controller, task.robot))
    tr = result.trajectory
    n = min(tr.t.size, trace["t"].size)

    def worst(a, b):
        return float(np.max(np.abs(np.asarray(a)[:n] - np.asarray(b)[:n]))) if n else 0.0

    m = result.metrics
    return {
        "ticks": int(n),
        "same_ticks": bool(tr.t.size == trace["t"].size),
        "max_abs_dx": worst(trace["x"], tr.x),
        "max_abs_du": worst(trace["u"], tr.u),
        "max_abs_de": worst(trace["e"], tr.e),
        "python_satisfied": bool(result.satisfied),
        "python_min_clearance": float(m.min_clearance),
        "python_between_samples": m.between_samples,
        "python_reach_time": m.reach_time,
    }


def _set_points(syn, task, e_bar, count: int, rng):
    """Random robot states whose look-ahead point is in the certified set (t in [0, t_end],
    |e_i| ≤ ē_i), every heading in [−4π, 4π]: (ts, xs (count, n), zs)."""
    tube, robot = syn.tube, task.robot
    ts = np.sort(rng.uniform(0.0, task.stated_spec.t_end, count))
    zs = tube.integrate_z(np.concatenate([[0.0], ts]))[1:] if tube.nz else np.zeros((count, 0))
    lo, up = (np.asarray(a.full()).T for a in tube.bounds.map(count)(ts[None, :], zs.T))
    e = rng.uniform(-1.0, 1.0, lo.shape) * np.asarray(e_bar, dtype=float)[None, :]
    p = 0.5 * (lo + up) + 0.5 * (up - lo) * e
    if _second_order(robot):  # the output in the set, |q′_i| <= v_max,i, q = y − β q′
        qd = rng.uniform(-1.0, 1.0, p.shape) * np.asarray(robot.v_max, dtype=float)[None, :]
        return ts, np.column_stack([p - robot.beta * qd, qd]), zs
    theta = rng.uniform(-4 * np.pi, 4 * np.pi, count)
    xy = p - robot.offset * np.column_stack([np.cos(theta), np.sin(theta)])
    return ts, np.column_stack([xy, theta]), zs


def _rounding_bound(syn, task, dz):
    """``bound(ts, xs, zs) -> (N, m)``: the first-order rounding bound of the float controller the
    C runs: the composed expression, or on the piecewise export the form of t's piece with its
    float table column as a rounded input (the lookup's choice taken as exact)."""
    fns = robot_export_functions(syn, task, "single")
    control = fns[f"{_PREFIX}controller"]
    if control.is_a("SXFunction"):
        f = rounding_error_bound(control, absolute={2: dz} if syn.tube.nz else None)
        return lambda ts, xs, zs: np.asarray(f.map(ts.size)(ts[None, :], xs.T, zs.T)).T
    pw = _piecewise(robot_controller(syn, task, "single"), syn.tube.pieces())[f"{_PREFIX}controller"]
    pieces = pw.pieces
    params = np.asarray(pieces.params, dtype=float).reshape(pieces.count, -1)
    hold = np.asarray(pieces.hold, dtype=float)
    columns = [params]  # the table of piecewise_function, one column per piece
    if len(pieces.forms) > 1:
        columns.append(np.asarray(pieces.form_of, dtype=float)[:, None])
    if np.isfinite(hold).any():
        columns.append(np.column_stack([np.isfinite(hold), np.where(np.isfinite(hold), hold, 0.0)]))
    table = np.hstack(columns).T
    bounds = [rounding_error_bound(form) for form in pw.forms]
    breaks = np.asarray(pieces.breaks, dtype=float)

    def bound(ts, xs, zs):
        idx = np.searchsorted(breaks, ts, side="right")
        out = np.zeros((ts.size, task.robot.m))
        for k, f in enumerate(bounds):
            sel = np.flatnonzero(np.asarray(pieces.form_of)[idx] == k)
            if sel.size:
                i = idx[sel]
                tau = np.where(np.isfinite(hold[i]), hold[i], ts[sel])
                args = (tau[None, :], xs[sel].T, np.zeros((0, sel.size)), table[:, i])
                out[sel] = np.asarray(f.map(sel.size)(*args)).T
        return out

    return bound


def robot_float_error(
    syn, task, single: GeneratedCode, trace_s, trace_d, *, samples: int = 4000, seed: int = 0
):
    """The float controller's error in (v, ω), measured and estimated (module docstring): at the
    float run's ticks and ``samples`` random states of the certified set (every heading), the
    compiled float ``stt_control`` against the double expression (``du_measured``), and
    :data:`SAFETY` × the first-order rounding bound at the same points (``du_estimate``, the tube
    state's measured float drift included). Neither is proven; ``proven`` is None and says why."""
    ref = RobotController(syn.controller, task.robot).function
    dz = np.abs(trace_s["z"] - trace_d["z"]).max(axis=0) if syn.tube.nz else np.zeros(0)
    bound_of = _rounding_bound(syn, task, dz)
    sc = syn.sampled
    certified = sc is not None and sc.certified
    e_bar = np.asarray(sc.e_bar, dtype=float) if certified else np.full(task.robot.k, 0.5)
    ts_s, xs_s, zs_s = _set_points(syn, task, e_bar, samples, np.random.default_rng(seed))

    def on(f, ts, xs, zs):
        return np.asarray(f.map(ts.size)(ts[None, :], xs.T, zs.T)).T

    args = ref.mx_in()
    u_ref = ca.Function("u", args, [ref(*args)[0]])
    du_run = np.abs(trace_s["u"] - on(u_ref, trace_s["t"], trace_s["x"], trace_d["z"])).max(axis=0)
    u_c, _ = c_controller(single)(ts_s, xs_s, zs_s)
    du_set = np.abs(u_c[:, : task.robot.m] - on(u_ref, ts_s, xs_s, zs_s)).max(axis=0)
    b_run = bound_of(trace_s["t"], trace_s["x"], trace_d["z"]).max(axis=0)
    b_set = bound_of(ts_s, xs_s, zs_s).max(axis=0)
    estimate = SAFETY * np.maximum(b_run, b_set)
    measured = np.maximum(du_run, du_set)
    if _arm(task.robot):
        return _arm_float_error(trace_s, samples, measured, du_run, du_set, estimate, dz)
    if _second_order(task.robot):
        return _second_order_float_error(task.robot, trace_s, samples, measured, du_run, du_set, estimate, dz)
    ell, s_hi = task.robot.offset, float(task.robot.loop.gain_range[1])
    return {
        **_measured_and_estimated(measured, du_run, du_set, estimate),
        # The loop sees G(θ) diag(s) Δu: |Δp̂_i| ≤ s̄ (|Δv| + ℓ |Δω|).
        "dp_estimate": float(s_hi * (estimate[0] + ell * estimate[1])),
        "method": (
            f"measured: the compiled float stt_control against the double expression at {trace_s['t'].size} "
            f"ticks of the float run and {samples} random states of the certified set (|e_i| <= e_bar_i, "
            f"headings in [-4 pi, 4 pi]); estimate: {SAFETY:g} x the first-order rounding bound (u = 2^-24, "
            f"libm {LIBM_ULPS:g} ulp) of the code the C runs (on the piecewise export the piece's form with "
            "its float table column) at the same points. Measured and estimated, not proven"
        ),
        "proven": None,
        "why_not_proven": (
            "the proven analysis needs a box of the controller's inputs; the certificate bounds the "
            "look-ahead point, not the heading, whose float rounding grows with |theta|"
        ),
        "z_drift": dz.tolist(),
    }


def _measured_and_estimated(measured, du_run, du_set, estimate) -> dict:
    """The float error report's measured Δu (the larger of the run's and the set's) and estimate."""
    return {
        "du_measured": measured.tolist(),
        "du_measured_run": du_run.tolist(),
        "du_measured_set": du_set.tolist(),
        "du_estimate": estimate.tolist(),
        "estimate_holds": bool(np.all(measured <= estimate)),
    }


def _second_order_float_error(robot, trace_s, samples, measured, du_run, du_set, estimate, dz) -> dict:
    """:func:`robot_float_error`'s report for a double integrator: an input error Δu held on a tick
    moves q′ by at most h |Δu| and y = q + β q′ by at most (h + β) |Δu| per unit time, an extra
    drift of the output loop of (h + β) |Δu| (the estimate's, not proven)."""
    h = float(robot.period)
    return {
        **_measured_and_estimated(measured, du_run, du_set, estimate),
        "dy_drift_estimate": float((h + robot.beta) * np.max(estimate)),
        "drift": float(robot.drift),
        "method": (
            f"measured: the compiled float stt_control against the double expression at {trace_s['t'].size} "
            f"ticks of the float run and {samples} random states of the certified set (|e_i| <= e_bar_i, "
            f"|q'_i| <= v_max,i); estimate: {SAFETY:g} x the first-order rounding bound (u = 2^-24, libm "
            f"{LIBM_ULPS:g} ulp) of the code the C runs at the same points. Measured and estimated, "
            "not proven"
        ),
        "proven": None,
        "why_not_proven": (
            "the proven analysis of the first-order export is over the tube's own state; the double "
            "integrator's controller takes (q, q') and rounds y = q + beta q' before the law, which that "
            "analysis does not cover"
        ),
        "z_drift": dz.tolist(),
    }


def robot_call_times_ns(
    syn,
    task,
    t: float,
    x,
    z,
    *,
    tick: bool = True,
    loops: int = 9,
    calls: int = 1_000_000,
    cc: str | None = None,
    precision: str = "double",
    step: float | None = None,
) -> np.ndarray:
    """Nanoseconds per call (thread CPU time) of the robot's ``stt_tick`` (or ``stt_control``)
    at (t, x, z) in each of ``loops`` compiled loops of ``calls`` calls
    (:func:`stt_sym.export.compile.time_calls`); the code is generated at ``step`` (default: the
    design's period, else 0.01 s)."""
    cc = find_compiler(cc)
    with tempfile.TemporaryDirectory() as d:
        if step is None:
            step = float(syn.period if syn.period is not None else 0.01)
        code = robot_generate(syn, task, d, step=step, precision=precision)
        return time_calls(code, t, x, z, tick=tick, loops=loops, calls=calls, cc=cc)


def robot_codegen(
    syn, task, out_dir, *, step: float, precision: str = "double", build: bool = False, check=None
):
    """Generate (and with ``build`` compile, run and compare) the robot's controller: (the code,
    the report of ``stt-sym codegen`` on a robot task, ``codegen.json``'s robot part). ``check``:
    a second-order robot's proven bounds (:func:`robot_generate`)."""
    code = robot_generate(syn, task, out_dir, step=step, precision=precision, check=check)
    robot = task.robot
    report = {
        "robot": robot.name,
        "lookahead": robot.offset,
        "body_radius": robot.body_radius,
        "input_box": [list(robot.u_lo), list(robot.u_hi)],
        "files": [f.name for f in code.files],
    }
    if _arm(robot):
        report.update(v_max=list(robot.v_max), u_max=list(robot.u_max), k_v=robot.k_v, certified=False,
                      mass_scale=_plant_scale(robot), uncertified_because=_arm_reason(check, step),
                      certified_continuous=bool(getattr(check, "certified", False)))  # fmt: skip
    elif _second_order(robot):
        report.update(beta=robot.beta, lam=robot.lam, v_max=list(robot.v_max), u_max=list(robot.u_max))
        if check is not None:
            report["second_order"] = check.to_dict()
    if not build:
        return code, report
    compile_code(code)
    _rc, outcome, trace = robot_run_trace(code, robot)
    report.update(compiled=[" ".join(c) for c in code.compile_commands], closed_loop=outcome)
    if precision == "double":
        if _arm(robot):
            report["vs_python"] = arm_vs_python(check, task, syn, step, trace)
        else:
            report["vs_python"] = robot_vs_python(task, syn, trace)
    else:
        with tempfile.TemporaryDirectory() as d:
            double = compile_code(robot_generate(syn, task, d, step=step, precision="double", check=check))
            _rc_d, outcome_d, trace_d = robot_run_trace(double, robot)
        report["closed_loop_double"] = outcome_d
        report["float_vs_double"] = {
            f"max_abs_d{key}": float(np.abs(trace[key] - trace_d[key]).max(initial=0.0))
            for key in ("u", "e", "x", "z")
        }
        report["float_error"] = robot_float_error(syn, task, code, trace, trace_d)
    return code, report
