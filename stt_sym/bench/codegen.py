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
"""

from __future__ import annotations

import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from stt_sym import builtin_spec_path, load_spec, synthesize
from stt_sym.export import codegen
from stt_sym.task import geometry as geo

_BENCH_C = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <time.h>
#include "stt_api.h"

int main(void) {
  stt_real x[STT_NX] = %(x)s, z[STT_NZ_ALLOC] = %(z)s, u[STT_NX], acc = %(zero)s, t;
  struct timespec a, b;
  long i, n = 1000000L;
  int rep;
  for (rep = 0; rep < %(loops)d; ++rep) {
    clock_gettime(CLOCK_THREAD_CPUTIME_ID, &a);
    for (i = 0; i < n; ++i) {
      t = %(t)s + %(dt)s * (stt_real)(i & 1023);
      stt_control(t, x, z, u, NULL);
      acc += u[0];
    }
    clock_gettime(CLOCK_THREAD_CPUTIME_ID, &b);
    printf("%%.3f\n", ((double)(b.tv_sec - a.tv_sec) * 1e9 + (double)(b.tv_nsec - a.tv_nsec)) / (double)n);
  }
  printf("# %%g\n", (double)acc);
  return 0;
}
"""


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


def c_call_times(
    syn, t: float, x: np.ndarray, z: np.ndarray, loops: int = 9, precision: str = "double"
) -> np.ndarray:
    """Nanoseconds per ``stt_control`` call in each of ``loops`` compiled 10⁶-call loops."""
    real = codegen._Real(precision == "single")
    with tempfile.TemporaryDirectory() as d:
        code = codegen.compile_code(codegen.generate(syn, d, precision=precision))
        src = _BENCH_C % {
            "x": codegen._c_array(x, real),
            "z": codegen._c_array(z if z.size else [0.0], real),
            "zero": real.lit(0.0),
            "t": real.lit(t),
            # t moves by a few units in the last place, so the compiler cannot hoist the call.
            "dt": real.lit(2e-6 if real.single else 1e-9),
            "loops": loops,
        }
        Path(d, "bench.c").write_text(src)
        subprocess.run(
            ["cc", *code.cflags, "bench.c", *code.sources, "-o", "bench", "-lm"],
            cwd=d,
            check=True,
        )
        out = subprocess.run([str(Path(d, "bench"))], capture_output=True, text=True, check=True).stdout
    return np.array([float(v) for v in out.split() if not v.startswith("#")][:loops])


def c_call_ns(syn, t: float, x: np.ndarray, z: np.ndarray) -> float:
    """Median nanoseconds per ``stt_control`` call over 9 compiled 10⁶-call loops."""
    return float(np.median(c_call_times(syn, t, x, z)))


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
        times = c_call_times(syn, t, x, z)
        f = syn.controller.function
        ns_py = 1e9 * _median_call(lambda f=f, x=x, z=z: f(t, x, z))
        size = code_size(syn)
        ns = float(np.median(times))
        print(
            f"  {name:<20s} {syn.controller.law:<11s} C {ns:7.1f} ns (fastest loop {times.min():6.1f})   "
            f"CasADi from Python {ns_py / 1e3:6.2f} us ({ns_py / ns:5.0f}x C)   "
            f"sttgen.o text {size['text'] / 1024:5.1f} KB"
        )
        times_f = c_call_times(syn, t, x, z, precision="single")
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


if __name__ == "__main__":
    main()
