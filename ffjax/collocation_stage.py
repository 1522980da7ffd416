"""The last robust stage of ``ffjax.solve``: direct collocation, then graded multiple shooting.

For the pairs that single shooting from the straight line and the continuation in the goal
cannot do (``SingleShooting.collocation = "fallback"``, the default: on planar2 most pairs
whose straight line is dynamically singular and a few regular ones), and for every pair of
a spatial system (the straight-line costate guess diverges on lemur4, spec §6).  Its
options are the system's (``default_stage``) unless the solve gives them:

1. the Hermite-Simpson collocation (:mod:`ffjax.collocation`) from the straight line;
   for a singular straight line, from the straight line to the farthest regular point on
   the way (1/2, 1/4 or 1/8 of the way, over the whole time), else from a joint-space
   interpolation to the goal's inverse kinematics with zero torques (the SQP repairs the
   infeasible guess); where that SQP reaches no KKT point, the SQP from the same guess on
   ``coarse_factor`` times fewer intervals, then on the stage's mesh from the coarse
   point's interpolant (mesh continuation: on lemur4 study pair 16, seed 0, the SQP failed
   on 100 intervals from the straight line and reached a strict local minimum this way,
   README); with ``second_guess``, where that too reaches no KKT point, once more from the
   joint-space interpolation;
   where the SQP ends at a saddle (a KKT point whose reduced Hessian has a negative
   eigenvalue, ``CollocationResult.curvature``: Newton-type SQP converges to those too),
   it restarts from the saddle moved along the negative-curvature direction (``escapes``);
   an SQP that stops at its iteration cap or in its line search *at* a KKT point to within
   ``handoff_violation`` and ``handoff_stationarity`` (its own tolerances are 1e-10 and
   1e-8) hands that point on as well: multiple shooting refines it, and its residual and
   the open-loop replay decide ``converged`` as for every other pair (lemur4 study pair 0,
   seed 0: 200 SQP iterations at cost 0.82284334, violation 2.2e-10, curvature +1.9e-3,
   stationarity 4.2e-7, then 2.2e-7 after 200 more: the last digits stall, the point is
   IPOPT's 0.822843);
   where the SQP point does not resolve the dynamics (its largest relative local error,
   :func:`ffjax.mesh_refinement.mesh_error`, above ``mesh_tol``), the SQP again on
   ``refine`` times as many intervals from the point's own interpolant: on a fast swing
   the coarse optimum is an optimum of the discretization and a poor start for multiple
   shooting (lemur4 study pair 0, seed 0: mesh error 9.9e-3 on 100 intervals, 3.9e-4 on
   200; multiple shooting from the 100-interval point did not converge, from the
   200-interval point it did); likewise where the mesh error passes but multiple shooting
   would start far from a root (max |r| above ``start_tol``: pair 11, below);
2. states and NLP multipliers as costates at ``segments`` nodes graded by the growth rate
   of the state-costate flow (:func:`ffjax.multiple_shooting.graded_fractions`, measured at
   the collocation's trajectory on uniform nodes);
3. multiple shooting with central-difference Jacobians and near-Newton steps
   (``multiple_root``: damping 1e-10 relative to diag(J^T J), backtracking; the Jacobian
   only at accepted points; stopped where 20 trials have not halved max |r|), then, where it
   has not converged, with the exact forward-mode Jacobian and Nielsen's damping
   (``exact_root``) from its last iterate (and, with ``retry_segments``, where that has not
   converged either, both once more on more graded segments from the SQP point).  Near the
   extremal Newton converges fast; Nielsen's damping from 1e-6 swamps the weak directions
   of the ill-conditioned multiple-shooting Jacobian (cond 1e9 on lemur4): on the lemur4
   paper case (0.131795 point, 40 graded segments, 400 steps) near-Newton with forward
   differences converged in 8 iterations (residual 1.5e-10); with Nielsen's damping the
   same stage had not finished after 35 min, and from CasADi's point it had taken 381
   iterations.  Central differences (since 2026-12-18): on lemur4 study pair 0 (seed 0),
   whose collocation point starts multiple shooting at max |r| 12.6 (continuity defects
   up to 13 in the theta1/theta3 swing), 39 trials of forward differences reached 0.92
   (926 s on the 2-core CPU), of central differences 1.3e-3 (1427 s).
   Its RK4 steps (and the record's) are the solve's ``steps`` doubled until the replay
   miss estimated on the collocation's motion (:func:`ffjax.mesh_refinement.rk4_misses`,
   uniform steps) is within ``miss_fraction`` of ``check_tol``: the open-loop replay check
   compares the extremal at ``steps`` with the torques replayed at ``2 steps``.  Pair 0
   from the 200-interval point: estimated 8.1e-5 at 400 steps, 5.0e-6 at 800, 3.1e-7 at
   1,600, where the extremals missed by 2.9e-5 and 1.1e-7 (2.8x over); the paper case:
   3.3e-7 at 400, where its extremal missed by 8.8e-7 (2.7x under).  So where the
   converged extremal still misses the replay test, multiple shooting runs again at twice
   the steps from it, within the same ``max_step_doublings``.

Pairs run one after another (each is a dense KKT system of a few thousand unknowns and a
multiple-shooting system of about 1,600), every stage compiled once per system and options.
"""

