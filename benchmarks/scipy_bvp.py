"""``scipy.integrate.solve_bvp`` on ffjax's necessary conditions (the Python counterpart of
the paper's bvp4c).

Unknowns: ``y = [x, lam]`` (2 * 2 n_q) on solve_bvp's mesh and the multipliers ``nu`` as its
unknown parameters ``p``.  Right-hand side: ffjax's state-costate system
(``ocp.extremal_rhs_function``, the scalarized jnp function), vmapped over the mesh and
``jax.jit``-compiled; its Jacobian ``d f / d y`` by forward differences of that jitted
function (``jacobian="fd"``, default) or by ``jax.jacfwd`` (``"jacfwd"``: exact, but on the
2-core CPU 20x slower per call and 8x slower to compile, see ``jac_cols``).  Boundary conditions ``x(0) = x0``, ``psi(x(tf)) = 0``,
``lam(tf) = (d psi/dx)^T nu`` (n + k = 2 n_x + n_psi equations) with their Jacobians by
``jax.jacfwd``.  The callbacks are compiled once per system (setup, timed apart); each
solve_bvp call then pays a jitted dispatch per callback.

Initial guess (timed with the solve): ffjax's straight-line reference for the states and
ffjax's linear-adjoint costate guess ``[lam0, nu]`` for the costates, the costate
trajectory being the extremal integrated forward from ``lam0`` (RK4) on the initial mesh.
"""

from __future__ import annotations

import functools
import time

import jax
import jax.numpy as jnp
import numpy as np
from scipy.integrate import solve_bvp

from ffjax import ocp
from ffjax.guess import linear_adjoint_guess
from ffjax.integrate import rk4
from ffjax.reference import straight_line
from ffjax.solution import make_problem
from ffjax.system import System


def boundary_conditions(system: System, duration: float):
    """``(ya, yb, nu, x0, goal) -> [x(0) - x0, psi(x(tf)), lam(tf) - (d psi/dx)^T nu]``."""
    nx = 2 * system.n_q

    def bc(ya, yb, nu, x0, goal):
        p = make_problem(system, x0, goal, duration)
        xf, lf = yb[:nx], yb[nx:]
        return jnp.concatenate([ya[:nx] - x0, ocp.terminal_function(p, xf), lf - ocp.transversality(p, xf, nu)])

    return bc


