"""The straight-line reference (spec §3)."""

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ffjax import dynamics as dyn
from ffjax.ik import initial_state
from ffjax.reference import REACH_TOLERANCE, SINGULAR_RATIO, reference, straight_line
from ffjax.study import random_pairs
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


# Each straight line is compiled and checked in a fresh interpreter: in a pytest worker
# that had compiled much of the suite before, jaxlib 0.10.2's CPU backend segfaulted on
# the worker's main thread (faulthandler) compiling lemur4's (an 18 MB executable;
# ``backend_compile_and_load``, three clean-clone suites) and, once, writing planar2's to
# the persistent cache (``compilation_cache.put_executable_and_time``, a clean-clone suite
# of 2026-12-19), never in a fresh process (1 MiB and 4 MiB main-thread stacks included).
# A crash there fails this test with the child's output, not the worker.  The child sets
# up as the entry points do, without the suite's cache (no ``JAX_*`` variables).
CHILD = """
import sys
from ffjax.cli import large_thread_stacks, serial_lapack
large_thread_stacks(); serial_lapack()
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
sys.path.insert(0, sys.argv[1])
from test_reference import CASES, checked_quantities
np.savez(sys.argv[2], **checked_quantities(*CASES[sys.argv[3]]))
"""


def checked_in_child(name: str, tmp_path) -> dict:
    out = tmp_path / "ref.npz"
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")}
    proc = subprocess.run([sys.executable, "-c", CHILD, os.path.dirname(__file__), str(out), name],
                          capture_output=True, text=True, timeout=900, env=env)
    assert proc.returncode == 0, f"child exited with {proc.returncode}:\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}"
    return dict(np.load(out))


@pytest.mark.parametrize("name", CASES)
def test_reference_reaches_goal_at_rest_with_zero_momentum(name, tmp_path):
    ref = checked_in_child(name, tmp_path)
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


def test_path_that_jumps_a_singularity_between_samples_is_flagged():
    """Seed-2 study pair 453: at the study's 100 RK4 steps per phase the sampled det J*
    stays above 5 % of its start value (the steps jump across the singularity that 200
    steps show as a change of sign), but the end effector ends far from the goal."""
    system = planar2()
    start, goal = random_pairs("planar2", 512, 2).reshape(-1, 2, 2)[453]
    coarse, fine = run(system, start, goal, 100), run(system, start, goal, 200)
    assert float(fine.min_conditioning_ratio) < 0.0  # singular by the conditioning rule
    assert float(coarse.min_conditioning_ratio) > SINGULAR_RATIO  # which its samples missed
    assert float(coarse.position_error) > 100 * REACH_TOLERANCE
    assert bool(coarse.singular) and bool(fine.singular)


def test_reference_rejects_bad_input():
    with pytest.raises(ValueError, match=r"goal point \[3.0, 0.0\] is unreachable"):
        reference(planar2(), [0.5, 0.3], [3.0, 0.0], 4.0)
    with pytest.raises(ValueError, match="time of motion must be > 0"):
        reference(planar2(), [0.5, 0.3], [0.8, 0.6], -1.0)
