"""Independent cross-check of the dynamics against MuJoCo (CPU engine) and MuJoCo MJX.

The models come from :func:`ffjax.mjcf.to_mjcf`; every coordinate is mapped with the
functions of :mod:`ffjax.mjcf` (convention table in its docstring).  Tolerances are stated
next to each assert.  The replays run in float64 (``conftest.py`` enables x64) over the full
4 s of the paper cases on a coarse grid (0.2 s torque knots, 2-32 RK4 steps per knot), so
that the integration error is far above round-off and its order is visible.
"""

import json

import mujoco
import numpy as np
import pytest

import jax
import jax.numpy as jnp

from ffjax import dynamics, mjcf
from ffjax import kinematics as kin
from ffjax import mjx_check as mc
from ffjax.ik import initial_state
from ffjax.system import lemur4, make_system, planar2

# Module fixtures compile once: keep this file on one pytest-xdist worker.
pytestmark = pytest.mark.xdist_group("mjx")


def _box_inertia(rng, mass):
    """Inertia of a random box in a random orientation: a valid, non-diagonal rigid body."""
    a, b, c = rng.uniform(0.05, 0.5, 3)
    rot, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return rot @ np.diag(mass / 12.0 * np.array([b * b + c * c, a * a + c * c, a * a + b * b])) @ rot.T


def skewed3():
    """A spatial 3-joint arm with tilted joint axes, CoMs off the link lines and full
    inertia tensors: nothing axis-aligned for the export to get right by accident."""
    rng = np.random.default_rng(11)
    masses = [2.0, 1.5, 1.0]
    return make_system(
        base_mass=30.0, base_inertia=_box_inertia(rng, 30.0), mount=[0.2, -0.1, 0.3],
        link_masses=masses, link_inertias=np.stack([_box_inertia(rng, m) for m in masses]),
        link_vectors=rng.normal(scale=0.4, size=(3, 3)), joint_axes=rng.normal(size=(3, 3)),
        link_coms=rng.normal(scale=0.2, size=(3, 3)), planar=False, name="skewed3")


def planar3():
    return make_system(base_mass=10.0, base_inertia=0.3, mount=[0.2, 0.1], link_masses=[2.0, 1.0, 0.5],
                       link_inertias=[0.05, 0.02, 0.01], link_vectors=[[0.5, 0.0], [0.4, 0.1], [0.3, 0.0]],
                       link_coms=[[0.2, 0.05], [0.2, 0.0], [0.1, -0.02]], joint_axes=None, planar=True, name="planar3")


SYSTEMS = {"planar2": planar2, "lemur4": lemur4}  # the presets: MJX replays
ANY = {**SYSTEMS, "skewed3": skewed3, "planar3": planar3}  # CPU engine checks of the export
DURATION = 4.0
KNOTS = 20  # 0.2 s torque intervals
SUBSTEPS = (2, 4, 8, 16, 32)  # RK4 steps per interval: h = 0.1 ... 0.00625 s
EXACT_SUBSTEPS = 128  # ffjax at h = 1.6e-3 s stands in for the exact solution


def random_q(system, rng):
    q = rng.uniform(-np.pi, np.pi, system.n_q)
    q[: system.n_task] = rng.uniform(-1.0, 1.0, system.n_task)
    if not system.planar:
        q[4] = rng.uniform(-1.2, 1.2)  # pitch away from the Euler singularity at +-pi/2
    return q


def cpu_model(system):
    m = mujoco.MjModel.from_xml_string(mjcf.to_mjcf(system))
    return m, mujoco.MjData(m)


_to_mujoco = jax.jit(mjcf.state_to_mujoco)
_frames = jax.jit(kin.frames)
_q_from_qpos = jax.jit(mjcf.q_from_qpos)
_qd_from_qvel = jax.jit(mjcf.qd_from_qvel)
_momentum = jax.jit(dynamics.momentum)
_kinetic_energy = jax.jit(dynamics.kinetic_energy)


def set_state(system, m, d, q, qd):
    qpos, qvel = _to_mujoco(system, jnp.concatenate([jnp.asarray(q), jnp.asarray(qd)]))
    d.qpos[:], d.qvel[:] = np.asarray(qpos), np.asarray(qvel)
    mujoco.mj_forward(m, d)


@pytest.mark.parametrize("name", ANY)
def test_mjcf_model_is_the_same_multibody(name):
    system = ANY[name]()
    m, _ = cpu_model(system)
    assert (m.nq, m.nv, m.nu) == (system.n_q + (0 if system.planar else 1), system.n_q, system.n_joints)
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    np.testing.assert_array_equal(m.opt.gravity, 0.0)
    np.testing.assert_array_equal(m.dof_damping, 0.0)
    np.testing.assert_array_equal(m.dof_armature, 0.0)
    np.testing.assert_array_equal(m.dof_frictionloss, 0.0)
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
    # exact masses and inertias (MuJoCo stores the principal moments)
    np.testing.assert_allclose(m.body_mass[1:], np.r_[float(system.base_mass), np.asarray(system.link_masses)], rtol=1e-15)
    tensors = np.concatenate([np.asarray(system.base_inertia)[None], np.asarray(system.link_inertias)])
    np.testing.assert_allclose(np.sort(m.body_inertia[1:], axis=1), np.linalg.eigvalsh(tensors), rtol=1e-12)
    xml = mjcf.to_mjcf(system, actuator="rate")
    assert 'dyntype="integrator"' in xml and mujoco.MjModel.from_xml_string(xml).na == system.n_joints
    with pytest.raises(ValueError, match="actuator must be one of"):
        mjcf.to_mjcf(system, actuator="velocity")


