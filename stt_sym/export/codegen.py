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

``precision="single"`` writes the same controller in ``float`` (``stt_real``): CasADi's code with
``casadi_real`` float, its math calls rewritten to the float functions (``expf``, ``logf``,
``tanhf``, ...) and its constants to float literals, and the hand-written parts in float too; it
compiles with ``-Wdouble-promotion`` besides (:data:`SINGLE_CFLAGS`), so no double arithmetic is
left. The plant model stays double (``sttplant.c``, ``stt_plant.c``): it stands for the robot, so
the closed loop differs from the double one by the controller's arithmetic only
(:func:`compare_precisions`, :func:`float_error_report`).
"""

from __future__ import annotations

import ctypes
import dataclasses
import json
import re
import shutil
import struct
import subprocess
import tempfile
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np

from stt_sym.errors import SpecError
from stt_sym.synthesis.law_design import largest_disturbance
from stt_sym.synthesis.pipeline import Synthesis
from stt_sym.task.disturbances import disturbance_for
from stt_sym.task.systems import system_for
from stt_sym.tubes.base import Pieces, Piecewise, piecewise_function
from stt_sym.verify.kinematics import kinematics
from stt_sym.verify.sampled import certify_sampled

__all__ = [
    "CFLAGS",
    "PRECISIONS",
    "SINGLE_CFLAGS",
    "CallCost",
    "GeneratedCode",
    "c_controller",
    "call_times_ns",
    "compare_precisions",
    "compile_code",
    "export_functions",
    "float_error_report",
    "generate",
    "load_library",
    "object_sizes",
    "operation_counts",
    "reference_functions",
    "rounding_error_bound",
    "run_trace",
    "simulate_fixed_step",
    "single_precision_study",
]

CFLAGS = ("-O2", "-std=c99", "-Wall", "-Wextra", "-Werror")
#: The single-precision build adds these: any float promoted to double (a double call on a float,
#: a double literal in float arithmetic, a float passed to printf) and any implicit narrowing of a
#: double to float is a compilation error.
SINGLE_CFLAGS = (*CFLAGS, "-Wdouble-promotion", "-Wfloat-conversion")
PRECISIONS = ("double", "single")
#: e is saturated at ±e_max < 1 so that u stays finite; 1 - 1e-9 (the default) is 1.0f in float,
#: so the single-precision law saturates at the largest float below 1 instead.
E_MAX_SINGLE = 1.0 - 2.0**-24
_FLT_MAX = float(np.finfo(np.float32).max)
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
    precision: str = "double"

    @property
    def sources(self) -> list[str]:
        """The C files of the library (the closed-loop program adds ``stt_closed_loop.c``)."""
        return [f.name for f in self.files if f.suffix == ".c" and f.name != "stt_closed_loop.c"]

    @property
    def cflags(self) -> tuple[str, ...]:
        return SINGLE_CFLAGS if self.precision == "single" else CFLAGS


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
        # Value numbering: every distinct value gets a small integer, so an operation's key is
        # (op, operand numbers) and costs O(1) whatever the depth of the expression behind it.
        slot: dict[int, int] = {}
        number: dict[tuple, int] = {}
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
                    args.sort()
                value = (op, *args)
                if value not in number:
                    out[_LIBM.get(op, "ops")] += 1
            slot[f.instruction_output(k)[0]] = number.setdefault(value, len(number))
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


def for_precision(syn: Synthesis, precision: str) -> Synthesis:
    """``syn`` as it is exported in ``precision``: in single precision the law saturates e at
    :data:`E_MAX_SINGLE` when its e_max is not below 1 in float (the only change: it acts where
    |e| > 1 - 6e-8, outside the tube, where the law only has to stay finite)."""
    check_precision(precision)
    ctrl = syn.controller
    if precision == "double" or float(np.float32(ctrl.e_max)) < 1.0:
        return syn
    return dataclasses.replace(syn, controller=dataclasses.replace(ctrl, e_max=E_MAX_SINGLE))


def check_precision(precision) -> None:
    if precision not in PRECISIONS:
        raise SpecError(f"precision={precision!r}: expected one of {', '.join(PRECISIONS)}")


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


def _api_header(syn: Synthesis, step: float, costs: dict[str, CallCost], real: _Real | None = None) -> str:
    real = real or _Real(False)
    spec, tube = syn.spec, syn.tube
    n, nz = spec.n, tube.nz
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
 * A control loop, one call per tick of length STT_STEP:
 *     stt_real z[STT_NZ_ALLOC], u[STT_NX];
 *     stt_reset(z);
 *     for (;;) {{ read x; if (stt_tick(t, x, z, STT_STEP, u, NULL)) {{ state left the tube }}
 *               apply u; t += STT_STEP; }}
 */
#ifndef STT_API_H
#define STT_API_H

typedef {real.type} stt_real;

#define STT_NX {n}
#define STT_NZ {nz}
#define STT_NZ_ALLOC {max(nz, 1)}
#define STT_T_C {real.lit(spec.t_c)}
#define STT_STEP {real.lit(step)}
#define STT_KAPPA {real.lit(syn.controller.kappa)}
/* Longest tick stt_tick accepts: the tick the code was generated for, plus rounding. */
#define STT_MAX_STEP {real.lit(_max_step(step, real))}

/* Reset the tube state to z(0). */
void stt_reset(stt_real z[]);

/* u = -kappa xi eps at (t, x, z); e (may be NULL) receives the normalised error.
 * Returns 1 when some |e_i| >= 1 or an input is not finite (u is still finite), else 0. */
int stt_control(stt_real t, const stt_real x[], const stt_real z[], stt_real u[], stt_real e[]);

/* The tube bounds at (t, z). */
void stt_tube(stt_real t, const stt_real z[], stt_real gamma_l[], stt_real gamma_u[]);

/* The tube's internal dynamics zdot(t, z) (nothing for closed-form tubes). */
void stt_tube_rhs(stt_real t, const stt_real z[], stt_real zdot[]);

/* One control tick: u (and e, may be NULL) at (t, x, z), then z advanced in place to t + h with
 * the implicit trapezoidal step of the tube ODE (left unchanged when t is not finite).
 * Returns the violation flag of stt_control (0 or 1), or 2 when h is rejected: not finite,
 * negative or longer than STT_MAX_STEP (u is still computed at t; z is left unchanged). */
int stt_tick(stt_real t, const stt_real x[], stt_real z[], stt_real h, stt_real u[], stt_real e[]);

/* Exact derivatives: du_dx (STT_NX x STT_NX, column-major; diagonal for this law), du_dt and
 * dgamma_dt (STT_NX each, along the tube's own flow). Any output may be NULL. */
void stt_jacobians(stt_real t, const stt_real x[], const stt_real z[], stt_real du_dx[], stt_real du_dt[],
                   stt_real dgamma_dt[]);

/* The built-in plant model '{spec.system.model}' with the task's disturbance: one RK4 step
 * (4 substeps) of x' = f(x) + g(x) u + w(t) from t to t + h with u held. For simulation only;
 * in double in either precision. */
void stt_plant_step(double t, const double x[], const double u[], double h, double x_next[]);

/* Signed distance of x to the nearest obstacle at time t (moving obstacles where they are at t;
 * boxes by their L-infinity gap, disks by the Euclidean distance to their surface): <= 0 is a
 * collision. For simulation and monitoring. */
stt_real stt_clearance(stt_real t, const stt_real x[]);

#endif
"""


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


