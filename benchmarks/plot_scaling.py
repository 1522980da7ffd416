"""Plot and tabulate ``scaling_bench.py`` results: pairs/s against the number of pairs.

    python benchmarks/plot_scaling.py benchmarks/results/scaling_gpu.json benchmarks/results/scaling_cpu.json

One line per results file (its backend and device): pairs/s of the whole size, first chunk
with compilation, and, where the size was solved again (``--warm``), the compiled rate.
``--study FILE ...`` (``study_gpu_h100.json``, ``study_gpu_h200.json``) adds the one-process
``ffjax study`` runs there (pairs/s with compilation, figures not included).
Writes ``scaling.png`` and ``scaling.pdf`` beside the first file and prints a markdown table.
"""

from __future__ import annotations

import argparse
import json
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def device(res: dict) -> str:
    return f"{res['cpus']}-core {res['host']} CPU" if res["backend"] == "cpu" else res["device"]


def table(runs: list[dict]) -> str:
    lines = ["| device | pairs | chunk | converged | wall s (with compile) | pairs/s | compiled run s | pairs/s compiled | ms per pair compiled |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for res in runs:
        for row in res["sizes"]:
            warm = row.get("warm_stages_s", {}).get("total")
            lines.append("| {} | {}{} | {} | {} | {:.1f} | {:.3g} | {} | {} | {} |".format(
                device(res), row["pairs_done"], "" if row["complete"] else f" of {row['n']}", row["chunk"],
                row["converged"], row["wall_s"], row["pairs_per_s"],
                f"{warm:.2f}" if warm else "-", f"{row['warm_pairs_per_s']:.3g}" if warm else "-",
                f"{1e3 * warm / row['chunk']:.3g}" if warm else "-"))
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("results", nargs="+")
    ap.add_argument("--study", nargs="*", default=[], help="ffjax study summaries (benchmarks/results/study_gpu_*.json)")
    args = ap.parse_args()
    runs = []
    for path in args.results:
        with open(path) as fh:
            runs.append(json.load(fh))
    fig, ax = plt.subplots(figsize=(9.5, 4.5))
    for res in runs:
        rows = sorted(res["sizes"], key=lambda r: r["pairs_done"])
        label = f"{device(res)} (jax {res['jax']}{', ' + res['commit'] if 'commit' in res else ''})"
        line, = ax.loglog([r["pairs_done"] for r in rows], [r["pairs_per_s"] for r in rows], "o--",
                          label=label + ", with compilation")
        warm = [r for r in rows if "warm_pairs_per_s" in r]
        if warm:
            ax.loglog([r["chunk"] for r in warm], [r["warm_pairs_per_s"] for r in warm], "s-", color=line.get_color(),
                      label=label + ", compiled")
    for path in args.study:
        with open(path) as fh:
            study = json.load(fh)
        runs_one = [r for r in study["runs"] if r.get("note", "").startswith("one process")]
        ax.loglog([r["n"] for r in runs_one], [r["summary"]["pairs_per_s"] for r in runs_one], "^:",
                  label=f"{study['device'].split(' (')[0]}, ffjax study (jax {study['jax']}, {study['commit']}), "
                        "with compilation")
    # issue 7's target: 100,000 planar2 pairs in under 60 s on one H100, compilation included
    ax.loglog([1e5], [1e5 / 60.0], "k*", markersize=11, label="target: 100,000 pairs in 60 s on one H100, with compilation")
    ax.set_xlabel("pairs solved in one call (batch)")
    ax.set_ylabel("pairs / s")
    ax.set_title("planar2, T = 4 s, 200 RK4 steps, robust mode on")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))  # outside: the lines fill the axes
    fig.tight_layout()
    out = os.path.dirname(os.path.abspath(args.results[0]))
    for ext in ("png", "pdf"):
        fig.savefig(os.path.join(out, f"scaling.{ext}"), dpi=150)
    print(table(runs))


if __name__ == "__main__":
    main()