class BvpCallbacks:
    """jit-compiled, mesh-vectorized callbacks for one system and duration."""

    pad_mesh = True  # meshes padded to buckets: one compilation per bucket
    to_input = staticmethod(jnp.asarray)

    def __init__(self, system: System, duration: float, reference_steps: int = 100, jacobian: str = "fd"):
        self.system, self.duration = system, float(duration)
        nq = system.n_q
        self.nx = 2 * nq
        nx = self.nx
        zero_goal = jnp.zeros(system.n_task)
        self.base = base = make_problem(system, jnp.zeros(nx), zero_goal, duration)
        self.rhs1 = rhs1 = ocp.extremal_rhs_function(base)  # the scalarized (t, y) -> dy/dt

        def f_cols(t, y):  # y (2 nx, m)
            return jax.vmap(rhs1, in_axes=(0, 1), out_axes=1)(t, y)

        def jac_cols(t, y):  # (2 nx, 2 nx, m)
            if jacobian == "jacfwd":
                return jax.vmap(jax.jacfwd(rhs1, argnums=1), in_axes=(0, 1), out_axes=2)(t, y)
            # forward differences of the jitted f, one direction at a time (lax.map); on the
            # 2-core CPU jacfwd of the scalarized rhs measured 330 ms per call at 128 nodes
            # (105 s compile per mesh bucket), these 17 ms (13 s compile), 7e-9 relative apart
            eps = 1e-7 * jnp.maximum(1.0, jnp.abs(y))
            f0 = f_cols(t, y)

            def col(j):
                return (f_cols(t, y.at[j].add(eps[j])) - f0) / eps[j]

            return jnp.transpose(jax.lax.map(col, jnp.arange(y.shape[0])), (1, 0, 2))

        bc = boundary_conditions(system, duration)
        bc_jac = jax.jacfwd(bc, argnums=(0, 1, 2))

        def guess(x0, start, goal, t_mesh):
            p = make_problem(system, x0, goal, duration)
            ref = straight_line(system, x0[:nq], start, goal, p.duration, steps=reference_steps)
            z0 = linear_adjoint_guess(p, ref.t, jnp.concatenate([ref.q, ref.qd], axis=1), ref.u)
            y0 = jnp.concatenate([x0, z0[:nx]])
            # costate trajectory: the extremal from lam0, RK4 on the mesh
            n_sub = 4

            def step(y, k):
                y1 = rk4(rhs1, y, t_mesh[k], t_mesh[k + 1], n_sub)
                return y1, y1

            _, ys = jax.lax.scan(step, y0, jnp.arange(t_mesh.shape[0] - 1))
            ys = jnp.concatenate([y0[None], ys])
            xs = jnp.concatenate([jax.vmap(lambda tt: jnp.interp(tt, ref.t, ref.q[:, j]))(t_mesh) for j in range(nq)]
                                 + [jax.vmap(lambda tt: jnp.interp(tt, ref.t, ref.qd[:, j]))(t_mesh) for j in range(nq)])
            xs = xs.reshape(nx, -1)
            return jnp.concatenate([xs, ys[:, nx:].T]), z0[nx:], ref.cost, ref.singular

        def cost(t, y):
            u = jax.vmap(lambda yy, tt: ocp.optimal_control(base, yy[:nx], yy[nx:], tt), in_axes=(1, 0))(y, t)
            return 0.5 * jnp.sum(u * u, axis=1)

        self._f = jax.jit(f_cols)
        self._jac = jax.jit(jac_cols)
        self._bc = jax.jit(bc)
        self._bc_jac = jax.jit(bc_jac)
        self._guess = jax.jit(guess)
        self._cost = jax.jit(cost)

    def compile(self, buckets=(64, 128, 256), guess_nodes=41) -> float:
        """Trace and compile every callback: f and its Jacobian for each mesh bucket
        (:func:`bucket`), the guess for the initial mesh, the boundary conditions."""
        t0 = time.perf_counter()
        nx, sys = self.nx, self.system
        x0 = jnp.zeros(nx)
        for m in buckets:
            t = jnp.linspace(0, self.duration, m)
            y = jnp.ones((2 * nx, m))
            self._f(t, y).block_until_ready()
            self._jac(t, y).block_until_ready()
        jax.block_until_ready(self._guess(x0, jnp.zeros(sys.n_task), jnp.zeros(sys.n_task),
                                          jnp.linspace(0, self.duration, guess_nodes)))
        ya = jnp.ones(2 * nx)
        self._bc(ya, ya, jnp.ones(sys.n_task * 2), x0, jnp.zeros(sys.n_task)).block_until_ready()
        jax.block_until_ready(self._bc_jac(ya, ya, jnp.ones(sys.n_task * 2), x0, jnp.zeros(sys.n_task)))
        tt = jnp.linspace(0, self.duration, 2001)
        self._cost(tt, jnp.ones((2 * nx, 2001))).block_until_ready()
        return time.perf_counter() - t0


def bucket(m: int) -> int:
    """Mesh sizes are padded to powers of two (at least 64) so that the jitted callbacks
    compile once per bucket, not once per mesh size."""
    return max(64, 1 << (m - 1).bit_length())


def _pad(t, y):
    m, b = t.shape[0], bucket(t.shape[0])
    if b == m:
        return t, y
    return np.concatenate([t, np.full(b - m, t[-1])]), np.concatenate([y, np.repeat(y[:, -1:], b - m, axis=1)], axis=1)


