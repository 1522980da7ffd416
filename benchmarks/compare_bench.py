"""ffjax against scipy.integrate.solve_bvp and CasADi + IPOPT on the same planar2 pairs (CPU).

    PYTHONPATH=. .venv/bin/python benchmarks/compare_bench.py [--sizes 1 10 100 1000] [--robust-sizes 100 1000] [--competitor-pairs 100]

Pairs: the first random planar2 pairs (``ffjax.study.random_pairs``, seed 0, 1, ...) whose
straight line is regular (``benchmarks/solve_bench.py: regular_pairs``): every method starts
from the straight line, so pairs without one are left out here (about 1 in 6; ffjax
solves them by continuation, see the README study table).  Each method runs in its own
subprocess (peak RSS per method from ``getrusage``):

* ``ffjax``: ``benchmarks/ffjax_staged.py`` (the stages of ``ffjax.solve``, 200 RK4
  steps, one CPU device per core and one OpenBLAS thread, as the command line runs), per
  batch size: first call (compile + run), then two timed runs (one for the fast path
  from 1,000 pairs; none for the default solver from 1,000 pairs, whose run time is then
  its first call less jax's compile events during it, an hour saved); the fast path alone
  (robust mode and collocation stage off) at ``--sizes``, the default solver (robust mode
  and collocation stage on, as ``ffjax study``) at ``--robust-sizes`` (default: the
  largest size).  Every ffjax record also keeps the compile events' sum of its first call
  (``compile_events_s``) beside the first call less the run (``compile_s``).
* ``scipy``: ``benchmarks/scipy_bvp.py`` (solve_bvp, tol 1e-6, on ffjax's jitted necessary
  conditions), one pair at a time.
* ``casadi``: ``benchmarks/casadi_collocation.py`` (Hermite-Simpson, 100 intervals, IPOPT,
  tol 1e-10), one pair at a time; straight line (ffjax, jitted) as the guess.

Every per-pair time includes the method's straight-line reference and guess.  The
competitors solve pairs one after another, so their pairs/s does not depend on the number
of pairs; it is measured on ``--competitor-pairs`` pairs.  Writes
``benchmarks/results/compare_cpu.json`` and ``benchmarks/results/compare.md``
(``compare_<tag>.json`` and ``compare_<tag>.md`` with another ``--tag``; ``--sizes`` with no
size runs no fast-path row, e.g. ``--sizes --robust-sizes 1000`` for the default solver alone).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
RESULTS = os.path.join(HERE, "results")


def _rss_gib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def work_ffjax(pairs, batch, steps, repeats, robust=False):
    from ffjax_staged import timed_solve

    from ffjax import solution as fs
    from ffjax.system import planar2

    # The default solver (robust mode and collocation stage), or the fast path alone.
    cfg = fs.SingleShooting(steps=steps) if robust else fs.SingleShooting(steps=steps, robust=False, collocation="never")
    sub = pairs[:batch]
    runs = []
    for _ in range(1 + repeats):
        out, tm = timed_solve(planar2(), sub[:, :2], sub[:, 2:], 4.0, cfg)
        runs.append(tm)
    # Without repeats: the first call less jax's compile events during it.
    run_s = [r["total"] for r in runs[1:]] or [runs[0]["total"] - runs[0]["compile"]]
    return dict(method="ffjax", batch=batch, steps=steps, robust=robust, devices=jax.device_count(), first_call_s=runs[0]["total"],
                compile_s=runs[0]["total"] - min(run_s), compile_events_s=runs[0]["compile"],
                run_s_from=("repeated calls" if repeats else "first call less its compile events"),
                run_s=run_s, stages_first=runs[0], stages_run=runs[-1], n_collocation=out["n_collocation"],
                per_pair_s=min(run_s) / batch, pairs_per_s=batch / min(run_s),
                converged=int(out["converged"].sum()), max_shoot_iterations=int(out["shoot_iterations"].max()),
                median_shoot_iterations=float(np.median(out["shoot_iterations"])),
                n_continuation=out["n_continuation"], n_neighbour=out["n_neighbour"],
                cost_optimal=out["cost_optimal"].tolist(), cost_straight=out["cost_straight"].tolist())


def work_scipy(pairs, n):
    from scipy_bvp import BvpCallbacks, solve_pair

    from ffjax.ik import initial_state
    from ffjax.system import planar2

    system = planar2()
    t0 = time.perf_counter()
    cb = BvpCallbacks(system, 4.0)
    compile_s = cb.compile()
    setup_s = time.perf_counter() - t0
    recs = []
    t0 = time.perf_counter()
    for p in pairs[:n]:
        recs.append(solve_pair(cb, initial_state(system, p[:2]), p[:2], p[2:]))
    total = time.perf_counter() - t0
    return dict(method="scipy_solve_bvp", n=n, setup_s=setup_s, compile_s=compile_s, total_s=total, per_pair_s=total / n,
                pairs_per_s=n / total, converged=sum(r["success"] for r in recs),
                cost_optimal=[r["cost"] if r["success"] else None for r in recs],
                per_pair=[{k: v for k, v in r.items()} for r in recs])


def work_casadi(pairs, n, intervals):
    import jax.numpy as jnp
    from casadi_collocation import CasadiModel, Collocation, check_dynamics

    from ffjax.ik import initial_state
    from ffjax.reference import _reference_jit
    from ffjax.system import planar2

    system = planar2()
    t0 = time.perf_counter()
    model = CasadiModel(system)
    col = Collocation(model, 4.0, intervals)
    p = pairs[0]
    x0 = initial_state(system, p[:2])
    jax.block_until_ready(_reference_jit(system, jnp.asarray(x0[:3 + 2]), jnp.asarray(p[:2]), jnp.asarray(p[2:]), jnp.asarray(4.0)))
    setup_s = time.perf_counter() - t0
    check = check_dynamics(system, model)
    recs = []
    t0 = time.perf_counter()
    for p in pairs[:n]:
        t1 = time.perf_counter()
        x0 = initial_state(system, p[:2])
        ref = _reference_jit(system, jnp.asarray(x0[:5]), jnp.asarray(p[:2]), jnp.asarray(p[2:]), jnp.asarray(4.0))
        w0 = col.guess(*(np.asarray(a) for a in (ref.t, ref.q, ref.qd, ref.u)))
        t_guess = time.perf_counter() - t1
        r = col.solve(x0, p[2:], w0)
        r.pop("w")
        r.pop("lam_g", None)  # the NLP multipliers (3,019 per pair): not kept in the results
        r.update(guess_s=t_guess, wall_s=time.perf_counter() - t1)
        recs.append(r)
    total = time.perf_counter() - t0
    return dict(method="casadi_ipopt_hermite_simpson", intervals=intervals, n_var=col.n_var, n_con=col.n_con, n=n,
                setup_s=setup_s, build_s=col.build_s, total_s=total, per_pair_s=total / n, pairs_per_s=n / total,
                converged=sum(r["success"] for r in recs), dynamics_check=check,
                cost_optimal=[r["cost"] if r["success"] else None for r in recs], per_pair=recs)


def worker(args):
    pairs = np.load(args.pairs)
    from ffjax.cli import cpu_devices, serial_lapack

    serial_lapack()  # every method: CPU decompositions on one OpenBLAS thread, as the command line runs
    if args.method == "ffjax":
        cpu_devices()  # as `ffjax study` runs: one CPU device per core (before jax starts its backend)
        r = work_ffjax(pairs, args.batch, args.steps, args.repeats, args.robust)
    elif args.method == "scipy":
        r = work_scipy(pairs, args.n)
    else:
        r = work_casadi(pairs, args.n, args.intervals)
    r["peak_rss_gib"] = _rss_gib()
    with open(args.out, "w") as fh:
        json.dump(r, fh, indent=2, default=_jsonable)


def run_worker(extra, tag, tmp):
    out = os.path.join(tmp, f"{tag}.json")
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", "--out", out] + extra
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True, env=dict(os.environ, PYTHONPATH=os.path.dirname(HERE)))
    with open(out) as fh:
        r = json.load(fh)
    print(json.dumps({k: v for k, v in r.items() if k not in ("cost_optimal", "cost_straight", "per_pair")}), flush=True)
    return r


# Costs further apart than this (relative) are another extremal of the same pair, not the
# same one solved less accurately (the methods agree to about 1e-7 where they meet).
ANOTHER_EXTREMUM = 1e-3


def _jsonable(o):
    """numpy / jax scalars and arrays in the records (json.dump's ``default``)."""
    return o.tolist() if hasattr(o, "tolist") else float(o)


def rel(a, b):
    return None if (a is None or b is None or not np.isfinite(a) or not np.isfinite(b)) else abs(a - b) / abs(b)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--worker", action="store_true")
    ap.add_argument("--method")
    ap.add_argument("--pairs")
    ap.add_argument("--out")
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--n", type=int, default=30)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--intervals", type=int, default=100)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--sizes", type=int, nargs="*", default=[1, 10, 100], help="batch sizes of the fast path (none: no fast-path row)")
    ap.add_argument("--robust", action="store_true", help="worker: the default solver (robust mode on)")
    ap.add_argument("--robust-sizes", type=int, nargs="*", default=None,
                    help="batch sizes solved again with the default solver (robust mode on, as `ffjax study`); default: the largest size")
    ap.add_argument("--competitor-pairs", type=int, default=30)
    ap.add_argument("--tag", default="cpu")
    ap.add_argument("--reuse", action="store_true", help="reuse competitor results of an earlier run (same pairs)")
    ap.add_argument("--markdown-only", action="store_true", help="rewrite compare.md from compare_<tag>.json")
    args = ap.parse_args()
    if args.markdown_only:
        with open(os.path.join(RESULTS, f"compare_{args.tag}.json")) as fh:
            return write_markdown(json.load(fh), args.tag)
    if args.worker:
        return worker(args)
    from solve_bench import regular_pairs

    robust_sizes = args.robust_sizes if args.robust_sizes is not None else [max(args.sizes)] if args.sizes else []
    if not (args.sizes or robust_sizes):
        ap.error("no ffjax row: give --sizes or --robust-sizes")
    n_pairs = max([*args.sizes, *robust_sizes, args.competitor_pairs])
    pairs = regular_pairs(n_pairs)
    tmp = os.path.join(RESULTS, f".compare_{args.tag}")
    os.makedirs(tmp, exist_ok=True)
    pf = os.path.join(tmp, "pairs.npy")
    np.save(pf, pairs)
    k = args.competitor_pairs
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=HERE).stdout.strip()
    dirty = subprocess.run(["git", "status", "--porcelain", "--", "ffjax"], capture_output=True, text=True, cwd=HERE).stdout.strip()
    res = dict(commit=commit, ffjax_working_tree_modified=bool(dirty), date=time.strftime("%Y-%m-%d %H:%M"), machine=f"{platform.machine()} {os.cpu_count()} cores", jax=jax.__version__,
               python=platform.python_version(), command="PYTHONPATH=. .venv/bin/python benchmarks/compare_bench.py " + " ".join(sys.argv[1:]),
               pairs=pairs.tolist(), methods=[])
    out_json = os.path.join(RESULTS, f"compare_{args.tag}.json")

    def save():
        with open(out_json, "w") as fh:
            json.dump(res, fh, indent=2, default=_jsonable)
        if any(m["method"] == "ffjax" for m in res["methods"]):
            write_markdown(res, args.tag)

    def reuse(tag):  # --reuse: keep a competitor's result from an earlier run on the same pairs
        f = os.path.join(tmp, f"{tag}.json")
        if args.reuse and os.path.exists(f):
            with open(f) as fh:
                r = json.load(fh)
            r["reused_from_earlier_run"] = True
            return r
        return None

    res["methods"].append(reuse("scipy") or run_worker(["--method", "scipy", "--pairs", pf, "--n", str(k)], "scipy", tmp))
    save()
    res["methods"].append(reuse("casadi") or run_worker(["--method", "casadi", "--pairs", pf, "--n", str(k),
                                                          "--intervals", str(args.intervals)], "casadi", tmp))
    save()
    for b, robust in [(b, False) for b in args.sizes] + [(b, True) for b in robust_sizes]:
        res["methods"].append(run_worker(["--method", "ffjax", "--pairs", pf, "--batch", str(b), "--steps", str(args.steps),
                                          "--repeats", str(args.repeats if b < 1000 else (0 if robust else 1))]
                                         + (["--robust"] if robust else []),
                                         f"ffjax{b}" + ("_robust" if robust else ""), tmp))
        save()


