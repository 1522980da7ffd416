"""Sum XLA's HLO-pass timers per pass for one module, from a log written with
``TF_CPP_MIN_LOG_LEVEL=0 TF_CPP_VMODULE=hlo_pass_pipeline=1``.

    TF_CPP_MIN_LOG_LEVEL=0 TF_CPP_VMODULE=hlo_pass_pipeline=1 \\
        PYTHONPATH=. python benchmarks/program_compile_bench.py --only "straight line" 2> log.txt
    python benchmarks/xla_pass_times.py log.txt --module jit__prepare [--top 25]

Prints the module's total pass time and its costliest passes (seconds, number of runs,
the pipeline that ran them): where a program's HLO optimization goes, as against its
code generation (``gpu_compiler=1`` gives ``RunHloPasses`` and ``RunBackend``).
"""

from __future__ import annotations

import argparse
import collections
import re

UNITS = {"us": 1e-6, "ms": 1e-3, "s": 1.0}
PIPELINE = re.compile(r"Running HLO pass pipeline on module (\S+): (\S+)")
PASS = re.compile(r"HLO pass: (\S+) time: ([\d.]+) (us|ms|s) ")


def pass_times(lines, module: str) -> tuple[collections.Counter, collections.Counter]:
    """(seconds, runs) per (pipeline, pass) of ``module``; a pipeline's own timer (its
    name as a pass) includes its passes, so it is left out."""
    seconds, runs = collections.Counter(), collections.Counter()
    current = pipeline = None
    for line in lines:
        if m := PIPELINE.search(line):
            current, pipeline = m.groups()
        elif (m := PASS.search(line)) and current == module and m.group(1) != pipeline:
            key = (pipeline, m.group(1))
            seconds[key] += float(m.group(2)) * UNITS[m.group(3)]
            runs[key] += 1
    return seconds, runs


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("log")
    ap.add_argument("--module", required=True)
    ap.add_argument("--top", type=int, default=25)
    args = ap.parse_args()
    with open(args.log, errors="replace") as fh:
        seconds, runs = pass_times(fh, args.module)
    print(f"{args.module}: {sum(seconds.values()):.2f} s in {sum(runs.values())} pass runs")
    for (pipeline, name), s in seconds.most_common(args.top):
        print(f"{s:8.2f} s {runs[(pipeline, name)]:5d} x  {name}  ({pipeline})")


if __name__ == "__main__":
    main()
