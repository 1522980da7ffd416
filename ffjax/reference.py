"""The straight-line reference trajectory (spec §3) and its cost.

The end-effector moves on the segment from ``start`` to ``goal``,
``r(t) = r0 + s(t) (rf - r0)``, with a trapezoidal speed profile (ramp ``t_a``).  With zero
momentum the joint path depends on ``s`` only: ``dq/ds = f(q)`` with joint rates
``J*^+ (rf - r0)`` (eq 15) and base rates from momentum conservation (eq 16).  Timing
enters through ``q_dot = f sdot`` and ``q_ddot = (Df f) sdot^2 + f sddot``; torques come
from inverse dynamics (eq 22).  The three phases of the profile (the torque jumps at
``t_a`` and ``T - t_a``) are integrated separately with RK4, so the cost converges at
fourth order.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ffjax import generalized_jacobian as gj
from ffjax.dynamics import inverse_dynamics
from ffjax.integrate import rk4
from ffjax.kinematics import end_effector_position, end_effector_velocity
from ffjax.scalarize import fold
from ffjax.system import System

Array = jax.Array

# A path is dynamically singular when the conditioning of J* falls below this fraction of
# its start value (or det J* changes sign, planar).  Spec §3.
SINGULAR_RATIO = 0.05

# ... or when its end effector ends farther than this from the goal (m): the RK4 steps
# jumped across a singularity that the sampled conditioning did not show.  Of 4,000 seed-2
# planar2 study pairs at 100 steps per phase (the study's ``reference_steps``), 20 whose
# finer paths (400 steps) cross det J* = 0 were regular by their samples, with costs up to
# 6e20 and final errors from 1.1e-4 m to 2.9 m; the regular paths whose cost agreed with
# the 400-step one to 1e-3 ended within 1.2e-7 m of the goal.
REACH_TOLERANCE = 1e-4


def default_ramp(system: System, duration) -> Array:
    """Ramp time of the speed profile: 1.25 s planar (spec §4), ``T / 2`` spatial."""
    return jnp.asarray(1.25) if system.planar else 0.5 * jnp.asarray(duration)


def speed_profile(duration, ramp) -> tuple[Array, Array, Array, Array]:
    """The trapezoidal profile as three linear phases: ``sdot = c0 + c1 (t - t_start)``,
    ``sddot = c1`` on ``[t_start, t_end]``.  Returns ``(t_start, t_end, c0, c1)``, each (3,)."""
    acc = 1.0 / (ramp * (duration - ramp))
    top = 1.0 / (duration - ramp)
    t_start = jnp.stack([0.0 * ramp, ramp, duration - ramp])
    t_end = jnp.stack([ramp, duration - ramp, duration])
    return t_start, t_end, jnp.stack([0.0 * top, top, top]), jnp.stack([acc, 0.0 * acc, -acc])


def path_tangent(system: System, q: Array, delta: Array) -> Array:
    """``dq/ds`` along the straight line with end-effector displacement ``delta`` (zero momentum)."""
    theta_s = gj.joint_rates_for_task_velocity(system, q, delta)
    return gj.q_dot_from_joint_rates(system, q, theta_s)


def conditioning(system: System, q: Array) -> Array:
    """``det J*`` (planar, signed) or its smallest singular value (spatial)."""
    j = gj.task_jacobian(system, q)
    if j.shape[0] == j.shape[1]:
        return jnp.linalg.det(j)
    return jnp.sqrt(jnp.maximum(jnp.min(jnp.linalg.eigvalsh(j @ j.T)), 0.0))


def reference_motion(system: System, q: Array, delta: Array, sdot, sddot) -> tuple[Array, Array, Array]:
    """``(q_dot, q_ddot, u)`` at configuration ``q`` for the given speed and acceleration."""
    f = lambda qq: path_tangent(system, qq, delta)  # noqa: E731
    fq, dfq = jax.jvp(f, (q,), (f(q),))
    qd = fq * sdot
    qdd = dfq * sdot**2 + fq * sddot
    u = inverse_dynamics(system, q, qd, qdd)[system.n_base :]
    return qd, qdd, u


def _path_rates(system: System, q: Array, delta: Array, sdot, sddot) -> tuple[Array, Array]:
    """``(q_dot, u^T u / 2)``: the right-hand side of the reference and its cost."""
    qd, _, u = reference_motion(system, q, delta, sdot, sddot)
    return qd, 0.5 * jnp.dot(u, u)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class StraightLine:
    """The reference sampled on its three phases, ``3 (steps + 1)`` nodes (phase boundaries
    appear twice, with the torque of each side)."""

    t: Array  # (K,)
    q: Array  # (K, n_q)
    qd: Array  # (K, n_q)
    u: Array  # (K, n)
    cost: Array  # ()   integral of u^T u / 2
    peak_torque: Array  # ()   max |u_i|
    singular: Array  # ()   bool, dynamically singular path (or one that missed its goal: REACH_TOLERANCE)
    min_conditioning_ratio: Array  # () min over the path of cond / cond(start) (signed, planar)
    position_error: Array  # ()   |r_ee(T) - goal|
    velocity_error: Array  # ()   |v_ee(T)|


def straight_line(system: System, q0: Array, start: Array, goal: Array, duration, ramp=None, steps: int = 200) -> StraightLine:
    """Straight-line reference from the configuration ``q0`` (end-effector at ``start``) to
    ``goal`` in time ``duration``; ``steps`` RK4 steps per phase.  Jittable and vmappable."""
    ramp = default_ramp(system, duration) if ramp is None else jnp.asarray(ramp)
    delta = goal - start
    rates = fold(_path_rates, system)  # scalarized when the system is concrete
    motion = fold(reference_motion, system)

    def phase(carry, prof):
        ta, tb, c0, c1 = prof

        def rhs(t, y):
            return rates(y[0], delta, c0 + c1 * (t - ta), c1)

        qs, costs = rk4(rhs, carry, ta, tb, steps, save=True)
        ts = jnp.linspace(ta, tb, steps + 1)
        return (qs[-1], costs[-1]), (ts, qs, c0 + c1 * (ts - ta), jnp.full_like(ts, c1))

    (_, cost), (ts, qs, sd, sdd) = jax.lax.scan(phase, (q0, jnp.zeros(())), speed_profile(duration, ramp))
    ts, qs, sd, sdd = (a.reshape((-1,) + a.shape[2:]) for a in (ts, qs, sd, sdd))
    qds, _, us = jax.vmap(lambda qq, a, b: motion(qq, delta, a, b))(qs, sd, sdd)
    cond = jax.vmap(lambda qq: conditioning(system, qq))(qs)
    ratio = cond / cond[0]
    min_ratio = jnp.min(jnp.where(jnp.isfinite(ratio), ratio, -jnp.inf))
    pos_err = jnp.linalg.norm(end_effector_position(system, qs[-1]) - goal)
    singular = ((min_ratio < SINGULAR_RATIO) | ~jnp.all(jnp.isfinite(qs)) | ~jnp.isfinite(cost)
                | ~(pos_err <= REACH_TOLERANCE))
    vel_err = jnp.linalg.norm(end_effector_velocity(system, qs[-1], qds[-1]))
    return StraightLine(
        t=ts, q=qs, qd=qds, u=us, cost=cost, peak_torque=jnp.max(jnp.abs(us)),
        singular=singular, min_conditioning_ratio=min_ratio,
        position_error=pos_err, velocity_error=vel_err,
    )


@jax.jit
def _reference_jit(system: System, q0: Array, start: Array, goal: Array, duration: Array) -> StraightLine:
    return straight_line(system, q0, start, goal, duration)


def reference(system: System, start, goal, duration=4.0) -> dict:
    """Host-level straight-line reference for one pair (validated inputs): a JSON-ready dict
    with ``reference`` ("ok"/"singular"), ``cost_straight`` and ``peak_torque`` (None when
    singular), the final end-effector position/velocity errors and the smallest
    conditioning ratio of J* along the path."""
    from ffjax.ik import initial_state, inverse_kinematics

    start = np.asarray(start, dtype=np.float64)
    goal = np.asarray(goal, dtype=np.float64)
    x0 = initial_state(system, start)
    inverse_kinematics(system, goal, "goal point")
    if not (np.isfinite(duration) and duration > 0):
        raise ValueError(f"time of motion must be > 0, got {duration}")
    ref = _reference_jit(system, jnp.asarray(x0[: system.n_q]), jnp.asarray(start), jnp.asarray(goal), jnp.asarray(float(duration)))
    sing = bool(ref.singular)
    num = lambda v: None if (sing or not np.isfinite(float(v))) else float(v)  # noqa: E731
    return dict(
        system=system.name, start=start.tolist(), goal=goal.tolist(), time=float(duration),
        reference="singular" if sing else "ok",
        cost_straight=num(ref.cost), peak_torque=num(ref.peak_torque),
        final_position_error=num(ref.position_error), final_velocity_error=num(ref.velocity_error),
        min_conditioning_ratio=float(ref.min_conditioning_ratio) if np.isfinite(float(ref.min_conditioning_ratio)) else None,
    )
