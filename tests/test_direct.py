"""The direct transcription (ffjax/direct.py) and the single-shooting guess it gives.

Small sizes on planar2 (its derivative graphs compile in seconds; lemur4's take minutes,
see benchmarks/lemur4_paper_case.py).  One jitted direct solve is shared by the tests."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ffjax
from ffjax import direct, ocp, shooting
from ffjax.ik import initial_state
from ffjax.solution import make_problem

# Module fixtures compile once: keep this file on one pytest-xdist worker.
pytestmark = pytest.mark.xdist_group("direct")

OPTIONS = direct.DirectTranscription(knots=41, substeps=2)


@pytest.fixture(scope="module")
def case():
    system = ffjax.planar2()
    p = make_problem(system, initial_state(system, np.array([0.5, 0.3])), np.array([0.8, 0.6]), 4.0)
    z0, res = jax.jit(lambda pp: direct.direct_guess(pp, OPTIONS))(p)
    return p, z0, res


def test_direct_converges_and_meets_terminal_conditions(case):
    p, _, res = case
    assert int(res.result) == direct.DIRECT_RESULTS.successful, direct.DIRECT_RESULTS.names[int(res.result)]
    psi = ocp.terminal_function(p, res.x[-1])
    assert float(jnp.max(jnp.abs(psi))) <= OPTIONS.tol
    assert float(res.stationarity) <= OPTIONS.stationarity_tol


def test_direct_states_satisfy_the_dynamics(case):
    """Knot states equal an independent RK4 re-integration of the interpolated torques at
    four times the step (defects at the transcription's own order)."""
    p, _, res = case
    h = p.duration / (OPTIONS.knots - 1)

    def rhs(t, x):
        return ocp.dynamics(p, x, jnp.stack([jnp.interp(t, res.t, res.u[:, j]) for j in range(res.u.shape[1])]), t)

    from ffjax.integrate import rk4

    # One compiled interval, called for each (op by op, each call compiled a program of
    # its own: 39 of them, 340 s of compilation on the 2-core CPU without the cache).
    interval = jax.jit(lambda x, t0, t1: rk4(rhs, x, t0, t1, 4 * OPTIONS.substeps))
    xs = [p.x0]
    for k in range(OPTIONS.knots - 1):
        xs.append(interval(xs[-1], k * h, (k + 1) * h))
    defect = float(jnp.max(jnp.abs(jnp.stack(xs) - res.x)))
    assert defect < 1e-7, defect


def test_direct_cost_below_straight_line(case):
    p, _, res = case
    ref = ffjax.reference(p.system, [0.5, 0.3], [0.8, 0.6], 4.0)
    # README: planar2 optimum 0.00463885 (200 RK4 steps of the extremal); the 41-knot
    # piecewise-linear torques are a restriction, so slightly above, far below 0.0130.
    assert 0.00463 < float(res.cost) < 0.0047, float(res.cost)
    assert float(res.cost) < ref["cost_straight"]


def test_shooting_from_direct_guess_converges(case):
    p, z0, _ = case
    root = shooting.solve_shooting(p, z0, 100, shooting.LevenbergMarquardt())
    assert int(root.result) == shooting.RESULTS.successful
    assert float(root.residual) <= 1e-9
    assert int(root.iterations) <= 8, int(root.iterations)


def test_costate_guess_is_close_to_the_extremal(case):
    """The NLP's discrete adjoint at t0 and its nu approximate the PMP unknowns."""
    p, z0, _ = case
    z = shooting.solve_shooting(p, z0, 100, shooting.LevenbergMarquardt()).z
    rel = float(jnp.max(jnp.abs(z0 - z)) / jnp.max(jnp.abs(z)))
    assert rel < 0.05, rel


def test_options_are_validated():
    with pytest.raises(ValueError, match="knots must be an integer >= 3"):
        direct.DirectTranscription(knots=2)
    with pytest.raises(ValueError, match="substeps must be an integer >= 1"):
        direct.DirectTranscription(substeps=0)
    with pytest.raises(ValueError, match="tol must be > 0"):
        direct.DirectTranscription(tol=0.0)


def test_wrong_initial_torques_shape_is_rejected():
    system = ffjax.planar2()
    p = make_problem(system, initial_state(system, np.array([0.5, 0.3])), np.array([0.8, 0.6]), 4.0)
    with pytest.raises(ValueError, match="w0 must have shape"):
        direct.direct_guess(p, OPTIONS, w0=jnp.zeros((10, 2)))
