"""Export the controller, the tube and the plant model as self-contained C99.

The same CasADi expressions that are simulated in Python are written out by CasADi's code
generator (``sttgen.c``/``sttgen.h``) and wrapped in a small documented API (``stt_api.h``):

* ``stt_control(t, x, z, u, e)``: the law u = -κ ξ ε (returns the violation flag),
* ``stt_tube(t, z, gamma_l, gamma_u)`` and ``stt_tube_rhs(t, z, zdot)``,
* ``stt_tick(t, x, z, h, u, e)``: the one call per control tick. It returns u at (t, x, z) and
  advances the tube state z in place to t + h by :attr:`stt_sym.tubes.Tube.stepper`; an h that
  is not finite, negative or longer than the tick the code was generated (and certified) for is
  rejected (return 2, z unchanged), as :meth:`stt_sym.control.law.STTController.tick` does,
* ``stt_jacobians(t, x, z, du_dx, du_dt, dgamma_dt)`` for linearisation,
* ``stt_plant_step(t, x, u, h, x_next)``: the synthesis' plant model (with the task's
  disturbance), RK4 — the same system object the tube was planned and certified for.

``stt_closed_loop.c`` simulates the model in closed loop with the generated controller, prints
the final state and whether the task was met, and exits 0 when it was. The code needs only
``<math.h>`` and compiles with ``cc -O2 -std=c99 -Wall -Wextra -Werror``.
"""

from __future__ import annotations

import json
import re
import shutil
import struct
import subprocess
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np

from stt_sym.synthesis.pipeline import Synthesis
from stt_sym.task.disturbances import disturbance_for
from stt_sym.task.systems import system_for
from stt_sym.tubes.base import Pieces, Piecewise, piecewise_function

__all__ = [
    "CFLAGS",
    "CallCost",
    "GeneratedCode",
    "compile_code",
    "export_functions",
    "generate",
    "load_library",
    "object_sizes",
    "operation_counts",
    "reference_functions",
    "simulate_fixed_step",
]

CFLAGS = ("-O2", "-std=c99", "-Wall", "-Wextra", "-Werror")
_PREFIX = "sttgen_"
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


def _fn(name, ins, outs, names_in, names_out) -> ca.Function:
    # Common-subexpression elimination before code generation (measured: ~5 % fewer ns per call).
    return ca.Function(name, ins, outs, names_in, names_out, {"cse": True})


def _plant_step(syn: Synthesis) -> ca.Function:
    """The simulator's sampled-data plant step (same Function, so C and Python match exactly)."""
    spec = syn.spec
    system = syn.system or system_for(spec)
    step = system.step_function(disturbance_for(spec.disturbance, spec.n, spec=spec).expr)
    t, x, u, h = (ca.SX.sym(k, m) for k, m in (("t", 1), ("x", spec.n), ("u", spec.n), ("h", 1)))
    return _fn(f"{_PREFIX}plant_step", [t, x, u, h], [step(t, x, u, h)], ["t", "x", "u", "h"], ["x_next"])


def reference_functions(syn: Synthesis) -> dict[str, ca.Function]:
    """The exported Functions written directly as the tube's own expressions, by their C name.

    These are the expressions that are simulated, certified and differentiated; the Functions
    that :func:`export_functions` writes to C evaluate them piece by piece in time and must give
    the same numbers (the tests compare the two at many points, to 1e-15 relative).
    """
    ctrl, tube = syn.controller, syn.tube
    t, x, z, u, e, viol, lo, up = ctrl.symbols
    h = ca.SX.sym("h")
    z_next = tube.stepper(t, z, h)
    dgamma = tube.derivatives(t, z)[1]
    du_dt = ca.jacobian(u, t) + (ca.jtimes(u, z, tube.rhs_expr(t, z)) if tube.nz else 0)
    fns = [
        ca.Function(
            f"{_PREFIX}controller", [t, x, z], [u, e, viol], ["t", "x", "z"], ["u", "e", "violation"]
        ),
        _fn(f"{_PREFIX}tube", [t, z], [lo, up], ["t", "z"], ["gamma_l", "gamma_u"]),
        _fn(f"{_PREFIX}tube_rhs", [t, z], [tube.rhs_expr(t, z)], ["t", "z"], ["zdot"]),
        ca.Function(
            f"{_PREFIX}step",
            [t, x, z, h],
            [u, e, viol, z_next],
            ["t", "x", "z", "h"],
            ["u", "e", "violation", "z_next"],
        ),
        ca.Function(
            f"{_PREFIX}jacobians",
            [t, x, z],
            [ca.jacobian(u, x), du_dt, dgamma],
            ["t", "x", "z"],
            ["du_dx", "du_dt", "dgamma_dt"],
        ),
        _plant_step(syn),
        _clearance(syn),
    ]
    return {f.name(): f for f in fns}