class NumpyBvpCallbacks:
    """The same callbacks as :class:`BvpCallbacks` in plain numpy: the right-hand side, the
    boundary conditions, their Jacobian and the running cost are ffjax's scalar programs
    written out as numpy source (``benchmarks/numpy_codegen.py``), vectorized over the mesh
    (no padding to buckets); ``d f / d y`` by the same forward differences, all 2 n_x
    directions in one call over a mesh 2 n_x + 1 times as wide.  The guess (straight line,
    linear-adjoint costates, RK4 extremal on the initial mesh) stays ffjax's jitted one, so
    both formulations start from the same point; its time is reported apart (and its
    compilation is ``self.jitted.compile()``'s)."""

    pad_mesh = False
    to_input = staticmethod(np.asarray)

    def __init__(self, system: System, duration: float, reference_steps: int = 100):
        from numpy_codegen import numpy_function

        self.system, self.duration = system, float(duration)
        self.jitted = BvpCallbacks(system, duration, reference_steps)
        nx = 2 * system.n_q
        self.nx, nk = nx, system.n_task
        f64 = jnp.float64
        scalar, ny = jax.ShapeDtypeStruct((), f64), jax.ShapeDtypeStruct((2 * nx,), f64)
        base = self.jitted.base
        t0 = time.perf_counter()
        self.rhs, self.rhs_ops, _ = numpy_function(self.jitted.rhs1, scalar, ny)

        bc = boundary_conditions(system, duration)
        bc_avals = (ny, ny, jax.ShapeDtypeStruct((2 * nk,), f64), jax.ShapeDtypeStruct((nx,), f64),
                    jax.ShapeDtypeStruct((nk,), f64))
        self.bc, self.bc_ops, _ = numpy_function(bc, *bc_avals)
        self.bc_jac, self.bc_jac_ops, _ = numpy_function(jax.jacfwd(bc, argnums=(0, 1, 2)), *bc_avals)
        self.n_bc = jax.eval_shape(bc, *bc_avals).shape[0]

        def running_cost(t, yy):
            u = ocp.optimal_control(base, yy[:nx], yy[nx:], t)
            return 0.5 * jnp.sum(u * u)

        self.running, self.cost_ops, _ = numpy_function(running_cost, scalar, ny)
        self.generate_s = time.perf_counter() - t0
        self._guess = self.jitted._guess

    def _f(self, t, y):
        out = self.rhs(t, *y)
        return np.stack(np.broadcast_arrays(*out))

    def _jac(self, t, y):
        n, m = y.shape
        eps = 1e-7 * np.maximum(1.0, np.abs(y))
        wide = np.repeat(y[:, None, :], n + 1, axis=1)  # (n, n + 1, m): column 0 unperturbed
        wide[np.arange(n), np.arange(1, n + 1)] += eps
        f = self._f(np.tile(t, n + 1), wide.reshape(n, -1)).reshape(n, n + 1, m)
        return (f[:, 1:] - f[:, :1]) / eps[None]  # (n, n, m): d f_i / d y_j

    def _bc(self, ya, yb, nu, x0, goal):
        return np.array(self.bc(*ya, *yb, *nu, *x0, *goal), dtype=np.float64)

    def _bc_jac(self, ya, yb, nu, x0, goal):
        flat = np.array(self.bc_jac(*ya, *yb, *nu, *x0, *goal), dtype=np.float64)
        n, ny, nn = self.n_bc, ya.shape[0], nu.shape[0]
        a, b = n * ny, 2 * n * ny
        return flat[:a].reshape(n, ny), flat[a:b].reshape(n, ny), flat[b:].reshape(n, nn)

    def _cost(self, t, y):
        return np.broadcast_to(self.running(t, *y)[0], t.shape)


def solve_pair(cb, x0, start, goal, nodes: int = 41, tol: float = 1e-6, max_nodes: int = 20000) -> dict:
    """One pair: guess, solve_bvp, cost by Simpson's rule on the interpolant (2001 points).
    ``cb``: :class:`BvpCallbacks` or :class:`NumpyBvpCallbacks`."""
    t0 = time.perf_counter()
    to, pad = cb.to_input, cb.pad_mesh
    x0j, sj, gj = (jnp.asarray(a, dtype=jnp.float64) for a in (x0, start, goal))
    x0c, gc = to(x0j), to(gj)
    t_mesh = np.linspace(0.0, cb.duration, nodes)
    y0, nu0, cost_s, sing = (np.asarray(a) for a in cb._guess(x0j, sj, gj, jnp.asarray(t_mesh)))
    t_guess = time.perf_counter() - t0
    counts = dict(f=0, jac=0, bc=0)

    def fun(t, y, p):
        counts["f"] += 1
        m = t.shape[0]
        tp, yp = _pad(t, y) if pad else (t, y)
        return np.asarray(cb._f(to(tp), to(yp)))[:, :m]

    def fun_jac(t, y, p):
        counts["jac"] += 1
        m = t.shape[0]
        tp, yp = _pad(t, y) if pad else (t, y)
        return np.asarray(cb._jac(to(tp), to(yp)))[:, :, :m], np.zeros((y.shape[0], p.shape[0], m))

    def bc(ya, yb, p):
        counts["bc"] += 1
        return np.asarray(cb._bc(to(ya), to(yb), to(p), x0c, gc))

    def bc_jac(ya, yb, p):
        return tuple(np.asarray(a) for a in cb._bc_jac(to(ya), to(yb), to(p), x0c, gc))

    res = solve_bvp(fun, bc, t_mesh, y0, p=nu0, fun_jac=fun_jac, bc_jac=bc_jac, tol=tol, max_nodes=max_nodes)
    tt = np.linspace(0.0, cb.duration, 2001)
    lu = np.asarray(cb._cost(to(tt), to(res.sol(tt))))
    hstep = tt[1] - tt[0]
    cost = hstep / 3 * (lu[0] + lu[-1] + 4 * lu[1:-1:2].sum() + 2 * lu[2:-1:2].sum())
    wall = time.perf_counter() - t0
    return dict(cost=float(cost), cost_straight=float(cost_s), singular=bool(sing), success=bool(res.success),
                status=int(res.status), message=res.message, nodes=int(res.x.shape[0]),
                max_rms_residual=float(np.max(res.rms_residuals)), bc_residual=float(np.max(np.abs(
                    bc(res.y[:, 0], res.y[:, -1], res.p)))), guess_s=t_guess, wall_s=wall, callbacks=counts)
