"""C export: strict compilation, parity with the Python Functions, the standalone closed loop."""

from __future__ import annotations

import dataclasses
import shutil

import casadi as ca
import numpy as np
import pytest

from stt_sym import STTController, synthesize
from stt_sym.export import codegen
from stt_sym.tubes.optimal import OptimalTube

pytestmark = pytest.mark.skipif(
    shutil.which("cc") is None and shutil.which("gcc") is None, reason="no C compiler"
)


@pytest.fixture(
    scope="module", params=[("smooth", "guarded"), ("closed-form", None)], ids=["smooth", "closed"]
)
def built(request, tmp_path_factory, paper_spec, safe_plan):
    kind, mode = request.param
    syn = synthesize(paper_spec, kind=kind, mode=mode, plan=safe_plan, check=False)
    code = codegen.compile_code(codegen.generate(syn, tmp_path_factory.mktemp(kind), step=0.01))
    return syn, code


def _points(syn, n=10_000, seed=0):
    """t in [0, 1.1 t_c]; z on the tube; x inside (|e| < 1) and outside (up to |e| = 3) the tube."""
    rng = np.random.default_rng(seed)
    ts = np.sort(rng.uniform(0, 1.1 * syn.spec.t_c, n))
    zs = syn.tube.integrate_z(np.concatenate([[0.0], ts]))[1:]
    lo, up = (np.asarray(a.full()).T for a in syn.tube.bounds.map(n)(ts[None, :], zs.T))
    e = rng.uniform(-3, 3, size=lo.shape)
    xs = 0.5 * (lo + up) + 0.5 * (up - lo) * e
    return ts, xs, zs


