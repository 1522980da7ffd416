"""System validation, presets and inverse kinematics."""

import numpy as np
import pytest

from ffjax.ik import inverse_kinematics
from ffjax.kinematics import end_effector_position
from ffjax.system import lemur4, make_system, planar2, preset


def planar_kwargs(**over):
    kw = dict(base_mass=12.9, base_inertia=0.208, mount=[0.327, 0.0], link_masses=[4.5, 1.5],
              link_inertias=[0.32, 0.049], link_vectors=[[0.62, 0.0], [0.60, 0.0]], joint_axes=None, planar=True)
    kw.update(over)
    return kw


def spatial_kwargs(**over):
    kw = dict(base_mass=100.0, base_inertia=np.diag([2.8, 6.1, 7.4]), mount=[0.0, 0.0, 0.1], link_masses=[1.0, 2.0],
              link_inertias=np.stack([np.eye(3) * 0.01] * 2), link_vectors=[[0, 0, 0.1], [1.0, 0, 0]],
              joint_axes=[[0, 0, 1.0], [0, 1.0, 0]])
    kw.update(over)
    return kw


def test_presets_match_spec_totals():
    p = planar2()
    assert p.n_q == 5 and p.planar
    np.testing.assert_allclose(np.asarray(p.link_coms)[:, 0], [0.31, 0.30])
    s = lemur4()
    assert s.n_q == 10 and not s.planar
    assert float(np.sum(np.asarray(s.link_masses))) == pytest.approx(15.25)
    assert s.max_reach == pytest.approx(3.10)
    # solid cylinder of radius 0.04 m: along-axis inertia m r^2 / 2
    assert float(s.link_inertias[3][0, 0]) == pytest.approx(7.25 * 0.04**2 / 2)
    assert float(s.link_inertias[3][1, 1]) == pytest.approx(7.25 * 1.5**2 / 12 + 7.25 * 0.04**2 / 4)
    with pytest.raises(ValueError, match="unknown system 'nope'"):
        preset("nope")


@pytest.mark.parametrize(
    "over, message",
    [
        (dict(base_mass=-1.0), "base_mass must be > 0, got -1.0"),
        (dict(link_masses=[4.5, 0.0]), "link 2 mass must be > 0, got 0.0"),
        (dict(link_inertias=[0.32, -0.1]), "link 2 inertia must be > 0"),
        (dict(mount=[0.3, 0.0, 0.0]), r"mount must have shape \(2,\)"),
        (dict(link_vectors=[[0.62, np.nan], [0.6, 0.0]]), "link_vectors contains NaN"),
        (dict(joint_axes=[[1.0, 0, 0], [0, 0, 1.0]]), "planar systems need every joint axis along"),
    ],
)
def test_planar_validation_messages(over, message):
    with pytest.raises(ValueError, match=message):
        make_system(**planar_kwargs(**over))


@pytest.mark.parametrize(
    "over, message",
    [
        (dict(base_inertia=np.diag([1.0, -1.0, 1.0])), "base_inertia must be positive definite"),
        (dict(base_inertia=np.array([[1.0, 0.2, 0], [0.0, 1, 0], [0, 0, 1]])), "base_inertia must be symmetric"),
        (dict(joint_axes=[[0, 0, 1.0], [0, 0, 0]]), r"joint 2 axis must be non-zero"),
        (dict(link_inertias=np.stack([np.eye(3)] * 3)), r"link_inertias must have shape \(2, 3, 3\)"),
    ],
)
def test_spatial_validation_messages(over, message):
    with pytest.raises(ValueError, match=message):
        make_system(**spatial_kwargs(**over))


@pytest.mark.parametrize("point", [[0.5, 0.3], [0.9, 0.7], [0.4, 0.8], [1.0, 0.2]])
def test_planar_ik_round_trip(point):
    system = planar2()
    theta = inverse_kinematics(system, point)
    assert 0.0 < theta[1] < np.pi
    q = np.concatenate([np.zeros(3), theta])
    np.testing.assert_allclose(np.asarray(end_effector_position(system, q)), point, atol=1e-13)


def test_lemur_ik_matches_spec_and_round_trips():
    system = lemur4()
    theta = inverse_kinematics(system, [0.8, -0.1, 0.4])
    np.testing.assert_allclose(theta, [-0.086738, -1.301540, 0.0, 2.344639], atol=1e-6)
    rng = np.random.default_rng(0)
    for point in rng.uniform([0.6, -0.3, 0.3], [1.0, 0.1, 0.7], size=(5, 3)):
        theta = inverse_kinematics(system, point)
        assert theta[2] == 0.0 and theta[3] > 0.0
        q = np.concatenate([np.zeros(6), theta])
        np.testing.assert_allclose(np.asarray(end_effector_position(system, q)), point, atol=1e-13)


def test_ik_errors():
    with pytest.raises(ValueError, match=r"start point \[2.0, 0.0\] is unreachable: .* reach is \[0.0200, 1.2200\] m"):
        inverse_kinematics(planar2(), [2.0, 0.0], "start point")
    with pytest.raises(ValueError, match=r"goal point \[5.0, 0.0, 0.0\] is unreachable"):
        inverse_kinematics(lemur4(), [5.0, 0.0, 0.0], "goal point")
    with pytest.raises(ValueError, match="singular configuration"):
        inverse_kinematics(planar2(), [0.327 + 1.22, 0.0])
    with pytest.raises(ValueError, match="must have 2 coordinates for planar2"):
        inverse_kinematics(planar2(), [0.5, 0.3, 0.1])
    with pytest.raises(ValueError, match="contains NaN"):
        inverse_kinematics(planar2(), [np.nan, 0.3])


@pytest.mark.parametrize("system", [planar2(), lemur4()], ids=["planar2", "lemur4"])
def test_batched_ik_equals_one_point_at_a_time(system):
    """``reachable_angles`` (vectorized for planar2) gives each point's angles and marks
    exactly the points ``inverse_kinematics`` refuses (unreachable, stretched, folded,
    NaN); ``initial_states`` stacks ``initial_state``."""
    from ffjax.ik import initial_state, initial_states, reachable_angles

    rng = np.random.default_rng(3)
    lo, hi = (np.array([-0.4, -1.5]), np.array([1.8, 1.5])) if system.planar else (np.array([0.2, -0.8, -0.3]), np.array([1.4, 0.6, 1.2]))
    points = rng.uniform(lo, hi, (400, system.n_task))
    points[0, :] = np.nan
    if system.planar:
        points[1] = [0.327 + 1.22, 0.0]  # stretched: singular
        points[2] = [0.327 + 0.02, 0.0]  # folded: singular
    angles, ok = reachable_angles(system, points)
    x0, ok0 = initial_states(system, points)
    np.testing.assert_array_equal(ok, ok0)
    refused = 0
    for i, point in enumerate(points):
        try:
            theta, x = inverse_kinematics(system, point), initial_state(system, point)
        except ValueError:
            refused += 1
            assert not ok[i] and np.all(np.isnan(angles[i])), i
            continue
        assert ok[i], i
        np.testing.assert_allclose(angles[i], theta, rtol=0, atol=1e-15)
        np.testing.assert_allclose(x0[i], x, rtol=0, atol=1e-15)
    assert 0 < refused < len(points) and ok.sum() == len(points) - refused
    with pytest.raises(ValueError, match=rf"points must have shape \(B, {system.n_task}\)"):
        reachable_angles(system, points[0])
