"""The C text of the export: CasADi's code made to compile strictly, and the hand-written API.

:func:`write_casadi_sources` writes ``sttgen.c``/``sttgen.h`` by CasADi's code generator and
rewrites them (unused parameters marked, fmin/fmax inlined; in single precision :func:`to_single`:
float libm calls and float literals). The API header and source (``stt_api.h``, ``stt_api.c``),
the double plant wrapper of the single-precision code (``stt_plant.c``) and the closed-loop
program (``stt_closed_loop.c``) are text built here, with the header's account of what a call
costs. :class:`GeneratedCode` records what was written and the flags it compiles with
(:data:`CFLAGS`, :data:`SINGLE_CFLAGS`).
"""

from __future__ import annotations

import re
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np

from stt_sym.export.functions import _PREFIX, CallCost, check_precision
from stt_sym.synthesis.pipeline import Synthesis

CFLAGS = ("-O2", "-std=c99", "-Wall", "-Wextra", "-Werror")
#: The single-precision build adds these: any float promoted to double (a double call on a float,
#: a double literal in float arithmetic, a float passed to printf) and any implicit narrowing of a
#: double to float is a compilation error.
SINGLE_CFLAGS = (*CFLAGS, "-Wdouble-promotion", "-Wfloat-conversion")
_FLT_MAX = float(np.finfo(np.float32).max)
_CG_OPTS = {
    "with_header": True,
    "main": False,
    "casadi_real": "double",
    "casadi_int": "long long int",
    "static_aux": True,
    "verbose": False,
}
# CasADi's internal functions never use some of their parameters; -Wextra would reject them.
_SIG = re.compile(
    r"^(static int casadi_f\d+\(const casadi_real\*\* arg, casadi_real\*\* res, "
    r"casadi_int\* iw, casadi_real\* w, int mem\) \{)$",
    re.M,
)
_REL = re.compile(r"^(CASADI_SYMBOL_EXPORT void \w+_release\(int mem\) \{)$", re.M)
# fmin/fmax as comparisons the compiler inlines (a libm call each otherwise): the same value as
# fmin/fmax for every input, NaN included (the other operand; x86-64 libm gives the same zero).
_MINMAX = {
    "  return fmin(x, y);\n": "  return x < y ? x : (y == y ? y : x);\n",
    "  return fmax(x, y);\n": "  return x > y ? x : (y == y ? y : x);\n",
}


@dataclass
class GeneratedCode:
    """Files written by :func:`generate` (and, after :func:`compile_code`, the binaries)."""

    out_dir: Path
    files: list[Path]
    step: float
    library: Path | None = None
    program: Path | None = None
    compile_commands: list[list[str]] = field(default_factory=list)
    precision: str = "double"

    @property
    def sources(self) -> list[str]:
        """The C files of the library (the closed-loop program adds ``stt_closed_loop.c``)."""
        return [f.name for f in self.files if f.suffix == ".c" and f.name != "stt_closed_loop.c"]

    @property
    def cflags(self) -> tuple[str, ...]:
        return SINGLE_CFLAGS if self.precision == "single" else CFLAGS


def _describe_counts(c: Counter) -> str:
    libm = ", ".join(f"{v} {k}" for k, v in sorted(c.items()) if k != "ops")
    return f"{sum(c.values())} operations" + (f" ({libm})" if libm else "")


def _describe_span(a: float, b: float) -> str:
    if a == -np.inf and b == np.inf:
        return "every t"
    if a == -np.inf:
        return f"t < {b:.6g}"
    if b == np.inf:
        return f"t >= {a:.6g} (and NaN)"
    return f"{a:.6g} <= t < {b:.6g}"


