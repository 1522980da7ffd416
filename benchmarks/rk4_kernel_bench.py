"""The root finders' integrations in one Pallas kernel (``SingleShooting.rk4_kernel``)
against ``lax.scan`` over the vmapped scalarized right-hand side, measured in the same run.

    PYTHONPATH=. python benchmarks/rk4_kernel_bench.py [--widths 1024 16384 131072] [--n 20000] [--repeats 2]

1. The integration alone: planar2's state-costate system (200 RK4 steps, T about 4 s, the
   paper-like start with small random costates) over ``width`` lanes, both ways in this
   process: compile time apart, the best of 3 compiled runs, nanoseconds per lane and
   evaluation, the largest difference relative to the largest entry.
2. ``--n`` random planar2 study pairs solved as ``ffjax study --no-fallback`` does
   (``compile_ahead_bench.py``'s worker, programs compiled ahead), kernel off and on, each
   in its own process: the first call and ``--repeats - 1`` compiled ones with their stage
   split, and per pair the results compared (``refill_bench.compare``).  ``--n 0`` skips it.

Writes ``benchmarks/results/rk4_kernel_bench_<backend>.json`` (``--tag`` to change).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import results_file  # noqa: E402

from ffjax import integrate, ocp, rk4_kernel  # noqa: E402
from ffjax import solution as fs  # noqa: E402
from ffjax.constant import Constant  # noqa: E402
from ffjax.ik import initial_state  # noqa: E402
from ffjax.system import preset  # noqa: E402


def timed(fn, *args) -> tuple[float, float, jax.Array]:
    """Compile time and the best of 3 compiled runs of ``jit(fn)`` on ``args``, and its output."""
    t = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t
    out = jax.block_until_ready(compiled(*args))
    best = np.inf
    for _ in range(3):
        t = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        best = min(best, time.perf_counter() - t)
    return compile_s, best, out


def integration_rows(widths, steps: int) -> list[dict]:
    system = preset("planar2")
    x0 = initial_state(system, np.array([0.6, 0.4]))
    prob = fs.make_problem(system, x0, jnp.array([0.8, 0.5]), 4.0)
    nx = x0.shape[0]
    scalar = ocp.extremal_rhs_function(prob)
    program = rk4_kernel.lane_program(ocp.extremal_rhs, Constant(ocp.lane_free(prob)), 2 * nx, "float64")
    rng = np.random.default_rng(0)
    rows = []
    for width in widths:
        ys = jnp.asarray(np.concatenate([np.tile(x0, (width, 1)), 0.003 * rng.normal(size=(width, nx))], axis=1))
        ts = jnp.asarray(4.0 + 0.1 * rng.random(width))
        cx, tx, ref = timed(jax.vmap(lambda y, t: integrate.rk4(scalar, y, 0.0, t, steps)), ys, ts)
        interpret = jax.default_backend() == "cpu"  # Pallas's interpreter there: a check, not a timing
        ck, tk, out = timed(jax.vmap(lambda y, t: rk4_kernel.rk4_final(program, y, 0.0, t, steps, interpret)), ys, ts)
        evals = width * steps * 4
        row = dict(width=width, steps=steps, scan_compile_s=cx, scan_run_s=tx, scan_ns_per_lane_eval=tx / evals * 1e9,
                   kernel_compile_s=ck, kernel_run_s=tk, kernel_ns_per_lane_eval=tk / evals * 1e9, speedup=tx / tk,
                   finite=bool(jnp.all(jnp.isfinite(ref))),
                   max_diff_rel=float(jnp.max(jnp.abs(out - ref)) / jnp.max(jnp.abs(ref))))
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--widths", type=int, nargs="*", default=[1024, 16384, 131072])
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--n", type=int, default=20000)
    ap.add_argument("--seed", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--tag", default=None)
    args = ap.parse_args()
    doc = dict(command="PYTHONPATH=. python benchmarks/rk4_kernel_bench.py " + " ".join(sys.argv[1:]),
               integration=integration_rows(args.widths, args.steps), solve=[])
    if args.n:
        from refill_bench import compare
        from worker_process import run_worker

        arrays = {}
        with tempfile.TemporaryDirectory() as tmp:
            for kernel in ("off", "on"):
                t = time.perf_counter()
                info, arrays[kernel] = run_worker(os.path.join(HERE, "compile_ahead_bench.py"),
                                                  ["--ahead", "on", "--kernel", kernel, "--n", str(args.n), "--seed",
                                                   str(args.seed), "--steps", str(args.steps), "--repeats",
                                                   str(args.repeats)], os.path.join(tmp, kernel))
                first, last = info["runs"][0], info["runs"][-1]
                row = dict(kernel=kernel == "on", process_s=time.perf_counter() - t, first_call_s=first["wall"],
                           compiled_call_s=last["wall"] if args.repeats > 1 else None, stages_first=first,
                           stages_compiled=last, converged=int(arrays[kernel]["converged"].sum()))
                if kernel == "on":
                    off = doc["solve"][0]
                    row["vs_off"] = compare(arrays["off"], arrays["on"])
                    row["first_call_speedup_vs_off"] = off["first_call_s"] / first["wall"]
                    if args.repeats > 1:
                        row["compiled_speedup_vs_off"] = off["compiled_call_s"] / last["wall"]
                doc["solve"].append(row)
                print(json.dumps({k: v for k, v in row.items() if not k.startswith("stages")}), flush=True)
    print(results_file.write(f"rk4_kernel_bench{'_' + args.tag if args.tag else ''}", doc))


if __name__ == "__main__":
    main()