def _closed_loop_source(syn: Synthesis, step: float, real: _Real | None = None) -> str:
    real = real or _Real(False)
    precision = "single" if real.single else "double"
    spec = syn.spec
    t_end = spec.simulation.horizon * spec.t_c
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
    if (trace) {{
      printf("%ld %.17g", k, t);
      for (i = 0; i < STT_NX; ++i) printf(" %.17g", x[i]);
      for (i = 0; i < STT_NX; ++i) printf(" %.17g", ud[i]);
      for (i = 0; i < STT_NX; ++i) printf(" %.17g", (double)e[i]);
      for (i = 0; i < STT_NZ; ++i) printf(" %.17g", (double)z_used[i]);
      printf("\\n");
    }}
    if ((double)stt_clearance((stt_real)t, xc) <= 0.0) collided = 1;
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


def generate(
    syn: Synthesis, out_dir: str | Path, *, step: float = 0.01, precision: str = "double"
) -> GeneratedCode:
    """Write the C sources for a synthesised controller into ``out_dir`` (created).

    ``precision`` "double" (default) or "single" (the controller in float; module docstring)."""
    check_precision(precision)
    syn = for_precision(syn, precision)
    real = _Real(precision == "single")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    fns, costs = _exports(syn)
    fns = dict(fns)
    names = ["sttgen.c", "sttgen.h", "stt_api.h", "stt_api.c"]
    if real.single:  # the plant (the robot) stays double, in files of its own
        plant = fns.pop(f"{_PREFIX}plant_step")
        write_casadi_sources([plant], out, name="sttplant")
        (out / "stt_plant.c").write_text(_plant_source())
        names += ["sttplant.c", "sttplant.h", "stt_plant.c"]
    write_casadi_sources(fns.values(), out, _cost_comment(costs), precision=precision)
    (out / "stt_api.h").write_text(_api_header(syn, step, costs, real))
    (out / "stt_api.c").write_text(_api_source(syn, real))
    (out / "stt_closed_loop.c").write_text(_closed_loop_source(syn, step, real))
    files = [out / n for n in [*names, "stt_closed_loop.c"]]
    return GeneratedCode(out, files, step, precision=precision)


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


