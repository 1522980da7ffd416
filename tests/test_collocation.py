"""Hermite-Simpson collocation (SQP) agrees with the PMP extremal and gives its costates."""

import dataclasses
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ffjax import collocation as co
from ffjax import collocation_stage as cs
from ffjax import mesh_refinement as mr
from ffjax import multiple_shooting as ms
from ffjax import shooting
from ffjax import solution as fs
from ffjax.constant import Constant
from ffjax.ik import inverse_kinematics
from ffjax.ocp import torque_norm
from ffjax.system import planar2

# Module fixtures compile once: keep this file on one pytest-xdist worker.
# The stage executables are compiled in memory only (conftest).
pytestmark = [pytest.mark.xdist_group("collocation"), pytest.mark.usefixtures("no_persistent_cache_writes")]

SYSTEM = planar2()
START, GOAL = np.array([0.5, 0.3]), np.array([0.8, 0.6])
STEPS, INTERVALS, SEGMENTS = 100, 20, 10
# The solve's options; the stage's compiled functions are shared by the tests and the solve.
# (robust=False: the singular pairs go from the fast path straight to the collocation stage.)
CONFIG = fs.SingleShooting(steps=STEPS, reference_steps=50, robust=False, collocation="fallback",
                           collocation_stage=cs.CollocationStage(collocation=co.Collocation(intervals=INTERVALS),
                                                                 segments=SEGMENTS, second_guess=True,
                                                                 retry_segments=2 * SEGMENTS, give_up_start=100.0))
STATIC = fs._Static(Constant(SYSTEM), 4.0, torque_norm, None, CONFIG)
# Random pairs of the 30-pair study (seed 0) whose straight line is dynamically singular:
# the first has a regular sub-line for the guess, the second none (joint interpolation).
SINGULAR = np.array([[0.7821770123928726, 0.3618720282583222, 0.42458411436171684, 0.20991658131711746],
                     [0.4169918026872778, 0.27456996589973837, 0.8023746488161783, 0.5883137069445501]])


@pytest.fixture(scope="module")
def solved(no_persistent_cache_writes):
    sol = fs.solve(SYSTEM, START, GOAL, 4.0, solver=CONFIG)
    assert bool(sol.converged) and fs.PATHS[int(sol.path)] == "single_shooting"
    x0 = fs.validate_pairs(SYSTEM, START[None], GOAL[None], 4.0)[0]
    p = fs.make_problem(SYSTEM, jnp.asarray(x0), jnp.asarray(GOAL), 4.0)
    d = jnp.asarray(4.0, jnp.float64)  # as the solve passes it (a weak-typed 4.0 would compile the stage again)
    w0, kind, _ = cs._guess(p.x0, jnp.asarray(START), p.goal, jnp.asarray(inverse_kinematics(SYSTEM, GOAL)), STATIC, d)
    assert cs.GUESSES[int(kind)] == "straight_line_1"
    res, z_graded, fractions = cs._collocate(p.x0, p.goal, w0, STATIC, d)
    return p, sol, res, (z_graded, fractions)


@pytest.fixture(scope="module")
def lagrangian_gradient(solved):
    """``grad_w (J + lmb^T c)(w, lmb)`` by reverse mode through the plain cost and
    constraints (one evaluation of both: ``objective`` plus ``constraints`` would hold the
    intervals twice in the program), independent of the dense per-interval assembly the
    solver uses."""
    p = solved[0]

    def lagrangian(w, lmb):
        cost, c = co._objective_and_constraints(p, w, INTERVALS)
        return cost + lmb @ c

    return jax.jit(jax.grad(lagrangian))


@pytest.fixture(scope="module")
def derivatives(solved):
    """The SQP's measurement of an iterate (``_derivatives``), compiled once for the tests."""
    p = solved[0]
    return jax.jit(lambda w, mu, nu: co._derivatives(p, w, mu, nu, INTERVALS))


def test_sqp_converges_to_a_kkt_point(solved, lagrangian_gradient):
    p, _, res, _ = solved
    assert int(res.result) == co.COLLOCATION_RESULTS.successful
    c = co.constraints(p, res.w, INTERVALS)
    assert float(jnp.max(jnp.abs(c))) <= 1e-10
    lmb = jnp.concatenate([res.mu.ravel(), res.nu])
    grad_j = lagrangian_gradient(res.w, jnp.zeros_like(lmb))
    assert float(jnp.max(jnp.abs(lagrangian_gradient(res.w, lmb)))) <= 1e-7 * float(jnp.max(jnp.abs(grad_j)))


def _whole_hessian(lagrangian_gradient, w, lmb):
    """The Lagrangian's Hessian over ``w``: central differences of its reverse-mode
    gradient through the plain cost and constraints (no per-interval blocks)."""
    w = np.asarray(w)
    eps = 1e-5 * np.maximum(1.0, np.abs(w))
    rows = [np.asarray(lagrangian_gradient(jnp.asarray(w + e), lmb) - lagrangian_gradient(jnp.asarray(w - e), lmb))
            for e in np.diag(eps)]
    hess = np.asarray(rows) / (2.0 * eps[:, None])
    return 0.5 * (hess + hess.T)


