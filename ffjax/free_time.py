"""Free final time: the time of motion as an unknown (the optimal time of motion the paper
leaves to Rybus 2016).

The cost gets a price per second, ``J = int (L + w) dt`` with ``w > 0`` (without it a
torque-type cost falls for ever as ``T`` grows: the problem has no optimum).  The
necessary conditions add one unknown, ``T``, and one condition: with fixed goals and an
autonomous problem, ``H(tf) = L + w + lam^T g = 0`` at the final time.  The shooting
unknowns become ``z = [lam(t0), nu, T]``.

Its Jacobian needs no extra integration: ``d y(tf) / dT`` is the state-costate right-hand
side at ``tf`` (the flow from fixed initial values), so one finite-difference sweep over
``lam(t0)`` (as in :mod:`ffjax.shooting`) plus autodiff of the end conditions gives all of
it.  ``T`` is kept inside ``bounds``: a solve whose ``T`` ends on a bound does not meet
``H(tf) = 0`` and is not converged.
"""

from __future__ import annotations

import dataclasses
import functools
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from ffjax import ocp, shooting
from ffjax import solution as fs
from ffjax.constant import Constant
from ffjax.system import System

Array = jax.Array


def end_conditions(problem: ocp.Problem, y_f: Array, nu: Array, tf, time_weight: float) -> Array:
    """``[psi(x(tf)); lam(tf) - (d psi/dx)^T nu; H(tf) + w]`` from the final ``y = [x, lam]``."""
    nx = problem.n_state
    x_f, lam_f = y_f[:nx], y_f[nx:]
    u = ocp.optimal_control(problem, x_f, lam_f, tf)
    h = ocp.hamiltonian(problem, x_f, u, lam_f, tf) + time_weight
    return jnp.concatenate([ocp.terminal_function(problem, x_f), lam_f - ocp.transversality(problem, x_f, nu), h[None]])


def residual_and_jacobian(problem: ocp.Problem, z: Array, steps: int, time_weight: float, bounds) -> tuple[Array, Array]:
    """The free-time shooting residual and its dense Jacobian in ``z = [lam0, nu, T]``."""
    nx, p = problem.n_state, problem.n_terminal
    lam0, nu = z[:nx], z[nx : nx + p]
    tf = jnp.clip(z[-1], bounds[0], bounds[1])
    at_tf = dataclasses.replace(problem, duration=tf)
    y_f, dy = shooting.flow_and_sensitivity(at_tf, lam0, steps, difference=True)
    dy_dt = ocp.extremal_rhs_function(at_tf)(tf, y_f)
    r = end_conditions(at_tf, y_f, nu, tf, time_weight)
    j_y, j_nu, j_t = jax.jacfwd(end_conditions, argnums=(1, 2, 3))(at_tf, y_f, nu, tf, time_weight)
    inside = (z[-1] > bounds[0]) & (z[-1] < bounds[1])
    col_t = jnp.where(inside, j_y @ dy_dt + j_t, 0.0)
    return r, jnp.concatenate([j_y @ dy, j_nu, col_t[:, None]], axis=1)


@functools.partial(jax.jit, static_argnames=("static", "time_weight", "bounds"))
def _shoot_free(x0: Array, goals: Array, z0: Array, static: fs._Static, time_weight: float, bounds: tuple):
    config = static.config

    def one(x, g, z):
        p = static.problem(x, g)
        fun_and_jac = lambda zz: residual_and_jacobian(p, zz, config.steps, time_weight, bounds)  # noqa: E731
        return shooting.levenberg_marquardt(None, z, config.root, fun_and_jac)

    return fs._over_batch(one, x0, goals, z0)


def solve_free_time(system: System, start, goal, *, time_weight: float, time_guess: float = 4.0, bounds=None,
                    solver: fs.SingleShooting = fs.SingleShooting(), cost=ocp.torque_norm) -> fs.Solution:
    """Optimal transfer with the time of motion free, cost ``int (L + time_weight) dt``.

    Starts from the fixed-time optimum at ``time_guess`` (:func:`ffjax.solve`, which also
    gives ``cost_straight`` at that time), then solves for ``[lam0, nu, T]`` with
    ``H(tf) = 0``.  ``bounds``: (T_min, T_max), default (time_guess / 4, 4 time_guess).
    The returned :class:`~ffjax.solution.Solution` has the optimal time in ``duration``,
    ``objective = int L dt`` (add ``time_weight * duration`` for ``J``) and the residual of
    all the conditions including ``H(tf) = 0``."""
    if not (np.isfinite(time_weight) and time_weight > 0):
        raise ValueError(f"time_weight must be > 0 (with w = 0 the time of motion has no optimum), got {time_weight}")
    lo, hi = (0.25 * time_guess, 4.0 * time_guess) if bounds is None else (float(bounds[0]), float(bounds[1]))
    if not (0.0 < lo < time_guess < hi):
        raise ValueError(f"bounds must satisfy 0 < T_min < time_guess < T_max, got {(lo, hi)} and {time_guess}")
    starts = np.atleast_2d(np.asarray(start, dtype=np.float64))
    goals = np.atleast_2d(np.asarray(goal, dtype=np.float64))
    single = np.asarray(start).ndim == 1
    fixed = fs.solve(system, starts, goals, time_guess, solver=solver, cost=cost)
    if not np.all(np.asarray(fixed.converged)):
        warnings.warn("the fixed-time start did not converge on every pair; those pairs start from their last iterate",
                      stacklevel=2)
    x0 = fs.validate_pairs(system, starts, goals, time_guess)
    static = fs._Static(Constant(system), float(time_guess), cost, None, solver)
    z0 = jnp.concatenate([fixed.unknowns, jnp.full((starts.shape[0], 1), time_guess)], axis=1)
    root = _shoot_free(jnp.asarray(x0), jnp.asarray(goals), z0, static, float(time_weight), (lo, hi))
    t_opt = np.asarray(root.z[:, -1])
    out = dict(z=np.asarray(root.z[:, :-1]), residual=np.asarray(root.residual), result=np.asarray(root.result),
               iterations=np.asarray(fixed.iterations) + np.asarray(root.iterations),
               path=np.where(np.asarray(fixed.converged), np.asarray(fixed.path), -1),
               singular=np.asarray(fixed.reference_singular), cost_straight=fixed.cost_straight,
               peak_straight=fixed.peak_torque_straight)
    inside = (t_opt > lo) & (t_opt < hi)
    out["result"] = np.where(inside, out["result"], shooting.RESULTS.stagnated)
    sol = fs._record(static, out, jnp.asarray(x0), jnp.asarray(goals), None, jnp.asarray(np.clip(t_opt, lo, hi)),
                     paper_reference=False)
    return jax.tree.map(lambda a: a[0], sol) if single else sol
