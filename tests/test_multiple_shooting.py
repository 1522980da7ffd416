"""Multiple shooting solves the same discrete boundary value problem as single shooting."""

import dataclasses
import logging

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ffjax import multiple_shooting as ms
from ffjax import shooting
from ffjax import solution as fs
from ffjax.system import planar2

# Module fixtures compile once: keep this file on one pytest-xdist worker.  No persistent
# cache writes (nothing else reads these programs): jax 0.10.2's CPU runtime segfaulted in
# the cache write of ``test_jacobian_matches_forward_mode``'s ``jacfwd`` program in two of
# three clean-clone suite runs (7057547, bbf40e5; the rerun absorbed both).
pytestmark = [pytest.mark.xdist_group("multiple_shooting"), pytest.mark.usefixtures("no_persistent_cache_writes")]

SYSTEM = planar2()
START, GOAL = np.array([0.5, 0.3]), np.array([0.8, 0.6])
STEPS, SEGMENTS = 100, 10


@pytest.fixture(scope="module")
def extremal(no_persistent_cache_writes):
    sol = fs.solve(SYSTEM, START, GOAL, 4.0, solver=fs.SingleShooting(steps=STEPS, reference_steps=50))
    assert bool(sol.converged)
    x0 = fs.validate_pairs(SYSTEM, START[None], GOAL[None], 4.0)[0]
    p = fs.make_problem(SYSTEM, jnp.asarray(x0), jnp.asarray(GOAL), 4.0)
    z = jnp.asarray(sol.unknowns)
    ys = jax.jit(lambda lam0: shooting.integrate_extremal(p, lam0, STEPS, save=True))(z[: p.n_state])
    t = jnp.linspace(0.0, 4.0, STEPS + 1)
    nx = p.n_state
    z_nodes = ms.node_guess(p, t, ys[:, :nx], ys[:, nx:], z[nx:], SEGMENTS)
    return p, sol, z, z_nodes


def test_one_segment_is_single_shooting(extremal):
    p, _, z, _ = extremal
    r1, j1 = jax.jit(lambda zz: ms.residual_and_jacobian(p, zz, 1, STEPS))(z)
    r2, j2 = jax.jit(lambda zz: shooting.residual_and_jacobian(p, zz, STEPS, True))(z)
    np.testing.assert_allclose(r1, r2, rtol=0, atol=1e-14)
    np.testing.assert_allclose(j1, j2, rtol=0, atol=1e-10 * float(jnp.max(jnp.abs(j2))))


def test_jacobian_matches_forward_mode(extremal):
    p, _, _, zn = extremal
    _, j_fd = jax.jit(lambda zz: ms.residual_and_jacobian(p, zz, SEGMENTS, STEPS, True))(zn)
    j_ad = jax.jit(jax.jacfwd(lambda zz: ms.multiple_shooting_residual(p, zz, SEGMENTS, STEPS)))(zn)
    _, j_ex = jax.jit(lambda zz: ms.residual_and_jacobian(p, zz, SEGMENTS, STEPS, False))(zn)
    _, j_cd = jax.jit(lambda zz: ms.residual_and_jacobian(p, zz, SEGMENTS, STEPS, "central"))(zn)
    scale = float(jnp.max(jnp.abs(j_ad)))
    err_fd, err_cd = float(jnp.max(jnp.abs(j_fd - j_ad))), float(jnp.max(jnp.abs(j_cd - j_ad)))
    assert err_fd <= 1e-5 * scale
    assert float(jnp.max(jnp.abs(j_ex - j_ad))) <= 1e-12 * scale
    # Central differences: second order, far below the forward ones' first-order error.
    assert err_cd <= 1e-8 * scale and err_cd <= 1e-2 * err_fd
    with pytest.raises(ValueError, match="central"):
        ms.residual_and_jacobian(p, zn, SEGMENTS, STEPS, "backward")


