"""The CasADi Functions the export writes to C, and what one call of each costs.

:func:`reference_functions` are the tube's and the law's own expressions (the ones simulated,
certified and differentiated); :func:`export_functions` are what is written to C: for a tube with
pieces the controller and the tick evaluate only the piece of t (:data:`PIECES_GAIN`), otherwise
the reference as it is. :func:`operation_counts` and :class:`CallCost` count one call's
operations (the header's cost account, :mod:`stt_sym.export.templates`). :func:`for_precision`
is the synthesis as it is exported in a precision, and :func:`simulate_fixed_step` runs the C
program's closed loop with these Functions in Python.
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from dataclasses import dataclass

import casadi as ca
import numpy as np

from stt_sym.errors import SpecError
from stt_sym.synthesis.pipeline import Synthesis
from stt_sym.task.disturbances import disturbance_for
from stt_sym.tubes.base import Pieces, Piecewise, piecewise_function

PRECISIONS = ("double", "single")
#: e is saturated at ±e_max < 1 so that u stays finite; 1 - 1e-9 (the default) is 1.0f in float,
#: so the single-precision law saturates at the largest float below 1 instead.
E_MAX_SINGLE = 1.0 - 2.0**-24
_PREFIX = "sttgen_"


def _fn(name, ins, outs, names_in, names_out) -> ca.Function:
    # Common-subexpression elimination before code generation (measured: ~5 % fewer ns per call).
    return ca.Function(name, ins, outs, names_in, names_out, {"cse": True})


def _plant_step(syn: Synthesis) -> ca.Function:
    """The simulator's sampled-data plant step (same Function, so C and Python match exactly)."""
    spec = syn.spec
    system = syn.system
    step = system.step_function(disturbance_for(spec.disturbance, spec.n, spec=spec).expr)
    return plant_step_function(step, spec.n, spec.n)


def plant_step_function(step: ca.Function, n: int, m: int) -> ca.Function:
    """``plant_step(t, x, u, h)``: the held-input step ``step`` of a model with n states and m
    inputs, under the exported name."""
    t, x, u, h = (ca.SX.sym(k, d) for k, d in (("t", 1), ("x", n), ("u", m), ("h", 1)))
    return _fn(f"{_PREFIX}plant_step", [t, x, u, h], [step(t, x, u, h)], ["t", "x", "u", "h"], ["x_next"])


def reference_functions(syn: Synthesis) -> dict[str, ca.Function]:
    """The exported Functions written directly as the tube's own expressions, by their C name.

    These are the expressions that are simulated, certified and differentiated; the Functions
    that :func:`export_functions` writes to C evaluate them piece by piece in time and must give
    the same numbers (the tests compare the two at many points, to 1e-15 relative).
    """
    ctrl, tube = syn.controller, syn.tube
    fns = [*law_functions(tube, *ctrl.symbols), _plant_step(syn), _clearance(syn)]
    return {f.name(): f for f in fns}


def law_functions(tube, t, x, z, u, e, viol, lo, up) -> list[ca.Function]:
    """The law's and the tube's exported Functions from the law's symbols (t, x, z), its
    expressions (u, e, violation) and the tube's bounds (lo, up): ``controller``, ``tube``,
    ``tube_rhs``, ``step`` (u, e, violation and z advanced by h) and ``jacobians`` (∂u/∂x, du/dt
    along the tube's state, dγ/dt) — for a plant's law and a robot's composed law alike."""
    h = ca.SX.sym("h")
    z_next = tube.stepper(t, z, h)
    dgamma = tube.derivatives(t, z)[1]
    du_dt = ca.jacobian(u, t) + (ca.jtimes(u, z, tube.rhs_expr(t, z)) if tube.nz else 0)
    return [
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
    ]


def clearance_function(unsafe, n: int, k: int | None = None) -> ca.Function:
    """``clearance(t, x)``: the signed distance of x (n entries; the obstacles over its first
    ``k``, default all) to the nearest obstacle at time t (the task's one obstacle model,
    :meth:`stt_sym.task.obstacles.Obstacle.distance_expr`; 1e300 without any)."""
    t, x = ca.SX.sym("t"), ca.SX.sym("x", n)
    dist = ca.SX(1e300)
    for u in unsafe:
        dist = ca.fmin(dist, u.distance_expr(x if k is None else x[:k], t))
    return _fn(f"{_PREFIX}clearance", [t, x], [dist], ["t", "x"], ["clearance"])


def _clearance(syn: Synthesis) -> ca.Function:
    return clearance_function(syn.spec.unsafe, syn.spec.n)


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
    return _piecewise_law(syn.controller, syn.tube.n, pieces)


def _piecewise_law(ctrl, n: int, pieces) -> dict[str, Piecewise]:
    """The controller, tube, tick and Jacobians of a static tube's law ``ctrl`` (any object with
    ``law_on``: an STT controller, a robot's) on state dimension n, one form per piece."""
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


def simulate_fixed_step(syn: Synthesis, step: float, functions: dict[str, ca.Function] | None = None):
    """The C program's closed loop, run in Python with the same Functions and fixed-step scheme.

    Returns the final state and the (N, n) arrays of x and e, for parity with ``stt_closed_loop``.
    """
    fns = functions or {k[len(_PREFIX) :]: f for k, f in export_functions(syn).items()}
    spec = syn.spec
    n_steps = round(spec.t_end / step)  # the run: horizon × t_c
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
