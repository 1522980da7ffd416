"""Independent cross-check of ffjax's dynamics with MuJoCo MJX (float64).

A *torque history* is an initial state ``x0 = [q; q_dot]`` (ffjax coordinates) and joint
torques ``u`` (K+1, n) at K+1 uniform knots on ``[0, T]``, linearly interpolated in
between.  It is replayed twice, open loop:

* **MJX**: the model of :func:`ffjax.mjcf.to_mjcf` with ``actuator="rate"`` (the torque is
  the actuator activation ``act``; ``ctrl`` is the slope of the current knot interval, so
  MuJoCo integrates the piecewise linear torque exactly), stepped with MuJoCo's own
  **RK4** integrator (``mjINT_RK4``: ``mjx.forward`` then ``mjx.rungekutta4``, which is
  ``mjx.step`` for that integrator; classical 4-stage tableau on qpos, qvel and act, the
  free joint's quaternion advanced by its exponential map), ``substeps`` steps per knot
  interval, in float64, ``jax.vmap`` over a batch of histories.
* **ffjax**: RK4 (:func:`ffjax.integrate.rk4_step`, the step of ``ffjax.integrate.rk4``)
  of :func:`ffjax.dynamics.forward_dynamics` on the same grid.

Both replays are sampled at the knots and compared in the inertial frame: end-effector
position (MJX site ``end_effector``), joint angles, satellite CoM position, satellite
attitude (angle of ``R_mjx^T R_ffjax``).  MJX's system momentum comes from MuJoCo's own
quantities (``mjx.subtree_vel``: linear momentum ``M v_com`` and angular momentum
``L_com + r_com x M v_com`` about the inertial origin, of the satellite's subtree, i.e. the
whole system); with no satellite wrench it must stay at its initial value.  All coordinate
and frame conventions are mapped in one place, the docstring of :mod:`ffjax.mjcf`.

Orders (measured, :func:`convergence`, ``tests/test_mjx.py``): both engines converge to the
same solution.  ffjax's RK4 (Euler angles) is fourth order in everything.  MuJoCo's RK4 is
fourth order in hinge and slide coordinates (all of planar2, lemur4's joint angles; for
planar2 the two discretizations are the same to round-off), but it advances the free
joint's quaternion by the exponential map of the RK-weighted body angular velocity, which
is only second order in the attitude of a 3-D tumbling body: lemur4's satellite attitude,
hence its base position and end-effector, converge at second order in MJX.  At the
check-mjx step (1 ms) that error is about 1e-11 rad on the paper case.

Import cost: this module imports ``mujoco`` and ``mujoco.mjx``; the CLI imports it lazily.
Float64 must be enabled by the caller (``jax_enable_x64``); MJX's ``put_model`` keeps the
model's float64 arrays and ``make_data`` allocates with the default float dtype, so both are
float64 once x64 is on (checked in :func:`mjx_model`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import sys
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

with contextlib.redirect_stdout(sys.stderr):  # MJX prints its optional-Warp import failures on stdout
    from mujoco import mjx

from ffjax import dynamics, mjcf
from ffjax import kinematics as kin
from ffjax.integrate import rk4_step
from ffjax.system import System

Array = jax.Array

# Paper cases (spec §4) replayed by ``ffjax check-mjx``.
PAPER_CASES = {
    "planar2": dict(start=[0.5, 0.3], goal=[0.8, 0.6], duration=4.0),
    "lemur4": dict(start=[0.8, -0.1, 0.4], goal=[0.8, -0.1, 0.6], duration=4.0),
}
# Pass thresholds of the check: m, rad, m, rad, N s and N m s.
TOLERANCES = dict(position=1e-6, joint=1e-6, base=1e-6, attitude=1e-6, momentum=1e-9)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Samples:
    """A replay sampled at the K+1 knots (leading batch axis for a batch)."""

    end_effector: Array  # (K+1, 3)    inertial frame, m
    joints: Array  # (K+1, n)    rad
    base_position: Array  # (K+1, 3)    satellite CoM, m
    base_rotation: Array  # (K+1, 3, 3) satellite frame -> inertial
    linear_momentum: Array  # (K+1, 3)    N s
    angular_momentum: Array  # (K+1, 3)    about the inertial origin, N m s


def _require_x64() -> None:
    if not jax.config.jax_enable_x64:
        raise ValueError("the MJX cross-check needs float64: enable jax_enable_x64 before calling it")


def mjx_model(system: System) -> tuple[mujoco.MjModel, mjx.Model]:
    """The CPU model and the MJX model (JAX implementation, float64) of ``system`` with the
    ``"rate"`` actuators and the RK4 integrator.  The timestep is set per replay."""
    _require_x64()
    mj = mujoco.MjModel.from_xml_string(mjcf.to_mjcf(system, integrator="RK4", actuator="rate"))
    mx = mjx.put_model(mj, impl="jax")
    if mx.body_mass.dtype != jnp.float64:
        raise ValueError(f"MJX model is {mx.body_mass.dtype}, expected float64")
    return mj, mx


def _ids(mj: mujoco.MjModel) -> tuple[int, int]:
    site = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_SITE, "end_effector")
    body = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_BODY, "satellite")
    return site, body


def mjx_observe(system: System, mx: mjx.Model, d: mjx.Data, site: int, body: int) -> tuple:
    """End-effector, joints, satellite CoM and rotation, momentum from MuJoCo quantities of
    ``d`` *after* ``mjx.forward`` at its state: ``site_xpos``, ``qpos``, ``xipos``, ``xmat``
    and ``mjx.subtree_vel`` of the satellite's subtree (the whole system)."""
    d = mjx.subtree_vel(mx, d)
    mass = mx.body_subtreemass[body]
    lin = mass * d._impl.subtree_linvel[body]
    ang = d._impl.subtree_angmom[body] + jnp.cross(d.subtree_com[body], lin)
    nb = 3 if system.planar else 7
    return d.site_xpos[site], d.qpos[nb:], d.xipos[body], d.xmat[body], lin, ang