from __future__ import annotations

import dataclasses
import functools
import logging

import jax
import jax.numpy as jnp
import numpy as np

from ffjax import collocation as co
from ffjax import mesh_refinement as mr
from ffjax import multiple_shooting as ms
from ffjax import shooting
from ffjax.ik import inverse_kinematics
from ffjax.reference import straight_line

Array = jax.Array
log = logging.getLogger(__name__)

SUBGOALS = (1.0, 0.5, 0.25, 0.125)  # fractions of the way for the guess's straight line
GUESSES = tuple(f"straight_line_{f:g}" for f in SUBGOALS) + ("joint_interpolation",)


@dataclasses.dataclass(frozen=True)
class CollocationStage:
    """Options of the stage (static).  ``steps`` of multiple shooting is the solve's
    ``SingleShooting.steps`` (a multiple of ``segments``)."""

    collocation: co.Collocation = co.Collocation()
    segments: int = 40
    # Trials, not Jacobians: with ``lazy_jacobian`` a rejected trial costs one residual.
    multiple_root: shooting.LevenbergMarquardt = shooting.LevenbergMarquardt(
        initial_damping=1e-10, line_search=True, max_iterations=100, central_differences=True, lazy_jacobian=True,
        log_trials=True, stall_trials=20)
    exact_root: shooting.LevenbergMarquardt = shooting.LevenbergMarquardt(
        initial_damping=1e-6, line_search=False, max_iterations=60, difference_jacobian=False, lazy_jacobian=True,
        log_trials=True)
    # Restarts of the SQP from a saddle, ``w + s d`` with ``d`` its unit negative-curvature
    # direction: ``s = escape_step`` then ``-escape_step``, then doubled, until a restart
    # ends at a lower cost; a relative curvature below ``-saddle_tol`` is a saddle.
    escapes: int = 4
    escape_step: float = 1.0
    saddle_tol: float = 1e-6
    # An SQP stopped short of its tolerances is handed on to multiple shooting when its
    # max |c| and relative stationarity are within these (module docstring).
    handoff_violation: float = 1e-8
    handoff_stationarity: float = 1e-5
    # Mesh refinement (:mod:`ffjax.mesh_refinement`): an SQP point whose largest relative
    # local error exceeds ``mesh_tol`` is solved again on ``refine`` times as many intervals,
    # from its own interpolant, before multiple shooting (``refine = 1``: never).
    mesh_tol: float = 1e-3
    refine: int = 2
    # ... and one whose mesh error passes but whose multiple-shooting start is far from a
    # root (max |r| at the graded nodes and the chosen RK4 steps above ``start_tol``): the
    # costates want a finer mesh than the states (lemur4 study pair 11, seed 0: mesh error
    # 3.5e-4, start 2.99 on 100 intervals, multiple shooting unfinished after 145 min; on
    # 200 intervals 0.38, converged; pair 14: 0.075 on 100, converged in 3 iterations).
    # At most one refinement either way; ``start_tol = inf``: the mesh error alone decides.
    start_tol: float = 1.0
    # Where multiple shooting would still start above ``give_up_start`` (max |r|, or at a
    # non-finite residual) after the refinement, the lane ends there unconverged
    # (``stagnated``, residual the start's) instead of running its root finders and the
    # retry (inf: never).  planar2 (``default_stage``): 100.  On the compare table's 57
    # stage lanes (2026-12-23, ``benchmarks/stage_lanes_bench.py``) the 55 that converge
    # started at max |r| 2e-5 to 1.04; the two that do not at 981 and NaN (1,600 RK4 steps
    # from a 50-interval point of mesh error 0.12 and 0.11) and took 644 s and 252 s of the
    # stage's 1,394 s, to end at 1.02 and 55 after the retry on 8 segments; on the 193 of
    # the 1,000-pair study (seed 0) the same 171 converge with the bound as without it, the
    # three it ends (starts NaN) were unconverged before.
    give_up_start: float = float("inf")
    # RK4 steps of multiple shooting (and of the record): the solve's ``steps`` doubled, at
    # most ``max_step_doublings`` times, until the estimated replay miss
    # (:func:`ffjax.mesh_refinement.rk4_misses`) is within ``miss_fraction`` of ``check_tol``,
    # and again (within the same most) while the converged extremal's replay misses ``check_tol``.
    max_step_doublings: int = 3
    miss_fraction: float = 0.5
    # Where the SQP from the straight line (or a sub-line) reaches no point that goes on to
    # multiple shooting, once more from the joint-space interpolation to the goal's inverse
    # kinematics before the pair is reported unconverged.  Off by default: on lemur4 study
    # pair 16 (seed 0), the one pair where it was tried, the second SQP also stopped at its
    # 200-iteration cap (violation 0.05; from the straight line 21) and the pair took 49 min
    # instead of 26 (README).
    second_guess: bool = False
    # Where the SQP from the guess on the stage's mesh reaches no point that goes on to
    # multiple shooting: the same guess on ``coarse_factor`` times fewer intervals, then the
    # stage's mesh from the coarse point's interpolant (1: never; skipped, with a warning,
    # where it does not divide ``collocation.intervals``).  lemur4 study pair 16 (seed 0),
    # from the straight line: on 100 intervals the SQP stopped infeasible at its
    # 200-iteration cap; on 25 (the 100-interval guess coarsened) it converged in 51
    # iterations (cost 0.0717584, mesh error 1.1), and on 100 from there in 49 (0.106148,
    # curvature +9.5e-4; IPOPT from the straight line on 100: 0.149394).  On 50 intervals
    # from the line the SQP converged to another point, 0.463345 (63 iterations).
    coarse_factor: int = 4
    # Where multiple shooting on ``segments`` ends unconverged, once more on at most
    # ``retry_segments`` graded segments from the same SQP point (0: never; more than
    # ``segments``): the most, not above it and above ``segments``, that divide the solve's
    # ``steps`` (``_retry_segments``; none: no retry).  For planar's one segment (single
    # shooting, whose sensitivity floor some extremals lie below: 6 of the 193 stage lanes
    # of the 1,000-pair study, seed 0, stopped at max |r| 1.2e-7 to 8.1e-5 after 100 + 60
    # trials, 2026-12-21; on 8 segments all 6 converged, residuals 2e-13 to 8e-10,
    # ``benchmarks/stage_retry_bench.py``, README): on for planar (``default_stage``).
    retry_segments: int = 0

    def __post_init__(self):
        for name in ("refine", "max_step_doublings", "coarse_factor", "retry_segments"):
            value, least = getattr(self, name), 0 if name in ("max_step_doublings", "retry_segments") else 1
            if isinstance(value, bool) or not isinstance(value, int) or value < least:
                raise ValueError(f"CollocationStage.{name} must be an integer >= {least}, got {value!r}")
        if self.retry_segments and self.retry_segments <= self.segments:
            raise ValueError(f"CollocationStage.retry_segments must be 0 or more than segments ({self.segments}), "
                             f"got {self.retry_segments!r}")
        if not isinstance(self.second_guess, bool):
            raise ValueError(f"CollocationStage.second_guess must be True or False, got {self.second_guess!r}")
        if not self.mesh_tol >= 0.0:
            raise ValueError(f"CollocationStage.mesh_tol must be >= 0, got {self.mesh_tol!r}")
        if not self.start_tol > 0.0:
            raise ValueError(f"CollocationStage.start_tol must be > 0, got {self.start_tol!r}")
        if not self.give_up_start > 0.0:
            raise ValueError(f"CollocationStage.give_up_start must be > 0, got {self.give_up_start!r}")
        if not 0.0 < self.miss_fraction <= 1.0:
            raise ValueError(f"CollocationStage.miss_fraction must be in (0, 1], got {self.miss_fraction!r}")


