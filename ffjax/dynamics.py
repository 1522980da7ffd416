"""Free-floating dynamics: kinetic energy, mass matrix, Coriolis terms, forward and inverse
dynamics, momentum (eq 5-6, 9-13, 18-26).

Two independent routes to the mass matrix are kept on purpose:

* :func:`kinetic_energy` is the definition (eq 19 summed over the bodies), computed from
  body velocities obtained by differentiating the forward kinematics; its Hessian in the
  velocities is :func:`mass_matrix_autodiff`.
* :func:`mass_matrix` assembles the paper's blocks A, B, D, E, F, N (eq 9-13, 21, 23) in the
  velocities ``[v_s, omega_s, theta_dot]`` and maps them to ``q_dot`` with ``P^T M P``.
  This is the fast route used in the integrators.

Coriolis/centrifugal terms come from the Lagrange equations by autodiff of the block mass
matrix: ``C(q, q_dot) q_dot = (d(M q_dot)/dq) q_dot - dT/dq`` (spec §1; eq 24 as printed
lacks ``q_dot_k``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ffjax import kinematics as kin
from ffjax.linalg import cholesky_solve, mm, mv, tmm
from ffjax.system import System

Array = jax.Array


def world_inertias(system: System, fr: kin.Frames) -> tuple[Array, Array]:
    """Inertia tensors about the CoMs in the inertial frame: satellite (3, 3), links (n, 3, 3)."""
    inertia_s = mm(mm(fr.base_rotation, system.base_inertia), fr.base_rotation.T)
    inertia_l = mm(mm(fr.link_rotations, system.link_inertias), jnp.swapaxes(fr.link_rotations, 1, 2))
    return inertia_s, inertia_l


def mass_matrix_blocks(system: System, fr: kin.Frames) -> dict[str, Array]:
    """The paper's blocks in the velocities ``[v_s, omega_s, theta_dot]`` (eq 9-13, 21).

    With ``rho_i = r_ci - r_s`` (link CoM relative to the satellite CoM) and inertias in the
    inertial frame ``I_i = R_i I_i^body R_i^T``:

    * ``A = m_tot I``                                   (eq 9)
    * ``B = -sum_i m_i skew(rho_i)``                     (eq 10 prints ``m_tot skew(r_s - r_q)``;
      from T it is ``m_tot skew(r_s - r_g)`` with r_g the system CoM, which is this)
    * ``D = sum_i m_i J_Ti``                             (eq 11)
    * ``E = I_s + sum_i (I_i + m_i skew(rho_i)^T skew(rho_i))``   (eq 12, r_i read as the CoM)
    * ``F = sum_i (I_i J_Ri + m_i skew(rho_i) J_Ti)``    (eq 13)
    * ``N = sum_i (J_Ri^T I_i J_Ri + m_i J_Ti^T J_Ti)``  (eq 21)
    """
    jt, jr = kin.link_jacobians(fr)  # (n, 3, n_joints)
    r_s = fr.base_position
    m = system.link_masses
    m_tot = system.base_mass + jnp.sum(m)
    inertia_s, inertia_l = world_inertias(system, fr)
    rho = fr.link_coms - r_s[None, :]
    sk = jax.vmap(kin.skew)(rho)  # (n, 3, 3)
    msk = m[:, None, None] * sk
    mjt = m[:, None, None] * jt
    a = m_tot * jnp.eye(3)
    b = -jnp.sum(msk, axis=0)
    d = jnp.sum(mjt, axis=0)
    e = inertia_s + jnp.sum(inertia_l + tmm(sk, msk), axis=0)
    ijr = mm(inertia_l, jr)
    f = jnp.sum(ijr + mm(sk, mjt), axis=0)
    nn = jnp.sum(tmm(jr, ijr) + tmm(jt, mjt), axis=0)
    return dict(A=a, B=b, D=d, E=e, F=f, N=nn)


def paper_mass_matrix(system: System, q: Array) -> Array:
    """Eq 23: the (6 + n) mass matrix in the velocities ``[v_s, omega_s, theta_dot]``."""
    blk = mass_matrix_blocks(system, kin.frames(system, q))
    top = jnp.concatenate([blk["A"], blk["B"], blk["D"]], axis=1)
    mid = jnp.concatenate([blk["B"].T, blk["E"], blk["F"]], axis=1)
    bot = jnp.concatenate([blk["D"].T, blk["F"].T, blk["N"]], axis=1)
    return jnp.concatenate([top, mid, bot], axis=0)


def mass_matrix(system: System, q: Array) -> Array:
    """``M(q)`` (n_q, n_q) in ``q_dot`` coordinates: ``P^T M_paper P`` (spec §1)."""
    p = kin.velocity_map(system, q)
    return tmm(p, mm(paper_mass_matrix(system, q), p))


def body_velocities(system: System, q: Array, qd: Array) -> tuple[kin.Frames, Array, Array, Array]:
    """Frames plus the satellite angular velocity, link CoM velocities and link angular
    velocities (inertial frame), all from differentiating the forward kinematics."""
    fr, dfr = jax.jvp(lambda qq: kin.frames(system, qq), (q,), (qd,))

    def vee(rdot, rot):
        w = rdot @ rot.T
        return jnp.stack([w[2, 1], w[0, 2], w[1, 0]])

    w_s = vee(dfr.base_rotation, fr.base_rotation)
    w_l = jax.vmap(vee)(dfr.link_rotations, fr.link_rotations)
    return fr, dfr, w_s, w_l


def kinetic_energy(system: System, q: Array, qd: Array) -> Array:
    """Eq 19, as the sum over the bodies of ``m v^2 / 2 + w^T I w / 2`` (the definition)."""
    fr, dfr, w_s, w_l = body_velocities(system, q, qd)
    inertia_s, inertia_l = world_inertias(system, fr)
    t = 0.5 * system.base_mass * jnp.dot(dfr.base_position, dfr.base_position)
    t = t + 0.5 * w_s @ inertia_s @ w_s
    t = t + 0.5 * jnp.sum(system.link_masses * jnp.sum(dfr.link_coms**2, axis=-1))
    t = t + 0.5 * jnp.einsum("ia,iab,ib->", w_l, inertia_l, w_l)
    return t


def mass_matrix_autodiff(system: System, q: Array) -> Array:
    """``M(q)`` as the Hessian of the kinetic energy in the velocities (independent route)."""
    return jax.hessian(lambda qd: kinetic_energy(system, q, qd))(jnp.zeros_like(q))


def bias_forces(system: System, q: Array, qd: Array) -> Array:
    """``C(q, q_dot) q_dot = d/dt(dT/dq_dot)|_{q_ddot=0} - dT/dq`` by autodiff of the kinetic
    energy (eq 18; eq 24 as printed lacks ``q_dot_k``, spec §1).

    ``d/dt(dT/dq_dot)`` at zero acceleration is the directional derivative of
    ``dT/dq_dot`` along ``q_dot``; that equals ``(d(M q_dot)/dq) q_dot``.  Differentiating T
    (from the body velocities) measured about 2x faster than differentiating the block
    mass matrix; :func:`bias_forces_from_mass_matrix` is kept as the cross-check."""
    dt_dqd = lambda qq: jax.grad(kinetic_energy, argnums=2)(system, qq, qd)  # noqa: E731
    return jax.jvp(dt_dqd, (q,), (qd,))[1] - jax.grad(kinetic_energy, argnums=1)(system, q, qd)


def bias_forces_from_mass_matrix(system: System, q: Array, qd: Array) -> Array:
    """``C q_dot = (d(M q_dot)/dq) q_dot - dT/dq`` with the block mass matrix (eq 23)."""
    mdot_qd = jax.jvp(lambda qq: mv(mass_matrix(system, qq), qd), (q,), (qd,))[1]
    dt_dq = jax.grad(lambda qq: 0.5 * jnp.dot(qd, mv(mass_matrix(system, qq), qd)))(q)
    return mdot_qd - dt_dq


def coriolis_matrix(system: System, q: Array, qd: Array) -> Array:
    """Christoffel-form ``C`` with ``C q_dot = bias_forces`` and ``dM/dt - 2C`` skew."""
    dm = jax.jacfwd(lambda qq: mass_matrix(system, qq))(q)  # dm[i, j, k] = dM_ij / dq_k
    # Gamma_ijk = (dM_ij/dq_k + dM_ik/dq_j - dM_jk/dq_i) / 2
    gamma = 0.5 * (dm + jnp.swapaxes(dm, 1, 2) - jnp.transpose(dm, (2, 0, 1)))
    return jnp.einsum("ijk,k->ij", gamma, qd)


def generalized_forces(system: System, q: Array, u: Array, base_force: Array | None = None, base_torque: Array | None = None) -> Array:
    """``Q`` in ``q_dot`` coordinates for joint torques ``u`` (n,) and an optional satellite
    force ``F_s`` and torque ``H_s`` (3-vectors, inertial frame, torque about the satellite
    CoM; eq 20): ``Q = P^T [F_s; H_s; u]`` (virtual work)."""
    f = jnp.zeros(3) if base_force is None else base_force
    h = jnp.zeros(3) if base_torque is None else base_torque
    return jnp.sum(kin.velocity_map(system, q) * jnp.concatenate([f, h, u])[:, None], axis=0)


def forward_dynamics(system: System, q: Array, qd: Array, u: Array, base_force: Array | None = None, base_torque: Array | None = None) -> Array:
    """Eq 26: ``q_ddot = M^{-1} (Q - C q_dot)``."""
    rhs = generalized_forces(system, q, u, base_force, base_torque) - bias_forces(system, q, qd)
    return cholesky_solve(mass_matrix(system, q), rhs)


def inverse_dynamics(system: System, q: Array, qd: Array, qdd: Array) -> Array:
    """Eq 22: generalized forces ``Q = M q_ddot + C q_dot`` (n_q,).  The last n entries are
    the joint torques; the base entries are the wrench the satellite would need."""
    return mv(mass_matrix(system, q), qdd) + bias_forces(system, q, qd)


def momentum(system: System, q: Array, qd: Array) -> tuple[Array, Array]:
    """System linear momentum ``P`` and angular momentum about the inertial origin ``L``
    (3-vectors), summed over the bodies from their velocities (eq 5-6)."""
    fr, dfr, w_s, w_l = body_velocities(system, q, qd)
    inertia_s, inertia_l = world_inertias(system, fr)
    m = system.link_masses
    p_s = system.base_mass * dfr.base_position
    p_l = m[:, None] * dfr.link_coms
    lin = p_s + jnp.sum(p_l, axis=0)
    ang = jnp.cross(fr.base_position, p_s) + inertia_s @ w_s
    ang = ang + jnp.sum(jnp.cross(fr.link_coms, p_l), axis=0) + jnp.einsum("iab,ib->a", inertia_l, w_l)
    return lin, ang
