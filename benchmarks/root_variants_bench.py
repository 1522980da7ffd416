"""Options of the Levenberg-Marquardt root finders on planar2 batch solves: the progress
check (``LevenbergMarquardt.stall_trials``: what stopping slow lanes early saves and what it
loses) and Broyden updates of the Jacobian (``LevenbergMarquardt.broyden``: trials of one
integration instead of ``2 n_q + 1``).

    PYTHONPATH=. .venv/bin/python benchmarks/root_variants_bench.py [--pairs 128] [--seed 1]
        [--variants off both8 robust10 both10_lenient broyden_fast ...] [--name NAME]

A lane that fails the fast path (30 trials) or a continuation stage (30 Nielsen trials)
spends its whole cap; the check stops it where a window of trials has not lowered max |r|
by a factor.  Every variant solves the same pairs (two calls: the first with its
compilation, the second compiled); reported per variant: pairs converged, total LM
iterations (deterministic, unlike the times on a shared machine), the times, and against
``off`` the pairs lost and gained and the largest relative cost difference on the pairs
both converged.  Results: benchmarks/results/<NAME>_<platform>.json (NAME: stall_bench for
the progress-check rows of 2026-12-20, root_variants_bench by default).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

from ffjax.cli import cpu_devices, serial_lapack

serial_lapack()  # as the command line runs a study: one OpenBLAS thread,
cpu_devices()  # one CPU device per core

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from ffjax import shooting  # noqa: E402
from ffjax import solution as fs  # noqa: E402
from ffjax.study import random_pairs  # noqa: E402
from ffjax.system import planar2  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import results_file  # noqa: E402

LM = shooting.LevenbergMarquardt
# Single shooting and the continuation, whose iterations the check saves (without the
# collocation fallback, the default since 2026-12-21, whose lanes would add their own).
BASE = fs.SingleShooting(collocation="spatial")
ROBUST = BASE.robust_root


def _variant(fast: LM | None = None, robust: LM | None = None) -> fs.SingleShooting:
    return dataclasses.replace(BASE, root=fast or BASE.root, robust_root=robust or ROBUST)


VARIANTS = {
    "off": BASE,
    "both8": _variant(LM(stall_trials=8), dataclasses.replace(ROBUST, stall_trials=8)),
    "both5": _variant(LM(stall_trials=5), dataclasses.replace(ROBUST, stall_trials=5)),
    "robust10": _variant(robust=dataclasses.replace(ROBUST, stall_trials=10)),
    "both10_lenient": _variant(LM(stall_trials=10, stall_factor=0.9),
                               dataclasses.replace(ROBUST, stall_trials=10, stall_factor=0.9)),
    "broyden_fast": _variant(LM(broyden=8)),
    "broyden_fast3": _variant(LM(broyden=3)),
    "broyden_fast_cap60": _variant(LM(broyden=8, max_iterations=60)),
    "broyden_both": _variant(LM(broyden=8), dataclasses.replace(ROBUST, broyden=8)),
    "broyden_both_cap60": _variant(LM(broyden=8, max_iterations=60), dataclasses.replace(ROBUST, broyden=8, max_iterations=60)),
    "broyden_both3_cap60": _variant(LM(broyden=3, max_iterations=60), dataclasses.replace(ROBUST, broyden=3, max_iterations=60)),
    "broyden_robust_cap60": _variant(robust=dataclasses.replace(ROBUST, broyden=8, max_iterations=60)),
    "broyden_robust3_cap60": _variant(robust=dataclasses.replace(ROBUST, broyden=3, max_iterations=60)),
    "broyden_robust_cap30": _variant(robust=dataclasses.replace(ROBUST, broyden=8)),
}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs", type=int, default=128)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--variants", nargs="+", default=["off", "both8", "robust10", "both10_lenient"], choices=list(VARIANTS))
    ap.add_argument("--name", default="root_variants_bench", help="results file name (before _<platform>.json)")
    args = ap.parse_args()
    if args.variants[0] != "off":
        args.variants.insert(0, "off")
    pairs = random_pairs("planar2", args.pairs, args.seed)
    system = planar2()
    out, rows = {}, []
    for name in args.variants:
        config = VARIANTS[name]
        t0 = time.perf_counter()
        fs.solve(system, pairs[:, :2], pairs[:, 2:], 4.0, solver=config)
        t1 = time.perf_counter()
        sol = fs.solve(system, pairs[:, :2], pairs[:, 2:], 4.0, solver=config)
        t2 = time.perf_counter()
        out[name] = dict(converged=np.asarray(sol.converged), cost=np.asarray(sol.cost_optimal))
        row = dict(variant=name, stall_trials=[config.root.stall_trials, config.robust_root.stall_trials],
                   stall_factor=[config.root.stall_factor, config.robust_root.stall_factor],
                   broyden=[config.root.broyden, config.robust_root.broyden],
                   max_iterations=[config.root.max_iterations, config.robust_root.max_iterations],
                   converged=int(out[name]["converged"].sum()), iterations=int(np.asarray(sol.iterations).sum()),
                   first_call_s=t1 - t0, compiled_s=t2 - t1,
                   lanes=dict(converged=out[name]["converged"].astype(int).tolist(), iterations=np.asarray(sol.iterations).tolist(),
                              cost_optimal=[float(c) for c in out[name]["cost"]], path=np.asarray(sol.path).tolist()))
        if name != "off":
            ref = out["off"]
            both = ref["converged"] & out[name]["converged"]
            rel = np.abs(out[name]["cost"][both] - ref["cost"][both]) / ref["cost"][both]
            row.update(lost=np.flatnonzero(ref["converged"] & ~out[name]["converged"]).tolist(),
                       gained=np.flatnonzero(~ref["converged"] & out[name]["converged"]).tolist(),
                       max_rel_cost_diff=float(rel.max()) if rel.size else 0.0,
                       iterations_ratio_vs_off=row["iterations"] / rows[0]["iterations"],
                       compiled_ratio_vs_off=row["compiled_s"] / rows[0]["compiled_s"])
        rows.append(row)
        print({k: v for k, v in row.items() if k != "lanes"}, flush=True)
    path = results_file.write(args.name, dict(system="planar2", pairs=args.pairs, seed=args.seed, rows=rows))
    print("wrote", path)


if __name__ == "__main__":
    main()
