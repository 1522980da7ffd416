"""Moving grasp points: velocities by autodiff against the closed forms."""

import jax.numpy as jnp
import numpy as np
import pytest

from ffjax.target import LinearTarget, RotatingTarget, state


def test_linear_target_moves_at_its_velocity():
    tgt = LinearTarget(jnp.array([0.9, 0.5]), jnp.array([-0.03, 0.01]))
    p, v = state(tgt, 2.5)
    np.testing.assert_allclose(p, [0.9 - 0.075, 0.5 + 0.025], atol=1e-15)
    np.testing.assert_allclose(v, [-0.03, 0.01], atol=1e-15)


@pytest.mark.parametrize("axis", [None, (0.3, -0.2, 0.9)])
def test_rotating_target_velocity_is_omega_cross_offset(axis):
    if axis is None:  # planar: about the plane's normal
        tgt = RotatingTarget(jnp.array([0.9, 0.6]), jnp.array([-0.1, 0.05]), jnp.array(0.4))
        omega = jnp.array([0.0, 0.0, 0.4])
    else:
        tgt = RotatingTarget(jnp.array([0.8, -0.1, 0.5]), jnp.array([0.0, 0.1, -0.05]), jnp.array(0.4), jnp.array(axis))
        omega = 0.4 * jnp.array(axis) / jnp.linalg.norm(jnp.array(axis))
    for t in (0.0, 1.3, 3.7):
        p, v = state(tgt, t)
        rel = p - tgt.center
        assert float(jnp.linalg.norm(rel)) == pytest.approx(float(jnp.linalg.norm(tgt.offset)), rel=1e-14)
        expect = jnp.cross(omega, jnp.pad(rel, (0, 3 - rel.shape[0])))[: rel.shape[0]]
        np.testing.assert_allclose(v, expect, atol=1e-14)
    # Half a turn puts the grasp point opposite its start (the rotation axis component kept).
    p, _ = state(tgt, np.pi / 0.4)
    k = omega / jnp.linalg.norm(omega)
    off = jnp.pad(tgt.offset, (0, 3 - tgt.offset.shape[0]))
    along = jnp.dot(k, off) * k
    np.testing.assert_allclose(jnp.pad(p - tgt.center, (0, 3 - p.shape[0])), 2 * along - off, atol=1e-14)
