"""Forward kinematics and Jacobians of the satellite-manipulator chain (eq 1-4).

Everything is expressed in the inertial frame.  Spatial quantities are 3-D for planar
systems too (z = 0, all axes +z); the planar reductions select the in-plane components.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ffjax.linalg import mm, mv
from ffjax.system import System

Array = jax.Array

# Rows of a 6-vector [v; omega] that a planar system keeps: v_x, v_y, omega_z.
PLANAR_TWIST = (0, 1, 5)


def skew(v: Array) -> Array:
    """Cross-product matrix: ``skew(a) @ b == cross(a, b)``."""
    x, y, z = v[0], v[1], v[2]
    zero = jnp.zeros_like(x)
    return jnp.stack([jnp.stack([zero, -z, y]), jnp.stack([z, zero, -x]), jnp.stack([-y, x, zero])])


def rot_x(a: Array) -> Array:
    c, s = jnp.cos(a), jnp.sin(a)
    one, zero = jnp.ones_like(a), jnp.zeros_like(a)
    return jnp.stack([jnp.stack([one, zero, zero]), jnp.stack([zero, c, -s]), jnp.stack([zero, s, c])])


def rot_y(a: Array) -> Array:
    c, s = jnp.cos(a), jnp.sin(a)
    one, zero = jnp.ones_like(a), jnp.zeros_like(a)
    return jnp.stack([jnp.stack([c, zero, s]), jnp.stack([zero, one, zero]), jnp.stack([-s, zero, c])])


def rot_z(a: Array) -> Array:
    c, s = jnp.cos(a), jnp.sin(a)
    one, zero = jnp.ones_like(a), jnp.zeros_like(a)
    return jnp.stack([jnp.stack([c, -s, zero]), jnp.stack([s, c, zero]), jnp.stack([zero, zero, one])])


def axis_angle(axis: Array, angle: Array) -> Array:
    """Rotation by ``angle`` about the unit vector ``axis`` (Rodrigues)."""
    k = skew(axis)
    return jnp.eye(3) + jnp.sin(angle) * k + (1.0 - jnp.cos(angle)) * mm(k, k)


def euler_zyx(angles: Array) -> Array:
    """``R = Rz(psi) Ry(pitch) Rx(roll)`` for ``angles = [psi, pitch, roll]``."""
    return mm(mm(rot_z(angles[0]), rot_y(angles[1])), rot_x(angles[2]))


def euler_zyx_rate_matrix(angles: Array) -> Array:
    """``E`` with ``omega_inertial = E(angles) @ d(angles)/dt`` for Z-Y-X Euler angles."""
    rz = rot_z(angles[0])
    ez = jnp.array([0.0, 0.0, 1.0])
    ey = rz[:, 1]
    ex = mm(rz, rot_y(angles[1]))[:, 0]
    return jnp.stack([ez, ey, ex], axis=1)


def split_q(system: System, q: Array) -> tuple[Array, Array, Array]:
    """``q -> (r_s (3,), attitude angles, theta (n,))``; planar ``r_s`` gets z = 0."""
    if system.planar:
        r_s = jnp.concatenate([q[0:2], jnp.zeros((1,), q.dtype)])
        return r_s, q[2:3], q[3:]
    return q[0:3], q[3:6], q[6:]


def base_rotation(system: System, attitude: Array) -> Array:
    return rot_z(attitude[0]) if system.planar else euler_zyx(attitude)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Frames:
    """Inertial-frame poses of every body at one configuration."""

    base_position: Array  # (3,)      satellite CoM r_s
    base_rotation: Array  # (3, 3)    satellite frame -> inertial
    link_rotations: Array  # (n, 3, 3) link frames -> inertial
    joint_positions: Array  # (n, 3)    r_i, position of joint i
    joint_axes: Array  # (n, 3)    k_i, unit axis of joint i
    link_coms: Array  # (n, 3)    CoM of each link
    end_effector: Array  # (3,)      r_ee


def frames(system: System, q: Array) -> Frames:
    """Forward kinematics (eq 1): poses of the satellite, the links and the end-effector."""
    r_s, attitude, theta = split_q(system, q)
    rot = base_rotation(system, attitude)
    base_rot = rot
    point = r_s + mv(rot, system.mount)
    rots, joints, axes, coms = [], [], [], []
    for i in range(system.n_joints):
        axes.append(mv(rot, system.joint_axes[i]))
        rot = mm(rot, axis_angle(system.joint_axes[i], theta[i]))
        joints.append(point)
        rots.append(rot)
        coms.append(point + mv(rot, system.link_coms[i]))
        point = point + mv(rot, system.link_vectors[i])
    return Frames(
        base_position=r_s,
        base_rotation=base_rot,
        link_rotations=jnp.stack(rots),
        joint_positions=jnp.stack(joints),
        joint_axes=jnp.stack(axes),
        link_coms=jnp.stack(coms),
        end_effector=point,
    )


def end_effector_position(system: System, q: Array) -> Array:
    """End-effector position in the task space: (2,) planar, (3,) spatial."""
    return frames(system, q).end_effector[: system.n_task]


def velocity_map(system: System, q: Array) -> Array:
    """``P`` (6 + n, n_q) with ``[v_s; omega_s; theta_dot] = P(q) @ q_dot``.

    Planar: a selection of (x_dot, y_dot, psi_dot); spatial: ``diag(I, E(Theta), I)`` with
    ``E`` the Z-Y-X Euler rate matrix (spec §1).
    """
    n = system.n_joints
    if system.planar:
        top = jnp.asarray(np.eye(6)[:, list(PLANAR_TWIST)])
    else:
        e = euler_zyx_rate_matrix(q[3:6])
        z3 = jnp.zeros((3, 3), q.dtype)
        top = jnp.block([[jnp.eye(3, dtype=q.dtype), z3], [z3, e]])
    top = jnp.concatenate([top, jnp.zeros((6, n), q.dtype)], axis=1)
    bottom = jnp.concatenate([jnp.zeros((n, system.n_base), q.dtype), jnp.eye(n, dtype=q.dtype)], axis=1)
    return jnp.concatenate([top, bottom], axis=0)


def base_twist(system: System, q: Array, qd: Array) -> tuple[Array, Array]:
    """Satellite linear velocity v_s and inertial angular velocity omega_s (3-vectors)."""
    w = mv(velocity_map(system, q), qd)
    return w[0:3], w[3:6]


def manipulator_jacobian(system: System, fr: Frames) -> Array:
    """``J_M`` (eq 4), 6 x n: columns ``[k_i x (r_ee - r_i); k_i]``."""
    lin = jnp.cross(fr.joint_axes, fr.end_effector[None, :] - fr.joint_positions)
    return jnp.concatenate([lin.T, fr.joint_axes.T], axis=0)


def satellite_jacobian(fr: Frames) -> Array:
    """``J_s`` (eq 3), 6 x 6: ``[[I, skew(r_ee - r_s)^T], [0, I]]``."""
    r = fr.end_effector - fr.base_position
    top = jnp.concatenate([jnp.eye(3), skew(r).T], axis=1)
    bottom = jnp.concatenate([jnp.zeros((3, 3)), jnp.eye(3)], axis=1)
    return jnp.concatenate([top, bottom], axis=0)


def link_jacobians(fr: Frames) -> tuple[Array, Array]:
    """CoM Jacobians of each link with respect to the joint rates.

    Returns ``J_T`` (n, 3, n) and ``J_R`` (n, 3, n): link i's CoM velocity and angular
    velocity caused by the joint rates (the satellite held still): column j <= i is
    ``k_j x (r_ci - r_j)`` and ``k_j``; columns j > i are zero.
    """
    n = fr.joint_axes.shape[0]
    lower = jnp.tril(jnp.ones((n, n)))  # [i, j] = 1 for j <= i
    diff = fr.link_coms[:, None, :] - fr.joint_positions[None, :, :]  # (i, j, 3)
    lin = jnp.cross(fr.joint_axes[None, :, :], diff) * lower[:, :, None]
    ang = fr.joint_axes[None, :, :] * lower[:, :, None]
    return jnp.swapaxes(lin, 1, 2), jnp.swapaxes(ang, 1, 2)


def end_effector_twist(system: System, q: Array, qd: Array) -> Array:
    """End-effector ``[v_ee; omega_ee]`` (6,) from eq 2: ``J_s [v_s; w_s] + J_M theta_dot``."""
    fr = frames(system, q)
    v_s, w_s = base_twist(system, q, qd)
    return mv(satellite_jacobian(fr), jnp.concatenate([v_s, w_s])) + mv(manipulator_jacobian(system, fr), qd[system.n_base :])


def end_effector_velocity(system: System, q: Array, qd: Array) -> Array:
    """End-effector linear velocity in the task space: (2,) planar, (3,) spatial."""
    return end_effector_twist(system, q, qd)[: system.n_task]
