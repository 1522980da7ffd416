"""ffjax's batched solve with a timer on every stage (for the benchmarks and the profile).

The same pipeline as ``ffjax.solution._solve_batch`` (straight line + guess, single
shooting, continuation for failed or singular lanes when ``robust``, finalize with the
open-loop check), calling its jitted stages one by one and blocking after each, so the
time splits into ``prepare`` / ``shoot`` / ``continuation`` / ``finalize``.  The first call
for a batch size includes the compilation of each stage; call twice and take the second
for run time.  Results are the same as ``ffjax.solve`` (same stages, same host logic).
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from ffjax import shooting
from ffjax import solution as fs
from ffjax.constant import Constant


def timed_solve(system, starts: np.ndarray, goals: np.ndarray, duration: float, config: fs.SingleShooting) -> tuple[dict, dict]:
    """Returns (per-pair arrays, stage times in s).  ``starts``/``goals``: (B, n_task)."""
    tm = {}
    t0 = time.perf_counter()
    x0 = fs.validate_pairs(system, starts, goals, float(duration))  # IK of the starts (host)
    static = fs._Static(Constant(system), float(duration), fs.ocp.torque_norm, True, config)
    x0j, sj, gj = (jnp.asarray(a) for a in (x0, starts, goals))
    tm["host_ik"] = time.perf_counter() - t0

    t = time.perf_counter()
    cost_s, peak_s, singular, z0 = jax.block_until_ready(fs._prepare(x0j, sj, gj, static))
    tm["prepare"] = time.perf_counter() - t
    t = time.perf_counter()
    root = jax.block_until_ready(fs._shoot(x0j, gj, z0, static))
    tm["shoot"] = time.perf_counter() - t
    z = np.array(root.z)
    residual = np.array(root.residual)
    result = np.array(root.result)
    iters = np.array(root.iterations)
    singular = np.array(singular)
    ok = (result == shooting.RESULTS.successful) & ~singular
    path = np.where(ok, 0, -1)
    n_cont = 0
    t = time.perf_counter()
    if config.robust and not np.all(ok):
        lanes = np.flatnonzero(~ok)
        n_cont = int(lanes.size)
        zc, rc, resc, itc, okc = fs._continuation(static, np.asarray(x0), np.asarray(starts), np.asarray(goals), lanes)
        z[lanes] = np.where(okc[:, None], zc, z[lanes])
        residual[lanes] = np.where(okc, rc, residual[lanes])
        result[lanes] = np.where(okc, resc, result[lanes])
        iters[lanes] = iters[lanes] + itc
        path[lanes] = np.where(okc, 1, -1)
    tm["continuation"] = time.perf_counter() - t
    t = time.perf_counter()
    cost_o, peak_o, pos_err, vel_err, _ = jax.block_until_ready(fs._finalize(x0j, gj, jnp.asarray(z), static))
    tm["finalize"] = time.perf_counter() - t
    conv = (result == shooting.RESULTS.successful) & (residual <= config.root.tol) \
        & (np.asarray(pos_err) <= config.check_tol) & (np.asarray(vel_err) <= config.check_tol)
    tm["total"] = time.perf_counter() - t0
    out = dict(converged=conv, singular=singular, path=path, iterations=iters,
               shoot_iterations=np.asarray(root.iterations), residual=residual,
               cost_straight=np.where(singular, np.nan, np.asarray(cost_s)),
               cost_optimal=np.where(conv, np.asarray(cost_o), np.nan), n_continuation=n_cont)
    return out, tm
