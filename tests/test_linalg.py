"""Least squares without an SVD of the tall matrix (``ffjax.linalg.lstsq_tall``) against
LAPACK's (numpy's ``lstsq``), including a rank-deficient matrix and under ``vmap``."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ffjax.linalg import lstsq_tall


@pytest.mark.parametrize("condition", [1.0, 1e4, 1e8])
def test_tall_least_squares_agree_with_lapack(condition):
    rng = np.random.default_rng(3)
    u, _ = np.linalg.qr(rng.normal(size=(600, 4)))
    v, _ = np.linalg.qr(rng.normal(size=(4, 4)))
    a = 3.0 * u @ np.diag(np.geomspace(1.0, 1.0 / condition, 4)) @ v.T
    b = rng.normal(size=600)
    x = np.asarray(lstsq_tall(jnp.asarray(a), jnp.asarray(b)))
    expected = np.linalg.lstsq(a, b, rcond=None)[0]
    # Both within about condition * eps of the exact solution.
    assert np.max(np.abs(x - expected)) <= 50 * condition * np.finfo(float).eps * np.max(np.abs(expected))


def test_rank_deficient_gives_the_minimum_norm_solution_and_vmaps():
    rng = np.random.default_rng(4)
    base = rng.normal(size=(3, 200, 3))
    a = np.concatenate([base, 2.0 * base[:, :, :1] - base[:, :, 1:2]], axis=2)  # rank 3 of 4
    b = rng.normal(size=(3, 200))
    x = np.asarray(jax.vmap(lstsq_tall)(jnp.asarray(a), jnp.asarray(b)))
    for i in range(3):
        expected = np.linalg.lstsq(a[i], b[i], rcond=None)[0]
        np.testing.assert_allclose(x[i], expected, rtol=1e-10, atol=1e-12)
        assert abs(np.linalg.norm(x[i]) - np.linalg.norm(expected)) <= 1e-10 * np.linalg.norm(expected)


def _svd_operand_shapes(jaxpr) -> list:
    """The operand shapes of every ``svd`` in ``jaxpr`` and the jaxprs inside it."""
    shapes = []
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "svd":
            shapes.append(tuple(eqn.invars[0].aval.shape))
        for value in eqn.params.values():
            for sub in value if isinstance(value, (tuple, list)) else (value,):
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    shapes += _svd_operand_shapes(inner)
    return shapes


def test_the_guess_takes_no_svd_of_its_tall_matrix():
    """The linear-adjoint guess's least squares (606 x 4 for planar2) decomposes only the
    4 x 4 R: on a GPU an SVD of the tall matrix allocated a 606 x 606 U per pair."""
    from ffjax import solution as fs
    from ffjax.guess import linear_adjoint_guess
    from ffjax.ik import initial_state
    from ffjax.reference import straight_line
    from ffjax.system import planar2

    system = planar2()
    start, goal = np.array([0.5, 0.3]), np.array([0.8, 0.6])
    x0 = jnp.asarray(initial_state(system, start))
    problem = fs.make_problem(system, x0, jnp.asarray(goal), 4.0)
    ref = straight_line(system, x0[: system.n_q], jnp.asarray(start), jnp.asarray(goal), 4.0, steps=100)
    x = jnp.concatenate([ref.q, ref.qd], axis=1)
    jaxpr = jax.make_jaxpr(lambda t, xx, u: linear_adjoint_guess(problem, t, xx, u))(ref.t, x, ref.u).jaxpr
    shapes = _svd_operand_shapes(jaxpr)
    assert shapes, "the guess's least squares has no SVD at all (the 4 x 4 one is expected)"
    assert all(max(s[-2:]) <= problem.n_terminal for s in shapes), shapes