def test_hessian_blocks_agree_with_the_whole_lagrangian(solved, lagrangian_gradient, derivatives):
    """The SQP's Hessian (blocks of single dynamics evaluations at the nodes and midpoints,
    put together by the chain rule) equals the whole Lagrangian's, at a point off the
    optimum with random multipliers (every covector and coupling term nonzero)."""
    p, _, res, _ = solved
    rng = np.random.default_rng(3)
    w = res.w + 0.05 * jnp.asarray(rng.normal(size=res.w.shape))
    mu = jnp.asarray(rng.normal(size=res.mu.shape))
    nu = jnp.asarray(rng.normal(size=res.nu.shape))
    hl = np.asarray(derivatives(w, mu, nu)[4])[p.n_state:, p.n_state:]
    whole = _whole_hessian(lagrangian_gradient, w, jnp.concatenate([mu.ravel(), nu]))
    assert np.max(np.abs(hl - whole)) <= 1e-6 * np.max(np.abs(whole))


def test_derivatives_agree_with_autodiff_of_the_plain_transcription(solved, derivatives):
    """The SQP's cost, constraints, gradient and constraint Jacobian (scalarized point
    functions at the nodes and midpoints, put together by the chain rule) against the plain
    transcription (``objective``, ``constraints``: the dynamics of each interval) and its
    autodiff derivatives, at a point off the optimum."""
    p, _, res, _ = solved
    nx = p.n_state
    w = res.w + 0.05 * jnp.asarray(np.random.default_rng(7).normal(size=res.w.shape))
    cost, g, c, a, _ = derivatives(w, res.mu, res.nu)
    plain_cost, plain_c = co._objective_and_constraints(p, w, INTERVALS)
    assert abs(float(cost) - float(plain_cost)) <= 1e-12 * abs(float(plain_cost))
    assert np.max(np.abs(np.asarray(c) - np.asarray(plain_c))) <= 1e-12 * np.max(np.abs(np.asarray(plain_c)))
    grad = np.asarray(jax.grad(lambda v: co.objective(p, v, INTERVALS))(w))
    assert np.max(np.abs(np.asarray(g)[nx:] - grad)) <= 1e-11 * np.max(np.abs(grad))
    jac = np.asarray(jax.jacfwd(lambda v: co.constraints(p, v, INTERVALS))(w))
    assert np.max(np.abs(np.asarray(a)[:, nx:] - jac)) <= 1e-11 * np.max(np.abs(jac))


def test_newton_step_solves_the_kkt_system(solved, derivatives):
    """The SQP's step (null-space method: Cholesky factors of ``A A^T`` and of the reduced
    Hessian) against numpy's dense solve of the KKT system with the same inertia correction,
    at the optimum, at a point off it with random multipliers, and there with the Hessian
    negated (negative curvature, so a correction); with it the reduced Hessian has no
    eigenvalue below the floor."""
    p, _, res, _ = solved
    nx, kappa = p.n_state, co.Collocation().curvature
    rng = np.random.default_rng(5)
    points = [(res.w, res.mu, res.nu),
              (res.w + 0.05 * jnp.asarray(rng.normal(size=res.w.shape)), jnp.asarray(rng.normal(size=res.mu.shape)),
               jnp.asarray(rng.normal(size=res.nu.shape)))]

    @jax.jit
    def step(g, c, a, hl):
        d, lmb, _, delta, _ = co._newton_step(p, INTERVALS, kappa, g, c, a, hl)
        return d, lmb, delta

    cases = [(g[nx:], c, a[:, nx:], hl[nx:, nx:]) for _, g, c, a, hl in (derivatives(*m) for m in points)]
    cases.append(cases[1][:3] + (-cases[1][3],))  # negative curvature: the correction must act
    for k, (g, c, a, hl) in enumerate(cases):
        d, lmb, delta = step(g, c, a, hl)
        if k != 1:  # none at the strict minimum, one where the curvature is negative
            assert (float(delta) > 0.0) == (k == 2)
        g, c, a, hl, delta = (np.asarray(v) for v in (g, c, a, hl, delta))
        n_w, n_c = g.size, c.size
        kkt = np.block([[hl + delta * np.eye(n_w), a.T], [a, np.zeros((n_c, n_c))]])
        dense = np.linalg.solve(kkt, -np.concatenate([g, c]))
        if k == 0:  # at the optimum the step is rounding: compare it with the unknowns' size
            assert np.max(np.abs(np.asarray(d) - dense[:n_w])) <= 1e-12 * np.max(np.abs(np.asarray(res.w)))
        else:
            assert np.max(np.abs(np.asarray(d) - dense[:n_w])) <= 1e-8 * np.max(np.abs(dense[:n_w]))
        assert np.max(np.abs(np.asarray(lmb) - dense[n_w:])) <= 1e-8 * np.max(np.abs(dense[n_w:]))
        z = np.linalg.svd(a)[2][n_c:].T
        floor = kappa * np.max(np.abs(np.diag(hl)))
        assert np.linalg.eigvalsh(z.T @ hl @ z)[0] + delta >= floor * (1.0 - 1e-6)


