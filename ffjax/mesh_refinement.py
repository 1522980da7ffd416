"""How well a Hermite-Simpson collocation solution resolves the dynamics, and its unknowns on a
finer mesh: the collocation stage's test for refining its mesh before multiple shooting.

The collocation enforces the dynamics at the nodes and midpoints only; on a fast swing its
optimum is an optimum of the discretization, and its states and multipliers are a poor start
for multiple shooting, which integrates the true necessary conditions.  The local error of
interval ``k`` is measured against the dynamics themselves: the torques on the interval are
the collocation's own interpolant (the quadratic through ``u_k``, ``um_k``, ``u_{k+1}``), the
state is integrated from ``x_k`` over the interval by RK4 (``substeps`` steps) and compared
with ``x_{k+1}``, each component relative to ``1 + max |x_i|`` over the mesh (Betts's scaling,
Practical Methods for Optimal Control, 2nd ed., section 4.7).  The error of the
Hermite-Simpson step is ``O(h^5)`` per interval, so halving ``h`` divides it by about 32.

The RK4 steps of multiple shooting are chosen the same way, before it runs: the open-loop
replay that decides ``converged`` (spec §2) compares the extremal integrated in ``steps``
with the torques replayed at twice as many, so its miss is about the RK4 error at
``steps``; :func:`rk4_misses` estimates it on the collocation's motion, replayed segment
by segment on given nodes (the stage passes uniform ones).  Its torques are a twice
continuously differentiable spline through the node torques (:func:`torque_spline`): RK4
steps across the slope jumps of the per-interval quadratics lose their order (planar2, 40
intervals, 100 uniform steps: 5.9e-6 against 5.5e-10 at 200).  On lemur4 study pair 0 (200 intervals, 40
uniform segments) it estimates 3.1e-7 at 1,600 steps, where the converged extremal (on
graded segments) missed by 1.1e-7 m / 9.0e-8 m/s; on the paper case (100 intervals) 3.3e-7
at 400 steps, where it missed by 6.4e-7 m / 8.8e-7 m/s: within 3x either way.  On the
graded nodes themselves the estimate is 8-16x under those misses (1.3e-8, 5.5e-8): the
forward dynamics alone do not see the RK4 error of the costates, which steer the torques.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ffjax import collocation as co
from ffjax import ocp
from ffjax.integrate import rk4
from ffjax.kinematics import end_effector_position, end_effector_velocity
from ffjax.openloop import hermite_weights

Array = jax.Array

__all__ = ["mesh_error", "refined_unknowns", "coarsened_unknowns", "torque_spline", "rk4_misses"]


def _torque_interpolant(u0: Array, um: Array, u1: Array, s):
    """The quadratic through ``u0``, ``um``, ``u1`` at ``s = 0, 1/2, 1`` (fraction of the interval)."""
    return (2 * (s - 0.5) * (s - 1.0)) * u0 + (-4 * s * (s - 1.0)) * um + (2 * s * (s - 0.5)) * u1


def _interval_flow(problem: ocp.Problem, h, substeps: int):
    """``flow(x_k, t_k, u_k, um_k, u_{k+1})``: the state at ``t_k + h`` from ``x_k`` under the
    interval's torque interpolant, RK4 in ``substeps`` steps (none across a node, where the
    interpolant has a kink)."""

    def flow(xk, tk, u0, umk, u1):
        def rhs(t, y):
            return ocp.dynamics(problem, y, _torque_interpolant(u0, umk, u1, (t - tk) / h), t)

        return rk4(rhs, xk, tk, tk + h, substeps)

    return flow


def mesh_error(problem: ocp.Problem, w: Array, intervals: int, substeps: int = 4) -> Array:
    """Relative local error of each interval (N,): ``max_i |x_{k+1,i} - phi_k(x_k)_i| /
    (1 + max_j |x_{j,i}|)`` with ``phi_k`` the dynamics under the interval's torque
    interpolant, RK4 in ``substeps`` steps (its own error ``O((h / substeps)^4)``, far below
    the collocation's at the meshes used)."""
    x, u, um = co.unpack(problem, w, intervals)
    h = problem.duration / intervals
    t0 = jnp.arange(intervals) * h
    end = jax.vmap(_interval_flow(problem, h, substeps))(x[:-1], t0, u[:-1], um, u[1:])
    scale = 1.0 + jnp.max(jnp.abs(x), axis=0)
    return jnp.max(jnp.abs(end - x[1:]) / scale, axis=1)


def refined_unknowns(problem: ocp.Problem, w: Array, intervals: int, factor: int) -> Array:
    """The unknowns ``w`` on ``factor`` times as many intervals: states from each interval's
    Hermite cubic (through ``x_k``, ``x_{k+1}`` with slopes ``f_k``, ``f_{k+1}``, the
    collocation's own state interpolant), torques from its quadratic, at the new nodes and
    midpoints."""
    if factor < 1:
        raise ValueError(f"the refinement factor must be a positive integer, got {factor}")
    x, u, um = co.unpack(problem, w, intervals)
    h = problem.duration / intervals
    tn = jnp.arange(intervals + 1) * h
    f = jax.vmap(lambda xx, uu, tt: ocp.dynamics(problem, xx, uu, tt))(x, u, tn)
    # Fractions of an old interval at the new nodes and midpoints inside it.
    s = jnp.arange(2 * factor) / (2 * factor)

    def inside(x0, x1, f0, f1, u0, umk, u1):
        h00, h10, h01, h11 = hermite_weights(s)
        xs = h00[:, None] * x0 + (h10 * h)[:, None] * f0 + h01[:, None] * x1 + (h11 * h)[:, None] * f1
        return xs, jax.vmap(lambda ss: _torque_interpolant(u0, umk, u1, ss))(s)

    xs, us = jax.vmap(inside)(x[:-1], x[1:], f[:-1], f[1:], u[:-1], um, u[1:])
    xs, us = xs.reshape(-1, 2, x.shape[1]), us.reshape(-1, 2, u.shape[1])  # (N factor, node | midpoint, n)
    x_new = jnp.concatenate([xs[:, 0], x[-1:]])
    u_new = jnp.concatenate([us[:, 0], u[-1:]])
    return co.pack(problem, x_new, u_new, us[:, 1])


def coarsened_unknowns(problem: ocp.Problem, w: Array, intervals: int, factor: int) -> Array:
    """The unknowns ``w`` on ``factor`` times fewer intervals (``factor`` divides
    ``intervals``): the states and torques at every ``factor``-th node, the midpoint torques
    where the coarse midpoints fall (a node for an even ``factor``, a midpoint for an odd
    one).  Every value is one of ``w``'s, none interpolated."""
    if factor < 1 or intervals % factor:
        raise ValueError(f"the coarsening factor must be a positive integer dividing {intervals}, got {factor}")
    x, u, um = co.unpack(problem, w, intervals)
    # The fine node at (even factor), or the fine interval around (odd), each coarse midpoint.
    j = jnp.arange(intervals // factor) * factor + factor // 2
    um_coarse = u[j] if factor % 2 == 0 else um[j]
    return co.pack(problem, x[::factor], u[::factor], um_coarse)


def torque_spline(problem: ocp.Problem, w: Array, intervals: int):
    """``u(t)``: the not-a-knot cubic spline through the collocation's node torques, twice
    continuously differentiable (RK4 steps across the slope jumps of the per-interval
    quadratics lose their order).  The midpoint torques are left out: they sit off the
    node torques' curve by about their own second differences (planar2 test pair: 2.7e-4
    against 5.5e-4), and a spline through both wiggles at the period of two half
    intervals, which RK4 at a few steps per interval resolves poorly (estimated miss 2.8e-7
    at 100 steps on 20 intervals, 4.5e-10 at 200; through the nodes alone 9.0e-9 and
    5.6e-10, fourth order)."""
    _, y, _ = co.unpack(problem, w, intervals)
    n = intervals  # spline pieces
    dt = problem.duration / n
    # Second derivatives M: M_{j-1} + 4 M_j + M_{j+1} = 6 (y_{j-1} - 2 y_j + y_{j+1}) / dt^2
    # inside; a continuous third derivative at the second and the last but one knot.
    a = np.zeros((n + 1, n + 1))
    j = np.arange(1, n)
    a[j, j - 1], a[j, j], a[j, j + 1] = 1.0, 4.0, 1.0
    a[0, :3] = a[n, -3:] = (1.0, -2.0, 1.0)
    rhs = jnp.zeros_like(y).at[1:-1].set(6.0 * (y[:-2] - 2.0 * y[1:-1] + y[2:]) / dt**2)
    m = jnp.linalg.solve(jnp.asarray(a, y.dtype), rhs)

    def torque(t):
        k = jnp.clip(jnp.floor(t / dt).astype(int), 0, n - 1)
        s, r = t - k * dt, (k + 1) * dt - t
        return (m[k] * r**3 + m[k + 1] * s**3) / (6.0 * dt) + (y[k] / dt - m[k] * dt / 6.0) * r \
            + (y[k + 1] / dt - m[k + 1] * dt / 6.0) * s

    return torque


def rk4_misses(problem: ocp.Problem, w: Array, intervals: int, node_times: Array, steps: int, doublings: int) -> Array:
    """About the open-loop replay miss of multiple shooting on the nodes ``node_times``
    (K + 1,) at ``steps * 2^j`` RK4 steps, ``j = 0 .. doublings`` (``doublings + 1``,): the
    collocation's torques (:func:`torque_spline`) replayed from ``x0`` with ``steps 2^i / K``
    steps on every segment, as multiple shooting integrates them (short steps on the short
    segments of a graded grid), ``i = 0 .. doublings + 1``; each miss ``max(|p - p'|, |v -
    v'|)`` of the end-effector position and velocity at ``tf`` between neighbouring step
    counts.  Each replay is run once."""
    segments = node_times.shape[0] - 1
    if steps % segments:
        raise ValueError(f"steps ({steps}) must be a multiple of the {segments} segments")
    torque = torque_spline(problem, w, intervals)
    nq = problem.system.n_q

    def rhs(t, x):
        return ocp.dynamics(problem, x, torque(t), t)

    def end(per_segment):
        x, _ = jax.lax.scan(lambda xk, k: (rk4(rhs, xk, node_times[k], node_times[k + 1], per_segment), None),
                            problem.x0, jnp.arange(segments))
        return jnp.stack([end_effector_position(problem.system, x[:nq]),
                          end_effector_velocity(problem.system, x[:nq], x[nq:])])

    ends = jnp.stack([end(steps // segments * 2**i) for i in range(doublings + 2)])  # (doublings + 2, 2, 3)
    return jnp.max(jnp.linalg.norm(ends[:-1] - ends[1:], axis=-1), axis=-1)
