"""One SQP iteration of the in-library collocation (``ffjax/collocation.py``): where its
time goes, and the library's methods against the ones they replaced, in the same run.

    PYTHONPATH=. .venv/bin/python benchmarks/collocation_bench.py [--system lemur4]
        [--intervals 100] [--repeats 3] [--out benchmarks/results/collocation_bench_cpu.json]

At the straight-line guess of the paper case (spec §4; planar2: the README's example pair)
with seeded random multipliers, each part of an iteration alone:

* the derivatives (cost, gradient, constraints, Jacobian, Lagrangian Hessian:
  ``_derivatives``: scalarized point functions at the nodes and midpoints, put together by
  the chain rule) against the same with the plain dynamics differentiated per interval
  (the method before 2026-12-21, written out here);
* its Hessian (blocks of single dynamics evaluations at the
  nodes and midpoints) against the baseline that differenced whole intervals (central
  differences of each interval Lagrangian's gradient, 2 (2 n_x + 3 n_u) gradients of three
  dynamics evaluations per interval; the method before 2026-12-18, written out here);
* the null space and the reduced Hessian's eigenvalues (the inertia control);
* the Newton step by the null-space method (``_newton_step``) against a dense LU of the
  whole KKT matrix with the same inertia correction and one refinement (the method before
  2026-12-18, written out here).

Compile time apart (``lower().compile()``); run time the least of ``--repeats`` calls; the
largest differences between each pair of methods' results.  One OpenBLAS thread, as the
command line sets it (``ffjax.cli.serial_lapack``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

from ffjax.cli import large_thread_stacks, serial_lapack

large_thread_stacks()
serial_lapack()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.scipy.linalg import lu_factor, lu_solve  # noqa: E402

from ffjax import collocation as co  # noqa: E402
from ffjax import collocation_stage as cs  # noqa: E402
from ffjax import ocp  # noqa: E402
from ffjax import solution as fs  # noqa: E402
from ffjax.constant import Constant  # noqa: E402
from ffjax.ik import inverse_kinematics  # noqa: E402
from ffjax.shooting import value_and_jacobian  # noqa: E402
from ffjax.system import preset  # noqa: E402

PAIRS = {"planar2": ([0.5, 0.3], [0.8, 0.6]), "lemur4": ([0.8, -0.1, 0.4], [0.8, -0.1, 0.6])}


def hessian_by_intervals(problem, w, mu, intervals):
    """Baseline: the Lagrangian's Hessian (over the extended unknowns, psi's term left
    out) from central differences of each interval Lagrangian's reverse-mode gradient."""
    nx, _, _, n_ext = co._sizes(problem, intervals)
    h, t = co._mesh(problem, intervals)
    idx = co._slices(problem, intervals)
    v = co._extended(problem, w)[idx]
    nv = v.shape[1]

    def local(tk, vk, mk):
        def lagrangian(vv):
            defect, cost = co._interval(problem, h, tk, vv)
            return cost + jnp.dot(mk, defect)

        eps = co.HESSIAN_STEP * jnp.maximum(1.0, jnp.abs(vk))
        rows = jax.vmap(lambda e: jax.grad(lagrangian)(vk + e))(jnp.concatenate([jnp.diag(eps), -jnp.diag(eps)]))
        diff = (rows[:nv] - rows[nv:]) / (2.0 * eps[:, None])
        return 0.5 * (diff + diff.T)

    hess = jax.vmap(local)(t, v, mu)
    return jnp.zeros((n_ext, n_ext), w.dtype).at[idx[:, :, None], idx[:, None, :]].add(hess)


