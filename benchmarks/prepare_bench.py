"""The straight line and its linear-adjoint guess (``_prepare``) with the guess's least
squares by ``jnp.linalg.lstsq`` (an SVD) and by ``ffjax.linalg.lstsq_tall`` (thin QR).

    PYTHONPATH=. python benchmarks/prepare_bench.py --n 20000 [--seed 2] [--repeats 3]

Each variant in its own process (its own compilation) on the same random planar2 study
pairs (T = 4 s, the default options): compile time, compiled run time (best of
``--repeats``), the device's peak memory where it reports one, and the guesses' largest
relative difference between the variants.  Writes ``benchmarks/results/prepare_bench_<backend>.json``.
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
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    import ffjax
    from ffjax import guess, ocp
    from ffjax import solution as fs
    from ffjax.constant import Constant
    from ffjax.study import random_pairs

    if args.variant == "svd":
        guess.lstsq_tall = lambda a, b: jnp.linalg.lstsq(a, b)[0]
    pairs = random_pairs("planar2", args.n, args.seed)
    system = ffjax.planar2()
    x0 = fs.validate_pairs(system, pairs[:, :2], pairs[:, 2:], 4.0)
    static = fs._Static(Constant(system), None, ocp.torque_norm, None, fs.SingleShooting(), mesh=None)
    inputs = (jnp.asarray(x0), jnp.asarray(pairs[:, :2]), jnp.asarray(pairs[:, 2:]), static, jnp.full(args.n, 4.0))
    t = time.perf_counter()
    compiled = fs._prepare.jitted.lower(*inputs).compile()
    compile_s = time.perf_counter() - t
    arguments = inputs[:3] + inputs[4:]
    runs = []
    for _ in range(args.repeats):
        t = time.perf_counter()
        out = jax.block_until_ready(compiled(*arguments))
        runs.append(time.perf_counter() - t)
    stats = jax.devices()[0].memory_stats() or {}
    np.savez(args.out + ".npz", z0=np.asarray(out[3]))
    with open(args.out + ".json", "w") as fh:
        json.dump(dict(variant=args.variant, compile_s=compile_s, run_s=runs, best_run_s=min(runs),
                       peak_bytes_in_use=stats.get("peak_bytes_in_use"), backend=jax.default_backend(),
                       device=str(jax.devices()[0].device_kind), jax=jax.__version__), fh)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=20000)
    ap.add_argument("--seed", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--tag", default=None)
    ap.add_argument("--worker", action="store_true")
    ap.add_argument("--variant", choices=("svd", "qr"))
    ap.add_argument("--out")
    args = ap.parse_args()
    if args.worker:
        return worker(args)
    sys.path.insert(0, HERE)
    from worker_process import run_worker

    rows, guesses = [], {}
    with tempfile.TemporaryDirectory() as tmp:
        for variant in ("svd", "qr"):
            info, data = run_worker(__file__, ["--variant", variant, "--n", str(args.n), "--seed", str(args.seed),
                                               "--repeats", str(args.repeats)], os.path.join(tmp, variant))
            rows.append(info)
            guesses[variant] = data["z0"]
            print(json.dumps(rows[-1]), flush=True)
    a, b = guesses["svd"], guesses["qr"]
    regular = np.all(np.isfinite(a), axis=1)
    rel = np.max(np.abs(a[regular] - b[regular]), axis=1) / np.max(np.abs(a[regular]), axis=1)
    doc = dict(command="PYTHONPATH=. python benchmarks/prepare_bench.py " + " ".join(sys.argv[1:]), n=args.n,
               seed=args.seed, date=time.strftime("%Y-%m-%d %H:%M"), machine=platform.machine(), cpus=os.cpu_count(),
               python=platform.python_version(), rows=rows, run_speedup=rows[0]["best_run_s"] / rows[1]["best_run_s"],
               same_finite=bool(np.array_equal(regular, np.all(np.isfinite(b), axis=1))), regular=int(regular.sum()),
               max_rel_guess_diff=float(rel.max()) if rel.size else 0.0)
    print(json.dumps({k: v for k, v in doc.items() if k != "rows"}), flush=True)
    os.makedirs(RESULTS, exist_ok=True)
    with open(os.path.join(RESULTS, f"prepare_bench_{args.tag or rows[0]['backend']}.json"), "w") as fh:
        json.dump(doc, fh, indent=1)


if __name__ == "__main__":
    main()
