"""Open-loop re-integration of a torque history with the plain forward dynamics.

The independent part of the ``converged`` check (spec §2): the optimal torques, sampled
with their time derivatives at the solver's nodes and interpolated by cubic Hermite
polynomials (fourth-order accurate), drive the forward dynamics alone (no costates) with
RK4 at a finer step.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ffjax import ocp
from ffjax.integrate import rk4

Array = jax.Array


def hermite_weights(s):
    """The cubic Hermite basis ``(h00, h10, h01, h11)`` at the fraction ``s`` of an interval:
    the value is ``h00 y0 + h10 h y0' + h01 y1 + h11 h y1'``."""
    return 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2


def hermite(t_nodes: Array, u: Array, udot: Array, t) -> Array:
    """Cubic Hermite interpolation of ``u`` (K, n) with slopes ``udot`` on the increasing
    grid ``t_nodes`` (K,), uniform or not (a graded multiple-shooting grid)."""
    k = jnp.clip(jnp.searchsorted(t_nodes, t, side="right") - 1, 0, t_nodes.shape[0] - 2)
    h = t_nodes[k + 1] - t_nodes[k]
    h00, h10, h01, h11 = hermite_weights((t - t_nodes[k]) / h)
    return h00 * u[k] + h10 * h * udot[k] + h01 * u[k + 1] + h11 * h * udot[k + 1]


def replay(problem: ocp.Problem, t_nodes: Array, u: Array, udot: Array, steps: int) -> Array:
    """Final state ``x(tf)`` from ``x0`` under the interpolated torques, ``steps`` RK4 steps."""

    def rhs(t, x):
        return ocp.dynamics(problem, x, hermite(t_nodes, u, udot, t), t)

    return rk4(rhs, problem.x0, 0.0, problem.duration, steps)
