"""Benchmark of one controller call: generated C, CasADi from Python, plain NumPy.

    python -m stt_sym.bench.codegen

Measured in one run on the paper's case study at a time when a detour is active (t = 30 s, the
tube bent in x2 over U2/U3). The C figure is a 10⁶-call loop in a compiled program; Python figures
are medians over repeated calls.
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
  double x[STT_NX] = %(x)s, z[STT_NZ_ALLOC] = %(z)s, u[STT_NX], acc = 0.0, t;
  struct timespec a, b;
  long i, n = 1000000L;
  int rep;
  double best = 1e300;
  for (rep = 0; rep < 5; ++rep) {
    clock_gettime(CLOCK_MONOTONIC, &a);
    for (i = 0; i < n; ++i) {
      t = %(t)r + 1e-9 * (double)(i & 1023);
      stt_control(t, x, z, u, NULL);
      acc += u[0];
    }
    clock_gettime(CLOCK_MONOTONIC, &b);
    {
      double ns = ((double)(b.tv_sec - a.tv_sec) * 1e9 + (double)(b.tv_nsec - a.tv_nsec)) / (double)n;
      if (ns < best) best = ns;
    }
  }
  printf("%%.3f %%g\n", best, acc);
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


def c_call_ns(syn, t: float, x: np.ndarray, z: np.ndarray) -> float:
    """Nanoseconds per ``stt_control`` call in a compiled 10⁶-call loop (best of 5 loops)."""
    with tempfile.TemporaryDirectory() as d:
        codegen.compile_code(codegen.generate(syn, d))
        src = _BENCH_C % {"x": codegen._c_array(x), "z": codegen._c_array(z) if z.size else "{0.0}", "t": t}
        Path(d, "bench.c").write_text(src)
        subprocess.run(
            ["cc", *codegen.CFLAGS, "bench.c", "stt_api.c", "sttgen.c", "-o", "bench", "-lm"],
            cwd=d,
            check=True,
        )
        out = subprocess.run([str(Path(d, "bench"))], capture_output=True, text=True, check=True).stdout
    return float(out.split()[0])


def _median_call(fn, repeat=20000) -> float:
    ts = []
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(repeat // 5):
            fn()
        ts.append((time.perf_counter() - t0) / (repeat // 5))
    return float(np.median(ts))


def main() -> None:
    spec = load_spec(builtin_spec_path("paper_case"))
    t = 30.0
    print(f"one controller call on {spec.name} at t = {t:g} s (detour active)")
    rows = []
    for kind in ("smooth", "closed-form"):
        syn = synthesize(spec, kind=kind, check=False)
        z = syn.tube.integrate_z(np.array([0.0, t]))[-1]
        lo, up = (np.asarray(a).ravel() for a in syn.tube.bounds(t, z))
        x = 0.5 * (lo + up) + 0.1 * (up - lo)
        ns_c = c_call_ns(syn, t, x, z)
        f = syn.controller.function
        ns_py = 1e9 * _median_call(lambda f=f, x=x, z=z: f(t, x, z))
        rows.append((syn.label, ns_c, ns_py))
    np_u = numpy_controller(synthesize(spec, kind="closed-form", check=False).plan, spec.controller.kappa)
    ns_np = 1e9 * _median_call(lambda: np_u(t, x))
    for label, ns_c, ns_py in rows:
        print(
            f"  {label:<18s} C {ns_c:8.1f} ns   CasADi Function from Python {ns_py / 1e3:7.2f} us "
            f"({ns_py / ns_c:6.0f}x C)"
        )
    print(f"  closed-form        plain NumPy {ns_np / 1e3:7.2f} us ({ns_np / rows[1][1]:6.0f}x C)")
    print("  target: <= 100 ns per C call for the 3-state omni robot with a detour active")


if __name__ == "__main__":
    main()