def _clearance(syn: Synthesis) -> ca.Function:
    """``clearance(t, x)``: the signed distance of x to the nearest obstacle at time t (the task's
    one obstacle model, :meth:`stt_sym.task.obstacles.Obstacle.distance_expr`; 1e300 without any)."""
    t, x = ca.SX.sym("t"), ca.SX.sym("x", syn.spec.n)
    dist = ca.SX(1e300)
    for u in syn.spec.unsafe:
        dist = ca.fmin(dist, u.distance_expr(x, t))
    return _fn(f"{_PREFIX}clearance", [t, x], [dist], ["t", "x"], ["clearance"])


def export_functions(syn: Synthesis) -> dict[str, ca.Function]:
    """The CasADi Functions that are written to C, by their C name.

    For a tube with pieces (:meth:`stt_sym.tubes.Tube.pieces`: the closed-form and the optimal
    tube) whose costliest piece needs at most :data:`PIECES_GAIN` of the reference's operations
    (the spline tube), the controller and the tick look up the piece of t and evaluate only its form: the law
    built on that form by the same code as on the tube's own expression
    (:meth:`stt_sym.control.law.STTController.law_on`), so the operations and the numbers are those
    of :func:`reference_functions` on that piece, without the work of the other pieces. The tube
    bounds and the Jacobians are built the same way when that is the smaller code (the spline
    tube: one table-driven form instead of every segment) and as the reference otherwise. Other
    tubes export :func:`reference_functions` as they are.
    """
    return _exports(syn)[0]


@dataclass(frozen=True)
class CallCost:
    """Operations of one call of an exported Function (:func:`operation_counts` of its parts).

    ``lookup`` is None for a Function evaluated as one expression, whose operations are
    ``forms[0]``; otherwise ``lookup`` finds the piece of t and one form of ``forms`` is evaluated,
    ``spans[k]`` the pieces of form k as [lo, hi) intervals of t.
    """

    lookup: Counter | None
    forms: tuple[Counter, ...]
    spans: tuple[tuple[tuple[float, float], ...], ...] = ()

    def totals(self) -> list[int]:
        base = sum(self.lookup.values()) if self.lookup else 0
        return [base + sum(c.values()) for c in self.forms]


def _exports(syn: Synthesis) -> tuple[dict[str, ca.Function], dict[str, CallCost]]:
    ref = reference_functions(syn)
    pieces = syn.tube.pieces()
    if pieces is None:
        costs = {name: CallCost(None, (operation_counts(f),)) for name, f in ref.items()}
        return ref, costs
    pw = _piecewise_functions(syn, pieces)
    control = f"{_PREFIX}controller"
    worst = max(_piecewise_cost(pw[control]).totals())
    if worst > PIECES_GAIN * sum(operation_counts(ref[control]).values()):
        # The pieces skip too little (a lookup and a dispatch are not free): the reference it is.
        costs = {name: CallCost(None, (operation_counts(f),)) for name, f in ref.items()}
        return ref, costs
    fns, costs = {}, {}
    for name, f in ref.items():
        p = pw.get(name)
        # The tick and the controller always (the per-tick path); the others when smaller.
        if p is not None and (name in (f"{_PREFIX}controller", f"{_PREFIX}step") or _size(p) <= _size(f)):
            fns[name] = p.function
            # A static tube's tick is its controller call (listed before it).
            costs[name] = costs[f"{_PREFIX}controller"] if name == f"{_PREFIX}step" else _piecewise_cost(p)
        else:
            fns[name], costs[name] = f, CallCost(None, (operation_counts(f),))
    return fns, costs


