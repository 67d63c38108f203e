"""C export: strict compilation, parity with the Python Functions, the standalone closed loop."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from stt_sym import synthesize
from stt_sym.export import codegen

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
