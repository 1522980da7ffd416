"""The straight-line reference (spec §3)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ffjax import dynamics as dyn
from ffjax.ik import initial_state
from ffjax.reference import reference, straight_line
from ffjax.system import lemur4, planar2

# lemur4's straight line is an 18 MB executable: compiled in memory only (conftest).
pytestmark = pytest.mark.usefixtures("no_persistent_cache_writes")

CASES = {
    "planar2": (planar2(), [0.5, 0.3], [0.8, 0.6]),
    "lemur4": (lemur4(), [0.8, -0.1, 0.4], [0.8, -0.1, 0.6]),
}


def run(system, start, goal, steps=100):
    q0 = jnp.asarray(initial_state(system, start)[: system.n_q])
    f = jax.jit(lambda a, b: straight_line(system, q0, a, b, 4.0, steps=steps))
    return f(jnp.asarray(start, dtype=float), jnp.asarray(goal, dtype=float))


@pytest.mark.parametrize("name", CASES)
def test_reference_reaches_goal_at_rest_with_zero_momentum(name):
    system, start, goal = CASES[name]
    ref = run(system, start, goal)
    assert not bool(ref.singular)
    assert float(ref.position_error) < 1e-9
    assert float(ref.velocity_error) < 1e-9
    lin, ang = jax.vmap(lambda q, qd: dyn.momentum(system, q, qd))(ref.q, ref.qd)
    assert np.abs(np.asarray(lin)).max() < 1e-12
    assert np.abs(np.asarray(ang)).max() < 1e-12
    assert np.abs(np.asarray(ref.q[-1] - ref.q[0])).max() > 0.01  # the satellite and the arm moved


def test_reference_cost_converges_at_fourth_order():
    system, start, goal = CASES["planar2"]
    costs = [float(run(system, start, goal, steps).cost) for steps in (10, 20, 40)]
    e1, e2 = abs(costs[0] - costs[2]), abs(costs[1] - costs[2])
    assert e2 < e1 / 8.0  # RK4 per phase: error ratio ~16 between 10 and 20 steps
    assert abs(costs[1] - costs[2]) < 1e-6 * costs[2]


def test_singular_example_flagged_and_regular_example_not():
    system = planar2()
    sing = reference(system, [0.5, 0.3], [0.9, 0.7], 4.0)
    assert sing["reference"] == "singular"
    assert sing["cost_straight"] is None
    assert sing["min_conditioning_ratio"] < 0.05
    ok = reference(system, [0.5, 0.3], [0.8, 0.6], 4.0)
    assert ok["reference"] == "ok"
    assert ok["min_conditioning_ratio"] > 0.10
    assert ok["cost_straight"] > 0


def test_reference_rejects_bad_input():
    with pytest.raises(ValueError, match=r"goal point \[3.0, 0.0\] is unreachable"):
        reference(planar2(), [0.5, 0.3], [3.0, 0.0], 4.0)
    with pytest.raises(ValueError, match="time of motion must be > 0"):
        reference(planar2(), [0.5, 0.3], [0.8, 0.6], -1.0)
