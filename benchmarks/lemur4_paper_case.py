"""lemur4 paper case (spec §4): direct-transcription warm start, then single shooting.

    PYTHONPATH=. .venv/bin/python benchmarks/lemur4_paper_case.py [--knots 201] [--substeps 1]
        [--steps 200 400 800] [--pairs N] [--seed S]

Prints and writes ``benchmarks/results/lemur4_paper_case.json``: the direct solve (cost,
constraint, stationarity, iterations, compile and run times), the shooting from its guess
(residual, iterations, cost_optimal, open-loop replay errors) at each RK4 step count, the
straight-line cost and the reduction, the theta1/theta3 swing, and optionally the same on
random pairs of the study box with the straight-line (linear-adjoint) guess for comparison.
Compilation is timed apart from execution (``lower().compile()``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import ffjax  # noqa: E402
from ffjax import direct, shooting  # noqa: E402
from ffjax import solution as fs  # noqa: E402
from ffjax import ocp  # noqa: E402
from ffjax.guess import linear_adjoint_guess  # noqa: E402
from ffjax.ik import initial_state  # noqa: E402
from ffjax.kinematics import end_effector_position  # noqa: E402
from ffjax.reference import straight_line  # noqa: E402
from ffjax.solution import make_problem  # noqa: E402

START = np.array([0.8, -0.1, 0.4])
GOAL = np.array([0.8, -0.1, 0.6])
T = 4.0


def timed_compile(fun, *args):
    t = time.perf_counter()
    compiled = jax.jit(fun).lower(*args).compile()
    return compiled, time.perf_counter() - t


def timed_run(compiled, *args):
    t = time.perf_counter()
    out = jax.block_until_ready(compiled(*args))
    return out, time.perf_counter() - t


def extremal_check(problem: ocp.Problem, z: jax.Array, steps: int):
    """Cost, trajectory and open-loop replay (twice the steps) of the extremal from ``z``,
    by ``solution.extremal_record`` (what ``ffjax.solve`` reports)."""
    _, cost, _, pos, vel, traj = fs.extremal_record(problem, z[: problem.n_state], steps, 2)
    return cost, pos, vel, traj.t, jnp.concatenate([traj.q, traj.qd], axis=1), traj.u


def swing(t, x, nq_base=6):
    """Largest change of theta1 and theta3 within any 0.2 s window, and when."""
    t = np.asarray(t)
    th1, th3 = np.asarray(x)[:, nq_base], np.asarray(x)[:, nq_base + 2]
    k = max(1, int(round(0.2 / (t[1] - t[0]))))
    d1, d3 = th1[k:] - th1[:-k], th3[k:] - th3[:-k]
    i = int(np.argmax(np.abs(d1)))
    return dict(theta1_range=[float(th1.min()), float(th1.max())], theta3_range=[float(th3.min()), float(th3.max())],
                max_theta1_change_in_0p2s=float(d1[i]), theta3_change_same_window=float(d3[i]),
                window_start_s=float(t[i]), final_joint_rates=np.asarray(x)[-1, 16:20].tolist())


def solve_pair(system, start, goal, options, steps_list, root, compiled_cache):
    """Direct guess, shooting at each step count; straight-line guess at the first."""
    x0 = initial_state(system, start)
    p = make_problem(system, x0, goal, T)
    out = dict(start=list(map(float, start)), goal=list(map(float, goal)))
    ref = ffjax.reference(system, start, goal, T)
    out["cost_straight"] = ref["cost_straight"]

    key = "direct"
    if key not in compiled_cache:
        compiled_cache[key], out["direct_compile_s"] = timed_compile(lambda pp: direct.direct_guess(pp, options), p)
    (z0, res), out["direct_run_s"] = timed_run(compiled_cache[key], p)
    out["direct"] = dict(result=direct.DIRECT_RESULTS.names[int(res.result)], cost=float(res.cost),
                         constraint=float(res.constraint), stationarity=float(res.stationarity),
                         iterations=int(res.iterations), knots=options.knots, substeps=options.substeps)
    out["direct_swing"] = swing(res.t, res.x)
    runs = []
    z = z0
    for steps in steps_list:
        key = ("shoot", steps)
        r = dict(steps=steps)
        if key not in compiled_cache:
            compiled_cache[key], r["compile_s"] = timed_compile(lambda pp, zz: shooting.solve_shooting(pp, zz, steps, root), p, z)
        root_res, r["run_s"] = timed_run(compiled_cache[key], p, z)
        r.update(result=shooting.RESULTS.names[int(root_res.result)], residual=float(root_res.residual),
                 iterations=int(root_res.iterations))
        key = ("check", steps)
        if key not in compiled_cache:
            compiled_cache[key], r["check_compile_s"] = timed_compile(lambda pp, zz: extremal_check(pp, zz, steps), p, root_res.z)
        (cost, pos, vel, t, x, u), _ = timed_run(compiled_cache[key], p, root_res.z)
        conv = (int(root_res.result) == 0) & (float(root_res.residual) <= 1e-9) & (float(pos) <= 1e-6) & (float(vel) <= 1e-6)
        r.update(converged=bool(conv), cost_optimal=float(cost) if conv else None, cost_last_iterate=float(cost),
                 openloop_position_error=float(pos), openloop_velocity_error=float(vel),
                 peak_torque=float(np.max(np.abs(np.asarray(u)))))
        if conv and ref["cost_straight"]:
            r["reduction"] = 1.0 - float(cost) / ref["cost_straight"]
            r["swing"] = swing(t, x)
            z = root_res.z  # warm start the next step count
        runs.append(r)
    out["shooting"] = runs
    return out, p


def straight_guess_run(p, steps, root, compiled_cache):
    """Single shooting from the straight-line linear-adjoint guess (what ffjax.solve does)."""
    sys = p.system
    nq = sys.n_q

    def guess(pp):
        q0 = pp.x0[:nq]
        ref = straight_line(sys, q0, end_effector_position(sys, q0), pp.goal, pp.duration, steps=100)
        return linear_adjoint_guess(pp, ref.t, jnp.concatenate([ref.q, ref.qd], axis=1), ref.u)

    if "guess" not in compiled_cache:
        compiled_cache["guess"], _ = timed_compile(guess, p)
    z0, _ = timed_run(compiled_cache["guess"], p)
    key = ("shoot", steps)
    if key not in compiled_cache:
        compiled_cache[key], _ = timed_compile(lambda pp, zz: shooting.solve_shooting(pp, zz, steps, root), p, z0)
    res, run_s = timed_run(compiled_cache[key], p, z0)
    key = ("check", steps)
    if key not in compiled_cache:
        compiled_cache[key], _ = timed_compile(lambda pp, zz: extremal_check(pp, zz, steps), p, res.z)
    (cost, pos, vel, *_), _ = timed_run(compiled_cache[key], p, res.z)
    conv = (int(res.result) == 0) & (float(res.residual) <= 1e-9) & (float(pos) <= 1e-6) & (float(vel) <= 1e-6)
    return dict(result=shooting.RESULTS.names[int(res.result)], residual=float(res.residual), iterations=int(res.iterations),
                converged=bool(conv), cost_optimal=float(cost) if conv else None, run_s=run_s)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--knots", type=int, default=201)
    ap.add_argument("--substeps", type=int, default=1)
    ap.add_argument("--steps", type=int, nargs="+", default=[200, 400, 800])
    ap.add_argument("--pairs", type=int, default=0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "lemur4_paper_case.json"))
    args = ap.parse_args()
    system = ffjax.lemur4()
    options = direct.DirectTranscription(knots=args.knots, substeps=args.substeps)
    root = shooting.LevenbergMarquardt()
    cache = {}
    t_all = time.perf_counter()
    paper, p = solve_pair(system, START, GOAL, options, args.steps, root, cache)
    paper["straight_guess"] = straight_guess_run(p, args.steps[0], root, cache)
    record = dict(machine=f"{platform.machine()} {os.cpu_count()}-core CPU, shared with other jobs (timings noisy)",
                  jax=jax.__version__, date=time.strftime("%Y-%m-%d"), paper_case=paper,
                  paper_reference=dict(cost_straight=11.4, cost_optimal=3.56, reduction=0.68))
    print(json.dumps(paper, indent=1), flush=True)
    if args.pairs:
        pairs = ffjax.study.random_pairs("lemur4", args.pairs, args.seed)
        rows = []
        for pr in pairs:
            row, p = solve_pair(system, pr[:3], pr[3:], options, args.steps[:1], root, cache)
            row["straight_guess"] = straight_guess_run(p, args.steps[0], root, cache)
            rows.append(row)
            print(json.dumps(row), flush=True)
        record["random_pairs"] = dict(n=args.pairs, seed=args.seed, rows=rows,
                                      n_converged_direct=sum(r["shooting"][0]["converged"] for r in rows),
                                      n_converged_straight=sum(r["straight_guess"]["converged"] for r in rows))
    record["wall_s"] = time.perf_counter() - t_all
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as fh:
        json.dump(record, fh, indent=1)
    print("wrote", args.out)


if __name__ == "__main__":
    main()
