"""Non-zero initial momentum, thruster forces on the satellite, capture of a moving target."""

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.interpolate import CubicSpline

from ffjax import dynamics as dyn
from ffjax import solution as fs
from ffjax import wrench
from ffjax.system import lemur4, planar2

# Module fixtures compile once: keep this file on one pytest-xdist worker.
pytestmark = pytest.mark.xdist_group("momentum_inputs")

SYSTEM = planar2()
START, GOAL = np.array([0.5, 0.3]), np.array([0.8, 0.6])
CONFIG = fs.SingleShooting(steps=100, reference_steps=50)
# 0.5 s edges: resolved by 100 RK4 steps (with 0.2 s edges the momentum inside them was off by 3e-6 N s).
BURN = wrench.ThrusterBurn(force=(0.0, 0.5, 0.0), torque=(0.0, 0.0, 0.05), t_on=1.0, t_off=3.0, ramp=0.5)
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
    """dP/dt = F_s and dL/dt = H_s + r_s x F_s (eq 5-6): the momentum of the solution,
    from the body velocities, against the impulse of the inputs integrated on a grid 100x
    finer than the solver's (the burn's edges are too short for a quadrature on it)."""
    tr = moving.trajectory
    t = np.asarray(tr.t)
    mom = [dyn.momentum(SYSTEM, q, qd) for q, qd in zip(tr.q, tr.qd)]
    lin = np.array([np.asarray(m[0]) for m in mom])
    ang = np.array([np.asarray(m[1]) for m in mom])
    fine = np.linspace(0.0, t[-1], 100 * (t.size - 1) + 1)
    level = np.asarray(BURN.level(jnp.asarray(fine)))
    force = level[:, None] * np.asarray(BURN.force)
    r_s = np.stack([CubicSpline(t, np.asarray(tr.q[:, k]))(fine) for k in range(2)] + [np.zeros_like(fine)], axis=1)
    torque = level[:, None] * np.asarray(BURN.torque) + np.cross(r_s, force)

    def impulse(f):  # Simpson over each solver interval (100 fine steps), cumulative at the nodes
        h = fine[1] - fine[0]
        blocks = f[:-1].reshape(t.size - 1, 100, 3)
        ends = np.concatenate([blocks[1:, 0], f[-1:]], axis=0)
        per = h / 3 * (blocks[:, 0] + 4 * blocks[:, 1::2].sum(1) + 2 * blocks[:, 2::2].sum(1) + ends)
        return np.concatenate([np.zeros((1, 3)), np.cumsum(per, axis=0)])

    assert np.abs(lin[0]).max() > 0.1  # the initial momentum is not zero
    np.testing.assert_allclose(lin - lin[0], impulse(force), atol=1e-6)
    np.testing.assert_allclose(ang - ang[0], impulse(torque), atol=1e-6)
    assert lin[-1, 1] - lin[0, 1] == pytest.approx(0.5 * 1.5, abs=1e-6)  # 0.5 N for 2 s less half of each edge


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