# The stage of a planar system (``default_stage``): its pairs come to the stage only where
# single shooting and the continuation failed (``SingleShooting.collocation = "fallback"``),
# and its dynamics are smooth enough for a coarse mesh and one segment: on the five
# regular pairs of 100 that the default missed (2026-12-21, 2-core CPU) the SQP on 25
# intervals reached the 100-interval extremals to 1e-8 (mesh error 1e-6 to 2e-5) and single
# shooting from its costates converged in 2-3 iterations; the stage took 25.8-37.6 s
# compiled for the five against 75.6 s with the defaults (100 intervals, 40 segments).
# Where that one segment ends unconverged, the retry runs on 8 (``retry_segments``).  No
# mesh continuation (``coarse_factor = 1``): the default 4 does not divide 25, which skipped
# it with a warning on every such lane.
PLANAR_INTERVALS, PLANAR_SEGMENTS, PLANAR_RETRY_SEGMENTS = 25, 1, 8
PLANAR_GIVE_UP_START = 100.0  # ``CollocationStage.give_up_start``


def default_stage(system) -> CollocationStage:
    """The stage's options where the solve gives none (``SingleShooting.collocation_stage =
    None``): ``CollocationStage()`` (tuned on lemur4) for a spatial system, a 25-interval
    SQP and one shooting segment (a retry on 8, no mesh continuation, a lane ended where
    multiple shooting would start above max |r| 100) for a planar one."""
    if system.planar:
        return CollocationStage(collocation=co.Collocation(intervals=PLANAR_INTERVALS), segments=PLANAR_SEGMENTS,
                                retry_segments=PLANAR_RETRY_SEGMENTS, coarse_factor=1,
                                give_up_start=PLANAR_GIVE_UP_START)
    return CollocationStage()


