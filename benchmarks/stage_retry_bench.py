"""The planar collocation stage where its one shooting segment does not converge:
``no_retry`` (the stage without ``CollocationStage.retry_segments``) against ``default``
(``collocation_stage.default_stage``: once more on 8 graded segments from the same SQP
point) and ``stall_only`` (no retry; a stall test of 20 trials on the exact-Jacobian solve).
(Until be1d7e4 the default had no retry: ``stage_retry_bench_cpu_e9503bb.json`` names
it ``default`` and the retry with the stall test ``retry``.)

    PYTHONPATH=. .venv/bin/python benchmarks/stage_retry_bench.py [--n 1000] [--seed 0] [--lanes 12 345]

Without ``--lanes`` it finds the stage's lanes of the study ``ffjax study --n N --seed S``
itself: the pairs that single shooting and the continuation do not solve
(``SingleShooting(collocation="never")`` on all of them, one call).  ``no_retry`` runs
on every such lane; the other variants on those where it reached a KKT
point and its multiple shooting ended unconverged.  Each variant runs the stage
(``solve_by_collocation``, with the record's open-loop replay check) one lane after
another in this process; per lane: result, residual, LM + SQP iterations, segments, RK4
steps, cost of the extremal and wall time; per variant the total and the XLA compile time
inside it (jax's backend-compile events).  About 45 min for the 1,000 pairs on the 2-core
CPU.  Results: benchmarks/results/stage_retry_bench_<platform>.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

from ffjax.cli import cpu_devices, serial_lapack

serial_lapack()  # as the command line runs a study
cpu_devices()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
from jax._src import monitoring  # noqa: E402

from ffjax import collocation_stage as cs  # noqa: E402
from ffjax import shooting  # noqa: E402
from ffjax import solution as fs  # noqa: E402
from ffjax.study import random_pairs  # noqa: E402
from ffjax.system import planar2  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import results_file  # noqa: E402

DEFAULT = cs.default_stage(planar2())
NO_RETRY = dataclasses.replace(DEFAULT, retry_segments=0)
STALL = dataclasses.replace(NO_RETRY, exact_root=dataclasses.replace(DEFAULT.exact_root, stall_trials=20))
VARIANTS = {"no_retry": NO_RETRY, "default": DEFAULT, "stall_only": STALL}
COMPILE_SECONDS = [0.0]


def _on_event(event: str, seconds: float, **_) -> None:
    if event == "/jax/core/compile/backend_compile_duration":
        COMPILE_SECONDS[0] += seconds


def stage_static(stage: cs.CollocationStage, pairs: np.ndarray):
    """The solve's static options with the stage ``stage`` (planar2, T = 4 s) and the
    initial states of ``pairs``."""
    system = planar2()
    config = fs.SingleShooting(collocation_stage=stage)
    return fs._Static(fs.Constant(system), 4.0, fs.ocp.torque_norm, None, config), \
        fs.validate_pairs(system, pairs[:, :2], pairs[:, 2:], 4.0)


def solve_lane(static, x0: np.ndarray, pairs: np.ndarray, i: int) -> tuple[dict, float]:
    """The stage on pair ``i`` with the record's open-loop replay check, as the solve runs
    it: its output and the spec's cost of its extremal (NaN where unconverged)."""

    def replay_miss(y_nodes, t_nodes, shoot):
        lane = fs._lane_record(shoot, x0[i], pairs[i, 2:], y_nodes, t_nodes)
        return max(float(lane[3]), float(lane[4]))

    r = cs.solve_by_collocation(static, x0[i], pairs[i, :2], pairs[i, 2:], 4.0, replay_miss)
    if r["result"] != shooting.RESULTS.successful:
        return r, np.nan
    record = fs._lane_record(fs.with_mesh(static, steps=r["steps"]), x0[i], pairs[i, 2:], r["y_nodes"], r["t_nodes"])
    return r, float(record[1])  # u^T u / 2 integrated


def run_variant(name: str, pairs: np.ndarray, indices: list[int]) -> dict:
    static, x0 = stage_static(VARIANTS[name], pairs)
    rows, compile0, t_all = [], COMPILE_SECONDS[0], time.perf_counter()
    for i in indices:
        t0 = time.perf_counter()
        r, cost = solve_lane(static, x0, pairs, i)
        seconds = time.perf_counter() - t0
        rows.append(dict(pair=int(i), result=shooting.RESULTS.names[int(r["result"])], residual=float(r["residual"]),
                         shooting=bool(np.isfinite(r["start_residual"])), collocation=r["collocation_result"],
                         iterations=int(r["iterations"]), segments=int(r.get("segments", cs.PLANAR_SEGMENTS)),
                         steps=int(r["steps"]), cost=cost, seconds=round(seconds, 2)))
        print(name, rows[-1], flush=True)
    return dict(variant=name, pairs=rows, seconds=round(time.perf_counter() - t_all, 1),
                compile_seconds=round(COMPILE_SECONDS[0] - compile0, 1),
                converged=sum(row["result"] == "successful" for row in rows))


def stage_lanes(pairs: np.ndarray) -> tuple[list[int], float]:
    """The pairs single shooting and the continuation leave unconverged, and the seconds."""
    t0 = time.perf_counter()
    sol = fs.solve(planar2(), pairs[:, :2], pairs[:, 2:], 4.0, solver=fs.SingleShooting(collocation="never"))
    return [int(i) for i in np.flatnonzero(~np.asarray(sol.converged))], time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--lanes", type=int, nargs="+", default=None, help="the stage's lanes (default: found)")
    args = ap.parse_args()
    monitoring.register_event_duration_secs_listener(_on_event)
    pairs = random_pairs("planar2", args.n, args.seed)
    found = None
    lanes = args.lanes
    if lanes is None:
        lanes, seconds = stage_lanes(pairs)
        found = dict(lanes=len(lanes), seconds=round(seconds, 1))
        print(f"{len(lanes)} of {args.n} pairs left to the stage by single shooting and the continuation "
              f"({seconds:.0f} s)", flush=True)
    runs = [run_variant("no_retry", pairs, lanes)]
    # Where multiple shooting ran and ended unconverged (the SQP reached a KKT point).
    stalled = [row["pair"] for row in runs[0]["pairs"] if row["result"] != "successful" and row["shooting"]]
    print("unconverged after multiple shooting:", stalled, flush=True)
    if stalled:
        runs += [run_variant(name, pairs, stalled) for name in ("default", "stall_only")]
    for run in runs:
        print(f"{run['variant']}: {run['converged']} of {len(run['pairs'])} converged, {run['seconds']} s "
              f"({run['compile_seconds']} s XLA compile)")
    path = results_file.write("stage_retry_bench", dict(
        command="benchmarks/stage_retry_bench.py " + " ".join(sys.argv[1:]), n=args.n, seed=args.seed,
        found=found, stalled=stalled, runs=runs))
    print("wrote", path)


if __name__ == "__main__":
    main()
