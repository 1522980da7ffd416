"""The robust mode's neighbour rounds on the lanes that the fast path and the continuation miss.

    PYTHONPATH=. .venv/bin/python benchmarks/neighbour_bench.py [--n 1000] [--chunks 32 1000]
        [--reference benchmarks/results/compare_cpu_give_up.json]

The compare table's regular planar2 pairs (``solve_bench.regular_pairs``, seed 0; T = 4 s,
200 RK4 steps, two CPU devices and one OpenBLAS thread, as the command line runs).  The
fast path (straight line, linear-adjoint guess, single shooting) and the continuation in
the goal run once over all pairs (their lanes do not depend on their companions); the
lanes they leave then go through the neighbour rounds (``fs._from_neighbours``) for every
chunk of ``C`` consecutive pairs (a call of ``ffjax.solve``, a chunk of ``ffjax study``:
pools of the chunk's solved lanes).  Reports per chunk size the lanes converged and the
wall time, jax's compile events apart (a new width compiles the robust root finder's
program), and, against the ffjax default row of ``--reference`` (a compare_bench result on
the same pairs, whose solver sent these lanes to the collocation stage), whether each
lane ends at the same extremal (costs within 1e-6 relative, integrated by the solve's own
record), a lower or a higher one.  Writes ``benchmarks/results/neighbour_bench_<backend>.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from ffjax.cli import cpu_devices, serial_lapack  # noqa: E402

serial_lapack()
cpu_devices()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from ffjax_staged import COMPILE_EVENTS  # noqa: E402
from results_file import RESULTS, write  # noqa: E402
from solve_bench import regular_pairs  # noqa: E402

from ffjax import ocp, shooting  # noqa: E402
from ffjax import solution as fs  # noqa: E402
from ffjax.constant import Constant  # noqa: E402
from ffjax.devices import pairs_mesh  # noqa: E402
from ffjax.system import planar2  # noqa: E402

SAME = 1e-6  # relative cost difference of one extremal
_compile = [0.0]


def _listen(event, duration, **_):
    if event in COMPILE_EVENTS:
        _compile[0] += duration


def timed(fn, *args):
    """``fn(*args)``, its wall time and jax's compile events during it."""
    c0, t0 = _compile[0], time.perf_counter()
    out = fn(*args)
    return out, time.perf_counter() - t0, _compile[0] - c0


def chunk_out(out: dict, lo: int, hi: int) -> dict:
    return {k: (v[lo:hi].copy() if isinstance(v, np.ndarray) else v) for k, v in out.items()}


