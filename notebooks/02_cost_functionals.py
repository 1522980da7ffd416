# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # Cost functionals beyond the paper's torque norm
#
# The paper minimizes $\int \tfrac12 u^T u\,dt$ and names other goals it could not try,
# "minimize disturbance on the satellite" first.  In ffjax a running cost is any
# `L(x, u, t, system)` written in `jax.numpy`; the costate equations and the control
# from $\partial H/\partial u = 0$ are derived from it by autodiff, so every cost goes
# through the same solver.  Here: the planar2 paper pair, six costs, each optimum
# evaluated under every other cost, and the torques and satellite attitude side by side.
#
# Open with `jupytext --to notebook 02_cost_functionals.py`, or run it as a script.
# `FFJAX_NOTEBOOK_QUICK=1` (the test suite) uses a coarser time grid.

# %%
import json
import os

import jax

jax.config.update("jax_enable_x64", True)

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import ffjax  # noqa: E402
from ffjax import costs  # noqa: E402

QUICK = os.environ.get("FFJAX_NOTEBOOK_QUICK") == "1"
OUT = os.environ.get("FFJAX_NOTEBOOK_OUT", "notebook_output")
os.makedirs(OUT, exist_ok=True)
system = ffjax.planar2()
start, goal, T = np.array([0.5, 0.3]), np.array([0.8, 0.6]), 4.0
solver = ffjax.SingleShooting(steps=100, reference_steps=50) if QUICK else ffjax.SingleShooting()

# %% [markdown]
# The built-in costs (`ffjax.costs.BUILTIN`): each alternative is combined with the torque
# norm, which keeps $\partial^2 H / \partial u^2$ positive definite.

# %%
for name, cost in costs.BUILTIN.items():
    print(f"{name:20s} {cost!r}")

# %%
names = ["torque", "satellite_rate", "reaction_wrench"] if QUICK else list(costs.BUILTIN)
solutions = {name: ffjax.solve(system, start, goal, T, solver=solver, cost=costs.BUILTIN[name]) for name in names}
for name, sol in solutions.items():
    print(f"{name:20s} converged={bool(sol.converged)} residual={float(sol.residual):.1e} "
          f"iterations={int(sol.iterations)} torque cost={float(sol.cost_optimal):.6g}")
assert all(bool(s.converged) for s in solutions.values())


# %% [markdown]
# Each optimum (rows) under each criterion (columns).  The diagonal is the smallest entry
# of its column: every optimum is best at what it minimizes.

# %%
def value(cost, sol):
    tr = sol.trajectory
    return float(costs.functional_value(cost, system, tr.t, np.concatenate([tr.q, tr.qd], axis=1), tr.u))


table = np.array([[value(costs.BUILTIN[c], solutions[r]) for c in names] for r in names])
print("optimum of \\ under".ljust(22) + "".join(f"{c:>20s}" for c in names))
for r, row in zip(names, table):
    print(f"{r:22s}" + "".join(f"{v:20.6g}" for v in row))
assert np.all(np.argmin(table, axis=0) == np.arange(len(names)))
gain = 1.0 - np.diag(table) / table[0]  # each optimum against the torque optimum, on its own criterion
print("own-criterion gain over the torque optimum:", dict(zip(names, np.round(gain, 5).tolist())))
with open(os.path.join(OUT, "02_cost_table.json"), "w") as fh:
    json.dump(dict(costs=names, table=table.tolist(), gain_over_torque_optimum=gain.tolist(),
                   torque_cost=[float(solutions[r].cost_optimal) for r in names],
                   iterations=[int(solutions[r].iterations) for r in names]), fh, indent=2)

# %% [markdown]
# Torques and the satellite's attitude along each optimum.

# %%
fig, axes = plt.subplots(1, 3, figsize=(14, 3.8))
for name, sol in solutions.items():
    tr = sol.trajectory
    axes[0].plot(tr.t, tr.u[:, 0], label=name)
    axes[1].plot(tr.t, tr.u[:, 1], label=name)
    axes[2].plot(tr.t, np.degrees(tr.q[:, 2]), label=name)
for ax, title in zip(axes, ["joint 1 torque [N m]", "joint 2 torque [N m]", "satellite attitude [deg]"]):
    ax.set_title(title)
    ax.set_xlabel("t [s]")
    ax.grid(alpha=0.3)
axes[2].legend(fontsize=7)
fig.tight_layout()
fig.savefig(os.path.join(OUT, "02_cost_functionals.png"), dpi=120)
