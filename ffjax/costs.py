"""Running costs ``L(x, u, t, system)``: the paper's torque norm and the alternatives its
authors name (Section 5: "minimize disturbance on the satellite"), combinable with weights.

Every cost is a plain ``jax.numpy`` function of the state ``x = [q, q_dot]``, the joint
torques ``u``, the time and the :class:`~ffjax.system.System`; the necessary conditions
(costates, the control from ``dH/du = 0``) are derived from it by autodiff in
:mod:`ffjax.ocp`, whatever it is.  A user-defined cost is any such function.

Units differ between terms (N^2 m^2 for torques, rad^2/s^2 for the satellite rate, ...);
weights carry the conversion.  A term that does not depend on ``u`` (the satellite rate or
attitude, the arm's kinetic energy) makes ``d2L/du2`` singular on its own, so it is always
used *with* a torque term: ``weighted((1.0, torque_norm), (10.0, satellite_rate))``.

``quadratic_in_u``: when every term is at most quadratic in ``u`` (all built-ins: the
reaction wrench is affine in ``u`` through the accelerations) one Newton step solves
``dH/du = 0`` exactly; a user cost without that attribute gets several Newton steps.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp

from ffjax import dynamics as dyn
from ffjax import kinematics as kin
from ffjax.system import System

Array = jax.Array


def _quadratic(fun: Callable) -> Callable:
    fun.quadratic_in_u = True
    return fun


def _split(system: System, x: Array) -> tuple[Array, Array]:
    return x[: system.n_q], x[system.n_q :]


@_quadratic
def torque_norm(x: Array, u: Array, t, system: System) -> Array:
    """The paper's running cost ``u^T u / 2`` (eq 27), N^2 m^2."""
    return 0.5 * jnp.dot(u, u)


@_quadratic
@dataclasses.dataclass(frozen=True)
class WeightedTorque:
    """``sum_i w_i u_i^2 / 2``: a weight per joint (e.g. to spare a weak wrist joint)."""

    weights: tuple[float, ...]

    def __call__(self, x: Array, u: Array, t, system: System) -> Array:
        if len(self.weights) != system.n_joints:
            raise ValueError(f"WeightedTorque has {len(self.weights)} weights for {system.n_joints} joints")
        return 0.5 * jnp.dot(jnp.asarray(self.weights, u.dtype) * u, u)


@_quadratic
def satellite_rate(x: Array, u: Array, t, system: System) -> Array:
    """``|omega_s|^2 / 2``: the satellite's inertial angular velocity (attitude
    disturbance rate), rad^2/s^2."""
    q, qd = _split(system, x)
    w = kin.base_twist(system, q, qd)[1]
    return 0.5 * jnp.dot(w, w)


@_quadratic
def satellite_attitude(x: Array, u: Array, t, system: System) -> Array:
    """``|Theta_s|^2 / 2``: the satellite's attitude change from its initial zero attitude
    (Euler angles; the planar yaw), rad^2."""
    q, _ = _split(system, x)
    a = kin.split_q(system, q)[1]
    return 0.5 * jnp.dot(a, a)


@_quadratic
def reaction_wrench(x: Array, u: Array, t, system: System) -> Array:
    """``(|F|^2 + |H|^2) / 2`` of the wrench the arm exerts on the satellite: the rate of the
    satellite's own momentum, ``F = d(m_s v_s)/dt`` and ``H = d(I_s omega_s)/dt`` (inertial
    frame, about its CoM), with the accelerations of the forward dynamics under ``u``
    (affine in ``u``, so the term is quadratic in ``u``).  N^2 + N^2 m^2.  No external
    wrench is included: with thrusters on, this is the arm's part only if they are off."""
    q, qd = _split(system, x)
    qdd = dyn.forward_dynamics(system, q, qd, u)

    def satellite_momentum(qq, vv):
        fr = kin.frames(system, qq)
        v_s, w_s = kin.base_twist(system, qq, vv)
        inertia = fr.base_rotation @ system.base_inertia @ fr.base_rotation.T
        return jnp.concatenate([system.base_mass * v_s, inertia @ w_s])

    wrench = jax.jvp(satellite_momentum, (q, qd), (qd, qdd))[1]
    if system.planar:  # only the in-plane force and the torque about z are non-zero
        wrench = jnp.concatenate([wrench[0:2], wrench[5:6]])
    return 0.5 * jnp.dot(wrench, wrench)


