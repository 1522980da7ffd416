"""The fixed-step Runge-Kutta methods: their order against an exact solution, pytree states,
and the choice of method by name."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ffjax import solution as fs
from ffjax.integrate import integrate, rk4, rk8


def _exact_problem():
    # y' = y cos t, y(0) = 1: y = exp(sin t) (non-autonomous: the stage nodes c_i matter)
    return (lambda t, y: y * jnp.cos(t)), jnp.ones(1), 3.0, lambda t: np.exp(np.sin(t))


@pytest.mark.parametrize("method, order", [(rk4, 4), (rk8, 8)])
def test_order_against_the_exact_solution(method, order):
    f, y0, t1, exact = _exact_problem()
    errors = [abs(float(jax.jit(lambda y: method(f, y, 0.0, t1, n))(y0)[0]) - exact(t1)) for n in (6, 12)]
    observed = np.log2(errors[0] / errors[1])
    assert order - 0.7 <= observed <= order + 1.0, (errors, observed)


def test_rk8_saves_the_nodes_and_integrates_backward():
    f, y0, t1, exact = _exact_problem()
    ys = jax.jit(lambda y: rk8(f, y, 0.0, t1, 24, save=True))(y0)
    assert ys.shape == (25, 1)
    np.testing.assert_allclose(np.asarray(ys[:, 0]), exact(np.linspace(0.0, t1, 25)), rtol=1e-10)
    back = jax.jit(lambda y: rk8(f, y, t1, 0.0, 24))(ys[-1])
    np.testing.assert_allclose(np.asarray(back), np.asarray(y0), rtol=1e-10)


def test_rk8_pytree_state_equals_the_array_state():
    def f(t, y):
        return dict(a=-y["b"] * (1.0 + 0.1 * t), b=y["a"])

    tree = jax.jit(lambda y: rk8(f, y, 0.0, 2.0, 10))(dict(a=jnp.array([1.0, 0.5]), b=jnp.array([0.0, 0.2])))

    def g(t, y):
        a, b = y[:2], y[2:]
        return jnp.concatenate([-b * (1.0 + 0.1 * t), a])

    flat = jax.jit(lambda y: rk8(g, y, 0.0, 2.0, 10))(jnp.array([1.0, 0.5, 0.0, 0.2]))
    np.testing.assert_allclose(np.concatenate([tree["a"], tree["b"]]), flat, rtol=0, atol=1e-15)


def test_method_names_are_checked():
    f, y0, t1, _ = _exact_problem()
    with pytest.raises(ValueError, match="rk4"):
        integrate("rk5", f, y0, 0.0, t1, 4)
    with pytest.raises(ValueError, match="shooting_method"):
        fs.SingleShooting(shooting_method="euler")
    for bad in (0, 2.5, True):
        with pytest.raises(ValueError, match="shooting_steps"):
            fs.SingleShooting(shooting_steps=bad)