#: The piece-by-piece controller is exported only when its costliest piece needs at most this
#: fraction of the reference expression's operations (measured on the case study: the spline tube
#: needs 102 of 1395, the closed-form tube 121 of 140, where the lookup and the dispatch cost more
#: than the 19 operations they save).
PIECES_GAIN = 0.5


def _size(f) -> int:
    """Instructions of a Function or of a :class:`Piecewise`'s parts (a proxy for its code)."""
    if isinstance(f, Piecewise):
        return f.function.n_instructions() + sum(g.n_instructions() for g in f.forms)
    return f.n_instructions()


def _piecewise_functions(syn: Synthesis, pieces: Pieces) -> dict[str, Piecewise]:
    ctrl, n = syn.controller, syn.tube.n
    t, x, z = ca.SX.sym("t"), ca.SX.sym("x", n), ca.SX.sym("z", 0)
    zdot = ca.SX.zeros(0, 1)

    def law(lo, up):
        return list(ctrl.law_on(t, x, z, lo, up, zdot))

    def jacobians(lo, up):
        u = law(lo, up)[0]
        return [ca.jacobian(u, x), ca.jacobian(u, t), ca.jacobian(lo, t)]

    def pw(name, ins, build, names_in, names_out):
        return piecewise_function(f"{_PREFIX}{name}", pieces, ins, build, names_in, names_out)

    controller = pw("controller", [t, x, z], law, ["t", "x", "z"], ["u", "e", "violation"])
    # A static tube's tick is the controller call; its state (empty) is passed through.
    T, X, Z, H = ca.MX.sym("t"), ca.MX.sym("x", n), ca.MX.sym("z", 0), ca.MX.sym("h")
    step = ca.Function(
        f"{_PREFIX}step",
        [T, X, Z, H],
        [*controller.function(T, X, Z), Z],
        ["t", "x", "z", "h"],
        ["u", "e", "violation", "z_next"],
    )
    out = {
        f"{_PREFIX}controller": controller,
        f"{_PREFIX}tube": pw("tube", [t, z], lambda lo, up: [lo, up], ["t", "z"], ["gamma_l", "gamma_u"]),
        f"{_PREFIX}step": Piecewise(step, controller.forms, pieces),  # the controller's forms
        f"{_PREFIX}jacobians": pw(
            "jacobians", [t, x, z], jacobians, ["t", "x", "z"], ["du_dx", "du_dt", "dgamma_dt"]
        ),
    }
    return out


# --- operation counts ---------------------------------------------------------------------------

_LIBM = {
    getattr(ca, f"OP_{name.upper()}"): name
    for name in (
        "tanh", "log", "exp", "sqrt", "sin", "cos", "tan", "asin", "acos", "atan", "sinh", "cosh",
        "asinh", "acosh", "atanh", "atan2", "pow", "constpow", "erf", "log1p", "expm1", "hypot",
    )
    if hasattr(ca, f"OP_{name.upper()}")
}  # fmt: skip
_COMMUTATIVE = {ca.OP_ADD, ca.OP_MUL, ca.OP_FMIN, ca.OP_FMAX, ca.OP_EQ, ca.OP_NE, ca.OP_AND, ca.OP_OR}
_NOT_COUNTED = {ca.OP_INPUT, ca.OP_OUTPUT, ca.OP_CONST, ca.OP_PARAMETER}
_MOVES = {
    getattr(ca, op)
    for op in (
        "OP_GETNONZEROS", "OP_GETNONZEROS_PARAM", "OP_SETNONZEROS", "OP_SETNONZEROS_PARAM",
        "OP_ADDNONZEROS", "OP_ADDNONZEROS_PARAM", "OP_RESHAPE", "OP_HORZCAT", "OP_VERTCAT",
        "OP_DIAGCAT", "OP_HORZSPLIT", "OP_VERTSPLIT", "OP_DIAGSPLIT", "OP_SPARSITY_CAST", "OP_PROJECT",
    )
    if hasattr(ca, op)
}  # fmt: skip


