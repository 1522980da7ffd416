"""The collocation stage on regular planar2 pairs that the default solver misses (CPU).

    PYTHONPATH=. .venv/bin/python benchmarks/collocation_fallback_bench.py --pairs 36 53 61 84 92 [--intervals 25 --segments 1]

Pairs: ``benchmarks/results/compare_cpu.json``'s (``compare_bench.py``), by index; the
default solver (robust mode on) missed 36, 53, 61, 84 and 92 of its first 100 on
2026-12-21.  Solves them with ``SingleShooting(collocation="fallback")`` and the stage's
SQP intervals and shooting segments given (default: the stage's own, 100 and 40), twice:
the first call with compilation, the second compiled.  Prints each pair's path, residual
and cost next to CasADi + IPOPT's cost from the same file; ``--verbose`` logs the stage.
"""

from __future__ import annotations

import argparse
import json
import os
import time

from ffjax.cli import large_thread_stacks, log_stages, serial_lapack

serial_lapack()  # as the command line runs: CPU decompositions on one OpenBLAS thread
large_thread_stacks()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import ffjax  # noqa: E402
from ffjax import collocation as co  # noqa: E402
from ffjax import solution as fs  # noqa: E402
from ffjax.collocation_stage import CollocationStage  # noqa: E402

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs", type=int, nargs="+", default=[36, 53, 61, 84, 92])
    ap.add_argument("--intervals", type=int, default=CollocationStage().collocation.intervals)
    ap.add_argument("--segments", type=int, default=CollocationStage().segments)
    ap.add_argument("--verbose", action="store_true")
    args = ap.parse_args()
    if args.verbose:
        log_stages()
    with open(os.path.join(RESULTS, "compare_cpu.json")) as fh:
        compare = json.load(fh)
    pairs = np.asarray(compare["pairs"])[args.pairs]
    casadi = next(m for m in compare["methods"] if m["method"].startswith("casadi"))["cost_optimal"]
    stage = CollocationStage(collocation=co.Collocation(intervals=args.intervals), segments=args.segments)
    config = fs.SingleShooting(collocation="fallback", collocation_stage=stage)
    for call in ("first (with compilation)", "compiled"):
        t = time.perf_counter()
        sol = ffjax.solve(ffjax.planar2(), pairs[:, :2], pairs[:, 2:], 4.0, solver=config)
        recs = sol.to_dicts()
        print(f"{call}: {time.perf_counter() - t:.1f} s for {len(recs)} pairs ({args.intervals} intervals, "
              f"{args.segments} segments)", flush=True)
    for k, rec in zip(args.pairs, recs):
        ref = casadi[k]
        rel = abs(rec["cost_optimal"] - ref) / ref if rec["converged"] and ref else None
        residual = "non-finite" if rec["residual"] is None else f"{rec['residual']:.2g}"  # to_dicts: None if not finite
        print(f"  pair {k}: converged {rec['converged']}, path {rec['path']}, residual {residual}, "
              f"cost {rec['cost_optimal']}, CasADi {ref}, relative difference {rel}")


if __name__ == "__main__":
    main()