def compile_code(code: GeneratedCode, *, cc: str | None = None) -> GeneratedCode:
    """Build ``libstt_controller.so`` and the ``stt_closed_loop`` program with strict flags
    (:attr:`GeneratedCode.cflags`: :data:`SINGLE_CFLAGS` for the single-precision code)."""
    cc = cc or shutil.which("cc") or shutil.which("gcc")
    if not cc:
        raise RuntimeError("no C compiler found (looked for cc and gcc)")
    d = code.out_dir
    lib, prog = d / "libstt_controller.so", d / "stt_closed_loop"
    flags, srcs = code.cflags, code.sources
    cmds = [
        [cc, *flags, "-fPIC", "-shared", *srcs, "-o", lib.name, "-lm"],
        [cc, *flags, "stt_closed_loop.c", *srcs[::-1], "-o", prog.name, "-lm"],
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
    cmd = [cc, *code.cflags, "-c", "sttgen.c", "-o", "sttgen.o"]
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


#: The timing program of :func:`call_times_ns`: ``loops`` loops of ``calls`` calls, each loop's
#: CPU time of the thread per call (time-slicing with other jobs does not count).
_TIMING_C = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <time.h>
#include "stt_api.h"

int main(void) {
  stt_real x[STT_NX] = %(x)s, z0[STT_NZ_ALLOC] = %(z)s, z[STT_NZ_ALLOC], u[STT_NX], acc = %(zero)s, t;
  struct timespec a, b;
  long i, n = %(calls)dL;
  int rep, k;
  for (rep = 0; rep < %(loops)d; ++rep) {
    clock_gettime(CLOCK_THREAD_CPUTIME_ID, &a);
    for (i = 0; i < n; ++i) {
      t = %(t)s + %(dt)s * (stt_real)(i & 1023);
      for (k = 0; k < STT_NZ; ++k) z[k] = z0[k];
      %(call)s;
      acc += u[0];
    }
    clock_gettime(CLOCK_THREAD_CPUTIME_ID, &b);
    printf("%%.3f\n", ((double)(b.tv_sec - a.tv_sec) * 1e9 + (double)(b.tv_nsec - a.tv_nsec)) / (double)n);
  }
  printf("# %%g\n", (double)acc);
  return 0;
}
"""


def call_times_ns(
    syn: Synthesis,
    t: float,
    x,
    z,
    *,
    tick: float | None = None,
    loops: int = 9,
    calls: int = 1_000_000,
    cc: str | None = None,
    precision: str = "double",
) -> np.ndarray:
    """Nanoseconds per call of the generated controller in each of ``loops`` compiled loops of
    ``calls`` calls at (t, x, z): ``stt_control``, or with ``tick`` the whole control tick
    ``stt_tick`` of that length (u, then z advanced; z is reset before every call, which adds
    STT_NZ copies). Built with the precision's flags in a temporary folder; t moves by a few
    units in the last place between calls, so the compiler cannot hoist the call."""
    cc = cc or shutil.which("cc") or shutil.which("gcc")
    if not cc:
        raise RuntimeError("no C compiler found (looked for cc and gcc)")
    z = np.asarray(z, dtype=float).ravel()
    with tempfile.TemporaryDirectory() as d:
        step = 0.01 if tick is None else float(tick)
        code = generate(syn, d, step=step, precision=precision)
        real = _Real(precision == "single")
        call = "stt_control(t, x, z, u, NULL)" if tick is None else "stt_tick(t, x, z, STT_STEP, u, NULL)"
        src = _TIMING_C % {
            "x": _c_array(np.asarray(x, dtype=float).ravel(), real),
            "z": _c_array(z, real) if z.size else "{0}",
            "zero": real.lit(0.0),
            "t": real.lit(float(t)),
            "dt": real.lit(2e-6 if real.single else 1e-9),
            "loops": int(loops),
            "calls": int(calls),
            "call": call,
        }
        Path(d, "timing.c").write_text(src)
        cmd = [cc, *code.cflags, "timing.c", "stt_api.c", "sttgen.c", "-o", "timing", "-lm"]
        r = subprocess.run(cmd, cwd=d, capture_output=True, text=True)
        if r.returncode != 0:
            raise RuntimeError(f"C compilation failed: {' '.join(cmd)}\n{r.stderr}")
        out = subprocess.run([str(Path(d, "timing"))], capture_output=True, text=True, check=True).stdout
    return np.array([float(v) for v in out.split() if not v.startswith("#")][:loops])


def run_closed_loop(code: GeneratedCode) -> tuple[int, dict]:
    """Run the compiled closed-loop program; returns (exit code, its JSON report)."""
    r = subprocess.run([str(code.program)], capture_output=True, text=True, check=False)
    return r.returncode, json.loads(r.stdout)


def load_library(path: str | Path) -> dict[str, ca.Function]:
    """The compiled functions as CasADi ``external`` Functions, by name without prefix.

    Double-precision code only (CasADi calls them with doubles); a single-precision library is
    refused: :func:`c_controller` calls its ``stt_control`` with floats."""
    real_size = getattr(ctypes.CDLL(str(Path(path).resolve())), f"{_PREFIX}casadi_real_size")
    if real_size() != ctypes.sizeof(ctypes.c_double):
        raise RuntimeError(f"{path} is single-precision code: use c_controller, not CasADi external")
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


# --- single precision: the controller's error and the held-loop certificate -------------------

#: Unit roundoff of IEEE single precision (round to nearest): |fl(a op b) - a op b| <= u |a op b|.
UNIT_ROUNDOFF = 2.0**-24
#: Error of one float libm call (expf, logf, tanhf, ...) in units in the last place: glibc states
#: at most 2 ulp for these functions on x86-64 (1 ulp = 2u relative at most).
LIBM_ULPS = 2.0
#: The a-priori bound is taken at sample points of the certified set; between them, and for the
#: neglected second-order terms, it is multiplied by this factor.
SAFETY = 2.0
_EXACT_OPS = {
    getattr(ca, f"OP_{name}")
    for name in (
        "NEG", "FABS", "ASSIGN", "LT", "LE", "EQ", "NE", "NOT", "AND", "OR", "FMIN", "FMAX",
        "FLOOR", "CEIL", "IF_ELSE_ZERO", "SIGN", "COPYSIGN", "TWICE",
    )
    if hasattr(ca, f"OP_{name}")
}  # fmt: skip
_ROUNDED_OPS = {ca.OP_ADD, ca.OP_SUB, ca.OP_MUL, ca.OP_DIV, ca.OP_SQ, ca.OP_SQRT, ca.OP_INV}


def rounding_error_bound(
    f: ca.Function, *, out: int = 0, unit: float = UNIT_ROUNDOFF, absolute: dict[int, object] | None = None
) -> ca.Function:
    """First-order bound of the absolute rounding error of output ``out`` of the SX Function ``f``
    when it is evaluated as written in a floating-point type of unit roundoff ``unit``.

    Every operation of f's algorithm (the operations the generated C performs, in its order) gets
    a relative error δ_k: |δ_k| ≤ u for + - * / and sqrt (correctly rounded), ≤ 2 :data:`LIBM_ULPS` u
    for a libm call, 0 for the exact ones (comparisons, min/max, |.|, negation, selections); every
    constant not exactly representable and every input entry is rounded (≤ u), except the inputs
    in ``absolute``: input i there carries an absolute error of at most ``absolute[i]`` (a vector;
    e.g. the drift of a tube state integrated in float). The returned Function of f's inputs gives

        Σ_k |∂y/∂δ_k| u_k  (+ Σ_j |∂y/∂z_j| Δz_j),

    the first-order term of the error of y (forward error analysis; reverse-mode AD gives every
    ∂y/∂δ_k at once). A branch not taken contributes 0; a comparison that flips under the error
    (a piece boundary of t) is outside a first-order bound.
    """
    if not f.is_a("SXFunction"):
        raise ValueError(f"{f.name()} is not an SX Function")
    absolute = absolute or {}
    ins = [ca.SX.sym(f.name_in(i), f.sparsity_in(i)) for i in range(f.n_in())]
    y = ca.SX.zeros(f.sparsity_out(out))
    rel, rel_w, add, add_w = [], [], [], []
    libm_w = 2.0 * LIBM_ULPS * unit

    def rounded(v, w):
        d = ca.SX.sym(f"d{len(rel)}")
        rel.append(d)
        rel_w.append(w)
        return v * (1 + d)

    read: dict[tuple[int, int], ca.SX] = {}
    slot: dict[int, ca.SX] = {}
    for k in range(f.n_instructions()):
        op = f.instruction_id(k)
        i_in, i_out = f.instruction_input(k), f.instruction_output(k)
        if op == ca.OP_OUTPUT:
            if i_out[0] == out:
                y[i_out[1]] = slot[i_in[0]]
            continue
        if op == ca.OP_INPUT:
            key = (i_in[0], i_in[1])
            if key not in read:
                v = ins[i_in[0]].nz[i_in[1]]
                if i_in[0] in absolute:
                    e = ca.SX.sym(f"z{len(add)}")
                    add.append(e)
                    add_w.append(float(np.asarray(absolute[i_in[0]], dtype=float).ravel()[i_in[1]]))
                    read[key] = v + e
                else:
                    read[key] = rounded(v, unit)
            v = read[key]
        elif op == ca.OP_CONST:
            c = f.instruction_constant(k)
            exact = not np.isfinite(c) or abs(c) > _FLT_MAX or float(np.float32(c)) == c
            v = ca.SX(c) if exact else rounded(ca.SX(c), unit)
        else:
            args = [slot[j] for j in i_in]
            v = ca.SX.unary(op, args[0]) if len(args) == 1 else ca.SX.binary(op, *args)
            if op not in _EXACT_OPS:
                v = rounded(v, unit if op in _ROUNDED_OPS else libm_w)
        slot[i_out[0]] = v
    d = ca.vertcat(*rel, *add)
    w = ca.DM(rel_w + add_w)
    if d.numel():
        jac = ca.substitute(ca.jacobian(y, d), d, ca.DM.zeros(d.shape))
        bound = ca.mtimes(ca.fabs(jac), w)
    else:
        bound = ca.SX.zeros(y.numel())
    names = [f.name_in(i) for i in range(f.n_in())]
    return ca.Function(f"{f.name()}_rounding", ins, [bound], names, ["bound"])


def c_controller(code: GeneratedCode):
    """``stt_control`` of the compiled library as ``f(ts, xs, zs) -> (u, e)`` on arrays of points
    (rows), in the code's precision (ctypes; the library's arrays are float or double)."""
    lib = ctypes.CDLL(str(Path(code.library).resolve()))
    real = ctypes.c_float if code.precision == "single" else ctypes.c_double
    dtype = np.float32 if code.precision == "single" else np.float64
    ptr = ctypes.POINTER(real)
    lib.stt_control.argtypes = [real, ptr, ptr, ptr, ptr]
    lib.stt_control.restype = ctypes.c_int

    def control(ts, xs, zs):
        ts = np.asarray(ts, dtype=dtype)
        xs = np.ascontiguousarray(xs, dtype=dtype)
        n = xs.shape[1]
        zs = np.ascontiguousarray(zs, dtype=dtype).reshape(ts.size, -1)
        if zs.shape[1] == 0:
            zs = np.zeros((ts.size, 1), dtype=dtype)
        u, e = np.zeros((ts.size, n), dtype=dtype), np.zeros((ts.size, n), dtype=dtype)
        for k in range(ts.size):
            lib.stt_control(
                real(ts[k]), xs[k].ctypes.data_as(ptr), zs[k].ctypes.data_as(ptr),
                u[k].ctypes.data_as(ptr), e[k].ctypes.data_as(ptr),
            )  # fmt: skip
        return u.astype(float), e.astype(float)

    return control


def run_trace(code: GeneratedCode) -> tuple[int, dict, dict[str, np.ndarray]]:
    """Run the closed-loop program with ``--trace``: (exit code, JSON report, per-tick arrays
    ``t`` (N,), ``x``, ``u``, ``e`` (N, n) and ``z`` (N, nz), z as each tick used it)."""
    r = subprocess.run([str(code.program), "--trace"], capture_output=True, text=True, check=False)
    lines = r.stdout.strip().splitlines()
    report = json.loads(lines[-1])
    data = np.array([[float(v) for v in line.split()] for line in lines[:-1]])
    n = len(report["final_state"])
    cols = {"t": data[:, 1], "x": data[:, 2 : 2 + n], "u": data[:, 2 + n : 2 + 2 * n]}
    cols["e"] = data[:, 2 + 2 * n : 2 + 3 * n]
    cols["z"] = data[:, 2 + 3 * n :]
    return r.returncode, report, cols


def compare_precisions(single: dict[str, np.ndarray], double: dict[str, np.ndarray]) -> dict:
    """Largest differences between the float and the double closed loop, tick by tick (two
    :func:`run_trace` traces of the same task, plant and tick): per dimension and overall."""

    def worst(key):
        a, b = single[key], double[key]
        if a.shape[1] == 0:
            return [], 0.0
        d = np.abs(a - b).max(axis=0)
        return d.tolist(), float(d.max())

    out = {}
    for key in ("u", "e", "x", "z"):
        per, top = worst(key)
        out[f"max_abs_d{key}"], out[f"max_abs_d{key}_per_dim"] = top, per
    out["max_abs_u"] = float(np.abs(double["u"]).max())
    return out


def _set_points(syn: Synthesis, e_bar, count: int, rng) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Random points of the certified set: t in [0, t_end], |e_i| <= ē_i on the tube (z on its
    trajectory)."""
    t_end = syn.spec.t_end
    ts = np.sort(rng.uniform(0.0, t_end, count))
    zs = syn.tube.integrate_z(np.concatenate([[0.0], ts]))[1:] if syn.tube.nz else np.zeros((count, 0))
    lo, up = (np.asarray(a.full()).T for a in syn.tube.bounds.map(count)(ts[None, :], zs.T))
    e = rng.uniform(-1.0, 1.0, lo.shape) * np.asarray(e_bar, dtype=float)[None, :]
    return ts, 0.5 * (lo + up) + 0.5 * (up - lo) * e, zs