@pytest.mark.parametrize("name", ANY)
def test_poses_and_zero_positions_match_mujoco(name):
    system = ANY[name]()
    m, d = cpu_model(system)
    rng = np.random.default_rng(1)
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "end_effector")
    for q in [np.zeros(system.n_q)] + [random_q(system, rng) for _ in range(5)]:
        set_state(system, m, d, q, np.zeros(system.n_q))
        fr = _frames(system, jnp.asarray(q))
        np.testing.assert_allclose(d.site_xpos[site], fr.end_effector, atol=1e-14)  # m
        np.testing.assert_allclose(d.xipos[1], fr.base_position, atol=1e-14)
        np.testing.assert_allclose(d.xmat[1].reshape(3, 3), fr.base_rotation, atol=1e-14)
        np.testing.assert_allclose(d.xipos[2:], fr.link_coms, atol=1e-14)
        np.testing.assert_allclose(d.xmat[2:].reshape(-1, 3, 3), fr.link_rotations, atol=1e-14)
        np.testing.assert_allclose(d.xanchor[-system.n_joints:], fr.joint_positions, atol=1e-14)
        # the Euler <-> quaternion mapping round-trips on the principal branch
        np.testing.assert_allclose(_q_from_qpos(system, jnp.asarray(d.qpos)), q, atol=1e-13)


@pytest.mark.parametrize("name", ANY)
def test_mass_matrix_equals_mujoco_full_m(name):
    """MuJoCo's composite-rigid-body M (mj_fullM) equals ffjax's block mass matrix mapped to
    MuJoCo's velocities, G^-T M G^-1, at random configurations (relative 1e-9)."""
    system = ANY[name]()
    m, d = cpu_model(system)
    rng = np.random.default_rng(2)
    mass = jax.jit(lambda q: mjcf.mass_matrix_to_mujoco(system, q, dynamics.mass_matrix(system, q)))
    for _ in range(8):
        q = random_q(system, rng)
        set_state(system, m, d, q, np.zeros(system.n_q))
        full = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, full)
        ours = np.asarray(mass(jnp.asarray(q)))
        assert np.max(np.abs(full - ours)) <= 1e-9 * np.max(np.abs(full))


@pytest.mark.parametrize("name", ANY)
def test_momentum_and_energy_of_mapped_velocities(name):
    """At random states: MuJoCo's subtree momentum (mj_subtreeVel) equals ffjax's eq 5-6,
    and 1/2 qvel^T M qvel equals ffjax's kinetic energy (tests the velocity mapping G)."""
    system = ANY[name]()
    m, d = cpu_model(system)
    rng = np.random.default_rng(3)
    for _ in range(5):
        q, qd = random_q(system, rng), rng.normal(size=system.n_q)
        set_state(system, m, d, q, qd)
        mujoco.mj_subtreeVel(m, d)
        lin = d.subtree_linvel[1] * m.body_subtreemass[1]
        ang = d.subtree_angmom[1] + np.cross(d.subtree_com[1], lin)
        lin_f, ang_f = _momentum(system, jnp.asarray(q), jnp.asarray(qd))
        np.testing.assert_allclose(lin, lin_f, atol=1e-12)  # N s
        np.testing.assert_allclose(ang, ang_f, atol=1e-12)  # N m s
        full = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, full)
        energy = _kinetic_energy(system, jnp.asarray(q), jnp.asarray(qd))
        np.testing.assert_allclose(0.5 * d.qvel @ full @ d.qvel, energy, rtol=1e-12)
        np.testing.assert_allclose(_qd_from_qvel(system, jnp.asarray(q), jnp.asarray(d.qvel)), qd, atol=1e-12)


def torque_histories(system, rng):
    """Two 4 s histories at the paper case's start configuration: from rest, and with random
    initial velocities (non-zero momentum); smooth random torques of the size of the
    straight-line references."""
    start = mc.PAPER_CASES[system.name]["start"]
    x_rest = initial_state(system, start)
    x_moving = x_rest.copy()
    x_moving[system.n_q:] = (0.05 if system.planar else 0.02) * rng.normal(size=system.n_q)
    t = np.linspace(0.0, DURATION, KNOTS + 1)[:, None]
    amp = 0.3  # N m (peak straight-line torques: planar2 ~0.2, lemur4 0.48)
    us = [amp * np.sin(2 * np.pi * rng.uniform(0.1, 0.5, system.n_joints) * t + rng.uniform(0, 2 * np.pi, system.n_joints))
          for _ in range(2)]
    return np.stack([x_rest, x_moving]), np.stack(us)


