# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # Reproducing Rybus, Seweryn and Sasiadek
#
# 1. The planar 2-DOF test-bed system: the pair start [0.5, 0.3] m, goal [0.8, 0.6] m,
#    T = 4 s, straight line against optimum (the paper's Fig 2-4, 7-8).
# 2. The Monte Carlo study of Section 4 (30 random pairs; paper: mean reduction 49.4 %,
#    lowest 19.67 %).
# 3. The spatial 4-DOF LEMUR case (paper: 11.4 -> 3.56, 68 %) with the preset's assumed
#    link data (spec §4): the straight line and the optimum (about 23 min on a 2-core CPU).
#
# `FFJAX_NOTEBOOK_QUICK=1` (the test suite) runs 4 pairs instead of 30 and skips the
# lemur4 optimum.

# %%
import os

import jax

from ffjax.cli import large_thread_stacks, serial_lapack

large_thread_stacks()  # before the first computation: XLA's compile threads need them for lemur4 (README)
serial_lapack()  # one OpenBLAS thread: its busy-waiting threads slowed the SQP's decompositions 9x on a busy CPU
jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import ffjax  # noqa: E402
from ffjax.plot import plot_pair  # noqa: E402
from ffjax.study import run_study  # noqa: E402

QUICK = os.environ.get("FFJAX_NOTEBOOK_QUICK") == "1"
OUT = os.environ.get("FFJAX_NOTEBOOK_OUT", "notebook_output")
os.makedirs(OUT, exist_ok=True)

# %% [markdown]
# ## 1. The planar2 paper pair

# %%
planar = ffjax.planar2()
sol = ffjax.solve(planar, [0.5, 0.3], [0.8, 0.6], 4.0)
rec = sol.to_dicts()[0]
for key in ("reference", "converged", "cost_straight", "cost_optimal", "reduction", "residual", "iterations", "peak_torque"):
    print(f"{key:>16s}: {rec[key]}")
assert rec["converged"] and rec["reduction"] > 0

# %%
files = plot_pair("planar2", [0.5, 0.3], [0.8, 0.6], 4.0, OUT)
print("\n".join(os.path.basename(f) for f in files))

# %% [markdown]
# ## 2. The Monte Carlo study (spec §4: rectangle P_A = [0.4, 0.2], P_B = [1.0, 0.8], T = 4 s)
# The full study is the README's main command, `make study`.

# %%
n = 4 if QUICK else 30
options = dict(chunk=2, steps=100, robust=False) if QUICK else dict(chunk=32, steps=200, robust=True)
summary = run_study(system_name="planar2", n=n, seed=0, pairs_file=None, duration=4.0, out=os.path.join(OUT, "study"),
                    quiet=True, **options)
for key in ("n", "n_converged", "n_reference_singular", "mean_reduction", "min_reduction", "max_reduction", "wall_s"):
    print(f"{key:>22s}: {summary[key]}")
print("paper: mean 0.494, min 0.1967 (30 pairs)")
assert summary["n_converged"] >= 1

# %% [markdown]
# ## 3. lemur4, the paper case (start [0.8, -0.1, 0.4] m, goal [0.8, -0.1, 0.6] m, T = 4 s)

# %%
lemur = ffjax.lemur4()
ref = ffjax.reference(lemur, [0.8, -0.1, 0.4], [0.8, -0.1, 0.6], 4.0)
print({k: ref[k] for k in ("reference", "cost_straight", "peak_torque")})
print("paper (real link data): straight line 11.4, optimum 3.56 (68 %)")
assert ref["reference"] == "ok"
if not QUICK:
    lem = ffjax.solve(lemur, [0.8, -0.1, 0.4], [0.8, -0.1, 0.6], 4.0)
    print(lem.to_dicts()[0])
