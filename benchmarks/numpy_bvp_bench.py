"""What a plain-numpy formulation of the necessary conditions costs solve_bvp (issue 7).

    PYTHONPATH=. .venv/bin/python benchmarks/numpy_bvp_bench.py [--pairs 20] [--tag cpu]

The same regular planar2 pairs as ``compare_bench.py`` (``solve_bench.regular_pairs``),
each solved by ``scipy.integrate.solve_bvp`` (tol 1e-6) twice in one process, one right
after the other: with the jit-compiled jnp callbacks of the comparison table
(``scipy_bvp.BvpCallbacks``) and with the same equations as generated plain numpy
(``scipy_bvp.NumpyBvpCallbacks``: ffjax's scalar programs written out by
``numpy_codegen.py``, no JAX in the callbacks).  Both start from the same jitted guess;
its time is reported apart (``guess_s``), so ``solve_s`` is solve_bvp with its callbacks
and the cost quadrature.  Before the pairs, the generated callbacks are checked against
the jitted ones on a random mesh.  Writes ``benchmarks/results/numpy_bvp_bench_<tag>.json``
and a markdown summary beside it.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import results_file  # noqa: E402
from results_file import RESULTS  # noqa: E402


def check(np_cb, jit_cb, m: int = 100, seed: int = 0) -> dict:
    """Largest differences between the generated and the jitted callbacks at random points."""
    rng = np.random.default_rng(seed)
    nx = np_cb.nx
    t, y = np.linspace(0.0, np_cb.duration, m), rng.normal(size=(2 * nx, m))
    tp, yp = jnp.asarray(t), jnp.asarray(y)
    f_np, f_jit = np_cb._f(t, y), np.asarray(jit_cb._f(tp, yp))
    jac_np, jac_jit = np_cb._jac(t, y), np.asarray(jit_cb._jac(tp, yp))
    args = (rng.normal(size=2 * nx), rng.normal(size=2 * nx), rng.normal(size=np_cb.n_bc - 2 * nx),
            rng.normal(size=nx), rng.normal(size=np_cb.system.n_task))
    bc_np, bc_jit = np_cb._bc(*args), np.asarray(jit_cb._bc(*args))
    bcj = max(float(np.max(np.abs(a - np.asarray(b)))) for a, b in zip(np_cb._bc_jac(*args), jit_cb._bc_jac(*args)))
    cost_np, cost_jit = np_cb._cost(t, y), np.asarray(jit_cb._cost(tp, yp))
    rel = lambda a, b: float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1.0))  # noqa: E731
    return dict(points=m, f_rel=rel(f_np, f_jit), jac_rel=rel(jac_np, jac_jit), bc_abs=float(np.max(np.abs(bc_np - bc_jit))),
                bc_jac_abs=bcj, cost_rel=rel(cost_np, cost_jit))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs", type=int, default=20)
    ap.add_argument("--tag", default="cpu")
    ap.add_argument("--markdown-only", action="store_true", help="rewrite the markdown from numpy_bvp_bench_<tag>.json")
    args = ap.parse_args()
    out = os.path.join(RESULTS, f"numpy_bvp_bench_{args.tag}.json")
    if args.markdown_only:
        with open(out) as fh:
            return write_markdown(json.load(fh), out[:-5] + ".md")
    from scipy_bvp import NumpyBvpCallbacks, solve_pair
    from solve_bench import regular_pairs

    from ffjax.ik import initial_state
    from ffjax.system import planar2

    system = planar2()
    pairs = regular_pairs(args.pairs)
    t0 = time.perf_counter()
    np_cb = NumpyBvpCallbacks(system, 4.0)
    jit_cb = np_cb.jitted
    jit_compile_s = jit_cb.compile()  # the jitted row's setup, as compare_bench.py times it
    setup = dict(numpy_generate_s=np_cb.generate_s, numpy_ops=dict(rhs=np_cb.rhs_ops, bc=np_cb.bc_ops,
                 bc_jac=np_cb.bc_jac_ops, running_cost=np_cb.cost_ops), jitted_compile_s=jit_compile_s,
                 total_s=time.perf_counter() - t0)
    agreement = check(np_cb, jit_cb)
    print("setup", setup, "\nagreement", agreement, flush=True)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=HERE).stdout.strip()
    res = dict(results_file.machine(), commit=commit, command="PYTHONPATH=. .venv/bin/python "
               "benchmarks/numpy_bvp_bench.py " + " ".join(sys.argv[1:]), setup=setup, agreement=agreement, pairs=[])
    for i, p in enumerate(pairs):
        x0 = initial_state(system, p[:2])
        row = dict(pair=i, start=p[:2].tolist(), goal=p[2:].tolist())
        for name, cb in (("jitted", jit_cb), ("numpy", np_cb)):
            r = solve_pair(cb, x0, p[:2], p[2:])
            r["solve_s"] = r["wall_s"] - r["guess_s"]
            row[name] = r
        j, n = row["jitted"], row["numpy"]
        row["cost_rel_diff"] = abs(n["cost"] - j["cost"]) / abs(j["cost"]) if j["success"] and n["success"] else None
        res["pairs"].append(row)
        print(f"pair {i}: jitted {j['solve_s']:.3f} s ({j['success']}, {j['nodes']} nodes), numpy {n['solve_s']:.3f} s "
              f"({n['success']}, {n['nodes']} nodes), cost diff {row['cost_rel_diff']}", flush=True)
        with open(out, "w") as fh:
            json.dump(res, fh, indent=2)
    write_markdown(res, out[:-5] + ".md")


def write_markdown(res: dict, path: str) -> None:
    rows = res["pairs"]
    where = f"{res['machine']}, {res['cpus']} cores" if "cpus" in res else res["machine"]
    lines = [f"# solve_bvp: jitted callbacks against generated plain numpy ({res['date']}, {where}, "
             f"Python {res['python']}, jax {res['jax']}, commit {res['commit']})", "", f"`{res['command']}`", "",
             "| callbacks | pairs | success | setup s | solve s per pair, mean (median) | guess s per pair | f calls / Jacobian calls per pair, mean | numpy ÷ jitted, solve time |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    tot = {k: sum(r[k]["solve_s"] for r in rows) for k in ("jitted", "numpy")}
    for k, setup in (("jitted", res["setup"]["jitted_compile_s"]), ("numpy", res["setup"]["numpy_generate_s"])):
        s = [r[k]["solve_s"] for r in rows]
        lines.append("| {} | {} | {} | {:.1f} | {:.3f} ({:.3f}) | {:.3f} | {:.0f} / {:.0f} | {} |".format(
            k, len(rows), sum(r[k]["success"] for r in rows), setup, np.mean(s), np.median(s),
            np.mean([r[k]["guess_s"] for r in rows]), np.mean([r[k]["callbacks"]["f"] for r in rows]),
            np.mean([r[k]["callbacks"]["jac"] for r in rows]), "1" if k == "jitted" else f"{tot['numpy'] / tot['jitted']:.1f}"))
    diffs = [r["cost_rel_diff"] for r in rows if r["cost_rel_diff"] is not None]
    ratio = [r["numpy"]["solve_s"] / r["jitted"]["solve_s"] for r in rows]
    lines += ["", f"Per pair, numpy ÷ jitted solve time: median {np.median(ratio):.1f}, range {min(ratio):.1f}-{max(ratio):.1f}; "
              f"largest relative cost difference where both succeed: {max(diffs) if diffs else float('nan'):.1e}; "
              "the generated callbacks against the jitted ones at {points} random mesh points: f {f_rel:.1e}, "
              "its Jacobian {jac_rel:.1e}, the running cost {cost_rel:.1e} (relative), the boundary conditions {bc_abs:.1e} "
              "and their Jacobian {bc_jac_abs:.1e} (absolute).".format(**res["agreement"]), ""]
    with open(path, "w") as fh:
        fh.write("\n".join(lines))


if __name__ == "__main__":
    main()
