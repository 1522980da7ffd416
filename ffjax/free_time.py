"""Free final time: the time of motion as an unknown (the optimal time of motion the paper
leaves to Rybus 2016).

The cost gets a price per second, ``J = int (L + w) dt`` with ``w > 0`` (without it a
torque-type cost falls for ever as ``T`` grows: the problem has no optimum).  The
necessary conditions add one unknown, ``T``, and one condition: with fixed goals,
``H(tf) = L + w + lam^T g = 0`` at the final time.  For the capture of a moving target
(:mod:`ffjax.target`: the grasp point's position and velocity at ``tf`` are the goals)
the terminal function depends on ``tf`` explicitly and the condition is
``H(tf) + nu^T d psi / d tf = 0``, that derivative by autodiff.  The shooting unknowns
become ``z = [lam(t0), nu, T]``.

:func:`solve_free_time` solves them as fixed-time solves nested in a secant iteration on
``T`` (robust, one compilation).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from ffjax import ocp, shooting
from ffjax import solution as fs
from ffjax.constant import Constant
from ffjax.system import System
from ffjax.target import LinearTarget
from ffjax.target import state as target_state

Array = jax.Array


def _terminal_at(problem: ocp.Problem, x: Array, t, target) -> Array:
    """``psi(x, t)`` with the goals where the target is at ``t``."""
    goal, goal_velocity = target_state(target, t)
    return ocp.terminal_function(dataclasses.replace(problem, goal=goal, goal_velocity=goal_velocity), x)


def end_conditions(problem: ocp.Problem, y_f: Array, nu: Array, tf, time_weight: float, target=None) -> Array:
    """``[psi(x(tf)); lam(tf) - (d psi/dx)^T nu; H(tf) + w (+ nu^T d psi/d tf)]`` from the
    final ``y = [x, lam]``; with a ``target`` the problem's goals are its state at ``tf``."""
    nx = problem.n_state
    x_f, lam_f = y_f[:nx], y_f[nx:]
    u = ocp.optimal_control(problem, x_f, lam_f, tf)
    h = ocp.hamiltonian(problem, x_f, u, lam_f, tf) + time_weight
    psi = ocp.terminal_function(problem, x_f)
    if target is not None:
        tf = jnp.asarray(tf, x_f.dtype)
        psi, dpsi_dt = jax.jvp(lambda t: _terminal_at(problem, x_f, t, target), (tf,), (jnp.ones_like(tf),))
        h = h + jnp.dot(nu, dpsi_dt)
    return jnp.concatenate([psi, lam_f - ocp.transversality(problem, x_f, nu), h[None]])


@functools.partial(jax.jit, static_argnames=("static", "time_weight"))
def _conditions(x0: Array, goals: Array, z: Array, durations: Array, static: fs._Static, time_weight: float,
                targets=None) -> Array:
    """The free-time end conditions (``end_conditions``) at ``z = [lam0, nu]`` and ``T``, per
    pair (with ``targets``, one per pair, the goals are theirs at ``T``)."""
    config = static.config

    def one(x, g, zz, tf, target):
        gv = None
        if target is not None:
            g, gv = target_state(target, tf)
        p = static.problem(x, g, gv, duration=tf)
        y_f = shooting.integrate_extremal(p, zz[: p.n_state], fs.shooting_steps(config), method=config.shooting_method)
        return end_conditions(p, y_f, zz[p.n_state :], tf, time_weight, target)

    return fs._over_batch(one, x0, goals, z, durations, targets)


@jax.jit
def _target_states(targets, t: Array) -> tuple[Array, Array]:
    return jax.vmap(target_state)(targets, t)


def _per_pair_targets(target, b: int, n_task: int):
    """The targets stacked on a leading pair axis: one target (shared, repeated) or a list
    of ``b`` of one kind, each with a position of shape (n_task,)."""
    many = isinstance(target, (list, tuple))
    targets = list(target) if many else [target]
    if many and len(targets) != b:
        raise ValueError(f"give one target for all pairs or a list of {b} (one per pair), got {len(targets)}")
    for tg in targets:
        if not callable(getattr(tg, "position", None)):
            raise TypeError(f"a target needs a position(t) method (ffjax.target), got {tg!r}")
        shape = jax.eval_shape(tg.position, jnp.zeros((), jnp.float64)).shape
        if shape != (n_task,):
            raise ValueError(f"a target's position must have shape ({n_task},), got {shape}")
    if not many:
        targets = targets * b
    try:
        return jax.tree.map(lambda *leaves: jnp.stack([jnp.asarray(a, jnp.float64) for a in leaves]), *targets)
    except (TypeError, ValueError) as err:
        raise ValueError(f"the per-pair targets must be of one kind with fields of one shape ({err})") from None


