"""Floating-point work of ffjax's hot loop (planar2): XLA's cost analysis of the scalarized
state-costate right-hand side, and the work per solved pair it implies.

    PYTHONPATH=. .venv/bin/python benchmarks/profile_flops.py [--batch 128] [--iterations 5]

Per LM iteration a lane integrates ``2 n_q + 1`` trajectories (the forward-difference
Jacobian of the flow, ``ffjax.shooting.flow_and_sensitivity``) of ``steps`` RK4 steps, 4
right-hand-side evaluations each; the dense 24 x 24 solve per iteration is negligible next
to that (about 2 * 24^3 / 3 flops).  Also times the compiled vmapped right-hand side to give
the achieved rate.  Writes ``benchmarks/results/profile_flops_<backend>.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402

from ffjax import ocp  # noqa: E402
from ffjax.solution import make_problem  # noqa: E402
from ffjax.system import planar2  # noqa: E402


def flops_of(f, *args):
    c = jax.jit(f).lower(*args).compile()
    ca = c.cost_analysis()
    ca = ca[0] if isinstance(ca, (list, tuple)) else ca
    return c, float(ca.get("flops", float("nan"))), float(ca.get("transcendentals", 0.0)), float(ca.get("bytes accessed", float("nan")))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--iterations", type=float, default=5.0, help="LM iterations per pair (median measured)")
    ap.add_argument("--steps", type=int, default=200)
    args = ap.parse_args()
    system = planar2()
    base = make_problem(system, jnp.zeros(10), jnp.zeros(2), 4.0)
    out = dict(backend=jax.default_backend(), device=jax.devices()[0].device_kind, batch=args.batch)
    for name, rhs in (("scalarized", ocp.extremal_rhs_function(base)), ("plain", lambda t, y: ocp.extremal_rhs(base, t, y))):
        f = jax.vmap(rhs)
        t = jnp.zeros(args.batch)
        y = jnp.full((args.batch, 20), 0.1)
        t0 = time.perf_counter()
        c, fl, tr, by = flops_of(f, t, y)
        comp = time.perf_counter() - t0
        c(t, y).block_until_ready()
        reps = 200
        t0 = time.perf_counter()
        for _ in range(reps):
            r = c(t, y)
        r.block_until_ready()
        dt = (time.perf_counter() - t0) / reps
        out[name] = dict(flops_per_eval=fl / args.batch, transcendentals_per_eval=tr / args.batch, bytes_per_eval=by / args.batch,
                         compile_s=comp, s_per_eval=dt / args.batch, achieved_gflops=fl / dt / 1e9)
        print(name, json.dumps(out[name]), flush=True)
    nq = system.n_q
    evals = args.iterations * (2 * nq + 1) * args.steps * 4
    fl = out["scalarized"]["flops_per_eval"]
    out["per_solved_pair"] = dict(lm_iterations=args.iterations, rhs_evals=evals, flops=evals * fl,
                                  note="shooting only; prepare (straight line + guess) and finalize add about one more "
                                       "iteration's worth")
    print(json.dumps(out["per_solved_pair"]))
    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", f"profile_flops_{jax.default_backend()}.json")
    with open(path, "w") as fh:
        json.dump(out, fh, indent=2)


if __name__ == "__main__":
    main()