def operation_counts(f: ca.Function) -> Counter:
    """Operations one call of ``f`` performs, by kind: ``ops`` (+ - * /, comparisons, min/max,
    selections, floor, ...) and each libm function by name.

    An SX Function is counted in its algorithm, each distinct operation once (value numbering:
    an operation on the same operands as an earlier one is the compiler's to reuse, as it does
    for repeated pure operations). An MX Function counts every elementwise operation once per
    entry and the operations of the Functions it calls; reading table entries and copying are
    not counted.
    """
    out: Counter = Counter()
    if f.is_a("SXFunction"):
        slot: dict[int, object] = {}
        seen: set = set()
        for k in range(f.n_instructions()):
            op = f.instruction_id(k)
            if op == ca.OP_OUTPUT:
                continue
            if op == ca.OP_INPUT:
                value = ("in", *f.instruction_input(k))
            elif op == ca.OP_CONST:
                value = ("const", f.instruction_constant(k))
            else:
                args = [slot[i] for i in f.instruction_input(k)]
                if op in _COMMUTATIVE:
                    args = sorted(args, key=repr)
                value = (op, *args)
                if value not in seen:
                    seen.add(value)
                    out[_LIBM.get(op, "ops")] += 1
            slot[f.instruction_output(k)[0]] = value
        return out
    for k in range(f.n_instructions()):
        op = f.instruction_id(k)
        if op in _NOT_COUNTED or op in _MOVES:
            continue
        if op == ca.OP_CALL:
            out.update(operation_counts(f.instruction_MX(k).which_function()))
        else:
            out[_LIBM.get(op, "ops")] += f.instruction_MX(k).nnz()
    return out


def _piecewise_cost(p: Piecewise) -> CallCost:
    lookup = Counter()
    f = p.function
    for k in range(f.n_instructions()):
        op = f.instruction_id(k)
        if op == ca.OP_CALL:
            continue  # the forms, counted below
        elif op not in _NOT_COUNTED and op not in _MOVES:
            lookup[_LIBM.get(op, "ops")] += f.instruction_MX(k).nnz()
    spans = []
    for k in range(len(p.forms)):
        idx = [i for i in range(p.pieces.count) if p.pieces.form_of[i] == k]
        merged: list[list[float]] = []
        for i in idx:
            lo, hi = p.pieces.span(i)
            if merged and merged[-1][1] == lo:
                merged[-1][1] = hi
            else:
                merged.append([lo, hi])
        spans.append(tuple((a, b) for a, b in merged))
    return CallCost(lookup, tuple(operation_counts(g) for g in p.forms), tuple(spans))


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


def _c_array(values) -> str:
    def num(v):
        if np.isposinf(v):
            return "INFINITY"
        if np.isneginf(v):
            return "-INFINITY"
        return repr(float(v))

    return "{" + ", ".join(num(v) for v in values) + "}"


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


