"""``ffjax.solve``: torque-optimal end-effector transfers for one pair or a batch.

Pipeline per pair (every stage is ``jax.vmap``-ed over the batch and compiled once per
batch size and configuration):

1. the straight-line reference (spec §3): ``cost_straight`` and the singularity flag;
2. the linear-adjoint costate guess along it (:mod:`ffjax.guess`);
3. single shooting with the configured root finder (:mod:`ffjax.shooting`);
4. the extremal re-integrated on the solver grid (trajectory, ``cost_optimal``, peak
   torque) and the optimal torques re-played open loop at a finer step (:mod:`ffjax.openloop`).

Robust mode (host side, only for the lanes that need it): a pair whose straight line is
dynamically singular, or whose single shooting did not converge, is solved by continuation
in the goal: first to a nearer goal on the same line (half way, then a quarter, until its
straight line is regular), then towards the real goal in ``continuation_steps`` stages, each
warm-started from the previous solution, with the more cautious Nielsen damping
(``robust_root``).  The path that converged is recorded.

``converged`` (spec §2) means: every boundary and transversality condition within ``tol``
and the open-loop replay within ``check_tol`` of the goal position and velocity.
"""

from __future__ import annotations

import dataclasses
import functools
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from ffjax import ocp, openloop, shooting
from ffjax.constant import Constant
from ffjax.guess import linear_adjoint_guess
from ffjax.ik import initial_state, inverse_kinematics
from ffjax.integrate import rk4
from ffjax.kinematics import end_effector_position, end_effector_velocity
from ffjax.reference import default_ramp, straight_line
from ffjax.system import System

Array = jax.Array

PATHS = {0: "single_shooting", 1: "continuation", -1: "none"}
TORQUE_LIMIT = 15.0  # N m, the LEMUR joints' maximum (Table 2); reported, not imposed


@dataclasses.dataclass(frozen=True)
class SingleShooting:
    """Options of the solve.  ``steps``: RK4 steps of the extremal over ``[0, tf]``."""

    steps: int = 200
    root: shooting.LevenbergMarquardt | shooting.NewtonKrylov = shooting.LevenbergMarquardt()
    reference_steps: int = 100  # RK4 steps per phase of the straight line
    check_refine: int = 2  # open-loop replay at steps * check_refine
    check_tol: float = 1e-6  # m and m/s
    robust: bool = True  # continuation for singular or failed lanes
    continuation_steps: int = 3
    # The root finder of the continuation stages (the robust mode): Nielsen damping.
    robust_root: shooting.LevenbergMarquardt = shooting.LevenbergMarquardt(initial_damping=1e-6, line_search=False)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Trajectory:
    t: Array  # (N+1,)
    q: Array  # (N+1, n_q)   satellite pose and joint angles
    qd: Array  # (N+1, n_q)
    u: Array  # (N+1, n)     joint torques
    ee_position: Array  # (N+1, n_task)
    ee_velocity: Array  # (N+1, n_task)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Solution:
    """Per-pair record (leading batch axis for a batch).  Numbers that do not exist are NaN
    here and ``None`` in :meth:`to_dicts`."""

    converged: Array  # bool
    result: Array  # int, shooting.RESULTS code of the last root find
    residual: Array  # max |psi, transversality| at the solution
    iterations: Array  # total Newton-type iterations (all stages)
    path: Array  # int, PATHS
    reference_singular: Array  # bool
    cost_straight: Array
    cost_optimal: Array  # cost of the last iterate (an optimum only if converged)
    peak_torque: Array
    peak_torque_straight: Array
    openloop_position_error: Array
    openloop_velocity_error: Array
    unknowns: Array  # (2 n_q + n_psi,) [lam(t0), nu]
    trajectory: Trajectory

    def to_dicts(self) -> list[dict]:
        """JSON-ready records; an unconverged pair gets ``cost_optimal = reduction = None``."""
        n = np.atleast_1d(np.asarray(self.converged)).shape[0]
        a = {k: np.atleast_1d(np.asarray(getattr(self, k))) for k in (
            "converged", "result", "residual", "iterations", "path", "reference_singular", "cost_straight",
            "cost_optimal", "peak_torque", "peak_torque_straight", "openloop_position_error", "openloop_velocity_error")}
        out = []
        for i in range(n):
            num = lambda v: None if not np.isfinite(v) else float(v)  # noqa: E731
            conv = bool(a["converged"][i])
            sing = bool(a["reference_singular"][i])
            cs = None if sing else num(a["cost_straight"][i])
            co = num(a["cost_optimal"][i]) if conv else None
            out.append(dict(
                reference="singular" if sing else "ok",
                converged=conv,
                result=shooting.RESULTS.names[int(a["result"][i])],
                path=PATHS[int(a["path"][i])],
                cost_straight=cs,
                cost_optimal=co,
                reduction=None if (cs is None or co is None) else 1.0 - co / cs,
                residual=num(a["residual"][i]),
                iterations=int(a["iterations"][i]),
                peak_torque=num(a["peak_torque"][i]) if conv else None,
                peak_torque_straight=None if sing else num(a["peak_torque_straight"][i]),
                torque_limit=TORQUE_LIMIT,
                openloop_position_error=num(a["openloop_position_error"][i]),
                openloop_velocity_error=num(a["openloop_velocity_error"][i]),
            ))
        return out