def derivatives_per_interval(problem, w, mu, nu, intervals):
    """Baseline: ``_derivatives`` before 2026-12-21, with the plain (unscalarized) dynamics:
    the Jacobian of each interval's ``[defect, cost]`` by forward mode over its 2 n_x + 3 n_u
    unknowns (three dynamics evaluations), the Hessian's blocks from separate ``vmap``-s of
    node Jacobians, midpoint Hessians and node Hessians (central differences of reverse-mode
    gradients)."""
    nx, nu_, block, n_ext = co._sizes(problem, intervals)
    h, t = co._mesh(problem, intervals)
    idx = co._slices(problem, intervals)
    v = co._extended(problem, w)[idx]

    def local(tk, vk):
        def stacked(vv):
            defect, cost = co._interval(problem, h, tk, vv)
            return jnp.concatenate([defect, cost[None]])

        val, jac = value_and_jacobian(stacked, vk)
        return val[:nx], val[nx], jac[:nx], jac[nx]

    defect, cost, jac, grad = jax.vmap(local)(t, v)
    x, u, um = co.unpack(problem, w, intervals)
    tn, y_nodes = jnp.arange(intervals + 1) * h, jnp.concatenate([x, u], 1)
    f, jf = jax.vmap(lambda y, tt: value_and_jacobian(lambda yy: ocp.dynamics(problem, yy[:nx], yy[nx:], tt), y))(
        y_nodes, tn)
    xm = 0.5 * (x[:-1] + x[1:]) + h / 8 * (f[:-1] - f[1:])

    def hessian(y, tt, covector):  # of covector . [f, L], by differences of its reverse-mode gradient
        return co._hessian_by_differences(jax.grad(lambda yy: jnp.dot(covector, co._point_values(problem, yy, tt))), y)

    cov_m = 4 * h / 6 * jnp.concatenate([-mu, jnp.ones((intervals, 1), w.dtype)], axis=1)
    grad_m, hess_m = jax.vmap(hessian)(jnp.concatenate([xm, um], 1), t + h / 2, cov_m)
    c = grad_m[:, :nx]
    pad = jnp.zeros((1, nx), w.dtype)
    beta = jnp.concatenate([-h / 6 * mu + h / 8 * c, pad]) + jnp.concatenate([pad, -h / 6 * mu - h / 8 * c])
    weight = h / 6 * jnp.ones(intervals + 1, w.dtype).at[1:-1].set(2.0)
    node_blocks = jax.vmap(hessian)(y_nodes, tn, jnp.concatenate([beta, weight[:, None]], axis=1))[1]
    mj = co._midpoint_jacobian(problem, h, jf, intervals)
    nodes = jnp.arange(intervals + 1)[:, None] * block + jnp.arange(nx + nu_)[None, :]
    hl = jnp.zeros((n_ext, n_ext), w.dtype).at[idx[:, :, None], idx[:, None, :]].add(
        jnp.einsum("kia,kij,kjb->kab", mj, hess_m, mj))
    hl = hl.at[nodes[:, :, None], nodes[:, None, :]].add(node_blocks)
    fin = slice(intervals * block, intervals * block + nx)
    x_n = co._extended(problem, w)[fin]
    psi_fn = lambda xx: ocp.terminal_function(problem, xx)  # noqa: E731
    psi, dpsi = psi_fn(x_n), jax.jacfwd(psi_fn)(x_n)
    hl = hl.at[fin, fin].add(jax.hessian(lambda xx: jnp.dot(nu, psi_fn(xx)))(x_n))
    g = jnp.zeros(n_ext, w.dtype).at[idx].add(grad)
    n_def = intervals * nx
    rows = jnp.arange(n_def).reshape(intervals, nx)
    a = jnp.zeros((n_def + psi.shape[0], n_ext), w.dtype).at[rows[:, :, None], idx[:, None, :]].set(jac)
    return jnp.sum(cost), g, jnp.concatenate([defect.ravel(), psi]), a.at[n_def:, fin].set(dpsi), hl


def dense_step(problem, intervals, kappa, g, c, a, hl):
    """Baseline: the same inertia correction, then a dense LU of the whole KKT matrix (with
    a -1e-14 scale (2, 2) block) and one step of refinement."""
    n_w, n_c = g.shape[0], c.shape[0]
    scale = jnp.maximum(jnp.max(jnp.abs(jnp.diag(hl))), 1e-12)
    delta = co._inertia_correction(problem, intervals, kappa, a, hl)[2]
    w_reg = hl + delta * jnp.eye(n_w, dtype=g.dtype)
    lu = lu_factor(jnp.block([[w_reg, a.T], [a, -1e-14 * scale * jnp.eye(n_c, dtype=g.dtype)]]))
    rhs = -jnp.concatenate([g, c])
    sol = lu_solve(lu, rhs)
    sol = sol + lu_solve(lu, rhs - jnp.concatenate([w_reg @ sol[:n_w] + a.T @ sol[n_w:], a @ sol[:n_w]]))
    return sol[:n_w], sol[n_w:]


