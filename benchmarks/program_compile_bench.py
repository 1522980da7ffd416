"""How long each program of a study chunk takes to trace, lower and compile, one at a time.

    PYTHONPATH=. python benchmarks/program_compile_bench.py [--n 20000] [--seed 2] [--only NAME ...] [--tag TAG]

A study chunk's first call (``ffjax study --no-fallback``: the default solver without the
collocation stage) compiles the straight line's program on the main thread and hands the
later programs (the fast path's and the robust root finder's slot programs, their
narrower calls', the continuation's straight line at its width, the record) to
:mod:`ffjax.compile_ahead`.  Here the same programs, for the same arguments' shapes (the
list ``fs._submit_later_stages`` submits, collected instead of submitted), are lowered and
compiled in the main thread one after another, each timed apart: the compilation's
critical path and what each program costs, with the number of Pallas (Triton) kernel calls
in each lowered program (each is compiled by Triton apart).  The XLA options under test go in
``XLA_FLAGS`` (one process per setting; the script records the variable).  Writes
``benchmarks/results/program_compile_bench_<tag>_<backend>.json``.
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import results_file  # noqa: E402

from ffjax import compile_ahead  # noqa: E402
from ffjax import solution as fs  # noqa: E402
from ffjax.constant import Constant  # noqa: E402
from ffjax.devices import pairs_mesh  # noqa: E402
from ffjax.study import random_pairs  # noqa: E402
from ffjax.system import preset  # noqa: E402


def study_programs(n: int, seed: int) -> list[tuple[str, object, tuple, dict]]:
    """The programs of a chunk of ``n`` seed-``seed`` study pairs: (name, Ahead, args, kwargs),
    the straight line's first, then those the first call compiles ahead, in their order."""
    system = preset("planar2")
    pts = random_pairs("planar2", n, seed).reshape(n, 2, -1)
    starts, goals = pts[:, 0], pts[:, 1]
    x0 = fs.validate_pairs(system, starts, goals, 4.0)
    config = fs.SingleShooting(collocation="never")
    static = fs._Static(Constant(system), None, fs.ocp.torque_norm, None, config, mesh=pairs_mesh())
    dur = jnp.full(n, 4.0)
    programs = [("straight line (main thread)", fs._prepare, (jnp.asarray(x0), jnp.asarray(starts), jnp.asarray(goals),
                                                              static, dur), {})]
    z_shape = fs._prepare.jitted.lower(*programs[0][2]).out_info[3]
    submitted = []
    submit = compile_ahead.submit
    compile_ahead.submit = lambda fn, *args, **kwargs: submitted.append((fn, args, kwargs))
    try:
        fs._submit_later_stages(static, x0, starts, goals, z_shape, dur, True)
    finally:
        compile_ahead.submit = submit
    for fn, args, kwargs in submitted:
        name = fn.__name__
        statics = [a for a in args if isinstance(a, fs._Static)]
        if name == "_advance":
            width = np.shape(args[0])[0]
            robust = statics and statics[0].config.root is config.robust_root
            name = f"_advance ({'robust' if robust else 'fast path'}, {width} slots)"
        else:
            name = f"{name} ({np.shape(args[0])[0]} lanes)"
        programs.append((name, fn, args, kwargs))
    return programs


def plain_prepare() -> None:
    """The straight line and the guess with their formulas not scalarized (the plain
    vmapped small-matrix functions): what the scalarization costs their compilation."""
    from ffjax import guess, reference

    for module in (guess, reference):
        module.fold = lambda fun, value: functools.partial(fun, value)


def measure(programs, run: bool = False) -> list[dict]:
    rows = []
    for name, fn, args, kwargs in programs:
        t0 = time.perf_counter()
        lowered = fn.jitted.lower(*compile_ahead._avals(args), **compile_ahead._avals(kwargs))
        t1 = time.perf_counter()
        kernels = lowered.as_text().count("xla.gpu.triton")
        compiled = lowered.compile()
        t2 = time.perf_counter()
        text = compiled.as_text() or ""
        rows.append(dict(program=name, trace_lower_s=t1 - t0, compile_s=t2 - t1,
                         optimized_hlo_chars=len(text), fusions=text.count(" fusion("),
                         triton_kernel_calls=kernels))
        print(f"{name:45s} trace+lower {t1 - t0:7.2f} s  compile {t2 - t1:7.2f} s  "
              f"{len(text):9d} HLO chars  {rows[-1]['fusions']} fusions  {kernels} Triton kernel calls", flush=True)
        if run and fn is fs._prepare:  # the one program whose arguments are all arrays
            arrays = [a for a in args if not isinstance(a, fs._Static)]
            jax.block_until_ready(compiled(*arrays))
            t3 = time.perf_counter()
            out = jax.block_until_ready(compiled(*arrays))
            rows[-1].update(run_s=time.perf_counter() - t3, cost_sum=float(jnp.sum(jnp.where(out[2], 0.0, out[0]))),
                            z0_sum=float(jnp.nansum(out[3])),
                            n_singular=int(jnp.sum(out[2])), z0_finite=int(jnp.sum(jnp.isfinite(out[3]).all(-1))))
            print(f"{'':45s} run {rows[-1]['run_s']:.3f} s  sum of regular costs {rows[-1]['cost_sum']!r}, of guesses "
                  f"{rows[-1]['z0_sum']!r}  "
                  f"{rows[-1]['n_singular']} singular  {rows[-1]['z0_finite']} finite guesses", flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=20000)
    ap.add_argument("--seed", type=int, default=2)
    ap.add_argument("--only", nargs="*", default=None, help="the programs whose name contains one of these")
    ap.add_argument("--tag", default=None)
    ap.add_argument("--plain-prepare", action="store_true", help="the straight line and guess not scalarized")
    ap.add_argument("--run", action="store_true", help="also time a compiled call of the straight line")
    args = ap.parse_args()
    if args.plain_prepare:
        plain_prepare()
    t = time.perf_counter()
    programs = study_programs(args.n, args.seed)
    if args.only:
        programs = [p for p in programs if any(s in p[0] for s in args.only)]
    rows = measure(programs, args.run)
    doc = dict(command="PYTHONPATH=. python benchmarks/program_compile_bench.py " + " ".join(sys.argv[1:]),
               xla_flags=os.environ.get("XLA_FLAGS", ""), plain_prepare=args.plain_prepare, n=args.n, seed=args.seed, programs=rows,
               compile_s_total=sum(r["compile_s"] for r in rows),
               trace_lower_s_total=sum(r["trace_lower_s"] for r in rows), wall_s=time.perf_counter() - t)
    print(f"total: trace+lower {doc['trace_lower_s_total']:.2f} s, compile {doc['compile_s_total']:.2f} s")
    print(results_file.write("program_compile_bench" + ("_" + args.tag if args.tag else ""), doc))


if __name__ == "__main__":
    main()
