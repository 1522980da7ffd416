"""System records: a free-floating satellite carrying a serial chain of revolute joints.

Conventions (binding, see ``shared/spec/problem.md``):

* Generalized coordinates ``q = [r_s, Theta_s, theta]`` (eq 17).  Planar systems have a
  3-DOF base ``[x, y, psi]``; spatial systems a 6-DOF base ``[x, y, z, psi, pitch, roll]``
  with Euler angles Z-Y-X, ``R = Rz(psi) Ry(pitch) Rx(roll)``.
* Link ``i`` has its frame origin at joint ``i``; its frame is the parent frame rotated by
  ``theta_i`` about ``joint_axes[i]`` (expressed in the parent frame).  At zero joint angles
  every link frame is aligned with the satellite frame.  ``link_vectors[i]`` (link frame)
  goes from joint ``i`` to joint ``i+1`` (or to the end-effector for the last link).
* ``link_coms[i]`` is the centre of mass of link ``i`` in its own frame, measured from its
  joint; ``link_inertias[i]`` is its inertia tensor about the centre of mass, link frame.
* Planar systems live in the x-y plane: every joint axis is +z and only the z-z entries of
  the inertia tensors enter the dynamics.  They are stored as isotropic 3x3 tensors
  (``I * eye(3)``) so that the MJCF export is a valid rigid body.

Physical parameters are array leaves (a batch of systems is one vmapped pytree, changing a
mass never recompiles); the structure (``planar``, ``name``, the number of joints given by
the array shapes) is static.
"""

from __future__ import annotations

import dataclasses
from dataclasses import field

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class System:
    """A satellite with an n-joint serial arm.  Build with :func:`make_system`."""

    base_mass: Array  # ()        kg
    base_inertia: Array  # (3, 3)    kg m^2, about the satellite CoM, body axes
    mount: Array  # (3,)      joint 1 position in the satellite frame (r_q), m
    link_masses: Array  # (n,)      kg
    link_inertias: Array  # (n, 3, 3) kg m^2 about each link CoM, link frame
    link_coms: Array  # (n, 3)    CoM of each link from its joint, link frame, m
    joint_axes: Array  # (n, 3)    unit joint axes, parent frame
    link_vectors: Array  # (n, 3)    joint i -> joint i+1 (or end-effector), link frame, m
    planar: bool = field(metadata=dict(static=True), default=False)
    name: str = field(metadata=dict(static=True), default="custom")

    @property
    def n_joints(self) -> int:
        return self.link_masses.shape[-1]

    @property
    def n_base(self) -> int:
        return 3 if self.planar else 6

    @property
    def n_q(self) -> int:
        return self.n_base + self.n_joints

    @property
    def n_task(self) -> int:
        """Dimension of the end-effector position (2 planar, 3 spatial)."""
        return 2 if self.planar else 3

    @property
    def max_reach(self) -> float:
        return float(np.sum(np.linalg.norm(np.asarray(self.link_vectors), axis=-1)))


def _as_array(name: str, value, shape: tuple[int, ...]) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or infinite values: {arr.tolist()}")
    return arr


def _check_inertia(name: str, inertia: np.ndarray) -> None:
    if not np.allclose(inertia, inertia.T, rtol=1e-12, atol=1e-12):
        raise ValueError(f"{name} must be symmetric, got {inertia.tolist()}")
    eig = np.linalg.eigvalsh(inertia)
    if np.min(eig) <= 0.0:
        raise ValueError(f"{name} must be positive definite, got eigenvalues {eig.tolist()}")