def _api_header(syn: Synthesis, step: float, costs: dict[str, CallCost]) -> str:
    spec, tube = syn.spec, syn.tube
    n, nz = spec.n, tube.nz
    return f"""/* stt_api.h: STT controller for task '{spec.name}' (tube: {tube.label}), generated by stt_sym.
 *
 * Prescribed-time reach-avoid-stay control on a spatiotemporal tube
 * Gamma(t) = [gamma_l(t), gamma_u(t)]. Model-free: the law uses only the tube and the state.
{_law_comment(syn, step)}
 * Dimensions: x, u, e, gamma_l, gamma_u have STT_NX entries; the tube state z has STT_NZ
 * (0 for closed-form tubes: pass NULL). Times in seconds. No function allocates memory; all are
 * reentrant apart from sharing read-only constants.
 *
{_cost_comment(costs)} *
 * A control loop, one call per tick of length STT_STEP:
 *     double z[STT_NZ_ALLOC], u[STT_NX];
 *     stt_reset(z);
 *     for (;;) {{ read x; if (stt_tick(t, x, z, STT_STEP, u, NULL)) {{ state left the tube }}
 *               apply u; t += STT_STEP; }}
 */
#ifndef STT_API_H
#define STT_API_H

#define STT_NX {n}
#define STT_NZ {nz}
#define STT_NZ_ALLOC {max(nz, 1)}
#define STT_T_C {spec.t_c!r}
#define STT_STEP {step!r}
#define STT_KAPPA {syn.controller.kappa!r}
/* Longest tick stt_tick accepts: the tick the code was generated for, plus rounding. */
#define STT_MAX_STEP {step * (1 + 1e-9)!r}

/* Reset the tube state to z(0). */
void stt_reset(double z[]);

/* u = -kappa xi eps at (t, x, z); e (may be NULL) receives the normalised error.
 * Returns 1 when some |e_i| >= 1 or an input is not finite (u is still finite), else 0. */
int stt_control(double t, const double x[], const double z[], double u[], double e[]);

/* The tube bounds at (t, z). */
void stt_tube(double t, const double z[], double gamma_l[], double gamma_u[]);

/* The tube's internal dynamics zdot(t, z) (nothing for closed-form tubes). */
void stt_tube_rhs(double t, const double z[], double zdot[]);

/* One control tick: u (and e, may be NULL) at (t, x, z), then z advanced in place to t + h with
 * the implicit trapezoidal step of the tube ODE (left unchanged when t is not finite).
 * Returns the violation flag of stt_control (0 or 1), or 2 when h is rejected: not finite,
 * negative or longer than STT_MAX_STEP (u is still computed at t; z is left unchanged). */
int stt_tick(double t, const double x[], double z[], double h, double u[], double e[]);

/* Exact derivatives: du_dx (STT_NX x STT_NX, column-major; diagonal for this law), du_dt and
 * dgamma_dt (STT_NX each, along the tube's own flow). Any output may be NULL. */
void stt_jacobians(double t, const double x[], const double z[], double du_dx[], double du_dt[],
                   double dgamma_dt[]);

/* The built-in plant model '{spec.system.model}' with the task's disturbance: one RK4 step
 * (4 substeps) of x' = f(x) + g(x) u + w(t) from t to t + h with u held. For simulation only. */
void stt_plant_step(double t, const double x[], const double u[], double h, double x_next[]);

/* Signed distance of x to the nearest obstacle at time t (moving obstacles where they are at t;
 * boxes by their L-infinity gap, disks by the Euclidean distance to their surface): <= 0 is a
 * collision. For simulation and monitoring. */
double stt_clearance(double t, const double x[]);

#endif
"""