def replay_mjx(system: System, mx: mjx.Model, site: int, body: int, x0: Array, u: Array, duration, substeps) -> Samples:
    """MJX replay of one torque history: ``x0`` (2 n_q,), ``u`` (K+1, n), ``substeps`` RK4
    steps per knot interval (may be traced: one compilation serves every step size).
    Jittable and vmappable.

    Each step is ``mjx.forward`` followed by ``mjx.rungekutta4``, which is what
    ``mjx.step`` does for the RK4 integrator; calling the two here lets the forward pass of
    the first step of each interval provide the sample at the knot (saving a second
    compiled copy of the kinematics).  Pass K samples the final state with one more step,
    whose result is discarded."""
    knots = u.shape[0] - 1
    dt = duration / knots
    m = mx.tree_replace({"opt.timestep": jnp.asarray(dt / substeps, dtype=jnp.float64)})
    qpos, qvel = mjcf.state_to_mujoco(system, x0)
    d0 = mjx.make_data(m).replace(qpos=qpos, qvel=qvel)
    obs0 = jax.eval_shape(lambda dd: mjx_observe(system, m, mjx.forward(m, dd), site, body), d0)
    obs0 = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), obs0)

    def interval(d, k):
        kk = jnp.minimum(k, knots - 1)
        # act is reset to the exact knot torque; ctrl (the torque rate) is constant over the interval.
        d = d.replace(act=u[k], ctrl=(u[kk + 1] - u[kk]) / dt)

        def step(i, carry):
            dd, obs = carry
            dd = mjx.forward(m, dd)
            obs = jax.lax.cond(i == 0, lambda: mjx_observe(system, m, dd, site, body), lambda: obs)
            return mjx.rungekutta4(m, dd), obs

        n = jnp.where(k < knots, substeps, 1)
        return jax.lax.fori_loop(0, n, step, (d, obs0))

    _, obs = jax.lax.scan(interval, d0, jnp.arange(knots + 1))
    return Samples(*obs)


def ffjax_observe(system: System, x: Array) -> tuple:
    """The same quantities as :func:`mjx_observe` from ffjax's kinematics and momentum."""
    q, qd = x[: system.n_q], x[system.n_q :]
    fr = kin.frames(system, q)
    lin, ang = dynamics.momentum(system, q, qd)
    return fr.end_effector, q[system.n_base :], fr.base_position, fr.base_rotation, lin, ang


