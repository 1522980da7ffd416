"""The collocation stage on regular planar2 pairs that single shooting and the continuation miss (CPU).

    PYTHONPATH=. .venv/bin/python benchmarks/collocation_fallback_bench.py --pairs 36 53 61 84 92
        [--intervals 25 --segments 1] [--once] [--save FILE.json] [--verbose]

Pairs: ``benchmarks/results/compare_cpu.json``'s (``compare_bench.py``), by index; the
default solver without the stage missed 36, 53, 61, 84 and 92 of its first 100 and 57 of
the 1,000 on 2026-12-21.  Solves them with ``SingleShooting(collocation="fallback")`` (the
default since 2026-12-21) and the stage's SQP intervals and shooting segments given
(default: planar2's stage, ``collocation_stage.default_stage``: 25 and 1), twice (once
with ``--once``): the first call with compilation, the second compiled.  Prints each
pair's path, residual and cost next to CasADi + IPOPT's cost from the same file (its
first 100 pairs); ``--save`` writes the records and times; ``--verbose`` logs the stage.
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
from ffjax.collocation_stage import CollocationStage, default_stage  # noqa: E402

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs", type=int, nargs="+", default=[36, 53, 61, 84, 92])
    planar = default_stage(ffjax.planar2())
    ap.add_argument("--intervals", type=int, default=planar.collocation.intervals)
    ap.add_argument("--segments", type=int, default=planar.segments)
    ap.add_argument("--once", action="store_true", help="one call (with compilation), not two")
    ap.add_argument("--save", help="write the records to this JSON file")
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
    calls = ("first (with compilation)",) if args.once else ("first (with compilation)", "compiled")
    timings = {}
    for call in calls:
        t = time.perf_counter()
        sol = ffjax.solve(ffjax.planar2(), pairs[:, :2], pairs[:, 2:], 4.0, solver=config)
        recs = sol.to_dicts()
        timings[call] = time.perf_counter() - t
        print(f"{call}: {time.perf_counter() - t:.1f} s for {len(recs)} pairs ({args.intervals} intervals, "
              f"{args.segments} segments)", flush=True)
    for k, rec in zip(args.pairs, recs):
        ref = casadi[k] if k < len(casadi) else None  # CasADi solved the first --competitor-pairs only
        rel = abs(rec["cost_optimal"] - ref) / ref if rec["converged"] and ref else None
        residual = "non-finite" if rec["residual"] is None else f"{rec['residual']:.2g}"  # to_dicts: None if not finite
        print(f"  pair {k}: converged {rec['converged']}, path {rec['path']}, residual {residual}, "
              f"cost {rec['cost_optimal']}, CasADi {ref}, relative difference {rel}")
    print(f"{sum(r['converged'] for r in recs)} of {len(recs)} converged")
    if args.save:
        keep = ("converged", "path", "residual", "iterations", "cost_straight", "cost_optimal", "reduction")
        with open(args.save, "w") as fh:
            json.dump(dict(pairs=args.pairs, intervals=args.intervals, segments=args.segments, timings_s=timings,
                           records=[{k: r[k] for k in keep} for r in recs]), fh, indent=1)


if __name__ == "__main__":
    main()
