"""External forces and torques on the satellite: ``(t, x, system) -> (F_s, H_s)``.

``F_s`` is a force through the satellite's centre of mass and ``H_s`` a torque, both
3-vectors in the inertial frame (eq 20; a planar system uses ``F_x, F_y`` and ``H_z``).
With them the momentum is no longer conserved: ``dP/dt = F_s`` and
``dL/dt = H_s + r_s x F_s`` about the inertial origin (eq 5-6, spec §1).

Models are frozen dataclasses (hashable: static arguments of the compiled solver stages);
any function with the same signature works too.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from ffjax import kinematics as kin
from ffjax.system import System

Array = jax.Array


def _vector(name: str, v) -> tuple[float, float, float]:
    v = tuple(float(a) for a in v)
    if len(v) != 3:
        raise ValueError(f"{name} must be a 3-vector (inertial frame), got {v}")
    return v


@dataclasses.dataclass(frozen=True)
class ThrusterBurn:
    """A constant force and torque between ``t_on`` and ``t_off``, switched on and off over
    ``ramp`` seconds by a C^3 smoothstep ``35 s^4 - 84 s^5 + 70 s^6 - 20 s^7`` so that RK4
    keeps its fourth order (a raised-cosine edge, only C^1, left 1e-5 N s errors in the
    momentum at 100 steps over 4 s).  An edge should span several integration steps
    (0.2 s edges at 0.04 s steps: 3e-6 N s inside the edge; 0.5 s edges: below 1e-6).  ``ramp = 0`` is a hard switch: then put the switch times on
    the integration grid."""

    force: tuple[float, float, float] = (0.0, 0.0, 0.0)  # N
    torque: tuple[float, float, float] = (0.0, 0.0, 0.0)  # N m
    t_on: float = 0.0
    t_off: float = float("inf")
    ramp: float = 0.0

    def __post_init__(self):
        object.__setattr__(self, "force", _vector("force", self.force))
        object.__setattr__(self, "torque", _vector("torque", self.torque))
        if not (self.t_off > self.t_on and self.ramp >= 0.0 and 2.0 * self.ramp <= self.t_off - self.t_on):
            raise ValueError(f"a burn needs t_on < t_off and 0 <= 2 ramp <= t_off - t_on, got {self}")

    def level(self, t) -> Array:
        """The throttle in [0, 1] at time ``t``."""
        if self.ramp == 0.0:
            return jnp.where((t >= self.t_on) & (t <= self.t_off), 1.0, 0.0)
        up = jnp.clip((t - self.t_on) / self.ramp, 0.0, 1.0)
        down = jnp.clip((self.t_off - t) / self.ramp, 0.0, 1.0)
        edge = lambda s: s**4 * (35.0 + s * (-84.0 + s * (70.0 - 20.0 * s)))  # noqa: E731
        return edge(up) * edge(down)

    def __call__(self, t, x: Array, system: System) -> tuple[Array, Array]:
        a = self.level(t)
        return a * jnp.asarray(self.force, x.dtype), a * jnp.asarray(self.torque, x.dtype)


@dataclasses.dataclass(frozen=True)
class GravityGradient:
    """Gravity-gradient torque on the satellite body, ``H = 3 n^2 c x (I c)`` with ``n`` the
    orbital mean motion (rad/s), ``c`` the unit nadir direction and ``I`` the satellite's
    inertia in the inertial frame.  Over a manoeuvre of seconds the orbit frame is taken
    as inertial (``c`` fixed); the arm's own gradient torque is neglected.  Spatial
    systems only (a planar model has no out-of-plane inertia)."""

    mean_motion: float = 0.0011  # rad/s, low Earth orbit (about 95 min)
    nadir: tuple[float, float, float] = (0.0, 0.0, -1.0)

    def __call__(self, t, x: Array, system: System) -> tuple[Array, Array]:
        if system.planar:
            raise ValueError("GravityGradient needs a spatial system")
        q = x[: system.n_q]
        rot = kin.base_rotation(system, kin.split_q(system, q)[1])
        c = jnp.asarray(self.nadir, x.dtype)
        c = c / jnp.linalg.norm(c)
        inertia = rot @ system.base_inertia @ rot.T
        return jnp.zeros(3, x.dtype), 3.0 * self.mean_motion**2 * jnp.cross(c, inertia @ c)


@dataclasses.dataclass(frozen=True)
class Sum:
    """Several wrench models acting together."""

    parts: tuple

    def __call__(self, t, x: Array, system: System) -> tuple[Array, Array]:
        forces, torques = zip(*(p(t, x, system) for p in self.parts))
        return sum(forces), sum(torques)
