"""lemur4 paper case: ffjax's shooting warm-started from a CasADi + IPOPT collocation
(spec §6: a direct transcription with its NLP multipliers as costates reaches the optimum;
the straight-line costate guess does not).  Needs the ``bench`` extra (casadi).

    PYTHONPATH=. .venv/bin/python benchmarks/lemur4_from_collocation.py [--method multiple --steps 400 --segments 40]

The collocation (100 Hermite-Simpson intervals) gives states and torques at its nodes and
midpoints and IPOPT's multipliers: ``lam(t0)`` = minus the multiplier of the initial-state
constraint, ``nu`` = the multipliers of psi (checked on planar2: equal to ffjax's converged
unknowns to 5 digits), and the costates on the intervals = minus the defect multipliers.
``--method single``: single shooting from ``[lam(t0), nu]``; ``--method multiple``
(:mod:`ffjax.multiple_shooting`): the states and costates at ``--segments`` uniform nodes.
``--graded``: node times equidistributing the growth rate of the state-costate flow
(``multiple_shooting.segment_growth_rates`` at the guess on uniform nodes).  ``--restarts``:
repeated solves from the last iterate, each saved to ``results/lemur4_ms[_graded].npz``
(``benchmarks/lemur4_check_solution.py`` re-checks it from scratch).
``--guess linear_adjoint``: the costates from the linear adjoint along the collocation
trajectory instead of the multipliers.  The record (cost, open-loop replay) is
``solution.extremal_record`` as ``ffjax.solve`` reports it (per segment for multiple
shooting).  Writes ``benchmarks/results/lemur4_from_collocation_<method>.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(__file__))
from casadi_collocation import CasadiModel, Collocation  # noqa: E402
from casadi_lemur4 import straight  # noqa: E402

from ffjax import multiple_shooting as ms  # noqa: E402
from ffjax import ocp, shooting  # noqa: E402
from ffjax import solution as fs  # noqa: E402
from ffjax.guess import linear_adjoint_costates  # noqa: E402
from ffjax.system import lemur4  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--intervals", type=int, default=100)
    ap.add_argument("--method", choices=["single", "multiple"], default="multiple")
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--segments", type=int, default=40)
    ap.add_argument("--max-iterations", type=int, default=40)
    ap.add_argument("--guess", choices=["multipliers", "linear_adjoint"], default="multipliers")
    ap.add_argument("--restarts", type=int, default=1,
                    help="multiple shooting: up to this many solves of --max-iterations each, every one from the "
                         "last iterate with the damping reset; the iterate is saved after each")
    ap.add_argument("--exact-restarts", type=int, default=0,
                    help="the last this many restarts use the exact forward-mode Jacobian (on lemur4 the "
                         "forward differences stall at a residual of about 2e-8)")
    ap.add_argument("--graded", action="store_true",
                    help="nodes equidistributing the flow's growth rate, measured at the guess on uniform nodes")
    args = ap.parse_args()
    system = lemur4()
    start, goal = np.array([0.8, -0.1, 0.4]), np.array([0.8, -0.1, 0.6])
    x0, ref = straight(system, start, goal)
    t0 = time.perf_counter()
    col = Collocation(CasadiModel(system), 4.0, args.intervals)
    r = col.solve(x0, goal, col.guess(*(np.asarray(a) for a in (ref.t, ref.q, ref.qd, ref.u))))
    s = col.unpack(r["w"])
    out = dict(date=time.strftime("%Y-%m-%d %H:%M"), command="PYTHONPATH=. python benchmarks/lemur4_from_collocation.py "
               + " ".join(sys.argv[1:]), cost_straight=float(ref.cost), guess=args.guess, method=args.method,
               collocation=dict(intervals=args.intervals, cost=r["cost"], success=r["success"], iterations=r["iterations"],
                                wall_s=time.perf_counter() - t0))
    print(json.dumps(out["collocation"]), flush=True)
    problem = fs.make_problem(system, jnp.asarray(x0), jnp.asarray(goal), 4.0)
    nx = problem.n_state
    tt = np.concatenate([col.t, col.tm])
    order = np.argsort(tt, kind="stable")
    t = jnp.asarray(tt[order])
    x = jnp.asarray(np.concatenate([s["X"], s["XM"]], axis=1)[:, order].T)
    u = jnp.asarray(np.concatenate([s["U"], s["UM"]], axis=1)[:, order].T)
    if args.guess == "multipliers":
        z = col.costate_guess(r["lam_g"])
        nu = jnp.asarray(z[nx:])
        lam_f = np.asarray(ocp.transversality(problem, x[-1], nu))
        t_lam = np.concatenate([[0.0], col.tm, [problem.duration]])
        lam_s = np.concatenate([z[None, :nx], col.defect_costates(r["lam_g"]), lam_f[None]])
        lam = jnp.asarray(np.stack([np.interp(np.asarray(t), t_lam, lam_s[:, j]) for j in range(nx)], axis=1))
    else:
        lam, nu = jax.jit(lambda: linear_adjoint_costates(problem, t, x, u))()
    solver = shooting.LevenbergMarquardt(initial_damping=1e-6, line_search=False, max_iterations=args.max_iterations)
    fractions = None
    if args.method == "multiple" and args.graded:
        z_u = ms.node_guess(problem, t, x, lam, nu, args.segments)
        fractions = jax.jit(lambda zz: ms.graded_fractions(problem, zz, args.segments, args.steps))(z_u)
        out["node_times"] = (np.asarray(fractions) * 4.0).round(4).tolist()
    t1 = time.perf_counter()
    total = 0
    if args.method == "single":
        z0 = jnp.concatenate([lam[0], nu])
        root = jax.jit(lambda zz: shooting.solve_shooting(problem, zz, args.steps, solver))(z0)
        nodes = None
    else:
        z0 = ms.node_guess(problem, t, x, lam, nu, args.segments, fractions)
        exact = dataclasses.replace(solver, difference_jacobian=False)
        run_fd = jax.jit(lambda zz: ms.solve_multiple_shooting(problem, zz, args.segments, args.steps, solver, fractions))
        run_ad = jax.jit(lambda zz: ms.solve_multiple_shooting(problem, zz, args.segments, args.steps, exact, fractions))
        frac_saved = ms.node_times(problem, args.segments, fractions) / problem.duration
        out["restarts"] = []
        for i in range(args.restarts):
            root = (run_ad if i >= args.restarts - args.exact_restarts else run_fd)(z0)
            total += int(root.iterations)
            out["restarts"].append(dict(result=shooting.RESULTS.names[int(root.result)], residual=float(root.residual),
                                        iterations=int(root.iterations), wall_s=time.perf_counter() - t1))
            print(json.dumps(out["restarts"][-1]), flush=True)
            np.savez(os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "lemur4_ms_graded.npz"
                                  if args.graded else "lemur4_ms.npz"), z=np.asarray(root.z), fractions=np.asarray(frac_saved),
                     steps=args.steps, segments=args.segments, start=start, goal=goal, duration=4.0, iterations=total)
            if int(root.result) == shooting.RESULTS.successful or not np.all(np.isfinite(np.asarray(root.z))):
                break
            z0 = root.z
        nodes = ms.unknowns_to_nodes(problem, root.z, args.segments)[0]
    jax.block_until_ready(root.z)
    t_shoot = time.perf_counter() - t1
    lam0 = root.z[:nx]
    t_nodes = None if nodes is None else ms.node_times(problem, args.segments, fractions)
    _, cost, peak, pos, vel, traj = jax.jit(lambda l0, y: fs.extremal_record(problem, l0, args.steps, 2, y, t_nodes))(
        lam0, nodes)
    config = fs.SingleShooting()  # the tolerances ffjax.solve applies
    ok = (int(root.result) == 0 and float(root.residual) <= config.root.tol and float(pos) <= config.check_tol
          and float(vel) <= config.check_tol)
    out["shooting"] = dict(steps=args.steps, segments=args.segments if nodes is not None else 1, graded=args.graded,
                           converged=bool(ok),
                           result=shooting.RESULTS.names[int(root.result)], residual=float(root.residual),
                           iterations=total if nodes is not None else int(root.iterations), cost_optimal=float(cost) if ok else None,
                           reduction=(1 - float(cost) / float(ref.cost)) if ok else None, cost_last_iterate=float(cost),
                           peak_torque=float(peak), openloop_position_error=float(pos), openloop_velocity_error=float(vel),
                           wall_s_with_compile=t_shoot, theta1_range=float(np.ptp(np.asarray(traj.q[:, 6]))),
                           theta3_range=float(np.ptp(np.asarray(traj.q[:, 8]))))
    print(json.dumps(out["shooting"]), flush=True)
    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", f"lemur4_from_collocation_{args.method}.json")
    with open(path, "w") as fh:
        json.dump(out, fh, indent=2)


if __name__ == "__main__":
    main()