def _near_kkt(stage: CollocationStage, res: co.CollocationResult) -> bool:
    """Whether the SQP's point goes on to multiple shooting: converged, or stopped (at its
    iteration cap or in its line search) within the stage's handoff tolerances."""
    names = co.COLLOCATION_RESULTS
    if int(res.result) == names.successful:
        return True
    return (int(res.result) in (names.max_steps_reached, names.line_search_failed)
            and float(res.max_violation) <= stage.handoff_violation
            and float(res.stationarity) <= stage.handoff_stationarity)


@functools.partial(jax.jit, static_argnames=("static",))
def _guess(x0: Array, start: Array, goal: Array, theta_goal: Array, static, duration: Array):
    """Collocation unknowns from the straight line, else from its farthest regular sub-line
    (``SUBGOALS``), else from the joint-space interpolation to ``theta_goal`` (the inverse
    kinematics of the goal; satellite held, zero torques).  Returns ``(w0, kind, joint)``
    with ``kind`` the index of the sub-line used, or ``len(SUBGOALS)`` for the
    interpolation, and ``joint`` the interpolation's unknowns (the second guess)."""
    p = static.problem(x0, goal, duration=duration)
    n_int = static.config.collocation_stage.collocation.intervals
    nq, nb = p.system.n_q, p.system.n_base
    t = jnp.linspace(0.0, p.duration, 2 * n_int + 1)
    tau = t / p.duration
    s, sd = 3 * tau**2 - 2 * tau**3, 6 * tau * (1 - tau) / p.duration
    dq = jnp.concatenate([jnp.zeros(nb, x0.dtype), theta_goal - p.x0[nb:nq]])
    q = p.x0[None, :nq] + s[:, None] * dq[None]
    joint = co.guess_from_samples(p, n_int, t, jnp.concatenate([q, sd[:, None] * dq[None]], axis=1),
                                  jnp.zeros((t.shape[0], p.system.n_joints), x0.dtype))
    def sub_line(frac):  # one trace for every fraction (vmapped), not one per fraction
        ref = straight_line(p.system, p.x0[:nq], start, start + frac * (goal - start), p.duration,
                            steps=static.config.reference_steps)
        w = co.guess_from_samples(p, n_int, ref.t, jnp.concatenate([ref.q, ref.qd], axis=1), ref.u)
        return w, ~ref.singular & jnp.all(jnp.isfinite(w))

    ws, usable = jax.vmap(sub_line)(jnp.asarray(SUBGOALS, x0.dtype))
    first = jnp.argmax(usable)  # the longest regular sub-line wins (SUBGOALS is decreasing)
    kind = jnp.where(jnp.any(usable), first, len(SUBGOALS))
    return jnp.where(jnp.any(usable), ws[first], joint), kind, joint


@functools.partial(jax.jit, static_argnames=("static",))
def _collocate(x0: Array, goal: Array, w0: Array, static, duration: Array):
    """SQP, then the graded multiple-shooting unknowns and node fractions."""
    stage = static.config.collocation_stage
    p = static.problem(x0, goal, duration=duration)
    res = co.solve_collocation(p, w0, stage.collocation)
    return (res, *_graded_unknowns(p, res, stage, static.config.steps))


def _graded_unknowns(p, res: co.CollocationResult, stage: CollocationStage, steps: int) -> tuple[Array, Array]:
    """Multiple-shooting unknowns from the SQP point ``res`` at the stage's ``segments``
    nodes graded by the flow's growth rates, and the node fractions."""
    t, x, lam = co.trajectory_samples(p, res, stage.collocation.intervals)
    k = stage.segments
    z_uniform = ms.node_guess(p, t, x, lam, res.nu, k)
    fractions = ms.graded_fractions(p, z_uniform, k, steps)
    return ms.node_guess(p, t, x, lam, res.nu, k, fractions), fractions


@functools.partial(jax.jit, static_argnames=("static",))
def _regraded(x0: Array, goal: Array, res: co.CollocationResult, static, duration: Array):
    """:func:`_graded_unknowns` of an SQP point on ``static``'s segments (the retry)."""
    p = static.problem(x0, goal, duration=duration)
    return _graded_unknowns(p, res, static.config.collocation_stage, static.config.steps)


@functools.partial(jax.jit, static_argnames=("static", "exact"))
def _multiple_shooting(x0: Array, goal: Array, z0: Array, fractions: Array, static, duration: Array, exact: bool):
    stage = static.config.collocation_stage
    p = static.problem(x0, goal, duration=duration)
    root = stage.exact_root if exact else stage.multiple_root
    return ms.solve_multiple_shooting(p, z0, stage.segments, static.config.steps, root, fractions)


def _retry_segments(stage: CollocationStage, steps: int) -> int:
    """The retry's segments (``CollocationStage.retry_segments``) for ``steps`` RK4 steps; 0: none."""
    return next((k for k in range(stage.retry_segments, stage.segments, -1) if steps % k == 0), 0)


def with_segments(static, segments: int):
    """``static`` with the stage's multiple-shooting ``segments`` replaced (and no retry)."""
    config = static.config
    stage = dataclasses.replace(config.collocation_stage, segments=segments, retry_segments=0)
    return dataclasses.replace(static, config=dataclasses.replace(config, collocation_stage=stage))


