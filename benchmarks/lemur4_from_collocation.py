"""lemur4 paper case: ffjax's single shooting warm-started from a CasADi + IPOPT collocation
(spec §6: a direct transcription reaches the optimum; the straight-line costate guess does
not).  The collocation's states and torques (nodes and midpoints, 100 Hermite-Simpson
intervals) go through ``guess.linear_adjoint_guess`` (costates from the linear adjoint
along that trajectory, ``nu`` fitted to its torques); single shooting then solves the
necessary conditions to 1e-9 and ``solution.extremal_record`` gives the cost and the
open-loop replay, as ``ffjax.solve`` reports them.  Needs the ``bench`` extra (casadi).

    PYTHONPATH=. .venv/bin/python benchmarks/lemur4_from_collocation.py [--steps 200 400]

Measured 2026-12-14 (2-core CPU): collocation 0.131795 (68.8 % below the straight line's
0.42265), 57 IPOPT iterations, 145 s with the build.  Shooting from the linear-adjoint guess
along it (200 steps) did NOT converge: 29 LM iterations, residual 6.3, the last iterate's
cost 1.51 (224 s with compile).  The linear adjoint integrated backward on the 201
collocation samples is not an accurate costate here; the next try is IPOPT's multipliers
of the collocation defects as the costates (spec §6), not written yet.
"""

from __future__ import annotations

import argparse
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

from ffjax import shooting  # noqa: E402
from ffjax import solution as fs  # noqa: E402
from ffjax.guess import linear_adjoint_guess  # noqa: E402
from ffjax.system import lemur4  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--intervals", type=int, default=100)
    ap.add_argument("--steps", type=int, nargs="+", default=[200])
    args = ap.parse_args()
    system = lemur4()
    start, goal = np.array([0.8, -0.1, 0.4]), np.array([0.8, -0.1, 0.6])
    x0, ref = straight(system, start, goal)
    t0 = time.perf_counter()
    col = Collocation(CasadiModel(system), 4.0, args.intervals)
    r = col.solve(x0, goal, col.guess(*(np.asarray(a) for a in (ref.t, ref.q, ref.qd, ref.u))))
    s = col.unpack(r["w"])
    out = dict(date=time.strftime("%Y-%m-%d %H:%M"), cost_straight=float(ref.cost),
               collocation=dict(intervals=args.intervals, cost=r["cost"], success=r["success"], iterations=r["iterations"],
                                wall_s=time.perf_counter() - t0), shooting=[])
    print(json.dumps(out["collocation"]), flush=True)
    tt = np.concatenate([col.t, col.tm])
    order = np.argsort(tt, kind="stable")
    t = jnp.asarray(tt[order])
    x = jnp.asarray(np.concatenate([s["X"], s["XM"]], axis=1)[:, order].T)
    u = jnp.asarray(np.concatenate([s["U"], s["UM"]], axis=1)[:, order].T)
    problem = fs.make_problem(system, jnp.asarray(x0), jnp.asarray(goal), 4.0)
    z0 = jax.jit(lambda: linear_adjoint_guess(problem, t, x, u))()
    for steps in args.steps:
        t1 = time.perf_counter()
        root = jax.jit(lambda z: shooting.solve_shooting(problem, z, steps))(z0)
        jax.block_until_ready(root.z)
        t_shoot = time.perf_counter() - t1
        _, cost, peak, pos, vel, traj = jax.jit(lambda z: fs.extremal_record(problem, z[: problem.n_state], steps, 2))(root.z)
        ok = int(root.result) == 0 and float(root.residual) <= 1e-9 and float(pos) <= 1e-6 and float(vel) <= 1e-6
        row = dict(steps=steps, converged=bool(ok), result=shooting.RESULTS.names[int(root.result)],
                   residual=float(root.residual), iterations=int(root.iterations),
                   cost_optimal=float(cost) if ok else None, reduction=(1 - float(cost) / float(ref.cost)) if ok else None,
                   cost_last_iterate=float(cost), peak_torque=float(peak), openloop_position_error=float(pos),
                   openloop_velocity_error=float(vel), shoot_wall_s_with_compile=t_shoot,
                   theta1_range=float(np.ptp(np.asarray(traj.q[:, 6]))), theta3_range=float(np.ptp(np.asarray(traj.q[:, 8]))))
        print(json.dumps(row), flush=True)
        out["shooting"].append(row)
        z0 = root.z
    with open(os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "lemur4_from_collocation.json"), "w") as fh:
        json.dump(out, fh, indent=2)


if __name__ == "__main__":
    main()
