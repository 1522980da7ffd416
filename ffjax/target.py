"""Moving grasp points: where the target's handle is at time ``t``, for capture problems.

A target is a pytree (a registered dataclass of arrays) with ``position(t)`` (n_task,) in
the inertial frame; :func:`ffjax.free_time.solve_free_time` takes one for all pairs or a
list of one per pair (of one kind, stacked there on a leading pair axis).  Its velocity is the time
derivative of that position by forward-mode autodiff (:func:`state`), never written by
hand, so any model in ``jax.numpy`` serves.

With a fixed time of motion ``T`` capture is the paper's problem with the end conditions
``r_ee(T) = position(T)`` and ``v_ee(T) = velocity(T)``.  With ``T`` free
(:func:`ffjax.free_time.solve_free_time`) the terminal function depends on ``tf``
explicitly and the condition on ``T`` gets the term ``nu^T d psi / d tf``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

Array = jax.Array

__all__ = ["LinearTarget", "RotatingTarget", "state"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class LinearTarget:
    """A grasp point drifting at a constant velocity: ``r(t) = origin + velocity t``."""

    origin: Array  # (n_task,) position at t = 0
    velocity: Array  # (n_task,)

    def position(self, t) -> Array:
        return self.origin + self.velocity * t


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class RotatingTarget:
    """A grasp point on a tumbling body: ``r(t) = center + R(rate t) offset``, a rotation at
    the constant ``rate`` (rad/s) about ``axis`` through ``center`` (planar: the plane's
    normal, ``axis`` ignored; spatial: ``axis`` (3,), normalized here)."""

    center: Array  # (n_task,)
    offset: Array  # (n_task,) grasp point relative to the centre at t = 0
    rate: Array  # () rad/s
    axis: Array = dataclasses.field(default_factory=lambda: jnp.array([0.0, 0.0, 1.0]))

    def position(self, t) -> Array:
        angle = self.rate * t
        c, s = jnp.cos(angle), jnp.sin(angle)
        if self.offset.shape[-1] == 2:
            return self.center + jnp.stack([c * self.offset[0] - s * self.offset[1], s * self.offset[0] + c * self.offset[1]])
        k = self.axis / jnp.linalg.norm(self.axis)  # Rodrigues
        v = self.offset
        return self.center + c * v + s * jnp.cross(k, v) + (1.0 - c) * jnp.dot(k, v) * k


def state(target, t) -> tuple[Array, Array]:
    """``(position(t), velocity(t))``, the velocity by forward-mode autodiff in ``t``."""
    t = jnp.asarray(t, dtype=jnp.result_type(float))
    return jax.jvp(target.position, (t,), (jnp.ones_like(t),))
