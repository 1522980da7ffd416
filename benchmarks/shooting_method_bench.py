"""The root finders' integration of the extremal: RK4 against DOP853's eighth-order formula
(``SingleShooting.shooting_method = "rk8"``) on planar2 study pairs.

    PYTHONPATH=. .venv/bin/python benchmarks/shooting_method_bench.py [--pairs 64] [--seed 1]
        [--rk8-steps 10 15 20 30] [--solve-steps 20] [--tag TAG]

1. Accuracy.  The pairs are solved with RK4 at 200 steps (fast path and continuation,
   without the collocation stage).  At every converged pair's ``lam0``
   the end state ``[x(tf), lam(tf)]`` of RK4 at 200 steps and of rk8 at each of
   ``--rk8-steps`` is compared with rk8 at 800 steps (itself checked against 400): the
   largest error over the state and costate, relative to ``max(|y|, 1)``, per pair; and
   how many pairs' rk8 error exceeds RK4's.
2. Speed and agreement.  The same pairs solved with ``shooting_method="rk8"`` at
   ``--solve-steps`` (two calls: the first with its compilation, the second compiled),
   against RK4 measured in the same process: converged pairs, pairs lost and
   gained, iterations, the largest relative cost difference on the pairs both converge.

Results: benchmarks/results/shooting_method_bench[_TAG]_<platform>.json.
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

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from ffjax import ocp  # noqa: E402
from ffjax import solution as fs  # noqa: E402
from ffjax.integrate import integrate  # noqa: E402
from ffjax.study import random_pairs  # noqa: E402
from ffjax.system import planar2  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import results_file  # noqa: E402

BASE = fs.SingleShooting(collocation="spatial", shooting_method="rk4")  # fast path and continuation, no stage
DURATION = 4.0
PER_PAIR_LIMIT = 1000  # above it the results file keeps the error summaries, not every pair's


def _timed_solve(system, pairs, config):
    t0 = time.perf_counter()
    fs.solve(system, pairs[:, :2], pairs[:, 2:], DURATION, solver=config)
    t1 = time.perf_counter()
    sol = fs.solve(system, pairs[:, :2], pairs[:, 2:], DURATION, solver=config)
    t2 = time.perf_counter()
    return sol, t1 - t0, t2 - t1


def end_state_errors(system, pairs, sol, rk8_steps: list[int]) -> dict:
    """Per converged pair: the end state's error of RK4 at ``BASE.steps`` and of rk8 at each
    of ``rk8_steps`` against rk8 at 800 steps, relative to ``max(|y|, 1)``."""
    conv = np.flatnonzero(np.asarray(sol.converged))
    x0s = fs.validate_pairs(system, pairs[:, :2], pairs[:, 2:], DURATION)

    def end_states(x0, goal, lam0):
        p = fs.make_problem(system, x0, goal, DURATION)
        f = ocp.extremal_rhs_function(p)
        y0 = jnp.concatenate([p.x0, lam0])
        run = lambda method, n: integrate(method, f, y0, 0.0, DURATION, n)  # noqa: E731
        return (run("rk8", 800), run("rk8", 400), run("rk4", BASE.steps), *[run("rk8", n) for n in rk8_steps])

    nx = 2 * system.n_q
    lam0 = jnp.asarray(np.asarray(sol.unknowns)[conv, :nx])
    ys = jax.jit(jax.vmap(end_states))(jnp.asarray(x0s[conv]), jnp.asarray(pairs[conv, 2:]), lam0)
    ref = ys[0]
    scale = jnp.maximum(jnp.abs(ref), 1.0)
    err = lambda y: np.asarray(jnp.max(jnp.abs(y - ref) / scale, axis=1))  # noqa: E731
    rk4 = err(ys[2])
    out = dict(pairs=conv.tolist(), reference_400_vs_800=err(ys[1]).tolist(), rk4=dict(steps=BASE.steps, error=rk4.tolist()),
               rk8={})
    for n, y in zip(rk8_steps, ys[3:]):
        e = err(y)
        out["rk8"][str(n)] = dict(error=e.tolist(), max=float(e.max()), median=float(np.median(e)),
                                  worse_than_rk4=int(np.sum(e > rk4)), max_ratio_to_rk4=float(np.max(e / rk4)))
    out["rk4"].update(max=float(rk4.max()), median=float(np.median(rk4)))
    out["reference_400_vs_800_max"] = max(out["reference_400_vs_800"])
    if len(conv) > PER_PAIR_LIMIT:  # the summaries only: 20,000 pairs' lists are 3 MB
        out.update(converged_pairs=len(conv))
        del out["reference_400_vs_800"]
        del out["pairs"], out["rk4"]["error"]
        for a in out["rk8"].values():
            del a["error"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs", type=int, default=64)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--rk8-steps", type=int, nargs="+", default=[10, 15, 20, 30])
    ap.add_argument("--solve-steps", type=int, nargs="*", default=[20])
    ap.add_argument("--tag", default="")
    args = ap.parse_args()
    system = planar2()
    pairs = random_pairs("planar2", args.pairs, args.seed)
    base, first, compiled = _timed_solve(system, pairs, BASE)
    rows = [dict(method="rk4", steps=BASE.steps, converged=int(np.sum(base.converged)),
                 iterations=int(np.sum(base.iterations)), first_call_s=first, compiled_s=compiled)]
    print(rows[0], flush=True)
    accuracy = end_state_errors(system, pairs, base, args.rk8_steps)
    print("end-state error, rk4", BASE.steps, "max", accuracy["rk4"]["max"], "median", accuracy["rk4"]["median"],
          "reference 400 vs 800 max", accuracy["reference_400_vs_800_max"], flush=True)
    for n, a in accuracy["rk8"].items():
        print("  rk8", n, {k: v for k, v in a.items() if k != "error"}, flush=True)
    conv0, cost0 = np.asarray(base.converged), np.asarray(base.cost_optimal)
    for n in args.solve_steps:
        config = dataclasses.replace(BASE, shooting_method="rk8", shooting_steps=n)
        sol, first, compiled = _timed_solve(system, pairs, config)
        conv, cost = np.asarray(sol.converged), np.asarray(sol.cost_optimal)
        both = conv0 & conv
        rel = np.abs(cost[both] - cost0[both]) / cost0[both]
        row = dict(method="rk8", steps=n, converged=int(conv.sum()), iterations=int(np.sum(sol.iterations)),
                   first_call_s=first, compiled_s=compiled, compiled_ratio_vs_rk4=compiled / rows[0]["compiled_s"],
                   first_call_ratio_vs_rk4=first / rows[0]["first_call_s"],
                   lost=np.flatnonzero(conv0 & ~conv).tolist(), gained=np.flatnonzero(~conv0 & conv).tolist(),
                   max_rel_cost_diff=float(rel.max()) if rel.size else 0.0,
                   median_rel_cost_diff=float(np.median(rel)) if rel.size else 0.0,
                   same_path=int(np.sum(np.asarray(sol.path) == np.asarray(base.path))))
        rows.append(row)
        print(row, flush=True)
    name = "shooting_method_bench" + (f"_{args.tag}" if args.tag else "")
    path = results_file.write(name, dict(system="planar2", pairs=args.pairs, seed=args.seed, duration=DURATION,
                                         rows=rows, accuracy=accuracy))
    print("wrote", path)


if __name__ == "__main__":
    main()