@pytest.fixture(scope="module", params=list(SYSTEMS))
def replays(request):
    system = SYSTEMS[request.param]()
    x0, u = torque_histories(system, np.random.default_rng(4))
    rep = mc.Replayer(system)
    rows = mc.convergence(system, x0, u, DURATION, SUBSTEPS, EXACT_SUBSTEPS, rep)
    finest = rep.mjx(x0, u, DURATION, SUBSTEPS[-1])
    exact = rep.ffjax(x0, u, DURATION, EXACT_SUBSTEPS)
    return system, rows, finest, exact, (rep, x0, u)


def test_replay_errors_fall_at_the_integrator_order(replays):
    """Both engines converge to the same solution.  ffjax (RK4 on Euler angles) is fourth
    order everywhere; MJX's RK4 is fourth order in the hinge and slide coordinates (planar2
    entirely, lemur4's joints) but advances the free joint's quaternion by the exponential
    map of the RK-averaged body angular velocity, which is only second order in the
    satellite attitude of a tumbling 3-D body (lemur4: attitude, hence base and EE)."""
    system, rows, _, _, _ = replays
    for row in rows[1:]:
        for key in mc.ERROR_KEYS:
            assert row["ffjax_order"][key] > 3.5, (key, row)
        fourth = mc.ERROR_KEYS if system.planar else ("max_joint_error",)
        for key in mc.ERROR_KEYS:
            assert row["mjx_order"][key] > (3.5 if key in fourth else 1.7), (key, row)
    # at the finest step (h = 0.00625 s) within 1e-6 m and 1e-6 rad over the 4 s
    # (check-mjx runs at h = 1e-3 s)
    for key in mc.ERROR_KEYS:
        assert rows[-1]["mjx"][key] < 1e-6, (key, rows[-1])
    if system.planar:
        # identical coordinates and tableau: the two discretizations agree to round-off
        for row in rows:
            for key in mc.ERROR_KEYS:
                assert row["mjx_vs_ffjax"][key] < 1e-12, (key, row)


def test_mjx_momentum_is_conserved_and_matches_ffjax(replays):
    """MJX's momentum (mjx.subtree_vel) is the ffjax momentum of the converged solution and
    drifts only by the integration error (no satellite wrench), falling with the step."""
    system, rows, finest, exact, _ = replays
    drifts = [row["mjx_momentum_drift"] for row in rows]
    assert all(a > 3.0 * b for a, b in zip(drifts[:-1], drifts[1:])), drifts
    assert drifts[-1] < 1e-6  # N s, N m s over 4 s at h = 0.00625 s (momenta of order 1)
    err = mc.compare(finest, exact)
    assert err["max_linear_momentum_mismatch"] < 1e-6 and err["max_angular_momentum_mismatch"] < 1e-6
    # at t = 0 only the mapping enters: the moving start has non-zero momentum
    p0 = np.asarray(finest.linear_momentum[:, 0])
    assert np.linalg.norm(p0[1]) > 1e-2
    np.testing.assert_allclose(p0, exact.linear_momentum[:, 0], atol=1e-13)
    np.testing.assert_allclose(finest.angular_momentum[:, 0], exact.angular_momentum[:, 0], atol=1e-13)


def test_mjx_runs_in_float64(replays):
    system, _, finest, _, (rep, _, _) = replays
    assert finest.end_effector.dtype == jnp.float64
    assert rep.mx.opt.timestep.dtype == jnp.float64 and rep.mx.body_inertia.dtype == jnp.float64


def test_check_report_contract(replays):
    """The record behind ``ffjax check-mjx --json`` (spec §5): the required keys, JSON
    without NaN, ``passed`` consistent with the errors and TOLERANCES."""
    system, rows, _, _, (rep, x0, u) = replays
    out = mc.check(system, x0, u, DURATION, SUBSTEPS[-1], rep)
    json.dumps(out, allow_nan=False)
    for key in ("max_position_error", "max_joint_error", "max_base_error", "momentum_drift", "passed"):
        assert key in out
    assert out["max_position_error"] == rows[-1]["mjx_vs_ffjax"]["max_position_error"]
    tol = mc.TOLERANCES
    within = (out["max_position_error"] < tol["position"] and out["max_joint_error"] < tol["joint"]
              and out["max_base_error"] < tol["base"] and out["max_attitude_error"] < tol["attitude"]
              and out["momentum_drift"] < tol["momentum"])
    assert out["passed"] is within
    assert out["timestep"] == pytest.approx(DURATION / (KNOTS * SUBSTEPS[-1]))


def test_export_mjcf_command_prints_a_loadable_model(capsys):
    from ffjax.cli import main

    assert main(["export-mjcf", "--system", "lemur4"]) == 0
    m = mujoco.MjModel.from_xml_string(capsys.readouterr().out)
    assert m.nu == 4 and m.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE
    np.testing.assert_allclose(m.body_subtreemass[1], 115.25, rtol=1e-15)  # 100 kg + 15.25 kg (Table 2)
