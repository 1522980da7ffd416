# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # Free final time, non-zero momentum, thrusters and a moving target
#
# Extensions the paper's authors name:
#
# 1. **Free final time** (Rybus 2016): the cost $\int (L + w)\,dt$ with a price $w$ per
#    second; the extra unknown $T$ comes with the condition $H(t_f) = 0$.  Checked here
#    against a scan over fixed $T$ (one vmapped batch, one lane per $T$).
# 2. **Non-zero momentum and thruster forces** (Seweryn and Banaszkiewicz): the satellite
#    starts drifting and turning, and a thruster burn pushes it; the momentum history of
#    the solution equals the initial momentum plus the integral of the inputs (eq 5-6).
# 3. **Capture of a moving target**: the end-effector must end with the grasp point's
#    velocity.
# 4. **When to capture**: the time free and the grasp point on a tumbling body; the
#    end-effector meets it where it is at the optimal time.
#
# `FFJAX_NOTEBOOK_QUICK=1` (the test suite) uses one time weight and a short scan.

# %%
import os

import jax

jax.config.update("jax_enable_x64", True)

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import ffjax  # noqa: E402
from ffjax import dynamics, wrench  # noqa: E402
from ffjax.free_time import solve_free_time  # noqa: E402

QUICK = os.environ.get("FFJAX_NOTEBOOK_QUICK") == "1"
OUT = os.environ.get("FFJAX_NOTEBOOK_OUT", "notebook_output")
os.makedirs(OUT, exist_ok=True)
system = ffjax.planar2()
start, goal = np.array([0.5, 0.3]), np.array([0.8, 0.6])
solver = ffjax.SingleShooting(steps=100, reference_steps=50) if QUICK else ffjax.SingleShooting()

# %% [markdown]
# ## 1. Free final time
# For the torque cost the optimal cost falls roughly as $C/T^3$, so $J(T) = C/T^3 + wT$
# has its minimum near $(3C/w)^{1/4}$: about 3.1 s for $w = 10^{-2}$ and 5.5 s for
# $w = 10^{-3}$ on this pair.

# %%
weights = [1e-2] if QUICK else [1e-2, 1e-3]
free = {}
for w in weights:
    sol = solve_free_time(system, start, goal, time_weight=w, time_guess=4.0, solver=solver)
    free[w] = sol
    print(f"w={w:g}: converged={bool(sol.converged)} T*={float(sol.duration):.6f} s "
          f"J={float(sol.objective) + w * float(sol.duration):.8g} residual={float(sol.residual):.1e}")
    assert bool(sol.converged)

# %%
fig, ax = plt.subplots(figsize=(6, 4))
for w, sol in free.items():
    t_star = float(sol.duration)
    # +-3 %: J(T) ~ C / T^3 + w T is skewed, a parabola through +-15 % puts its vertex 1.3 % off.
    grid = t_star * np.linspace(0.97, 1.03, 5 if QUICK else 13)
    scan = ffjax.solve(system, np.tile(start, (grid.size, 1)), np.tile(goal, (grid.size, 1)), grid, solver=solver)
    assert np.all(np.asarray(scan.converged))
    j = np.asarray(scan.cost_optimal) + w * grid
    a, b, c = np.polyfit(grid, j, 2)
    k = int(np.argmin(j))
    print(f"w={w:g}: scan: smallest J={j[k]:.10g} at T={grid[k]:.5f} s, parabola vertex T={-b / (2 * a):.5f} s; "
          f"free time: T*={t_star:.5f} s, J={float(sol.objective) + w * t_star:.10g}")
    ax.plot(grid, j, "o-", label=f"fixed-T scan, w={w:g}")
    ax.axvline(t_star, ls="--", color=ax.lines[-1].get_color())
ax.set_xlabel("T [s]")
ax.set_ylabel("J = cost + w T")
ax.legend()
fig.tight_layout()
fig.savefig(os.path.join(OUT, "03_free_time.png"), dpi=120)

# %% [markdown]
# ## 2. Non-zero momentum and a thruster burn
# The satellite starts with 2 cm/s along x and 0.02 rad/s about z; a 0.5 N burn along y
# acts from 1 s to 3 s with 0.5 s smooth edges.

