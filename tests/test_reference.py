"""The straight-line reference (spec §3)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from fresh_interpreter import arrays_in_child

from ffjax import dynamics as dyn
from ffjax.ik import initial_state
from ffjax.reference import reference, straight_line
from ffjax.system import lemur4, planar2

CASES = {
    "planar2": (planar2(), [0.5, 0.3], [0.8, 0.6]),
    "lemur4": (lemur4(), [0.8, -0.1, 0.4], [0.8, -0.1, 0.6]),
}


def run(system, start, goal, steps=100):
    q0 = jnp.asarray(initial_state(system, start)[: system.n_q])
    f = jax.jit(lambda a, b: straight_line(system, q0, a, b, 4.0, steps=steps))
    return f(jnp.asarray(start, dtype=float), jnp.asarray(goal, dtype=float))


def checked_quantities(system, start, goal) -> dict:
    """What the test checks of a straight line, as arrays: its singular flag, final errors,
    path and momentum."""
    ref = run(system, start, goal)
    lin, ang = jax.vmap(lambda q, qd: dyn.momentum(system, q, qd))(ref.q, ref.qd)
    return dict(singular=ref.singular, position_error=ref.position_error, velocity_error=ref.velocity_error,
                q=ref.q, lin=lin, ang=ang)


def checked_case(name: str) -> dict:
    return checked_quantities(*CASES[name])


@pytest.mark.parametrize("name", CASES)
def test_reference_reaches_goal_at_rest_with_zero_momentum(name, tmp_path):
    """Each straight line is compiled and checked in a fresh interpreter (lemur4's is an
    18 MB executable; ``tests/fresh_interpreter.py`` says why)."""
    ref = arrays_in_child("test_reference", "checked_case", [name], tmp_path)
    assert not bool(ref["singular"])
    assert float(ref["position_error"]) < 1e-9
    assert float(ref["velocity_error"]) < 1e-9
    assert np.abs(np.asarray(ref["lin"])).max() < 1e-12
    assert np.abs(np.asarray(ref["ang"])).max() < 1e-12
    q = np.asarray(ref["q"])
    assert np.abs(q[-1] - q[0]).max() > 0.01  # the satellite and the arm moved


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
