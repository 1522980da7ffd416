"""Fixed-step classical Runge-Kutta (RK4) integration in ``lax.scan`` (any pytree state).

The four stages of a step run as an inner ``lax.scan`` over the Butcher coefficients, so
the right-hand side is traced (and compiled) once instead of four times.  The right-hand
sides of ffjax are large autodiff graphs (second derivatives of the dynamics); this cuts
their compile time by about 4x at a negligible run-time cost.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array

_NODE = np.array([0.0, 0.5, 0.5, 1.0])  # stage times, fraction of h
_PREV = np.array([0.0, 0.5, 0.5, 1.0])  # stage input y + _PREV[i] * h * k_{i-1}
_WEIGHT = np.array([1.0, 2.0, 2.0, 1.0]) / 6.0


def _axpy(a, x, y):
    return jax.tree.map(lambda xi, yi: a * xi + yi, x, y)


def rk4_step(f: Callable, t, y, h):
    """One RK4 step of ``dy/dt = f(t, y)``."""
    zero = jax.tree.map(jnp.zeros_like, y)

    def stage(carry, coef):
        k_prev, acc = carry
        node, prev, weight = coef
        k = f(t + node * h, _axpy(prev * h, k_prev, y))
        return (k, _axpy(weight, k, acc)), None

    coef = tuple(jnp.asarray(c, dtype=jnp.result_type(float)) for c in (_NODE, _PREV, _WEIGHT))
    (_, acc), _ = jax.lax.scan(stage, (zero, zero), coef)
    return _axpy(h, acc, y)


def rk4(f: Callable, y0, t0, t1, steps: int, save: bool = False):
    """Integrate ``dy/dt = f(t, y)`` from ``t0`` to ``t1`` (``t1 < t0`` integrates backward)
    in ``steps`` equal steps.  Returns ``y(t1)``, or with ``save`` the states at the
    ``steps + 1`` nodes stacked on a leading axis."""
    h = (t1 - t0) / steps

    def body(y, k):
        y1 = rk4_step(f, t0 + k * h, y, h)
        return y1, (y1 if save else None)

    y1, ys = jax.lax.scan(body, y0, jnp.arange(steps))
    if not save:
        return y1
    return jax.tree.map(lambda a, b: jnp.concatenate([a[None], b], axis=0), y0, ys)