def timed(fn, *args, repeats):
    t = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t
    out = jax.block_until_ready(compiled(*args))
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        best = min(best, time.perf_counter() - t)
    return out, dict(compile_s=round(compile_s, 2), run_s=round(best, 4))


def relative_difference(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--system", default="lemur4", choices=sorted(PAIRS))
    ap.add_argument("--intervals", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "collocation_bench_cpu.json"))
    args = ap.parse_args()
    system, n_int = preset(args.system), args.intervals
    start, goal = (np.asarray(v, float) for v in PAIRS[args.system])
    config = fs.SingleShooting(collocation_stage=cs.CollocationStage(collocation=co.Collocation(intervals=n_int)))
    static = fs._Static(Constant(system), 4.0, ocp.torque_norm, None, config)
    x0 = jnp.asarray(fs.validate_pairs(system, start[None], goal[None], 4.0)[0])
    d = jnp.asarray(4.0, jnp.float64)
    p = static.problem(x0, jnp.asarray(goal), duration=d)
    w, *_ = cs._guess(x0, jnp.asarray(start), jnp.asarray(goal), jnp.asarray(inverse_kinematics(system, goal)), static, d)
    rng = np.random.default_rng(0)
    mu = jnp.asarray(0.1 * rng.normal(size=(n_int, p.n_state)))
    nu = jnp.asarray(0.1 * rng.normal(size=p.n_terminal))
    nx, kappa, reps = p.n_state, co.Collocation().curvature, args.repeats
    rows = {}

    measured, rows["derivatives"] = timed(lambda w, mu, nu: co._derivatives(p, w, mu, nu, n_int), w, mu, nu,
                                          repeats=reps)
    before, rows["derivatives_per_interval (baseline)"] = timed(
        lambda w, mu, nu: derivatives_per_interval(p, w, mu, nu, n_int), w, mu, nu, repeats=reps)
    rows["derivatives_per_interval (baseline)"]["max_difference_relative"] = max(
        relative_difference(m, b) for m, b in zip(measured, before))
    _, g, c, a, hl = measured
    blocks, rows["hessian_by_blocks"] = timed(lambda w, mu: co._lagrangian_hessian(p, w, mu, n_int), w, mu, repeats=reps)
    whole, rows["hessian_by_intervals (baseline)"] = timed(lambda w, mu: hessian_by_intervals(p, w, mu, n_int), w, mu,
                                                           repeats=reps)
    rows["hessian_by_intervals (baseline)"]["max_difference_relative"] = relative_difference(blocks, whole)
    g, a, hl = g[nx:], a[:, nx:], hl[nx:, nx:]
    _, rows["null_space_and_reduced_eigenvalues"] = timed(
        lambda a, hl: jnp.linalg.eigvalsh((lambda z: z.T @ hl @ z)(co._null_space(a, p, n_int))), a, hl, repeats=reps)
    (dn, ln, *_), rows["newton_step_null_space"] = timed(
        lambda g, c, a, hl: co._newton_step(p, n_int, kappa, g, c, a, hl)[:2], g, c, a, hl, repeats=reps)
    (dd, ld), rows["newton_step_dense_lu (baseline)"] = timed(
        lambda g, c, a, hl: dense_step(p, n_int, kappa, g, c, a, hl), g, c, a, hl, repeats=reps)
    rows["newton_step_dense_lu (baseline)"].update(step_difference_relative=relative_difference(dn, dd),
                                                   multiplier_difference_relative=relative_difference(ln, ld))
    ratio = dict(
        derivatives=rows["derivatives_per_interval (baseline)"]["run_s"] / rows["derivatives"]["run_s"],
        hessian=rows["hessian_by_intervals (baseline)"]["run_s"] / rows["hessian_by_blocks"]["run_s"],
        newton_step=rows["newton_step_dense_lu (baseline)"]["run_s"] / rows["newton_step_null_space"]["run_s"])
    out = dict(system=args.system, intervals=n_int, unknowns=int(g.shape[0]), constraints=int(c.shape[0]),
               machine=f"{platform.machine()} {os.cpu_count()} cores", jax=jax.__version__,
               device=str(jax.devices()[0]), parts=rows, baseline_over_library=ratio,
               date=time.strftime("%Y-%m-%d"))
    print(json.dumps(out, indent=1))
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
