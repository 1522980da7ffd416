"""Alternative cost functionals through the same autodiff PMP path (issue 6).

Each built-in cost is solved on the planar2 paper pair; its optimum must beat the paper's
torque-optimal trajectory on its own criterion (and the torque optimum must beat it on the
torque cost: each is optimal for what it minimizes)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ffjax import costs, ocp
from ffjax import solution as fs
from ffjax.ik import initial_state
from ffjax.system import lemur4, planar2

# Module fixtures compile once: keep this file on one pytest-xdist worker.
pytestmark = pytest.mark.xdist_group("costs")

SYSTEM = planar2()
START, GOAL = np.array([0.5, 0.3]), np.array([0.8, 0.6])
CONFIG = fs.SingleShooting(steps=100, reference_steps=50)
ALTERNATIVES = ["weighted_torque", "satellite_rate", "satellite_attitude", "reaction_wrench", "arm_kinetic_energy"]


def _value(cost, sol):
    tr = sol.trajectory
    return float(costs.functional_value(cost, SYSTEM, tr.t, jnp.concatenate([tr.q, tr.qd], axis=1), tr.u))


@pytest.fixture(scope="module")
def torque_optimum():
    sol = fs.solve(SYSTEM, START, GOAL, 4.0, solver=CONFIG)
    assert bool(sol.converged)
    return sol


@pytest.mark.parametrize("name", ALTERNATIVES)
def test_builtin_optimum_beats_torque_optimum_on_its_own_criterion(name, torque_optimum):
    cost = costs.BUILTIN[name]
    sol = fs.solve(SYSTEM, START, GOAL, 4.0, solver=CONFIG, cost=cost)
    rec = jax.tree.map(lambda a: a[None], sol)
    r = fs.Solution.to_dicts(rec)[0]
    assert r["converged"], r
    own, other = _value(cost, sol), _value(cost, torque_optimum)
    # The solver's own integral of L (RK4 along the extremal) equals Simpson on its grid.
    assert r["objective"] == pytest.approx(own, rel=1e-6)
    assert own < other * (1.0 - 1e-4), (name, own, other)
    # ... and the torque optimum is the better one on the torque cost.
    assert float(torque_optimum.cost_optimal) < float(sol.cost_optimal)
    assert r["reduction"] is not None  # the straight line is defined: rest to rest, free floating


def test_weighted_sum_and_validation():
    x = jnp.asarray(initial_state(SYSTEM, START))
    x = x.at[SYSTEM.n_q :].set(jnp.array([0.01, -0.02, 0.05, 0.1, -0.2]))
    u = jnp.array([0.3, -0.1])
    combo = costs.weighted((2.0, costs.torque_norm), (0.5, costs.satellite_rate))
    expect = 2.0 * costs.torque_norm(x, u, 0.0, SYSTEM) + 0.5 * costs.satellite_rate(x, u, 0.0, SYSTEM)
    assert float(combo(x, u, 0.0, SYSTEM)) == pytest.approx(float(expect), rel=1e-14)
    assert costs.is_quadratic(combo) and not costs.is_quadratic(lambda x, u, t, s: jnp.sum(u**4))
    assert hash(combo) == hash(costs.weighted((2.0, costs.torque_norm), (0.5, costs.satellite_rate)))
    with pytest.raises(ValueError, match="weights must be >= 0"):
        costs.weighted((-1.0, costs.torque_norm))
    with pytest.raises(ValueError, match="2 weights for 4 joints"):
        costs.WeightedTorque((1.0, 2.0))(jnp.zeros(20), jnp.zeros(4), 0.0, lemur4())


def test_reaction_wrench_is_the_satellite_momentum_rate():
    """Finite differences of the satellite's own momentum along the forward dynamics."""
    from ffjax import dynamics as dyn
    from ffjax import kinematics as kin

    x = jnp.asarray(initial_state(SYSTEM, START)).at[SYSTEM.n_q :].set(jnp.array([0.01, -0.02, 0.05, 0.1, -0.2]))
    u = jnp.array([0.3, -0.1])
    nq = SYSTEM.n_q

    def sat_momentum(xx):
        v_s, w_s = kin.base_twist(SYSTEM, xx[:nq], xx[nq:])
        return np.array([SYSTEM.base_mass * v_s[0], SYSTEM.base_mass * v_s[1], SYSTEM.base_inertia[2, 2] * w_s[2]])

    def step(xx, h):
        qdd = dyn.forward_dynamics(SYSTEM, xx[:nq], xx[nq:], u)
        return xx + h * jnp.concatenate([xx[nq:], qdd])

    h = 1e-6
    rate = (sat_momentum(step(x, h)) - sat_momentum(step(x, -h))) / (2 * h)
    assert float(costs.reaction_wrench(x, u, 0.0, SYSTEM)) == pytest.approx(0.5 * float(rate @ rate), rel=1e-5)


def test_non_quadratic_cost_control_solves_dh_du():
    """A user cost not quadratic in u: Newton steps give dH/du = 0."""
    cost = lambda x, u, t, s: 0.5 * jnp.dot(u, u) + 0.25 * jnp.sum(u**4)  # noqa: E731
    x0 = jnp.asarray(initial_state(SYSTEM, START)).at[SYSTEM.n_q :].set(0.05)
    prob = fs.make_problem(SYSTEM, x0, GOAL, 4.0, cost=cost)
    lam = jnp.asarray(np.random.default_rng(0).normal(size=prob.n_state))
    u = ocp.optimal_control(prob, x0, lam, 0.0)
    g = jax.grad(lambda uu: ocp.hamiltonian(prob, x0, uu, lam, 0.0))(u)
    assert float(jnp.max(jnp.abs(g))) < 1e-12 * max(1.0, float(jnp.max(jnp.abs(u))))


def test_functional_value_quadrature_is_exact_for_cubics():
    t = jnp.linspace(0.0, 2.0, 21)
    x = jnp.zeros((21, 10))
    u = jnp.stack([t, t**1.5], axis=1)  # L = (t^2 + t^3) / 2
    val = float(costs.functional_value(costs.torque_norm, SYSTEM, t, x, u))
    assert val == pytest.approx(0.5 * (8.0 / 3.0 + 4.0), rel=1e-13)
