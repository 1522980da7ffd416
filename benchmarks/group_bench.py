"""Shooting in one vmap against groups of pairs in sequence (``SingleShooting.shoot_group``).

    PYTHONPATH=. .venv/bin/python benchmarks/group_bench.py [--pairs 32] [--groups 0 1 4]

A vmapped ``while_loop`` runs every lane until the slowest stops; on a CPU a lane costs
nearly what a pair alone costs, so a batch whose median pair needs 5 LM iterations and
whose slowest needs 30 wastes most of its work.  Groups of k pairs in sequence
(``lax.map``) hold only their own group.  Same pairs, same run: the shooting stage's
compile time and its run time (second call) per setting, as ratios against the full vmap
(group 0).  Results: benchmarks/results/group_bench_<platform>.json.
"""

from __future__ import annotations

import argparse
import dataclasses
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


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs", type=int, default=32)
    ap.add_argument("--groups", type=int, nargs="+", default=[0, 1, 4])
    ap.add_argument("--steps", type=int, default=200)
    args = ap.parse_args()
    system = planar2()
    pairs = random_pairs("planar2", args.pairs, 0)
    starts, goals = pairs[:, :2], pairs[:, 2:]
    x0 = jnp.asarray(fs.validate_pairs(system, starts, goals, 4.0))
    st, go = jnp.asarray(starts), jnp.asarray(goals)
    base = fs.SingleShooting(steps=args.steps, robust=False)
    static = fs._Static(Constant(system), 4.0, fs.ocp.torque_norm, None, base)
    *_, singular, z0 = fs._prepare(x0, st, go, static)
    rows = []
    for g in args.groups:
        cfg = dataclasses.replace(base, shoot_group=None if g == 0 else g)
        s = dataclasses.replace(static, config=cfg)
        t = time.perf_counter()
        compiled = fs._shoot.lower(x0, go, z0, static=s).compile()
        compile_s = time.perf_counter() - t
        runs = []
        for _ in range(2):
            t = time.perf_counter()
            root = jax.block_until_ready(compiled(x0, go, z0))
            runs.append(time.perf_counter() - t)
        ok = np.asarray(root.result) == 0
        rows.append(dict(group=g, compile_s=compile_s, run_s=min(runs), runs=runs, converged=int(ok.sum()),
                         iterations_max=int(np.asarray(root.iterations).max()),
                         iterations_median=float(np.median(np.asarray(root.iterations)[~np.asarray(singular)])),
                         ok=ok.tolist(), z=np.asarray(root.z).tolist()))
        print(rows[-1]["group"], round(compile_s, 1), [round(r, 2) for r in runs], rows[-1]["converged"], flush=True)
    ref = rows[0]
    for r in rows:
        r["run_ratio_vs_vmap"] = r["run_s"] / ref["run_s"]
        both = np.array(r["ok"]) & np.array(ref["ok"])
        r["max_z_difference_vs_vmap"] = float(np.max(np.abs(np.array(r["z"]) - np.array(ref["z"]))[both], initial=0.0))
    out = dict(date=time.strftime("%Y-%m-%d %H:%M"), machine=f"{platform.machine()} {os.cpu_count()} cores",
               device=str(jax.devices()[0]), jax=jax.__version__, pairs=args.pairs, steps=args.steps,
               singular=int(np.asarray(singular).sum()), rows=rows)
    os.makedirs("benchmarks/results", exist_ok=True)
    with open(f"benchmarks/results/group_bench_{jax.devices()[0].platform}.json", "w") as fh:
        json.dump(out, fh, indent=2)
    for r in rows:
        print(f"group {r['group']}: compile {r['compile_s']:.1f} s, run {r['run_s']:.2f} s "
              f"({r['run_ratio_vs_vmap']:.2f}x the vmap), converged {r['converged']}/{args.pairs}")


if __name__ == "__main__":
    main()
