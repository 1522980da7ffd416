"""The hot loop alone: the state-costate right-hand side (eq 31) of planar2, scalarized
(system folded in, :mod:`ffjax.scalarize`) against the plain vmapped function, measured
in the same run.

    .venv/bin/python benchmarks/rhs_bench.py [--sizes 16 256 4096] [--evals 100]

Each variant runs ``evals`` explicit-Euler-like updates ``y += 1e-6 f(y)`` in a
``lax.scan`` over a batch (so the right-hand side sits in a compiled loop as in the
solver).  Reports compile time apart and microseconds per pair per evaluation, and the
ratio plain / scalarized.  Results go to benchmarks/results/rhs_bench.json.
"""

from __future__ import annotations

import argparse
import json
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import results_file  # noqa: E402

from ffjax import ocp  # noqa: E402
from ffjax import solution as fs  # noqa: E402
from ffjax.ik import initial_state  # noqa: E402
from ffjax.system import preset  # noqa: E402


def run(fn, ys, evals):
    def loop(y0):
        def body(y, _):
            return y + 1e-6 * jax.vmap(lambda yy: fn(0.5, yy))(y), None

        return jax.lax.scan(body, y0, None, length=evals)[0]

    t = time.perf_counter()
    c = jax.jit(loop).lower(ys).compile()
    compile_s = time.perf_counter() - t
    jax.block_until_ready(c(ys))
    best = np.inf
    for _ in range(3):
        t = time.perf_counter()
        jax.block_until_ready(c(ys))
        best = min(best, time.perf_counter() - t)
    return compile_s, best / (evals * ys.shape[0]) * 1e6


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--system", default="planar2")
    ap.add_argument("--sizes", type=int, nargs="+", default=[16, 256, 4096])
    ap.add_argument("--evals", type=int, default=100)
    args = ap.parse_args()
    system = preset(args.system)
    start = [0.6, 0.4] if system.planar else [0.8, -0.1, 0.4]
    goal = [0.8, 0.5] if system.planar else [0.8, -0.1, 0.6]
    x0 = initial_state(system, np.array(start))
    prob = fs.make_problem(system, x0, jnp.array(goal), 4.0)
    nx = x0.shape[0]
    rng = np.random.default_rng(0)
    plain = lambda t, y: ocp.extremal_rhs(prob, t, y)  # noqa: E731
    scalar = ocp.extremal_rhs_function(prob)
    rows = []
    for b in args.sizes:
        ys = jnp.asarray(np.concatenate([np.tile(x0, (b, 1)), 0.1 * rng.normal(size=(b, nx))], axis=1))
        cp, tp = run(plain, ys, args.evals)
        cs, ts = run(scalar, ys, args.evals)
        row = dict(batch=b, plain_compile_s=cp, plain_us_per_pair_eval=tp, scalar_compile_s=cs,
                   scalar_us_per_pair_eval=ts, speedup=tp / ts)
        print(json.dumps(row), flush=True)
        rows.append(row)
    results_file.write(f"rhs_bench_{args.system}", dict(system=args.system, rows=rows))


if __name__ == "__main__":
    main()
