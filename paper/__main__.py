"""Regenerate every figure and table of the paper reproduction.

    python -m paper [--fast] [--out DIR]

Outputs (PNG and PDF, plus results.md / results.csv) go to paper/out/ (ignored by git).
``--fast`` solves the minimum-energy reference on the planner's route only (not on every certified
route) and draws fewer tube boxes, for CI; every run, method and control period is unchanged.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from paper import fig_case_study, fig_dimension_rule, fig_effort, fig_illustration, table_results
from paper.settings import DEFAULT_OUT, Context

SCRIPTS = (fig_case_study, fig_effort, fig_illustration, fig_dimension_rule, table_results)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m paper", description=__doc__.splitlines()[0])
    p.add_argument("--fast", action="store_true", help="reference on the planner's route only, for CI")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"output folder (default {DEFAULT_OUT})")
    args = p.parse_args(argv)
    ctx = Context(out=args.out, fast=args.fast)
    t0 = time.perf_counter()
    for script in SCRIPTS:
        t1 = time.perf_counter()
        script.make(ctx)
        print(f"{script.__name__.split('.')[-1]:<20s} {time.perf_counter() - t1:6.1f} s", flush=True)
    print(f"wrote {len(ctx.written)} files to {ctx.out}/ in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