def test_second_order_conditions_at_the_optimum(solved, lagrangian_gradient):
    """A strict local minimum: the Lagrangian's Hessian is positive definite on the null
    space of the constraint Jacobian.  The solver's curvature (Hessian blocks, elimination
    null space) against an independent one: central differences of the whole Lagrangian's
    reverse-mode gradient, ``jacfwd`` of the plain constraints, numpy's SVD null space."""
    p, _, res, _ = solved
    hess = _whole_hessian(lagrangian_gradient, res.w, jnp.concatenate([res.mu.ravel(), res.nu]))
    a = np.asarray(jax.jacfwd(lambda v: co.constraints(p, v, INTERVALS))(res.w))
    z = np.linalg.svd(a)[2][a.shape[0]:].T
    eig = np.linalg.eigvalsh(z.T @ hess @ z)
    relative = eig[0] / np.max(np.abs(eig))
    assert relative > 0.0 and float(res.curvature) > 0.0
    assert abs(float(res.curvature) - relative) <= 1e-4 * relative


def test_null_space_by_elimination_spans_the_svd_null_space(solved):
    """The SQP's null-space basis (elimination of the node states, no complete QR) against
    numpy's SVD of the plain constraints' ``jacfwd``: orthonormal, the same projector; with
    the defects made singular in the node states it falls back to the complete QR."""
    p, _, res, _ = solved
    a = jax.jacfwd(lambda v: co.constraints(p, v, INTERVALS))(res.w)
    z, ok = co._null_space_by_elimination(a, p, INTERVALS)
    assert bool(ok)
    z, a_np = np.asarray(z), np.asarray(a)
    z_svd = np.linalg.svd(a_np)[2][a_np.shape[0]:].T
    assert z.shape == z_svd.shape
    assert np.max(np.abs(z.T @ z - np.eye(z.shape[1]))) <= 1e-12
    assert np.max(np.abs(z @ z.T - z_svd @ z_svd.T)) <= 1e-10
    states, _ = co._column_split(p, INTERVALS)
    singular = a.at[:, states[0]].set(0.0)
    assert not bool(co._null_space_by_elimination(singular, p, INTERVALS)[1])
    z_fallback = np.asarray(co._null_space(singular, p, INTERVALS))
    assert z_fallback.shape == z.shape
    assert np.max(np.abs(np.asarray(singular) @ z_fallback)) <= 1e-12 * np.max(np.abs(a_np))
    assert np.max(np.abs(z_fallback.T @ z_fallback - np.eye(z.shape[1]))) <= 1e-12


def test_cost_matches_the_extremal(solved):
    _, sol, res, _ = solved
    # Hermite-Simpson is fourth order: 20 intervals are within 2.5e-7 relative (measured).
    assert abs(float(res.cost) - float(sol.cost_optimal)) <= 1e-5 * float(sol.cost_optimal)


def test_multipliers_are_the_costates(solved):
    p, sol, res, _ = solved
    z_col = jnp.concatenate([res.lam0, res.nu])
    z_star = jnp.asarray(sol.unknowns)
    assert float(jnp.max(jnp.abs(z_col - z_star))) <= 1e-4 * float(jnp.max(jnp.abs(z_star)))
    # The solve's own compiled fast path: called with the solve's arguments (no recompilation).
    root = fs._shoot(p.x0[None], p.goal[None], z_col[None], STATIC, None, None)
    assert int(root.result[0]) == shooting.RESULTS.successful and int(root.iterations[0]) <= 2


def test_graded_multiple_shooting_from_the_collocation(solved):
    p, sol, res, (z0, fractions) = solved
    t, _, _ = co.trajectory_samples(p, res, INTERVALS)
    assert bool(jnp.all(jnp.diff(t) >= 0))
    assert bool(jnp.all(jnp.diff(fractions) > 0)) and float(fractions[0]) == 0.0 and float(fractions[-1]) == 1.0
    root = cs._multiple_shooting(p.x0, p.goal, z0, fractions, STATIC, jnp.asarray(4.0, jnp.float64), exact=False)
    assert int(root.result) == shooting.RESULTS.successful and int(root.iterations) <= 6
    z_ss = ms.single_shooting_unknowns(p, root.z, SEGMENTS)
    z_star = jnp.asarray(sol.unknowns)
    assert float(jnp.max(jnp.abs(z_ss - z_star))) <= 1e-7 * float(jnp.max(jnp.abs(z_star)))


def test_wrong_shapes_are_refused(solved):
    p, _, res, _ = solved
    with pytest.raises(ValueError, match="unknowns"):
        co.solve_collocation(p, res.w[:-1], co.Collocation(intervals=INTERVALS))
    with pytest.raises(ValueError, match="intervals"):
        co.solve_collocation(p, res.w, co.Collocation(intervals=0))


