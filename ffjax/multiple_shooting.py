"""Multiple shooting for the PMP boundary value problem: the robust mode for sensitive extremals.

Single shooting integrates the state-costate system (eq 31) over the whole of ``[0, tf]``
from ``[x0, lam(t0)]``; where the extremal is unstable in both directions (lemur4: the
fast opposite theta1/theta3 swing of spec §6) a small error in ``lam(t0)`` grows by many
orders of magnitude before ``tf`` and Newton's model is useless far from the root.
Multiple shooting cuts ``[0, tf]`` at ``K`` uniform nodes ``t_k`` and makes the state and
costate at every inner node unknowns:

    Z = [lam_0, y_1, ..., y_{K-1}, nu]          y_k = [x(t_k), lam(t_k)]  (2 n_x each)

    R(Z) = [phi_0(y_0) - y_1, ..., phi_{K-2}(y_{K-2}) - y_{K-1},
            psi(x_K), lam_K - (d psi/dx)^T nu]   with y_0 = [x0, lam_0], y_K = phi_{K-1}(y_{K-1})

where ``phi_k`` is the RK4 flow of eq 31 over segment ``k`` (``steps / K`` steps, so the
discretization is the single-shooting one and a solution of either is one of the other).
The square system has ``(K - 1) 2 n_x + n_x + n_psi`` unknowns.  Its Jacobian is block
bidiagonal: the ``K`` segment sensitivities ``d phi_k / d y_k`` come from one vmapped
integration of ``K (2 n_x + 1)`` short lanes (forward differences, as single shooting),
``K (4 n_x + 1)`` (central differences) or forward-mode autodiff, and are assembled
densely (a few hundred to 1,600 unknowns), and the root
finder is the same Levenberg-Marquardt as single shooting
(:func:`ffjax.shooting.levenberg_marquardt`).  The boundary and transversality
conditions are those of ``ocp`` (autodiff), unchanged.

The guess is a sampled trajectory of states and costates (:func:`node_guess`), e.g. a
direct transcription's states and NLP multipliers (spec §6), or a neighbouring extremal.

Nodes are uniform, or graded by ``fractions`` (:func:`equidistributed_fractions` of the
flow's growth rate, :func:`segment_growth_rates`), with ``steps / K`` RK4 steps on every
segment, so short segments also get short steps.  On lemur4 the flow grows perturbations
by up to 1.9e5 over a uniform 0.2 s segment in the swing; graded nodes took multiple
shooting from a 5.7e-6 stall (uniform, 200 steps) to 2.3e-8 (40 graded segments, 400
steps) with the forward-difference Jacobian, whose truncation error along the strongly
curved directions sets that floor; the exact forward-mode Jacobian
(``LevenbergMarquardt(difference_jacobian=False)``) then converged it (7.8e-10; README).
Central differences (``central_differences``) remove that floor at twice the lanes: on the
same problem their Jacobian's relative error was 1.8e-8 against 1.3e-5 forward
(:data:`ffjax.shooting.CENTRAL_STEP`), and their Newton step did what the exact one did.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ffjax import ocp
from ffjax.integrate import rk4
from ffjax.shooting import (LevenbergMarquardt, RootResult, check_difference_mode, difference_jacobian, jacobian_mode,
                            levenberg_marquardt, terminal_residual, value_and_jacobian)

Array = jax.Array

__all__ = ["node_times", "equidistributed_fractions", "segment_growth_rates", "graded_fractions", "node_guess", "unknowns_to_nodes",
           "multiple_shooting_residual", "residual_and_jacobian", "solve_multiple_shooting", "single_shooting_unknowns"]


def _check_segments(steps: int, segments: int) -> int:
    if not (isinstance(segments, int) and segments >= 1):
        raise ValueError(f"segments must be an integer >= 1, got {segments!r}")
    if steps % segments:
        raise ValueError(f"steps ({steps}) must be a multiple of segments ({segments}): the RK4 grid is shared")
    return steps // segments


def node_times(problem: ocp.Problem, segments: int, fractions: Array | None = None) -> Array:
    """``t_0 = 0 < ... < t_K = tf`` (K + 1,): uniform, or ``fractions * tf`` for a graded grid
    (``fractions`` (K + 1,) increasing from 0 to 1, e.g. :func:`equidistributed_fractions`)."""
    if fractions is None:
        return jnp.linspace(0.0, problem.duration, segments + 1)
    if jnp.shape(fractions) != (segments + 1,):
        raise ValueError(f"fractions must have shape ({segments + 1},) for {segments} segments, got {jnp.shape(fractions)}")
    return jnp.asarray(fractions) * problem.duration


def equidistributed_fractions(t: Array, density: Array, segments: int) -> Array:
    """Node fractions (K + 1,) with equal integrals of ``density`` (> 0, sampled at the
    increasing times ``t`` from 0 to tf, linear in between) on every segment.

    With the density the local growth rate of the state-costate flow
    (:func:`segment_growth_rates`), every segment's sensitivity grows by about the same
    factor: short segments where the extremal is unstable (lemur4's theta1/theta3 swing),
    long ones elsewhere."""
    t = jnp.asarray(t)
    cum = jnp.concatenate([jnp.zeros(1, t.dtype), jnp.cumsum(0.5 * (density[1:] + density[:-1]) * jnp.diff(t))])
    tk = jnp.interp(jnp.linspace(0.0, cum[-1], segments + 1), cum, t)
    return ((tk - t[0]) / (t[-1] - t[0])).at[0].set(0.0).at[-1].set(1.0)


def unknowns_to_nodes(problem: ocp.Problem, z: Array, segments: int) -> tuple[Array, Array]:
    """``(y_0..y_{K-1}`` (K, 2 n_x), ``nu``) from the unknowns ``Z``."""
    nx = problem.n_state
    ny = 2 * nx
    y0 = jnp.concatenate([problem.x0, z[:nx]])
    inner = z[nx : nx + (segments - 1) * ny].reshape(segments - 1, ny)
    return jnp.concatenate([y0[None], inner]), z[nx + (segments - 1) * ny :]


def node_guess(problem: ocp.Problem, t: Array, x: Array, lam: Array, nu: Array, segments: int,
               fractions: Array | None = None) -> Array:
    """Unknowns ``Z`` from samples of a trajectory: states ``x`` (S, n_x) and costates ``lam``
    (S, n_x) at the sorted times ``t`` (S,), linearly interpolated to the nodes."""
    tn = node_times(problem, segments, fractions)[:-1]
    interp = jax.vmap(lambda col: jnp.interp(tn, t, col), in_axes=1, out_axes=1)
    y = jnp.concatenate([interp(x), interp(lam)], axis=1)
    return jnp.concatenate([y[0, problem.n_state :], y[1:].ravel(), nu])


def _segment_flow(problem: ocp.Problem, segments: int, steps: int, fractions: Array | None):
    """``(flow(y, k) = phi_k(y)``, the segment index array): RK4 of eq 31 over segment k."""
    tn = node_times(problem, segments, fractions)
    rhs = ocp.extremal_rhs_function(problem)
    return (lambda y, k: rk4(rhs, y, tn[k], tn[k + 1], steps // segments)), jnp.arange(segments)


def _flows_and_sensitivities(problem: ocp.Problem, y_nodes: Array, segments: int, steps: int, difference: bool | str,
                             fractions: Array | None = None):
    """``phi_k(y_k)`` (K, 2 n_x) and ``d phi_k / d y_k`` (K, 2 n_x, 2 n_x)."""
    central = check_difference_mode(difference)
    flow, ks = _segment_flow(problem, segments, steps, fractions)
    if not difference:
        return jax.vmap(lambda y, k: value_and_jacobian(lambda yy: flow(yy, k), y))(y_nodes, ks)
    return jax.vmap(lambda y, k: difference_jacobian(lambda yy: flow(yy, k), y, central))(y_nodes, ks)


def multiple_shooting_residual(problem: ocp.Problem, z: Array, segments: int, steps: int,
                               fractions: Array | None = None) -> Array:
    """``R(Z)``: continuity at the inner nodes, then psi and transversality at ``tf``."""
    y_nodes, nu = unknowns_to_nodes(problem, z, segments)
    flow, ks = _segment_flow(problem, segments, steps, fractions)
    phi = jax.vmap(flow)(y_nodes, ks)
    return jnp.concatenate([(phi[:-1] - y_nodes[1:]).ravel(), terminal_residual(problem, phi[-1], nu)])


def residual_and_jacobian(problem: ocp.Problem, z: Array, segments: int, steps: int, difference: bool | str = True,
                          fractions: Array | None = None):
    """``R(Z)`` and its dense Jacobian assembled from the segment sensitivities
    (``difference``: False forward-mode autodiff, True forward or ``"central"`` central
    differences, :func:`ffjax.shooting.difference_jacobian`)."""
    nx = problem.n_state
    ny = 2 * nx
    y_nodes, nu = unknowns_to_nodes(problem, z, segments)
    phi, sens = _flows_and_sensitivities(problem, y_nodes, segments, steps, difference, fractions)
    n_nu = nu.shape[0]
    term, dterm = value_and_jacobian(lambda a: terminal_residual(problem, a[:ny], a[ny:]), jnp.concatenate([phi[-1], nu]))
    dterm_dy, dterm_dnu = dterm[:, :ny], dterm[:, ny:]
    rows = (segments - 1) * ny + term.shape[0]
    # Columns over the extended unknowns [y_0 .. y_{K-1}, nu]; the fixed x0 columns are dropped below.
    jac = jnp.zeros((rows, segments * ny + n_nu), z.dtype)
    eye = jnp.eye(ny, dtype=z.dtype)
    for k in range(segments - 1):
        jac = jac.at[k * ny : (k + 1) * ny, k * ny : (k + 1) * ny].set(sens[k])
        jac = jac.at[k * ny : (k + 1) * ny, (k + 1) * ny : (k + 2) * ny].set(-eye)
    r0 = (segments - 1) * ny
    jac = jac.at[r0:, (segments - 1) * ny : segments * ny].set(dterm_dy @ sens[-1])
    jac = jac.at[r0:, segments * ny :].set(dterm_dnu)
    r = jnp.concatenate([(phi[:-1] - y_nodes[1:]).ravel(), term])
    return r, jac[:, nx:]


def solve_multiple_shooting(problem: ocp.Problem, z0: Array, segments: int, steps: int,
                            solver: LevenbergMarquardt = LevenbergMarquardt(initial_damping=1e-6, line_search=False),
                            fractions: Array | None = None) -> RootResult:
    """Multiple shooting on ``segments`` segments of ``steps / segments`` RK4 steps each
    (uniform nodes, or the graded ``fractions``), from the unknowns ``z0``
    (:func:`node_guess`).  The root's ``residual`` is the max over continuity, terminal and
    transversality conditions."""
    _check_segments(steps, segments)
    return levenberg_marquardt(lambda z: multiple_shooting_residual(problem, z, segments, steps, fractions), z0, solver,
                               lambda z: residual_and_jacobian(problem, z, segments, steps, jacobian_mode(solver),
                                                               fractions))


def segment_growth_rates(problem: ocp.Problem, z: Array, segments: int, steps: int,
                         fractions: Array | None = None) -> tuple[Array, Array]:
    """``(t_mid (K,), log(sigma_max(d phi_k / d y_k)) / h_k (K,))``: how fast the
    state-costate flow amplifies perturbations on each segment (per second), the density
    for :func:`equidistributed_fractions`."""
    y_nodes, _ = unknowns_to_nodes(problem, z, segments)
    _, sens = _flows_and_sensitivities(problem, y_nodes, segments, steps, True, fractions)
    tn = node_times(problem, segments, fractions)
    growth = jnp.log(jnp.linalg.svd(sens, compute_uv=False)[:, 0])
    return 0.5 * (tn[1:] + tn[:-1]), growth / jnp.diff(tn)


def graded_fractions(problem: ocp.Problem, z: Array, segments: int, steps: int) -> Array:
    """Node fractions equidistributing the growth rates measured at the unknowns ``z`` on
    ``segments`` uniform nodes (:func:`segment_growth_rates`, held constant from ``t = 0`` to
    the first midpoint and from the last midpoint to ``tf``).  One segment has no inner
    node: ``[0, 1]`` without measuring the flow (planar2's collocation stage: single
    shooting, :func:`ffjax.collocation_stage.default_stage`)."""
    if segments == 1:
        return jnp.asarray([0.0, 1.0], dtype=jnp.result_type(z))
    tm, rate = segment_growth_rates(problem, z, segments, steps)
    grid = jnp.concatenate([jnp.zeros(1, tm.dtype), tm, jnp.reshape(problem.duration, (1,)).astype(tm.dtype)])
    return equidistributed_fractions(grid, jnp.concatenate([rate[:1], rate, rate[-1:]]), segments)


def single_shooting_unknowns(problem: ocp.Problem, z: Array, segments: int) -> Array:
    """``[lam(t0), nu]`` of a multiple-shooting solution (the argument of single shooting)."""
    _, nu = unknowns_to_nodes(problem, z, segments)
    return jnp.concatenate([z[: problem.n_state], nu])
