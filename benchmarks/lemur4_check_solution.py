"""Check a saved lemur4 multiple-shooting solution from scratch (no solver involved).

    PYTHONPATH=. .venv/bin/python benchmarks/lemur4_check_solution.py [benchmarks/results/lemur4_ms_graded.npz]

The file holds the unknowns ``z`` of :mod:`ffjax.multiple_shooting`, the node
``fractions``, ``steps``, ``segments``, and the pair (``start``, ``goal``, ``duration``).
Recomputed here: the initial state (``ffjax.ik.initial_state``), the residual of every
boundary-value condition (continuity at the inner nodes, psi, transversality), the record
that ``ffjax.solve`` would print (``solution.extremal_record``: cost integrated with the
extremal, peak torque, the open-loop replay of the torques from ``x0`` at twice the steps),
the straight-line reference and the reduction.  ``converged`` uses the solver's own test
(residual <= 1e-9, open-loop errors <= 1e-6 m and m/s); ``cost`` and ``reduction`` are
those of the saved iterate, an optimum only where ``converged`` is true.  Prints one JSON
object.
"""

from __future__ import annotations

import json
import os
import sys

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import ffjax  # noqa: E402
from ffjax import multiple_shooting as ms  # noqa: E402
from ffjax import solution as fs  # noqa: E402
from ffjax.ik import initial_state  # noqa: E402
from ffjax.system import lemur4  # noqa: E402

DEFAULT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "lemur4_ms_graded.npz")


def main() -> None:
    path = sys.argv[1] if len(sys.argv) > 1 else DEFAULT
    d = np.load(path)
    system = lemur4()
    start, goal, duration = d["start"], d["goal"], float(d["duration"])
    steps, segments = int(d["steps"]), int(d["segments"])
    frac = jnp.asarray(d["fractions"])
    problem = fs.make_problem(system, jnp.asarray(initial_state(system, start)), jnp.asarray(goal), duration)
    z = jnp.asarray(d["z"])
    r = jax.jit(lambda zz: ms.multiple_shooting_residual(problem, zz, segments, steps, frac))(z)
    nodes, nu = ms.unknowns_to_nodes(problem, z, segments)
    tn = ms.node_times(problem, segments, frac)
    _, cost, peak, pos, vel, traj = jax.jit(lambda y: fs.extremal_record(problem, None, steps, 2, y, tn))(nodes)
    ref = ffjax.reference(system, start, goal, duration)
    residual = float(jnp.max(jnp.abs(r)))
    config = fs.SingleShooting()  # the tolerances ffjax.solve applies
    ok = residual <= config.root.tol and float(pos) <= config.check_tol and float(vel) <= config.check_tol
    q = np.asarray(traj.q)
    out = dict(file=os.path.relpath(path), steps=steps, segments=segments, unknowns=int(z.shape[0]),
               residual=residual, residual_continuity=float(jnp.max(jnp.abs(r[: (segments - 1) * 2 * problem.n_state]))),
               residual_terminal=float(jnp.max(jnp.abs(r[(segments - 1) * 2 * problem.n_state:]))),
               openloop_position_error=float(pos), openloop_velocity_error=float(vel), converged=bool(ok),
               cost=float(cost), cost_straight=ref["cost_straight"], reduction=1.0 - float(cost) / ref["cost_straight"],
               peak_torque=float(peak), theta1_range=float(np.ptp(q[:, 6])), theta3_range=float(np.ptp(q[:, 8])),
               nu=np.asarray(nu).tolist(), shortest_segment_s=float(jnp.min(jnp.diff(tn))),
               longest_segment_s=float(jnp.max(jnp.diff(tn))))
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