def make_problem(system: System, x0, goal, duration, cost=ocp.torque_norm, cost_is_quadratic=True, goal_velocity=None) -> ocp.Problem:
    goal = jnp.asarray(goal)
    gv = jnp.zeros_like(goal) if goal_velocity is None else jnp.asarray(goal_velocity)
    return ocp.Problem(system=system, x0=jnp.asarray(x0), goal=goal, goal_velocity=gv,
                       duration=jnp.asarray(duration, dtype=goal.dtype), cost=cost, cost_is_quadratic=cost_is_quadratic)


# --- the jitted, vmapped stages --------------------------------------------------------
#
# Every stage takes the per-pair arrays (initial state, start, goal: leading batch axis)
# and a static ``_Static`` record: the system as a compile-time constant (its parameters
# are folded into the scalarized hot loop, see ocp.extremal_rhs_function), the cost, the
# time of motion and the solver options.  Chunks of one study share one compilation.


@dataclasses.dataclass(frozen=True)
class _Static:
    system: Constant
    duration: float
    cost: object
    cost_is_quadratic: bool
    config: SingleShooting

    def problem(self, x0, goal) -> ocp.Problem:
        return make_problem(self.system.value, x0, goal, self.duration, self.cost, self.cost_is_quadratic)


def _over_batch(one, *args):
    """``jax.vmap(one)(*args)``; a batch of one runs unbatched (vmap of size 1 measured 3x
    slower on CPU: its batched tiny matmuls cost more than the plain ones)."""
    if jax.tree.leaves(args)[0].shape[0] == 1:
        out = one(*jax.tree.map(lambda a: a[0], args))
        return jax.tree.map(lambda a: a[None], out)
    return jax.vmap(one)(*args)


@functools.partial(jax.jit, static_argnames=("static",))
def _prepare(x0: Array, starts: Array, goals: Array, static: _Static):
    """Straight line and linear-adjoint guess for a batch of pairs."""
    config = static.config

    def one(x, start, goal):
        p = static.problem(x, goal)
        nq = p.system.n_q
        ref = straight_line(p.system, p.x0[:nq], start, p.goal, p.duration, steps=config.reference_steps)
        z0 = linear_adjoint_guess(p, ref.t, jnp.concatenate([ref.q, ref.qd], axis=1), ref.u)
        # A singular straight line gives no guess: NaN ends its root find at once (result
        # "nonfinite") instead of holding the whole vmapped loop for max_iterations.
        z0 = jnp.where(jnp.all(jnp.isfinite(z0)) & ~ref.singular, z0, jnp.nan)
        return ref.cost, ref.peak_torque, ref.singular, z0

    return _over_batch(one, x0, starts, goals)


@functools.partial(jax.jit, static_argnames=("static",))
def _shoot(x0: Array, goals: Array, z0: Array, static: _Static) -> shooting.RootResult:
    config = static.config
    return _over_batch(lambda x, g, z: shooting.solve_shooting(static.problem(x, g), z, config.steps, config.root), x0, goals, z0)