def write_markdown(res, tag: str = "cpu"):
    """The table of ``res`` to ``benchmarks/results/compare.md`` (``compare_<tag>.md`` for
    another ``--tag`` than cpu), with the hand-written ``compare_notes.md`` (``compare_notes_<tag>.md``)
    after it."""
    ms = res["methods"]
    ff = [m for m in ms if m["method"] == "ffjax"]
    big = max(ff, key=lambda m: (m["batch"], m.get("robust", False)))  # the default solver where it ran
    ref = np.array([np.nan if c is None else c for c in big["cost_optimal"]])
    lines = [f"# ffjax vs solve_bvp vs CasADi + IPOPT, planar2, T = 4 s", "",
             f"{res['date']}, {res['machine']}, Python {res['python']}, jax {res['jax']}, float64.  Command: `{res['command']}`.", "",
             "Same regular planar2 pairs for every method (straight line regular); times include each method's "
             "straight-line reference and guess; compile/setup apart (ffjax: jax's compile events during its first call).  Cost agreement: max relative difference "
             f"from ffjax's cost_optimal (batch {big['batch']}{', default solver' if big.get('robust') else ''}, "
             f"{big['steps']} RK4 steps) over the pairs both converged to the same extremal (costs within "
             f"{ANOTHER_EXTREMUM:g} relative; the pairs further apart, at another extremal, are counted).", "",
             "Run s per pair: mean over all pairs (failures included); in brackets the spread of the ffjax repeats, "
             "or the median per pair of a competitor.",
             "",
             f"| method | pairs | converged | setup / compile s | run s per pair | pairs/s | ffjax batch-{big['batch']}{' default' if big.get('robust') else ''} pairs/s ÷ this | max rel. cost diff vs ffjax | peak RSS GiB |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    best = big["pairs_per_s"]
    for m in ms:
        if m["method"] == "ffjax":
            name = f"ffjax, batch {m['batch']}, " + ("default solver (robust mode and collocation stage)" if m.get("robust") else "fast path only")
            if m.get("devices", 1) > 1:
                name += f", {m['devices']} CPU devices"
            # jax's compile events of the first call (the one measure every row has: the
            # 1,000-pair default row runs once); the first call less a run where absent.
            n, setup = m["batch"], m.get("compile_events_s", m["compile_s"])
            spread = f" ({min(m['run_s']) / m['batch']:.4g}-{max(m['run_s']) / m['batch']:.4g})"
        else:
            name = {"scipy_solve_bvp": "scipy solve_bvp (ffjax jnp callbacks, FD Jacobian, tol 1e-6)",
                    "casadi_ipopt_hermite_simpson": f"CasADi + IPOPT, Hermite-Simpson {m.get('intervals')} intervals"}[m["method"]]
            n, setup = m["n"], m["setup_s"]
            spread = f" (median {np.median([p['wall_s'] for p in m['per_pair']]):.3g})"
        d = [rel(c, ref[i]) for i, c in enumerate(m["cost_optimal"][: len(ref)]) if c is not None]
        d = np.array([x for x in d if x is not None])
        same, other = d[d <= ANOTHER_EXTREMUM], int(np.sum(d > ANOTHER_EXTREMUM))
        diff = f"{same.max() if same.size else float('nan'):.2g}" + (f" ({other} at another extremal)" if other else "")
        lines.append(f"| {name} | {n} | {m['converged']} | {setup:.1f} | {m['per_pair_s']:.4g}{spread} | {m['pairs_per_s']:.3g} | "
                     f"{best / m['pairs_per_s']:.3g} | {diff} | {m['peak_rss_gib']:.2f} |")
    lines += ["", "ffjax stage split (last timed run, s; the first call, compilation included, where no run was repeated):", "",
              "| batch | solver | host (IK, checks) | prepare (straight line + guess) | shoot | continuation | neighbour rounds | collocation stage | finalize | total | compile events of the first call | max / median LM iterations (fast path) |",
              "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for m in ff:
        s = m["stages_run"]
        solver = (f"default ({m.get('n_continuation', 0)} lanes past the fast path, {m.get('n_neighbour', 0)} solved from "
                  f"neighbours, {m.get('n_collocation', 0)} by the stage)" if m.get("robust") else "fast path")
        events = m.get("compile_events_s")
        lines.append(f"| {m['batch']} | {solver} | {s['host']:.3g} | {s['prepare']:.3g} | {s['shoot']:.3g} | {s.get('continuation', 0.0):.3g} | "
                     f"{s.get('neighbours', 0.0):.3g} | {s.get('collocation', 0.0):.3g} | {s['finalize']:.3g} | {s['total']:.3g} | "
                     f"{'' if events is None else format(events, '.3g')} | {m['max_shoot_iterations']} / {m['median_shoot_iterations']:g} |")
    # The hand-written reading of the numbers.
    notes = os.path.join(RESULTS, "compare_notes.md" if tag == "cpu" else f"compare_notes_{tag}.md")
    if os.path.exists(notes):
        with open(notes) as fh:
            lines += ["", fh.read().rstrip("\n")]
    with open(os.path.join(RESULTS, "compare.md" if tag == "cpu" else f"compare_{tag}.md"), "w") as fh:
        fh.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
