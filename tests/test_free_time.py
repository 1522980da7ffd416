"""Free final time: T as an unknown with H(tf) = 0 (H(tf) + nu^T d psi/d tf = 0 for a moving
target), checked against scans over fixed T."""

import jax
import numpy as np
import pytest

from ffjax import solution as fs
from ffjax.free_time import solve_free_time
from ffjax.system import planar2
from ffjax.target import LinearTarget, RotatingTarget
from ffjax.target import state as target_state

# Module fixtures compile once: keep this file on one pytest-xdist worker.
pytestmark = pytest.mark.xdist_group("free_time")

SYSTEM = planar2()
START, GOAL = np.array([0.5, 0.3]), np.array([0.8, 0.6])
CONFIG = fs.SingleShooting(steps=100, reference_steps=50)
WEIGHT = 1e-2


@pytest.fixture(scope="module")
def free():
    return solve_free_time(SYSTEM, START, GOAL, time_weight=WEIGHT, time_guess=4.0, solver=CONFIG)


def test_free_time_converges_with_zero_final_hamiltonian(free):
    r = free.to_dicts()[0]
    assert r["converged"], r
    assert r["residual"] <= 1e-9  # includes H(tf) + w = 0
    # J = C / T^3 + w T for this cost (roughly): the optimum is well inside (1, 16) s.
    assert 2.5 < r["time"] < 4.0
    assert r["reduction"] is None  # not the paper's fixed-time problem


def test_free_time_is_the_minimum_of_a_fixed_time_scan(free):
    t_star = float(free.duration)
    # J(T) ~ C / T^3 + w T is skewed: a parabola through +-10 % put its vertex 0.7 % off,
    # through +-3 % the bias is below 0.1 %.
    grid = t_star * np.array([0.97, 0.985, 1.0, 1.015, 1.03])
    scan = fs.solve(SYSTEM, np.tile(START, (5, 1)), np.tile(GOAL, (5, 1)), grid, solver=CONFIG)
    assert np.all(np.asarray(scan.converged))
    j = np.asarray(scan.cost_optimal) + WEIGHT * grid
    assert np.argmin(j) == 2
    a, b, c = np.polyfit(grid, j, 2)
    assert -b / (2 * a) == pytest.approx(t_star, rel=1e-3)
    # The fixed-time solve at T* has the free-time solution's cost.
    assert float(scan.cost_optimal[2]) == pytest.approx(float(free.cost_optimal), rel=1e-7)


# A grasp point drifting at 3.2 cm/s, at [0.8, 0.6] at t = 4 s.
DRIFT = np.array([-0.03, 0.01])
TARGET = LinearTarget(GOAL - 4.0 * DRIFT, DRIFT)
DRIFTS = np.stack([DRIFT, np.zeros(2), -DRIFT])
# A grasp point 0.1 m from the centre of a body tumbling at 0.1 rad/s (it accelerates).
TUMBLING = RotatingTarget(np.array([0.9, 0.6]), np.array([-0.1, 0.0]), np.array(0.1))
STARTS = np.array([START, [0.52, 0.3], [0.5, 0.32]])


@pytest.fixture(scope="module")
def capture():
    """One target per pair: drifting, at rest at GOAL (the fixed goal), drifting the other way."""
    targets = [LinearTarget(GOAL - 4.0 * d, d) for d in DRIFTS]
    return solve_free_time(SYSTEM, np.tile(START, (3, 1)), target=targets, time_weight=WEIGHT, time_guess=4.0,
                           solver=CONFIG)


def _scan(target, t_star):
    """Fixed-time solves at T* and +-1 %, each meeting the grasp point where it is then."""
    grid = t_star * np.array([0.99, 1.0, 1.01])
    goals, velocities = (np.asarray(a) for a in jax.vmap(lambda t: target_state(target, t))(grid))
    scan = fs.solve(SYSTEM, np.tile(START, (3, 1)), goals, grid, solver=CONFIG, goal_velocity=velocities)
    assert np.all(np.asarray(scan.converged))
    return grid, np.asarray(scan.objective) + WEIGHT * grid, scan