@functools.partial(jax.jit, static_argnames=("static",))
def _finalize(x0: Array, goals: Array, z: Array, static: _Static):
    """Trajectory, cost (integrated with the extremal, RK4) and the open-loop replay."""
    config = static.config

    def one(x_init, goal, zz):
        p = static.problem(x_init, goal)
        sys, nx = p.system, p.n_state
        lam0 = zz[:nx]
        rhs_extremal = ocp.extremal_rhs_function(p)

        def rhs(t, y):
            yy = y[:-1]
            u = ocp.optimal_control(p, yy[:nx], yy[nx:], t)
            return jnp.concatenate([rhs_extremal(t, yy), p.cost(yy[:nx], u, t, sys)[None]])

        ys = rk4(rhs, jnp.concatenate([p.x0, lam0, jnp.zeros(1)]), 0.0, p.duration, config.steps, save=True)
        t = jnp.linspace(0.0, p.duration, config.steps + 1)
        x, lam = ys[:, :nx], ys[:, nx:-1]

        def control_and_rate(xx, ll, tt):
            ydot = rhs_extremal(tt, jnp.concatenate([xx, ll]))
            return jax.jvp(lambda a, b, c: ocp.optimal_control(p, a, b, c), (xx, ll, tt), (ydot[:nx], ydot[nx:], jnp.ones_like(tt)))

        u, udot = jax.vmap(control_and_rate)(x, lam, t)
        x_ol = openloop.replay(p, t, u, udot, config.steps * config.check_refine)
        nq = sys.n_q
        pos_err = jnp.linalg.norm(end_effector_position(sys, x_ol[:nq]) - p.goal)
        vel_err = jnp.linalg.norm(end_effector_velocity(sys, x_ol[:nq], x_ol[nq:]) - p.goal_velocity)
        traj = Trajectory(
            t=t, q=x[:, :nq], qd=x[:, nq:], u=u,
            ee_position=jax.vmap(lambda qq: end_effector_position(sys, qq))(x[:, :nq]),
            ee_velocity=jax.vmap(lambda qq, vv: end_effector_velocity(sys, qq, vv))(x[:, :nq], x[:, nq:]),
        )
        return ys[-1, -1], jnp.max(jnp.abs(u)), pos_err, vel_err, traj

    return _over_batch(one, x0, goals, z)


# --- the entry point -------------------------------------------------------------------


def validate_pairs(system: System, starts: np.ndarray, goals: np.ndarray, duration: float) -> np.ndarray:
    """Check shapes, reachability and timing before any computation; returns x0 (B, 2 n_q)."""
    if starts.ndim != 2 or starts.shape[1] != system.n_task or goals.shape != starts.shape:
        raise ValueError(
            f"start and goal must have {system.n_task} coordinates each for {system.name} "
            f"(a batch: shape (B, {system.n_task})), got {starts.shape} and {goals.shape}")
    if not (np.isfinite(duration) and duration > 0):
        raise ValueError(f"time of motion must be > 0, got {duration}")
    ramp = float(default_ramp(system, duration))
    if 2.0 * ramp > duration + 1e-12:
        raise ValueError(f"time of motion {duration} s is shorter than the two {ramp} s ramps of the straight line")
    for g in goals:
        inverse_kinematics(system, g, "goal point")
    return np.stack([initial_state(system, s) for s in starts])


def solve(system: System, start, goal, duration=4.0, *, solver: SingleShooting = SingleShooting(),
          cost=ocp.torque_norm, cost_is_quadratic: bool = True, throw: bool = False) -> Solution:
    """Torque-optimal transfer of the end-effector from ``start`` to ``goal`` (rest to rest)
    in ``duration`` seconds.  ``start``/``goal``: (n_task,) for one pair or (B, n_task) for a
    batch (the returned :class:`Solution` then has a leading batch axis).  With ``throw``
    an unconverged pair raises ``RuntimeError`` after the whole batch has been solved."""
    if not jax.config.jax_enable_x64:
        warnings.warn("ffjax.solve is running in float32; enable jax_enable_x64 for the 1e-9 tolerances", stacklevel=2)
    starts = np.atleast_2d(np.asarray(start, dtype=np.float64))
    goals = np.atleast_2d(np.asarray(goal, dtype=np.float64))
    single = np.asarray(start).ndim == 1
    x0 = validate_pairs(system, starts, goals, float(duration))
    sol = _solve_batch(system, x0, starts, goals, float(duration), solver, cost, cost_is_quadratic)
    if throw and not np.all(np.asarray(sol.converged)):
        bad = np.flatnonzero(~np.asarray(sol.converged)).tolist()
        raise RuntimeError(f"pairs {bad} did not converge (residuals {np.asarray(sol.residual)[bad].tolist()})")
    return jax.tree.map(lambda a: a[0], sol) if single else sol


