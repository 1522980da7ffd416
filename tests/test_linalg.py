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
