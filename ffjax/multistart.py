"""Multi-start: several extremals per pair, the best one reported.

The necessary conditions are local: an extremal found from the straight line can be a
local minimum (spec §2: one random planar2 pair has two extremals 4 % apart).  Here each
pair is first solved as usual; its unknowns ``z* = [lam(t0), nu]`` are then perturbed
component-wise, ``z_k = z* (1 + spread e_k)`` with ``e_k ~ N(0, 1)`` (a relative spread, as
the costates of positions and velocities differ by orders of magnitude), and the
``n_starts`` perturbed guesses of every pair are shot as one vmapped batch (one
compilation).  Each start keeps its own converged test; the best converged extremal per
pair is returned with the statistics of how many distinct extremals were met.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ffjax import ocp, shooting
from ffjax import solution as fs
from ffjax.constant import Constant
from ffjax.system import System

Array = jax.Array

# Two converged extremals are the same when their costs agree to this (relative); the
# solver's cost accuracy at 200 steps is about 1e-9 (step refinement, issue 3).
SAME_EXTREMAL = 1e-6


@dataclasses.dataclass(frozen=True)
class MultiStart:
    best: fs.Solution  # per pair: the lowest-cost converged extremal (or the default one)
    default_cost: np.ndarray  # (B,) cost of the default solve (NaN if unconverged)
    best_cost: np.ndarray  # (B,)
    n_converged_starts: np.ndarray  # (B,) converged perturbed starts
    n_extremals: np.ndarray  # (B,) distinct converged extremals, the default included
    improved: np.ndarray  # (B,) bool: a start found a cheaper extremal than the default


def solve_multistart(system: System, start, goal, duration: float = 4.0, *, n_starts: int = 8, spread: float = 0.3,
                     seed: int = 0, solver: fs.SingleShooting = fs.SingleShooting(), cost=ocp.torque_norm) -> MultiStart:
    """Default solve plus ``n_starts`` perturbed starts per pair (``start``, ``goal``: (B, n_task))."""
    if n_starts < 1 or not (spread > 0):
        raise ValueError(f"need n_starts >= 1 and spread > 0, got {n_starts}, {spread}")
    starts = np.atleast_2d(np.asarray(start, dtype=np.float64))
    goals = np.atleast_2d(np.asarray(goal, dtype=np.float64))
    b = starts.shape[0]
    default = fs.solve(system, starts, goals, duration, solver=solver, cost=cost)
    x0 = fs.validate_pairs(system, starts, goals, duration)
    z_star = np.asarray(default.unknowns)
    rng = np.random.default_rng(seed)
    z0 = np.repeat(z_star, n_starts, axis=0) * (1.0 + spread * rng.standard_normal((b * n_starts, z_star.shape[1])))
    rep = lambda a: jnp.asarray(np.repeat(np.asarray(a), n_starts, axis=0))  # noqa: E731
    # The time of motion traced, as ``fs.solve`` passes it: the default solve's programs.
    static = fs._Static(Constant(system), None, cost, None, solver)
    dur = jnp.full((b * n_starts,), float(duration))
    robust = dataclasses.replace(static, config=dataclasses.replace(solver, root=solver.robust_root))
    root = fs._shoot(rep(x0), rep(goals), jnp.asarray(z0), robust, None, dur)  # the continuation's compiled stage
    out = dict(z=np.asarray(root.z), residual=np.asarray(root.residual), result=np.asarray(root.result),
               iterations=np.asarray(root.iterations), path=np.full(b * n_starts, 3),
               singular=np.repeat(np.asarray(default.reference_singular), n_starts),
               cost_straight=rep(default.cost_straight), peak_straight=rep(default.peak_torque_straight))
    tried = fs._record(static, out, rep(x0), rep(goals), None, dur)  # the default solve's finalize
    conv = np.asarray(tried.converged).reshape(b, n_starts)
    costs = np.where(conv, np.asarray(tried.cost_optimal).reshape(b, n_starts), np.inf)
    d_cost = np.where(np.asarray(default.converged), np.asarray(default.cost_optimal), np.inf)
    k_best = np.argmin(costs, axis=1)
    c_best = costs[np.arange(b), k_best]
    improved = c_best < d_cost * (1.0 - SAME_EXTREMAL)
    pick = lambda a_def, a_try: np.where(  # noqa: E731
        improved.reshape((b,) + (1,) * (np.ndim(a_def) - 1)), np.asarray(a_try).reshape((b, n_starts) + np.shape(a_def)[1:])[np.arange(b), k_best],
        np.asarray(a_def))
    best = jax.tree.map(lambda d, t: jnp.asarray(pick(d, t)), default, tried)
    n_ext = np.array([_distinct(np.append(costs[i], d_cost[i])) for i in range(b)])
    return MultiStart(best=best, default_cost=np.where(np.isfinite(d_cost), d_cost, np.nan),
                      best_cost=np.where(improved, c_best, np.where(np.isfinite(d_cost), d_cost, np.nan)),
                      n_converged_starts=conv.sum(axis=1), n_extremals=n_ext, improved=improved)


def _distinct(costs: np.ndarray) -> int:
    """Number of distinct finite values (relative tolerance SAME_EXTREMAL)."""
    vals = np.sort(costs[np.isfinite(costs)])
    if vals.size == 0:
        return 0
    return 1 + int(np.sum(np.diff(vals) > SAME_EXTREMAL * vals[1:]))
