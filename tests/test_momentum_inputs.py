"""Non-zero initial momentum, thruster forces on the satellite, capture of a moving target."""

import jax.numpy as jnp
import numpy as np
import pytest

from ffjax import dynamics as dyn
from ffjax import solution as fs
from ffjax import wrench
from ffjax.system import lemur4, planar2

SYSTEM = planar2()
START, GOAL = np.array([0.5, 0.3]), np.array([0.8, 0.6])
CONFIG = fs.SingleShooting(steps=100, reference_steps=50)
BURN = wrench.ThrusterBurn(force=(0.0, 0.5, 0.0), torque=(0.0, 0.0, 0.05), t_on=1.0, t_off=3.0, ramp=0.2)
V0 = np.array([0.02, 0.0, 0.02, 0.0, 0.0])  # satellite drifting along x and turning
GOAL_VELOCITY = np.array([-0.05, 0.0])


@pytest.fixture(scope="module")
def moving():
    return fs.solve(SYSTEM, START, GOAL, 4.0, solver=CONFIG, initial_velocity=V0, goal_velocity=GOAL_VELOCITY,
                    wrench=BURN)


def test_moving_case_converges_to_the_moving_grasp_point(moving):
    r = moving.to_dicts()[0]
    assert r["converged"] and r["path"] == "homotopy", r
    assert r["reduction"] is None  # the straight line belongs to the paper's problem only
    np.testing.assert_allclose(np.asarray(moving.trajectory.ee_position[-1]), GOAL, atol=1e-8)
    np.testing.assert_allclose(np.asarray(moving.trajectory.ee_velocity[-1]), GOAL_VELOCITY, atol=1e-8)
    np.testing.assert_allclose(np.asarray(moving.trajectory.qd[0]), V0, atol=0)


def test_momentum_history_equals_initial_momentum_plus_impulse(moving):
    tr = moving.trajectory
    t = np.asarray(tr.t)
    mom = [dyn.momentum(SYSTEM, q, qd) for q, qd in zip(tr.q, tr.qd)]
    lin = np.array([np.asarray(m[0]) for m in mom])
    ang = np.array([np.asarray(m[1]) for m in mom])
    x = np.concatenate([np.asarray(tr.q), np.asarray(tr.qd)], axis=1)
    inputs = [BURN(tt, jnp.asarray(xx), SYSTEM) for tt, xx in zip(t, x)]
    force = np.array([np.asarray(f) for f, _ in inputs])
    # dL/dt about the origin = H_s + r_s x F_s (r_s the satellite CoM, z = 0 in the plane)
    r_s = np.concatenate([np.asarray(tr.q[:, :2]), np.zeros((t.size, 1))], axis=1)
    torque = np.array([np.asarray(h) for _, h in inputs]) + np.cross(r_s, force)

    def integral(f):  # Simpson on the uniform grid, cumulative at even nodes
        h = t[1] - t[0]
        out = [np.zeros(3)]
        for k in range(2, t.size, 2):
            out.append(out[-1] + h / 3 * (f[k - 2] + 4 * f[k - 1] + f[k]))
        return np.array(out)

    assert np.abs(lin[0]).max() > 0.1  # the initial momentum is not zero
    np.testing.assert_allclose(lin[::2] - lin[0], integral(force), atol=1e-6)
    np.testing.assert_allclose(ang[::2] - ang[0], integral(torque), atol=1e-6)
    assert abs(lin[-1, 1] - lin[0, 1]) == pytest.approx(0.5 * 1.8, rel=1e-3)  # 0.5 N for 1.8 s (smooth edges)


def test_wrench_models_and_bad_input():
    gg = wrench.GravityGradient(mean_motion=0.0011)
    x = jnp.zeros(20).at[4].set(0.3)  # pitched satellite: a gradient torque about y
    _, h = gg(0.0, x, lemur4())
    assert abs(float(h[1])) > 0 and abs(float(h[0])) < 1e-18
    with pytest.raises(ValueError, match="spatial system"):
        gg(0.0, jnp.zeros(10), SYSTEM)
    with pytest.raises(ValueError, match="t_on < t_off"):
        wrench.ThrusterBurn(force=(1.0, 0.0, 0.0), t_on=2.0, t_off=1.0)
    with pytest.raises(ValueError, match=r"initial_velocity must have shape \(5,\)"):
        fs.solve(SYSTEM, START, GOAL, 4.0, initial_velocity=[0.1, 0.0])
    with pytest.raises(ValueError, match=r"goal_velocity must have shape \(2,\)"):
        fs.solve(SYSTEM, START, GOAL, 4.0, goal_velocity=[0.1, 0.0, 0.0])