def _cost_comment(costs: dict[str, CallCost]) -> str:
    """The header's account of what one call costs (:func:`operation_counts`)."""
    lines = [
        " * Cost of one call, counted in the CasADi Functions this code was generated from",
        " * (operations: + - * /, comparisons, min/max, selections, floor; libm calls named;",
        " * table reads and copies not counted; a repeated operation counted once):",
    ]
    api = (("stt_control", "controller"), ("stt_tick", "step"), ("stt_tube", "tube"))
    api += (("stt_jacobians", "jacobians"),)
    for c_name, fn in api:
        cost = costs[f"{_PREFIX}{fn}"]
        if fn == "step" and cost is costs[f"{_PREFIX}controller"]:
            lines.append(f" *   {c_name}: as stt_control (the tube has no state to advance).")
            continue
        if cost.lookup is None:
            lines.append(f" *   {c_name}: {_describe_counts(cost.forms[0])}.")
            continue
        tot = cost.totals()
        lines.append(
            f" *   {c_name}: {min(tot)}-{max(tot)} operations: {sum(cost.lookup.values())} to find the "
            f"piece of t, then its form only:"
            if min(tot) != max(tot)
            else f" *   {c_name}: {tot[0]} operations: {sum(cost.lookup.values())} to find the piece of t, "
            "then its form only:"
        )
        for form, spans in zip(cost.forms, cost.spans):
            where = " or ".join(_describe_span(a, b) for a, b in spans)
            if len(spans) > 3:
                where = f"{len(spans)} spans of t"
            lines.append(f" *     {where}: {_describe_counts(form)}")
    return "\n".join(lines) + "\n"


@dataclass(frozen=True)
class _Real:
    """How the hand-written C spells the controller's real type: ``float`` or ``double``."""

    single: bool

    @property
    def type(self) -> str:
        return "float" if self.single else "double"

    def lit(self, v: float) -> str:
        """A C literal of v in this type (float: the value rounded to float, 9 digits, ``f``)."""
        if np.isposinf(v):
            return "INFINITY"
        if np.isneginf(v):
            return "-INFINITY"
        if not self.single:
            return repr(float(v))
        return _float_literal(float(v))

    def fn(self, name: str) -> str:
        """A libm function of this type (``fabs`` -> ``fabsf`` in single precision)."""
        return name + "f" if self.single else name


def _float_literal(v: float) -> str:
    """v as a float literal: rounded to float (the value a float variable holds), printed with the
    9 significant digits that give that float back. Beyond the float range (the controller's
    "finite for every input" clamps at 1e300) it is the largest finite float; a non-zero value
    that would round to 0 is refused (no such constant is meant to vanish)."""
    if abs(v) > _FLT_MAX:
        return ("-" if v < 0 else "") + "3.40282347e+38f"
    f = float(np.float32(v))
    if f == 0.0 and v != 0.0:
        raise ValueError(f"constant {v!r} is below the single-precision range")
    text = f"{f:.9g}"
    if not any(c in text for c in ".en"):
        text += "."
    return text + "f"


def _c_array(values, real: _Real | None = None) -> str:
    real = real or _Real(False)
    return "{" + ", ".join(real.lit(v) for v in values) + "}"


# --- single precision: CasADi's C in float ------------------------------------------------------

#: libm functions with a float variant of the same name plus ``f`` (C99 7.12).
_LIBM_C = (
    "acos", "acosh", "asin", "asinh", "atan", "atan2", "atanh", "cbrt", "ceil", "copysign", "cos",
    "cosh", "erf", "erfc", "exp", "exp2", "expm1", "fabs", "floor", "fmax", "fmin", "fmod", "hypot",
    "log", "log10", "log1p", "log2", "pow", "remainder", "round", "sin", "sinh", "sqrt", "tan",
    "tanh", "trunc",
)  # fmt: skip
_CALL = re.compile(r"(?<![\w.])(" + "|".join(_LIBM_C) + r")(\s*\()")
_LITERAL = re.compile(r"(?<![\w.])((?:\d+\.\d*|\.\d+)(?:[eE][+-]?\d+)?|\d+[eE][+-]?\d+)(?![\w.])")
_NOT_CODE = re.compile(r'/\*.*?\*/|//[^\n]*|"(?:\\.|[^"\\])*"|^[ \t]*#[^\n]*', re.S | re.M)


def to_single(text: str) -> str:
    """C code in double made float: every libm call its float variant, every floating literal a
    float literal (:func:`_float_literal`). Comments, strings and preprocessor lines are kept."""

    def code(part: str) -> str:
        part = _CALL.sub(lambda m: m.group(1) + "f" + m.group(2), part)
        return _LITERAL.sub(lambda m: _float_literal(float(m.group(1))), part)

    out, last = [], 0
    for m in _NOT_CODE.finditer(text):
        out += [code(text[last : m.start()]), m.group(0)]
        last = m.end()
    out.append(code(text[last:]))
    return "".join(out)


