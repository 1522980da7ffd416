"""Momentum maps and the generalized Jacobian with non-zero momentum (eq 5-8, 14-16).

Momentum is ``[P; L]`` with ``L`` about the inertial origin, ``[P; L] = H2 [v_s; w_s] +
H3 theta_dot = [f_m; f_am]`` (eq 6).  Planar systems keep the in-plane rows and columns
(``P_x, P_y, L_z`` and ``v_x, v_y, w_z``), so their momentum vector has 3 entries; spatial
ones have 6.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ffjax import kinematics as kin
from ffjax.dynamics import mass_matrix_blocks
from ffjax.linalg import solve
from ffjax.system import System

Array = jax.Array


def _base_selection(system: System) -> Array:
    """S (6, n_base_twist): the base twist components a system has."""
    idx = kin.PLANAR_TWIST if system.planar else tuple(range(6))
    return jnp.asarray(np.eye(6)[:, idx])


def momentum_maps(system: System, q: Array) -> tuple[Array, Array]:
    """``H2`` and ``H3`` (eq 7-8), reduced to the system's base twist components."""
    fr = kin.frames(system, q)
    blk = mass_matrix_blocks(system, fr)
    rs = kin.skew(fr.base_position)
    h2 = jnp.block([[blk["A"], blk["B"]], [blk["B"].T + rs @ blk["A"], blk["E"] + rs @ blk["B"]]])
    h3 = jnp.concatenate([blk["D"], blk["F"] + rs @ blk["D"]], axis=0)
    sel = _base_selection(system)
    return sel.T @ h2 @ sel, sel.T @ h3


def generalized_jacobian(system: System, q: Array) -> tuple[Array, Array]:
    """``(J*, J_f)`` with ``[v_ee; w_ee] = J_f f + J* theta_dot`` (eq 14), both 6 x (.):

    ``J* = J_M - J_s H2^{-1} H3`` and ``J_f = J_s H2^{-1}`` (base columns reduced)."""
    fr = kin.frames(system, q)
    h2, h3 = momentum_maps(system, q)
    js = kin.satellite_jacobian(fr) @ _base_selection(system)
    jf = solve(h2.T, js.T).T
    return kin.manipulator_jacobian(system, fr) - jf @ h3, jf


def task_jacobian(system: System, q: Array) -> Array:
    """Position block of ``J*`` (n_task, n): end-effector velocity per joint rate at zero momentum."""
    return generalized_jacobian(system, q)[0][: system.n_task]


def base_twist_from_momentum(system: System, q: Array, theta_dot: Array, f: Array) -> Array:
    """Eq 16: the reduced base twist ``H2^{-1} (f - H3 theta_dot)``."""
    h2, h3 = momentum_maps(system, q)
    return solve(h2, f - h3 @ theta_dot)


def base_rates(system: System, q: Array, twist: Array) -> Array:
    """Base coordinate rates from a reduced base twist (planar: identity; spatial:
    ``v_s`` and ``Theta_dot = E(Theta)^{-1} w_s``)."""
    if system.planar:
        return twist
    e = kin.euler_zyx_rate_matrix(q[3:6])
    return jnp.concatenate([twist[0:3], solve(e, twist[3:6])])


def q_dot_from_joint_rates(system: System, q: Array, theta_dot: Array, f: Array | None = None) -> Array:
    """Full ``q_dot`` for given joint rates, the base following from momentum ``f`` (eq 16)."""
    f = jnp.zeros(system.n_base) if f is None else f
    twist = base_twist_from_momentum(system, q, theta_dot, f)
    return jnp.concatenate([base_rates(system, q, twist), theta_dot])


def joint_rates_for_task_velocity(system: System, q: Array, v_ee: Array, f: Array | None = None) -> Array:
    """Eq 15 for the end-effector linear velocity: ``theta_dot = J*^+ (v_ee - J_f f)``;
    ``^+`` is the inverse (square) or the Moore-Penrose pseudo-inverse (redundant arm)."""
    jstar, jf = generalized_jacobian(system, q)
    f = jnp.zeros(system.n_base) if f is None else f
    rhs = v_ee - (jf @ f)[: system.n_task]
    j = jstar[: system.n_task]
    if j.shape[0] == j.shape[1]:
        return solve(j, rhs)
    return j.T @ solve(j @ j.T, rhs)
