"""Figures (matplotlib, PNG + PDF): study statistics and per-pair paper-style plots."""

from __future__ import annotations

import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ffjax.atomic import atomic_file  # noqa: E402


def _save(fig, out: str, name: str) -> list[str]:
    """``out/name.png`` and ``.pdf``, each written whole under another name and renamed (two
    processes of a study that merge at once leave one's file, never a mixture)."""
    paths = []
    for ext in ("png", "pdf"):
        p = os.path.join(out, f"{name}.{ext}")
        with atomic_file(p, "wb") as fh:
            fig.savefig(fh, format=ext, dpi=130, bbox_inches="tight")
        paths.append(p)
    plt.close(fig)
    return paths


def study_figures(rows: list[dict], system_name: str, out: str) -> list[str]:
    """Histogram of reductions (paper mean marked), cost scatter, start/goal map.

    Vectorized (boolean masks, one LineCollection; above 2,000 pairs rasterized markers and
    a hexagonal-bin map): a 100,000-pair study renders in seconds (the per-pair plotting
    before took 7 min on the 2-core CPU)."""
    from matplotlib.collections import LineCollection

    use = np.array([r["converged"] == "true" and r["reduction"] != "" for r in rows], dtype=bool)
    num = lambda key, mask: np.array([float(r[key]) for r, m in zip(rows, mask) if m])  # noqa: E731
    red, cs, co = num("reduction", use), num("cost_straight", use), num("cost_optimal", use)
    ends = np.array([[float(r[k]) for k in ("start_x", "start_y", "goal_x", "goal_y")] for r in rows]).reshape(-1, 4)
    many = len(rows) > 2000
    files = []
    fig, ax = plt.subplots(figsize=(6, 4))
    if red.size:
        ax.hist(100 * red, bins=max(5, min(60 if many else 30, red.size // 2)), color="tab:blue", alpha=0.8)
        ax.axvline(100 * red.mean(), color="tab:blue", ls="--", label=f"ffjax mean {100 * red.mean():.1f} %")
    if system_name == "planar2":
        ax.axvline(49.4, color="tab:red", ls=":", label="paper mean 49.4 %")
    ax.set_xlabel("cost reduction (%)")
    ax.set_ylabel("pairs")
    ax.set_title(f"{system_name}: {red.size} converged pairs with a straight-line reference")
    ax.legend(loc="best")  # the bars at 100 % can be the highest
    files += _save(fig, out, "reduction_histogram")

    fig, ax = plt.subplots(figsize=(5, 5))
    if cs.size:
        ax.loglog(cs, co, "o", ms=1.5 if many else 4, alpha=0.3 if many else 1.0, rasterized=many)
        lim = [min(cs.min(), co.min()) * 0.8, max(cs.max(), co.max()) * 1.2]
        ax.plot(lim, lim, "k-", lw=0.8, label="equal cost")
        ax.legend(loc="upper left")
    ax.set_xlabel(r"cost_straight (N$^2$ m$^2$ s)")
    ax.set_ylabel(r"cost_optimal (N$^2$ m$^2$ s)")
    files += _save(fig, out, "cost_scatter")

    fig, ax = plt.subplots(figsize=(6, 5))
    if many:  # too many markers to see: mean reduction per goal cell, converged pairs only
        if use.any():
            hb = ax.hexbin(ends[use, 2], ends[use, 3], C=100 * red, reduce_C_function=np.mean, gridsize=30,
                           cmap="viridis", vmin=0, vmax=100)
            fig.colorbar(hb, ax=ax, label="mean reduction (%) of the pairs ending in a cell")
        ax.set_title(f"{use.sum()} of {len(rows)} pairs converged with a regular straight line", fontsize=9)
    else:
        ax.add_collection(LineCollection(ends.reshape(-1, 2, 2), colors="0.8", linewidths=0.6, zorder=0))
        if (~use).any():
            ax.scatter(ends[~use, 2], ends[~use, 3], c="red", marker="x", s=30, label="singular / unconverged (goal)")
        if use.any():
            sc = ax.scatter(ends[use, 2], ends[use, 3], c=100 * red, cmap="viridis", s=25, label="goal")
            ax.scatter(ends[use, 0], ends[use, 1], c=100 * red, cmap="viridis", s=25, marker="s", label="start")
            fig.colorbar(sc, ax=ax, label="reduction (%)")
        ax.autoscale_view()
        ax.legend(fontsize=7, loc="upper right")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal")
    files += _save(fig, out, "pairs_map")
    return files


def plot_pair(system_name: str, start, goal, duration: float, out: str, steps: int = 200) -> list[str]:
    """Straight line vs optimal for one pair: EE path, EE position (and velocity), joint
    angles and torques (paper Fig 2-4, 7-8 planar; Fig 10-13 spatial)."""
    import jax.numpy as jnp

    from ffjax import solution as fs
    from ffjax.ik import initial_state
    from ffjax.kinematics import end_effector_position, end_effector_velocity
    from ffjax.reference import straight_line
    from ffjax.system import preset
    import jax

    system = preset(system_name)
    os.makedirs(out, exist_ok=True)
    sol = fs.solve(system, start, goal, duration, solver=fs.SingleShooting(steps=steps))
    x0 = initial_state(system, start)
    ref = straight_line(system, jnp.asarray(x0[: system.n_q]), jnp.asarray(start, dtype=float), jnp.asarray(goal, dtype=float), duration)
    tr = sol.trajectory
    ref_ee = np.asarray(jax.vmap(lambda q: end_effector_position(system, q))(ref.q))
    ref_v = np.asarray(jax.vmap(lambda q, v: end_effector_velocity(system, q, v))(ref.q, ref.qd))
    label = "optimal" + ("" if bool(sol.converged) else " (NOT converged)")
    nb, n = system.n_base, system.n_joints
    files = []
    axes_names = "xyz"[: system.n_task]
    if system.planar:
        fig, ax = plt.subplots(figsize=(5, 5))
        ax.plot(ref_ee[:, 0], ref_ee[:, 1], "b--", label="straight line")
        ax.plot(tr.ee_position[:, 0], tr.ee_position[:, 1], "r-", label=label)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_aspect("equal")
        ax.legend()
        files += _save(fig, out, "ee_path_xy")
    fig, axs = plt.subplots(2, system.n_task, figsize=(4 * system.n_task, 6), squeeze=False)
    for i, a in enumerate(axes_names):
        axs[0, i].plot(ref.t, ref_ee[:, i], "b--", label="straight line")
        axs[0, i].plot(tr.t, tr.ee_position[:, i], "r-", label=label)
        axs[0, i].set_ylabel(f"r_ee,{a} (m)")
        axs[1, i].plot(ref.t, ref_v[:, i], "b--")
        axs[1, i].plot(tr.t, tr.ee_velocity[:, i], "r-")
        axs[1, i].set_ylabel(f"v_ee,{a} (m/s)")
        axs[1, i].set_xlabel("t (s)")
    axs[0, 0].legend()
    files += _save(fig, out, "ee_position_velocity")
    fig, axs = plt.subplots(2, n, figsize=(4 * n, 6), squeeze=False)
    for j in range(n):
        axs[0, j].plot(ref.t, np.degrees(ref.q[:, nb + j]), "b--", label="straight line")
        axs[0, j].plot(tr.t, np.degrees(tr.q[:, nb + j]), "r-", label=label)
        axs[0, j].set_ylabel(f"theta_{j + 1} (deg)")
        axs[1, j].plot(ref.t, ref.u[:, j], "b--")
        axs[1, j].plot(tr.t, tr.u[:, j], "r-")
        axs[1, j].set_ylabel(f"u_{j + 1} (N m)")
        axs[1, j].set_xlabel("t (s)")
    axs[0, 0].legend()
    files += _save(fig, out, "joints_torques")
    return files
