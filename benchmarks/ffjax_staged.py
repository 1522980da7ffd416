"""``ffjax.solve`` with a timer on every stage (for the benchmarks and the profile).

Calls the public ``ffjax.solve`` and, for the duration of the call, wraps the jitted
stages of ``ffjax.solution`` (``_prepare``: straight line + guess, ``_shoot``: single
shooting, ``_continuation``: the robust mode's lanes, ``_finalize``: trajectory, cost,
open-loop check) so that each blocks on its result and adds its wall time to its stage
(stages called inside the continuation count as continuation).  Host work (IK of the
starts, validation, the converged test) is ``total`` minus the stages.  The first call for
a batch size includes compilation; call again for run time.  Nothing in ffjax changes:
the wrappers are removed when the call returns.
"""

from __future__ import annotations

import contextlib
import time

import jax
import numpy as np

import ffjax
from ffjax import solution as fs

STAGES = ("_prepare", "_shoot", "_continuation", "_finalize")


@contextlib.contextmanager
def _timed_stages(times: dict, first_shoot: dict):
    saved = {name: getattr(fs, name) for name in STAGES}
    depth = [0]

    def wrap(name, fn):
        def timed(*a, **k):
            outer = depth[0] == 0
            depth[0] += 1
            t = time.perf_counter()
            try:
                out = jax.block_until_ready(fn(*a, **k))
            finally:
                depth[0] -= 1
            if outer:
                times[name.strip("_")] += time.perf_counter() - t
                if name == "_shoot" and "iterations" not in first_shoot:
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
    tm = {name.strip("_"): 0.0 for name in STAGES}
    first = {}
    t0 = time.perf_counter()
    with _timed_stages(tm, first):
        sol = ffjax.solve(system, starts, goals, duration, solver=config)
        jax.block_until_ready(sol)
    tm["total"] = time.perf_counter() - t0
    tm["host"] = tm["total"] - sum(tm[name.strip("_")] for name in STAGES)
    path = np.asarray(sol.path)
    out = dict(converged=np.asarray(sol.converged), singular=np.asarray(sol.reference_singular), path=path,
               iterations=np.asarray(sol.iterations), shoot_iterations=first.get("iterations", np.zeros(1, int)),
               residual=np.asarray(sol.residual), cost_straight=np.asarray(sol.cost_straight),
               cost_optimal=np.where(np.asarray(sol.converged), np.asarray(sol.cost_optimal), np.nan),
               n_continuation=int(np.sum(path != 0)) if config.robust else 0)
    return out, tm