def _solve_batch(system, x0, starts, goals, duration, config, cost, quad) -> Solution:
    static = _Static(Constant(system), float(duration), cost, quad, config)
    x0, starts, goals = (jnp.asarray(a) for a in (x0, starts, goals))
    cost_s, peak_s, singular, z0 = _prepare(x0, starts, goals, static)
    root = _shoot(x0, goals, z0, static)
    z = np.array(root.z)
    residual = np.array(root.residual)
    result = np.array(root.result)
    iters = np.array(root.iterations)
    singular = np.array(singular)
    ok = (result == shooting.RESULTS.successful) & ~singular
    path = np.where(ok, 0, -1)
    if config.robust and not np.all(ok):
        lanes = np.flatnonzero(~ok)
        zc, rc, resc, itc, okc = _continuation(static, np.asarray(x0), np.asarray(starts), np.asarray(goals), lanes)
        z[lanes] = np.where(okc[:, None], zc, z[lanes])
        residual[lanes] = np.where(okc, rc, residual[lanes])
        result[lanes] = np.where(okc, resc, result[lanes])
        iters[lanes] = iters[lanes] + itc
        path[lanes] = np.where(okc, 1, -1)
    cost_o, peak_o, pos_err, vel_err, traj = _finalize(x0, goals, jnp.asarray(z), static)
    conv = (result == shooting.RESULTS.successful) & (residual <= config.root.tol) \
        & (np.asarray(pos_err) <= config.check_tol) & (np.asarray(vel_err) <= config.check_tol)
    return Solution(
        converged=jnp.asarray(conv), result=jnp.asarray(result), residual=jnp.asarray(residual),
        iterations=jnp.asarray(iters), path=jnp.asarray(path), reference_singular=jnp.asarray(singular),
        cost_straight=jnp.where(jnp.asarray(singular), jnp.nan, cost_s), cost_optimal=cost_o,
        peak_torque=peak_o, peak_torque_straight=jnp.where(jnp.asarray(singular), jnp.nan, peak_s),
        openloop_position_error=pos_err, openloop_velocity_error=vel_err, unknowns=jnp.asarray(z), trajectory=traj,
    )


def _pad(a: np.ndarray, n: int) -> np.ndarray:
    return np.concatenate([a, np.repeat(a[:1], n - a.shape[0], axis=0)], axis=0) if a.shape[0] < n else a


def _continuation(static: _Static, x0, starts, goals, lanes):
    """Continuation in the goal for the given lanes, padded to the batch size (no recompile)."""
    b = x0.shape[0]
    k = lanes.shape[0]
    x0l, sl, gl = (_pad(a[lanes], b) for a in (x0, starts, goals))
    alpha0 = np.full(b, 0.5)
    z = None
    regular = np.zeros(b, bool)
    for _ in range(4):  # nearer goals until the straight line is regular
        sub = sl + alpha0[:, None] * (gl - sl)
        _, _, sing, z_try = _prepare(jnp.asarray(x0l), jnp.asarray(sl), jnp.asarray(sub), static)
        sing = np.asarray(sing)
        z = np.asarray(z_try) if z is None else np.where((~regular)[:, None], np.asarray(z_try), z)
        regular = regular | ~sing
        if np.all(regular):
            break
        alpha0 = np.where(regular, alpha0, 0.5 * alpha0)
    total_it = np.zeros(b, np.int64)
    ok = regular.copy()
    root = None
    config = static.config
    robust = dataclasses.replace(static, config=dataclasses.replace(config, root=config.robust_root))
    for stage in range(config.continuation_steps + 1):
        alpha = alpha0 + (1.0 - alpha0) * stage / config.continuation_steps
        root = _shoot(jnp.asarray(x0l), jnp.asarray(sl + alpha[:, None] * (gl - sl)), jnp.asarray(z), robust)
        total_it += np.asarray(root.iterations)
        good = np.asarray(root.result) == shooting.RESULTS.successful
        ok = ok & good
        z = np.where(good[:, None], np.asarray(root.z), z)
    return (z[:k], np.asarray(root.residual)[:k], np.asarray(root.result)[:k], total_it[:k], ok[:k])
