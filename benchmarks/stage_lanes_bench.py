"""Where the planar collocation stage spends its time, lane by lane, and what a bound on
its multiple-shooting start (``CollocationStage.give_up_start``) saves and loses.

    PYTHONPATH=. .venv/bin/python benchmarks/stage_lanes_bench.py [--variants unbounded bounded] [--give-up 100]
        [--pairs-from benchmarks/results/compare_cpu.json] [--lanes 792 886]

Pairs: those of ``--pairs-from`` (a record with a ``pairs`` list of ``[start, goal]`` rows,
default the compare table's 1,000), else ``random_pairs("planar2", --n, --seed)``.  Without
``--lanes`` it finds the stage's lanes itself: the pairs single shooting and the
continuation leave unconverged (``SingleShooting(collocation="never")`` on all of them,
one call, about 20 min for 1,000 pairs on the 2-core CPU).  Each variant runs the stage
(``solve_by_collocation`` with the record's open-loop replay check, as ``ffjax.solve``
runs it) on every lane, one after another in this process: ``unbounded`` (the stage
without the bound, ``give_up_start = inf``) and ``bounded`` (``give_up_start = --give-up``).
Per lane: result, residual, the start's max |r| and RK4 steps, intervals, segments, LM +
SQP iterations, cost of the extremal, wall time, and the seconds until multiple shooting
started (from the stage's log record); per variant the total and jax's compile events
inside it.  The first lane of a variant pays the compilations its options share with the
others.  Results: benchmarks/results/stage_lanes_bench_<platform>.json
(``stage_lanes_bench_<tag>_<platform>.json`` with ``--tag``).  2026-12-23: the compare
table's lanes (default pairs) and the study's (``--pairs-from '' --n 1000 --seed 0
--variants bounded --tag study``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import sys
import time

from ffjax.cli import cpu_devices, serial_lapack

serial_lapack()  # as the command line runs a study
cpu_devices()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from ffjax import collocation_stage as cs  # noqa: E402
from ffjax import shooting  # noqa: E402
from ffjax.study import random_pairs  # noqa: E402
from ffjax.system import planar2  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import results_file  # noqa: E402
from ffjax_staged import COMPILE_EVENTS  # noqa: E402  (tracing, lowering, backend compilation)
from stage_retry_bench import solve_lane, stage_lanes, stage_static  # noqa: E402

COMPILE_SECONDS = [0.0]


def _on_event(event: str, seconds: float, **_) -> None:
    if event in COMPILE_EVENTS:
        COMPILE_SECONDS[0] += seconds


class _ShootingStart(logging.Handler):
    """The time of the stage's record that multiple shooting starts, and every stage record
    on stdout (with the seconds since the lane began)."""

    def __init__(self):
        super().__init__(logging.INFO)
        self.lane_start, self.shooting_start = 0.0, None

    def emit(self, record: logging.LogRecord) -> None:
        now = time.perf_counter()
        message = record.getMessage()
        if message.startswith("multiple shooting: ") and "RK4 steps" in message and self.shooting_start is None:
            self.shooting_start = now
        print(f"  [{now - self.lane_start:7.1f} s] {message}", flush=True)


def run_variant(name: str, stage: cs.CollocationStage, pairs: np.ndarray, indices: list[int],
                handler: _ShootingStart) -> dict:
    static, x0 = stage_static(stage, pairs)
    rows, compile0, t_all = [], COMPILE_SECONDS[0], time.perf_counter()
    for i in indices:
        handler.lane_start, handler.shooting_start = time.perf_counter(), None
        c0 = COMPILE_SECONDS[0]
        r, cost = solve_lane(static, x0, pairs, i)
        seconds = time.perf_counter() - handler.lane_start
        to_shooting = None if handler.shooting_start is None else round(handler.shooting_start - handler.lane_start, 2)
        rows.append(dict(pair=int(i), result=shooting.RESULTS.names[int(r["result"])], residual=float(r["residual"]),
                         start_residual=float(r["start_residual"]), steps=int(r["steps"]),
                         intervals=int(r["intervals"]), mesh_error=float(r["mesh_error"]),
                         collocation=r["collocation_result"], gave_up=bool(r.get("gave_up", False)),
                         iterations=int(r["iterations"]), segments=int(r.get("segments", stage.segments)), cost=cost,
                         seconds=round(seconds, 2), seconds_to_shooting=to_shooting,
                         compile_seconds=round(COMPILE_SECONDS[0] - c0, 1)))
        print(name, rows[-1], flush=True)
    return dict(variant=name, give_up_start=stage.give_up_start, pairs=rows,
                seconds=round(time.perf_counter() - t_all, 1), compile_seconds=round(COMPILE_SECONDS[0] - compile0, 1),
                converged=sum(row["result"] == "successful" for row in rows))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs-from", default=os.path.join(results_file.RESULTS, "compare_cpu.json"),
                    help="a JSON record with a 'pairs' list ('' for random pairs of --n and --seed)")
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--lanes", type=int, nargs="+", default=None, help="the stage's lanes (default: found)")
    ap.add_argument("--variants", nargs="+", choices=("unbounded", "bounded"), default=["unbounded", "bounded"])
    ap.add_argument("--tag", default="", help="results file stage_lanes_bench_<tag>_<platform>.json")
    ap.add_argument("--give-up", type=float, default=cs.default_stage(planar2()).give_up_start,
                    help="give_up_start of the bounded variant")
    args = ap.parse_args()
    jax.monitoring.register_event_duration_secs_listener(_on_event)
    handler = _ShootingStart()
    stage_log = logging.getLogger("ffjax.collocation_stage")
    stage_log.addHandler(handler)
    stage_log.setLevel(logging.INFO)
    if args.pairs_from:
        with open(args.pairs_from) as fh:
            pairs = np.asarray(json.load(fh)["pairs"], dtype=np.float64)
    else:
        pairs = random_pairs("planar2", args.n, args.seed)
    found, lanes = None, args.lanes
    if lanes is None:
        lanes, seconds = stage_lanes(pairs)
        found = dict(lanes=lanes, seconds=round(seconds, 1))
        print(f"{len(lanes)} of {len(pairs)} pairs left to the stage by single shooting and the continuation "
              f"({seconds:.0f} s): {lanes}", flush=True)
    default = cs.default_stage(planar2())
    stages = dict(unbounded=dataclasses.replace(default, give_up_start=float("inf")),
                  bounded=dataclasses.replace(default, give_up_start=args.give_up))
    runs = [run_variant(name, stages[name], pairs, lanes, handler) for name in args.variants]
    for run in runs:
        print(f"{run['variant']} (give_up_start {run['give_up_start']}): {run['converged']} of {len(run['pairs'])} "
              f"converged, {run['seconds']} s ({run['compile_seconds']} s compile events)")
    path = results_file.write("stage_lanes_bench" + (f"_{args.tag}" if args.tag else ""), dict(
        command="benchmarks/stage_lanes_bench.py " + " ".join(sys.argv[1:]), pairs_from=args.pairs_from,
        n=len(pairs), seed=None if args.pairs_from else args.seed, found=found, runs=runs))
    print("wrote", path)


if __name__ == "__main__":
    main()
