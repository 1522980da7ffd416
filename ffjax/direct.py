"""A direct method for the same optimal control problem, and the shooting guess it gives.

Transcription (direct single shooting, condensed): the torques are piecewise linear on
``K`` uniform knots, ``w = u(t_k)`` (K, n); the state follows from ``x0`` by RK4
(``substeps`` steps per knot interval) of the same dynamics ``ocp.dynamics``, and the
running cost ``problem.cost`` is integrated by the same RK4 as an extra state (for the
quadratic torque cost and linear torques RK4 is Simpson's rule: exact).  The NLP is

    min_w  sum_k c_k(x_k, w_k, w_{k+1})   s.t.   psi(x_K) = 0   (``ocp.terminal_function``).

Solver: exact-Hessian SQP with the null-space method.  Everything that costs is vectorized
over the knot intervals: one RK4 interval map ``F_k(x_k, w_k, w_{k+1})``, its Jacobian
(``jacfwd``) and the Hessian of its Lagrangian ``lam_{k+1}^T F_k + c_k`` (``jax.hessian``)
are evaluated for all intervals at once (``vmap``), the discrete adjoint ``lam_k`` runs
backward, and the sensitivities ``S_k = dx_k/dw`` forward, both as ``lax.scan`` of small
matrix products.  The condensed Hessian ``sum_k Z_k^T G_k Z_k + S_K^T Psi_xx S_K`` is one
large matrix product.  The reduced Hessian's eigenvalues are floored (a modified Newton
step, descent away from the solution), steps are globalized by backtracking on the exact
l1 merit function with a second-order correction at the full step.

Costates for single shooting: the discrete adjoint of the converged NLP,
``lam_k = d(sum cost + nu^T psi)/dx_k``, is the costate of the PMP (eq 31) at the knots, and
``nu`` is the NLP multiplier of psi (the Lagrangian ``cost + nu^T psi`` has the sign of
``ocp.transversality``).  :func:`direct_guess` returns ``z0 = [lam_0, nu]``, the argument
of :func:`ffjax.shooting.solve_shooting`.

Measured (2-core x86_64 CPU shared with other jobs, load average about 9: noisy):

* planar2 [0.5, 0.3] -> [0.8, 0.6], T = 4 s, 41 knots, 2 substeps: the NLP converges
  (|psi| <= 1e-10, relative stationarity <= 1e-8) with a cost between the extremal's
  0.0046389 and 0.0047, and single shooting (100 RK4 steps) from its guess converges in at
  most 8 LM iterations, guess within 5 % of the extremal's unknowns (tests/test_direct.py).
* lemur4 paper case, 41 knots, 1 substep: compile 223 s, about 28 s per SQP iteration;
  NOT converged in 12 iterations: cost 0.4158 -> 0.1915, |psi| 1e-2 -> 5e-4, relative
  stationarity still 17 (benchmarks/results/lemur4_direct_trace_k41.txt).  The iterate
  already shows the opposite theta1/theta3 swing of spec §6 (theta1 to -0.92 rad, theta3
  to +0.84 rad, final rates -0.69 / +0.70 rad/s).  201 knots (the default, needed for the
  swing) cost about 5x per iteration.  Open: globalization (the merit line search takes
  short steps far from the solution; a trust region or an augmented-Lagrangian merit is
  the next thing to try) and the run time of the finite-difference Hessians.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ffjax import ocp
from ffjax.integrate import rk4
from ffjax.kinematics import end_effector_position
from ffjax.reference import straight_line

Array = jax.Array


class DIRECT_RESULTS:
    """Result codes of :func:`solve_direct` (``int`` inside jit)."""

    successful = 0
    max_steps_reached = 1
    nonfinite = 2
    line_search_failed = 3

    names = {0: "successful", 1: "max_steps_reached", 2: "nonfinite", 3: "line_search_failed"}


@dataclasses.dataclass(frozen=True)
class DirectTranscription:
    """Options of the direct solve (all static).

    ``knots``: torque knots on ``[0, tf]`` (``knots - 1`` intervals); ``substeps``: RK4 steps
    per interval.  ``tol``: max ``|psi|`` (m, m/s); ``stationarity_tol``: max
    ``|grad_w (cost + nu^T psi)|`` relative to ``max(|grad_w cost|, 1e-12)``."""

    knots: int = 201
    substeps: int = 1
    max_iterations: int = 60
    tol: float = 1e-10
    stationarity_tol: float = 1e-8
    eig_floor: float = 1e-8  # floor of the reduced Hessian's eigenvalues, relative to its largest
    max_backtracks: int = 30
    verbose: bool = False  # print every iteration (jax.debug.print)

    def __post_init__(self):
        if not (isinstance(self.knots, int) and self.knots >= 3):
            raise ValueError(f"knots must be an integer >= 3, got {self.knots!r}")
        if not (isinstance(self.substeps, int) and self.substeps >= 1):
            raise ValueError(f"substeps must be an integer >= 1, got {self.substeps!r}")
        if not (isinstance(self.max_iterations, int) and self.max_iterations >= 1):
            raise ValueError(f"max_iterations must be an integer >= 1, got {self.max_iterations!r}")
        for name in ("tol", "stationarity_tol", "eig_floor"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0, got {v!r}")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class DirectResult:
    """The NLP solution on the knots ``t`` (K,): states ``x`` (K, 2 n_q), torques ``u`` (K, n),
    discrete costates ``lam`` (K, 2 n_q), multipliers ``nu`` (n_psi,)."""

    t: Array
    x: Array
    u: Array
    lam: Array
    nu: Array
    cost: Array  # ()
    constraint: Array  # () max |psi(x_K)|
    stationarity: Array  # () max |grad_w L| / max(|grad_w cost|, 1e-12)
    iterations: Array  # () int
    result: Array  # () int, DIRECT_RESULTS


# --- the transcription -------------------------------------------------------------------


def knot_times(problem: ocp.Problem, knots: int) -> Array:
    return jnp.linspace(0.0, problem.duration, knots)


def interval_map(problem: ocp.Problem, x: Array, a: Array, b: Array, t0, h, substeps: int) -> tuple[Array, Array]:
    """``(x(t0 + h), cost over the interval)`` from ``x(t0) = x`` under the torque that runs
    linearly from ``a`` to ``b``; RK4 with ``substeps`` steps."""

    def rhs(t, y):
        u = a + (b - a) * ((t - t0) / h)
        xx = y[:-1]
        return jnp.concatenate([ocp.dynamics(problem, xx, u, t), problem.cost(xx, u, t, problem.system)[None]])

    y1 = rk4(rhs, jnp.concatenate([x, jnp.zeros(1, x.dtype)]), t0, t0 + h, substeps)
    return y1[:-1], y1[-1]


def rollout(problem: ocp.Problem, w: Array, substeps: int) -> tuple[Array, Array]:
    """States at the knots (K, 2 n_q) and the total cost for knot torques ``w`` (K, n)."""
    k = w.shape[0]
    h = problem.duration / (k - 1)

    def step(x, i):
        x1, c = interval_map(problem, x, w[i], w[i + 1], i * h, h, substeps)
        return x1, (x1, c)

    _, (xs, cs) = jax.lax.scan(step, problem.x0, jnp.arange(k - 1))
    return jnp.concatenate([problem.x0[None], xs]), jnp.sum(cs)


def _interval_jacobian(problem: ocp.Problem, z: Array, t0, h, substeps: int) -> tuple[Array, Array]:
    """``dx1/dz`` (nx, nz) and ``dc/dz`` (nz,) of one interval at ``z = [x, a, b]``."""
    n = problem.system.n_joints
    nx = problem.n_state
    fun = lambda zz: interval_map(problem, zz[:nx], zz[nx : nx + n], zz[nx + n :], t0, h, substeps)  # noqa: E731
    return jax.jacfwd(fun)(z)


def _fd_steps(z: Array) -> Array:
    """Central-difference steps for the interval Hessians: truncation ~ step^2 ~ 1e-10,
    round-off ~ 1e-16 / step ~ 1e-11 (relative)."""
    return 1e-5 * (1.0 + jnp.abs(z))


def _interval_derivatives(problem: ocp.Problem, z: Array, t0, h, substeps: int):
    """Jacobians of one interval at ``z`` and at ``z +- step_j e_j`` for every coordinate
    (``2 nz + 1`` points, one vmapped call of :func:`_interval_jacobian`).

    Second derivatives by autodiff measured 389 s to compile for the lemur4 dynamics alone
    (2-core CPU, loaded) against 56 s for the interval Jacobian, so the Hessians of the
    interval Lagrangians are central differences of exact Jacobians (:func:`_hessians`)."""
    eps = _fd_steps(z)
    pts = jnp.concatenate([z[None], z[None] + jnp.diag(eps), z[None] - jnp.diag(eps)])
    return jax.vmap(lambda zz: _interval_jacobian(problem, zz, t0, h, substeps))(pts)


def _hessians(dx1_all: Array, dc_all: Array, z: Array, lam1: Array) -> Array:
    """Hessian (nz, nz) of ``lam1^T x1 + c`` from the Jacobians at ``z +- step_j e_j``:
    column j is the central difference of the gradient ``dx1^T lam1 + dc``, symmetrized."""
    nz = z.shape[0]
    grad = jnp.einsum("pxz,x->pz", dx1_all, lam1) + dc_all  # (2 nz + 1, nz)
    cols = (grad[1 : nz + 1] - grad[nz + 1 :]) / (2.0 * _fd_steps(z)[:, None])  # row j: d grad / d z_j
    return 0.5 * (cols + cols.T)


def _adjoint(a_x: Array, dc_x: Array, lam_k: Array) -> Array:
    """Discrete adjoint ``lam_k = A_k^T lam_{k+1} + dc_k/dx_k`` backward from ``lam_K``
    (A: (K-1, nx, nx)); returns (K, nx)."""

    def back(lam, i):
        lam_i = a_x[i].T @ lam + dc_x[i]
        return lam_i, lam_i

    _, lams = jax.lax.scan(back, lam_k, jnp.arange(a_x.shape[0] - 1, -1, -1))
    return jnp.concatenate([lams[::-1], lam_k[None]])


def _sensitivities(dx1: Array, n: int) -> Array:
    """``S_k = dx_k / dw`` (K, nx, K n) forward from ``S_0 = 0`` with
    ``S_{k+1} = A_k S_k + Ba_k E_k + Bb_k E_{k+1}``."""
    m, nx = dx1.shape[0], dx1.shape[1]
    kn = (m + 1) * n

    def fwd(s, i):
        s1 = dx1[i, :, :nx] @ s
        s1 = jax.lax.dynamic_update_slice(s1, jax.lax.dynamic_slice(s1, (0, i * n), (nx, 2 * n)) + dx1[i, :, nx:], (0, i * n))
        return s1, s1

    s0 = jnp.zeros((nx, kn), dx1.dtype)
    _, ss = jax.lax.scan(fwd, s0, jnp.arange(m))
    return jnp.concatenate([s0[None], ss])


def _stage_maps(sens: Array, n: int) -> Array:
    """``Z_k = dz_k/dw`` (K-1, nx + 2n, K n) with ``z_k = [x_k, w_k, w_{k+1}]``."""
    m = sens.shape[0] - 1
    kn = sens.shape[2]
    eye = jnp.eye(kn, dtype=sens.dtype)
    sel = jax.vmap(lambda i: jax.lax.dynamic_slice(eye, (i * n, 0), (2 * n, kn)))(jnp.arange(m))
    return jnp.concatenate([sens[:-1], sel], axis=1)


@dataclasses.dataclass(frozen=True)
class _Model:
    """Objective gradient ``g``, constraint ``psi`` and Jacobian ``jac``, Lagrangian Hessian
    ``hess`` (at the given ``nu``) and discrete costates, at the torques ``w``."""

    g: Array
    psi: Array
    jac: Array
    hess: Array
    lam: Array
    dx1: Array  # (K-1, nx, nz) interval Jacobians
    dc: Array  # (K-1, nz)
    psi_x: Array  # (n_psi, nx)


def _model(problem: ocp.Problem, w: Array, xs: Array, nu: Array, substeps: int) -> _Model:
    k, n = w.shape
    nx = problem.n_state
    h = problem.duration / (k - 1)
    t0 = jnp.arange(k - 1) * h
    psi_fun = lambda xx: ocp.terminal_function(problem, xx)  # noqa: E731
    psi = psi_fun(xs[-1])
    psi_x = jax.jacfwd(psi_fun)(xs[-1])
    psi_xx = jax.hessian(lambda xx: jnp.dot(nu, psi_fun(xx)))(xs[-1])
    zs = jnp.concatenate([xs[:-1], w[:-1], w[1:]], axis=1)  # (K-1, nz)
    dx1_all, dc_all = jax.vmap(lambda z, t: _interval_derivatives(problem, z, t, h, substeps))(zs, t0)
    dx1, dc = dx1_all[:, 0], dc_all[:, 0]
    lam = _adjoint(dx1[:, :, :nx], dc[:, :nx], psi_x.T @ nu)
    hess_k = jax.vmap(_hessians)(dx1_all, dc_all, zs, lam[1:])
    sens = _sensitivities(dx1, n)
    zk = _stage_maps(sens, n)  # (K-1, nz, K n)
    g = jnp.einsum("kz,kzj->j", dc, zk)
    hz = jnp.einsum("kab,kbj->kaj", hess_k, zk)
    hess = jnp.einsum("kai,kaj->ij", zk, hz) + sens[-1].T @ psi_xx @ sens[-1]
    return _Model(g=g, psi=psi, jac=psi_x @ sens[-1], hess=0.5 * (hess + hess.T), lam=lam, dx1=dx1, dc=dc, psi_x=psi_x)


def _sqp_step(m: _Model, eig_floor: float) -> tuple[Array, Array]:
    """Null-space SQP step ``d`` and the new multipliers ``nu`` for
    ``min g^T d + d^T H d / 2  s.t.  psi + J d = 0``, with the reduced Hessian's eigenvalues
    floored at ``eig_floor * max|eig|`` (modified Newton)."""
    p = m.jac.shape[0]
    qf, rf = jnp.linalg.qr(m.jac.T, mode="complete")  # J^T = Y R
    y, z, r = qf[:, :p], qf[:, p:], rf[:p]
    p_y = -jax.scipy.linalg.solve_triangular(r, m.psi, trans="T")  # (J Y) p_y = R^T p_y = -psi
    d_y = y @ p_y
    red = z.T @ m.hess @ z
    e, v = jnp.linalg.eigh(0.5 * (red + red.T))
    floor = eig_floor * jnp.max(jnp.abs(e))
    e_mod = jnp.maximum(jnp.abs(e), floor)
    rhs = -(z.T @ (m.g + m.hess @ d_y))
    d = d_y + z @ (v @ ((v.T @ rhs) / e_mod))
    nu = -jax.scipy.linalg.solve_triangular(r, y.T @ (m.g + m.hess @ d), lower=False)
    return d, nu


def _soc(m: _Model, psi_trial: Array) -> Array:
    """Second-order correction: the least-norm ``d`` with ``J d = -psi_trial``."""
    return -m.jac.T @ jnp.linalg.solve(m.jac @ m.jac.T, psi_trial)


def _line_search(evaluate, m: _Model, wf: Array, xs: Array, d: Array, merit0, slope, rho, max_backtracks: int):
    """Trials ``w + d``, ``w + d + soc`` (second-order correction), then ``w + 2^-j d``, until
    the l1 merit ``cost + rho |psi|_1`` falls by ``1e-4 alpha slope``.  One call site of the
    rollout.  Returns ``(ok, w, xs, cost)``."""

    def trial(j, psi_full):
        alpha = jnp.where(j <= 1, 1.0, 0.5 ** (j - 1))
        return wf + alpha * d + jnp.where(j == 1, 1.0, 0.0) * _soc(m, psi_full), alpha

    def cond(ls):
        return ~ls["ok"] & (ls["j"] <= max_backtracks + 1)

    def body(ls):
        w_t, alpha = trial(ls["j"], ls["psi_full"])
        xs, c, psi = evaluate(w_t)
        merit = c + rho * jnp.sum(jnp.abs(psi))
        ok = jnp.isfinite(merit) & jnp.all(jnp.isfinite(xs)) & (merit <= merit0 + 1e-4 * alpha * slope)
        psi_full = jnp.where(ls["j"] == 0, psi, ls["psi_full"])
        return dict(j=ls["j"] + 1, ok=ok, w=w_t, xs=xs, c=c, psi_full=jnp.where(jnp.isfinite(psi_full), psi_full, 0.0))

    init = dict(j=jnp.asarray(0), ok=jnp.asarray(False), w=wf, xs=xs, c=merit0, psi_full=jnp.zeros_like(m.psi))
    ls = jax.lax.while_loop(cond, body, init)
    return ls["ok"], ls["w"], ls["xs"], ls["c"]


def solve_direct(problem: ocp.Problem, w0: Array, options: DirectTranscription = DirectTranscription()) -> DirectResult:
    """Solve the transcribed NLP from the knot torques ``w0`` (K, n), ``K = options.knots``.

    Each iteration: the model at the current point (derivatives, multipliers of the SQP
    step), the convergence test there, then the step.  The result is the last point where
    the model was evaluated (states, costates and multipliers consistent).  Jittable and
    vmappable (``lax.while_loop``: a vmapped batch runs until its slowest lane)."""
    opt = options
    shape = w0.shape
    sub = opt.substeps

    def evaluate(wf):
        xs, c = rollout(problem, wf.reshape(shape), sub)
        return xs, c, ocp.terminal_function(problem, xs[-1])

    def cond(s):
        return ~s["done"] & (s["it"] < opt.max_iterations)

    def body(s):
        wf, xs, c, rho = s["w"], s["xs"], s["c"], s["rho"]
        m = _model(problem, wf.reshape(shape), xs, s["nu"], sub)
        d, nu = _sqp_step(m, opt.eig_floor)
        lam = _adjoint(m.dx1[:, :, : problem.n_state], m.dc[:, : problem.n_state], m.psi_x.T @ nu)
        feas = jnp.max(jnp.abs(m.psi))
        stat = jnp.max(jnp.abs(m.g + m.jac.T @ nu)) / jnp.maximum(jnp.max(jnp.abs(m.g)), 1e-12)
        converged = (feas <= opt.tol) & (stat <= opt.stationarity_tol)
        finite = jnp.all(jnp.isfinite(d)) & jnp.all(jnp.isfinite(nu))
        rho = jnp.maximum(rho, 2.0 * jnp.max(jnp.abs(jnp.where(finite, nu, 0.0))) + 1e-12)
        l1 = jnp.sum(jnp.abs(m.psi))
        ok, w_new, xs_new, c_new = _line_search(
            evaluate, m, wf, xs, jnp.where(finite, d, 0.0), c + rho * l1, jnp.dot(m.g, d) - rho * l1, rho, opt.max_backtracks)
        stop = converged | ~finite | ~ok
        if opt.verbose:
            jax.debug.print("direct it {i}: cost {c:.10e} |psi| {f:.2e} stat {s:.2e} step ok {o} |d| {d:.2e}",
                            i=s["it"], c=c, f=feas, s=stat, o=ok, d=jnp.max(jnp.abs(d)))
        code = jnp.where(converged, DIRECT_RESULTS.successful, jnp.where(~finite, DIRECT_RESULTS.nonfinite,
                         jnp.where(~ok, DIRECT_RESULTS.line_search_failed, DIRECT_RESULTS.max_steps_reached)))
        return dict(w=jnp.where(stop, wf, w_new), xs=jnp.where(stop, xs, xs_new), c=jnp.where(stop, c, c_new), nu=nu, rho=rho,
                    it=s["it"] + 1, done=stop, code=code, feas=feas, stat=stat, lam=lam,
                    w_m=wf, xs_m=xs, c_m=c)

    wf0 = w0.reshape(-1)
    xs0, c0, _ = evaluate(wf0)
    nx = problem.n_state
    zero = jnp.zeros((), w0.dtype)
    init = dict(w=wf0, xs=xs0, c=c0, nu=jnp.zeros(problem.n_terminal, w0.dtype), rho=zero, it=jnp.asarray(0),
                done=jnp.asarray(False), code=jnp.asarray(DIRECT_RESULTS.max_steps_reached), feas=zero + jnp.inf,
                stat=zero + jnp.inf, lam=jnp.zeros((shape[0], nx), w0.dtype), w_m=wf0, xs_m=xs0, c_m=c0)
    s = jax.lax.while_loop(cond, body, init)
    return DirectResult(t=knot_times(problem, shape[0]), x=s["xs_m"], u=s["w_m"].reshape(shape), lam=s["lam"], nu=s["nu"],
                        cost=s["c_m"], constraint=s["feas"], stationarity=s["stat"], iterations=s["it"] - 1,
                        result=s["code"])


# --- initial torques and the entry point ---------------------------------------------------


def straight_line_torques(problem: ocp.Problem, knots: int, steps: int = 100) -> Array:
    """The straight-line reference torques (spec §3) interpolated onto the knots (K, n)."""
    sys = problem.system
    q0 = problem.x0[: sys.n_q]
    ref = straight_line(sys, q0, end_effector_position(sys, q0), problem.goal, problem.duration, steps=steps)
    t = knot_times(problem, knots)
    return jax.vmap(lambda col: jnp.interp(t, ref.t, col), in_axes=1, out_axes=1)(ref.u)


def direct_guess(problem: ocp.Problem, options: DirectTranscription = DirectTranscription(), w0: Array | None = None):
    """The shooting guess ``z0 = [lam(t0), nu]`` (2 n_q + n_psi,) from the direct solution.

    ``w0``: initial knot torques (K, n); default the straight-line torques.  Returns
    ``(z0, result)`` with the :class:`DirectResult`; check ``result.result ==
    DIRECT_RESULTS.successful`` (the guess of an unconverged NLP may still be useful).
    Jittable and vmappable over problems (``options`` static)."""
    validate_problem(problem, options)
    if w0 is not None and tuple(w0.shape) != (options.knots, problem.system.n_joints):
        raise ValueError(f"w0 must have shape (knots, n_joints) = {(options.knots, problem.system.n_joints)}, got {tuple(w0.shape)}")
    if w0 is None:
        w0 = straight_line_torques(problem, options.knots)
    res = solve_direct(problem, w0, options)
    return jnp.concatenate([res.lam[0], res.nu]), res


def validate_problem(problem: ocp.Problem, options: DirectTranscription) -> None:
    """Shape checks (static, so they run under jit too)."""
    nx = problem.n_state
    if problem.x0.shape[-1] != nx:
        raise ValueError(f"x0 must have {nx} entries (2 n_q) for {problem.system.name}, got shape {problem.x0.shape}")
    if problem.goal.shape[-1] != problem.system.n_task:
        raise ValueError(f"goal must have {problem.system.n_task} coordinates, got shape {problem.goal.shape}")
    if not isinstance(options, DirectTranscription):
        raise ValueError(f"options must be a DirectTranscription, got {type(options).__name__}")
