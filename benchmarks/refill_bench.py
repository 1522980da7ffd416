"""Root finds in refilled slots against one call per batch (``SingleShooting.refill``).

    PYTHONPATH=. python benchmarks/refill_bench.py --n 10000 [--seed 2] [--trials 2 4] [--repeats 2] [--vmap]

The same random planar2 study pairs (``ffjax.study.random_pairs``, T = 4 s, 200 RK4 steps,
the default solver without the collocation stage, as ``ffjax study --no-fallback``) are
solved with ``refill=False`` and with ``refill=True`` at each ``--trials``, each variant in
its own process (its own compilation): the first call with compilation (jax's compile
events apart), then ``--repeats - 1`` compiled calls; the stage split of every call
(``benchmarks/ffjax_staged.py``).  Per pair the results are compared with refill off:
converged flag, path, iteration counts and the relative difference of the optimal costs.
The per-pair flags, paths and trial counts (total and fast path) go into the results too.
Writes ``benchmarks/results/refill_bench_<backend>.json`` (``--tag`` to change).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "results")


def worker(args) -> None:
    import jax

    jax.config.update("jax_enable_x64", True)
    sys.path.insert(0, HERE)
    import ffjax
    from ffjax import solution as fs
    from ffjax.study import random_pairs
    from ffjax_staged import timed_solve
    from worker_process import save_worker

    pairs = random_pairs("planar2", args.n, args.seed)
    trials = args.trials[0]
    refill = trials > 0
    cfg = fs.SingleShooting(steps=args.steps, collocation="never", refill=refill, refill_trials=trials if refill else 2, shoot_group=None if args.vmap else "auto")
    runs = []
    for r in range(args.repeats):
        t = time.perf_counter()
        arrays, times = timed_solve(ffjax.planar2(), pairs[:, :2], pairs[:, 2:], 4.0, cfg)
        times["wall"] = time.perf_counter() - t
        runs.append(times)
        print(f"refill trials {trials} call {r}: " + ", ".join(f"{k} {v:.2f}" for k, v in times.items()), flush=True)
    save_worker(args.out, arrays, runs=runs)


def compare(off: dict, on: dict) -> dict:
    both = off["converged"] & on["converged"]
    rel = np.abs(on["cost_optimal"][both] - off["cost_optimal"][both]) / off["cost_optimal"][both]
    return dict(converged=int(on["converged"].sum()), converged_off=int(off["converged"].sum()),
                lost=np.flatnonzero(off["converged"] & ~on["converged"]).tolist(),
                gained=np.flatnonzero(~off["converged"] & on["converged"]).tolist(),
                same_path=int(np.sum(on["path"] == off["path"])),
                same_iterations=int(np.sum(on["iterations"] == off["iterations"])),
                max_rel_cost_diff=float(rel.max()) if rel.size else 0.0,
                n_cost_diff_above_1e9=int(np.sum(rel > 1e-9)), bitwise_equal_costs=int(np.sum(rel == 0.0)))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=10000)
    ap.add_argument("--seed", type=int, default=2)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--trials", type=int, nargs="+", default=[2], help="refill_trials of the refilled variants")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--tag", default=None)
    ap.add_argument("--vmap", action="store_true", help="shoot_group=None: every call one vmap, also on a CPU (whose "
                    "default shoots lanes one after another)")
    ap.add_argument("--worker", action="store_true")
    ap.add_argument("--out")
    args = ap.parse_args()
    if args.worker:
        return worker(args)
    sys.path.insert(0, HERE)
    from worker_process import run_worker

    variants = [0] + list(args.trials)
    rows, arrays = [], {}
    with tempfile.TemporaryDirectory() as tmp:
        for trials in variants:
            t = time.perf_counter()
            info, arrays[trials] = run_worker(__file__, ["--n", str(args.n), "--seed", str(args.seed), "--steps",
                                                         str(args.steps), "--trials", str(trials), "--repeats",
                                                         str(args.repeats)] + (["--vmap"] if args.vmap else []),
                                              os.path.join(tmp, f"t{trials}"))
            first, last = info["runs"][0], info["runs"][-1]
            row = dict(refill=trials > 0, refill_trials=trials or None, process_s=time.perf_counter() - t,
                       first_call_s=first["wall"], compile_s=first["compile"], stages_first=first,
                       compiled_call_s=last["wall"] if args.repeats > 1 else None,
                       stages_compiled=last if args.repeats > 1 else None, converged=int(arrays[trials]["converged"].sum()))
            if trials:
                row["vs_off"] = compare(arrays[0], arrays[trials])
                if args.repeats > 1:
                    row["compiled_speedup_vs_off"] = rows[0]["compiled_call_s"] / last["wall"]
                row["first_call_speedup_vs_off"] = rows[0]["first_call_s"] / first["wall"]
            # Per pair, for the trial counts of each stage: the fast path's and the total.
            row["per_pair"] = {k: arrays[trials][k].tolist() for k in ("converged", "path", "iterations", "shoot_iterations")}
            rows.append(row)
            print(json.dumps({k: v for k, v in row.items() if not k.startswith("stages") and k != "per_pair"}), flush=True)
    doc = dict(command="PYTHONPATH=. python benchmarks/refill_bench.py " + " ".join(sys.argv[1:]), n=args.n, vmap=args.vmap,
               seed=args.seed, steps=args.steps, date=time.strftime("%Y-%m-%d %H:%M"), machine=platform.machine(),
               cpus=os.cpu_count(), python=platform.python_version(), device=info["device"], devices=info["devices"],
               backend=info["backend"], jax=info["jax"], rows=rows)
    tag = args.tag or info["backend"]
    os.makedirs(RESULTS, exist_ok=True)
    with open(os.path.join(RESULTS, f"refill_bench_{tag}.json"), "w") as fh:
        json.dump(doc, fh, indent=1)


if __name__ == "__main__":
    main()
