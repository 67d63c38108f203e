"""Benchmark and census of the sound certifier (printed, never asserted in tests).

    python -m stt_sym.bench.certify [--seeds N]

1. certification time of every built-in task × tube kind (median of 7 runs), and the number of
   cells it needed;
2. a census over N adversarial tasks (:mod:`stt_sym.verify.adversarial`): how many plans were refused,
   how many tubes certified / not certified / undecided, and, for every certified tube, a dense
   check (10⁶ samples plus 2·10⁴ around each feature time) that must find no intersection.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from stt_sym import PlanError, build_tube, builtin_spec_path, certify, load_spec, plan_for
from stt_sym.task.spec import builtin_specs
from stt_sym.verify.adversarial import adversarial_spec, dense_check

KINDS = ("closed-form", "circumvent", "smooth")


def bench_builtin(repeat: int = 7) -> None:
    print(f"certification of the built-in tasks (median of {repeat} runs)")
    print(f"  {'task':<20s} {'tube':<12s} {'status':<14s} {'cells':>6s} {'time [ms]':>10s}")
    for name in builtin_specs():
        spec = load_spec(builtin_spec_path(name))
        plan = plan_for(spec)
        for kind in KINDS:
            try:
                tube = build_tube(plan, kind)
            except PlanError:  # a moving obstacle no detour clears: only the optimal tube is built
                print(f"  {name:<20s} {kind:<12s} {'refused':<14s}")
                continue
            cert = certify(tube)  # builds the interval functions once
            times = []
            for _ in range(repeat):
                t0 = time.perf_counter()
                cert = certify(tube)
                times.append(time.perf_counter() - t0)
            ms = 1e3 * float(np.median(times))
            print(f"  {name:<20s} {kind:<12s} {cert.status:<14s} {cert.samples:>6d} {ms:>10.1f}")


def census(seeds: int, points: int) -> None:
    counts: dict[str, int] = {"refused": 0}
    unsound = 0
    for seed in range(seeds):
        spec = adversarial_spec(seed)
        try:
            plan = plan_for(spec)
        except PlanError:
            counts["refused"] += 1
            continue
        for kind in KINDS:
            try:
                tube = build_tube(plan, kind)
            except PlanError:  # a moving obstacle no detour clears: only the optimal tube is built
                counts[f"{kind}: refused"] = counts.get(f"{kind}: refused", 0) + 1
                continue
            cert = certify(tube)
            key = f"{kind}: {cert.status}"
            counts[key] = counts.get(key, 0) + 1
            if cert.certified:
                d = dense_check(tube, points)
                if d["gap"] <= 0 or d["target_margin"] < 0:
                    unsound += 1
                    print(f"  UNSOUND seed {seed} {kind}: {d}")
    print(f"census over {seeds} adversarial tasks (dense check: {points} uniform samples + features)")
    for key, value in sorted(counts.items()):
        print(f"  {key:<28s} {value}")
    print(f"  certified but intersecting:  {unsound}")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=40)
    p.add_argument("--points", type=int, default=1_000_000)
    args = p.parse_args(argv)
    bench_builtin()
    census(args.seeds, args.points)


if __name__ == "__main__":
    main()
