"""Optimal trajectories: necessary conditions by autodiff, single shooting, checks of
optimality independent of the shooting code.  One batch of 4 planar2 pairs (one with a
singular straight line) is solved once for the module, with 100 RK4 steps."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.interpolate import CubicSpline

from ffjax import dynamics as dyn
from ffjax import ocp, shooting
from ffjax import solution as fs
from ffjax.kinematics import end_effector_position, end_effector_velocity
from ffjax.system import planar2

# Module fixtures compile once: keep this file on one pytest-xdist worker.
pytestmark = pytest.mark.xdist_group("solver")

SYSTEM = planar2()
STARTS = np.array([[0.5, 0.3], [0.5, 0.3], [0.45, 0.7], [0.9, 0.25]])
GOALS = np.array([[0.8, 0.6], [0.9, 0.7], [0.6, 0.55], [0.75, 0.45]])
# Single shooting and the continuation; the collocation stage, which the solve's default
# adds for the pairs these miss, is tested in tests/test_collocation.py.
CONFIG = fs.SingleShooting(steps=100, reference_steps=50, collocation="spatial")


@pytest.fixture(scope="module")
def batch():
    return fs.solve(SYSTEM, STARTS, GOALS, 4.0, solver=CONFIG)


def test_batch_converges_and_beats_straight_line(batch):
    recs = batch.to_dicts()
    assert [r["reference"] for r in recs] == ["ok", "singular", "ok", "ok"]
    for r in (recs[0], recs[2], recs[3]):
        assert r["converged"], r
        assert r["residual"] <= 1e-9
        assert r["openloop_position_error"] <= 1e-6 and r["openloop_velocity_error"] <= 1e-6
        assert r["path"] == "single_shooting"
        assert r["cost_optimal"] <= r["cost_straight"]
        assert 0.0 < r["reduction"] < 1.0
    # The singular pair: no straight line, no reduction; an optimum only if the robust mode
    # converged, and never reported as one otherwise.
    sing = recs[1]
    assert sing["cost_straight"] is None and sing["reduction"] is None
    if sing["converged"]:
        assert sing["path"] in ("neighbour", "continuation") and sing["residual"] <= 1e-9
    else:
        assert sing["cost_optimal"] is None and sing["path"] == "none"


def test_batch_lanes_independent_of_their_companions(batch):
    """Each pair solved in a batch of copies of itself equals its lane in the mixed batch."""
    for i in (0, 2):
        alone = fs.solve(SYSTEM, np.repeat(STARTS[i : i + 1], 4, 0), np.repeat(GOALS[i : i + 1], 4, 0), 4.0, solver=CONFIG)
        a, b = alone.to_dicts()[0], batch.to_dicts()[i]
        assert a["iterations"] == b["iterations"]
        assert a["cost_optimal"] == pytest.approx(b["cost_optimal"], rel=1e-12)
        np.testing.assert_allclose(np.asarray(alone.unknowns[0]), np.asarray(batch.unknowns[i]), rtol=1e-10, atol=1e-12)


def test_rk8_root_finders_reach_the_same_extremals(batch):
    """``shooting_method="rk8"`` (DOP853's eighth-order formula, here ceil(100 / 8) = 13
    steps): the fixture's regular pairs converge by single shooting at the same extremals,
    and the record, which integrates an rk8 root with rk8, passes the open-loop replay
    check (recorded with RK4 instead, such a root misses it on hard pairs by RK4's error)."""
    config = dataclasses.replace(CONFIG, shooting_method="rk8", robust=False)
    assert fs.shooting_steps(config) == 13
    idx = [0, 2, 3]
    sol = fs.solve(SYSTEM, STARTS[idx], GOALS[idx], 4.0, solver=config)
    for a, i in zip(sol.to_dicts(), idx):
        b = batch.to_dicts()[i]
        assert a["converged"] and a["path"] == "single_shooting", a
        assert a["residual"] <= 1e-9
        assert a["openloop_position_error"] <= 1e-6 and a["openloop_velocity_error"] <= 1e-6
        assert a["cost_optimal"] == pytest.approx(b["cost_optimal"], rel=1e-5)


def test_another_time_of_motion_compiles_nothing_again(batch):
    """The time of motion is a traced argument of every stage: the batch at another time,
    or with a time per pair, reuses the fixture's programs (before, each new time compiled
    every stage again, 41-56 s on the 2-core CPU), and a longer time lowers the cost.  So
    do options read on the host alone (``neighbour_rounds``)."""
    compiles = []  # programs not found in memory: compiled, or looked up in the persistent cache

    def compiled(event, duration, **_):
        if event == "/jax/core/compile/backend_compile_duration":
            compiles.append(event)

    def looked_up(event, **_):
        if event == "/jax/compilation_cache/cache_hits":
            compiles.append(event)

    jax.monitoring.register_event_duration_secs_listener(compiled)
    jax.monitoring.register_event_listener(looked_up)
    try:
        longer = fs.solve(SYSTEM, STARTS, GOALS, 5.0, solver=CONFIG)
        mixed = fs.solve(SYSTEM, STARTS, GOALS, [5.0, 4.0, 4.0, 4.0], solver=CONFIG)
        alone = fs.solve(SYSTEM, STARTS, GOALS, 4.0, solver=dataclasses.replace(CONFIG, neighbour_rounds=0))
        jax.block_until_ready((longer, mixed, alone))
    finally:
        jax.monitoring.unregister_event_duration_listener(compiled)
        jax.monitoring.unregister_event_listener(looked_up)
    assert compiles == []
    at4, at5, per_pair = batch.to_dicts(), longer.to_dicts(), mixed.to_dicts()
    assert [r["cost_optimal"] for r in alone.to_dicts()] == [r["cost_optimal"] for r in at4]
    for i in (0, 2, 3):
        assert at5[i]["converged"] and at5[i]["cost_optimal"] < at4[i]["cost_optimal"]
    assert float(mixed.duration[0]) == 5.0 and float(mixed.duration[2]) == 4.0
    assert per_pair[0]["cost_optimal"] == pytest.approx(at5[0]["cost_optimal"], rel=1e-12)
    for i in (2, 3):
        assert per_pair[i]["cost_optimal"] == pytest.approx(at4[i]["cost_optimal"], rel=1e-12)


def test_refilled_slots_give_every_lane_its_own_result(batch):
    """Root finds in refilled slots (``SingleShooting.refill``, the default on an
    accelerator) in 2 slots for the 4 lanes, a run's last lane in calls of one slot
    (``refill_tail``): the fast path, the continuation's stages and the neighbour rounds
    pass their lanes through the slots, and every lane ends as in the fixture's calls (on a
    CPU, to the bit)."""
    refilled = fs.solve(SYSTEM, STARTS, GOALS, 4.0, solver=dataclasses.replace(CONFIG, refill=True, refill_trials=3,
                                                                               continuation_group=2, refill_tail=True))
    assert [r["path"] for r in refilled.to_dicts()] == [r["path"] for r in batch.to_dicts()]
    for name in ("iterations", "residual", "cost_optimal", "unknowns", "converged"):
        np.testing.assert_array_equal(np.asarray(getattr(refilled, name)), np.asarray(getattr(batch, name)))
    with pytest.raises(ValueError, match="refill_trials must be an integer >= 1"):
        fs.SingleShooting(refill_trials=0)
    with pytest.raises(ValueError, match="refill must be True, False or 'auto'"):
        fs.SingleShooting(refill="yes")
    with pytest.raises(ValueError, match="refill_tail must be True, False or 'auto'"):
        fs.SingleShooting(refill_tail=2)


def _forward_numpy(system):
    f = jax.jit(lambda q, qd, u: dyn.forward_dynamics(system, q, qd, u))
    n = system.n_q
    return lambda x, u: np.concatenate([x[n:], np.asarray(f(x[:n], x[n:], u))])


def test_optimal_torques_reach_goal_with_independent_adaptive_integrator(batch):
    """DOP853 at rtol 1e-12 with a cubic spline of the torque samples: no costates, no RK4."""
    fwd = _forward_numpy(SYSTEM)
    for i in (0, 3):
        tr = jax.tree.map(lambda a: np.asarray(a[i]), batch.trajectory)
        spline = CubicSpline(tr.t, tr.u, axis=0)
        x0 = np.concatenate([tr.q[0], tr.qd[0]])
        sol = solve_ivp(lambda t, x: fwd(x, spline(t)), (0.0, 4.0), x0, method="DOP853", rtol=1e-12, atol=1e-13)
        q, qd = sol.y[: SYSTEM.n_q, -1], sol.y[SYSTEM.n_q :, -1]
        assert np.linalg.norm(np.asarray(end_effector_position(SYSTEM, q)) - GOALS[i]) < 1e-6
        assert np.linalg.norm(np.asarray(end_effector_velocity(SYSTEM, q, qd))) < 1e-6


def test_feasible_perturbations_never_lower_the_cost(batch):
    """u + eps * (d + corrections): the corrections (4 smooth modes, Newton) restore psi = 0."""
    i = 0
    tr = jax.tree.map(lambda a: jnp.asarray(np.asarray(a[i])), batch.trajectory)
    prob = fs.make_problem(SYSTEM, jnp.concatenate([tr.q[0], tr.qd[0]]), jnp.asarray(GOALS[i]), 4.0)
    t_nodes = tr.t
    n = SYSTEM.n_joints
    tau = t_nodes / 4.0
    modes = jnp.stack([jnp.sin(np.pi * (k + 1) * tau) for k in range(2)])  # (2, K)
    corr = jnp.stack([modes[a][:, None] * jnp.eye(n)[b] for a in range(2) for b in range(n)])  # (4, K, n)
    rng = np.random.default_rng(1)

    def rollout(u_nodes):
        def rhs(t, y):
            u = jax.vmap(lambda col: jnp.interp(t, t_nodes, col), in_axes=1)(u_nodes)
            return jnp.concatenate([ocp.dynamics(prob, y[:-1], u, t), 0.5 * jnp.dot(u, u)[None]])

        from ffjax.integrate import rk4

        y = rk4(rhs, jnp.concatenate([prob.x0, jnp.zeros(1)]), 0.0, 4.0, 400)
        return y[-1], ocp.terminal_function(prob, y[:-1])

    rollout = jax.jit(rollout)

    def feasible(u_nodes):
        c = jnp.zeros(corr.shape[0])
        for _ in range(6):
            jac = jax.jacfwd(lambda cc: rollout(u_nodes + jnp.tensordot(cc, corr, 1))[1])(c)
            c = c - jnp.linalg.solve(jac, rollout(u_nodes + jnp.tensordot(c, corr, 1))[1])
        cost, psi = rollout(u_nodes + jnp.tensordot(c, corr, 1))
        return float(cost), float(jnp.max(jnp.abs(psi)))

    base, psi0 = feasible(tr.u)
    for trial in range(3):
        d = jnp.asarray(rng.normal(size=tr.u.shape)) * jnp.sin(np.pi * (trial + 3) * tau)[:, None]
        d = d * 0.05 * jnp.max(jnp.abs(tr.u))
        for eps in (1.0, -1.0, 0.5):
            cost, psi = feasible(tr.u + eps * d)
            assert psi < 1e-10
            assert cost >= base - 1e-12 * base
    assert psi0 < 1e-9


def _minimized_hamiltonian(prob, x, lam, t):
    """H at the control of dH/du = 0 (eq 29)."""
    return ocp.hamiltonian(prob, x, ocp.optimal_control(prob, x, lam, t), lam, t)


def test_costates_equal_finite_differences_of_hamiltonian():
    prob = fs.make_problem(SYSTEM, jnp.zeros(10), jnp.array([0.8, 0.6]), 4.0)
    rng = np.random.default_rng(2)
    nx = prob.n_state
    eps = 1e-6

    @jax.jit  # compiled once for the three points, not evaluated op by op
    def sides(x, lam):
        lam_dot = ocp.extremal_rhs(prob, 0.0, jnp.concatenate([x, lam]))[nx:]
        # minimized Hamiltonian: its total derivative is the partial one (envelope)
        h_star = lambda xx: _minimized_hamiltonian(prob, xx, lam, 0.0)  # noqa: E731
        fd = jax.vmap(lambda e: (h_star(x + e) - h_star(x - e)) / (2 * eps))(eps * jnp.eye(nx))
        u = ocp.optimal_control(prob, x, lam, 0.0)
        return lam_dot, fd, jax.grad(lambda uu: ocp.hamiltonian(prob, x, uu, lam, 0.0))(u)

    for _ in range(3):
        x = jnp.asarray(rng.normal(0, 0.5, nx))
        lam = jnp.asarray(rng.normal(0, 1.0, nx))
        lam_dot, fd, g = (np.asarray(a) for a in sides(x, lam))
        np.testing.assert_allclose(-lam_dot, fd, rtol=1e-6, atol=1e-7)
        assert np.abs(g).max() < 1e-12  # dH/du = 0 at the control of eq 29


def test_hamiltonian_constant_along_extremal(batch):
    i = 0
    prob = fs.make_problem(SYSTEM, jnp.concatenate([batch.trajectory.q[i, 0], batch.trajectory.qd[i, 0]]), jnp.asarray(GOALS[i]), 4.0)
    ys = shooting.integrate_extremal(prob, batch.unknowns[i, : prob.n_state], CONFIG.steps, save=True)
    nx = prob.n_state
    t = np.linspace(0.0, 4.0, CONFIG.steps + 1)
    hamiltonian = jax.jit(jax.vmap(lambda y, tt: _minimized_hamiltonian(prob, y[:nx], y[nx:], tt)))
    h = np.asarray(hamiltonian(ys[::10], jnp.asarray(t[::10])))
    scale = float(np.max(np.abs(np.asarray(batch.trajectory.u[i])) ** 2))
    assert np.abs(h - h[0]).max() < 1e-6 * scale


def test_solve_rejects_bad_input_before_computing():
    with pytest.raises(ValueError, match=r"goal point \[2.0, 2.0\] is unreachable"):
        fs.solve(SYSTEM, [0.5, 0.3], [2.0, 2.0], 4.0)
    with pytest.raises(ValueError, match="must have 2 coordinates each for planar2"):
        fs.solve(SYSTEM, [0.5, 0.3, 0.0], [0.8, 0.6, 0.0], 4.0)
    with pytest.raises(ValueError, match="shorter than the two 1.25 s ramps"):
        fs.solve(SYSTEM, [0.5, 0.3], [0.8, 0.6], 2.0)


def test_continuation_groups_pad_to_one_width_and_keep_lane_order():
    """The robust mode's calls (``_in_padded_groups``): every call has the same width (one
    compilation), padding lanes copy a real lane or hold NaN where asked, and the outputs
    come back for the requested lanes in their order."""
    widths, padded_nan = [], []

    def stage(a, z):
        widths.append(a.shape[0])
        padded_nan.append(np.isnan(z[:, 0]))
        return a[:, 0] * 10.0, z.sum(axis=1)

    a = np.arange(20.0).reshape(10, 2)
    z = np.ones((10, 3))
    lanes = np.array([7, 1, 8, 3, 4])
    out_a, out_z = fs._in_padded_groups(stage, 2, lanes, a, z, nan_padded=1)
    assert widths == [2, 2, 2]
    np.testing.assert_array_equal(out_a, a[lanes, 0] * 10.0)
    np.testing.assert_array_equal(out_z, np.full(5, 3.0))
    assert [list(m) for m in padded_nan] == [[False, False], [False, False], [False, True]]
    with pytest.raises(ValueError, match="continuation_group must be an integer >= 1"):
        fs.SingleShooting(continuation_group=0)


def test_nearest_solved_lane_by_endpoints_and_time_of_motion():
    """The neighbour rounds' choice: the nearest solved lane in (start, goal), only among
    lanes with the same time of motion; ties to the lowest index; -1 where none."""
    points = np.array([[0.0, 0.0], [1.0, 0.0], [0.4, 0.0], [0.6, 0.0], [0.5, 0.0]])
    durations = np.array([4.0, 4.0, 4.0, 5.0, 4.0])
    solved = np.array([0, 1, 3])
    near = fs.nearest_solved(points, durations, solved, np.array([2, 4]))
    assert near.tolist() == [0, 0]  # lane 3 is nearer to both but has another time; 4: a tie of 0 and 1
    assert fs.nearest_solved(points, np.array([4.0, 4.0, 6.0, 5.0, 6.0]), solved, np.array([2, 4])).tolist() == [-1, -1]
    assert fs.nearest_solved(points, durations, np.array([], int), np.array([2])).tolist() == [-1]
    with pytest.raises(ValueError, match="neighbour_rounds must be an integer >= 0"):
        fs.SingleShooting(neighbour_rounds=-1)


def test_nearest_solved_equals_every_distance_compared():
    """The k-d tree's neighbours are those of comparing every distance (random study-like
    points in 4-D, two times of motion, a duplicated solved point for a tie)."""
    rng = np.random.default_rng(5)
    points = rng.uniform(-1.0, 1.0, (600, 4))
    points[7] = points[3]  # lanes 3 and 7 (both solved) tie for every lane
    durations = np.where(rng.uniform(size=600) < 0.3, 5.0, 4.0)
    durations[7] = durations[3]
    solved = np.flatnonzero(rng.uniform(size=600) < 0.7)
    solved = np.union1d(solved, [3, 7])
    lanes = np.setdiff1d(np.arange(600), solved)
    dist = np.linalg.norm(points[lanes, None] - points[None, solved], axis=-1)
    dist = np.where(durations[lanes, None] == durations[None, solved], dist, np.inf)
    expected = solved[np.argmin(dist, axis=1)]  # argmin: the first, the lowest index, of a tie
    np.testing.assert_array_equal(fs.nearest_solved(points, durations, solved, lanes), expected)
    lone = np.array([solved[0]])  # one solved lane: the tree's single-neighbour query
    same = durations[lanes] == durations[lone[0]]
    np.testing.assert_array_equal(fs.nearest_solved(points, durations, lone, lanes), np.where(same, lone[0], -1))


# A pair that the fast path and the continuation miss (pair 565 of the compare table's, 6 cm
# in (start, goal) from pair 140, which the fast path solves; 100 RK4 steps here).
NEAR_MISS = np.array([[0.4253, 0.6198, 0.5701, 0.4925], [0.4266, 0.5756, 0.5499, 0.4564]])


def test_a_missed_pair_starts_from_its_solved_neighbour():
    """The neighbour round solves the lane that single shooting from the straight line and
    the continuation in the goal both miss, from the unknowns of the solved one; the record
    is checked as every other (residual, open-loop replay) and beats the straight line.  A
    batch of 4 as the module's: the same compiled programs."""
    b = NEAR_MISS[[0, 1, 0, 1]]
    sol = fs.solve(SYSTEM, b[:, :2], b[:, 2:], 4.0, solver=CONFIG)
    recs = sol.to_dicts()
    assert [r["path"] for r in recs] == ["single_shooting", "neighbour"] * 2
    for r in recs:
        assert r["converged"] and r["residual"] <= CONFIG.root.tol and r["openloop_position_error"] <= CONFIG.check_tol
        assert 0.0 < r["reduction"] < 1.0
    assert recs[1]["iterations"] > 29  # the fast path's and the continuation's trials counted too
    assert recs[1]["cost_optimal"] == recs[3]["cost_optimal"]
    static = fs._Static(fs.Constant(SYSTEM), None, ocp.torque_norm, None, CONFIG, mesh=fs.pairs_mesh())
    x0 = fs.validate_pairs(SYSTEM, b[:, :2], b[:, 2:], 4.0)
    *_, ok = fs._continuation(static, x0, b[:, :2], b[:, 2:], np.array([1]), np.full(4, 4.0))
    assert not ok[0]  # without the neighbour round the lane stays unsolved (the default goes on to collocation)