def with_mesh(static, intervals: int | None = None, steps: int | None = None):
    """``static`` with the collocation's ``intervals`` and the solve's RK4 ``steps`` replaced
    (an equal ``static``, so the same compiled functions, where neither changes)."""
    config = static.config
    stage = config.collocation_stage
    if intervals is not None:
        stage = dataclasses.replace(stage, collocation=dataclasses.replace(stage.collocation, intervals=intervals))
    return dataclasses.replace(static, config=dataclasses.replace(
        config, steps=config.steps if steps is None else steps, collocation_stage=stage))


@functools.partial(jax.jit, static_argnames=("static",))
def _start_residual(x0: Array, goal: Array, z0: Array, fractions: Array, static, duration: Array) -> Array:
    """Multiple shooting's max |r| at its start ``z0`` (the stage's segments at ``fractions``,
    the solve's RK4 steps)."""
    p = static.problem(x0, goal, duration=duration)
    r = ms.multiple_shooting_residual(p, z0, static.config.collocation_stage.segments, static.config.steps, fractions)
    return jnp.max(jnp.abs(r))


@functools.partial(jax.jit, static_argnames=("static",))
def _mesh_error(x0: Array, goal: Array, w: Array, static, duration: Array) -> Array:
    p = static.problem(x0, goal, duration=duration)
    return jnp.max(mr.mesh_error(p, w, static.config.collocation_stage.collocation.intervals))


@functools.partial(jax.jit, static_argnames=("static", "factor"))
def _refined_unknowns(x0: Array, goal: Array, w: Array, static, duration: Array, factor: int) -> Array:
    p = static.problem(x0, goal, duration=duration)
    return mr.refined_unknowns(p, w, static.config.collocation_stage.collocation.intervals, factor)


@functools.partial(jax.jit, static_argnames=("static", "factor"))
def _coarsened_unknowns(x0: Array, goal: Array, w: Array, static, duration: Array, factor: int) -> Array:
    p = static.problem(x0, goal, duration=duration)
    return mr.coarsened_unknowns(p, w, static.config.collocation_stage.collocation.intervals, factor)


@functools.partial(jax.jit, static_argnames=("static",))
def _rk4_misses(x0: Array, goal: Array, w: Array, t_nodes: Array, static, duration: Array) -> Array:
    """The replay miss estimated on the collocation's motion with segments ``t_nodes`` at
    the solve's ``steps`` times 1, 2, .. 2^max_step_doublings."""
    p = static.problem(x0, goal, duration=duration)
    stage = static.config.collocation_stage
    return mr.rk4_misses(p, w, stage.collocation.intervals, t_nodes, static.config.steps, stage.max_step_doublings)


def _refinement_reason(stage: CollocationStage, error: float, start: float | None = None) -> str | None:
    """Why an SQP point is solved again on the refined mesh (``None``: it is not): its mesh
    error over ``mesh_tol``, or its multiple-shooting start ``start`` (max |r|) over
    ``start_tol``."""
    if stage.refine < 2:
        return None
    if error > stage.mesh_tol:
        return f"mesh error {error:.2g} > {stage.mesh_tol:.2g}"
    if start is not None and start > stage.start_tol:
        return f"multiple shooting would start at max |r| {start:.2g} > {stage.start_tol:.2g}"
    return None


def _refine_mesh(static, x0, goal, collocated, d, start: float | None = None) -> tuple[tuple, object, float, int]:
    """The SQP again on ``refine`` times as many intervals where the point's mesh error
    exceeds ``mesh_tol``, or its multiple-shooting start ``start`` exceeds ``start_tol``
    (:func:`_refinement_reason`; from the point's interpolant; kept where it goes on to
    multiple shooting).  Returns the ``_collocate`` output, the static options it was solved
    with, the coarse point's mesh error and the SQP iterations spent."""
    stage = static.config.collocation_stage
    error = float(_mesh_error(x0, goal, collocated[0].w, static, d))
    reason = _refinement_reason(stage, error, start)
    if reason is None:
        return collocated, static, error, 0
    fine = with_mesh(static, intervals=stage.collocation.intervals * stage.refine)
    w = _refined_unknowns(x0, goal, collocated[0].w, static, d, stage.refine)
    trial = _collocate(x0, goal, w, fine, d)
    res = trial[0]
    log.info("collocation: %s: on %d intervals %s, cost %.6g, violation %.2g, stationarity %.2g, curvature %.3g, "
             "%d SQP iterations", reason, fine.config.collocation_stage.collocation.intervals,
             co.COLLOCATION_RESULTS.names[int(res.result)], float(res.cost), float(res.max_violation),
             float(res.stationarity), float(res.curvature), int(res.iterations))
    if not _near_kkt(stage, res):
        log.warning("collocation: the refined mesh's SQP did not reach a KKT point: multiple shooting starts from the "
                    "coarse mesh")
        return collocated, static, error, int(res.iterations)
    return trial, fine, error, int(res.iterations)


