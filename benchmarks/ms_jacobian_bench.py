"""The multiple-shooting Jacobian of lemur4 three ways, measured in the same run: central
differences (the collocation stage's first root finder), forward differences and
forward-mode autodiff (its second), at the saved paper-case solution.

    PYTHONPATH=. .venv/bin/python benchmarks/ms_jacobian_bench.py [--steps 400 800] [--repeats 3]

At ``benchmarks/results/lemur4_ms_graded.npz`` (40 graded segments, 1,586 unknowns) each
mode's ``residual_and_jacobian`` is compiled (time apart), run ``repeats`` times (best
time), and compared with the forward-mode Jacobian (max relative error over the entries,
relative to the largest entry of its column).  The residual alone is timed too: a
Jacobian costs that many residuals.  Results go to
benchmarks/results/ms_jacobian_bench_<backend>.json.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import results_file  # noqa: E402

from ffjax import multiple_shooting as ms  # noqa: E402
from ffjax import solution as fs  # noqa: E402
from ffjax.ik import initial_state  # noqa: E402
from ffjax.system import lemur4  # noqa: E402

SOLUTION = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "lemur4_ms_graded.npz")
MODES = {"central_differences": "central", "forward_differences": True, "forward_mode": False}


def timed(fn, z, repeats):
    t = time.perf_counter()
    compiled = jax.jit(fn).lower(z).compile()
    compile_s = time.perf_counter() - t
    out = jax.block_until_ready(compiled(z))
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(compiled(z))
        best = min(best, time.perf_counter() - t)
    return out, compile_s, best


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, nargs="+", default=[400, 800])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    d = np.load(SOLUTION)
    system = lemur4()
    segments = int(d["segments"])
    frac = jnp.asarray(d["fractions"])
    problem = fs.make_problem(system, jnp.asarray(initial_state(system, d["start"])), jnp.asarray(d["goal"]),
                              float(d["duration"]))
    z = jnp.asarray(d["z"])
    rows = []
    for steps in args.steps:
        _, res_compile, res_s = timed(lambda zz: ms.multiple_shooting_residual(problem, zz, segments, steps, frac), z,
                                      args.repeats)
        row = dict(steps=steps, segments=segments, unknowns=int(z.shape[0]), residual_compile_s=res_compile,
                   residual_s=res_s, modes={})
        jacs = {}
        for name, mode in MODES.items():
            (_, jac), c, s = timed(lambda zz, m=mode: ms.residual_and_jacobian(problem, zz, segments, steps, m, frac), z,
                                   args.repeats)
            jacs[name] = np.asarray(jac)
            row["modes"][name] = dict(compile_s=c, run_s=s, residuals_per_jacobian=s / res_s)
        exact = jacs["forward_mode"]
        scale = np.maximum(np.max(np.abs(exact), axis=0, keepdims=True), 1e-300)
        for name in MODES:
            row["modes"][name]["max_rel_error_vs_forward_mode"] = float(np.max(np.abs(jacs[name] - exact) / scale))
            row["modes"][name]["run_ratio_vs_central"] = row["modes"][name]["run_s"] / row["modes"]["central_differences"]["run_s"]
        print(json.dumps(row), flush=True)
        rows.append(row)
    results_file.write("ms_jacobian_bench", dict(system="lemur4", solution=os.path.relpath(SOLUTION), rows=rows))

if __name__ == "__main__":
    main()