def test_verbose_sqp_prints_one_line_per_iteration(solved, capfd):
    """``Collocation.verbose``: one line per SQP iteration, numbered from 0, and the same
    point as the stage's quiet solve from the same guess."""
    p, _, res, _ = solved
    d = jnp.asarray(4.0, jnp.float64)
    w0, _, _ = cs._guess(p.x0, jnp.asarray(START), p.goal, jnp.asarray(inverse_kinematics(SYSTEM, GOAL)), STATIC, d)
    loud = jax.jit(lambda w: co.solve_collocation(p, w, dataclasses.replace(CONFIG.collocation_stage.collocation,
                                                                            verbose=True)))(w0)
    jax.effects_barrier()
    lines = [line for line in capfd.readouterr().out.splitlines() if line.startswith("SQP ")]
    assert len(lines) == int(loud.iterations) >= 2
    assert [int(line.split(":")[0].split()[1]) for line in lines] == list(range(int(loud.iterations)))
    assert int(loud.result) == co.COLLOCATION_RESULTS.successful
    assert float(loud.cost) == pytest.approx(float(res.cost), rel=1e-10)
    np.testing.assert_allclose(np.asarray(loud.w), np.asarray(res.w), rtol=0, atol=1e-8)


def test_solve_reaches_singular_straight_lines(solved):
    """The pairs single shooting and the continuation cannot start (no straight line) are
    solved by the collocation stage, and the solve's own checks (residual, open-loop
    replay from x0 by another integration) pass."""
    sol = fs.solve(SYSTEM, SINGULAR[:, :2], SINGULAR[:, 2:], 4.0, solver=CONFIG)
    assert np.all(np.asarray(sol.reference_singular))
    for rec in sol.to_dicts():
        assert rec["converged"] and rec["path"] == "collocation" and rec["reduction"] is None
        assert rec["residual"] <= CONFIG.root.tol and rec["openloop_position_error"] <= CONFIG.check_tol
    # The recorded trajectory starts at x0 and ends at the goal, at rest.
    traj = sol.trajectory
    np.testing.assert_allclose(np.asarray(traj.ee_position[:, -1]), SINGULAR[:, 2:], atol=1e-8)
    assert float(np.max(np.abs(np.asarray(traj.ee_velocity[:, -1])))) <= 1e-8


def test_failed_sqp_from_the_line_tries_the_joint_interpolation(solved, monkeypatch):
    """With ``second_guess`` (on in this file's options), an SQP from the straight line that
    reaches no KKT point (here forced: a NaN guess) is followed by one from the joint-space
    interpolation, whose point goes on to multiple shooting; the record says which guess
    gave it."""
    p, sol, _, _ = solved
    guess = cs._guess

    def broken_line(*args, **kwargs):
        w0, kind, joint = guess(*args, **kwargs)
        assert cs.GUESSES[int(kind)] == "straight_line_1"
        return jnp.full_like(w0, jnp.nan), kind, joint

    monkeypatch.setattr(cs, "_guess", broken_line)
    out = cs.solve_by_collocation(STATIC, np.asarray(p.x0), START, GOAL, 4.0)
    assert out["guess"] == "joint_interpolation" and out["collocation_result"] == "successful"
    assert int(out["result"]) == shooting.RESULTS.successful and out["residual"] <= CONFIG.root.tol
    # The same extremal as single shooting from the straight line (this pair has one).
    z_star = np.asarray(sol.unknowns)
    assert np.max(np.abs(out["z"] - z_star)) <= 1e-7 * np.max(np.abs(z_star))