def solve_free_time(system: System, start, goal=None, *, time_weight: float, time_guess: float = 4.0, bounds=None,
                    solver: fs.SingleShooting = fs.SingleShooting(), cost=ocp.torque_norm,
                    max_time_iterations: int = 12, goal_velocity=None, goal_time: float | None = None,
                    target=None) -> fs.Solution:
    """Optimal transfer with the time of motion free, cost ``int (L + time_weight) dt``.

    ``T`` is found by the secant method on ``g(T) = H(tf) + w`` where every evaluation is a
    fixed-time solve warm-started from the previous one (one compilation: the time of
    motion is per-pair data of the stages).  The first step uses the torque-cost scaling
    ``c(T) ~ C / T^3`` of rest-to-rest transfers: ``T1 = (3 c(T0) T0^3 / w)^(1/4)``.
    (A joint Levenberg-Marquardt on ``[lam0, nu, T]``, with ``d y(tf)/dT`` the right-hand
    side at ``tf``, stalled at T = 3.70 s, residual 5e-3, on the planar2 paper pair with
    w = 0.01, 30 iterations from T = 4 s; the nested iteration is used instead.)  Each fixed-time solve meets its own conditions to
    the solver tolerance; the reported ``residual`` is the largest violation of *all* the
    conditions at the final ``(lam0, nu, T)``, ``H(tf) + w`` included.

    Capture of a moving target: ``target`` (:mod:`ffjax.target`: one for all pairs, or a
    list of one per pair) instead of ``goal``; the end-effector meets the grasp point's
    position and velocity at the free ``T``, and ``g(T)`` gets ``nu^T d psi / d tf``.
    ``goal_velocity`` with ``goal`` is the grasp point drifting at that constant velocity
    through ``goal`` at ``goal_time`` (default ``time_guess``;
    :class:`~ffjax.target.LinearTarget`).  The grasp point must be reachable at
    ``time_guess``; a ``T`` where it is not ends unconverged.

    Starts from the fixed-time optimum at ``time_guess`` (:func:`ffjax.solve`, which also
    gives ``cost_straight`` at that time for fixed goals).  ``bounds``: (T_min, T_max),
    default (time_guess / 4, 4 time_guess); a pair whose ``T`` would leave them is not
    converged.  The returned :class:`~ffjax.solution.Solution` has the optimal time in
    ``duration`` and ``objective = int L dt`` (add ``time_weight * duration`` for ``J``)."""
    if not (np.isfinite(time_weight) and time_weight > 0):
        raise ValueError(f"time_weight must be > 0 (with w = 0 the time of motion has no optimum), got {time_weight}")
    lo, hi = (0.25 * time_guess, 4.0 * time_guess) if bounds is None else (float(bounds[0]), float(bounds[1]))
    if not (0.0 < lo < time_guess < hi):
        raise ValueError(f"bounds must satisfy 0 < T_min < time_guess < T_max, got {(lo, hi)} and {time_guess}")
    if (goal is None) == (target is None):
        raise ValueError("give exactly one of goal (a fixed or drifting grasp point) or target (ffjax.target)")
    if target is not None and goal_velocity is not None:
        raise ValueError("goal_velocity goes with goal; a target has its own velocity")
    if goal_time is not None and goal_velocity is None:
        raise ValueError("goal_time goes with goal_velocity (the time the drifting grasp point is at goal)")
    starts = np.atleast_2d(np.asarray(start, dtype=np.float64))
    single = np.asarray(start).ndim == 1
    b = starts.shape[0]
    if goal is not None:
        goals = fs._per_pair("goal", goal, b, system.n_task)
        if goal_velocity is not None:
            gv = fs._per_pair("goal_velocity", goal_velocity, b, system.n_task)
            t_goal = float(time_guess if goal_time is None else goal_time)
            target = [LinearTarget(jnp.asarray(g - v * t_goal), jnp.asarray(v)) for g, v in zip(goals, gv)]
    targets = None if target is None else _per_pair_targets(target, b, system.n_task)

    def goals_at(t):
        if targets is None:
            return goals, None
        g, v = _target_states(targets, jnp.asarray(np.broadcast_to(t, (b,)), jnp.float64))
        return np.asarray(g), np.asarray(v)

    goals0, gv0 = goals_at(time_guess)
    fixed = fs.solve(system, starts, goals0, time_guess, solver=solver, cost=cost, goal_velocity=gv0)
    x0 = jnp.asarray(fs.validate_pairs(system, starts, goals0, time_guess))
    # The time of motion traced (every stage below is given it), as `fs.solve` passes it.
    static = fs._Static(Constant(system), None, cost, None, solver)
    w = float(time_weight)

    def conditions(z, t):  # with targets, ``_conditions`` takes the goals at ``t`` from them
        return np.asarray(_conditions(x0, jnp.asarray(goals0), jnp.asarray(z), jnp.asarray(t), static, w, targets))

    alive = np.asarray(fixed.converged).copy()
    z = np.asarray(fixed.unknowns).copy()
    iterations = np.asarray(fixed.iterations).copy()
    t_prev = np.full(b, float(time_guess))
    g_prev = conditions(z, t_prev)[:, -1]
    c0 = np.asarray(fixed.objective)
    t_now = np.clip((3.0 * np.maximum(c0, 1e-300) * t_prev**3 / w) ** 0.25, lo, hi)
    t_now = np.where(np.isfinite(t_now), t_now, t_prev)
    # A first step clipped onto the guess would give the secant no slope.
    t_now = np.where(t_now == t_prev, np.where(1.05 * t_prev < hi, 1.05 * t_prev, 0.95 * t_prev), t_now)
    g_now = g_prev
    for _ in range(max_time_iterations):
        g, v = goals_at(t_now)
        root = fs._shoot(x0, jnp.asarray(g), jnp.asarray(z), static, None if v is None else jnp.asarray(v),
                         jnp.asarray(t_now))
        good = np.asarray(root.result) == shooting.RESULTS.successful
        iterations += np.where(alive, np.asarray(root.iterations), 0)
        alive &= good
        z = np.where(alive[:, None], np.asarray(root.z), z)
        g_now = conditions(z, t_now)[:, -1]
        if np.all(~alive | (np.abs(g_now) <= solver.root.tol)):
            break
        slope = (g_now - g_prev) / np.where(t_now != t_prev, t_now - t_prev, np.inf)
        step = np.divide(-g_now, slope, out=np.zeros_like(g_now), where=(slope != 0) & np.isfinite(slope))
        t_prev, g_prev = t_now, g_now
        # Secant step, at most half the current time either way, then inside the bounds.
        t_now = np.where(alive & (np.abs(g_now) > solver.root.tol),
                         np.clip(t_now + np.clip(step, -0.5 * t_now, 0.5 * t_now), lo, hi), t_now)
    r = conditions(z, t_now)
    residual = np.max(np.abs(r), axis=1)
    inside = (t_now > lo) & (t_now < hi)
    result = np.where(~alive, shooting.RESULTS.nonfinite,
                      np.where(inside & (residual <= solver.root.tol), shooting.RESULTS.successful,
                               shooting.RESULTS.max_steps_reached))
    out = dict(z=z, residual=np.where(np.isfinite(residual), residual, np.inf), result=result, iterations=iterations,
               path=np.where(alive, np.asarray(fixed.path), -1), singular=np.asarray(fixed.reference_singular),
               cost_straight=fixed.cost_straight, peak_straight=fixed.peak_torque_straight)
    g, v = goals_at(t_now)
    sol = fs._record(static, out, x0, jnp.asarray(g), None if v is None else jnp.asarray(v), jnp.asarray(t_now),
                     paper_reference=False)
    return jax.tree.map(lambda a: a[0], sol) if single else sol
