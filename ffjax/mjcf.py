"""MJCF export of a :class:`~ffjax.system.System` and the ffjax <-> MuJoCo convention mapping.

The exported model is the same multibody as ffjax's, written for an independent engine:

* zero gravity (``gravity="0 0 0"`` and the gravity flag off), contacts and constraints
  disabled, no damping, armature, friction loss, springs or joint limits;
* inertias taken only from the ``<inertial>`` elements (``inertiafromgeom="false"``): exact
  masses, CoM positions and full inertia tensors (``fullinertia``, about the CoM, body
  frame); the geoms (a box for the satellite, capsules for the links) are visual only
  (no mass, ``contype = conaffinity = 0``);
* joint torques through one actuator per joint, ``actuator="motor"`` (``ctrl`` is the
  torque, N m) or ``actuator="rate"`` (``ctrl`` is the torque rate, N m / s, integrated by
  the actuator: the torque is ``act``; used by :mod:`ffjax.mjx_check` so that a piecewise
  linear torque history is integrated exactly by MuJoCo's own RK4).

Convention mapping (the one place where it is written down)
-----------------------------------------------------------

* Satellite, spatial: ffjax ``q[0:3] = r_s`` (CoM), ``q[3:6] = [psi, pitch, roll]`` with
  ``R = Rz(psi) Ry(pitch) Rx(roll)`` (spec §1).  MuJoCo: free joint ``satellite`` on a body
  whose origin is the satellite CoM (inertial ``pos = 0``), ``qpos[0:3] = r_s``,
  ``qpos[3:7]`` = the unit quaternion ``[w, x, y, z]`` of ``R``, which is
  ``qz(psi) * qy(pitch) * qx(roll)`` (:func:`quat_from_euler`; back:
  :func:`euler_from_quat`, principal branch ``|pitch| <= pi/2``).
* Satellite velocity, spatial: ffjax ``q_dot[0:6] = [r_s_dot, Theta_dot]``.  MuJoCo
  ``qvel[0:3] = r_s_dot`` (world frame; the body origin is the CoM) and
  ``qvel[3:6] = R^T E(Theta) Theta_dot``, the angular velocity in the *body* frame
  (``E``: :func:`ffjax.kinematics.euler_zyx_rate_matrix`).
* Satellite, planar (the x-y plane): ffjax ``q[0:3] = [x, y, psi]``.  MuJoCo: slide ``x``
  (world x), slide ``y`` (world y), hinge ``psi`` (z axis through the CoM), in this order,
  so ``qpos[0:3] = q[0:3]`` and ``qvel[0:3] = q_dot[0:3]``.
* Joints: ffjax link ``i`` frame = parent frame rotated by ``theta_i`` about
  ``joint_axes[i]`` (parent frame), origin at joint ``i``; zero angles = every link frame
  aligned with the satellite frame.  MuJoCo: body ``link<i>`` with identity ``quat`` at
  ``pos`` = ``mount`` (i = 1) or ``link_vectors[i-1]`` (i > 1) in the parent body, hinge
  ``joint<i>`` at its origin with ``axis = joint_axes[i]`` (the same vector in the parent
  and, at zero angle, the link frame), ``qpos0 = 0``: the joint angles are the same
  numbers with the same zero.
* Bodies: ``link_coms[i]`` and ``link_inertias[i]`` (link frame, about the CoM) become the
  ``<inertial pos fullinertia>`` of ``link<i>``; the end-effector (tip of
  ``link_vectors[-1]``) is the site ``end_effector`` of the last link.

With ``qvel = G(q) q_dot`` (:func:`velocity_jacobian`; ``G = diag(I3, R^T E, I_n)`` spatial,
identity planar) the kinetic energy is the same in both, so ``M_ffjax = G^T M_mujoco G``
(:func:`mass_matrix_to_mujoco`).  The mapping functions are pure ``jax.numpy``; nothing
here imports MuJoCo.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ffjax import kinematics as kin
from ffjax.system import System

Array = jax.Array

ACTUATORS = ("motor", "rate")


# ----------------------------------------------------------------------------------------
# Convention mapping
# ----------------------------------------------------------------------------------------


def _quat_mul(a: Array, b: Array) -> Array:
    """Hamilton product of quaternions ``[w, x, y, z]`` (MuJoCo order)."""
    aw, ax, ay, az = a[0], a[1], a[2], a[3]
    bw, bx, by, bz = b[0], b[1], b[2], b[3]
    return jnp.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ])


def quat_from_euler(angles: Array) -> Array:
    """MuJoCo quaternion ``[w, x, y, z]`` of ``R = Rz(psi) Ry(pitch) Rx(roll)`` for
    ``angles = [psi, pitch, roll]`` (spec §1): ``qz(psi) qy(pitch) qx(roll)``."""
    h = 0.5 * angles
    c, s = jnp.cos(h), jnp.sin(h)
    zero = jnp.zeros_like(h[0])
    qz = jnp.stack([c[0], zero, zero, s[0]])
    qy = jnp.stack([c[1], zero, s[1], zero])
    qx = jnp.stack([c[2], s[2], zero, zero])
    return _quat_mul(_quat_mul(qz, qy), qx)


def rotation_from_quat(quat: Array) -> Array:
    """Rotation matrix (body -> world) of a quaternion ``[w, x, y, z]`` (normalized here)."""
    w, x, y, z = quat / jnp.linalg.norm(quat)
    return jnp.stack([
        jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)]),
        jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)]),
        jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]),
    ])


def euler_from_rotation(rot: Array) -> Array:
    """Z-Y-X Euler angles ``[psi, pitch, roll]`` of ``rot = Rz(psi) Ry(pitch) Rx(roll)``,
    principal branch (``|pitch| <= pi/2``, ``psi, roll`` in ``(-pi, pi]``)."""
    psi = jnp.arctan2(rot[1, 0], rot[0, 0])
    pitch = jnp.arctan2(-rot[2, 0], jnp.hypot(rot[2, 1], rot[2, 2]))
    roll = jnp.arctan2(rot[2, 1], rot[2, 2])
    return jnp.stack([psi, pitch, roll])


def euler_from_quat(quat: Array) -> Array:
    """Z-Y-X Euler angles ``[psi, pitch, roll]`` of a MuJoCo quaternion ``[w, x, y, z]``."""
    return euler_from_rotation(rotation_from_quat(quat))


def qpos_from_q(system: System, q: Array) -> Array:
    """MuJoCo ``qpos`` (n_q planar, n_q + 1 spatial) of the ffjax coordinates ``q``."""
    if system.planar:
        return q
    return jnp.concatenate([q[0:3], quat_from_euler(q[3:6]), q[6:]])


def q_from_qpos(system: System, qpos: Array) -> Array:
    """ffjax coordinates ``q`` of a MuJoCo ``qpos`` (Euler angles on their principal branch)."""
    if system.planar:
        return qpos
    return jnp.concatenate([qpos[0:3], euler_from_quat(qpos[3:7]), qpos[7:]])


def velocity_jacobian(system: System, q: Array) -> Array:
    """``G(q)`` (n_q, n_q) with MuJoCo ``qvel = G q_dot``: identity planar,
    ``diag(I3, R^T E(Theta), I_n)`` spatial (free-joint angular velocity in the body frame)."""
    n = system.n_q
    if system.planar:
        return jnp.eye(n, dtype=q.dtype)
    block = kin.euler_zyx(q[3:6]).T @ kin.euler_zyx_rate_matrix(q[3:6])
    return jnp.eye(n, dtype=q.dtype).at[3:6, 3:6].set(block)


def qvel_from_qd(system: System, q: Array, qd: Array) -> Array:
    """MuJoCo ``qvel`` of the ffjax velocities ``q_dot`` at ``q``."""
    return velocity_jacobian(system, q) @ qd


def qd_from_qvel(system: System, q: Array, qvel: Array) -> Array:
    """ffjax velocities ``q_dot`` of a MuJoCo ``qvel`` at ``q`` (singular at pitch = +-pi/2)."""
    return jnp.linalg.solve(velocity_jacobian(system, q), qvel)


def mass_matrix_to_mujoco(system: System, q: Array, mass: Array) -> Array:
    """ffjax's mass matrix in ``q_dot`` mapped to MuJoCo's ``qvel``: ``G^-T M G^-1``."""
    g_inv = jnp.linalg.inv(velocity_jacobian(system, q))
    return g_inv.T @ mass @ g_inv


def state_to_mujoco(system: System, x: Array) -> tuple[Array, Array]:
    """``(qpos, qvel)`` of an ffjax state ``x = [q; q_dot]``."""
    q, qd = x[: system.n_q], x[system.n_q :]
    return qpos_from_q(system, q), qvel_from_qd(system, q, qd)


# ----------------------------------------------------------------------------------------
# MJCF writer
# ----------------------------------------------------------------------------------------


def _num(v) -> str:
    return f"{float(v):.17g}"


def _vec(v) -> str:
    return " ".join(_num(x) for x in np.asarray(v, dtype=np.float64).ravel())


def _fullinertia(inertia) -> str:
    """MJCF ``fullinertia`` order: ``Ixx Iyy Izz Ixy Ixz Iyz``."""
    i = np.asarray(inertia, dtype=np.float64)
    return _vec([i[0, 0], i[1, 1], i[2, 2], i[0, 1], i[0, 2], i[1, 2]])


def _box_half_sizes(mass: float, inertia) -> np.ndarray:
    """Half sides of the uniform box with this mass and (principal) inertia; visual only."""
    i = np.linalg.eigvalsh(np.asarray(inertia, dtype=np.float64))
    if np.allclose(i, i[0]):  # planar systems store I * eye(3): a cube
        sq = np.full(3, 6.0 * i[0] / mass)
    else:
        d = np.diag(np.asarray(inertia, dtype=np.float64))
        sq = 6.0 * (d.sum() - 2.0 * d) / mass
    return 0.5 * np.sqrt(np.maximum(sq, 1e-6))


def to_mjcf(system: System, *, timestep: float = 1e-3, integrator: str = "RK4", actuator: str = "motor") -> str:
    """MJCF text of ``system`` (loads with ``mujoco.MjModel.from_xml_string``).

    ``actuator``: ``"motor"`` (``ctrl`` = joint torque) or ``"rate"`` (``ctrl`` = torque
    rate, the torque is the actuator's ``act``).  Bodies ``satellite``, ``link1``...; hinge
    joints ``joint1``...; site ``end_effector``.  Frames and coordinates: module docstring.
    """
    if actuator not in ACTUATORS:
        raise ValueError(f"actuator must be one of {ACTUATORS}, got {actuator!r}")
    if not (np.isfinite(timestep) and timestep > 0):
        raise ValueError(f"timestep must be > 0, got {timestep}")
    n = system.n_joints
    masses = np.asarray(system.link_masses)
    inertias = np.asarray(system.link_inertias)
    coms = np.asarray(system.link_coms)
    axes = np.asarray(system.joint_axes)
    vectors = np.asarray(system.link_vectors)
    mount = np.asarray(system.mount)
    base_mass = float(system.base_mass)
    base_inertia = np.asarray(system.base_inertia)

    out = [
        f'<mujoco model="{system.name}">',
        "  <!-- exported by ffjax.mjcf.to_mjcf; coordinate mapping: ffjax/mjcf.py docstring -->",
        '  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>',
        f'  <option timestep="{_num(timestep)}" integrator="{integrator}" gravity="0 0 0">',
        '    <flag contact="disable" constraint="disable" gravity="disable" spring="disable" damper="disable"/>',
        "  </option>",
        '  <default><geom contype="0" conaffinity="0" group="1"/></default>',
        "  <worldbody>",
        '    <body name="satellite" pos="0 0 0">',
    ]
    if system.planar:
        out += [
            '      <joint name="x" type="slide" axis="1 0 0"/>',
            '      <joint name="y" type="slide" axis="0 1 0"/>',
            '      <joint name="psi" type="hinge" axis="0 0 1"/>',
        ]
    else:
        out.append('      <freejoint name="satellite"/>')
    out += [
        f'      <inertial pos="0 0 0" mass="{_num(base_mass)}" fullinertia="{_fullinertia(base_inertia)}"/>',
        f'      <geom name="satellite" type="box" size="{_vec(_box_half_sizes(base_mass, base_inertia))}" rgba="0.7 0.7 0.8 1"/>',
    ]
    indent = "      "
    for i in range(n):
        pos = mount if i == 0 else vectors[i - 1]
        out += [
            f'{indent}<body name="link{i + 1}" pos="{_vec(pos)}">',
            f'{indent}  <joint name="joint{i + 1}" type="hinge" pos="0 0 0" axis="{_vec(axes[i])}"/>',
            f'{indent}  <inertial pos="{_vec(coms[i])}" mass="{_num(masses[i])}" fullinertia="{_fullinertia(inertias[i])}"/>',
            f'{indent}  <geom name="link{i + 1}" type="capsule" fromto="0 0 0 {_vec(vectors[i])}" size="0.03" rgba="0.9 0.5 0.2 1"/>',
        ]
        indent += "  "
    out.append(f'{indent}<site name="end_effector" pos="{_vec(vectors[-1])}" size="0.02"/>')
    for i in reversed(range(n)):
        indent = indent[:-2]
        out.append(f"{indent}</body>")
    out += ["    </body>", "  </worldbody>", "  <actuator>"]
    for i in range(n):
        if actuator == "motor":
            out.append(f'    <motor name="motor{i + 1}" joint="joint{i + 1}" gear="1"/>')
        else:
            out.append(f'    <general name="torque{i + 1}" joint="joint{i + 1}" dyntype="integrator" gaintype="fixed" '
                       f'gainprm="1" biastype="none"/>')
    out += ["  </actuator>", "</mujoco>", ""]
    return "\n".join(out)