def replay_ffjax(system: System, x0: Array, u: Array, duration, substeps) -> Samples:
    """ffjax replay on the same grid as :func:`replay_mjx`: ``substeps`` steps of
    :func:`ffjax.integrate.rk4_step` (the step of ``rk4``, here in a ``fori_loop`` so that
    ``substeps`` may be traced) of ``forward_dynamics`` per knot interval."""
    knots = u.shape[0] - 1
    dt = duration / knots
    h = dt / substeps
    nq = system.n_q

    def interval(x, k):
        slope = (u[k + 1] - u[k]) / dt

        def rhs(t, y):
            return jnp.concatenate([y[nq:], dynamics.forward_dynamics(system, y[:nq], y[nq:], u[k] + slope * t)])

        x = jax.lax.fori_loop(0, substeps, lambda i, y: rk4_step(rhs, i * h, y, h), x)
        return x, ffjax_observe(system, x)

    _, rest = jax.lax.scan(interval, x0, jnp.arange(knots))
    first = ffjax_observe(system, x0)
    return Samples(*(jnp.concatenate([a[None], b]) for a, b in zip(first, rest)))


def rotation_angle(a: Array, b: Array) -> Array:
    """Angle (rad) of the rotation ``a^T b`` between two rotation matrices (..., 3, 3)."""
    r = jnp.swapaxes(a, -1, -2) @ b
    skew = jnp.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1)
    cos = 0.5 * (jnp.trace(r, axis1=-2, axis2=-1) - 1.0)
    return jnp.arctan2(0.5 * jnp.linalg.norm(skew, axis=-1), cos)


def compare(mjx_run: Samples, ffjax_run: Samples) -> dict[str, float]:
    """Largest differences over the batch and the knots (norms of 3-vectors)."""
    norm = lambda a, b: float(jnp.max(jnp.linalg.norm(a - b, axis=-1)))  # noqa: E731
    lin0 = mjx_run.linear_momentum[..., :1, :]
    ang0 = mjx_run.angular_momentum[..., :1, :]
    return dict(
        max_position_error=norm(mjx_run.end_effector, ffjax_run.end_effector),
        max_joint_error=float(jnp.max(jnp.abs(mjx_run.joints - ffjax_run.joints))),
        max_base_error=norm(mjx_run.base_position, ffjax_run.base_position),
        max_attitude_error=float(jnp.max(rotation_angle(mjx_run.base_rotation, ffjax_run.base_rotation))),
        linear_momentum_drift=norm(mjx_run.linear_momentum, lin0),
        angular_momentum_drift=norm(mjx_run.angular_momentum, ang0),
        max_linear_momentum_mismatch=norm(mjx_run.linear_momentum, ffjax_run.linear_momentum),
        max_angular_momentum_mismatch=norm(mjx_run.angular_momentum, ffjax_run.angular_momentum),
    )


@jax.jit
def _ffjax_batch(system, x0, u, duration, substeps):
    return jax.vmap(lambda x, uu: replay_ffjax(system, x, uu, duration, substeps))(x0, u)


class Replayer:
    """Compiled batched replays of one system: :meth:`mjx` and :meth:`ffjax` take ``x0``
    (B, 2 n_q) and ``u`` (B, K+1, n) and return :class:`Samples` with a leading batch axis.
    One compilation per batch shape serves every ``duration`` and ``substeps``.

    The MJX model is closed over (compile-time constants), not passed as an argument:
    on the CPU this made the lemur4 replay about 3x faster (constant folding of the model
    fields); the MJX program is compiled per :class:`Replayer`."""

    def __init__(self, system: System):
        self.system = system
        self.mj, self.mx = mjx_model(system)
        self.site, self.body = _ids(self.mj)
        mx, site, body = self.mx, self.site, self.body

        def batch(x0, u, duration, substeps):
            return jax.vmap(lambda x, uu: replay_mjx(system, mx, site, body, x, uu, duration, substeps))(x0, u)

        self._mjx = jax.jit(batch)

    def mjx(self, x0, u, duration, substeps: int) -> Samples:
        return self._mjx(jnp.asarray(x0), jnp.asarray(u), jnp.asarray(float(duration)), jnp.asarray(substeps))

    def ffjax(self, x0, u, duration, substeps: int) -> Samples:
        return _ffjax_batch(self.system, jnp.asarray(x0), jnp.asarray(u), jnp.asarray(float(duration)), jnp.asarray(substeps))


