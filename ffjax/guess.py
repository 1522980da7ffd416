"""Initial guesses for the shooting unknowns ``z = [lam(t0), nu]`` from a trajectory.

The linear-adjoint guess: along a given trajectory ``(x(t), u(t))`` (the straight-line
reference, or any near-optimal motion) the costate equation with ``x`` and ``u`` frozen is
affine in ``lam``, ``lam_dot = -A(t)^T lam - dL/dx`` with ``A = dg/dx``.  Integrating it
backward from the transversality condition ``lam(tf) = (d psi/dx)^T nu`` gives
``lam(t) = Phi(t) nu + phi(t)``: it satisfies the costate equations and transversality for
every ``nu``.  ``nu`` is then fitted by least squares so that the control ``u*(x, lam)`` of
``dH/du = 0`` reproduces the trajectory's torques; ``lam(t0) = Phi(0) nu + phi(0)``.
(A guess that only matches the torques, ignoring the costate equations, fails.)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ffjax import ocp
from ffjax.linalg import lstsq_tall
from ffjax.scalarize import fold

Array = jax.Array


def _linearization(problem: ocp.Problem, x: Array, u: Array, t) -> tuple[Array, Array]:
    """``A = dg/dx`` and ``dL/dx`` at one sample."""
    a = jax.jacfwd(lambda xx: ocp.dynamics(problem, xx, u, t))(x)
    return a, jax.grad(lambda xx: problem.cost(xx, u, t, problem.system))(x)


def _control_and_gain(problem: ocp.Problem, x: Array, lam: Array, t) -> tuple[Array, Array]:
    """``u*(x, lam)`` and ``du*/dlam`` at one sample."""
    u_of = lambda ll: ocp.optimal_control(problem, x, ll, t)  # noqa: E731
    return u_of(lam), jax.jacfwd(u_of)(lam)


def linear_adjoint_guess(problem: ocp.Problem, t: Array, x: Array, u: Array) -> Array:
    """``z0 = [lam(t0), nu]`` from trajectory samples ``t`` (K,), ``x`` (K, 2 n_q), ``u`` (K, n).

    Samples must be sorted in time; repeated times (a torque jump) are allowed.  The
    backward integration is Heun's method on the sample grid."""
    lam, nu = linear_adjoint_costates(problem, t, x, u)
    return jnp.concatenate([lam[0], nu])


def linear_adjoint_costates(problem: ocp.Problem, t: Array, x: Array, u: Array) -> tuple[Array, Array]:
    """The linear-adjoint costates at every sample (K, 2 n_q) and the fitted ``nu``: the
    guess of multiple shooting (:func:`ffjax.multiple_shooting.node_guess`)."""
    bare = ocp.lane_free(problem)  # scalarized with the system folded in, when concrete
    jac_g, dl_dx = jax.vmap(fold(_linearization, bare))(x, u, t)
    # Columns: nu_1..nu_p (homogeneous) and one affine column with forcing -dL/dx.
    psi_x = jax.jacfwd(lambda a: ocp.terminal_function(problem, a))(x[-1])  # (p, nx)
    phi_f = jnp.concatenate([psi_x.T, jnp.zeros((problem.n_state, 1))], axis=1)
    forcing = jnp.concatenate([jnp.zeros(dl_dx.shape + (problem.n_terminal,)), dl_dx[..., None]], axis=-1)

    def slope(k, phi):
        return -(jac_g[k].T @ phi) - forcing[k]

    def back(phi, k):
        h = t[k + 1] - t[k]
        s1 = slope(k + 1, phi)
        pred = phi - h * s1
        phi_k = phi - 0.5 * h * (s1 + slope(k, pred))
        return phi_k, phi_k

    _, phis = jax.lax.scan(back, phi_f, jnp.arange(t.shape[0] - 2, -1, -1))
    phis = jnp.concatenate([phis[::-1], phi_f[None]], axis=0)  # (K, nx, p + 1)

    control_and_gain = fold(_control_and_gain, bare)

    def control_affine(xx, phi, tt):
        u_c, g = control_and_gain(xx, phi[:, -1], tt)
        return g @ phi[:, :-1], u_c

    gk, uc = jax.vmap(control_affine)(x, phis, t)  # (K, n, p), (K, n)
    dt = jnp.diff(t)
    w = jnp.concatenate([dt, jnp.zeros(1)]) + jnp.concatenate([jnp.zeros(1), dt])
    sw = jnp.sqrt(0.5 * w)[:, None]
    a = (sw[:, :, None] * gk).reshape(-1, problem.n_terminal)
    b = (sw * (u - uc)).reshape(-1)
    nu = lstsq_tall(a, b)  # not jnp.linalg.lstsq: its SVD allocates an (m, m) U on a GPU
    return phis[:, :, :-1] @ nu + phis[:, :, -1], nu