def _rel_err(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float((np.abs(a - b) / np.maximum(np.abs(b), 1e-300)).max(initial=0.0)) if a.size else 0.0


def test_compiles_with_strict_flags(built):
    _, code = built
    assert code.library.exists() and code.program.exists()
    assert all(set(codegen.CFLAGS) <= set(cmd) for cmd in code.compile_commands)


def test_parity_with_python_on_ten_thousand_points(built):
    syn, code = built
    ext = codegen.load_library(code.library)
    py = codegen.export_functions(syn)
    ts, xs, zs = _points(syn)
    n = ts.size
    for name, args in (
        ("controller", (ts[None, :], xs.T, zs.T)),
        ("tube", (ts[None, :], zs.T)),
        ("step", (ts[None, :], xs.T, zs.T, np.full((1, n), 0.01))),
        ("jacobians", (ts[None, :], xs.T, zs.T)),
    ):
        out_c = ext[name].map(n)(*args)
        out_py = py[f"sttgen_{name}"].map(n)(*args)
        for a, b in zip(out_c, out_py):
            a, b = np.asarray(a), np.asarray(b)
            assert np.all(np.isfinite(a)) and np.all(np.isfinite(b))
            # Same expression graph, same libm: agreement to rounding of the operation order.
            assert _rel_err(a, b) <= 1e-12, name


def test_standalone_closed_loop_meets_the_task_and_matches_python(built):
    syn, code = built
    rc, report = codegen.run_closed_loop(code)
    assert rc == 0 and report["satisfied"] and report["inside_tube"] and not report["collided"]
    x_py, _, _ = codegen.simulate_fixed_step(syn, code.step)
    assert np.abs(np.array(report["final_state"]) - x_py).max() <= 1e-6
    assert np.allclose(report["final_state"][:2], syn.spec.target.center[:2], atol=0.25)


def test_headers_document_the_api(built):
    _, code = built
    header = (code.out_dir / "stt_api.h").read_text()
    for name in (
        "stt_control",
        "stt_tick",
        "stt_tube",
        "stt_tube_rhs",
        "stt_jacobians",
        "stt_plant_step",
        "STT_NX",
        "STT_NZ",
    ):
        assert name in header
    assert "#include <casadi" not in (code.out_dir / "sttgen.c").read_text()


def test_compiled_controller_never_returns_nan(built):
    syn, code = built
    ext = codegen.load_library(code.library)
    z = syn.tube.z0
    for t in (0.0, syn.spec.t_c, 1e9, float("nan")):
        for x in ([float("nan"), 0.2, 0.0], [float("inf"), -float("inf"), 0.0], [1e300, 0.2, 0.0]):
            u, _e, v = ext["controller"](t, x, z)
            assert np.all(np.isfinite(np.asarray(u))) and float(v) == 1.0


def test_c_tick_keeps_the_tube_state_on_a_non_finite_time(built):
    import ctypes

    syn, code = built
    lib = ctypes.CDLL(str(code.library))
    arr = ctypes.c_double * 3
    nz = max(syn.tube.nz, 1)
    z = (ctypes.c_double * nz)(*(list(syn.tube.z0) or [0.0]))
    x, u = arr(0.25, 0.25, 0.0), arr()
    lib.stt_tick.argtypes = [
        ctypes.c_double,
        ctypes.c_void_p,
        ctypes.c_void_p,
        ctypes.c_double,
        ctypes.c_void_p,
        ctypes.c_void_p,
    ]
    lib.stt_tick(float("nan"), x, z, 0.01, u, None)
    assert list(z)[: syn.tube.nz] == list(syn.tube.z0) and all(np.isfinite(list(u)))
    lib.stt_tick(0.0, x, z, 0.01, u, None)
    expected = np.asarray(syn.tube.stepper(0.0, syn.tube.z0, 0.01)).ravel()
    assert np.allclose(list(z)[: syn.tube.nz], expected, rtol=1e-14, atol=0)


# --- the exported Functions: piece by piece, the same numbers as the tube's own expressions -----

_CASES = {
    "closed": {"kind": "closed-form"},
    "smooth": {"kind": "smooth", "mode": "guarded"},
    "circumvent": {"kind": "circumvent"},
    "optimal": {"kind": "optimal"},
    "optimal-ff": {"kind": "optimal", "period": 0.1},  # the feedforward law of the 0.1 s design
}


@pytest.fixture(scope="module", params=list(_CASES))
def case(request, paper_spec, safe_plan):
    syn = synthesize(paper_spec, plan=safe_plan, check=False, **_CASES[request.param])
    if request.param == "optimal-ff":
        assert syn.controller.law == "feedforward"
    return syn


def _dense_times(syn):
    """A dense grid over [-0.1 t_c, 1.2 t_c], every break with its neighbours, and the extremes."""
    t_c = syn.spec.t_c
    ts = [np.linspace(-0.1 * t_c, 1.2 * t_c, 6001), [0.0, -0.0, t_c, syn.tube.t_rest]]
    pieces = syn.tube.pieces()
    feats = np.concatenate([syn.tube.feature_times(), [] if pieces is None else pieces.breaks])
    for b in feats:
        ts.append([np.nextafter(b, -np.inf), b, np.nextafter(b, np.inf), b - 1e-9, b + 1e-9])
    ts.append([-np.inf, -1e300, -1.0, 1e300, np.inf, np.nan])
    return np.concatenate([np.asarray(a, dtype=float) for a in ts])


def _states(syn, ts, rng):
    """z on the tube's trajectory (z0 outside [0, 1.2 t_c]) and x inside the tube, near its edge
    (|e| up to 1 - 1e-9) and outside it."""
    finite = np.isfinite(ts) & (ts >= 0) & (ts <= 1.2 * syn.spec.t_c)
    zs = np.tile(syn.tube.z0, (ts.size, 1))
    if syn.tube.nz:
        grid, where = np.unique(ts[finite], return_inverse=True)
        grid = grid + 0.0  # -0.0 is 0.0
        zz = syn.tube.integrate_z(grid if grid[0] == 0.0 else np.concatenate([[0.0], grid]))
        zs[finite] = zz[-grid.size :][where]
    lo, up = (np.asarray(a.full()).T for a in syn.tube.bounds.map(ts.size)(ts[None, :], zs.T))
    lo, up = np.where(np.isfinite(lo), lo, 0.0), np.where(np.isfinite(up), up, 1.0)
    edge = 1.0 - 10.0 ** -rng.integers(1, 10, size=lo.shape)
    near = edge * rng.choice([-1, 1], lo.shape)
    e = np.where(rng.random(lo.shape) < 0.5, rng.uniform(-1.5, 1.5, lo.shape), near)
    return 0.5 * (lo + up) + 0.5 * (up - lo) * e, zs


def test_exported_functions_match_the_tube_expressions_to_1e_15(case):
    syn = case
    ex, ref = codegen.export_functions(syn), codegen.reference_functions(syn)
    assert set(ex) == set(ref)
    ts = _dense_times(syn)
    xs, zs = _states(syn, ts, np.random.default_rng(1))
    n = ts.size
    args = {
        "controller": (ts[None, :], xs.T, zs.T),
        "step": (ts[None, :], xs.T, zs.T, np.full((1, n), 0.01)),
        "tube": (ts[None, :], zs.T),
        "tube_rhs": (ts[None, :], zs.T),
        "jacobians": (ts[None, :], xs.T, zs.T),
    }
    for name, a in args.items():
        outs_ex = ex[f"sttgen_{name}"].map(n)(*a)
        outs_ref = ref[f"sttgen_{name}"].map(n)(*a)
        outs_ex = outs_ex if isinstance(outs_ex, tuple | list) else [outs_ex]
        outs_ref = outs_ref if isinstance(outs_ref, tuple | list) else [outs_ref]
        for k, (got, want) in enumerate(zip(outs_ex, outs_ref)):
            got, want = np.asarray(got, float), np.asarray(want, float)
            ok = np.isfinite(want)
            assert np.all(np.isfinite(got[ok])), (name, k)
            err = np.abs(got[ok] - want[ok])
            assert np.all(err <= 1e-15 * np.abs(want[ok])), (name, k, float(err.max(initial=0)))
    u, _e, viol = (np.asarray(v, float) for v in ex["sttgen_controller"].map(n)(*args["controller"]))
    assert np.all(np.isfinite(u)) and set(np.unique(viol)) <= {0.0, 1.0}


def test_pieces_are_what_the_export_uses(case):
    # Piecewise where the pieces skip most of the work (the spline tube: one segment of many), and
    # the reference expression where they would not (the closed-form tube, whose costliest piece
    # needs 121 of the reference's 140 operations): the controller is then an MX Function that
    # looks up the piece of t, else the reference SX expression.
    syn = case
    pieces = syn.tube.pieces()
    f = codegen.export_functions(syn)["sttgen_controller"]
    assert (pieces is not None) == (syn.tube.kind in ("closed-form", "optimal"))
    assert f.is_a("MXFunction") == (syn.tube.kind == "optimal")
    if pieces is not None:
        assert pieces.count == pieces.breaks.size + 1 and np.all(np.diff(pieces.breaks) > 0)


def test_optimal_first_segment_with_a_zero_cubic_coefficient_matches_down_to_minus_infinity(
    safe_plan, paper_spec
):
    # A first segment whose cubic coefficient is exactly 0 (set here; a solved centre rarely has
    # one): the tube's expression folds u * 0 away, where the export's table form computes it. The
    # tube is held at Γ(0) for t < 0 (one piece of zero slopes at τ = 0), so no form ever sees
    # u = -inf (-inf * 0 = NaN), and the one table form serves every piece.
    syn = synthesize(paper_spec, kind="optimal", plan=safe_plan, check=False)
    tube = OptimalTube(safe_plan, syn.tube.centre)
    coef = tube._local_coefficients.copy()
    coef[0, 3] = 0.0
    tube.__dict__["_local_coefficients"] = coef  # before any expression is built
    pieces = tube.pieces()
    assert len(pieces.forms) == 1 and pieces.breaks[0] == 0.0 and pieces.hold[0] == 0.0
    syn = dataclasses.replace(syn, tube=tube, controller=STTController(tube, kappa=1.0))
    ex, ref = codegen.export_functions(syn), codegen.reference_functions(syn)
    for t in (-np.inf, -1e300, -1.0, 0.0, 1.0, 1.25, paper_spec.t_c, np.inf, np.nan):
        for name in ("tube", "controller", "jacobians"):
            x = [] if name == "tube" else [[0.3, 0.3, 0.0]]
            got = ex[f"sttgen_{name}"](t, *x, [])
            want = ref[f"sttgen_{name}"](t, *x, [])
            for g, w in zip(got, want):
                assert np.array_equal(np.asarray(g), np.asarray(w), equal_nan=True), (name, t)


def test_operation_counts_count_each_distinct_operation_once():
    x, y = ca.SX.sym("x"), ca.SX.sym("y")
    f = ca.Function("f", [x, y], [ca.tanh(x * y) + ca.tanh(x * y) + 3.0, ca.log(x) / y])
    assert codegen.operation_counts(f) == {"ops": 4, "tanh": 1, "log": 1}  # *, +, +, /


@pytest.fixture(scope="module", params=["optimal", "optimal-ff", "closed", "smooth"])
def compiled(request, tmp_path_factory, paper_spec, safe_plan):
    syn = synthesize(paper_spec, plan=safe_plan, check=False, **_CASES[request.param])
    code = codegen.compile_code(codegen.generate(syn, tmp_path_factory.mktemp(request.param)))
    return request.param, syn, code


def test_compiled_controller_is_finite_for_every_time_and_state(compiled):
    _, syn, code = compiled
    ext = codegen.load_library(code.library)
    z = syn.tube.z0
    inf, nan = float("inf"), float("nan")
    for t in (-inf, -1.0, 0.0, syn.spec.t_c, 1e300, inf, nan):
        lo, up = (np.asarray(a, float).ravel() for a in syn.tube.bounds(t, z))
        centre = np.where(np.isfinite(lo + up), 0.5 * (lo + up), 0.0)
        for x in (centre, [nan, 0.2, 0.0], [inf, -inf, 0.0], [1e300, -1e300, 1e-300], [0.0, 0.0, 0.0]):
            u, _e, v = ext["controller"](t, x, z)
            assert np.all(np.isfinite(np.asarray(u))) and float(v) in (0.0, 1.0), (t, x)


def test_header_states_the_operations_of_one_call(compiled):
    _, syn, code = compiled
    header = (code.out_dir / "stt_api.h").read_text()
    source = (code.out_dir / "sttgen.c").read_text()
    _, costs = codegen._exports(syn)
    cost = costs["sttgen_controller"]
    assert "Cost of one call" in header and "Cost of one call" in source
    if cost.lookup is None:
        n = sum(codegen.operation_counts(codegen.reference_functions(syn)["sttgen_controller"]).values())
        assert f"stt_control: {n} operations" in header
    else:
        assert "to find the piece of t" in header
        for form in cost.forms:
            assert f"{sum(form.values())} operations" in header


def test_optimal_controller_machine_code_is_at_most_32_kb(compiled):
    name, _, code = compiled
    if not name.startswith("optimal"):
        pytest.skip("the size bound is the minimum-effort tube's")
    sizes = codegen.object_sizes(code)
    assert 0 < sizes["text"] <= 32 * 1024, sizes
