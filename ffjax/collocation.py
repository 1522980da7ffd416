"""Hermite-Simpson direct collocation of the optimal control problem, solved by SQP in JAX:
the guess for multiple shooting where the straight line's costate guess fails (spec §6).

Transcription (compressed Hermite-Simpson on ``N`` uniform intervals of length ``h``):
states ``x_k`` and torques ``u_k`` at the nodes, torques ``um_k`` at the interval midpoints;
the midpoint state is ``xm_k = (x_k + x_{k+1}) / 2 + h/8 (f_k - f_{k+1})`` with
``f = ocp.dynamics`` (the same dynamics, wrench and cost as the shooting), and

    min  sum_k h/6 (L(x_k, u_k) + 4 L(xm_k, um_k) + L(x_{k+1}, u_{k+1}))
    s.t. x_{k+1} - x_k - h/6 (f_k + 4 f(xm_k, um_k) + f_{k+1}) = 0   (defects, k < N)
         psi(x_N) = 0                                               (``ocp.terminal_function``)

with ``x_0 = x0`` fixed.  Unknowns are ordered node by node, ``[x_0, u_0, um_0, x_1, ...]``
(``x_0`` dropped), so interval ``k`` touches one contiguous slice of ``2 n_x + 3 n_u``
unknowns and the constraint Jacobian and the Lagrangian's Hessian are assembled from
per-interval blocks computed for all intervals at once (``vmap``: Jacobians by forward-mode
autodiff, Hessians by central differences of the Lagrangian's
gradient, ``HESSIAN_STEP``; :func:`_derivatives`, called once an iteration).

Solver: full-space SQP, Newton on the KKT system with the Hessian of the Lagrangian, with
exact inertia control: the smallest eigenvalue of the reduced Hessian (on the null space
of the constraint Jacobian, by eliminating the node states: :func:`_null_space`) decides
the multiple of the identity added to ``W``, so every step's tangential part is a descent
direction and the iteration is repelled from saddle points; steps are globalized by
IPOPT's filter line search (equality constraints), with a second-order correction at the
full step (against the Maratos effect) and a feasibility restoration (minimum-norm
Gauss-Newton steps on the constraints) where the search fails.  The result carries the
second-order conditions at its point (``CollocationResult.curvature``: positive at a
strict local minimum).  History on the lemur4 paper case from the straight line: an
inertia-free curvature test (on the step alone) converged in 6 iterations to a saddle of
cost 0.3164 (three negative reduced eigenvalues, the lowest -0.40 relative); exact inertia
control without restoration went to cost 0.1404 in 21 iterations, then its line search
failed at a violation of 1.5.  The KKT system is solved in the null-space basis of the
inertia control (``kkt_step``: Cholesky factors of ``A A^T`` and of the reduced Hessian,
refined once), the Hessian assembled from blocks of single dynamics evaluations
(:func:`_lagrangian_hessian`); lemur4, 100 intervals: 2,804 unknowns, 2,006
constraints, the paper-like minimum from the straight line (cost 0.131795, the same point
as CasADi + IPOPT's) in 104 iterations, 529 s on the 2-core CPU beside another job with
the dense LU of the KKT matrix and the Hessian by differences of whole intervals before.

Costates for shooting (spec §6, the same convention as ``benchmarks/casadi_collocation.py``
with IPOPT): with the Lagrangian ``J + mu^T c``, ``lam(t0) = d(J + mu^T c)/d x_0``,
``nu`` = the multipliers of psi, and on interval ``k`` the costate at its midpoint is
``-mu_k`` (the discrete adjoint; first order in ``h``).  :func:`trajectory_samples` gives
states and costates at the nodes and midpoints for :func:`ffjax.multiple_shooting.node_guess`.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.linalg import cho_factor, cho_solve

from ffjax import ocp
from ffjax.direct import DIRECT_RESULTS
from ffjax.scalarize import fold
from ffjax.shooting import value_and_jacobian

Array = jax.Array

__all__ = ["Collocation", "COLLOCATION_RESULTS", "CollocationResult", "pack", "unpack", "guess_from_samples",
           "constraints", "objective", "reduced_hessian", "solve_collocation", "trajectory_samples"]


# Result codes of :func:`solve_collocation` (``int`` inside jit): the NLP codes of the
# direct shooting method (successful, max_steps_reached, nonfinite, line_search_failed).
COLLOCATION_RESULTS = DIRECT_RESULTS


@dataclasses.dataclass(frozen=True)
class Collocation:
    """Options (all static).  ``intervals``: uniform mesh intervals on ``[0, tf]``.
    ``tol``: max ``|c|`` (defects in the state's units, psi in m and m/s);
    ``stationarity_tol``: max ``|grad J + A^T mu|`` relative to the larger of
    ``max |grad J|`` and ``max |A^T mu|``."""

    intervals: int = 100
    max_iterations: int = 200
    tol: float = 1e-10
    stationarity_tol: float = 1e-8
    max_backtracks: int = 40
    curvature: float = 1e-8  # kappa: the least curvature of the reduced Hessian, relative to max |diag W|
    filter_size: int = 64  # the last this many filter entries are kept
    verbose: bool = False  # print one line per SQP iteration (``jax.debug.print``)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class CollocationResult:
    w: Array  # the unknowns (``pack``)
    mu: Array  # multipliers of the defects (N, n_x)
    nu: Array  # multipliers of psi
    lam0: Array  # costate at t0
    cost: Array
    max_violation: Array  # max |c|
    stationarity: Array  # relative, as ``Collocation.stationarity_tol``
    iterations: Array
    result: Array  # COLLOCATION_RESULTS
    # Second-order conditions at ``w`` (:func:`reduced_hessian`): the smallest eigenvalue of
    # the Lagrangian's Hessian on the null space of the constraint Jacobian, relative to the
    # largest in magnitude (positive at a strict local minimum; negative at a saddle, a KKT
    # point that is no minimum), and its unit eigenvector, a feasible direction (to first
    # order) of negative curvature there.
    curvature: Array
    curvature_direction: Array


def _sizes(problem: ocp.Problem, intervals: int) -> tuple[int, int, int, int]:
    nx, nu = problem.n_state, problem.system.n_joints
    block = nx + 2 * nu
    return nx, nu, block, intervals * block + nx + nu  # the last: length with x_0


def pack(problem: ocp.Problem, x: Array, u: Array, um: Array) -> Array:
    """Unknowns from node states (N+1, n_x), node torques (N+1, n_u), midpoint torques (N, n_u)."""
    nx = problem.n_state
    body = jnp.concatenate([x[:-1], u[:-1], um], axis=1).ravel()
    return jnp.concatenate([body, x[-1], u[-1]])[nx:]


def _extended(problem: ocp.Problem, w: Array) -> Array:
    return jnp.concatenate([problem.x0.astype(w.dtype), w])


def unpack(problem: ocp.Problem, w: Array, intervals: int) -> tuple[Array, Array, Array]:
    """``(x (N+1, n_x), u (N+1, n_u), um (N, n_u))``; ``x[0]`` is ``problem.x0``."""
    nx, nu, block, _ = _sizes(problem, intervals)
    ext = _extended(problem, w)
    body = ext[: intervals * block].reshape(intervals, block)
    tail = ext[intervals * block :]
    x = jnp.concatenate([body[:, :nx], tail[None, :nx]])
    u = jnp.concatenate([body[:, nx : nx + nu], tail[None, nx:]])
    return x, u, body[:, nx + nu :]


def guess_from_samples(problem: ocp.Problem, intervals: int, t: Array, x: Array, u: Array) -> Array:
    """Unknowns from trajectory samples (sorted ``t`` (S,), repeated times allowed; ``x``
    (S, n_x), ``u`` (S, n_u)), linearly interpolated to the nodes and midpoints."""
    tn = jnp.linspace(0.0, problem.duration, intervals + 1)
    tm = 0.5 * (tn[1:] + tn[:-1])
    interp = jax.vmap(lambda tt, col: jnp.interp(tt, t, col), in_axes=(None, 1), out_axes=1)
    return pack(problem, interp(tn, x), interp(tn, u), interp(tm, u))


def _interval(problem: ocp.Problem, h, t, v: Array) -> tuple[Array, Array]:
    """``(defect (n_x,), cost)`` of the interval starting at ``t`` from its slice
    ``v = [x_k, u_k, um_k, x_{k+1}, u_{k+1}]``."""
    nx, nu = problem.n_state, problem.system.n_joints
    xk, uk, umk = v[:nx], v[nx : nx + nu], v[nx + nu : nx + 2 * nu]
    xk1, uk1 = v[nx + 2 * nu : 2 * nx + 2 * nu], v[2 * nx + 2 * nu :]
    sys = problem.system
    fk, fk1 = ocp.dynamics(problem, xk, uk, t), ocp.dynamics(problem, xk1, uk1, t + h)
    xm = 0.5 * (xk + xk1) + h / 8 * (fk - fk1)
    fm = ocp.dynamics(problem, xm, umk, t + h / 2)
    defect = xk1 - xk - h / 6 * (fk + 4 * fm + fk1)
    cost = h / 6 * (problem.cost(xk, uk, t, sys) + 4 * problem.cost(xm, umk, t + h / 2, sys)
                    + problem.cost(xk1, uk1, t + h, sys))
    return defect, cost


def _slices(problem: ocp.Problem, intervals: int) -> Array:
    """Index of interval k's slice in the extended unknowns (N, 2 n_x + 3 n_u)."""
    nx, nu, block, _ = _sizes(problem, intervals)
    return jnp.arange(intervals)[:, None] * block + jnp.arange(2 * nx + 3 * nu)[None, :]


def _mesh(problem: ocp.Problem, intervals: int) -> tuple[Array, Array]:
    h = problem.duration / intervals
    return h, jnp.arange(intervals) * h


def _intervals(problem: ocp.Problem, w: Array, intervals: int) -> tuple[Array, Array]:
    h, t = _mesh(problem, intervals)
    v = _extended(problem, w)[_slices(problem, intervals)]
    return jax.vmap(lambda tk, vk: _interval(problem, h, tk, vk))(t, v)


def _final_state(problem: ocp.Problem, w: Array, intervals: int) -> Array:
    nx, _, block, _ = _sizes(problem, intervals)
    return _extended(problem, w)[intervals * block : intervals * block + nx]


def constraints(problem: ocp.Problem, w: Array, intervals: int) -> Array:
    """``c(w) = [defects (N n_x), psi(x_N)]``."""
    return _objective_and_constraints(problem, w, intervals)[1]


def objective(problem: ocp.Problem, w: Array, intervals: int) -> Array:
    """The Simpson-rule cost ``J(w)``."""
    return _objective_and_constraints(problem, w, intervals)[0]


# Relative step of the central differences of autodiff gradients that give the Hessian's
# blocks (error about 1e-10 relative on planar2).  Exact second derivatives (``jax.hessian``
# of an interval) took 59 s to compile for planar2 (one interval) against 23 s for these
# differences (vmapped over the intervals), 2-core CPU, jax 0.10.2.
HESSIAN_STEP = 6e-6


def _point_values(problem: ocp.Problem, y: Array, t) -> Array:
    """``[f(x, u, t), L(x, u, t)]`` at one point ``y = [x, u]`` (a node or a midpoint)."""
    nx = problem.n_state
    x, u = y[:nx], y[nx:]
    return jnp.concatenate([ocp.dynamics(problem, x, u, t), jnp.reshape(problem.cost(x, u, t, problem.system), (1,))])


def _point_jacobian(problem: ocp.Problem, y: Array, t) -> tuple[Array, Array]:
    """``[f, L]`` at ``y`` and its Jacobian (n_x + 1, n_x + n_u), by forward mode."""
    return value_and_jacobian(lambda yy: _point_values(problem, yy, t), y)


def _point_gradient(problem: ocp.Problem, y: Array, t, covector: Array) -> Array:
    """``grad_y (covector . [f, L])`` at ``y``, by reverse mode."""
    return jax.grad(lambda yy: jnp.dot(covector, _point_values(problem, yy, t)))(y)


def _pointwise(fun, problem: ocp.Problem):
    """``fun(problem, ...)`` as a function of the point's arguments alone, scalarized with
    the system folded in (:func:`ffjax.scalarize.fold`, as the shooting's right-hand side):
    the collocation's derivatives are these point functions, ``vmap``-ed over the nodes and
    midpoints and put together by the chain rule.  On planar2 (25 intervals, 2-core CPU,
    2026-12-21) the SQP's measurement of an iterate (:func:`_derivatives`) took 47 s to
    compile and 61 ms a call with the plain dynamics differentiated per interval (forward
    mode over the interval's 26 unknowns), against 21 s and 6.4 ms this way; in
    ``benchmarks/collocation_bench.py`` beside another job 113 s and 104 ms against 45 s and
    8.4 ms (``results/collocation_bench_planar2_cpu.json``); the whole SQP compiled in 47 s
    instead of 110 s (that one beside another job), and its iterations from the six
    singular straight lines of the 30-pair study took 4.7 s instead of 30.9 s.  lemur4's
    point Jacobian and gradient exceed ``scalarize.MAX_OPERATIONS`` and run as the plain
    functions."""
    return fold(fun, ocp.lane_free(problem))


def _hessian_by_differences(gradient, y: Array) -> tuple[Array, Array]:
    """``(gradient(y), its Jacobian)``: the Hessian of the scalar function whose gradient is
    ``gradient``, its rows as central differences (``HESSIAN_STEP``) of the gradient at
    ``y +- eps_i e_i``, all perturbations and the gradient at ``y`` in one ``vmap``,
    symmetrized."""
    n = y.shape[0]
    eps = HESSIAN_STEP * jnp.maximum(1.0, jnp.abs(y))
    shifts = jnp.concatenate([jnp.diag(eps), -jnp.diag(eps), jnp.zeros((1, n), y.dtype)])
    rows = jax.vmap(lambda e: gradient(y + e))(shifts)
    diff = (rows[:n] - rows[n : 2 * n]) / (2.0 * eps[:, None])
    return rows[2 * n], 0.5 * (diff + diff.T)


def _midpoint_jacobian(problem: ocp.Problem, h, jf: Array, intervals: int) -> Array:
    """``d(xm_k, um_k) / d[x_k, u_k, um_k, x_{k+1}, u_{k+1}]`` (N, n_x + n_u, 2 n_x + 3 n_u)
    from the dynamics' Jacobians ``jf`` (N+1, n_x, n_x + n_u) at the nodes, with
    ``xm = (x_k + x_{k+1}) / 2 + h/8 (f(a) - f(b))``."""
    nx, nu = problem.n_state, problem.system.n_joints
    eye_x = jnp.eye(nx, dtype=jf.dtype)
    d_xm = jnp.concatenate([0.5 * eye_x + h / 8 * jf[:-1, :, :nx], h / 8 * jf[:-1, :, nx:],
                            jnp.zeros((intervals, nx, nu), jf.dtype), 0.5 * eye_x - h / 8 * jf[1:, :, :nx],
                            -h / 8 * jf[1:, :, nx:]], axis=2)
    d_um = jnp.zeros((intervals, nu, 2 * nx + 3 * nu), jf.dtype).at[:, :, nx + nu : nx + 2 * nu].set(jnp.eye(nu))
    return jnp.concatenate([d_xm, d_um], axis=1)


def _collocation_points(problem: ocp.Problem, w: Array, intervals: int) -> tuple[Array, Array, Array]:
    """``(y, [f, L], d[f, L]/dy)`` at the N+1 nodes, then the N midpoints: ``y = [x, u]``
    (2N+1, n_x+n_u), the values (2N+1, n_x+1) and Jacobians (2N+1, n_x+1, n_x+n_u); the
    midpoint states from the Hermite interpolant, ``xm = (x_k + x_{k+1})/2 + h/8 (f_k -
    f_{k+1})``.  All points' Jacobians in one ``vmap`` (one copy in the program)."""
    nx = problem.n_state
    h, t = _mesh(problem, intervals)
    x, u, um = unpack(problem, w, intervals)
    tn = jnp.arange(intervals + 1) * h
    at_nodes = jnp.concatenate([x, u], 1)
    # The midpoints need f at the nodes first: a values-only pass there (a small program)
    # keeps the Jacobian of every point in one vmap instead of two copies in the program.
    f = jax.vmap(_pointwise(_point_values, problem))(at_nodes, tn)[:, :nx]
    xm = 0.5 * (x[:-1] + x[1:]) + h / 8 * (f[:-1] - f[1:])
    y = jnp.concatenate([at_nodes, jnp.concatenate([xm, um], 1)])
    values, jac = jax.vmap(_pointwise(_point_jacobian, problem))(y, jnp.concatenate([tn, t + h / 2]))
    return y, values, jac


def _lagrangian_hessian(problem: ocp.Problem, w: Array, mu: Array, intervals: int, points=None) -> Array:
    """The Hessian of ``J + sum_k mu_k^T defect_k`` over the extended unknowns (with
    ``x_0``; psi's term is not in it), put together from Hessians of single dynamics
    evaluations: one block over ``[x_j, u_j]`` per node, one over interval k's slice per
    interval (its midpoint's, through ``xm``).  ``points``: :func:`_collocation_points`
    at ``w`` where the caller has them.

    Interval k's Lagrangian is ``l_a(a) + l_b(b) + G(xm, um_k) + mu_k^T (x_{k+1} - x_k)``
    with ``a = [x_k, u_k]``, ``b = [x_{k+1}, u_{k+1}]``, ``l = h/6 (L - mu_k^T f)`` at the
    nodes, ``G = 4h/6 (L - mu_k^T f)`` at the midpoint and ``xm = (x_k + x_{k+1})/2
    + h/8 (f(a) - f(b))``.  By the chain rule its Hessian is ``hess l_a + hess l_b
    + J^T hess G J + sum_i c_i hess xm_i`` with ``J = d(xm, um_k)/dv``, ``c = dG/dxm`` and
    ``hess xm_i = h/8 (hess f_i(a) - hess f_i(b))``.  The node terms are linear in their
    covector, so the two intervals at a node add into one Hessian there, of
    ``w_j L + beta_j^T f`` (``w_j`` h/6 per adjacent interval).  Each Hessian is of one
    dynamics evaluation in ``n_x + n_u`` unknowns instead of three in the interval's
    ``2 n_x + 3 n_u``, all of them (nodes and midpoints) in one ``vmap``: at lemur4 study
    pair 0's SQP point (100 intervals, 2-core CPU, 2026-12-18) the whole derivatives call
    took 6.08 s with central differences of the interval Lagrangians' gradients (104 per
    interval) and 2.10 s this way (before :func:`_pointwise`); against the
    forward-over-reverse Hessian (exact, but 389 s to compile) the two err by at most
    7.8e-8 and 1.4e-7 of its largest entry, both at one stiff diagonal entry (a joint angle
    at a swing node); ``benchmarks/collocation_bench.py``."""
    nx, nu, block, n_ext = _sizes(problem, intervals)
    h, t = _mesh(problem, intervals)
    y, _, jac_points = _collocation_points(problem, w, intervals) if points is None else points
    n1 = intervals + 1
    # G = 4h/6 (L - mu_k^T f) at the midpoints, its gradient c = dG/dxm from the Jacobian there.
    cov_m = 4 * h / 6 * jnp.concatenate([-mu, jnp.ones((intervals, 1), w.dtype)], axis=1)
    c = jnp.einsum("ki,kij->kj", cov_m, jac_points[n1:])[:, :nx]
    pad = jnp.zeros((1, nx), w.dtype)
    beta = jnp.concatenate([-h / 6 * mu + h / 8 * c, pad]) + jnp.concatenate([pad, -h / 6 * mu - h / 8 * c])
    weight = h / 6 * jnp.ones(n1, w.dtype).at[1:-1].set(2.0)
    # w_j L + beta_j^T f at the nodes, G at the midpoints.
    covectors = jnp.concatenate([jnp.concatenate([beta, weight[:, None]], axis=1), cov_m])
    gradient = _pointwise(_point_gradient, problem)
    tn = jnp.arange(n1) * h
    blocks = jax.vmap(lambda yy, tt, cv: _hessian_by_differences(lambda v: gradient(v, tt, cv), yy)[1])(
        y, jnp.concatenate([tn, t + h / 2]), covectors)
    jac = _midpoint_jacobian(problem, h, jac_points[:n1, :nx], intervals)
    interval_blocks = jnp.einsum("kia,kij,kjb->kab", jac, blocks[n1:], jac)
    idx = _slices(problem, intervals)
    at_nodes = jnp.arange(n1)[:, None] * block + jnp.arange(nx + nu)[None, :]
    hl = jnp.zeros((n_ext, n_ext), w.dtype).at[idx[:, :, None], idx[:, None, :]].add(interval_blocks)
    return hl.at[at_nodes[:, :, None], at_nodes[:, None, :]].add(blocks[:n1])


def _derivatives(problem: ocp.Problem, w: Array, mu: Array, nu: Array, intervals: int):
    """Cost, its gradient, the constraints, their Jacobian and the Hessian of the Lagrangian
    ``J + sum_k mu_k^T defect_k + nu^T psi``, over the extended unknowns (with ``x_0``),
    assembled densely from blocks computed for all intervals at once.

    Every derivative of the dynamics and the running cost is of one point (a node or a
    midpoint, :func:`_pointwise`, :func:`_collocation_points`): per interval, the Jacobian
    of ``[defect, cost]`` by the chain rule from ``d[f, L]/d[x, u]`` at its two nodes
    (shared with the next interval) and at its midpoint, through ``d(xm, um)/dv``
    (:func:`_midpoint_jacobian`); the Hessian from blocks of single dynamics evaluations
    (:func:`_lagrangian_hessian`).  The SQP measures each iterate by one call, so its
    program holds each derivative once; before, the Jacobian and the Hessian were traced
    twice (the iteration and the final curvature) and the cost and constraints three times
    (the line search): planar2, 20 intervals, 2-core CPU, the collocation stage's lowering
    and compilation took 405 s then and 201 s after.  psi's terms by ``jax.jacfwd`` and
    ``jax.hessian``."""
    nx, n_u, block, n_ext = _sizes(problem, intervals)
    h, _ = _mesh(problem, intervals)
    points = _collocation_points(problem, w, intervals)
    y, values, jac_points = points
    n1 = intervals + 1
    x, nodes, mid = y[:n1, :nx], values[:n1], values[n1:]
    defect = x[1:] - x[:-1] - h / 6 * (nodes[:-1, :nx] + 4 * mid[:, :nx] + nodes[1:, :nx])
    cost = h / 6 * (nodes[:-1, nx] + 4 * mid[:, nx] + nodes[1:, nx])
    # d[f, L]/dv at the interval's start node, midpoint and end node; v = [a, um_k, b].
    width = 2 * nx + 3 * n_u
    jac_nodes = jac_points[:n1]
    at_a = jnp.pad(jac_nodes[:-1], ((0, 0), (0, 0), (0, width - nx - n_u)))
    at_b = jnp.pad(jac_nodes[1:], ((0, 0), (0, 0), (width - nx - n_u, 0)))
    at_m = jnp.einsum("kij,kjb->kib", jac_points[n1:], _midpoint_jacobian(problem, h, jac_nodes[:, :nx], intervals))
    simpson = h / 6 * (at_a + 4 * at_m + at_b)
    eye_x = jnp.eye(nx, dtype=w.dtype)
    step = jnp.zeros((nx, width), w.dtype).at[:, nx + 2 * n_u : 2 * nx + 2 * n_u].set(eye_x).at[:, :nx].add(-eye_x)
    jac, grad = step[None] - simpson[:, :nx], simpson[:, nx]
    idx = _slices(problem, intervals)
    fin = slice(intervals * block, intervals * block + nx)
    x_n = _extended(problem, w)[fin]
    psi_fn = lambda xx: ocp.terminal_function(problem, xx)  # noqa: E731
    psi, dpsi = psi_fn(x_n), jax.jacfwd(psi_fn)(x_n)
    hpsi = jax.hessian(lambda xx: jnp.dot(nu, psi_fn(xx)))(x_n)
    g = jnp.zeros(n_ext, w.dtype).at[idx].add(grad)
    n_def = intervals * nx
    rows = jnp.arange(n_def).reshape(intervals, nx)
    a = jnp.zeros((n_def + psi.shape[0], n_ext), w.dtype).at[rows[:, :, None], idx[:, None, :]].set(jac)
    a = a.at[n_def:, fin].set(dpsi)
    hl = _lagrangian_hessian(problem, w, mu, intervals, points)
    return jnp.sum(cost), g, jnp.concatenate([defect.ravel(), psi]), a, hl.at[fin, fin].add(hpsi)


def reduced_hessian(problem: ocp.Problem, w: Array, mu: Array, nu: Array, intervals: int) -> tuple[Array, Array]:
    """Second-order conditions: eigenvalues (ascending) and unit eigenvectors (columns, in
    the space of the unknowns ``w``) of ``Z^T W Z``, the Hessian ``W`` of the Lagrangian
    ``J + mu^T defects + nu^T psi`` on the null space ``Z`` of the constraint Jacobian
    (orthonormal, :func:`_null_space`; ``A`` has full row rank at a regular point).
    At a KKT point, all eigenvalues positive: a strict local minimum; a negative one: a
    saddle, not a minimum, and its eigenvector is a direction along the constraints in
    which the cost decreases.  A Newton-type SQP converges to saddles as readily as to
    minima (the lemur4 paper case from the straight line: README, Known limits)."""
    nx = problem.n_state
    _, _, _, a, hl = _derivatives(problem, w, mu, nu, intervals)
    return _reduced_eigh(a[:, nx:], hl[nx:, nx:], problem, intervals)


def _reduced_eigh(a: Array, hl: Array, problem: ocp.Problem, intervals: int) -> tuple[Array, Array]:
    z = _null_space(a, problem, intervals)
    eig, vec = jnp.linalg.eigh(z.T @ hl @ z)
    return eig, z @ vec


def _column_split(problem: ocp.Problem, intervals: int) -> tuple[np.ndarray, np.ndarray]:
    """Positions in the unknowns ``w`` of the node states ``x_1..x_N`` and of the torques."""
    nx, nu, block, _ = _sizes(problem, intervals)
    states = (np.arange(1, intervals + 1)[:, None] * block + np.arange(nx)[None, :]).ravel() - nx
    return states, np.setdiff1d(np.arange(intervals * block + nu), states)


def _null_space_qr(a: Array) -> Array:
    """Orthonormal basis (columns) of the null space of ``a`` (m, n), m < n, full row rank:
    the last ``n - m`` columns of the complete QR factor of ``a^T``."""
    q, _ = jnp.linalg.qr(a.T, mode="complete")
    return q[:, a.shape[0]:]


def _null_space(a: Array, problem: ocp.Problem, intervals: int) -> Array:
    """Orthonormal basis (columns) of the null space of the constraint Jacobian ``a`` (over
    ``w``): :func:`_null_space_by_elimination`, or the
    complete QR where that is not finite or not accurate (a singular ``A_x``, an
    ill-conditioned ``Z0``).  Under ``vmap`` the ``cond`` runs both (the collocation stage
    solves its pairs one after another)."""
    z, ok = _null_space_by_elimination(a, problem, intervals)
    return jax.lax.cond(ok, lambda: z, lambda: _null_space_qr(a))


def _null_space_by_elimination(a: Array, problem: ocp.Problem, intervals: int) -> tuple[Array, Array]:
    """The null space of ``a`` without its complete QR (n x n, n the unknowns), and whether
    the basis passed its checks (``|a Z| <= 1e-9 max |a|``, ``|Z^T Z - I| <= 1e-10``).

    The defect rows are square and invertible in the node states: their linearization gives
    the states' response ``S = -A_x^-1 A_u`` to the torques, so ``Z0 = [S; I]`` (rows in
    ``w``'s order) spans the null space of the defects; psi's rows cut it by the null space
    of ``A_psi Z0`` (n_psi x n_torques, a small complete QR), and two Cholesky-QR passes make
    the basis orthonormal.  It spans the same space as the QR basis, so the reduced Hessian
    has the same eigenvalues (to rounding) and eigenvectors.  Measured at lemur4 study pair
    0's SQP point (100 intervals, 2,804 unknowns, 2-core CPU, 2026-12-18), complete QR
    against elimination: 0.97 s / 0.86 s on an idle CPU; beside other jobs 3.15 s / 2.18 s
    with one OpenBLAS thread (the CLI's setting, :func:`ffjax.cli.serial_lapack`) and
    29.0 s / 2.4 s with two (LAPACK's QR loses most of its speed to busy-waiting threads on
    a shared CPU, its LU far less); reduced eigenvalues equal to 5e-14 relative."""
    n_w = a.shape[1]
    n_def = intervals * problem.n_state
    states, torques = _column_split(problem, intervals)
    defects = a[:n_def]
    sens = -jnp.linalg.solve(defects[:, states], defects[:, torques])
    eye = jnp.eye(torques.size, dtype=a.dtype)
    z = jnp.zeros((n_w, torques.size), a.dtype).at[states].set(sens).at[torques].set(eye)
    p = a[n_def:] @ z
    q, _ = jnp.linalg.qr(p.T, mode="complete")
    z = z @ q[:, p.shape[0]:]
    for _ in range(2):  # CholeskyQR2: Z L^-T with Z^T Z = L L^T, twice
        low = jnp.linalg.cholesky(z.T @ z)
        z = jax.scipy.linalg.solve_triangular(low, z.T, lower=True).T
    scale = jnp.maximum(jnp.max(jnp.abs(a)), 1e-300)
    ok = (jnp.all(jnp.isfinite(z)) & (jnp.max(jnp.abs(a @ z)) <= 1e-9 * scale)
          & (jnp.max(jnp.abs(z.T @ z - jnp.eye(z.shape[1], dtype=a.dtype))) <= 1e-10))
    return z, ok


def _objective_and_constraints(problem: ocp.Problem, w: Array, intervals: int) -> tuple[Array, Array]:
    defects, costs = _intervals(problem, w, intervals)
    psi = ocp.terminal_function(problem, _final_state(problem, w, intervals))
    return jnp.sum(costs), jnp.concatenate([defects.ravel(), psi])


def _inertia_correction(problem: ocp.Problem, intervals: int, curvature: float, a: Array, hl: Array):
    """``(Z, Z^T hl Z, delta)``: the null-space basis, the reduced Hessian and the shift
    of :func:`_newton_step` (``delta = 0`` when the reduced Hessian's smallest eigenvalue is
    at least ``curvature * max |diag hl|``, else twice the shortfall)."""
    scale = jnp.maximum(jnp.max(jnp.abs(jnp.diag(hl))), 1e-12)
    z = _null_space(a, problem, intervals)
    reduced = z.T @ hl @ z
    smallest = jnp.linalg.eigvalsh(reduced)[0]
    floor = curvature * scale
    return z, reduced, jnp.where(smallest >= floor, 0.0, 2.0 * (floor - smallest))


def _newton_step(problem: ocp.Problem, intervals: int, curvature: float, g: Array, c: Array, a: Array, hl: Array):
    """The SQP's Newton step ``d`` (over ``w``) and new multipliers, with ``W = hl + delta I``
    and ``delta`` the inertia correction computed exactly: with ``Z`` an orthonormal basis
    of the null space of ``A`` (:func:`_null_space`), ``Z^T W Z = Z^T hl Z + delta I``, so
    ``delta = 0`` when the smallest eigenvalue ``e`` of ``Z^T hl Z`` is at least
    ``kappa * scale`` (``kappa = curvature``, ``scale = max |diag hl|``), else
    ``2 (kappa * scale - e)`` (the reduced Hessian then has its
    negative curvature reflected, as IPOPT's growing ``delta`` overshoots the needed one
    by up to 8x).  The KKT matrix then has the inertia of a minimum, ``(n, m, 0)``, and
    the step's tangential part is a descent direction: the iteration is repelled from
    saddle points.  (A test on the step alone, inertia-free, let the SQP converge to a
    saddle on the lemur4 paper case, cost 0.3164.)

    The KKT system is solved in the same basis (the null-space method): the step's
    normal part from ``A A^T`` (Cholesky), its tangential part from ``Z^T W Z``
    (Cholesky), the multipliers as the least-squares solution of ``A^T lmb = r``; one
    step of iterative refinement against the KKT matrix.  It replaced a dense LU of the
    whole KKT matrix (lemur4, 100 intervals: 4,810 rows, 2.45 s a factorization on the
    2-core CPU against about 0.6 s for ``A A^T`` and its Cholesky; ``Z^T hl Z`` was
    already formed for the inertia), and it has no regularizing (2, 2) block: the LU's
    ``-1e-14 scale I`` there set a violation floor of about ``1e-14 scale |lmb|`` (lemur4
    study pair 0 cycled at a violation of 2.2e-10 until its solve was refined).  Also returns
    the solve (for the second-order correction) and the Cholesky factor of ``A A^T`` (for
    the restoration)."""
    z, reduced, delta = _inertia_correction(problem, intervals, curvature, a, hl)
    reduced_factor = cho_factor(reduced + delta * jnp.eye(reduced.shape[0], dtype=g.dtype))
    normal_factor = cho_factor(a @ a.T)

    def w_times(d):
        return hl @ d + delta * d

    def once(r_g, r_c):
        d = a.T @ cho_solve(normal_factor, r_c)
        d = d + z @ cho_solve(reduced_factor, z.T @ (r_g - w_times(d)))
        return d, cho_solve(normal_factor, a @ (r_g - w_times(d)))

    def solve(rhs):
        """``(d, lmb)`` of ``[[W, A^T], [A, 0]] [d; lmb] = rhs``, refined once."""
        r_g, r_c = rhs[: g.shape[0]], rhs[g.shape[0] :]
        d, lmb = once(r_g, r_c)
        dd, dl = once(r_g - w_times(d) - a.T @ lmb, r_c - a @ d)
        return jnp.concatenate([d + dd, lmb + dl])

    sol = solve(-jnp.concatenate([g, c]))
    return sol[: g.shape[0]], sol[g.shape[0] :], solve, delta, normal_factor


def solve_collocation(problem: ocp.Problem, w0: Array, options: Collocation = Collocation()) -> CollocationResult:
    """SQP from the unknowns ``w0`` (:func:`pack`, :func:`guess_from_samples`).  Jittable and
    vmappable over pairs (every lane keeps its own result code and iteration count)."""
    n_int = options.intervals
    if not (isinstance(n_int, int) and n_int >= 1):
        raise ValueError(f"Collocation.intervals must be an integer >= 1, got {n_int!r}")
    nx = problem.n_state
    expected = _sizes(problem, n_int)[3] - nx
    if jnp.shape(w0) != (expected,):
        raise ValueError(f"unknowns w0 must have shape ({expected},) for {n_int} intervals, got {jnp.shape(w0)}")
    n_w = w0.shape[0]
    n_def = n_int * nx

    def split(lmb):
        return lmb[:n_def].reshape(n_int, nx), lmb[n_def:]

    def kkt_step(g, c, a, hl):
        return _newton_step(problem, n_int, options.curvature, g, c, a, hl)

    def in_filter(filt, theta, phi):
        return jnp.any((theta >= filt[0]) & (phi >= filt[1]))

    def move(w, lmb, filt, n_filt, bounds, m):
        """One SQP step with the filter line search of Waechter and Biegler (IPOPT, equality
        constraints only): a trial point is acceptable when it is not dominated by the
        filter and makes enough progress in either the infeasibility ``theta = |c|_1`` or
        the cost; near feasibility a descent step must pass Armijo on the cost instead
        (an "f-type" step, which leaves the filter unchanged).  The first trial of a step
        that does not lower ``theta`` is the second-order correction of the full step.

        Where no trial is acceptable, feasibility restoration (IPOPT's phase, simplified):
        the minimum-norm Gauss-Newton step on ``c``, ``-A^T (A A^T)^-1 c``, halved until
        ``theta`` passes Armijo's rule (its slope along the step is ``-theta``); the current
        point enters the filter, so the search cannot return to it, and the multipliers are
        kept.  Every trial (full step, correction, backtracking, restoration) is one pass of
        a single loop, so the program holds the cost and constraints once."""
        cost, g, c, a, hl = m
        theta_max, theta_min = bounds
        d, lmb_new, kkt_solve, delta, normal_factor = kkt_step(g, c, a, hl)
        theta = jnp.sum(jnp.abs(c))
        slope = g @ d

        def judge(j_t, th_t, alpha):
            ok_shape = jnp.isfinite(j_t) & jnp.isfinite(th_t) & (th_t <= theta_max) & ~in_filter(filt, th_t, j_t)
            switching = (slope < 0) & (alpha * (-slope) ** 2.3 > theta**1.1) & (theta <= theta_min)
            armijo = j_t <= cost + 1e-4 * alpha * slope
            progress = (th_t <= (1 - 1e-5) * theta) | (j_t <= cost - 1e-5 * theta)
            ok = ok_shape & jnp.where(switching, armijo, progress)
            return ok, ok & ~switching  # accepted, augment the filter

        # Phases: ``full`` the full step; ``search`` trial i = 0 the second-order correction
        # (when the full step did not lower theta), then w + d / 2^i; ``restore`` w + d_r / 2^i;
        # ``failed`` (no acceptable point: w is kept, line_search_failed).
        full, search, restore, failed = range(4)

        def trial(s):
            phase, i, _, _, w_soc, d_r = s
            scale = 0.5 ** i.astype(w.dtype)
            point = jnp.where(phase == full, w + d, jnp.where(phase == restore, w + scale * d_r,
                                                                jnp.where(i == 0, w_soc, w + scale * d)))
            return point, jnp.where((phase == full) | (i == 0), 1.0, scale)

        def trial_cond(s):
            return ~s[2] & (s[0] != failed)

        def trial_body(s):
            phase, i, _, _, w_soc, d_r = s
            point, alpha = trial(s)
            j_t, c_t = _objective_and_constraints(problem, point, n_int)
            th_t = jnp.sum(jnp.abs(c_t))
            ok, aug = judge(j_t, th_t, alpha)
            restored = jnp.isfinite(th_t) & (th_t <= (1 - 1e-4 * alpha) * theta)
            ok, aug = jnp.where(phase == restore, restored, ok), jnp.where(phase == restore, restored, aug)
            to_search = (phase == full) & ~ok
            w_soc = jax.lax.cond(to_search & (th_t >= theta), lambda: point + kkt_solve(jnp.concatenate(
                [jnp.zeros(n_w, w.dtype), -c_t]))[:n_w], lambda: w_soc)
            to_restore = (phase == search) & ~ok & (i >= options.max_backtracks)
            d_r = jax.lax.cond(to_restore, lambda: -a.T @ cho_solve(normal_factor, c), lambda: d_r)
            ends = (phase == restore) & ~ok & (i >= options.max_backtracks)
            phase_next = jnp.where(ok, phase, jnp.where(to_search, search, jnp.where(
                to_restore, restore, jnp.where(ends, failed, phase))))
            i_next = jnp.where(ok, i, jnp.where(to_search, jnp.where(th_t >= theta, 0, 1),
                                                jnp.where(to_restore, 0, i + 1)))
            return phase_next, i_next, ok, aug, w_soc, d_r  # aug implies ok

        s = (jnp.asarray(full, jnp.int32), jnp.asarray(0, jnp.int32), jnp.asarray(False), jnp.asarray(False), w,
             jnp.zeros_like(w))
        s = jax.lax.while_loop(trial_cond, trial_body, s)
        phase, _, accepted, augment = s[:4]
        point, alpha = trial(s)
        w_next = jnp.where(accepted, point, w)
        # The multipliers follow the step (not a restoration's: alpha 0).
        alpha = jnp.where(accepted & (phase != restore), alpha, 0.0)
        slot = n_filt % filt.shape[1]
        entry = jnp.stack([(1 - 1e-5) * theta, cost - 1e-5 * theta])
        filt = jnp.where(augment, filt.at[:, slot].set(entry), filt)
        return (w_next, lmb + alpha * (lmb_new - lmb), delta, filt, n_filt + augment.astype(n_filt.dtype), accepted,
                phase, alpha)

    def body(state):
        """Measure the iterate (all derivatives in one pass, ``_derivatives``); stop
        (converged, out of iterations, non-finite) or move.  The pass before the first
        iteration (``it = -1``) only sets the first multipliers, the least-squares ones
        ``argmin |grad J + A^T lmb|``, and the filter's bounds: the Lagrangian's Hessian
        needs them, so iteration 0 measures ``w0`` again."""
        w, lmb, delta, filt, n_filt, bounds, it, _, _, _ = state  # delta: the last inertia correction
        cost, g_ext, c, a_ext, hl = _derivatives(problem, w, *split(lmb), n_int)
        g, a, hl = g_ext[nx:], a_ext[:, nx:], hl[nx:, nx:]
        theta = jnp.sum(jnp.abs(c))
        atl = a.T @ lmb
        viol = jnp.max(jnp.abs(c))
        stat = jnp.max(jnp.abs(g + atl)) / jnp.maximum(jnp.maximum(jnp.max(jnp.abs(g)), jnp.max(jnp.abs(atl))), 1e-300)
        finite = jnp.isfinite(viol) & jnp.isfinite(stat) & jnp.all(jnp.isfinite(w))
        converged = (viol <= options.tol) & (stat <= options.stationarity_tol)
        first = it < 0
        stop = ~first & (converged | ~finite | (it >= options.max_iterations))

        def start():
            lmb_ls = -cho_solve(cho_factor(a @ a.T), a @ g)
            return (w, lmb_ls, delta, filt, n_filt, (1e4 * jnp.maximum(1.0, theta), 1e-4 * jnp.maximum(1.0, theta)),
                    jnp.asarray(True))

        def step():
            w_t, lmb_t, delta_t, filt_t, n_filt_t, accepted_t, phase, alpha = move(w, lmb, filt, n_filt, bounds,
                                                                                   (cost, g, c, a, hl))
            if options.verbose:
                jax.debug.print("SQP {it}: cost {cost:.6g}, theta {theta:.3g}, max|c| {viol:.3g}, stationarity "
                                "{stat:.3g}, delta {delta:.3g}, phase {phase} (0 full, 1 search, 2 restore, 3 failed), "
                                "alpha {alpha:.3g}", it=it, cost=cost, theta=theta, viol=viol, stat=stat,
                                delta=delta_t, phase=phase, alpha=alpha)
            return w_t, lmb_t, delta_t, filt_t, n_filt_t, bounds, accepted_t

        def keep():
            return w, lmb, delta, filt, n_filt, bounds, jnp.asarray(True)

        w, lmb, delta, filt, n_filt, bounds, accepted = jax.lax.cond(
            first, start, lambda: jax.lax.cond(stop, keep, step))
        result = jnp.where(first, -1, jnp.where(
            converged, COLLOCATION_RESULTS.successful,
            jnp.where(~finite, COLLOCATION_RESULTS.nonfinite,
                      jnp.where(it >= options.max_iterations, COLLOCATION_RESULTS.max_steps_reached,
                                jnp.where(accepted, -1, COLLOCATION_RESULTS.line_search_failed)))))
        return (w, lmb, delta, filt, n_filt, bounds, it + jnp.where(stop, 0, 1), result, (cost, viol, stat),
                (g_ext, a_ext, hl))

    zero = jnp.zeros((), w0.dtype)
    lmb0 = jnp.zeros(n_def + problem.n_terminal, w0.dtype)
    filt = jnp.full((2, options.filter_size), jnp.inf, w0.dtype)
    n_c = lmb0.shape[0]
    measured = (jnp.zeros(n_w + nx, w0.dtype), jnp.zeros((n_c, n_w + nx), w0.dtype), jnp.zeros((n_w, n_w), w0.dtype))
    state = (w0, lmb0, zero, filt, jnp.zeros((), jnp.int32), (zero, zero), jnp.full((), -1, jnp.int32), jnp.asarray(-1),
             (zero, zero, zero), measured)
    w, lmb, *_, it, result, (cost, viol, stat), (g_ext, a_ext, hl) = jax.lax.while_loop(lambda s: s[7] < 0, body, state)
    mu, nu = split(lmb)
    # At the last measured point (the loop stops without moving): lam(t0) = d(J + mu^T c)/d x_0
    # from the x_0 columns, and the reduced Hessian.
    lam0 = g_ext[:nx] + a_ext[:, :nx].T @ lmb
    eig, vec = _reduced_eigh(a_ext[:, nx:], hl, problem, n_int)
    return CollocationResult(w=w, mu=mu, nu=nu, lam0=lam0, cost=cost, max_violation=viol, stationarity=stat,
                             iterations=it, result=result, curvature=eig[0] / jnp.maximum(jnp.max(jnp.abs(eig)), 1e-300),
                             curvature_direction=vec[:, 0])


def trajectory_samples(problem: ocp.Problem, res: CollocationResult, intervals: int):
    """``(t, x, lam)`` at ``0``, the midpoints, the inner nodes and ``tf`` (sorted), for
    :func:`ffjax.multiple_shooting.node_guess`: states of the collocation (midpoint states
    from the Hermite interpolant), costates ``lam(t0)``, ``-mu_k`` at the midpoints and
    ``(d psi/dx)^T nu`` at ``tf``, linear in between (node costates are interpolated)."""
    x, u, um = unpack(problem, res.w, intervals)
    h, t0 = _mesh(problem, intervals)
    f = jax.vmap(lambda xx, uu, tt: ocp.dynamics(problem, xx, uu, tt))(x, u, jnp.concatenate([t0, t0[-1:] + h]))
    xm = 0.5 * (x[:-1] + x[1:]) + h / 8 * (f[:-1] - f[1:])
    tm = t0 + h / 2
    lam_f = ocp.transversality(problem, x[-1], res.nu)
    t_lam = jnp.concatenate([jnp.zeros(1, x.dtype), tm, jnp.reshape(problem.duration, (1,)).astype(x.dtype)])
    lam_s = jnp.concatenate([res.lam0[None], -res.mu, lam_f[None]])
    t_all = jnp.concatenate([t0, t0[-1:] + h, tm])
    order = jnp.argsort(t_all)
    t_all = t_all[order]
    x_all = jnp.concatenate([x, xm])[order]
    lam_all = jax.vmap(lambda col: jnp.interp(t_all, t_lam, col), in_axes=1, out_axes=1)(lam_s)
    return t_all, x_all, lam_all
