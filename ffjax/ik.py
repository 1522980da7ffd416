"""Closed-form inverse kinematics for the start configuration (spec §3-§4).

The satellite is at the origin with zero attitude.  Supported structures:

* planar 2-link arms: the branch ``theta2 in (0, pi)`` (positive relative elbow angle);
* spatial yaw-pitch-roll-pitch arms shaped like ``lemur4`` (axes z, y, x, y; link 1 along
  z, links 2-4 along x): ``theta3 = 0`` and the elbow-up branch ``theta4 > 0``.

Unreachable points raise ``ValueError`` naming the point and the reach; points on the
boundary of the workspace (a singular configuration) raise too.
"""

from __future__ import annotations

import numpy as np

from ffjax.system import System

_SINGULAR_TOL = 1e-9


def _two_link(d: np.ndarray, l1: float, l2: float, point, what: str) -> tuple[float, float]:
    """Planar 2-link IK for the target ``d`` relative to the first joint; returns
    ``(theta1, theta2)`` with ``theta2 in (0, pi)``."""
    r2 = float(d @ d)
    lo, hi = abs(l1 - l2), l1 + l2
    c2 = (r2 - l1**2 - l2**2) / (2.0 * l1 * l2)
    dist = np.sqrt(r2)
    if c2 > 1.0 or c2 < -1.0:
        raise ValueError(
            f"{what} {list(map(float, point))} is unreachable: it lies {dist:.4f} m from the arm's "
            f"first joint, the reach is [{lo:.4f}, {hi:.4f}] m"
        )
    if abs(abs(c2) - 1.0) < _SINGULAR_TOL:
        raise ValueError(
            f"{what} {list(map(float, point))} gives a singular configuration (arm fully "
            f"{'stretched' if c2 > 0 else 'folded'}, {dist:.4f} m from the first joint)"
        )
    theta2 = float(np.arccos(c2))
    theta1 = float(np.arctan2(d[1], d[0]) - np.arctan2(l2 * np.sin(theta2), l1 + l2 * np.cos(theta2)))
    return theta1, theta2


def _is_lemur_like(system: System) -> bool:
    axes = np.asarray(system.joint_axes)
    vec = np.asarray(system.link_vectors)
    if system.n_joints != 4:
        return False
    ok_axes = np.allclose(axes, [[0, 0, 1], [0, 1, 0], [1, 0, 0], [0, 1, 0]])
    ok_vec = np.allclose(vec[0, :2], 0) and np.allclose(vec[1:, 1:], 0) and np.all(vec[1:, 0] > 0)
    return bool(ok_axes and ok_vec)


def inverse_kinematics(system: System, point, what: str = "point") -> np.ndarray:
    """Joint angles (n,) placing the end-effector at ``point`` (satellite at the origin,
    zero attitude)."""
    point = np.asarray(point, dtype=np.float64)
    if point.shape != (system.n_task,):
        raise ValueError(f"{what} must have {system.n_task} coordinates for {system.name}, got shape {point.shape}")
    if not np.all(np.isfinite(point)):
        raise ValueError(f"{what} contains NaN or infinite values: {point.tolist()}")
    mount = np.asarray(system.mount)
    vec = np.asarray(system.link_vectors)
    if system.planar and system.n_joints == 2:
        d = point - mount[:2]
        return np.array(_two_link(d, float(np.linalg.norm(vec[0])), float(np.linalg.norm(vec[1])), point, what))
    if not system.planar and _is_lemur_like(system):
        shoulder = mount + vec[0]
        d = point - shoulder
        rho = float(np.hypot(d[0], d[1]))
        if rho < 1e-6:
            raise ValueError(f"{what} {point.tolist()} lies on the axis of joint 1: singular configuration")
        theta1 = float(np.arctan2(d[1], d[0]))
        upper = float(vec[1, 0] + vec[2, 0])
        fore = float(vec[3, 0])
        # In the arm's vertical plane (horizontal rho, height z) the upper arm points at
        # elevation a = -theta2 and the forearm at a - theta4 (a positive rotation about y
        # turns x toward -z).  Elbow up is the forearm turned clockwise: theta4 > 0, and
        # the mirror image of the counter-clockwise 2-link solution.
        _, theta4 = _two_link(np.array([rho, d[2]]), upper, fore, point, what)
        elev = float(np.arctan2(d[2], rho) + np.arctan2(fore * np.sin(theta4), upper + fore * np.cos(theta4)))
        return np.array([theta1, -elev, 0.0, theta4])
    raise NotImplementedError(f"no closed-form inverse kinematics for the structure of {system.name!r}")


def reachable_angles(system: System, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`inverse_kinematics` of every row of ``points`` (B, n_task): ``(angles (B, n),
    ok (B,))``, ``ok`` False (angles NaN) where it would raise ``ValueError``.  A planar
    2-link arm's rows in one vectorized evaluation of the same formulas (20,000 points:
    about 100 times faster than one call per point, the same angles); other structures
    one call per point.  The error of a row not ``ok`` is that of
    ``inverse_kinematics(system, points[i])``."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != system.n_task:
        raise ValueError(f"points must have shape (B, {system.n_task}) for {system.name}, got {points.shape}")
    if not (system.planar and system.n_joints == 2):
        angles = np.full((points.shape[0], system.n_joints), np.nan)
        ok = np.zeros(points.shape[0], bool)
        for i, point in enumerate(points):
            try:
                angles[i], ok[i] = inverse_kinematics(system, point), True
            except ValueError:
                pass
        return angles, ok
    vec = np.asarray(system.link_vectors)
    l1, l2 = float(np.linalg.norm(vec[0])), float(np.linalg.norm(vec[1]))
    d = points - np.asarray(system.mount)[:2]
    c2 = (np.einsum("ij,ij->i", d, d) - l1**2 - l2**2) / (2.0 * l1 * l2)
    ok = np.all(np.isfinite(points), axis=1) & (c2 <= 1.0) & (c2 >= -1.0) & ~(np.abs(np.abs(c2) - 1.0) < _SINGULAR_TOL)
    with np.errstate(invalid="ignore"):
        theta2 = np.where(ok, np.arccos(np.where(ok, c2, 0.0)), np.nan)
        theta1 = np.arctan2(d[:, 1], d[:, 0]) - np.arctan2(l2 * np.sin(theta2), l1 + l2 * np.cos(theta2))
    return np.stack([theta1, theta2], axis=1), ok


def initial_states(system: System, starts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`initial_state` of every row of ``starts`` (B, n_task): ``(x0 (B, 2 n_q), ok
    (B,))`` by :func:`reachable_angles` (NaN rows where not ``ok``)."""
    theta, ok = reachable_angles(system, starts)
    b = theta.shape[0]
    q = np.concatenate([np.zeros((b, system.n_base)), theta], axis=1)
    return np.concatenate([q, np.zeros_like(q)], axis=1), ok


def initial_state(system: System, start) -> np.ndarray:
    """The fixed initial state ``[q; q_dot]`` for an end-effector start point: satellite at
    the origin with zero attitude, everything at rest (spec §3)."""
    theta = inverse_kinematics(system, start, "start point")
    q = np.concatenate([np.zeros(system.n_base), theta])
    return np.concatenate([q, np.zeros_like(q)])
