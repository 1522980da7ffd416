"""The root finders' integration alone: RK4 against rk8 (its stages in an inner ``lax.scan``,
as ``ffjax.integrate.rk8``, or unrolled with the Butcher coefficients as constants).

    PYTHONPATH=. python benchmarks/rk8_stage_bench.py [--width 20000] [--rk4-steps 200] [--rk8-steps 25 40]

Per variant: one vmapped ``flow_and_sensitivity`` (end state and forward-difference
Jacobian, 2 n_q + 1 integrations per lane) of ``--width`` planar2 study pairs at the
costates ``lam0`` drawn from N(0, 0.002^2): its compile time, then the best of 3 compiled runs after a first one,
and the largest difference from RK4 at 800 steps.  Writes
``benchmarks/results/rk8_stage_bench_<backend>.json``.
"""

from __future__ import annotations

import argparse
import os
import sys

from ffjax.cli import serial_lapack

serial_lapack()  # as the command line runs: one OpenBLAS thread

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from ffjax import integrate as fi  # noqa: E402
from ffjax import shooting  # noqa: E402
from ffjax import solution as fs  # noqa: E402
from ffjax.study import random_pairs  # noqa: E402
from ffjax.system import planar2  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import results_file  # noqa: E402
from collocation_bench import timed  # noqa: E402


def rk8_unrolled_step(f, t, y, h):
    """DOP853's eighth-order step with its 12 stages written out (only the nonzero a_ij)."""
    ks = []
    for i, row in enumerate(fi._RK8_A_ROWS):
        y_i = y
        for j, a in row.items():
            y_i = jax.tree.map(lambda yy, kk, a=a: yy + (h * a) * kk, y_i, ks[j])
        ks.append(f(t + float(fi._RK8_C[i]) * h, y_i))
    acc = y
    for b, k in zip(fi._RK8_B, ks):
        if b:
            acc = jax.tree.map(lambda yy, kk, b=b: yy + (h * float(b)) * kk, acc, k)
    return acc


fi.METHODS["rk8u"] = lambda f, y0, t0, t1, steps, save=False: fi._steps(rk8_unrolled_step, f, y0, t0, t1, steps, save)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--width", type=int, default=20000)
    ap.add_argument("--rk4-steps", type=int, default=200)
    ap.add_argument("--rk8-steps", type=int, nargs="+", default=[25, 40])
    ap.add_argument("--tag", default="")
    args = ap.parse_args()
    system = planar2()
    pairs = random_pairs("planar2", args.width, 2)
    x0 = jnp.asarray(fs.validate_pairs(system, pairs[:, :2], pairs[:, 2:], 4.0))
    goals = jnp.asarray(pairs[:, 2:])
    lam0 = jnp.asarray(0.002 * np.random.default_rng(0).standard_normal((args.width, 2 * system.n_q)))

    def program(method, steps):
        def one(x, g, l0):
            return shooting.flow_and_sensitivity(fs.make_problem(system, x, g, 4.0), l0, steps, True, method=method)
        return jax.vmap(one)

    ref = jax.jit(program("rk4", 4 * args.rk4_steps))(x0, goals, lam0)[0]
    rows = []
    variants = [("rk4", args.rk4_steps)] + [(m, n) for n in args.rk8_steps for m in ("rk8", "rk8u")]
    for method, steps in variants:
        out, times = timed(program(method, steps), x0, goals, lam0, repeats=3)
        err = float(jnp.max(jnp.abs(out[0] - ref) / jnp.maximum(jnp.abs(ref), 1.0)))
        rows.append(dict(method=method, steps=steps, rhs_evals=steps * (4 if method == "rk4" else len(fi._RK8_B)), **times,
                         error_vs_rk4_fine=err))
        rows[-1]["run_ratio_vs_rk4"] = rows[-1]["run_s"] / rows[0]["run_s"]
        rows[-1]["compile_ratio_vs_rk4"] = rows[-1]["compile_s"] / rows[0]["compile_s"]
        print(rows[-1], flush=True)
    print(results_file.write("rk8_stage_bench" + (f"_{args.tag}" if args.tag else ""),
                             dict(width=args.width, guess="lam0 ~ N(0, 0.002^2), seed 0", rows=rows)))


if __name__ == "__main__":
    main()