def test_converges_to_the_single_shooting_extremal(extremal):
    p, sol, z, zn = extremal
    # The single-shooting extremal sampled at the nodes is a root.
    r = jax.jit(lambda zz: ms.multiple_shooting_residual(p, zz, SEGMENTS, STEPS))(zn)
    assert float(jnp.max(jnp.abs(r))) <= 1e-9
    # From nodes perturbed by 30 % it converges back to it.
    rng = np.random.default_rng(0)
    z0 = zn * (1.0 + 0.3 * rng.normal(size=zn.shape))
    root = jax.jit(lambda zz: ms.solve_multiple_shooting(p, zz, SEGMENTS, STEPS))(z0)
    assert int(root.result) == shooting.RESULTS.successful and float(root.residual) <= 1e-9
    np.testing.assert_allclose(ms.single_shooting_unknowns(p, root.z, SEGMENTS), z, rtol=0, atol=1e-6)
    nodes, _ = ms.unknowns_to_nodes(p, root.z, SEGMENTS)
    _, cost, _, pos, vel, _ = jax.jit(lambda y: fs.extremal_record(p, None, STEPS, 2, y))(nodes)
    # Both are roots to 1e-9 (unknowns within 1e-6): the costs agree far below the 100-step
    # discretization error of 3.4e-8 (relative, README step refinement).
    assert abs(float(cost) - float(sol.cost_optimal)) <= 1e-8 * float(sol.cost_optimal)
    assert float(pos) <= 1e-6 and float(vel) <= 1e-6


def test_lazy_jacobian_takes_the_same_steps(extremal):
    """A Jacobian only at accepted points (``lazy_jacobian``) changes the cost of a rejected
    trial, not the iterates: Nielsen's damping from nodes perturbed by 30 % (rejected trials
    raise the damping) and near-Newton backtracking from 5 %, central differences, eager
    and lazy."""
    p, _, _, zn = extremal
    rng = np.random.default_rng(1)
    noise = rng.normal(size=zn.shape)
    LM = shooting.LevenbergMarquardt
    for eager, size in ((LM(initial_damping=1e-6, line_search=False, central_differences=True), 0.3),
                        (LM(initial_damping=1e-10, line_search=True, central_differences=True), 0.05)):
        z0 = zn * (1.0 + size * noise)
        roots = [jax.jit(lambda zz, s=s: ms.solve_multiple_shooting(p, zz, SEGMENTS, STEPS, s))(z0)
                 for s in (eager, dataclasses.replace(eager, lazy_jacobian=True))]
        assert all(int(r.result) == shooting.RESULTS.successful for r in roots)
        assert int(roots[0].iterations) == int(roots[1].iterations) >= 3
        np.testing.assert_allclose(roots[1].z, roots[0].z, rtol=0, atol=1e-10 * float(jnp.max(jnp.abs(roots[0].z))))


def test_logged_trials_are_the_solve_s(extremal, caplog):
    """``log_trials``: one INFO record per trial (the guess's evaluation first), the last
    one the accepted root; the iterates are those of the solve without it."""
    p, _, _, zn = extremal
    z0 = zn * (1.0 + 0.05 * np.random.default_rng(1).normal(size=zn.shape))
    quiet = shooting.LevenbergMarquardt(initial_damping=1e-10, line_search=True, central_differences=True,
                                        lazy_jacobian=True)
    with caplog.at_level(logging.INFO, logger="ffjax.shooting"):
        roots = [jax.jit(lambda zz, s=s: ms.solve_multiple_shooting(p, zz, SEGMENTS, STEPS, s))(z0)
                 for s in (quiet, dataclasses.replace(quiet, log_trials=True))]
        jax.block_until_ready(roots)
        jax.effects_barrier()
    trials = [r.getMessage() for r in caplog.records if r.name == "ffjax.shooting"]
    assert int(roots[1].result) == shooting.RESULTS.successful
    assert len(trials) == int(roots[1].iterations) + 1 == int(roots[0].iterations) + 1
    assert trials[0].startswith("Levenberg-Marquardt trial 0:") and "(accepted)" in trials[-1]
    assert float(trials[-1].split("iterate ")[1].split(",")[0]) <= 1e-9
    np.testing.assert_array_equal(np.asarray(roots[1].z), np.asarray(roots[0].z))