def straight_line_history(system: System, start, goal, duration, knots: int, steps: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """``(x0 (2 n_q,), u (knots+1, n))``: the straight-line reference (spec §3) from rest at
    ``start``, its inverse-dynamics torques linearly interpolated onto ``knots`` uniform
    intervals.  (The torque jumps at the ends of the ramps are spread over one interval;
    both engines replay the same history, so this does not enter the comparison.)"""
    from ffjax.ik import initial_state
    from ffjax.reference import straight_line

    x0 = initial_state(system, start)
    ref = jax.jit(straight_line, static_argnames=("steps",))(
        system, jnp.asarray(x0[: system.n_q]), jnp.asarray(start, dtype=jnp.float64), jnp.asarray(goal, dtype=jnp.float64),
        jnp.asarray(float(duration)), steps=steps)
    if bool(ref.singular):
        raise ValueError(f"the straight line {list(start)} -> {list(goal)} is dynamically singular: no reference to replay")
    t_ref, u_ref = np.asarray(ref.t), np.asarray(ref.u)
    keep = np.concatenate([[True], np.diff(t_ref) > 0])  # phase boundaries appear twice
    t = np.linspace(0.0, float(duration), knots + 1)
    u = np.stack([np.interp(t, t_ref[keep], u_ref[keep, j]) for j in range(system.n_joints)], axis=1)
    return x0, u


def _finite_or_none(v):
    return float(v) if np.isfinite(v) else None


def check(system: System, x0, u, duration, substeps: int, replayer: Replayer | None = None) -> dict:
    """Replay a batch (``x0`` (B, 2 n_q), ``u`` (B, K+1, n)) in MJX and in ffjax and compare.
    Returns the errors of :func:`compare`, ``momentum_drift`` (the larger drift), ``passed``
    (every error within :data:`TOLERANCES`) and the wall times (compilation included)."""
    rep = Replayer(system) if replayer is None else replayer
    x0, u = np.atleast_2d(x0), np.asarray(u)
    u = u[None] if u.ndim == 2 else u
    t = time.perf_counter()
    a = jax.block_until_ready(rep.mjx(x0, u, duration, substeps))
    t_mjx = time.perf_counter() - t
    t = time.perf_counter()
    b = jax.block_until_ready(rep.ffjax(x0, u, duration, substeps))
    t_ff = time.perf_counter() - t
    out = compare(a, b)
    out["momentum_drift"] = max(out["linear_momentum_drift"], out["angular_momentum_drift"])
    tol = TOLERANCES
    out["passed"] = bool(
        out["max_position_error"] < tol["position"] and out["max_joint_error"] < tol["joint"]
        and out["max_base_error"] < tol["base"] and out["max_attitude_error"] < tol["attitude"]
        and out["momentum_drift"] < tol["momentum"])
    out = {k: (_finite_or_none(v) if isinstance(v, float) else v) for k, v in out.items()}
    if any(v is None for v in out.values()):
        out["passed"] = False
    knots = u.shape[1] - 1
    out.update(batch=int(u.shape[0]), knots=knots, substeps=substeps, timestep=float(duration) / (knots * substeps),
               integrator="RK4 (MJX: mjINT_RK4, mjx.forward + mjx.rungekutta4; ffjax: integrate.rk4_step)", mjx_wall_s=t_mjx, ffjax_wall_s=t_ff)
    return out


ERROR_KEYS = ("max_position_error", "max_joint_error", "max_base_error", "max_attitude_error")


def convergence(system: System, x0, u, duration, substeps=(1, 2, 4, 8), reference_substeps: int = 64,
                replayer: Replayer | None = None) -> list[dict]:
    """Errors against the converged solution (ffjax at ``reference_substeps`` per knot
    interval) of both engines at each step size, with the observed orders
    ``log2(e(h) / e(h/2))``.  ``substeps`` is traced, so this costs no extra compilation."""
    rep = Replayer(system) if replayer is None else replayer
    x0, u = np.atleast_2d(x0), np.asarray(u)
    u = u[None] if u.ndim == 2 else u
    knots = u.shape[1] - 1
    exact = rep.ffjax(x0, u, duration, reference_substeps)
    rows = []
    for s in substeps:
        a, b = rep.mjx(x0, u, duration, s), rep.ffjax(x0, u, duration, s)
        ea, eb, eab = compare(a, exact), compare(b, exact), compare(a, b)
        rows.append(dict(substeps=int(s), timestep=float(duration) / (knots * s),
                         mjx={k: ea[k] for k in ERROR_KEYS}, ffjax={k: eb[k] for k in ERROR_KEYS},
                         mjx_vs_ffjax={k: eab[k] for k in ERROR_KEYS},
                         mjx_momentum_drift=max(ea["linear_momentum_drift"], ea["angular_momentum_drift"])))
    for prev, row in zip(rows[:-1], rows[1:]):
        ratio = prev["timestep"] / row["timestep"]
        for eng in ("mjx", "ffjax"):
            row[f"{eng}_order"] = {k: _finite_or_none(np.log(prev[eng][k] / row[eng][k]) / np.log(ratio))
                                   if row[eng][k] > 0 and prev[eng][k] > 0 else None for k in ERROR_KEYS}
    return rows


def check_mjx(system: System, start=None, goal=None, duration=None, knots: int = 80, substeps: int = 50,
              optimal: bool = False, convergence_study: bool = False) -> dict:
    """The ``ffjax check-mjx`` report (spec §5): the straight-line reference of ``system``'s
    paper case (or of ``start -> goal``) replayed in MJX and in ffjax at the timestep
    ``T / (knots * substeps)`` (default 1 ms for T = 4 s).

    With ``optimal`` the optimal trajectory of :func:`ffjax.solution.solve` is replayed too
    (its torque nodes as knots, about the same timestep) and counts in ``passed``.  With
    ``convergence_study`` the table of :func:`convergence` (1-16 steps per knot interval)
    is added under ``convergence``."""
    case = PAPER_CASES.get(system.name, {})
    start = case.get("start") if start is None else [float(v) for v in start]
    goal = case.get("goal") if goal is None else [float(v) for v in goal]
    duration = case.get("duration", 4.0) if duration is None else float(duration)
    if start is None or goal is None:
        raise ValueError(f"system {system.name!r} has no paper case: give --start and --goal")
    if not (np.isfinite(duration) and duration > 0):
        raise ValueError(f"time of motion must be > 0, got {duration}")
    if knots < 1 or substeps < 1:
        raise ValueError(f"knots and substeps must be >= 1, got {knots} and {substeps}")
    t = time.perf_counter()
    rep = Replayer(system)
    x0, u = straight_line_history(system, start, goal, duration, knots)
    out = dict(system=system.name, start=start, goal=goal, time=duration, trajectory="straight_line")
    out.update(check(system, x0, u, duration, substeps, rep))
    if convergence_study:
        out["convergence"] = convergence(system, x0, u, duration, (1, 2, 4, 8, 16), 128, rep)
    if optimal:
        from ffjax.solution import solve

        sol = solve(system, start, goal, duration)
        tr = sol.trajectory
        t_opt, q, qd, uo = (np.asarray(a) for a in (tr.t, tr.q, tr.qd, tr.u))
        t_opt = t_opt[0] if t_opt.ndim == 2 else t_opt
        q, qd, uo = (a[0] if a.ndim == 3 else a for a in (q, qd, uo))
        if not np.allclose(t_opt, np.linspace(0.0, duration, t_opt.shape[0]), rtol=0, atol=1e-12):
            raise ValueError("the optimal trajectory is not on a uniform grid over [0, T]; cannot replay it as knots")
        sub = max(1, round(knots * substeps / (uo.shape[0] - 1)))
        opt = check(system, np.concatenate([q[0], qd[0]]), uo, duration, sub, rep)
        opt["converged"] = bool(np.atleast_1d(np.asarray(sol.converged))[0])
        out["optimal"] = opt
        out["passed"] = bool(out["passed"] and opt["passed"])
    out["wall_s"] = time.perf_counter() - t
    return out