def test_failed_sqp_goes_on_by_way_of_a_coarse_mesh(solved, monkeypatch):
    """An SQP on the stage's mesh that reaches no KKT point (here forced: its result is
    replaced by an infeasible stop at the cap) is followed by the SQP from the same guess
    on ``coarse_factor`` times fewer intervals, then on the stage's mesh from that point:
    the same extremal as single shooting, the record says it came by the coarse mesh."""
    p, sol, res, _ = solved
    collocate, meshes = cs._collocate, []

    def first_fails(x0, goal, w0, static, duration):
        out = collocate(x0, goal, w0, static, duration)
        meshes.append(static.config.collocation_stage.collocation.intervals)
        if len(meshes) == 1:
            stopped = dataclasses.replace(out[0], result=jnp.asarray(co.COLLOCATION_RESULTS.max_steps_reached),
                                          max_violation=jnp.asarray(1.0))
            return (stopped, *out[1:])
        return out

    monkeypatch.setattr(cs, "_collocate", first_fails)
    factor = CONFIG.collocation_stage.coarse_factor
    out = cs.solve_by_collocation(STATIC, np.asarray(p.x0), START, GOAL, 4.0)
    assert meshes == [INTERVALS, INTERVALS // factor, INTERVALS]
    assert out["coarse_mesh"] and out["guess"] == "straight_line_1" and out["collocation_result"] == "successful"
    assert out["collocation_cost"] == pytest.approx(float(res.cost), rel=1e-8)
    assert int(out["result"]) == shooting.RESULTS.successful and out["residual"] <= CONFIG.root.tol
    z_star = np.asarray(sol.unknowns)
    assert np.max(np.abs(out["z"] - z_star)) <= 1e-7 * np.max(np.abs(z_star))


def test_goal_velocity_from_a_collocation_lane_is_recorded_as_solved(solved):
    """A pair solved by the collocation stage, then by the homotopy to a goal velocity: the
    record is the homotopy's extremal, which ends at the goal with that velocity (it was
    the rest-to-rest multiple-shooting solution, reported converged at 0 m/s)."""
    v = np.array([[0.02, 0.0]])
    sol = fs.solve(SYSTEM, SINGULAR[:1, :2], SINGULAR[:1, 2:], 4.0, solver=CONFIG, goal_velocity=v)
    rec = sol.to_dicts()[0]
    assert rec["converged"] and rec["path"] == "homotopy"
    np.testing.assert_allclose(np.asarray(sol.trajectory.ee_position[0, -1]), SINGULAR[0, 2:], atol=1e-8)
    np.testing.assert_allclose(np.asarray(sol.trajectory.ee_velocity[0, -1]), v[0], atol=1e-8)


def test_handoff_of_an_sqp_stopped_short_of_its_tolerances():
    """Which SQP points go on to multiple shooting: a converged one; one stopped by the
    iteration cap or the line search within the handoff tolerances (lemur4 study pair 0
    stalled at violation 2.2e-10, relative stationarity 4.2e-7: tolerances 1e-10 and 1e-8);
    nothing outside them and nothing non-finite.  (Multiple shooting from the handed-on
    point and the solve's residual and replay checks are tested above.)"""
    stage, names = CONFIG.collocation_stage, co.COLLOCATION_RESULTS

    def point(result, violation, stationarity):
        return types.SimpleNamespace(result=result, max_violation=violation, stationarity=stationarity)

    assert cs._near_kkt(stage, point(names.successful, 1e-11, 1e-9))
    for stopped in (names.max_steps_reached, names.line_search_failed):
        assert cs._near_kkt(stage, point(stopped, 2.2e-10, 4.2e-7))
        assert cs._near_kkt(stage, point(stopped, stage.handoff_violation, stage.handoff_stationarity))
        assert not cs._near_kkt(stage, point(stopped, 2.0 * stage.handoff_violation, 4.2e-7))
        assert not cs._near_kkt(stage, point(stopped, 2.2e-10, 2.0 * stage.handoff_stationarity))
        assert not cs._near_kkt(stage, point(stopped, float("nan"), 4.2e-7))
    assert not cs._near_kkt(stage, point(names.nonfinite, 0.0, 0.0))
    assert not cs._near_kkt(dataclasses.replace(stage, handoff_stationarity=0.0), point(names.max_steps_reached, 0.0, 1e-9))


# The stage with its mesh refinement forced (``mesh_tol = 0``; the 20-interval point's own
# mesh error is about 2e-7, under the default 1e-3).
REFINING = dataclasses.replace(STATIC, config=dataclasses.replace(
    CONFIG, collocation_stage=dataclasses.replace(CONFIG.collocation_stage, mesh_tol=0.0)))


def test_mesh_refinement_resolves_the_dynamics(solved):
    """Hermite-Simpson's local error is O(h^5) and its cost error O(h^4): the SQP on twice
    the intervals, from the coarse point's interpolant, has a mesh error about 32 times
    smaller (30.9 measured) and a cost nearer the extremal's; the interpolant keeps the
    coarse nodes; multiple shooting from the refined point reaches the same extremal.  A
    resolved point (the default ``mesh_tol``) is not refined."""
    p, sol, res, graded = solved
    d = jnp.asarray(4.0, jnp.float64)
    same, static, error, iterations = cs._refine_mesh(STATIC, p.x0, p.goal, (res, *graded), d)
    assert same[0] is res and static is STATIC and iterations == 0
    assert error == pytest.approx(float(jnp.max(mr.mesh_error(p, res.w, INTERVALS))), rel=1e-12)
    assert 0.0 < error <= CONFIG.collocation_stage.mesh_tol

    (fine_res, z0, fractions), fine, error_again, iterations = cs._refine_mesh(REFINING, p.x0, p.goal,
                                                                             (res, *graded), d)
    n = 2 * INTERVALS
    assert fine.config.collocation_stage.collocation.intervals == n and error_again == pytest.approx(error, rel=1e-12)
    assert int(fine_res.result) == co.COLLOCATION_RESULTS.successful and iterations >= 1
    assert float(jnp.max(jnp.abs(co.constraints(p, fine_res.w, n)))) <= 1e-10
    assert 16.0 <= error / float(jnp.max(mr.mesh_error(p, fine_res.w, n))) <= 64.0
    star = float(sol.cost_optimal)
    assert abs(float(fine_res.cost) - star) <= abs(float(res.cost) - star) / 8.0

    x, u, _ = co.unpack(p, res.w, INTERVALS)
    for factor in (2, 3):
        xg, ug, _ = co.unpack(p, mr.refined_unknowns(p, res.w, INTERVALS, factor), factor * INTERVALS)
        np.testing.assert_array_equal(np.asarray(xg[::factor]), np.asarray(x))
        np.testing.assert_array_equal(np.asarray(ug[::factor]), np.asarray(u))
    with pytest.raises(ValueError, match="refinement factor"):
        mr.refined_unknowns(p, res.w, INTERVALS, 0)
    # Coarsening takes the refinement back (its nodes are the coarse nodes, its torque at
    # the old midpoints the quadratic's, for even and odd factors), to rounding.
    for factor in (2, 3, 4):
        back = mr.coarsened_unknowns(p, mr.refined_unknowns(p, res.w, INTERVALS, factor), factor * INTERVALS, factor)
        np.testing.assert_allclose(np.asarray(back), np.asarray(res.w), rtol=1e-13, atol=1e-13)
    with pytest.raises(ValueError, match="coarsening factor"):
        mr.coarsened_unknowns(p, res.w, INTERVALS, 3)

    # The start of multiple shooting (the solve's options: it does not depend on the mesh):
    # its max |r| as the residual function gives it, and nearer a root from the finer mesh
    # (4.7e-4 -> 1.2e-4 measured).
    coarse_start = float(cs._start_residual(p.x0, p.goal, *graded, STATIC, d))
    assert coarse_start == pytest.approx(
        float(jnp.max(jnp.abs(ms.multiple_shooting_residual(p, graded[0], SEGMENTS, STEPS, graded[1])))), rel=1e-12)
    fine_start = float(cs._start_residual(p.x0, p.goal, z0, fractions, STATIC, d))
    assert fine_start <= coarse_start / 2.0

    # Multiple shooting does not depend on the mesh: the solve's options (compiled once).
    root = cs._multiple_shooting(p.x0, p.goal, z0, fractions, STATIC, d, exact=False)
    assert int(root.result) == shooting.RESULTS.successful
    z_star = jnp.asarray(sol.unknowns)
    assert float(jnp.max(jnp.abs(ms.single_shooting_unknowns(p, root.z, SEGMENTS) - z_star))) \
        <= 1e-7 * float(jnp.max(jnp.abs(z_star)))


def test_torque_spline_reproduces_cubics(solved):
    """The not-a-knot spline through the collocation's node torques is exact for cubic
    torques (so it interpolates them)."""
    p = solved[0]
    x, _, _ = co.unpack(p, solved[2].w, INTERVALS)
    h = 4.0 / INTERVALS
    coef = jnp.array([[0.3, -0.2], [1.1, 0.4], [-0.5, 0.7], [0.08, -0.05]])

    def cubic(t):
        return coef[0] + t * (coef[1] + t * (coef[2] + t * coef[3]))

    tn = jnp.arange(INTERVALS + 1) * h
    w = co.pack(p, x, jax.vmap(cubic)(tn), jax.vmap(cubic)(tn[:-1] + h / 2))
    torque = mr.torque_spline(p, w, INTERVALS)
    t = jnp.linspace(0.0, 4.0, 397)
    np.testing.assert_allclose(np.asarray(jax.vmap(torque)(t)), np.asarray(jax.vmap(cubic)(t)), rtol=0, atol=1e-12)


def test_shooting_steps_meet_the_replay_tolerance(solved):
    """The estimated replay miss falls by about 16 a doubling of the RK4 steps (fourth
    order, on uniform and graded nodes: the spline is smooth, so steps may cross its
    knots; measured 16.0); the stage takes the fewest steps whose miss is within its share
    of ``check_tol``, else the most it allows."""
    p, _, res, (_, fractions) = solved
    d = jnp.asarray(4.0, jnp.float64)
    graded = np.asarray(mr.rk4_misses(p, res.w, INTERVALS, ms.node_times(p, SEGMENTS, fractions), STEPS, 2))
    assert np.all((graded[:-1] / graded[1:] >= 12.0) & (graded[:-1] / graded[1:] <= 20.0))
    t_nodes = ms.node_times(p, SEGMENTS)
    misses = np.asarray(cs._rk4_misses(p.x0, p.goal, res.w, t_nodes, STATIC, d))
    assert misses.shape == (CONFIG.collocation_stage.max_step_doublings + 1,)
    assert np.all((misses[:-1] / misses[1:] >= 12.0) & (misses[:-1] / misses[1:] <= 20.0))
    steps, miss = cs._shooting_steps(STATIC, p.x0, p.goal, res.w, t_nodes, d)
    assert steps == STEPS and miss == misses[0] <= CONFIG.collocation_stage.miss_fraction * CONFIG.check_tol
    assert cs._first_within(misses, 1.01 * misses[2]) == 2
    assert cs._first_within(misses, 0.5 * misses[-1]) == misses.size - 1
    with pytest.raises(ValueError, match="multiple of the 10 segments"):
        mr.rk4_misses(p, res.w, INTERVALS, t_nodes, STEPS + 1, 1)


def test_replay_check_doubles_the_steps(solved):
    """Where the multiple-shooting extremal misses the open-loop replay test, the stage
    solves it again at twice the steps from its solution: here a replay that reports a
    miss at the first steps (the real one after), so one doubling; the doubled extremal's
    real replay miss falls by RK4's order.  With no replay check, one solve."""
    p, _, res, (z_graded, fractions) = solved
    d = jnp.asarray(4.0, jnp.float64)
    t_nodes = ms.node_times(p, SEGMENTS, fractions)
    calls = []

    def replay_miss(y_nodes, t, shoot):
        lane = fs._lane_record(shoot, p.x0, p.goal, y_nodes, t)
        calls.append((shoot.config.steps, max(float(lane[3]), float(lane[4]))))
        return 2.0 * CONFIG.check_tol if len(calls) == 1 else calls[-1][1]

    root, steps, iterations = cs._shoot_until_replayed(STATIC, p.x0, p.goal, z_graded, fractions, t_nodes, STEPS, d,
                                                       replay_miss)
    assert int(root.result) == shooting.RESULTS.successful and float(root.residual) <= CONFIG.root.tol
    assert steps == 2 * STEPS and [c[0] for c in calls] == [STEPS, 2 * STEPS] and iterations >= 2
    assert calls[1][1] <= calls[0][1] / 8.0
    once, steps_once, _ = cs._shoot_until_replayed(STATIC, p.x0, p.goal, z_graded, fractions, t_nodes, STEPS, d, None)
    assert steps_once == STEPS and int(once.result) == shooting.RESULTS.successful


def test_refinement_reasons():
    """The mesh is refined where the point's mesh error exceeds ``mesh_tol``, or where its
    mesh error passes but multiple shooting would start above ``start_tol`` (lemur4 study
    pair 11: mesh error 3.5e-4, start 2.99; pair 14: start 0.075); never with ``refine = 1``."""
    stage = cs.CollocationStage()
    assert "mesh error" in cs._refinement_reason(stage, 9.9e-3)
    assert "mesh error" in cs._refinement_reason(stage, 9.9e-3, 0.01)
    assert "max |r| 3 > 1" in cs._refinement_reason(stage, 3.5e-4, 2.99)
    assert cs._refinement_reason(stage, 3.5e-4, 0.075) is None
    assert cs._refinement_reason(stage, 3.5e-4) is None
    assert cs._refinement_reason(stage, float("nan"), float("nan")) is None
    assert cs._refinement_reason(dataclasses.replace(stage, refine=1), 9.9e-3, 2.99) is None
    assert cs._refinement_reason(dataclasses.replace(stage, start_tol=5.0), 3.5e-4, 2.99) is None


def test_unconverged_shooting_is_retried_on_more_segments(solved, monkeypatch):
    """Where multiple shooting on the stage's segments ends unconverged (here forced: its
    root is marked stopped at the cap), it runs again on ``retry_segments`` graded
    segments from the same SQP point: the same extremal as single shooting, the record's
    nodes on the retry's segments."""
    p, sol, _, _ = solved
    shoot, segments = cs._shoot_until_replayed, []

    def first_stops(static, *args):
        root, steps, iterations = shoot(static, *args)
        segments.append(static.config.collocation_stage.segments)
        if len(segments) == 1:
            root = dataclasses.replace(root, result=jnp.asarray(shooting.RESULTS.max_steps_reached))
        return root, steps, iterations

    monkeypatch.setattr(cs, "_shoot_until_replayed", first_stops)
    out = cs.solve_by_collocation(STATIC, np.asarray(p.x0), START, GOAL, 4.0)
    retry = CONFIG.collocation_stage.retry_segments
    assert segments == [SEGMENTS, retry] and out["segments"] == retry
    assert out["y_nodes"].shape == (retry, 2 * p.n_state) and out["t_nodes"].shape == (retry + 1,)
    assert np.all(np.diff(out["t_nodes"]) > 0) and out["t_nodes"][-1] == pytest.approx(4.0, rel=1e-14)
    assert int(out["result"]) == shooting.RESULTS.successful and out["residual"] <= CONFIG.root.tol
    z_star = np.asarray(sol.unknowns)
    assert np.max(np.abs(out["z"] - z_star)) <= 1e-7 * np.max(np.abs(z_star))


def test_a_start_far_from_a_root_ends_the_lane(solved, monkeypatch):
    """Where multiple shooting would start above ``give_up_start`` (here forced: the start's
    max |r| reported as 1e3), the lane ends unconverged there (``stagnated``, the start's
    residual, the SQP point's unknowns) without running multiple shooting."""
    p, sol, _, _ = solved
    start, shot = cs._start_of_shooting, []

    def far(*args):
        steps, miss, _ = start(*args)
        return steps, miss, 1e3

    monkeypatch.setattr(cs, "_start_of_shooting", far)
    monkeypatch.setattr(cs, "_shoot_until_replayed", lambda *args: shot.append(args))
    assert CONFIG.collocation_stage.give_up_start < 1e3
    out = cs.solve_by_collocation(STATIC, np.asarray(p.x0), START, GOAL, 4.0)
    assert out["gave_up"] and not shot
    assert int(out["result"]) == shooting.RESULTS.stagnated and out["residual"] == out["start_residual"] == 1e3
    assert out["collocation_result"] == "successful" and out["y_nodes"] is None
    z_star = np.asarray(sol.unknowns)  # the SQP point's costates: near the extremal's
    assert np.all(np.isfinite(out["z"])) and np.max(np.abs(out["z"] - z_star)) <= 1e-2 * np.max(np.abs(z_star))


def test_give_up_bound():
    """A start above ``give_up_start`` or non-finite ends the lane; with the bound inf (the
    class default, lemur4's) none does; planar's stage has the bound (the compare table's
    converged stage lanes started at up to 1.04, the two that failed at 981 and NaN)."""
    bounded = cs.default_stage(SYSTEM)
    assert bounded.give_up_start == cs.PLANAR_GIVE_UP_START == 100.0
    assert not cs._gives_up(bounded, 1.04) and not cs._gives_up(bounded, 100.0)
    assert cs._gives_up(bounded, 981.0) and cs._gives_up(bounded, float("nan")) and cs._gives_up(bounded, float("inf"))
    unbounded = cs.CollocationStage()
    assert unbounded.give_up_start == float("inf")
    assert not any(cs._gives_up(unbounded, r) for r in (1e300, float("inf"), float("nan")))


def test_retry_segments_divide_the_steps():
    """The retry's segments: the most within ``(segments, retry_segments]`` that divide the
    steps, none (0) where no such number does."""
    stage = cs.CollocationStage(segments=1, retry_segments=8)
    for steps in range(1, 401):
        k = cs._retry_segments(stage, steps)
        divisors = [j for j in range(stage.segments + 1, stage.retry_segments + 1) if steps % j == 0]
        assert k == (max(divisors) if divisors else 0)
    assert [cs._retry_segments(stage, n) for n in (200, 100, 150, 101)] == [8, 5, 6, 0]
    assert cs._retry_segments(cs.default_stage(SYSTEM), 200) == cs.PLANAR_RETRY_SEGMENTS == 8


@pytest.mark.parametrize("field, value", [("refine", 0), ("refine", 2.0), ("max_step_doublings", -1),
                                          ("mesh_tol", -1e-3), ("mesh_tol", float("nan")), ("miss_fraction", 0.0),
                                          ("miss_fraction", 1.5), ("start_tol", 0.0), ("start_tol", float("nan")),
                                          ("give_up_start", 0.0), ("give_up_start", float("nan")),
                                          ("second_guess", 1), ("coarse_factor", 0), ("coarse_factor", 4.0),
                                          ("retry_segments", -1), ("retry_segments", 80.0),
                                          ("retry_segments", cs.CollocationStage().segments)])
def test_stage_options_are_checked(field, value):
    with pytest.raises(ValueError, match=f"CollocationStage.{field}"):
        cs.CollocationStage(**{field: value})


def test_default_stage_follows_the_system():
    """Options without a stage get the system's (a coarse mesh and one segment, a retry on
    eight, for planar2; the lemur4-tuned defaults for a spatial system); given options are kept."""
    from ffjax.system import lemur4

    planar = fs._Static(Constant(SYSTEM), 4.0, torque_norm, None, fs.SingleShooting()).config.collocation_stage
    assert planar == cs.default_stage(SYSTEM)
    assert ((planar.collocation.intervals, planar.segments, planar.retry_segments)
            == (cs.PLANAR_INTERVALS, cs.PLANAR_SEGMENTS, cs.PLANAR_RETRY_SEGMENTS))
    # Its mesh continuation is off rather than skipped with a warning at every pair.
    assert planar.coarse_factor == 1 or planar.collocation.intervals % planar.coarse_factor == 0
    spatial = fs._Static(Constant(lemur4()), 4.0, torque_norm, None, fs.SingleShooting()).config.collocation_stage
    assert spatial == cs.CollocationStage() and spatial.retry_segments == 0
    # Multiple shooting's RK4 grid is the solve's: refused before any computation.
    with pytest.raises(ValueError, match="multiple of the collocation stage's segments"):
        fs._Static(Constant(lemur4()), 4.0, torque_norm, None, fs.SingleShooting(steps=100))
    assert STATIC.config.collocation_stage is CONFIG.collocation_stage
    with pytest.raises(TypeError, match="collocation_stage"):
        fs.SingleShooting(collocation_stage=co.Collocation())
    with pytest.raises(ValueError, match="collocation must be"):
        fs.SingleShooting(collocation="always")