def _shooting_steps(static, x0, goal, w, t_nodes, d) -> tuple[int, float]:
    """The RK4 steps for multiple shooting and the record (``max_step_doublings``,
    ``miss_fraction``; the miss estimated with segments ``t_nodes``) and the estimated
    replay miss at them."""
    config = static.config
    misses = np.asarray(_rk4_misses(x0, goal, w, t_nodes, static, d))
    j = _first_within(misses, config.collocation_stage.miss_fraction * config.check_tol)
    return config.steps * 2**j, float(misses[j])


def _start_of_shooting(static, fine, x0, goal, res, z0, fractions, d) -> tuple[int, float, float]:
    """Multiple shooting's RK4 steps and estimated replay miss (:func:`_shooting_steps`) for
    the SQP point ``res`` solved with the options ``fine``, and its start's max |r| at those
    steps (:func:`_start_residual`, with the solve's options as multiple shooting runs)."""
    p = static.problem(jnp.asarray(x0), jnp.asarray(goal), duration=d)
    # The miss estimated on uniform nodes, not on the graded ones: on the graded nodes
    # the forward dynamics alone under-estimate the extremal's replay miss 8-16x (lemur4
    # paper case and study pair 0; the costates' RK4 error is not in them), on uniform
    # ones they are within 3x of it either way.
    steps, miss = _shooting_steps(fine, x0, goal, res.w, ms.node_times(p, static.config.collocation_stage.segments), d)
    start = float(_start_residual(jnp.asarray(x0), jnp.asarray(goal), z0, fractions, with_mesh(static, steps=steps), d))
    return steps, miss, start


def _gives_up(stage: CollocationStage, start: float) -> bool:
    """Whether a multiple-shooting start of max |r| ``start`` ends the lane
    (``give_up_start``; a non-finite start too, unless the bound is inf)."""
    return bool(np.isfinite(stage.give_up_start) and not start <= stage.give_up_start)


def _first_within(misses: np.ndarray, tol: float) -> int:
    """The index of the first miss within ``tol``, else the last (the most steps allowed)."""
    within = misses <= tol
    return int(np.argmax(within)) if within.any() else misses.size - 1


