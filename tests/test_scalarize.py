"""The scalarized hot loop equals the original functions; the helpers it relies on."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ffjax import ocp
from ffjax.reference import path_tangent, reference_motion
from ffjax import solution as fs
from ffjax.constant import Constant
from ffjax.ik import initial_state
from ffjax.linalg import solve
from ffjax.scalarize import fold, scalarize
from ffjax.system import planar2

SYSTEM = planar2()


def _random_states(n, rng):
    x0 = initial_state(SYSTEM, np.array([0.6, 0.4]))
    nx = x0.shape[0]
    y = np.concatenate([np.tile(x0, (n, 1)), rng.normal(size=(n, nx))], axis=1)
    y[:, :nx] += 0.3 * rng.normal(size=(n, nx))
    return jnp.asarray(y)


def test_scalarized_extremal_rhs_equals_original_under_vmap():
    rng = np.random.default_rng(1)
    prob = fs.make_problem(SYSTEM, initial_state(SYSTEM, np.array([0.6, 0.4])), jnp.array([0.8, 0.5]), 4.0)
    ys = _random_states(8, rng)
    plain = jax.jit(jax.vmap(lambda y: ocp.extremal_rhs(prob, 0.3, y)))(ys)
    fast = ocp.extremal_rhs_function(prob)
    scalar = jax.jit(jax.vmap(lambda y: fast(0.3, y)))(ys)
    assert fast is ocp.extremal_rhs_function(prob)  # cached per system and cost
    np.testing.assert_allclose(np.asarray(scalar), np.asarray(plain), rtol=1e-11, atol=1e-12)
    # The folded program has far fewer operations than the original.
    n_plain = len(jax.make_jaxpr(lambda y: ocp.extremal_rhs(prob, 0.3, y))(ys[0]).jaxpr.eqns)
    inner = jax.make_jaxpr(lambda y: fast(0.3, y))(ys[0]).jaxpr.eqns[0].params["jaxpr"].jaxpr
    assert all(e.primitive.name not in ("dot_general", "reduce_sum", "pad", "transpose") for e in inner.eqns)
    assert n_plain > 1000


def test_scalarized_reference_rates_equal_original():
    rng = np.random.default_rng(2)
    q0 = jnp.asarray(initial_state(SYSTEM, np.array([0.6, 0.4]))[: SYSTEM.n_q])
    delta = jnp.array([0.2, 0.1])
    folded = fold(reference_motion, SYSTEM)
    for _ in range(3):
        q = q0 + 0.2 * jnp.asarray(rng.normal(size=q0.shape))
        a = reference_motion(SYSTEM, q, delta, 0.3, -0.1)
        b = jax.jit(folded)(q, delta, 0.3, -0.1)
        for x, y in zip(a, b):
            np.testing.assert_allclose(np.asarray(y), np.asarray(x), rtol=1e-11, atol=1e-13)


def test_traced_system_falls_back_to_the_plain_function():
    q = jnp.asarray(initial_state(SYSTEM, np.array([0.6, 0.4]))[: SYSTEM.n_q])
    out = jax.jit(lambda s: fold(path_tangent, s)(q, jnp.array([0.1, 0.0])))(SYSTEM)
    np.testing.assert_allclose(np.asarray(out), np.asarray(path_tangent(SYSTEM, q, jnp.array([0.1, 0.0]))), rtol=1e-12)


def test_operation_limit_and_unsupported_primitive_fall_back():
    f = lambda x: jnp.sin(x) * x + 1.0  # noqa: E731
    x = jnp.linspace(0.0, 1.0, 5)
    np.testing.assert_allclose(np.asarray(scalarize(f, max_operations=1)(x)), np.asarray(f(x)), rtol=0)
    np.testing.assert_allclose(np.asarray(scalarize(f)(x)), np.asarray(f(x)), rtol=1e-15)
    # An unsupported primitive is named in a warning and the plain function runs instead.
    with pytest.warns(UserWarning, match="cumsum"):
        out = scalarize(jnp.cumsum)(x)
    np.testing.assert_allclose(np.asarray(out), np.cumsum(np.asarray(x)), rtol=1e-15)


def test_mixed_dtype_arithmetic_is_exact():
    """The scalar program's arithmetic takes the types ``jnp`` would: float64 and float32
    values with Python floats and each other, integers and booleans (these through the
    operators), so every output equals the plain function's bit for bit."""

    def f(x, y, n, flag):
        a = x * 2.5 + y[0] - 1.5 / x - x * x
        b = (n * 3 - n).astype(jnp.float64) / x + jnp.where(flag, -x, x**3)
        return a, b, y * 0.5 - y[1] * y, n + 1

    args = (jnp.array([0.3, -1.7, 2.9]), jnp.array([1.25, -0.5], jnp.float32), jnp.array([3, -4, 7], jnp.int32),
            jnp.array([True, False, True]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # scalarized, not the plain function's fallback
        outs = jax.jit(scalarize(f))(*args)
    for got, want in zip(outs, jax.jit(f)(*args)):
        assert got.dtype == want.dtype
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


def test_unrolled_solve_pivots():
    rng = np.random.default_rng(3)
    for m in (2, 3, 6):
        a = rng.normal(size=(m, m))
        a[0, 0] = 0.0  # a zero leading pivot needs the row swap
        b = rng.normal(size=(m, 2))
        np.testing.assert_allclose(np.asarray(solve(jnp.asarray(a), jnp.asarray(b))), np.linalg.solve(a, b), rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(np.asarray(solve(jnp.asarray(a), jnp.asarray(b[:, 0]))), np.linalg.solve(a, b[:, 0]), rtol=1e-10, atol=1e-12)


def test_constant_hashes_by_value():
    a, b = Constant(planar2()), Constant(planar2())
    assert a == b and hash(a) == hash(b)
    heavier = planar2()
    heavier = type(heavier)(**{**heavier.__dict__, "base_mass": np.asarray(heavier.base_mass) * 2.0})
    assert Constant(heavier) != a