def _input_gain(syn: Synthesis, du: np.ndarray) -> float:
    """Largest disturbance an input error |Δu_j| <= du_j makes, sup_i |Σ_j g_ij Δu_j| over the
    tube (the model's stated bounds of g over boxes of the tube's cells, |e| <= 1)."""
    system = syn.system or system_for(syn.spec)
    kin = kinematics(syn.tube, syn.spec.t_end)
    lo, hi = kin.c_min - kin.r_max, kin.c_max + kin.r_max
    mb = system.input_bounds(lo, hi)  # Δu is in the applied input, whatever the input map
    if mb is None:
        return float("nan")
    g_abs = np.maximum(np.abs(mb.g_diag_lo), np.abs(mb.g_diag_hi))
    d = g_abs * du[None, :] + np.einsum("...ij,j->...i", mb.g_off, du)
    return float(np.max(d))


def float_error_report(
    syn: Synthesis,
    single: GeneratedCode,
    single_trace: dict[str, np.ndarray],
    double_trace: dict[str, np.ndarray],
    *,
    samples: int = 4000,
    seed: int = 0,
) -> dict:
    """The float controller's error in u, bounded, and what it does to the held-loop certificate.

    Δu is u_float(t, x, z_float) - u_double(t, x, z_double): the applied input's error against the
    double controller that the certificate is for, so x' = f + g (u + Δu) + w and g Δu adds to the
    lumped disturbance D of :mod:`stt_sym.verify.sampled`. Its bound is :data:`SAFETY` times the
    largest a-priori first-order bound (:func:`rounding_error_bound`, the tube state's measured
    float drift included) over the float run's ticks and ``samples`` random points of the certified
    set; the measured |Δu| at the same points is reported beside it and must lie below. The
    certificate is then decided again with w̄ + sup|g Δu| (:func:`_input_gain`): covered, or short
    by how much (the largest w̄ it certifies, :func:`stt_sym.synthesis.law_design.largest_disturbance`).
    """
    syn_f = for_precision(syn, "single")
    ref = reference_functions(syn)[f"{_PREFIX}controller"]
    dz = np.abs(single_trace["z"] - double_trace["z"]).max(axis=0) if syn.tube.nz else np.zeros(0)
    bound_fn = rounding_error_bound(
        reference_functions(syn_f)[f"{_PREFIX}controller"], absolute={2: dz} if syn.tube.nz else None
    )
    sc = syn.sampled
    rng = np.random.default_rng(seed)
    e_bar = np.asarray(sc.e_bar, dtype=float) if sc is not None and sc.certified else np.full(syn.spec.n, 0.5)
    ts_s, xs_s, zs_s = _set_points(syn, e_bar, samples, rng)
    ts_r, xs_r, zs_r = single_trace["t"], single_trace["x"], double_trace["z"]

    def on(f, ts, xs, zs):
        n = ts.size
        return np.asarray(f.map(n)(ts[None, :], xs.T, zs.T)).T

    args = ref.mx_in()
    ref_u = ca.Function("u", args, [ref(*args)[0]])
    du_run = np.abs(single_trace["u"] - on(ref_u, ts_r, xs_r, zs_r)).max(axis=0)
    u_c, _ = c_controller(single)(ts_s, xs_s, zs_s)
    du_set = np.abs(u_c - on(ref_u, ts_s, xs_s, zs_s)).max(axis=0)
    b_run = on(bound_fn, ts_r, xs_r, zs_r).max(axis=0)
    b_set = on(bound_fn, ts_s, xs_s, zs_s).max(axis=0)
    du_bound = SAFETY * np.maximum(b_run, b_set)
    measured = np.maximum(du_run, du_set)
    out = {
        "method": (
            f"{SAFETY:g} x first-order rounding bound (u = 2^-24, libm {LIBM_ULPS:g} ulp, tube-state "
            f"drift measured) at {ts_r.size} ticks of the float run and {samples} points of the certified set"
        ),
        "du_bound": du_bound.tolist(),
        "du_measured": measured.tolist(),
        "du_measured_run": du_run.tolist(),
        "bound_holds": bool(np.all(measured <= du_bound)),
        "z_drift": dz.tolist(),
    }
    if sc is None or not sc.certified:
        out["certificate"] = {"status": "no certified held-loop design to compare with"}
        return out
    w_float = _input_gain(syn, du_bound)
    system = syn.system or system_for(syn.spec)
    cert = certify_sampled(syn.tube, system, sc.period, sc.w_max + w_float, sc.law)
    c = {
        "w_max": sc.w_max,
        "w_float": w_float,
        "w_with_float": sc.w_max + w_float,
        "status": cert.status,
        "covered": cert.certified,
        "reason": cert.reason,
    }
    if cert.certified:
        c["e_bar"] = list(cert.e_bar)
        c["e_bar_double"] = list(sc.e_bar)
    else:
        best = largest_disturbance(syn.tube, system, sc.period, sc.law, w_hi=sc.w_max + w_float)
        c["largest_certified_w"] = best.value
        c["shortfall_w"] = sc.w_max + w_float - best.value
    out["certificate"] = c
    return out


def single_precision_study(syn: Synthesis, single: GeneratedCode) -> dict:
    """The compiled single-precision code against the double code of the same design (built in a
    temporary folder): ``closed_loop`` (the float run's report), ``vs_double``
    (:func:`compare_precisions`) and ``error`` (:func:`float_error_report`)."""
    _rc, report, trace_s = run_trace(single)
    with tempfile.TemporaryDirectory() as d:
        double = compile_code(generate(syn, d, step=single.step, precision="double"))
        _rc_d, report_d, trace_d = run_trace(double)
    return {
        "closed_loop": report,
        "closed_loop_double": report_d,
        "vs_double": compare_precisions(trace_s, trace_d),
        "error": float_error_report(syn, single, trace_s, trace_d),
    }
