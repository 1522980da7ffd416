"""lemur4 random pair 11 (seed 0): the multiple-shooting residual at the collocation stage's
start, its 40 graded nodes as the stage places them (states and costates linearly
interpolated between the collocation's samples) vs snapped to the collocation's midpoints
(the samples themselves), at 800 RK4 steps; then the same graded start after the SQP on
twice as many intervals (the stage's mesh refinement, forced: pair 11's mesh error 3.5e-4
is under ``mesh_tol``).  About 15 min on the 2-core CPU for the first two, 30-60 min more
for the refined mesh (its compilation and SQP).

    PYTHONPATH=. python benchmarks/lemur4_ms_start_residual.py

Writes ``benchmarks/results/lemur4_ms_start_residual.json``.
"""

import dataclasses
import json
import os
import time

from ffjax.cli import large_thread_stacks, serial_lapack

large_thread_stacks()
serial_lapack()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from ffjax import collocation as co  # noqa: E402
from ffjax import collocation_stage as cs  # noqa: E402
from ffjax import multiple_shooting as ms  # noqa: E402
from ffjax import ocp  # noqa: E402
from ffjax import solution as fs  # noqa: E402
from ffjax.constant import Constant  # noqa: E402
from ffjax.ik import inverse_kinematics  # noqa: E402
from ffjax.study import random_pairs  # noqa: E402
from ffjax.system import lemur4  # noqa: E402

PAIR, DURATION, STEPS = 11, 4.0, 800


def defects(resid, z, fractions, segments, ny):
    r = np.asarray(resid(z, fractions))
    return float(np.abs(r).max()), np.abs(r[: (segments - 1) * ny]).reshape(segments - 1, ny).max(axis=1)


def main():
    t0 = time.time()
    system = lemur4()
    pair = random_pairs("lemur4", 20, 0)[PAIR]
    start, goal = pair[:3], pair[3:]
    config = fs.SingleShooting(steps=400)  # the study's
    static = fs._Static(Constant(system), DURATION, ocp.torque_norm, None, config)
    x0 = jnp.asarray(fs.validate_pairs(system, start[None], goal[None], DURATION)[0])
    d = jnp.asarray(DURATION)
    theta_goal = jnp.asarray(inverse_kinematics(system, goal, "goal point"))
    w0, _ = cs._guess(x0, jnp.asarray(start), jnp.asarray(goal), theta_goal, static, d)
    res, z0, fractions = cs._collocate(x0, jnp.asarray(goal), w0, static, d)
    print("SQP", int(res.result), float(res.cost), int(res.iterations), time.time() - t0, flush=True)
    p = static.problem(x0, jnp.asarray(goal), duration=d)
    stage = static.config.collocation_stage  # the system's stage (the options give none)
    k, n_int = stage.segments, stage.collocation.intervals
    t, x, lam = co.trajectory_samples(p, res, n_int)
    h = DURATION / n_int
    midpoints = (np.arange(n_int) + 0.5) * h
    ny = 2 * p.n_state
    resid = jax.jit(lambda z, f: ms.multiple_shooting_residual(p, z, k, STEPS, f))
    graded_max, graded = defects(resid, z0, fractions, k, ny)
    times = np.asarray(fractions) * DURATION
    times[1:-1] = midpoints[np.argmin(np.abs(times[1:-1, None] - midpoints[None]), axis=1)]
    if not np.all(np.diff(times) > 0):
        raise SystemExit("two graded nodes snap to one midpoint")
    snapped_fractions = jnp.asarray(times / DURATION)
    z_snapped = ms.node_guess(p, t, x, lam, res.nu, k, snapped_fractions)
    snapped_max, snapped = defects(resid, z_snapped, snapped_fractions, k, ny)
    print(f"max |r| at the start: graded {graded_max:.3g}, snapped to midpoints {snapped_max:.3g}")
    out = dict(pair=PAIR, steps=STEPS, sqp_cost=float(res.cost), sqp_iterations=int(res.iterations),
               graded_linear=dict(max=graded_max, per_segment=graded.tolist(), fractions=np.asarray(fractions).tolist()),
               snapped=dict(max=snapped_max, per_segment=snapped.tolist()),
               wall_s=time.time() - t0)
    path = os.path.join(os.path.dirname(__file__), "results", "lemur4_ms_start_residual.json")
    with open(path, "w") as fh:
        json.dump(out, fh, indent=1)
    forced = dataclasses.replace(static, config=dataclasses.replace(config, collocation_stage=dataclasses.replace(
        stage, mesh_tol=0.0)))
    (fine_res, z_fine, fine_fractions), fine, error, _ = cs._refine_mesh(forced, x0, jnp.asarray(goal), (res, z0, fractions), d)
    n_fine = fine.config.collocation_stage.collocation.intervals
    if n_fine == n_int:
        raise SystemExit("the refined mesh's SQP reached no KKT point")
    fine_max, fine_defects = defects(resid, z_fine, fine_fractions, k, ny)
    print(f"refined to {n_fine} intervals: SQP cost {float(fine_res.cost):.6g}, {int(fine_res.iterations)} iterations; "
          f"max |r| at the start {fine_max:.3g}", flush=True)
    out.update(first_mesh_error=error, refined=dict(
        intervals=n_fine, sqp_cost=float(fine_res.cost), sqp_iterations=int(fine_res.iterations),
        sqp_result=co.COLLOCATION_RESULTS.names[int(fine_res.result)], max=fine_max,
        per_segment=fine_defects.tolist(), fractions=np.asarray(fine_fractions).tolist()), wall_s=time.time() - t0)
    with open(path, "w") as fh:
        json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()
