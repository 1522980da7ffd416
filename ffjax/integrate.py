"""Fixed-step explicit Runge-Kutta integration in ``lax.scan`` (any pytree state).

* :func:`rk4`: the classical fourth-order method (4 stages).
* :func:`rk8`: the eighth-order formula of Dormand and Prince's DOP853 (12 stages; Hairer,
  Norsett and Wanner, *Solving Ordinary Differential Equations I*, 2nd ed., Sec. II.10),
  here with a fixed step and without its embedded error estimators.  On the smooth
  extremals of ffjax it reaches RK4's accuracy in fewer right-hand-side evaluations (a
  planar2 extremal, T = 4 s: 10 steps = 120 evaluations are 15x more accurate than RK4's
  200 steps = 800 evaluations; on the fast swings of some of 20,000 study pairs it needs
  40 steps = 480 evaluations to stay below RK4's error at 200: README, benchmarks).
* :func:`integrate`: either by name (``METHODS``).

The stages of a step run as an inner ``lax.scan`` over the Butcher coefficients, so the
right-hand side is traced (and compiled) once instead of once per stage.  The right-hand
sides of ffjax are large autodiff graphs (second derivatives of the dynamics); this cuts
their compile time by about the stage count at a negligible run-time cost.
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

# DOP853's eighth-order formula: nodes c, the nonzero entries of the rows of A, weights b
# (the float64 values of Hairer's dop853.f coefficients).
_RK8_C = np.array([0.0, 0.05260015195876773, 0.0789002279381516, 0.1183503419072274, 0.2816496580927726, 0.3333333333333333, 0.25, 0.3076923076923077, 0.6512820512820513, 0.6, 0.8571428571428571, 1.0])
_RK8_A_ROWS = (
    {},
    {0: 0.05260015195876773},
    {0: 0.0197250569845379, 1: 0.0591751709536137},
    {0: 0.02958758547680685, 2: 0.08876275643042054},
    {0: 0.2413651341592667, 2: -0.8845494793282861, 3: 0.924834003261792},
    {0: 0.037037037037037035, 3: 0.17082860872947386, 4: 0.12546768756682242},
    {0: 0.037109375, 3: 0.17025221101954405, 4: 0.06021653898045596, 5: -0.017578125},
    {0: 0.03709200011850479, 3: 0.17038392571223998, 4: 0.10726203044637328, 5: -0.015319437748624402, 6: 0.008273789163814023},
    {0: 0.6241109587160757, 3: -3.3608926294469414, 4: -0.868219346841726, 5: 27.59209969944671, 6: 20.154067550477894, 7: -43.48988418106996},
    {0: 0.47766253643826434, 3: -2.4881146199716677, 4: -0.590290826836843, 5: 21.230051448181193, 6: 15.279233632882423, 7: -33.28821096898486, 8: -0.020331201708508627},
    {0: -0.9371424300859873, 3: 5.186372428844064, 4: 1.0914373489967295, 5: -8.149787010746927, 6: -18.52006565999696, 7: 22.739487099350505, 8: 2.4936055526796523, 9: -3.0467644718982196},
    {0: 2.273310147516538, 3: -10.53449546673725, 4: -2.0008720582248625, 5: -17.9589318631188, 6: 27.94888452941996, 7: -2.8589982771350235, 8: -8.87285693353063, 9: 12.360567175794303, 10: 0.6433927460157636},
)
_RK8_B = np.array([0.054293734116568765, 0.0, 0.0, 0.0, 0.0, 4.450312892752409, 1.8915178993145003, -5.801203960010585, 0.3111643669578199, -0.1521609496625161, 0.20136540080403034, 0.04471061572777259])
_RK8_A = np.zeros((12, 12))
for _i, _row in enumerate(_RK8_A_ROWS):
    for _j, _a in _row.items():
        _RK8_A[_i, _j] = _a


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
    return _steps(rk4_step, f, y0, t0, t1, steps, save)


def rk8_step(f: Callable, t, y, h):
    """One step of DOP853's eighth-order formula for ``dy/dt = f(t, y)``: stage ``i`` at
    ``t + c_i h`` from ``y + h sum_j a_ij k_j``, the step ``y + h sum_i b_i k_i``; the
    stages' slopes are kept in a buffer with a leading stage axis."""
    dtype = jnp.result_type(float)
    a, b, c = (jnp.asarray(m, dtype=dtype) for m in (_RK8_A, _RK8_B, _RK8_C))
    stages = b.shape[0]
    slopes = jax.tree.map(lambda x: jnp.zeros((stages,) + jnp.shape(x), jnp.result_type(x)), y)
    acc = jax.tree.map(jnp.zeros_like, y)

    def stage(carry, coef):
        slopes, acc = carry
        i, a_i, b_i, c_i = coef
        y_i = jax.tree.map(lambda yy, kk: yy + h * jnp.tensordot(a_i, kk, axes=1), y, slopes)
        k = f(t + c_i * h, y_i)
        slopes = jax.tree.map(lambda kk, ki: kk.at[i].set(ki), slopes, k)
        return (slopes, _axpy(b_i, k, acc)), None

    (_, acc), _ = jax.lax.scan(stage, (slopes, acc), (jnp.arange(stages), a, b, c))
    return _axpy(h, acc, y)


def rk8(f: Callable, y0, t0, t1, steps: int, save: bool = False):
    """:func:`rk4`'s contract with :func:`rk8_step` (12 evaluations of ``f`` per step)."""
    return _steps(rk8_step, f, y0, t0, t1, steps, save)


METHODS = {"rk4": rk4, "rk8": rk8}


def integrate(method: str, f: Callable, y0, t0, t1, steps: int, save: bool = False):
    """:func:`rk4` or :func:`rk8` by name (``"rk4"``, ``"rk8"``)."""
    if method not in METHODS:
        raise ValueError(f"integration method must be one of {sorted(METHODS)}, got {method!r}")
    return METHODS[method](f, y0, t0, t1, steps, save=save)


def _steps(step: Callable, f: Callable, y0, t0, t1, steps: int, save: bool):
    h = (t1 - t0) / steps

    def body(y, k):
        y1 = step(f, t0 + k * h, y, h)
        return y1, (y1 if save else None)

    y1, ys = jax.lax.scan(body, y0, jnp.arange(steps))
    if not save:
        return y1
    return jax.tree.map(lambda a, b: jnp.concatenate([a[None], b], axis=0), y0, ys)
