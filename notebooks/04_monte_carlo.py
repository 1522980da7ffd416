# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # A larger Monte Carlo study, statistics, figures and multi-start
#
# `ffjax study` solves random pairs in vmapped chunks, appends the results to disk as each
# chunk finishes and resumes an interrupted run.  Here a study of 200 planar2 pairs (the
# paper's rectangle), its statistics with a bootstrap interval for the mean reduction, the
# study figures, and a multi-start pass that looks for cheaper extremals.
#
# `FFJAX_NOTEBOOK_QUICK=1` (the test suite) runs 4 pairs and one perturbed start each.

# %%
import csv
import os

import jax

jax.config.update("jax_enable_x64", True)

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import ffjax  # noqa: E402
from ffjax.multistart import solve_multistart  # noqa: E402
from ffjax.study import random_pairs, run_study  # noqa: E402

QUICK = os.environ.get("FFJAX_NOTEBOOK_QUICK") == "1"
OUT = os.environ.get("FFJAX_NOTEBOOK_OUT", "notebook_output")
os.makedirs(OUT, exist_ok=True)

# %%
n = 4 if QUICK else 200
options = dict(chunk=2, steps=100, robust=False) if QUICK else dict(chunk=64, steps=200, robust=True)
folder = os.path.join(OUT, "study-mc")
summary = run_study(system_name="planar2", n=n, seed=1, pairs_file=None, duration=4.0, out=folder, quiet=True,
                    **options)
print({k: summary[k] for k in ("n", "n_converged", "n_reference_singular", "mean_reduction", "min_reduction",
                               "max_reduction", "wall_s", "pairs_per_s")})

# %%
with open(os.path.join(folder, "results.csv")) as fh:
    rows = list(csv.DictReader(fh))
red = np.array([float(r["reduction"]) for r in rows if r["converged"] == "true" and r["reduction"]])
rng = np.random.default_rng(0)
boot = np.array([rng.choice(red, red.size).mean() for _ in range(2000)]) if red.size else np.array([np.nan])
print(f"{red.size} pairs in the statistics: mean reduction {red.mean():.4f}, "
      f"95 % bootstrap interval [{np.quantile(boot, 0.025):.4f}, {np.quantile(boot, 0.975):.4f}] (paper: 0.494)")
assert red.size >= 1 and np.all(red <= 1.0)

fig, ax = plt.subplots(figsize=(6, 4))
ax.hist(100 * red, bins=20)
ax.axvline(49.4, color="k", ls="--", label="paper mean 49.4 %")
ax.set_xlabel("reduction [%]")
ax.legend()
fig.tight_layout()
fig.savefig(os.path.join(OUT, "04_reductions.png"), dpi=120)

# %% [markdown]
# ## Multi-start over the paper's 30-pair study
# Every pair of the 30-pair study (seed 0, the README's main command) is solved again
# from 8 perturbed costate guesses (relative spread 0.3); a pair counts as improved when a
# start converged to an extremal cheaper than the default one by more than 1e-6.

# %%
if QUICK:  # 4 pairs x 1 start: the batch size of the solver tests (their compiled programs are reused)
    pairs = np.array([[float(r[c]) for c in ("start_x", "start_y", "goal_x", "goal_y")] for r in rows[:4]])
    solver, n_starts = ffjax.SingleShooting(steps=100, reference_steps=50), 1
else:
    pairs, solver, n_starts = random_pairs("planar2", 30, 0), ffjax.SingleShooting(), 8
ms = solve_multistart(ffjax.planar2(), pairs[:, :2], pairs[:, 2:], 4.0, n_starts=n_starts, spread=0.3, seed=0,
                      solver=solver)
ok = np.isfinite(ms.default_cost)
gain = 1.0 - ms.best_cost / ms.default_cost
print(f"{len(pairs)} pairs, {int(ok.sum())} with a converged default extremal, {int(ms.improved.sum())} improved by "
      f"a perturbed start; converged starts per pair: {ms.n_converged_starts.tolist()}; distinct extremals per pair: "
      f"{ms.n_extremals.tolist()}; gains where improved: {np.round(gain[ms.improved], 4).tolist()}")
assert np.all(ms.best_cost[ok] <= ms.default_cost[ok])