def reference_costs(path: str, pairs: np.ndarray) -> np.ndarray | None:
    """The ffjax default solver's cost_optimal per pair in a compare_bench result (NaN: not
    converged), checked to be of the same pairs."""
    if not path:
        return None
    with open(path) as fh:
        res = json.load(fh)
    ref = np.asarray(res["pairs"], dtype=np.float64)
    row = next(m for m in res["methods"] if m.get("method") == "ffjax" and m.get("robust"))
    n = min(len(pairs), len(row["cost_optimal"]))
    if not np.array_equal(ref[:n], pairs[:n]):
        raise ValueError(f"{path} holds other pairs")
    return np.array([np.nan if c is None else c for c in row["cost_optimal"][:n]] + [np.nan] * (len(pairs) - n))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--chunks", type=int, nargs="+", default=[32, 1000])
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--reference", default=os.path.join(RESULTS, "compare_cpu_give_up.json"))
    args = ap.parse_args()
    jax.monitoring.register_event_duration_secs_listener(_listen)
    system = planar2()
    pairs = regular_pairs(args.n)
    ref = reference_costs(args.reference, pairs)
    starts, goals = pairs[:, :2], pairs[:, 2:]
    x0 = fs.validate_pairs(system, starts, goals, 4.0)
    config = fs.SingleShooting(steps=args.steps)
    dur = np.full(args.n, 4.0)

    # ``ffjax.solve``'s (a call whose pairs the devices do not divide runs on one of them).
    static = fs._Static(Constant(system), None, ocp.torque_norm, None, config, mesh=pairs_mesh())
    (_, _, sing, z0), t_prep, _ = timed(lambda: jax.block_until_ready(
        fs._prepare(jnp.asarray(x0), jnp.asarray(starts), jnp.asarray(goals), static, jnp.asarray(dur))))
    root, t_fast, c_fast = timed(lambda: jax.block_until_ready(
        fs._shoot(jnp.asarray(x0), jnp.asarray(goals), z0, static, None, jnp.asarray(dur))))
    base = dict(z=np.array(root.z), residual=np.array(root.residual), result=np.array(root.result),
                iterations=np.array(root.iterations), singular=np.array(sing))
    ok = (base["result"] == shooting.RESULTS.successful) & ~base["singular"]
    base["path"] = np.where(ok, 0, -1)
    print(f"fast path: {ok.sum()} of {args.n} in {t_fast:.1f} s ({c_fast:.1f} s compile events)", flush=True)
    _, t_cont, c_cont = timed(fs._continue_failed, static, base, ok, x0, starts, goals, dur)
    left = base["path"] < 0
    print(f"continuation: {int((~ok).sum() - left.sum())} of {int((~ok).sum())} in {t_cont:.1f} s "
          f"({c_cont:.1f} s compile events)", flush=True)
    rows = []
    for c in args.chunks:
        out = chunk_out(base, 0, args.n)
        t_nb = c_nb = 0.0
        for lo in range(0, args.n, c):
            hi = min(lo + c, args.n)
            part = chunk_out(out, lo, hi)
            _, t, cc = timed(fs._from_neighbours, static, part, x0[lo:hi], starts[lo:hi], goals[lo:hi],
                             dur[lo:hi])
            t_nb, c_nb = t_nb + t, c_nb + cc
            for k, v in part.items():
                if isinstance(v, np.ndarray):
                    out[k][lo:hi] = v
        lanes = np.flatnonzero(out["path"] == 6)
        row = dict(chunk=c, lanes=int(left.sum()), converged=int(lanes.size), neighbour_s=t_nb, neighbour_compile_s=c_nb)
        if lanes.size:
            rec = fs._finalize(jnp.asarray(x0[lanes]), jnp.asarray(goals[lanes]), jnp.asarray(out["z"][lanes]),
                               static, None, jnp.asarray(dur[lanes]))
            cost, pos, vel = (np.asarray(a) for a in (rec[1], rec[3], rec[4]))
            row.update(replay_within_check=int(np.sum((pos <= config.check_tol) & (vel <= config.check_tol))),
                       cost_optimal=dict(zip(lanes.tolist(), cost.tolist())))
            if ref is not None:
                rel = (cost - ref[lanes]) / ref[lanes]
                row.update(same_extremal=int(np.sum(np.abs(rel) <= SAME)), lower=int(np.sum(rel < -SAME)),
                           higher=int(np.sum(rel > SAME)), reference_unconverged=int(np.sum(np.isnan(ref[lanes]))),
                           relative_cost_difference=dict(zip(lanes.tolist(), rel.tolist())))
        rows.append(row)
        print({k: v for k, v in row.items() if not isinstance(v, dict)}, flush=True)
    path = write("neighbour_bench", dict(command="benchmarks/neighbour_bench.py " + " ".join(sys.argv[1:]), n=args.n,
                                         steps=args.steps, reference=args.reference, prepare_s=t_prep, fast_s=t_fast,
                                         fast_compile_s=c_fast, fast_converged=int(ok.sum()), continuation_s=t_cont,
                                         continuation_compile_s=c_cont,
                                         continuation_converged=int((~ok).sum() - left.sum()), rows=rows))
    print(path)


if __name__ == "__main__":
    main()