def _escape_saddles(static, x0, goal, collocated, d) -> tuple[tuple, int, int]:
    """Restart the SQP from a saddle along its negative-curvature direction (``escapes``,
    ``escape_step``); a restart is kept when it ends at a point that goes on to multiple
    shooting (``_near_kkt``) at a lower cost.  Returns the
    kept ``_collocate`` output, the restarts made and their SQP iterations."""
    stage = static.config.collocation_stage
    iterations = 0
    for k in range(stage.escapes):
        res = collocated[0]
        if not _near_kkt(stage, res) or float(res.curvature) >= -stage.saddle_tol:
            return collocated, k, iterations
        step = (1.0 if k % 2 == 0 else -1.0) * stage.escape_step * 2.0 ** (k // 2)
        trial = _collocate(jnp.asarray(x0), jnp.asarray(goal), res.w + step * res.curvature_direction, static, d)
        iterations += int(trial[0].iterations)
        log.info("collocation: restart %d from the saddle (step %g): %s, cost %.6g, curvature %.3g", k + 1, step,
                 co.COLLOCATION_RESULTS.names[int(trial[0].result)], float(trial[0].cost), float(trial[0].curvature))
        if _near_kkt(stage, trial[0]) and float(trial[0].cost) < float(res.cost) * (1.0 - 1e-9):
            collocated = trial
    return collocated, stage.escapes, iterations


def _from_coarse_mesh(static, x0, goal, w0, d) -> tuple[tuple | None, int]:
    """Mesh continuation (``coarse_factor``): the SQP from ``w0`` on the coarse mesh, then
    on the stage's mesh from the coarse point's interpolant.  Returns the ``_collocate``
    output on the stage's mesh (``None`` where the coarse SQP reaches no KKT point) and
    the SQP iterations spent."""
    stage = static.config.collocation_stage
    factor, n = stage.coarse_factor, stage.collocation.intervals
    if factor < 2:
        return None, 0
    if n % factor:
        log.warning("collocation: coarse_factor %d does not divide %d intervals: no mesh continuation", factor, n)
        return None, 0
    coarse = with_mesh(static, intervals=n // factor)
    res = _collocate(x0, goal, _coarsened_unknowns(x0, goal, w0, static, d, factor), coarse, d)[0]
    _log_sqp(res, f"the same guess on {n // factor} intervals")
    if not _near_kkt(stage, res):
        return None, int(res.iterations)
    trial = _collocate(x0, goal, _refined_unknowns(x0, goal, res.w, coarse, d, factor), static, d)
    _log_sqp(trial[0], f"the {n // factor}-interval point on {n} intervals")
    return trial, int(res.iterations) + int(trial[0].iterations)


def _log_sqp(res: co.CollocationResult, guess: str) -> None:
    log.info("collocation: %s from %s, cost %.6g, violation %.2g, stationarity %.2g, curvature %.3g, %d SQP iterations",
             co.COLLOCATION_RESULTS.names[int(res.result)], guess, float(res.cost), float(res.max_violation),
             float(res.stationarity), float(res.curvature), int(res.iterations))


def solve_by_collocation(static, x0: np.ndarray, start: np.ndarray, goal: np.ndarray, duration: float,
                         replay_miss=None) -> dict:
    """One pair through the stage: ``z`` (single-shooting unknowns ``[lam(t0), nu]``),
    ``y_nodes`` (K, 2 n_x), ``t_nodes`` (K + 1,) and ``steps`` (RK4) for the record,
    ``residual``, ``result`` (``shooting.RESULTS``), ``iterations`` (SQP plus
    Levenberg-Marquardt) and the collocation's own result, cost, relative curvature, saddle
    restarts, whether the point came by way of the coarse mesh (``coarse_mesh``), mesh
    error (of the first mesh), intervals (of the mesh multiple shooting started from) and
    the start's max |r| (``start_residual``; NaN where the SQP reached no KKT point);
    ``gave_up`` where that start ended the lane (``give_up_start``)."""
    stage = static.config.collocation_stage
    d = jnp.asarray(duration, jnp.float64)
    theta_goal = jnp.asarray(inverse_kinematics(static.system.value, np.asarray(goal), "goal point"))
    w0, kind, joint = _guess(jnp.asarray(x0), jnp.asarray(start), jnp.asarray(goal), theta_goal, static, d)
    kind = int(kind)
    res, z0, fractions = _collocate(jnp.asarray(x0), jnp.asarray(goal), w0, static, d)
    iterations = int(res.iterations)
    _log_sqp(res, GUESSES[kind])
    continued = False  # whether the point came by way of the coarse mesh
    if not _near_kkt(stage, res):
        trial, more = _from_coarse_mesh(static, jnp.asarray(x0), jnp.asarray(goal), w0, d)
        iterations += more
        if trial is not None and _near_kkt(stage, trial[0]):
            (res, z0, fractions), continued = trial, True
    if not _near_kkt(stage, res) and kind != len(SUBGOALS) and stage.second_guess:
        # The SQP from a (sub-)line reached no KKT point: once more from the joint-space interpolation.
        trial = _collocate(jnp.asarray(x0), jnp.asarray(goal), joint, static, d)
        iterations += int(trial[0].iterations)
        _log_sqp(trial[0], GUESSES[-1])
        if _near_kkt(stage, trial[0]):
            (res, z0, fractions), kind = trial, len(SUBGOALS)
    (res, z0, fractions), escapes, more = _escape_saddles(static, x0, goal, (res, z0, fractions), d)
    iterations += more
    p = static.problem(jnp.asarray(x0), jnp.asarray(goal), duration=d)
    fine, error, steps, miss, start_residual = static, np.nan, static.config.steps, np.nan, np.nan
    if _near_kkt(stage, res):
        (res, z0, fractions), fine, error, more = _refine_mesh(static, x0, goal, (res, z0, fractions), d)
        iterations += more
        steps, miss, start_residual = _start_of_shooting(static, fine, x0, goal, res, z0, fractions, d)
        tried = _refinement_reason(stage, error) is not None  # the mesh error asked for it: at most one refinement
        if not tried and _refinement_reason(stage, error, start_residual) is not None:
            (res, z0, fractions), fine, error, more = _refine_mesh(static, x0, goal, (res, z0, fractions), d,
                                                                   start=start_residual)
            iterations += more
            if fine is not static:
                steps, miss, start_residual = _start_of_shooting(static, fine, x0, goal, res, z0, fractions, d)
    out = dict(collocation_result=co.COLLOCATION_RESULTS.names[int(res.result)], collocation_cost=float(res.cost),
               collocation_violation=float(res.max_violation), collocation_stationarity=float(res.stationarity),
               collocation_curvature=float(res.curvature), escapes=escapes, guess=GUESSES[kind],
               coarse_mesh=continued,
               mesh_error=error, intervals=fine.config.collocation_stage.collocation.intervals,
               start_residual=start_residual)
    near = _near_kkt(stage, res)
    if near and int(res.result) != co.COLLOCATION_RESULTS.successful:
        log.info("collocation: %s, within the handoff tolerances: on to multiple shooting",
                 co.COLLOCATION_RESULTS.names[int(res.result)])
    if near and float(res.curvature) < -stage.saddle_tol:
        log.warning("collocation: still a saddle (curvature %.3g) after %d restarts: the extremal that follows is "
                    "no local minimum", float(res.curvature), escapes)
    t_nodes = ms.node_times(p, stage.segments, fractions)
    if near and _gives_up(stage, start_residual):
        log.warning("collocation: multiple shooting would start at max |r| %.2g, not within give_up_start %.2g, at %d RK4 "
                    "steps: the lane ends unconverged", start_residual, stage.give_up_start, steps)
        return dict(out, z=np.asarray(ms.single_shooting_unknowns(p, z0, stage.segments)), y_nodes=None, t_nodes=None,
                    steps=steps, residual=start_residual, result=shooting.RESULTS.stagnated, iterations=iterations,
                    gave_up=True)
    root = None
    if near:
        log.info("multiple shooting: %d RK4 steps (estimated replay miss %.2g), from %d intervals (first mesh error "
                 "%.2g), start max |r| %.2g", steps, miss, out["intervals"], error, start_residual)
        root, steps, more = _shoot_until_replayed(static, x0, goal, z0, fractions, t_nodes, steps, d, replay_miss)
        iterations += more
    segments, retry = stage.segments, _retry_segments(stage, steps)
    if root is not None and int(root.result) != shooting.RESULTS.successful and retry:
        segments = retry
        log.info("multiple shooting on %d segment(s) did not converge (residual %.3g): again on %d graded segments "
                 "from the SQP point", stage.segments, float(root.residual), segments)
        z_k, fractions_k = _regraded(jnp.asarray(x0), jnp.asarray(goal), res, with_segments(fine, segments), d)
        t_k = ms.node_times(p, segments, fractions_k)
        # The replay check with the solve's options at the steps, as the lane's record runs it
        # (one compilation of the record for these nodes, not one more for the retry's options).
        retry_miss = None if replay_miss is None else (
            lambda y_nodes, t_nodes, shoot: replay_miss(y_nodes, t_nodes, with_mesh(static, steps=shoot.config.steps)))
        again, steps_k, more = _shoot_until_replayed(with_segments(static, segments), x0, goal, z_k, fractions_k,
                                                     t_k, steps, d, retry_miss)
        iterations += more
        # Kept where it converged or ended lower (a NaN residual is never lower; any finite one beats a NaN).
        lower = np.isfinite(float(again.residual)) and not float(again.residual) >= float(root.residual)
        if int(again.result) == shooting.RESULTS.successful or lower:
            root, steps, t_nodes = again, steps_k, t_k
        else:
            segments = stage.segments
    if root is None:
        nz = p.n_state + p.n_terminal
        return dict(out, z=np.full(nz, np.nan), y_nodes=None, t_nodes=None, steps=steps, residual=np.nan,
                    result=shooting.RESULTS.nonfinite, iterations=iterations)
    nodes, _ = ms.unknowns_to_nodes(p, root.z, segments)
    return dict(out, z=np.asarray(ms.single_shooting_unknowns(p, root.z, segments)), y_nodes=np.asarray(nodes),
                t_nodes=np.asarray(t_nodes), steps=steps, residual=float(root.residual), result=int(root.result),
                iterations=iterations, segments=segments)


def _shoot(static, x0, goal, z0, fractions, steps, d) -> tuple[object, int]:
    """Multiple shooting at ``steps`` (central differences, then the exact Jacobian where
    that has not converged); returns the root and its iterations.  The solve's options with
    these steps, not the refined mesh's: multiple shooting does not depend on the mesh, so
    it compiles once per steps."""
    shoot = with_mesh(static, steps=steps)
    root = _multiple_shooting(jnp.asarray(x0), jnp.asarray(goal), z0, fractions, shoot, d, exact=False)
    iterations = int(root.iterations)
    if int(root.result) != shooting.RESULTS.successful and bool(jnp.all(jnp.isfinite(root.z))):
        root = _multiple_shooting(jnp.asarray(x0), jnp.asarray(goal), root.z, fractions, shoot, d, exact=True)
        iterations += int(root.iterations)
    log.info("multiple shooting at %d steps: %s, residual %.3g, %d iterations", steps,
             shooting.RESULTS.names[int(root.result)], float(root.residual), iterations)
    return root, iterations


def _shoot_until_replayed(static, x0, goal, z0, fractions, t_nodes, steps, d, replay_miss) -> tuple[object, int, int]:
    """Multiple shooting at ``steps``; where it converges but its open-loop replay
    (``replay_miss(y_nodes, t_nodes, static)``, the record's own check) misses by more than
    ``check_tol``, again at twice the steps from its solution (a few Newton steps: the
    extremals differ by the RK4 error), up to the stage's most steps.  A doubled solve that
    does not converge leaves the last converged one (its replay miss on record).  Returns
    the root, its steps and the iterations spent."""
    config, stage = static.config, static.config.collocation_stage
    most = config.steps * 2**stage.max_step_doublings
    p = static.problem(jnp.asarray(x0), jnp.asarray(goal), duration=d)
    root, iterations = _shoot(static, x0, goal, z0, fractions, steps, d)
    while replay_miss is not None and int(root.result) == shooting.RESULTS.successful and steps < most:
        nodes, _ = ms.unknowns_to_nodes(p, root.z, stage.segments)
        miss = replay_miss(nodes, t_nodes, with_mesh(static, steps=steps))
        if miss <= config.check_tol:
            break
        log.info("multiple shooting: open-loop replay miss %.2g > %.2g at %d steps: again at %d from its extremal",
                 miss, config.check_tol, steps, 2 * steps)
        again, more = _shoot(static, x0, goal, root.z, fractions, 2 * steps, d)
        iterations += more
        if int(again.result) != shooting.RESULTS.successful:
            break
        root, steps = again, 2 * steps
    return root, steps, iterations
