"""What the neighbour rounds spend: their lanes, the trials of the lanes they solve and of
those they do not, and (``--slots``) how many calls each refilled-slot run makes.

    PYTHONPATH=. .venv/bin/python benchmarks/neighbour_trials_bench.py [--n 400] [--seed 2] [--slots]

Random planar2 study pairs (``ffjax.study.random_pairs``, T = 4 s, 200 RK4 steps) solved in
one call of ``ffjax.solve`` without the collocation stage (as ``ffjax study
--no-fallback``), with ``fs._shoot_robust`` (one neighbour round) and, with ``--slots``,
``fs.run_in_slots`` wrapped to record their lanes, trial counts and calls.  ``--slots``
forces the refilled slots and one vmapped call per stage (``refill=True,
shoot_group=None``: the GPU's way, here on the CPU, where the slots are the whole batch
wide): a slot run makes as many calls as its slowest lane's trials need, two per call,
whatever the number of its lanes.  Writes ``benchmarks/results/neighbour_trials_bench_<backend>.json``
(``--tag`` to change).
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import results_file  # noqa: E402

from ffjax import shooting  # noqa: E402
from ffjax import solution as fs  # noqa: E402
from ffjax.study import random_pairs  # noqa: E402
from ffjax.system import preset  # noqa: E402


def instrument(rounds: list, slot_runs: list) -> None:
    """Record every neighbour round (``fs._shoot_robust``, called by ``_from_neighbours``
    alone) and every slot run (``fs.run_in_slots``: the caller's name, width, jobs, calls,
    and per call its wall time (host arrays out: the device's work done), its width (the
    narrower calls of a run's last lanes, ``SingleShooting.refill_tail``) and the slots
    still running after it)."""
    shoot_robust, run_in_slots = fs._shoot_robust, fs.run_in_slots

    def robust(static, lanes, x0, goals, z0, dl):
        t = time.perf_counter()
        z, residual, result, it = shoot_robust(static, lanes, x0, goals, z0, dl)
        ok = np.asarray(result) == shooting.RESULTS.successful
        rounds.append(dict(lanes=int(np.size(lanes)), solved=int(ok.sum()), wall_s=time.perf_counter() - t,
                           trials_solved=np.asarray(it)[ok].tolist(), trials_failed=np.asarray(it)[~ok].tolist()))
        return z, residual, result, it

    def slots(advance, state, width, jobs, x0, durations, trials, follow=None, tail=None):
        call_s, running, widths = [], [], []

        def counted(*args):
            t0 = time.perf_counter()
            out = advance(*args)
            call_s.append(time.perf_counter() - t0)
            running.append(int(np.sum(~np.asarray(out[1]))))
            widths.append(int(np.shape(args[0])[0]))
            return out

        t = time.perf_counter()
        run_in_slots(counted, state, width, jobs, x0, durations, trials, follow, tail)
        slot_runs.append(dict(caller=sys._getframe(1).f_code.co_name + " <- " + sys._getframe(2).f_code.co_name, width=int(width),
                              tail_width=None if tail is None else int(tail.width), jobs=len(jobs), calls=len(call_s),
                              wall_s=time.perf_counter() - t, call_s=call_s, running_after=running, call_widths=widths))

    fs._shoot_robust, fs.run_in_slots = robust, slots


def ffjax_functions(profiler: cProfile.Profile, top: int) -> list[dict]:
    """The ``top`` ffjax functions of most cumulative time in ``profiler``'s run: where the
    host waits (a host array of a device result blocks until the device has computed it,
    so the device's work shows in the function that first reads it)."""
    stats = pstats.Stats(profiler).stats
    rows = [dict(function=f"{os.path.relpath(path, os.path.dirname(HERE))}:{line}:{name}", calls=int(nc),
                 cumulative_s=float(ct), own_s=float(tt))
            for (path, line, name), (cc, nc, tt, ct, callers) in stats.items() if f"{os.sep}ffjax{os.sep}" in path]
    return sorted(rows, key=lambda r: -r["cumulative_s"])[:top]


def summary(trials: list) -> dict | None:
    if not trials:
        return None
    a = np.asarray(trials)
    p50, p90, p99 = np.percentile(a, [50, 90, 99])
    return dict(n=int(a.size), median=float(p50), p90=float(p90), p99=float(p99), max=int(a.max()))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=400)
    ap.add_argument("--seed", type=int, default=2)
    ap.add_argument("--slots", action="store_true", help="refilled slots, one vmapped call per stage (the GPU's way)")
    ap.add_argument("--repeat", type=int, default=1, help="solves of the same pairs; the later ones compiled")
    ap.add_argument("--no-tail", action="store_true", help="refill_tail=False: no narrower calls for a run's last lanes")
    ap.add_argument("--profile", type=int, default=0,
                    help="cProfile the last solve: its N ffjax functions of most cumulative time")
    ap.add_argument("--tag", default=None)
    args = ap.parse_args()
    rounds, slot_runs = [], []
    instrument(rounds, slot_runs)
    pts = random_pairs("planar2", args.n, args.seed).reshape(args.n, 2, -1)
    options = dict(refill=True, shoot_group=None) if args.slots else {}
    if args.no_tail:
        options["refill_tail"] = False
    solver = fs.SingleShooting(collocation="never", **options)
    solves, profile = [], None
    for k in range(args.repeat):
        rounds.clear()
        slot_runs.clear()
        profiler = cProfile.Profile() if args.profile and k == args.repeat - 1 else None
        t = time.perf_counter()
        if profiler is not None:
            profiler.enable()
        sol = fs.solve(preset("planar2"), pts[:, 0], pts[:, 1], 4.0, solver=solver)
        wall = time.perf_counter() - t
        if profiler is not None:
            profiler.disable()
            profile = ffjax_functions(profiler, args.profile)
        solves.append(dict(wall_s=wall, converged=int(np.asarray(sol.converged).sum()),
                           rounds=[dict({k: v for k, v in r.items() if not k.startswith("trials")},
                                        trials_solved=summary(r["trials_solved"]),
                                        trials_failed=summary(r["trials_failed"])) for r in rounds],
                           slot_runs=[dict(r) for r in slot_runs]))
        print(dict(wall_s=wall, converged=solves[-1]["converged"],
                   slot_runs=[(r["caller"], r["width"], r["jobs"], r["calls"], sum(w != r["width"] for w in r["call_widths"]),
                               round(r["wall_s"], 3)) for r in slot_runs]),
              flush=True)
    doc = dict(command="PYTHONPATH=. .venv/bin/python benchmarks/neighbour_trials_bench.py " + " ".join(sys.argv[1:]),
               backend=jax.default_backend(), devices=[str(d) for d in jax.devices()], n=args.n, seed=args.seed,
               slots=args.slots, refill_tail=not args.no_tail, wall_s_with_compilation=solves[0]["wall_s"], converged=solves[0]["converged"],
               rounds=solves[0]["rounds"], slot_runs=solves[0]["slot_runs"], later_solves=solves[1:],
               profile_of_last_solve=profile)
    print(json.dumps(dict(rounds=doc["rounds"]), indent=1))
    for row in profile or []:
        print(f"{row['cumulative_s']:9.3f} s {row['own_s']:8.3f} s own {row['calls']:7d} calls  {row['function']}")
    print(results_file.write(f"neighbour_trials_bench{'_' + args.tag if args.tag else ''}", doc))


if __name__ == "__main__":
    main()
