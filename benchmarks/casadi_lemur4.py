"""lemur4 with CasADi + IPOPT direct collocation: the paper case (spec §4) on refined
meshes, an independent check of the optimum that ffjax's lemur4 solver does not reach yet.

    PYTHONPATH=. .venv/bin/python benchmarks/casadi_lemur4.py [--intervals 100 200 400] [--random 0]

Initial state from ``ffjax.ik.initial_state``; guess: ffjax's straight-line reference
(``t_a = T / 2``) on the mesh; Hermite-Simpson (``benchmarks/casadi_collocation.py``), each
mesh warm-started from the previous one's solution.  Spec §6: the optimum swings theta1
and theta3 by about 0.7 rad within 0.2 s near t = 2.95 s, so the cost is reported under
mesh refinement.  ``--random K`` adds K random pairs of the study box (seed 0, finest mesh,
straight-line guess): the first K pairs of ``ffjax study --system lemur4 --seed 0``
(``ffjax.study.random_pairs``), so rows compare with the study's.  Writes
``benchmarks/results/compare_lemur4_casadi.json`` (or ``--out``).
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

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from casadi_collocation import CasadiModel, Collocation, check_dynamics  # noqa: E402

from ffjax.ik import initial_state  # noqa: E402
from ffjax.reference import _reference_jit  # noqa: E402
from ffjax.study import random_pairs, reachable_pairs  # noqa: E402
from ffjax.system import lemur4  # noqa: E402


def straight(system, start, goal):
    x0 = initial_state(system, start)
    ref = _reference_jit(system, jnp.asarray(x0[: system.n_q]), jnp.asarray(start), jnp.asarray(goal), jnp.asarray(4.0))
    return x0, ref


def describe(col, w, nq):
    s = col.unpack(w)
    th = s["X"][6:nq, :]
    u = s["U"]
    k = int(np.argmax(np.max(np.abs(np.diff(th[[0, 2]], axis=1)), axis=0)))
    return dict(peak_torque=float(np.max(np.abs(u))), theta_final=th[:, -1].tolist(),
                theta_range=(th.max(axis=1) - th.min(axis=1)).tolist(), fastest_theta13_change_at_s=float(col.t[k]))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--intervals", type=int, nargs="+", default=[100, 200, 400])
    ap.add_argument("--random", type=int, default=0)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "results",
                                                  "compare_lemur4_casadi.json"))
    args = ap.parse_args()
    system = lemur4()
    model = CasadiModel(system)
    check = check_dynamics(system, model)
    res = dict(date=time.strftime("%Y-%m-%d %H:%M"), dynamics_check=check, paper_case=[], random=[],
               command="PYTHONPATH=. .venv/bin/python benchmarks/casadi_lemur4.py " + " ".join(sys.argv[1:]))
    start, goal = np.array([0.8, -0.1, 0.4]), np.array([0.8, -0.1, 0.6])
    x0, ref = straight(system, start, goal)
    res["cost_straight"] = float(ref.cost)
    print(json.dumps(check), "cost_straight", float(ref.cost), flush=True)
    out = args.out
    prev = None
    for n in args.intervals:
        col = Collocation(model, 4.0, n)
        t0 = time.perf_counter()
        if prev is None:
            w0 = col.guess(*(np.asarray(a) for a in (ref.t, ref.q, ref.qd, ref.u)))
        else:  # warm start: previous mesh's solution interpolated
            pc, ps = prev
            tt = np.concatenate([pc.t, pc.tm])
            o = np.argsort(tt, kind="stable")
            X = np.concatenate([ps["X"], ps["XM"]], axis=1)[:, o].T
            U = np.concatenate([ps["U"], ps["UM"]], axis=1)[:, o].T
            w0 = col.guess(tt[o], X[:, : model.nq], X[:, model.nq:], U)
        r = col.solve(x0, goal, w0)
        row = dict(intervals=n, n_var=col.n_var, build_s=col.build_s, cost=r["cost"], reduction=1 - r["cost"] / float(ref.cost),
                   success=r["success"], status=r["status"], iterations=r["iterations"], solve_s=r["solve_s"],
                   wall_with_guess_s=time.perf_counter() - t0, warm_start="straight line" if prev is None else "previous mesh",
                   **describe(col, r["w"], model.nq))
        print(json.dumps(row), flush=True)
        res["paper_case"].append(row)
        prev = (col, col.unpack(r["w"]))
        with open(out, "w") as fh:
            json.dump(res, fh, indent=2)
    if args.random:
        col = prev[0]
        for i, pair in enumerate(random_pairs("lemur4", args.random, 0)):
            st, go = pair[:3], pair[3:]
            row = dict(index=i, start=st.tolist(), goal=go.tolist(), reachable=bool(reachable_pairs(system, np.concatenate([st, go])[None])[0]))
            if row["reachable"]:
                x0, ref = straight(system, st, go)
                t0 = time.perf_counter()
                r = col.solve(x0, go, col.guess(*(np.asarray(a) for a in (ref.t, ref.q, ref.qd, ref.u))))
                row.update(cost_straight=float(ref.cost), singular=bool(ref.singular), cost=r["cost"],
                           reduction=1 - r["cost"] / float(ref.cost), success=r["success"], status=r["status"],
                           iterations=r["iterations"], solve_s=r["solve_s"], wall_s=time.perf_counter() - t0,
                           **describe(col, r["w"], model.nq))
            print(json.dumps(row), flush=True)
            res["random"].append(row)
            with open(out, "w") as fh:
                json.dump(res, fh, indent=2)


if __name__ == "__main__":
    main()