def _api_source(syn: Synthesis) -> str:
    z0 = _c_array(syn.tube.z0) if syn.tube.nz else "{0.0}"

    def call(fn, args, res):
        a = ", ".join(args)
        r = ", ".join(res)
        return (
            f"  const casadi_real *arg[{fn}_SZ_ARG + 1] = {{{a}}};\n"
            f"  casadi_real *res[{fn}_SZ_RES + 1] = {{{r}}};\n"
            f"  casadi_int iw[{fn}_SZ_IW + 1];\n  casadi_real w[{fn}_SZ_W + 1];\n"
            f"  {fn}(arg, res, iw, w, 0);\n"
        )

    p = _PREFIX
    return f"""/* stt_api.c: see stt_api.h. Thin wrappers over the CasADi-generated code in sttgen.c. */
#include <math.h>

#include "stt_api.h"
#include "sttgen.h"

static const double stt_z0[STT_NZ_ALLOC] = {z0};

void stt_reset(double z[]) {{
  int i;
  for (i = 0; i < STT_NZ; ++i) z[i] = stt_z0[i];
}}

int stt_control(double t, const double x[], const double z[], double u[], double e[]) {{
  double violation = 0.0;
{call(p + "controller", ["&t", "x", "z"], ["u", "e", "&violation"])}  return violation != 0.0;
}}

void stt_tube(double t, const double z[], double gamma_l[], double gamma_u[]) {{
{call(p + "tube", ["&t", "z"], ["gamma_l", "gamma_u"])}}}

void stt_tube_rhs(double t, const double z[], double zdot[]) {{
{call(p + "tube_rhs", ["&t", "z"], ["zdot"])}}}

int stt_tick(double t, const double x[], double z[], double h, double u[], double e[]) {{
  double violation = 0.0, z_next[STT_NZ_ALLOC];
  int i;
  const int bad_h = !(isfinite(h) && h >= 0.0 && h <= STT_MAX_STEP);
  const double h_used = bad_h ? 0.0 : h;
{call(p + "step", ["&t", "x", "z", "&h_used"], ["u", "e", "&violation", "z_next"])}\
  if (bad_h) return 2;  /* the certificate covers ticks up to STT_MAX_STEP only */
  if (isfinite(t))  /* a non-finite time leaves the tube state as it is */
    for (i = 0; i < STT_NZ; ++i) z[i] = z_next[i];
  return violation != 0.0;
}}

void stt_jacobians(double t, const double x[], const double z[], double du_dx[], double du_dt[],
                   double dgamma_dt[]) {{
{call(p + "jacobians", ["&t", "x", "z"], ["du_dx", "du_dt", "dgamma_dt"])}}}

void stt_plant_step(double t, const double x[], const double u[], double h, double x_next[]) {{
{call(p + "plant_step", ["&t", "x", "u", "&h"], ["x_next"])}}}

double stt_clearance(double t, const double x[]) {{
  double d;
{call(p + "clearance", ["&t", "x"], ["&d"])}  return d;
}}
"""


def _closed_loop_source(syn: Synthesis, step: float) -> str:
    spec = syn.spec
    t_end = spec.simulation.horizon * spec.t_c
    n_steps = round(t_end / step)
    return f"""/* stt_closed_loop.c: the built-in model in closed loop with the generated controller.
 * Prints the final state and the task outcome (as JSON); exit code 0 when the task was met.
 * Outcome as in stt_sym.sim.metrics: reached T by t_c and stays in it from some time <= t_c to the end,
 * never inside an obstacle, always strictly inside the tube (|e_i| < 1). */
#include <math.h>
#include <stdio.h>
#include "stt_api.h"

#define N_STEPS {n_steps}L

static const double x0[STT_NX] = {_c_array(spec.x0)};
static const double target_lo[STT_NX] = {_c_array(spec.target.lo)};
static const double target_hi[STT_NX] = {_c_array(spec.target.hi)};

static int in_box(const double x[], const double lo[], const double hi[]) {{
  int i;
  for (i = 0; i < STT_NX; ++i) if (!(x[i] >= lo[i] && x[i] <= hi[i])) return 0;
  return 1;
}}

int main(void) {{
  double x[STT_NX], z[STT_NZ_ALLOC], u[STT_NX], e[STT_NX], xn[STT_NX];
  double t = 0.0, h = STT_STEP, reach_time = -1.0, stay_time = 0.0, max_e = 0.0;
  long k;
  int i, collided = 0, violated = 0, finite = 1, was_in = 0, satisfied;
  for (i = 0; i < STT_NX; ++i) x[i] = x0[i];
  stt_reset(z);
  for (k = 0; k <= N_STEPS; ++k) {{
    t = (double)k * h;
    violated |= stt_tick(t, x, z, h, u, e) != 0;
    for (i = 0; i < STT_NX; ++i) {{
      if (fabs(e[i]) > max_e) max_e = fabs(e[i]);
      if (!isfinite(x[i]) || !isfinite(u[i])) finite = 0;
    }}
    if (stt_clearance(t, x) <= 0.0) collided = 1;
    if (in_box(x, target_lo, target_hi)) {{
      if (reach_time < 0.0 && t <= STT_T_C) reach_time = t;
      if (!was_in) stay_time = t;
      was_in = 1;
    }} else {{
      was_in = 0;
    }}
    if (k == N_STEPS) break;
    stt_plant_step(t, x, u, h, xn);
    for (i = 0; i < STT_NX; ++i) x[i] = xn[i];
  }}
  satisfied = reach_time >= 0.0 && was_in && stay_time <= STT_T_C && !collided && !violated && finite;
  printf("{{\\"final_state\\": [");
  for (i = 0; i < STT_NX; ++i) printf("%s%.17g", i ? ", " : "", x[i]);
  printf("], \\"t_end\\": %.17g, \\"satisfied\\": %s, \\"reached\\": %s, \\"reach_time\\": %.17g, ",
         t, satisfied ? "true" : "false", reach_time >= 0.0 ? "true" : "false", reach_time);
  printf("\\"collided\\": %s, \\"inside_tube\\": %s, \\"max_abs_e\\": %.17g}}\\n",
         collided ? "true" : "false", violated ? "false" : "true", max_e);
  return satisfied ? 0 : 1;
}}
"""