def _law_comment(syn: Synthesis, step: float) -> str:
    law = syn.controller.law_spec.describe().replace("κ", "kappa").replace("ξ", "xi").replace("ε", "eps")
    law = law.replace("ċ", "dc/dt")
    sc = syn.sampled
    if sc is not None and abs(sc.period - step) <= 1e-12 * step:
        status = (
            f"certified for a held input at this tick with |w| <= {sc.w_max:g}: |e_i| <= "
            + ", ".join(f"{v:.3f}" for v in sc.e_bar)
            if sc.certified
            else f"NOT certified at this tick with |w| <= {sc.w_max:g} ({sc.status})"
        )
    else:
        status = "no sampled-data certificate for this tick (continuous-time law)"
    return f" * Law: {law}.\n * Tick {step!r} s: {status}.\n"


def _precision_comment(real: _Real) -> str:
    if not real.single:
        return " * Arithmetic: double (stt_real).\n"
    return (
        " * Arithmetic: single precision (stt_real is float): float operations, the float libm\n"
        " * functions (expf, logf, tanhf, ...) and float constants; no double is used (the code\n"
        f" * compiles with {' '.join(SINGLE_CFLAGS[4:])}). e saturates at the largest float below 1.\n"
        " * The plant model stt_plant_step stays double (it stands for the robot).\n"
    )


def _max_step(step: float, real: _Real) -> float:
    # Rounding of h: 1e-9 relative in double; in float a few units of the last place (2^-22).
    return step * (1 + (2.0**-22 if real.single else 1e-9))


def _api_opening(real: _Real, inputs: str, left: str, apply: str) -> str:
    """The end of ``stt_api.h``'s comment (its control loop: ``u[inputs]``, ``left`` when the tick
    flags a violation, ``apply`` the input) and the header's opening, up to the type stt_real."""
    return f""" * A control loop, one call per tick of length STT_STEP:
 *     stt_real z[STT_NZ_ALLOC], u[{inputs}];
 *     stt_reset(z);
 *     for (;;) {{ read x; if (stt_tick(t, x, z, STT_STEP, u, NULL)) {{ {left} }}
 *               apply {apply}; t += STT_STEP; }}
 */
#ifndef STT_API_H
#define STT_API_H

typedef {real.type} stt_real;

"""


def _api_defines(real: _Real, sizes, nz: int, t_c: float, step: float, kappa: float, extra=()) -> str:
    """``stt_api.h``'s constants: ``sizes`` and ``extra`` (pairs of a name and its value) before and
    after the tube state's size, the times and the gain."""
    lines = [f"#define {name} {value}" for name, value in sizes]
    lines += [
        f"#define STT_NZ {nz}",
        f"#define STT_NZ_ALLOC {max(nz, 1)}",
        f"#define STT_T_C {real.lit(t_c)}",
        f"#define STT_STEP {real.lit(step)}",
        f"#define STT_KAPPA {real.lit(kappa)}",
    ]
    lines += [f"#define {name} {value}" for name, value in extra]
    lines += [
        "/* Longest tick stt_tick accepts: the tick the code was generated for, plus rounding. */",
        f"#define STT_MAX_STEP {real.lit(_max_step(step, real))}",
    ]
    return "\n".join(lines) + "\n"


def _api_declarations(control: str, tube: str, rhs: str, jacobians: str, plant: str, clearance: str) -> str:
    """``stt_api.h``'s functions, each after its comment (the arguments: the comments that differ
    between exports; ``control`` is continued by the line on the violation flag), to the end."""
    return f"""/* Reset the tube state to z(0). */
void stt_reset(stt_real z[]);

{control} * Returns 1 when some |e_i| >= 1 or an input is not finite (u is still finite), else 0. */
int stt_control(stt_real t, const stt_real x[], const stt_real z[], stt_real u[], stt_real e[]);

{tube}
void stt_tube(stt_real t, const stt_real z[], stt_real gamma_l[], stt_real gamma_u[]);

{rhs}
void stt_tube_rhs(stt_real t, const stt_real z[], stt_real zdot[]);

/* One control tick: u (and e, may be NULL) at (t, x, z), then z advanced in place to t + h with
 * the implicit trapezoidal step of the tube ODE (left unchanged when t is not finite).
 * Returns the violation flag of stt_control (0 or 1), or 2 when h is rejected: not finite,
 * negative or longer than STT_MAX_STEP (u is still computed at t; z is left unchanged). */
int stt_tick(stt_real t, const stt_real x[], stt_real z[], stt_real h, stt_real u[], stt_real e[]);

{jacobians}
void stt_jacobians(stt_real t, const stt_real x[], const stt_real z[], stt_real du_dx[], stt_real du_dt[],
                   stt_real dgamma_dt[]);

{plant}
void stt_plant_step(double t, const double x[], const double u[], double h, double x_next[]);

{clearance}
stt_real stt_clearance(stt_real t, const stt_real x[]);

#endif
"""