def test_bad_segments_are_refused(extremal):
    p, _, _, zn = extremal
    with pytest.raises(ValueError, match="multiple of segments"):
        ms.solve_multiple_shooting(p, zn, 7, STEPS)  # 100 steps, 7 segments


def test_graded_nodes_reach_the_same_extremal(extremal):
    """Nodes equidistributing the flow's growth rate: a different RK4 grid (short steps
    where the flow is unstable), the same extremal to within the discretization error."""
    p, sol, _, zn = extremal
    _, rate = jax.jit(lambda zz: ms.segment_growth_rates(p, zz, SEGMENTS, STEPS))(zn)
    assert np.all(np.asarray(rate) > 0.0)
    frac = jax.jit(lambda zz: ms.graded_fractions(p, zz, SEGMENTS, STEPS))(zn)
    h = np.diff(np.asarray(frac))
    assert np.all(h > 0.0) and abs(float(frac[0])) == 0.0 and float(frac[-1]) == 1.0
    assert h.max() / h.min() > 1.05  # graded, not uniform
    t = jnp.linspace(0.0, 4.0, STEPS + 1)
    ys = jax.jit(lambda lam0: shooting.integrate_extremal(p, lam0, STEPS, save=True))(sol.unknowns[: p.n_state])
    nx = p.n_state
    z0 = ms.node_guess(p, t, ys[:, :nx], ys[:, nx:], jnp.asarray(sol.unknowns[nx:]), SEGMENTS, frac)
    # A residual of 1e-9 leaves the cost 3e-7 (relative) off here: solve tighter, so the
    # comparison below measures the discretization alone.
    solver = shooting.LevenbergMarquardt(initial_damping=1e-6, line_search=False, tol=1e-11)
    root = jax.jit(lambda zz: ms.solve_multiple_shooting(p, zz, SEGMENTS, STEPS, solver, frac))(z0)
    assert int(root.result) == shooting.RESULTS.successful and float(root.residual) <= 1e-11
    nodes, _ = ms.unknowns_to_nodes(p, root.z, SEGMENTS)
    tn = ms.node_times(p, SEGMENTS, frac)
    _, cost, _, pos, vel, traj = jax.jit(lambda y: fs.extremal_record(p, None, STEPS, 2, y, tn))(nodes)
    # The record's time grid is the segments' own RK4 grid.
    assert np.all(np.diff(np.asarray(traj.t)) > 0.0) and float(traj.t[-1]) == pytest.approx(4.0, abs=1e-14)
    # 100 uniform steps are 3.4e-8 (relative) from the step-converged cost (README, step
    # refinement); RK4's error grows as h^4, so the graded grid's longest segment bounds its
    # error by 3.4e-8 (h_max / h_uniform)^4, and the two costs differ by at most the sum.
    bound = 3.4e-8 * (1.0 + (h.max() * SEGMENTS) ** 4)
    assert abs(float(cost) - float(sol.cost_optimal)) <= bound * float(sol.cost_optimal)
    assert float(pos) <= 1e-6 and float(vel) <= 1e-6


def test_equidistributed_fractions_of_a_linear_density():
    # density 2 t on [0, 1]: equal integrals put node k at sqrt(k / K).
    t = jnp.linspace(0.0, 1.0, 2001)
    frac = ms.equidistributed_fractions(t, 2.0 * t, 8)
    np.testing.assert_allclose(frac, np.sqrt(np.arange(9) / 8), atol=1e-3)
    with pytest.raises(ValueError, match="shape"):
        ms.node_times(None, 4, jnp.linspace(0.0, 1.0, 4))