def generate(syn: Synthesis, out_dir: str | Path, *, step: float = 0.01) -> GeneratedCode:
    """Write the C sources for a synthesised controller into ``out_dir`` (created)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    fns, costs = _exports(syn)
    write_casadi_sources(fns.values(), out, _cost_comment(costs))
    (out / "stt_api.h").write_text(_api_header(syn, step, costs))
    (out / "stt_api.c").write_text(_api_source(syn))
    (out / "stt_closed_loop.c").write_text(_closed_loop_source(syn, step))
    files = [out / n for n in ("sttgen.c", "sttgen.h", "stt_api.h", "stt_api.c", "stt_closed_loop.c")]
    return GeneratedCode(out, files, step)


def write_casadi_sources(functions, out: Path, comment: str = "") -> None:
    """``sttgen.c``/``sttgen.h`` for ``functions`` by CasADi's code generator, made to compile
    with :data:`CFLAGS` (unused parameters marked) and with fmin/fmax inlined; ``comment`` (lines
    of a C comment body) is put at the top of ``sttgen.c``."""
    cg = ca.CodeGenerator("sttgen", _CG_OPTS)
    for f in functions:
        cg.add(f)
    cg.add_include("sttgen.h", True)  # prototypes for every exported symbol (-Wmissing-prototypes)
    cg.generate(str(out) + "/")
    src = out / "sttgen.c"
    text = src.read_text()
    text = _SIG.sub(r"\1\n  (void)arg; (void)res; (void)iw; (void)w; (void)mem;", text)
    text = _REL.sub(r"\1\n  (void)mem;", text)
    for libm, inline in _MINMAX.items():
        text = text.replace(libm, inline)
    if comment:
        text = f"/* sttgen.c: the controller, tube and plant Functions of stt_api.h.\n{comment} */\n" + text
    src.write_text(text)


def compile_code(code: GeneratedCode, *, cc: str | None = None) -> GeneratedCode:
    """Build ``libstt_controller.so`` and the ``stt_closed_loop`` program with strict flags."""
    cc = cc or shutil.which("cc") or shutil.which("gcc")
    if not cc:
        raise RuntimeError("no C compiler found (looked for cc and gcc)")
    d = code.out_dir
    lib, prog = d / "libstt_controller.so", d / "stt_closed_loop"
    cmds = [
        [cc, *CFLAGS, "-fPIC", "-shared", "sttgen.c", "stt_api.c", "-o", lib.name, "-lm"],
        [cc, *CFLAGS, "stt_closed_loop.c", "stt_api.c", "sttgen.c", "-o", prog.name, "-lm"],
    ]
    for cmd in cmds:
        r = subprocess.run(cmd, cwd=d, capture_output=True, text=True)
        if r.returncode != 0:
            raise RuntimeError(f"C compilation failed: {' '.join(cmd)}\n{r.stderr}")
    code.library, code.program, code.compile_commands = lib, prog, cmds
    return code


def object_sizes(code: GeneratedCode, *, cc: str | None = None) -> dict[str, int]:
    """Bytes of ``sttgen.c`` compiled alone (``cc CFLAGS -c``): ``text`` is the machine code (the
    executable sections), ``data`` the constants and tables (the other allocated sections)."""
    cc = cc or shutil.which("cc") or shutil.which("gcc")
    if not cc:
        raise RuntimeError("no C compiler found (looked for cc and gcc)")
    cmd = [cc, *CFLAGS, "-c", "sttgen.c", "-o", "sttgen.o"]
    r = subprocess.run(cmd, cwd=code.out_dir, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"C compilation failed: {' '.join(cmd)}\n{r.stderr}")
    return _elf_section_sizes((code.out_dir / "sttgen.o").read_bytes())


def _elf_section_sizes(elf: bytes) -> dict[str, int]:
    """Sizes of the allocated sections of an ELF object, split into executable and other."""
    if elf[:4] != b"\x7fELF":
        raise RuntimeError("not an ELF object file")
    wide, order = elf[4] == 2, "<" if elf[5] == 1 else ">"  # ELF64 or ELF32, byte order
    shoff = struct.unpack_from(order + ("Q" if wide else "I"), elf, 0x28 if wide else 0x20)[0]
    shentsize, shnum = struct.unpack_from(order + "HH", elf, 0x3A if wide else 0x2E)
    fmt = order + ("IIQQQQ" if wide else "IIIIII")  # name, type, flags, addr, offset, size
    out = {"text": 0, "data": 0}
    for k in range(shnum):
        _name, _type, flags, _addr, _offset, size = struct.unpack_from(fmt, elf, shoff + k * shentsize)
        if flags & 0x2:  # SHF_ALLOC
            out["text" if flags & 0x4 else "data"] += size  # SHF_EXECINSTR
    return out


def run_closed_loop(code: GeneratedCode) -> tuple[int, dict]:
    """Run the compiled closed-loop program; returns (exit code, its JSON report)."""
    r = subprocess.run([str(code.program)], capture_output=True, text=True, check=False)
    return r.returncode, json.loads(r.stdout)


def load_library(path: str | Path) -> dict[str, ca.Function]:
    """The compiled functions as CasADi ``external`` Functions, by name without prefix."""
    names = ("controller", "tube", "tube_rhs", "step", "jacobians", "plant_step", "clearance")
    return {n: ca.external(f"{_PREFIX}{n}", str(Path(path).resolve())) for n in names}


def simulate_fixed_step(syn: Synthesis, step: float, functions: dict[str, ca.Function] | None = None):
    """The C program's closed loop, run in Python with the same Functions and fixed-step scheme.

    Returns the final state and the (N, n) arrays of x and e, for parity with ``stt_closed_loop``.
    """
    fns = functions or {k[len(_PREFIX) :]: f for k, f in export_functions(syn).items()}
    spec = syn.spec
    n_steps = round(spec.simulation.horizon * spec.t_c / step)
    x, z = spec.x0_array.copy(), syn.tube.z0.copy()
    xs, es = [], []
    for k in range(n_steps + 1):
        t = k * step
        u, e, _v, z_next = fns["step"](t, x, z, step)
        xs.append(x.copy())
        es.append(np.asarray(e).ravel())
        z = np.asarray(z_next).ravel()
        if k == n_steps:
            break
        x = np.asarray(fns["plant_step"](t, x, u, step)).ravel()
    return x, np.array(xs), np.array(es)