def _api_header(syn: Synthesis, step: float, costs: dict[str, CallCost], real: _Real | None = None) -> str:
    real = real or _Real(False)
    spec, tube = syn.spec, syn.tube
    n, nz = spec.n, tube.nz
    opening = _api_opening(real, "STT_NX", "state left the tube", "u")
    defines = _api_defines(real, [("STT_NX", n)], nz, spec.t_c, step, syn.controller.kappa)
    declarations = _api_declarations(
        control="/* u = -kappa xi eps at (t, x, z); e (may be NULL) receives the normalised error.\n",
        tube="/* The tube bounds at (t, z). */",
        rhs="/* The tube's internal dynamics zdot(t, z) (nothing for closed-form tubes). */",
        jacobians="/* Exact derivatives: du_dx (STT_NX x STT_NX, column-major; diagonal for this law), "
        "du_dt and\n"
        " * dgamma_dt (STT_NX each, along the tube's own flow). Any output may be NULL. */",
        plant=f"/* The built-in plant model '{spec.system.model}' with the task's disturbance: one RK4 step\n"
        " * (4 substeps) of x' = f(x) + g(x) u + w(t) from t to t + h with u held. For simulation only;\n"
        " * in double in either precision. */",
        clearance="/* Signed distance of x to the nearest obstacle at time t "
        "(moving obstacles where they are at t;\n"
        " * boxes by their L-infinity gap, disks by the Euclidean distance to their surface): <= 0 is a\n"
        " * collision. For simulation and monitoring. */",
    )
    return f"""/* stt_api.h: STT controller for task '{spec.name}' (tube: {tube.label}), generated by stt_sym.
 *
 * Prescribed-time reach-avoid-stay control on a spatiotemporal tube
 * Gamma(t) = [gamma_l(t), gamma_u(t)]. Model-free: the law uses only the tube and the state.
{_law_comment(syn, step)}{_precision_comment(real)}
 * Dimensions: x, u, e, gamma_l, gamma_u have STT_NX entries; the tube state z has STT_NZ
 * (0 for closed-form tubes: pass NULL). Times in seconds. No function allocates memory; all are
 * reentrant apart from sharing read-only constants.
 *
{_cost_comment(costs)} *
{opening}{defines}
{declarations}"""


def _call(fn: str, args, res) -> str:
    a = ", ".join(args)
    r = ", ".join(res)
    return (
        f"  const casadi_real *arg[{fn}_SZ_ARG + 1] = {{{a}}};\n"
        f"  casadi_real *res[{fn}_SZ_RES + 1] = {{{r}}};\n"
        f"  casadi_int iw[{fn}_SZ_IW + 1];\n  casadi_real w[{fn}_SZ_W + 1];\n"
        f"  {fn}(arg, res, iw, w, 0);\n"
    )


def _plant_wrapper() -> str:
    return f"""void stt_plant_step(double t, const double x[], const double u[], double h, double x_next[]) {{
{_call(_PREFIX + "plant_step", ["&t", "x", "u", "&h"], ["x_next"])}}}
"""