def test_a_target_at_rest_is_the_fixed_goal(free, capture):
    r = capture.to_dicts()[1]
    assert r["converged"], r
    # Both stop at |H(tf) + w| <= 1e-9, which fixes T to about 1e-7 s.
    assert float(capture.duration[1]) == pytest.approx(float(free.duration), rel=1e-6)
    assert float(capture.objective[1]) == pytest.approx(float(free.objective), rel=1e-6)
    # Drifting towards the start is met sooner than away from it.
    assert float(capture.duration[0]) < float(capture.duration[1]) < float(capture.duration[2])


def test_a_drifting_goal_is_its_linear_target(capture):
    same = solve_free_time(SYSTEM, np.tile(START, (3, 1)), GOAL, goal_velocity=DRIFTS, goal_time=4.0,
                           time_weight=WEIGHT, time_guess=4.0, solver=CONFIG)
    np.testing.assert_allclose(np.asarray(same.duration), np.asarray(capture.duration), rtol=1e-12)


@pytest.mark.parametrize("case", ["drifting", "tumbling"])
def test_moving_target_capture_time_is_the_minimum_of_a_fixed_time_scan(case, capture):
    if case == "drifting":
        target, sol = TARGET, jax.tree.map(lambda a: a[0], capture)
    else:  # one target for three pairs; the scan is the first pair's
        sol = jax.tree.map(lambda a: a[0], solve_free_time(SYSTEM, STARTS, target=TUMBLING, time_weight=WEIGHT,
                                                           time_guess=4.0, solver=CONFIG))
        target = TUMBLING
    r = sol.to_dicts()[0]
    assert r["converged"], r
    assert r["residual"] <= 1e-9  # includes H(tf) + w + nu^T d psi/d tf = 0
    # The replay meets the grasp point where it is at T*, with its velocity.
    assert r["openloop_position_error"] <= 1e-6 and r["openloop_velocity_error"] <= 1e-6
    t_star = float(sol.duration)
    # Through +-1 % the parabola's vertex is 7e-5 from T* (the skew of J(T)); without
    # nu^T d psi/d tf the drifting target's condition gives a T 2.4 % longer.
    grid, j, scan = _scan(target, t_star)
    assert np.argmin(j) == 1
    a, b, _ = np.polyfit(grid, j, 2)
    assert a > 0 and -b / (2 * a) == pytest.approx(t_star, rel=5e-4)
    assert float(scan.objective[1]) == pytest.approx(float(sol.objective), rel=1e-7)


def test_free_time_rejects_bad_input():
    with pytest.raises(ValueError, match="time_weight must be > 0"):
        solve_free_time(SYSTEM, START, GOAL, time_weight=0.0)
    with pytest.raises(ValueError, match="bounds must satisfy"):
        solve_free_time(SYSTEM, START, GOAL, time_weight=1e-2, time_guess=4.0, bounds=(5.0, 8.0))
    with pytest.raises(ValueError, match="exactly one of goal"):
        solve_free_time(SYSTEM, START, GOAL, target=TARGET, time_weight=1e-2)
    with pytest.raises(ValueError, match="goal_velocity goes with goal"):
        solve_free_time(SYSTEM, START, target=TARGET, goal_velocity=DRIFT, time_weight=1e-2)
    with pytest.raises(ValueError, match="position must have shape"):
        solve_free_time(SYSTEM, START, target=LinearTarget(np.zeros(3), np.zeros(3)), time_weight=1e-2)
    with pytest.raises(ValueError, match="a list of 3"):
        solve_free_time(SYSTEM, STARTS, target=[TARGET, TARGET], time_weight=1e-2)
    with pytest.raises(ValueError, match="of one kind"):
        solve_free_time(SYSTEM, STARTS, target=[TARGET, TARGET, TUMBLING], time_weight=1e-2)
    with pytest.raises(ValueError, match="goal_velocity must have shape"):
        solve_free_time(SYSTEM, START, GOAL, goal_velocity=[0.1], time_weight=1e-2)
    with pytest.raises(ValueError, match="goal_time goes with goal_velocity"):
        solve_free_time(SYSTEM, START, GOAL, goal_time=3.0, time_weight=1e-2)
