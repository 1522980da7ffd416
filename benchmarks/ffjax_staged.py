"""``ffjax.solve`` with a timer on every stage (for the benchmarks and the profile).

Calls the public ``ffjax.solve`` and, for the duration of the call, wraps the jitted
stages of ``ffjax.solution`` (``_prepare``: straight line + guess, ``_shoot`` or
``_shoot_in_slots``: single shooting, ``_continuation``: the robust mode's lanes, ``_from_neighbours``: the lanes the
continuation misses, from their nearest solved pairs, ``_collocate_failed``: the collocation
stage for the lanes those miss, ``_finalize``: trajectory, cost, open-loop check) so that
each blocks on its result and adds its wall time to its stage (stages called inside
another count as the outer one).  Host work (IK of the starts, validation, the converged
test) is ``total`` minus the stages.  The first call for a batch size includes
compilation; call again for run time.  ``compile`` in the times is the sum of jax's own
compile events during the call (tracing, lowering to MLIR, the backend's compilation), so
a single call gives its compile time apart too; with ``SingleShooting.compile_ahead`` the
events of the worker threads count as well, so that sum can exceed the call's wall time.  Nothing in ffjax changes: the wrappers and listener are
removed when the call returns.
"""

from __future__ import annotations

import contextlib
import functools
import time

import jax
import numpy as np

import ffjax
from ffjax import solution as fs

STAGES = ("_prepare", "_shoot", "_shoot_in_slots", "_continuation", "_from_neighbours", "_collocate_failed", "_finalize")
COMPILE_EVENTS = ("/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/jaxpr_to_mlir_module_duration",
                  "/jax/core/compile/backend_compile_duration")


def _stage_key(name: str) -> str:
    return {"_collocate_failed": "collocation", "_from_neighbours": "neighbours", "_shoot_in_slots": "shoot"}.get(
        name, name.strip("_"))


@contextlib.contextmanager
def _timed_stages(times: dict, first_shoot: dict):
    saved = {name: getattr(fs, name) for name in STAGES}
    depth = [0]

    def wrap(name, fn):
        @functools.wraps(fn)  # a compile_ahead.Ahead's jitted function with it
        def timed(*a, **k):
            outer = depth[0] == 0
            depth[0] += 1
            t = time.perf_counter()
            try:
                out = jax.block_until_ready(fn(*a, **k))
            finally:
                depth[0] -= 1
            if outer:
                times[_stage_key(name)] += time.perf_counter() - t
                if name in ("_shoot", "_shoot_in_slots") and "iterations" not in first_shoot:
                    first_shoot["iterations"] = np.asarray(out.iterations)
            return out
        return timed

    for name, fn in saved.items():
        setattr(fs, name, wrap(name, fn))
    try:
        yield
    finally:
        for name, fn in saved.items():
            setattr(fs, name, fn)


def timed_solve(system, starts: np.ndarray, goals: np.ndarray, duration: float, config: fs.SingleShooting) -> tuple[dict, dict]:
    """Returns (per-pair arrays, stage times in s).  ``starts``/``goals``: (B, n_task)."""
    tm = {_stage_key(name): 0.0 for name in STAGES}
    first = {}
    compile_s = [0.0]

    def on_compile(event, duration, **_):
        if event in COMPILE_EVENTS:
            compile_s[0] += duration

    jax.monitoring.register_event_duration_secs_listener(on_compile)
    t0 = time.perf_counter()
    try:
        with _timed_stages(tm, first):
            sol = ffjax.solve(system, starts, goals, duration, solver=config)
            jax.block_until_ready(sol)
    finally:
        jax.monitoring.unregister_event_duration_listener(on_compile)
    tm["total"] = time.perf_counter() - t0
    tm["host"] = tm["total"] - sum(tm[key] for key in {_stage_key(name) for name in STAGES})
    tm["compile"] = compile_s[0]
    path = np.asarray(sol.path)
    out = dict(converged=np.asarray(sol.converged), singular=np.asarray(sol.reference_singular), path=path,
               iterations=np.asarray(sol.iterations), shoot_iterations=first.get("iterations", np.zeros(1, int)),
               residual=np.asarray(sol.residual), cost_straight=np.asarray(sol.cost_straight),
               cost_optimal=np.where(np.asarray(sol.converged), np.asarray(sol.cost_optimal), np.nan),
               n_continuation=int(np.sum(path != 0)) if config.robust else 0, n_neighbour=int(np.sum(path == 6)),
               n_collocation=int(np.sum(path == 5)))
    return out, tm