def _api_source(syn: Synthesis, real: _Real | None = None) -> str:
    real = real or _Real(False)
    z0 = _c_array(syn.tube.z0, real) if syn.tube.nz else _c_array([0.0], real)
    zero = real.lit(0.0)
    p = _PREFIX
    plant = "" if real.single else "\n" + _plant_wrapper()
    where = " (the plant model is in stt_plant.c)" if real.single else ""
    return f"""/* stt_api.c: see stt_api.h. Thin wrappers over the CasADi code in sttgen.c{where}. */
#include <math.h>

#include "stt_api.h"
#include "sttgen.h"

static const stt_real stt_z0[STT_NZ_ALLOC] = {z0};

void stt_reset(stt_real z[]) {{
  int i;
  for (i = 0; i < STT_NZ; ++i) z[i] = stt_z0[i];
}}

int stt_control(stt_real t, const stt_real x[], const stt_real z[], stt_real u[], stt_real e[]) {{
  stt_real violation = {zero};
{_call(p + "controller", ["&t", "x", "z"], ["u", "e", "&violation"])}  return violation != {zero};
}}

void stt_tube(stt_real t, const stt_real z[], stt_real gamma_l[], stt_real gamma_u[]) {{
{_call(p + "tube", ["&t", "z"], ["gamma_l", "gamma_u"])}}}

void stt_tube_rhs(stt_real t, const stt_real z[], stt_real zdot[]) {{
{_call(p + "tube_rhs", ["&t", "z"], ["zdot"])}}}

int stt_tick(stt_real t, const stt_real x[], stt_real z[], stt_real h, stt_real u[], stt_real e[]) {{
  stt_real violation = {zero}, z_next[STT_NZ_ALLOC];
  int i;
  const int bad_h = !(isfinite(h) && h >= {zero} && h <= STT_MAX_STEP);
  const stt_real h_used = bad_h ? {zero} : h;
{_call(p + "step", ["&t", "x", "z", "&h_used"], ["u", "e", "&violation", "z_next"])}\
  if (bad_h) return 2;  /* the certificate covers ticks up to STT_MAX_STEP only */
  if (isfinite(t))  /* a non-finite time leaves the tube state as it is */
    for (i = 0; i < STT_NZ; ++i) z[i] = z_next[i];
  return violation != {zero};
}}

void stt_jacobians(stt_real t, const stt_real x[], const stt_real z[], stt_real du_dx[], stt_real du_dt[],
                   stt_real dgamma_dt[]) {{
{_call(p + "jacobians", ["&t", "x", "z"], ["du_dx", "du_dt", "dgamma_dt"])}}}

stt_real stt_clearance(stt_real t, const stt_real x[]) {{
  stt_real d;
{_call(p + "clearance", ["&t", "x"], ["&d"])}  return d;
}}
{plant}"""


def _plant_source() -> str:
    return f"""/* stt_plant.c: stt_plant_step of stt_api.h in double (sttplant.c), beside the float code. */
#include "stt_api.h"
#include "sttplant.h"

{_plant_wrapper()}"""


def _trace_c(n_u: str = "STT_NX", n_y: str = "STT_NX") -> str:
    """A closed loop's ``--trace`` line of a tick: k t x[STT_NX] u[n_u] e[n_y] z[STT_NZ]."""
    return f"""    if (trace) {{
      printf("%ld %.17g", k, t);
      for (i = 0; i < STT_NX; ++i) printf(" %.17g", x[i]);
      for (i = 0; i < {n_u}; ++i) printf(" %.17g", ud[i]);
      for (i = 0; i < {n_y}; ++i) printf(" %.17g", (double)e[i]);
      for (i = 0; i < STT_NZ; ++i) printf(" %.17g", (double)z_used[i]);
      printf("\\n");
    }}
"""