def make_system(
    *,
    base_mass,
    base_inertia,
    mount,
    link_masses,
    link_inertias,
    link_vectors,
    joint_axes,
    link_coms=None,
    planar: bool = False,
    name: str = "custom",
) -> System:
    """Validate the parameters and build a :class:`System`.

    Planar systems accept scalar inertias (about z) and 2-vectors for ``mount``,
    ``link_vectors`` and ``link_coms``; ``joint_axes`` may then be omitted (``None``: all +z).
    ``link_coms`` defaults to the middle of each link vector.  Raises ``ValueError`` naming
    the offending parameter for non-positive masses, inertias that are not symmetric
    positive definite, zero joint axes, wrong shapes and NaN.
    """
    link_masses_np = np.asarray(link_masses, dtype=np.float64)
    if link_masses_np.ndim != 1 or link_masses_np.shape[0] < 1:
        raise ValueError(f"link_masses must be a 1-D array with one entry per link, got shape {link_masses_np.shape}")
    n = link_masses_np.shape[0]
    link_masses_np = _as_array("link_masses", link_masses_np, (n,))
    base_mass_np = _as_array("base_mass", base_mass, ())
    if base_mass_np <= 0:
        raise ValueError(f"base_mass must be > 0, got {float(base_mass_np)}")
    for i, m in enumerate(link_masses_np):
        if m <= 0:
            raise ValueError(f"link {i + 1} mass must be > 0, got {float(m)}")

    if planar:
        base_inertia_np = _as_array("base_inertia", base_inertia, ())
        if base_inertia_np <= 0:
            raise ValueError(f"base_inertia must be > 0, got {float(base_inertia_np)}")
        base_inertia_np = float(base_inertia_np) * np.eye(3)
        li = _as_array("link_inertias", link_inertias, (n,))
        for i, v in enumerate(li):
            if v <= 0:
                raise ValueError(f"link {i + 1} inertia must be > 0, got {float(v)}")
        link_inertias_np = li[:, None, None] * np.eye(3)[None]
        pad = lambda a: np.concatenate([a, np.zeros(a.shape[:-1] + (1,))], axis=-1)  # noqa: E731
        mount_np = pad(_as_array("mount", mount, (2,)))
        link_vectors_np = pad(_as_array("link_vectors", link_vectors, (n, 2)))
        link_coms_np = None if link_coms is None else pad(_as_array("link_coms", link_coms, (n, 2)))
        if joint_axes is None:
            joint_axes_np = np.tile([0.0, 0.0, 1.0], (n, 1))
        else:
            joint_axes_np = _as_array("joint_axes", joint_axes, (n, 3))
            if not np.allclose(joint_axes_np / np.linalg.norm(joint_axes_np, axis=1, keepdims=True), [0, 0, 1]):
                raise ValueError(f"planar systems need every joint axis along +z, got {joint_axes_np.tolist()}")
    else:
        base_inertia_np = _as_array("base_inertia", base_inertia, (3, 3))
        link_inertias_np = _as_array("link_inertias", link_inertias, (n, 3, 3))
        mount_np = _as_array("mount", mount, (3,))
        link_vectors_np = _as_array("link_vectors", link_vectors, (n, 3))
        link_coms_np = None if link_coms is None else _as_array("link_coms", link_coms, (n, 3))
        joint_axes_np = _as_array("joint_axes", joint_axes, (n, 3))

    _check_inertia("base_inertia", base_inertia_np)
    for i in range(n):
        _check_inertia(f"link {i + 1} inertia", link_inertias_np[i])
    norms = np.linalg.norm(joint_axes_np, axis=1)
    for i, nrm in enumerate(norms):
        if nrm < 1e-12:
            raise ValueError(f"joint {i + 1} axis must be non-zero, got {joint_axes_np[i].tolist()}")
    joint_axes_np = joint_axes_np / norms[:, None]
    if link_coms_np is None:
        link_coms_np = 0.5 * link_vectors_np

    return System(
        base_mass=jnp.asarray(base_mass_np),
        base_inertia=jnp.asarray(base_inertia_np),
        mount=jnp.asarray(mount_np),
        link_masses=jnp.asarray(link_masses_np),
        link_inertias=jnp.asarray(link_inertias_np),
        link_coms=jnp.asarray(link_coms_np),
        joint_axes=jnp.asarray(joint_axes_np),
        link_vectors=jnp.asarray(link_vectors_np),
        planar=planar,
        name=name,
    )


def planar2() -> System:
    """The planar air-bearing test-bed system of the paper (Table 1, spec §4).

    Assumptions: link 1 inertia 0.32 kg m^2 (Table 1 prints "0.32 g m^2", physically
    impossible for a 4.5 kg, 0.62 m link); each link's centre of mass at the middle of its
    length; joint 2 at the end of link 1, end-effector at the end of link 2; theta1 measured
    from the satellite x axis, theta2 from link 1.
    """
    return make_system(
        base_mass=12.9,
        base_inertia=0.208,
        mount=[0.327, 0.0],
        link_masses=[4.5, 1.5],
        link_inertias=[0.32, 0.049],
        link_vectors=[[0.62, 0.0], [0.60, 0.0]],
        joint_axes=None,
        planar=True,
        name="planar2",
    )


def _cylinder_inertia(mass: float, vector, radius: float = 0.04) -> np.ndarray:
    """Inertia about the CoM of a solid cylinder along ``vector`` (link frame)."""
    vector = np.asarray(vector, dtype=np.float64)
    length = np.linalg.norm(vector)
    e = vector / length
    along = mass * radius**2 / 2.0
    across = mass * length**2 / 12.0 + mass * radius**2 / 4.0
    return across * np.eye(3) + (along - across) * np.outer(e, e)


def lemur4() -> System:
    """The spatial system of the paper: the first four joints of WMS1 LEMUR (Table 2, spec §4).

    The paper publishes only totals (satellite 100 kg, inertia diag(2.8, 6.1, 7.4) kg m^2,
    arm 3.1 m and 15.25 kg).  The per-link data are the spec's assumptions matching them:
    mount [-0.35, 0, 0.15] m (back edge of the top face of the 0.8 x 0.5 x 0.3 m box the
    inertia implies); joint axes z, y, x, y; link vectors [0,0,0.1], [0.7,0,0], [0.8,0,0],
    [1.5,0,0] m; masses 1.5, 3.0, 3.5, 7.25 kg (link 4 lumps forearm, wrist and
    end-effector); CoM at the middle of each link; inertia of a solid cylinder of radius
    0.04 m along the link vector.
    """
    vectors = [[0.0, 0.0, 0.10], [0.70, 0.0, 0.0], [0.80, 0.0, 0.0], [1.50, 0.0, 0.0]]
    masses = [1.5, 3.0, 3.5, 7.25]
    return make_system(
        base_mass=100.0,
        base_inertia=np.diag([2.8, 6.1, 7.4]),
        mount=[-0.35, 0.0, 0.15],
        link_masses=masses,
        link_inertias=np.stack([_cylinder_inertia(m, v) for m, v in zip(masses, vectors)]),
        link_vectors=vectors,
        joint_axes=[[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
        planar=False,
        name="lemur4",
    )


PRESETS = {"planar2": planar2, "lemur4": lemur4}


def preset(name: str) -> System:
    try:
        return PRESETS[name]()
    except KeyError:
        raise ValueError(f"unknown system {name!r}; known: {sorted(PRESETS)}") from None