@_quadratic
def arm_kinetic_energy(x: Array, u: Array, t, system: System) -> Array:
    """Kinetic energy of the arm's links (inertial frame), J; its integral is in J s."""
    q, qd = _split(system, x)
    fr, dfr, _, w_l = dyn.body_velocities(system, q, qd)
    _, inertia_l = dyn.world_inertias(system, fr)
    return 0.5 * jnp.sum(system.link_masses * jnp.sum(dfr.link_coms**2, axis=-1)) \
        + 0.5 * jnp.einsum("ia,iab,ib->", w_l, inertia_l, w_l)


@dataclasses.dataclass(frozen=True)
class Weighted:
    """``sum_k w_k L_k``; hashable (a static argument of the compiled solver stages)."""

    terms: tuple[tuple[float, Callable], ...]

    def __post_init__(self):
        if not self.terms:
            raise ValueError("a weighted cost needs at least one term")
        for w, fun in self.terms:
            if not (float(w) >= 0.0):
                raise ValueError(f"cost weights must be >= 0, got {w} for {_name(fun)}")
            if not callable(fun):
                raise TypeError(f"cost term {fun!r} is not callable")

    @property
    def quadratic_in_u(self) -> bool:
        return all(is_quadratic(fun) for _, fun in self.terms)

    def __call__(self, x: Array, u: Array, t, system: System) -> Array:
        return sum(w * fun(x, u, t, system) for w, fun in self.terms)

    def __repr__(self) -> str:
        return " + ".join(f"{w:g} {_name(fun)}" for w, fun in self.terms)


def weighted(*terms: tuple[float, Callable]) -> Weighted:
    """``weighted((1.0, torque_norm), (10.0, satellite_rate))``: a weighted sum of costs."""
    return Weighted(tuple((float(w), fun) for w, fun in terms))


def is_quadratic(cost: Callable) -> bool:
    """Whether one Newton step solves ``dH/du = 0`` exactly for this cost."""
    return bool(getattr(cost, "quadratic_in_u", False))


def _name(fun: Callable) -> str:
    return getattr(fun, "__name__", type(fun).__name__)


# The alternatives of the paper's authors, each with the torque norm so that the control is
# well defined.  Weights make both terms about equal on the torque-optimal trajectory of the
# planar2 paper pair (torque cost 4.64e-3 N^2 m^2 s; there int |w_s|^2/2 = 0.082 rad^2/s,
# int |Theta_s|^2/2 = 0.43 rad^2 s, int |wrench|^2/2 = 0.021, int T_arm = 0.040 J s).
BUILTIN = {
    "torque": torque_norm,
    "weighted_torque": WeightedTorque((1.0, 4.0)),
    "satellite_rate": weighted((1.0, torque_norm), (0.05, satellite_rate)),
    "satellite_attitude": weighted((1.0, torque_norm), (0.01, satellite_attitude)),
    "reaction_wrench": weighted((1.0, torque_norm), (0.2, reaction_wrench)),
    "arm_kinetic_energy": weighted((1.0, torque_norm), (0.1, arm_kinetic_energy)),
}


def functional_value(cost: Callable, system: System, t: Array, x: Array, u: Array) -> Array:
    """``int L dt`` along samples on a uniform grid (t (K,), x (K, 2 n_q), u (K, n)),
    composite Simpson's rule (K odd) or the trapezoid rule (K even)."""
    vals = jax.vmap(lambda xx, uu, tt: cost(xx, uu, tt, system))(x, u, t)
    h = t[1] - t[0]
    k = vals.shape[0]
    if k % 2 == 1 and k >= 3:
        w = jnp.ones(k).at[1:-1:2].set(4.0).at[2:-1:2].set(2.0) / 3.0
    else:
        w = jnp.ones(k).at[0].set(0.5).at[-1].set(0.5)
    return h * jnp.dot(w, vals)