def _closed_loop_source(syn: Synthesis, step: float, real: _Real | None = None) -> str:
    real = real or _Real(False)
    precision = "single" if real.single else "double"
    spec = syn.spec
    t_end = spec.t_end  # horizon × t_c
    n_steps = round(t_end / step)
    return f"""/* stt_closed_loop.c: the built-in model in closed loop with the generated controller.
 * Prints the final state and the task outcome (as JSON); exit code 0 when the task was met.
 * Outcome as in stt_sym.sim.metrics: reached T by t_c and stays in it from some time <= t_c to the end,
 * never inside an obstacle, always strictly inside the tube (|e_i| < 1).
 * The plant runs in double; the controller sees the state and the time as stt_real.
 * With --trace, one line per tick before the JSON: k t x[STT_NX] u[STT_NX] e[STT_NX] z[STT_NZ]
 * (z as the tick used it). */
#include <math.h>
#include <stdio.h>
#include <string.h>
#include "stt_api.h"

#define N_STEPS {n_steps}L
#define PLANT_STEP {step!r}
#define T_C {spec.t_c!r}

static const double x0[STT_NX] = {_c_array(spec.x0)};
static const double target_lo[STT_NX] = {_c_array(spec.target.lo)};
static const double target_hi[STT_NX] = {_c_array(spec.target.hi)};

static int in_box(const double x[], const double lo[], const double hi[]) {{
  int i;
  for (i = 0; i < STT_NX; ++i) if (!(x[i] >= lo[i] && x[i] <= hi[i])) return 0;
  return 1;
}}

int main(int argc, char **argv) {{
  double x[STT_NX], ud[STT_NX], xn[STT_NX];
  double t = 0.0, reach_time = -1.0, stay_time = 0.0, max_e = 0.0;
  stt_real xc[STT_NX], z[STT_NZ_ALLOC], z_used[STT_NZ_ALLOC], u[STT_NX], e[STT_NX];
  const stt_real h = STT_STEP;
  const int trace = argc > 1 && strcmp(argv[1], "--trace") == 0;
  long k;
  int i, collided = 0, violated = 0, finite = 1, was_in = 0, satisfied;
  for (i = 0; i < STT_NX; ++i) x[i] = x0[i];
  stt_reset(z);
  for (k = 0; k <= N_STEPS; ++k) {{
    t = (double)k * PLANT_STEP;
    for (i = 0; i < STT_NX; ++i) xc[i] = (stt_real)x[i];
    for (i = 0; i < STT_NZ; ++i) z_used[i] = z[i];
    violated |= stt_tick((stt_real)t, xc, z, h, u, e) != 0;
    for (i = 0; i < STT_NX; ++i) {{
      ud[i] = (double)u[i];
      if (fabs((double)e[i]) > max_e) max_e = fabs((double)e[i]);
      if (!isfinite(x[i]) || !isfinite(ud[i])) finite = 0;
    }}
{_trace_c()}    if ((double)stt_clearance((stt_real)t, xc) <= 0.0) collided = 1;
    if (in_box(x, target_lo, target_hi)) {{
      if (reach_time < 0.0 && t <= T_C) reach_time = t;
      if (!was_in) stay_time = t;
      was_in = 1;
    }} else {{
      was_in = 0;
    }}
    if (k == N_STEPS) break;
    stt_plant_step(t, x, ud, PLANT_STEP, xn);
    for (i = 0; i < STT_NX; ++i) x[i] = xn[i];
  }}
  satisfied = reach_time >= 0.0 && was_in && stay_time <= T_C && !collided && !violated && finite;
  printf("{{\\"final_state\\": [");
  for (i = 0; i < STT_NX; ++i) printf("%s%.17g", i ? ", " : "", x[i]);
  printf("], \\"t_end\\": %.17g, \\"satisfied\\": %s, \\"reached\\": %s, \\"reach_time\\": %.17g, ",
         t, satisfied ? "true" : "false", reach_time >= 0.0 ? "true" : "false", reach_time);
  printf("\\"collided\\": %s, \\"inside_tube\\": %s, \\"max_abs_e\\": %.17g, ",
         collided ? "true" : "false", violated ? "false" : "true", max_e);
  printf("\\"precision\\": \\"{precision}\\"}}\\n");
  return satisfied ? 0 : 1;
}}
"""


def write_casadi_sources(
    functions, out: Path, comment: str = "", *, precision: str = "double", name: str = "sttgen"
) -> None:
    """``NAME.c``/``NAME.h`` for ``functions`` by CasADi's code generator, made to compile with
    :data:`CFLAGS` (unused parameters marked) and with fmin/fmax inlined; ``comment`` (lines of a
    C comment body) is put at the top of ``NAME.c``. In single precision ``casadi_real`` is float
    and the code is rewritten by :func:`to_single` (CasADi writes double libm calls and literals)."""
    check_precision(precision)
    single = precision == "single"
    cg = ca.CodeGenerator(name, {**_CG_OPTS, "casadi_real": "float" if single else "double"})
    for f in functions:
        cg.add(f)
    cg.add_include(f"{name}.h", True)  # prototypes for every exported symbol (-Wmissing-prototypes)
    cg.generate(str(out) + "/")
    src = out / f"{name}.c"
    text = src.read_text()
    text = _SIG.sub(r"\1\n  (void)arg; (void)res; (void)iw; (void)w; (void)mem;", text)
    text = _REL.sub(r"\1\n  (void)mem;", text)
    for libm, inline in _MINMAX.items():
        text = text.replace(libm, inline)
    if single:
        text = to_single(text)
    if comment:
        text = f"/* {name}.c: the controller, tube and plant Functions of stt_api.h.\n{comment} */\n" + text
    src.write_text(text)
