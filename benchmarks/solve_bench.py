"""Throughput of ffjax.solve on planar2: pairs/s per batch size, compile time apart.

    .venv/bin/python benchmarks/solve_bench.py [--sizes 1 10 100] [--steps 200]

Compile time is measured with ``lower().compile()`` of each stage for the batch size; run
time is the second call (compiled).  Results go to benchmarks/results/solve_bench.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from ffjax import solution as fs  # noqa: E402
from ffjax.constant import Constant  # noqa: E402
from ffjax.study import random_pairs  # noqa: E402
from ffjax.system import planar2  # noqa: E402


def regular_pairs(n: int, seed: int = 0) -> np.ndarray:
    """Random planar2 pairs whose straight line is regular (single-shooting path only)."""
    from ffjax.reference import reference

    out = []
    k = 0
    while len(out) < n:
        for p in random_pairs("planar2", 64, seed + k):
            if reference(planar2(), p[:2], p[2:], 4.0)["reference"] == "ok":
                out.append(p)
                if len(out) == n:
                    break
        k += 1
    return np.asarray(out)


def bench(size: int, steps: int, pairs: np.ndarray) -> dict:
    system = planar2()
    cfg = fs.SingleShooting(steps=steps, robust=False)
    starts, goals = pairs[:size, :2], pairs[:size, 2:]
    x0 = fs.validate_pairs(system, starts, goals, 4.0)
    static = fs._Static(Constant(system), 4.0, fs.ocp.torque_norm, True, cfg)
    x0, st, go = (jnp.asarray(a) for a in (x0, starts, goals))
    t = time.perf_counter()
    c_prep = fs._prepare.lower(x0, st, go, static=static).compile()
    out = c_prep(x0, st, go)
    c_shoot = fs._shoot.lower(x0, go, out[3], static=static).compile()
    root = c_shoot(x0, go, out[3])
    c_fin = fs._finalize.lower(x0, go, root.z, static=static).compile()
    compile_s = time.perf_counter() - t
    jax.block_until_ready(c_fin(x0, go, root.z))
    t = time.perf_counter()
    out = c_prep(x0, st, go)
    root = c_shoot(x0, go, out[3])
    fin = c_fin(x0, go, root.z)
    jax.block_until_ready(fin)
    run_s = time.perf_counter() - t
    conv = int(np.sum(np.asarray(root.result) == 0))
    return dict(batch=size, steps=steps, compile_s=compile_s, run_s=run_s, pairs_per_s=size / run_s,
                converged=conv, max_iterations=int(np.max(np.asarray(root.iterations))))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 10, 100])
    ap.add_argument("--steps", type=int, default=200)
    args = ap.parse_args()
    pairs = regular_pairs(max(args.sizes))
    rows = []
    for size in args.sizes:
        r = bench(size, args.steps, pairs)
        print(json.dumps(r), flush=True)
        rows.append(r)
    base = rows[0]["pairs_per_s"]
    for r in rows:
        r["speedup_vs_batch1"] = r["pairs_per_s"] / base
    res = dict(machine=platform.processor() or platform.machine(), cpus=os.cpu_count(), jax=jax.__version__,
               backend=jax.default_backend(), date=time.strftime("%Y-%m-%d"), rows=rows)
    os.makedirs(os.path.join(os.path.dirname(__file__), "results"), exist_ok=True)
    with open(os.path.join(os.path.dirname(__file__), "results", "solve_bench.json"), "w") as fh:
        json.dump(res, fh, indent=2)


if __name__ == "__main__":
    main()