# %%
v0 = np.zeros(system.n_q)
v0[[0, 2]] = [0.02, 0.02]
burn = wrench.ThrusterBurn(force=(0.0, 0.5, 0.0), t_on=1.0, t_off=3.0, ramp=0.5)
sol = ffjax.solve(system, start, goal, 4.0, solver=solver, initial_velocity=v0, wrench=burn)
rec = sol.to_dicts()[0]
print({k: rec[k] for k in ("converged", "path", "residual", "iterations", "cost_optimal", "openloop_position_error")})
assert rec["converged"]

tr = sol.trajectory
lin = np.array([np.asarray(dynamics.momentum(system, q, qd)[0]) for q, qd in zip(tr.q, tr.qd)])
t = np.asarray(tr.t)
fine = np.linspace(0.0, t[-1], 100 * (t.size - 1) + 1)  # the burn's edges need a finer grid than the solver's
force = np.asarray(burn.level(fine))[:, None] * np.asarray(burn.force)
impulse = np.concatenate([[np.zeros(3)], np.cumsum(0.5 * (force[1:] + force[:-1]) * np.diff(fine)[:, None], axis=0)])[::100]
print("max |P(t) - P(0) - int F dt| =", np.abs(lin - lin[0] - impulse).max(), "N s")

fig, ax = plt.subplots(1, 2, figsize=(11, 3.8))
ax[0].plot(tr.t, lin[:, 0], label="P_x")
ax[0].plot(tr.t, lin[:, 1], label="P_y")
ax[0].plot(tr.t, lin[0, 1] + impulse[:, 1], "k:", label="P_y(0) + int F_y dt")
ax[0].legend()
ax[0].set_xlabel("t [s]")
ax[0].set_title("linear momentum [N s]")
ax[1].plot(tr.ee_position[:, 0], tr.ee_position[:, 1], label="end-effector")
ax[1].plot(tr.q[:, 0], tr.q[:, 1], label="satellite CoM")
ax[1].axis("equal")
ax[1].legend()
ax[1].set_title("paths in the inertial frame [m]")
fig.tight_layout()
fig.savefig(os.path.join(OUT, "03_momentum_and_thrusters.png"), dpi=120)

# %% [markdown]
# ## 3. Capture of a moving target
# The grasp point moves at 5 cm/s along -x when the end-effector reaches it.

# %%
capture = ffjax.solve(system, start, goal, 4.0, solver=solver, goal_velocity=[-0.05, 0.0])
rec = capture.to_dicts()[0]
print({k: rec[k] for k in ("converged", "path", "residual", "cost_optimal", "openloop_velocity_error")})
print("final end-effector velocity:", np.asarray(capture.trajectory.ee_velocity[-1]))
assert rec["converged"]

# %% [markdown]
# ## 4. When to capture a tumbling target
# The grasp point sits 0.1 m from the centre of a target body turning at 0.1 rad/s.  With
# the time free (price $w$ per second) the end-effector meets it where it is at the optimal
# $T^*$, with its velocity; the condition on $T$ is $H(t_f) + \nu^T \partial\psi/\partial t_f = 0$,
# the derivative of the terminal function in $t_f$ by autodiff (`ffjax.target`).

# %%
from ffjax.target import RotatingTarget, state  # noqa: E402

tumbling = RotatingTarget(center=np.array([0.9, 0.6]), offset=np.array([-0.1, 0.0]), rate=np.array(0.1))
meet = solve_free_time(system, start, target=tumbling, time_weight=1e-2, time_guess=4.0, solver=solver)
rec = meet.to_dicts()[0]
print({k: rec[k] for k in ("converged", "residual", "iterations", "time", "objective", "openloop_position_error")})
assert rec["converged"]
t_star = float(meet.duration)
arc = np.array([np.asarray(state(tumbling, t)[0]) for t in np.linspace(0.0, 1.5 * t_star, 60)])
grasp, grasp_v = (np.asarray(a) for a in state(tumbling, t_star))
print("grasp point at T*:", grasp, "its velocity:", grasp_v, "end-effector:", np.asarray(meet.trajectory.ee_velocity[-1]))

fig, ax = plt.subplots(figsize=(5, 4))
ax.plot(meet.trajectory.ee_position[:, 0], meet.trajectory.ee_position[:, 1], label="end-effector")
ax.plot(arc[:, 0], arc[:, 1], "k:", label="grasp point, 0 to 1.5 T*")
ax.plot(*grasp, "ro", label=f"capture at T* = {t_star:.3f} s")
ax.axis("equal")
ax.legend()
ax.set_title("capture of a tumbling target [m]")
fig.tight_layout()
fig.savefig(os.path.join(OUT, "03_tumbling_capture.png"), dpi=120)
