"""The first solve of a batch with its later programs compiled ahead (``SingleShooting.compile_ahead``) and without.

    PYTHONPATH=. python benchmarks/compile_ahead_bench.py --n 20000 [--seed 2] [--repeats 1] [--vmap] [--refill on]

The same random planar2 study pairs (``ffjax.study.random_pairs``, T = 4 s, 200 RK4 steps,
the default solver without the collocation stage, as ``ffjax study --no-fallback``) are
solved with ``compile_ahead`` off and on, each in its own process (its own compilation): the
first call, its stage split (``benchmarks/ffjax_staged.py``) and jax's backend compile events
apart by thread (the main thread's, the workers'), then ``--repeats - 1`` compiled calls.
Per pair the results are compared with compile_ahead off (``refill_bench.compare``).
Writes ``benchmarks/results/compile_ahead_bench_<backend>.json`` (``--tag`` to change).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import threading
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "results")
BACKEND = "/jax/core/compile/backend_compile_duration"


def worker(args) -> None:
    import jax

    jax.config.update("jax_enable_x64", True)
    sys.path.insert(0, HERE)
    import ffjax
    from ffjax import solution as fs
    from ffjax.study import random_pairs
    from ffjax_staged import timed_solve
    from worker_process import save_worker

    backend_s = {"main": 0.0, "workers": 0.0}

    def on_event(event, duration, **_):
        if event == BACKEND:
            backend_s["main" if threading.current_thread() is threading.main_thread() else "workers"] += duration

    jax.monitoring.register_event_duration_secs_listener(on_event)
    pairs = random_pairs("planar2", args.n, args.seed)
    refill = {"on": True, "off": False, "auto": "auto"}[args.refill]
    cfg = fs.SingleShooting(steps=args.steps, collocation="never", refill=refill, compile_ahead=args.ahead == "on",
                            shoot_group=None if args.vmap else "auto", rk4_kernel=args.kernel == "on")
    runs = []
    for r in range(args.repeats):
        before = dict(backend_s)
        t = time.perf_counter()
        arrays, times = timed_solve(ffjax.planar2(), pairs[:, :2], pairs[:, 2:], 4.0, cfg)
        times["wall"] = time.perf_counter() - t
        times.update({f"backend_compile_{k}": backend_s[k] - before[k] for k in backend_s})
        runs.append(times)
        print(f"compile_ahead {args.ahead} call {r}: " + ", ".join(f"{k} {v:.2f}" for k, v in times.items()), flush=True)
    save_worker(args.out, arrays, runs=runs)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=20000)
    ap.add_argument("--seed", type=int, default=2)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--refill", choices=("auto", "on", "off"), default="auto")
    ap.add_argument("--vmap", action="store_true", help="shoot_group=None: every call one vmap, also on a CPU")
    ap.add_argument("--tag", default=None)
    ap.add_argument("--worker", action="store_true")
    ap.add_argument("--ahead", choices=("on", "off"))
    ap.add_argument("--kernel", choices=("on", "off"), default="off", help="SingleShooting.rk4_kernel (the worker's)")
    ap.add_argument("--out")
    args = ap.parse_args()
    if args.worker:
        return worker(args)
    sys.path.insert(0, HERE)
    from refill_bench import compare
    from worker_process import run_worker

    rows, arrays = [], {}
    with tempfile.TemporaryDirectory() as tmp:
        for ahead in ("off", "on"):
            t = time.perf_counter()
            info, arrays[ahead] = run_worker(__file__, ["--ahead", ahead, "--n", str(args.n), "--seed", str(args.seed),
                                                        "--steps", str(args.steps), "--repeats", str(args.repeats),
                                                        "--refill", args.refill] + (["--vmap"] if args.vmap else []),
                                             os.path.join(tmp, ahead))
            first, last = info["runs"][0], info["runs"][-1]
            row = dict(compile_ahead=ahead == "on", process_s=time.perf_counter() - t, first_call_s=first["wall"],
                       compile_events_s=first["compile"], backend_compile_main_s=first["backend_compile_main"],
                       backend_compile_workers_s=first["backend_compile_workers"], stages_first=first,
                       compiled_call_s=last["wall"] if args.repeats > 1 else None,
                       stages_compiled=last if args.repeats > 1 else None, converged=int(arrays[ahead]["converged"].sum()))
            if ahead == "on":
                row["vs_off"] = compare(arrays["off"], arrays["on"])
                row["first_call_speedup_vs_off"] = rows[0]["first_call_s"] / first["wall"]
                if args.repeats > 1:
                    row["compiled_speedup_vs_off"] = rows[0]["compiled_call_s"] / last["wall"]
            rows.append(row)
            print(json.dumps({k: v for k, v in row.items() if not k.startswith("stages")}), flush=True)
    doc = dict(command="PYTHONPATH=. python benchmarks/compile_ahead_bench.py " + " ".join(sys.argv[1:]), n=args.n,
               seed=args.seed, steps=args.steps, refill=args.refill, vmap=args.vmap, date=time.strftime("%Y-%m-%d %H:%M"),
               machine=platform.machine(), cpus=os.cpu_count(), python=platform.python_version(), device=info["device"],
               devices=info["devices"], backend=info["backend"], jax=info["jax"], rows=rows)
    os.makedirs(RESULTS, exist_ok=True)
    with open(os.path.join(RESULTS, f"compile_ahead_bench_{args.tag or info['backend']}.json"), "w") as fh:
        json.dump(doc, fh, indent=1)


if __name__ == "__main__":
    main()
