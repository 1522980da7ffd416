"""``ffjax.solve``: optimal end-effector transfers for one pair or a batch.

Pipeline per pair (every stage is ``jax.vmap``-ed over the batch, split over the local
devices (:mod:`ffjax.devices`), and compiled once per batch size and configuration):

1. the straight-line reference (spec §3): ``cost_straight`` and the singularity flag;
2. the linear-adjoint costate guess along it (:mod:`ffjax.guess`);
3. single shooting with the configured root finder (:mod:`ffjax.shooting`);
4. the extremal re-integrated on the solver grid (trajectory, ``cost_optimal``, peak
   torque) and the optimal torques re-played open loop at a finer step (:mod:`ffjax.openloop`).

A cost other than the torque norm starts from the torque optimum of the same pair instead
of the straight line (``_from_torque_optimum``).

Robust mode (host side, only for the lanes that need it): a pair whose straight line is
dynamically singular, or whose single shooting did not converge, is solved by continuation
in the goal: first to a nearer goal on the same line (half way, then a quarter, until its
straight line is regular), then towards the real goal in ``continuation_steps`` stages, each
warm-started from the previous solution, with the more cautious Nielsen damping
(``robust_root``).  A lane that fails a stage leaves the continuation (it is not shot
again), and the lanes still in it are shot in calls of ``continuation_group`` lanes.  A
lane the continuation misses too starts from the unknowns of the nearest solved pair of its
batch (``neighbour_rounds``; its result may then depend on its batch).  The path that
converged is recorded.  On an accelerator (``refill``) the fast path, the continuation
and the neighbour rounds run their lanes through refilled slots (:mod:`ffjax.slots`): a
lane that has finished gives its slot to the next, instead of every lane of a call running
until the slowest stops; there the later stages' programs also compile in background
threads while the straight line compiles and runs (:mod:`ffjax.compile_ahead`).

Collocation stage (``SingleShooting.collocation``, :mod:`ffjax.collocation_stage`): direct
collocation from the straight line, its multipliers as costates, then multiple shooting on
nodes graded by the flow's growth rate; every pair of a spatial system goes there directly
(the straight-line costate guess diverges on lemur4, spec §6), and with ``"fallback"`` (the
default) also the pairs the two stages above miss.  Its lanes are recorded segment by
segment from their nodes (:func:`extremal_record` with ``y_nodes``).

Beyond the paper's problem (a goal velocity, an initial velocity, a satellite wrench): the
paper's problem for the same pairs and cost is solved first, then a homotopy in those
inputs (``_homotopy``).  Free final time is :mod:`ffjax.free_time`, multi-start
:mod:`ffjax.multistart`.

``converged`` (spec §2) means: every boundary and transversality condition within ``tol``
and the open-loop replay within ``check_tol`` of the goal position and velocity.
"""

from __future__ import annotations

import dataclasses
import functools
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from ffjax import compile_ahead, ocp, openloop, shooting
from ffjax.collocation_stage import CollocationStage, default_stage, solve_by_collocation, with_mesh
from ffjax.constant import Constant
from ffjax.devices import mesh_size, over_devices, pairs_mesh, spread
from ffjax.guess import linear_adjoint_guess
from ffjax.ik import initial_state, initial_states, inverse_kinematics, reachable_angles
from ffjax.integrate import METHODS, integrate, rk4
from ffjax.kinematics import end_effector_position, end_effector_velocity
from ffjax.reference import default_ramp, straight_line
from ffjax.slots import Tail, idle_slots, run_in_slots
from ffjax.system import System

Array = jax.Array

PATHS = {0: "single_shooting", 1: "continuation", 2: "homotopy", 3: "multi_start", 4: "from_torque_optimum",
         5: "collocation", 6: "neighbour", -1: "none"}
TORQUE_LIMIT = 15.0  # N m, the LEMUR joints' maximum (Table 2); reported, not imposed


def default_steps(system: System) -> int:
    """RK4 steps of the extremal over ``[0, tf]`` that the CLI uses: 200 for a planar
    system (cost within 2e-9 relative of the step-refined value, README), 400 for a spatial
    one (lemur4's fast theta1/theta3 swing: the open-loop replay at 800 steps then misses
    the goal by 7.8e-7 m, within the 1e-6 m check)."""
    return 200 if system.planar else 400


@dataclasses.dataclass(frozen=True)
class SingleShooting:
    """Options of the solve.  ``steps``: RK4 steps of the extremal over ``[0, tf]`` (the
    record, multiple shooting; the root finders' integration: ``shooting_method``)."""

    steps: int = 200
    root: shooting.LevenbergMarquardt | shooting.NewtonKrylov = shooting.LevenbergMarquardt()
    reference_steps: int = 100  # RK4 steps per phase of the straight line
    check_refine: int = 2  # open-loop replay at steps * check_refine
    check_tol: float = 1e-6  # m and m/s
    robust: bool = True  # the continuation and neighbours' guesses for singular or failed lanes
    # After the continuation: rounds in which every lane still unsolved (a singular straight
    # line, or missed by the fast path and the continuation) starts the robust root finder
    # from the unknowns of the nearest solved lane of the same call (start and goal, in
    # metres; the same time of motion), a lane again only where its nearest solved lane is
    # new.  The call is the batch of ``ffjax.solve``, a chunk of ``ffjax study``: such a
    # lane's result may depend on the other pairs of its batch (0: no rounds, every lane on
    # its own).  After the continuation, not before it: a neighbour's extremal is often
    # another than the continuation's (20,000 planar2 study pairs on one H200, 2026-12-23:
    # of the 2,744 the continuation converged, 365 ended elsewhere from a neighbour, 304 of
    # them costlier, median +134 %); after it, on one H100 (the same pairs): 1,778 more
    # converged, every other pair as without the rounds, 8 % more time.  On the 57 lanes of
    # the compare table's 1,000 regular pairs that the continuation leaves (2-core CPU,
    # ``benchmarks/neighbour_bench.py``): 26 converged in chunks of 32, 30 in one call of
    # 1,000, in 80-85 s; against the collocation stage's extremal (which solved 55 of the
    # 57) 22 / 26 the same, 3 lower (by 53-94 %), none higher, one the stage missed.
    # Read on the host alone, so left out of the options' equality and hash, the key of
    # every compiled stage: another value compiles nothing again (two options that differ
    # only here compare equal).
    neighbour_rounds: int = dataclasses.field(default=2, compare=False)
    continuation_steps: int = 3
    # Lanes per call of the continuation (only the lanes still in it are shot at each
    # stage).  None: the whole batch in one call; k: calls of k lanes; "auto": the whole
    # batch on a CPU (pairs are shot in sequence there, padding lanes cost nothing),
    # a quarter of it otherwise (every lane of a vmap runs until the slowest stops); also
    # the slots of ``refill``.  Read on the host alone (the calls' widths): not in the jit
    # key, like ``neighbour_rounds``.
    continuation_group: int | None | str = dataclasses.field(default="auto", compare=False)
    # Pairs shot side by side.  None: the whole batch in one vmap, where every lane runs
    # until the slowest stops (right on a GPU, whose lanes are nearly free).  k: groups of
    # k pairs in sequence (lax.map), so a slow pair holds only its own group.  "auto": 1 on
    # a CPU, None otherwise.  Measured (benchmarks/group_bench.py, 32 planar2 pairs, 2-core
    # CPU): one vmap 57.3 s run / 86 s compile, groups of 1 12.6 s / 38 s, groups of 4
    # 47.6 s / 16 s; the same 21 pairs converged with the same iteration counts.  With
    # several CPU devices keep 1: a vmap batches the decompositions, which can hang there
    # (``_over_batch``).
    shoot_group: int | None | str = "auto"
    # Root finds in refilled slots (``ffjax.slots``): the fast path, the continuation and
    # the neighbour rounds run their lanes through ``_continuation_width`` vmapped slots, a
    # finished lane's slot taking the next lane (or the lane's next continuation stage)
    # after every ``refill_trials`` trials, instead of calls in which every lane runs until
    # the slowest stops.  The same trials per lane, so the same results (bitwise on a CPU).
    # "auto" (the default): on an accelerator, not on a CPU (whose lanes run one after
    # another already, each to its own end).  One H100, 20,000 planar2 study pairs
    # (``benchmarks/refill_bench.py --n 20000``): the compiled solve 47.5 s against 54.4 s
    # (fast path 6.3 s against 10.8 s, continuation 22.4 s against 25.1 s), with its
    # compilation 130.2 s against 138.5 s; every pair on the same path, the same 17,945
    # converged, costs within 4.5e-10 relative.  Read on the host alone: not in the jit key.
    refill: bool | str = dataclasses.field(default="auto", compare=False)
    refill_trials: int = dataclasses.field(default=2, compare=False)
    # A refilled-slot run's last lanes in narrower calls (``ffjax.slots.Tail``): once its
    # lanes fit in a quarter of the slots, the run goes on in calls of that quarter (a
    # second program per root finder, compiled ahead with the others and used once
    # compiled).  The same trials per lane, so the same results to rounding (bitwise on a
    # CPU with lanes one at a time; 64 pairs in vmapped CPU slots of 16, then 4: the same
    # paths, flags and iterations, 4 lanes' costs within 4.9e-13 relative).  "auto"
    # (the default): on an accelerator, where a call's time hardly depends on how many of
    # its slots still run (on a CPU, where refill is off by default, it would add a
    # compilation on the main thread).  Read on the host alone: not in the jit key.
    refill_tail: bool | str = dataclasses.field(default="auto", compare=False)
    # The later stages' programs (the fast path's and the robust root finder's, the
    # continuation's straight line at its width, the record) compiled in background threads
    # (``ffjax.compile_ahead``) while a batch's straight line compiles and runs, instead of
    # each when its stage is reached: the same programs, so the same results.  "auto" (the
    # default): on an accelerator, for a batch of more than one pair (a CPU has the cores
    # of its own computation to share; 2-core CPU, 8 pairs: 63.6 s both ways).  One H200,
    # 4,000 planar2 study pairs (``benchmarks/compile_ahead_bench.py --n 4000``): the first
    # call 69.8 s instead of 119.3 s, every pair on the same path.  Read on the host alone:
    # not in the jit key.
    compile_ahead: bool | str = dataclasses.field(default="auto", compare=False)
    # The root finders' integrations (the fast path's, the continuation's and the neighbour
    # rounds'; forward differences) in one Pallas kernel per vmapped call, each lane's RK4
    # in registers (``ffjax.rk4_kernel``), instead of ``lax.scan`` over the vmapped
    # right-hand side.
    # True, False, "auto" (the default: on a GPU) or "interpret" (Pallas's interpreter: a
    # check on a CPU, slow).  The same arithmetic: the same results to rounding.  One H200,
    # planar2 study pairs (``benchmarks/rk4_kernel_bench.py --n N``, 2026-12-24): 8,000
    # pairs compiled 8.57 s instead of 21.5 s (2.51x), first call 65.0 s instead of 102.1 s;
    # 20,000 pairs (another host) 26.5 s instead of 39.0 s (1.47x), first call 114.5 s
    # instead of 133.1 s; the same pairs converged (one more at 20,000), costs within
    # 7.3e-9 relative.
    rk4_kernel: bool | str = "auto"
    # The root finders' integration of the extremal (single shooting: the fast path, the
    # continuation, the neighbour rounds, the other costs' and the moving target's stages):
    # "rk4", or "rk8", the eighth-order formula of DOP853 with a fixed step
    # (``ffjax.integrate``), in ``shooting_steps`` steps (None: ``steps`` for rk4,
    # ``ceil(steps / 8)`` for rk8).  The solution is the root of that discrete residual; the
    # record of a single-shooting root (cost, trajectory, open-loop replay check) integrates
    # it with the same formula at ``steps``; multiple shooting keeps RK4 at ``steps``.  Not
    # the default (README, benchmarks: ``benchmarks/shooting_method_bench.py``): on 64
    # planar2 study pairs (2-core CPU) rk8 at 20 steps solved the same 54 in the same
    # iterations in 0.37 of RK4's compiled time, but on 20,000 (one H200) its error exceeds
    # RK4's at 200 steps on 362 pairs' roots (none at 40 steps), and its compiled call took
    # 1.40x (25 steps) and 1.72x (40 steps) RK4's.
    shooting_method: str = "rk4"
    shooting_steps: int | None = None
    # The root finder of the continuation stages (the robust mode): Nielsen damping.
    robust_root: shooting.LevenbergMarquardt = shooting.LevenbergMarquardt(initial_damping=1e-6, line_search=False)
    # Which pairs go through direct collocation and graded multiple shooting
    # (ffjax.collocation_stage): "spatial": every pair of a spatial system, instead of the
    # straight-line guess, which diverges there (spec §6); "fallback" (the default): those
    # and also the pairs that single shooting and the continuation miss (most singular
    # straight lines, a few regular ones); "never".  On lemur4, steps must resolve the fast
    # swing: use 400 (README).
    collocation: str = "fallback"
    # The stage's options; None: ``collocation_stage.default_stage`` of the system (a
    # coarse mesh and one segment for a planar system, the lemur4-tuned defaults otherwise).
    collocation_stage: CollocationStage | None = None

    def __post_init__(self):
        rounds = self.neighbour_rounds
        if isinstance(rounds, bool) or not isinstance(rounds, int) or rounds < 0:
            raise ValueError(f"SingleShooting.neighbour_rounds must be an integer >= 0, got {rounds!r}")
        for name in ("refill", "compile_ahead", "refill_tail"):
            if getattr(self, name) not in (True, False, "auto"):
                raise ValueError(f"SingleShooting.{name} must be True, False or 'auto', got {getattr(self, name)!r}")
        if self.rk4_kernel not in (True, False, "auto", "interpret"):
            raise ValueError(f"SingleShooting.rk4_kernel must be True, False, 'auto' or 'interpret', got {self.rk4_kernel!r}")
        if self.shooting_method not in METHODS:
            raise ValueError(f"SingleShooting.shooting_method must be one of {sorted(METHODS)}, got {self.shooting_method!r}")
        if self.rk4_kernel in (True, "interpret") and self.shooting_method != "rk4":
            raise ValueError(f"SingleShooting.rk4_kernel={self.rk4_kernel!r} integrates RK4: it needs "
                             f"shooting_method='rk4', got {self.shooting_method!r}")
        n = self.shooting_steps
        if not (n is None or (isinstance(n, int) and not isinstance(n, bool) and n >= 1)):
            raise ValueError(f"SingleShooting.shooting_steps must be an integer >= 1 or None, got {n!r}")
        trials = self.refill_trials
        if isinstance(trials, bool) or not isinstance(trials, int) or trials < 1:
            raise ValueError(f"SingleShooting.refill_trials must be an integer >= 1, got {trials!r}")
        group = self.continuation_group
        if not (group is None or group == "auto" or (isinstance(group, int) and not isinstance(group, bool) and group >= 1)):
            raise ValueError(f"SingleShooting.continuation_group must be an integer >= 1, None or 'auto', got {group!r}")
        mode, stage = self.collocation, self.collocation_stage
        if mode not in ("spatial", "fallback", "never"):
            raise ValueError(f"SingleShooting.collocation must be 'spatial', 'fallback' or 'never', got {mode!r}")
        if not (stage is None or isinstance(stage, CollocationStage)):
            raise TypeError(f"SingleShooting.collocation_stage must be a CollocationStage or None, got {stage!r}")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Trajectory:
    t: Array  # (N+1,)
    q: Array  # (N+1, n_q)   satellite pose and joint angles
    qd: Array  # (N+1, n_q)
    u: Array  # (N+1, n)     joint torques
    ee_position: Array  # (N+1, n_task)
    ee_velocity: Array  # (N+1, n_task)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Solution:
    """Per-pair record (leading batch axis for a batch).  Numbers that do not exist are NaN
    here and ``None`` in :meth:`to_dicts`."""

    converged: Array  # bool
    result: Array  # int, shooting.RESULTS code of the last root find
    residual: Array  # max |psi, transversality| at the solution
    iterations: Array  # total Newton-type iterations (all stages)
    path: Array  # int, PATHS
    reference_singular: Array  # bool
    paper_problem: Array  # bool: rest to rest, free floating (the straight line applies)
    cost_straight: Array
    cost_optimal: Array  # int u^T u / 2 dt of the last iterate (an optimum only if converged)
    objective: Array  # int L dt of the solve's running cost (= cost_optimal for the paper's)
    duration: Array  # time of motion, s
    peak_torque: Array
    peak_torque_straight: Array
    openloop_position_error: Array
    openloop_velocity_error: Array
    unknowns: Array  # (2 n_q + n_psi,) [lam(t0), nu]
    trajectory: Trajectory

    def to_dicts(self) -> list[dict]:
        """JSON-ready records; an unconverged pair gets ``cost_optimal = reduction = None``."""
        n = np.atleast_1d(np.asarray(self.converged)).shape[0]
        a = {k: np.atleast_1d(np.asarray(getattr(self, k))) for k in (
            "converged", "result", "residual", "iterations", "path", "reference_singular", "paper_problem",
            "cost_straight", "cost_optimal", "objective", "duration", "peak_torque", "peak_torque_straight", "openloop_position_error", "openloop_velocity_error")}
        out = []
        for i in range(n):
            num = lambda v: None if not np.isfinite(v) else float(v)  # noqa: E731
            conv = bool(a["converged"][i])
            sing = bool(a["reference_singular"][i])
            cs = None if sing else num(a["cost_straight"][i])
            co = num(a["cost_optimal"][i]) if conv else None
            out.append(dict(
                reference="singular" if sing else "ok",
                converged=conv,
                result=shooting.RESULTS.names[int(a["result"][i])],
                path=PATHS[int(a["path"][i])],
                cost_straight=cs,
                cost_optimal=co,
                reduction=None if (cs is None or co is None or not a["paper_problem"][i]) else 1.0 - co / cs,
                objective=num(a["objective"][i]) if conv else None,
                time=float(a["duration"][i]),
                residual=num(a["residual"][i]),
                iterations=int(a["iterations"][i]),
                peak_torque=num(a["peak_torque"][i]) if conv else None,
                peak_torque_straight=None if sing else num(a["peak_torque_straight"][i]),
                torque_limit=TORQUE_LIMIT,
                openloop_position_error=num(a["openloop_position_error"][i]),
                openloop_velocity_error=num(a["openloop_velocity_error"][i]),
            ))
        return out


def make_problem(system: System, x0, goal, duration, cost=ocp.torque_norm, cost_is_quadratic=None, goal_velocity=None,
                 wrench=ocp.no_wrench) -> ocp.Problem:
    goal = jnp.asarray(goal)
    gv = jnp.zeros_like(goal) if goal_velocity is None else jnp.asarray(goal_velocity)
    return ocp.Problem(system=system, x0=jnp.asarray(x0), goal=goal, goal_velocity=gv,
                       duration=jnp.asarray(duration, dtype=goal.dtype), cost=cost, cost_is_quadratic=cost_is_quadratic,
                       wrench=wrench)


# --- the jitted, vmapped stages --------------------------------------------------------
#
# Every stage takes the per-pair arrays (initial state, start, goal: leading batch axis;
# optionally the final end-effector velocity and the time of motion per pair) and a static
# ``_Static`` record: the system as a compile-time constant (its parameters are folded into
# the scalarized hot loop, see ocp.extremal_rhs_function), the cost, the satellite wrench,
# the default time of motion and the solver options.  Chunks of one study share one
# compilation; so do the lanes of a scan over the time of motion.


@dataclasses.dataclass(frozen=True)
class _Static:
    system: Constant
    # The time of motion as a compile-time constant, or None where the stages take it as a
    # traced argument (``ffjax.solve``: every call with another time of motion, or a batch
    # whose first pair's is another, would otherwise compile every stage again: 41-56 s
    # each on the 2-core CPU, 2026-12-22).
    duration: float | None
    cost: object
    cost_is_quadratic: bool | None
    config: SingleShooting
    wrench: object = ocp.no_wrench
    mesh: jax.sharding.Mesh | None = None  # the batch's devices (:mod:`ffjax.devices`)

    def __post_init__(self):
        # The system's collocation stage where the options give none: every stage reads
        # ``config.collocation_stage``, and the resolved options are the compile-time key.
        if self.config.collocation_stage is None:
            stage = default_stage(self.system.value)
            object.__setattr__(self, "config", dataclasses.replace(self.config, collocation_stage=stage))
        config, stage = self.config, self.config.collocation_stage
        if config.collocation == "fallback" or (config.collocation == "spatial" and not self.system.value.planar):
            if config.steps % stage.segments:  # multiple shooting's RK4 grid is the solve's, shared by its segments
                raise ValueError(f"SingleShooting.steps ({config.steps}) must be a multiple of the collocation "
                                 f"stage's segments ({stage.segments})")

    def problem(self, x0, goal, goal_velocity=None, duration=None) -> ocp.Problem:
        if duration is None and self.duration is None:
            raise TypeError("this stage takes the time of motion as an argument (_Static.duration is None)")
        return make_problem(self.system.value, x0, goal, self.duration if duration is None else duration, self.cost,
                            self.cost_is_quadratic, goal_velocity, self.wrench)


def _over_batch(one, *args):
    """``one`` over the leading (pair) axis of ``args``: ``jax.vmap``, but on a CPU one lane
    after another (``lax.map``), and a batch of one unbatched.  ``None`` arguments (absent
    per-pair data) pass through.

    On a CPU a lane runs faster alone than in a vmap (its batched tiny matmuls cost more
    than the plain ones; a vmap of size 1 measured 3x slower; 64 planar2 pairs in chunks
    of 32, 2-core CPU, one device: the compiled chunk 36.5 s vmapped, 28.1 s lane by lane,
    its compilation 67 s and 55 s).  And jaxlib 0.10.2's batched CPU decompositions hand
    their batch to XLA's CPU thread pool and wait for it: with a device's program on every
    thread of that pool (several CPU devices, :mod:`ffjax.devices`) they waited for ever
    (a study on two CPU devices hung in the straight line's batched least squares);
    unbatched they run in place."""
    if jax.tree.leaves(args)[0].shape[0] == 1:
        out = one(*jax.tree.map(lambda a: a[0], args))
        return jax.tree.map(lambda a: a[None], out)
    if jax.default_backend() == "cpu":
        return jax.lax.map(lambda a: one(*a), args)
    return jax.vmap(one)(*args)


@compile_ahead.ahead
@functools.partial(jax.jit, static_argnames=("static",))
def _prepare(x0: Array, starts: Array, goals: Array, static: _Static, durations: Array | None = None):
    """Straight line and linear-adjoint guess for a batch of pairs (rest to rest)."""
    config = static.config

    def one(x, start, goal, duration):
        p = static.problem(x, goal, duration=duration)
        nq = p.system.n_q
        ref = straight_line(p.system, p.x0[:nq], start, p.goal, p.duration, steps=config.reference_steps)
        z0 = linear_adjoint_guess(p, ref.t, jnp.concatenate([ref.q, ref.qd], axis=1), ref.u)
        # A singular straight line gives no guess: NaN ends its root find at once (result
        # "nonfinite") instead of holding the whole vmapped loop for max_iterations.
        z0 = jnp.where(jnp.all(jnp.isfinite(z0)) & ~ref.singular, z0, jnp.nan)
        return ref.cost, ref.peak_torque, ref.singular, z0

    return over_devices(static.mesh, lambda *a: _over_batch(one, *a), x0, starts, goals, durations)


@compile_ahead.ahead
@functools.partial(jax.jit, static_argnames=("static",))
def _shoot(x0: Array, goals: Array, z0: Array, static: _Static, goal_velocities: Array | None = None,
           durations: Array | None = None) -> shooting.RootResult:
    config = static.config

    def one(x, g, z, gv, duration):
        return shooting.solve_shooting(static.problem(x, g, gv, duration), z, shooting_steps(config), config.root,
                                       _kernel(config), config.shooting_method)

    return over_devices(static.mesh, lambda *a: _in_groups(one, config.shoot_group, *a), x0, goals, z0,
                        goal_velocities, durations)


def _in_groups(one, group: int | None, *args):
    """:func:`_over_batch`, or groups of ``group`` pairs in sequence (``lax.map``)."""
    if group == "auto":
        group = 1 if jax.default_backend() == "cpu" else None
    b = jax.tree.leaves(args)[0].shape[0]
    if b == 1:
        return _over_batch(one, *args)
    if group is None or b <= group:
        return jax.vmap(one)(*args)
    if group == 1:
        return jax.lax.map(lambda a: one(*a), args)
    return jax.lax.map(lambda a: one(*a), args, batch_size=group)


def extremal_record(p: ocp.Problem, lam0: Array, steps: int, check_refine: int, y_nodes: Array | None = None,
                    t_nodes: Array | None = None, method: str = "rk4"):
    """The extremal from ``[x0, lam0]`` on ``steps`` RK4 steps (``method``: ``"rk8"`` for a
    single-shooting root of rk8, whose own formula then integrates it, so that the record
    is not RK4's error away from that root): ``(objective, cost, peak |u|,
    open-loop position error, open-loop velocity error, trajectory)``.  ``objective`` is the
    integral of the problem's running cost, ``cost`` that of ``u^T u / 2`` (spec §2), both
    integrated with the extremal; the open-loop replay runs at ``steps * check_refine``.

    ``y_nodes`` (K, 2 n_x): a multiple-shooting solution's states and costates at its K
    segment starts (:mod:`ffjax.multiple_shooting`), at the node times ``t_nodes`` (K + 1,;
    uniform when omitted); each segment is integrated from its own node (``steps / K``
    steps), ``lam0`` is then unused.  The open-loop replay still runs the whole motion from
    ``x0``, so continuity is checked independently."""
    sys, nx = p.system, p.n_state
    rhs_extremal = ocp.extremal_rhs_function(p)

    def rhs(t, y):
        yy = y[:-2]
        u = ocp.optimal_control(p, yy[:nx], yy[nx:], t)
        running = jnp.stack([p.cost(yy[:nx], u, t, sys), ocp.torque_norm(yy[:nx], u, t, sys)])
        return jnp.concatenate([rhs_extremal(t, yy), running])

    if y_nodes is None:
        y_nodes = jnp.concatenate([p.x0, lam0])[None]
    k = y_nodes.shape[0]
    tn = jnp.linspace(0.0, p.duration, k + 1) if t_nodes is None else jnp.asarray(t_nodes)
    if tn.shape != (k + 1,):
        raise ValueError(f"t_nodes must have shape ({k + 1},) for {k} segments, got {tn.shape}")
    start = jnp.concatenate([y_nodes, jnp.zeros((k, 2), y_nodes.dtype)], axis=1)
    if steps % k:
        raise ValueError(f"steps ({steps}) must be a multiple of the {k} segments")
    if k == 1:  # single shooting: no vmap of one lane in the hot loop
        seg = integrate(method, rhs, start[0], 0.0, p.duration, steps, save=True)[None]
    else:
        seg = jax.vmap(lambda y, a, b: rk4(rhs, y, a, b, steps // k, save=True))(start, tn[:-1], tn[1:])
    running = jnp.sum(seg[:, -1, -2:], axis=0)
    ys = jnp.concatenate([seg[:, :-1].reshape(k * (steps // k), -1), seg[-1, -1:]], axis=0)
    if t_nodes is None:
        t = jnp.linspace(0.0, p.duration, steps + 1)
    else:
        frac = jnp.arange(steps // k) / (steps // k)
        t = jnp.concatenate([(tn[:-1, None] + frac[None] * (tn[1:] - tn[:-1])[:, None]).ravel(), tn[-1:]])
    x, lam = ys[:, :nx], ys[:, nx:-2]

    def control_and_rate(xx, ll, tt):
        ydot = rhs_extremal(tt, jnp.concatenate([xx, ll]))
        return jax.jvp(lambda a, b, c: ocp.optimal_control(p, a, b, c), (xx, ll, tt), (ydot[:nx], ydot[nx:], jnp.ones_like(tt)))

    u, udot = jax.vmap(control_and_rate)(x, lam, t)
    x_ol = openloop.replay(p, t, u, udot, steps * check_refine)
    nq = sys.n_q
    pos_err = jnp.linalg.norm(end_effector_position(sys, x_ol[:nq]) - p.goal)
    vel_err = jnp.linalg.norm(end_effector_velocity(sys, x_ol[:nq], x_ol[nq:]) - p.goal_velocity)
    traj = Trajectory(
        t=t, q=x[:, :nq], qd=x[:, nq:], u=u,
        ee_position=jax.vmap(lambda qq: end_effector_position(sys, qq))(x[:, :nq]),
        ee_velocity=jax.vmap(lambda qq, vv: end_effector_velocity(sys, qq, vv))(x[:, :nq], x[:, nq:]),
    )
    return running[0], running[1], jnp.max(jnp.abs(u)), pos_err, vel_err, traj


@compile_ahead.ahead
@functools.partial(jax.jit, static_argnames=("static",))
def _finalize(x0: Array, goals: Array, z: Array, static: _Static, goal_velocities: Array | None = None,
              durations: Array | None = None):
    """Trajectory, objective and cost (integrated with the extremal: ``config.shooting_method``
    at ``config.steps``), the open-loop replay."""
    config = static.config

    def one(x_init, goal, zz, gv, duration):
        p = static.problem(x_init, goal, gv, duration)
        return extremal_record(p, zz[: p.n_state], config.steps, config.check_refine, method=config.shooting_method)

    return over_devices(static.mesh, lambda *a: _over_batch(one, *a), x0, goals, z, goal_velocities, durations)


@functools.partial(jax.jit, static_argnames=("static",))
def _finalize_nodes(x0: Array, goal: Array, y_nodes: Array, t_nodes: Array, static: _Static, duration: Array):
    """:func:`_finalize` of one multiple-shooting lane from its nodes."""
    config = static.config
    p = static.problem(x0, goal, duration=duration)
    return extremal_record(p, y_nodes[0, p.n_state:], config.steps, config.check_refine, y_nodes, t_nodes)


def _lane_record(static: _Static, x0, goal, y_nodes, t_nodes, duration=None):
    """:func:`_finalize_nodes` with its arguments as the record passes them (one compilation
    for the collocation stage's replay check and the record)."""
    d = jnp.asarray(static.duration if duration is None else duration, jnp.float64)
    return _finalize_nodes(jnp.asarray(x0), jnp.asarray(goal), jnp.asarray(y_nodes), jnp.asarray(t_nodes), static, d)


# --- the entry point -------------------------------------------------------------------


def validate_pairs(system: System, starts: np.ndarray, goals: np.ndarray, duration) -> np.ndarray:
    """Check shapes, reachability and timing before any computation; returns x0 (B, 2 n_q).
    ``duration``: one time of motion or one per pair."""
    if starts.ndim != 2 or starts.shape[1] != system.n_task or goals.shape != starts.shape:
        raise ValueError(
            f"start and goal must have {system.n_task} coordinates each for {system.name} "
            f"(a batch: shape (B, {system.n_task})), got {starts.shape} and {goals.shape}")
    durations = np.broadcast_to(np.asarray(duration, dtype=np.float64), (starts.shape[0],))
    for d in np.unique(durations):
        if not (np.isfinite(d) and d > 0):
            raise ValueError(f"time of motion must be > 0, got {d}")
        ramp = float(default_ramp(system, d))
        if 2.0 * ramp > d + 1e-12:
            raise ValueError(f"time of motion {d} s is shorter than the two {ramp} s ramps of the straight line")
    _, goal_ok = reachable_angles(system, goals)
    x0, start_ok = initial_states(system, starts)
    for i in np.flatnonzero(~goal_ok)[:1]:
        inverse_kinematics(system, goals[i], "goal point")  # raises its error
    for i in np.flatnonzero(~start_ok)[:1]:
        initial_state(system, starts[i])  # raises its error
    return x0


def _per_pair(name: str, value, batch: int, width: int) -> np.ndarray | None:
    """``value`` as (batch, width) float64 (one row broadcast to every pair), or None."""
    if value is None:
        return None
    a = np.asarray(value, dtype=np.float64)
    if a.ndim == 1:
        a = np.broadcast_to(a, (batch, a.shape[0]))
    if a.shape != (batch, width):
        raise ValueError(f"{name} must have shape ({width},) or ({batch}, {width}), got {np.shape(value)}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite, got {value}")
    return np.array(a)


def solve(system: System, start, goal, duration=4.0, *, solver: SingleShooting = SingleShooting(),
          cost=ocp.torque_norm, cost_is_quadratic: bool | None = None, goal_velocity=None, initial_velocity=None,
          wrench=ocp.no_wrench, throw: bool = False) -> Solution:
    """Optimal transfer of the end-effector from ``start`` to ``goal`` in ``duration``
    seconds.  ``start``/``goal``: (n_task,) for one pair or (B, n_task) for a batch (the
    returned :class:`Solution` then has a leading batch axis); ``duration`` a number or one
    per pair (B,).  With ``throw`` an unconverged pair raises ``RuntimeError`` after the
    whole batch has been solved.

    The paper's problem (the defaults): torque cost, rest to rest, no satellite wrench.
    Beyond it:

    * ``cost``: any running cost ``L(x, u, t, system)`` (:mod:`ffjax.costs`);
    * ``goal_velocity``: the final end-effector velocity (n_task,) or (B, n_task): a grasp
      point moving with the target;
    * ``initial_velocity``: the initial generalized velocity ``q_dot(t0)`` (n_q,) or
      (B, n_q): a satellite that starts drifting or tumbling (non-zero momentum), joints
      at rest or moving;
    * ``wrench``: forces and torques on the satellite, ``(t, x, system) -> (F_s, H_s)``
      (:mod:`ffjax.wrench`: thrusters, gravity gradient).

    These are solved by homotopy from the paper's problem: its optimum (from the straight
    line) is the first guess, then the goal velocity and the initial velocity grow from 0 to
    their values in ``solver.continuation_steps`` warm-started stages.  The straight line
    (spec §3) is defined for the paper's problem only: with any of these, ``cost_straight``
    and ``reduction`` are those of the rest-to-rest free-floating reference for the same
    pair, reported for orientation (``reduction`` is then ``None``)."""
    if not jax.config.jax_enable_x64:
        warnings.warn("ffjax.solve is running in float32; enable jax_enable_x64 for the 1e-9 tolerances", stacklevel=2)
    starts = np.atleast_2d(np.asarray(start, dtype=np.float64))
    goals = np.atleast_2d(np.asarray(goal, dtype=np.float64))
    single = np.asarray(start).ndim == 1
    b = starts.shape[0]
    x0 = validate_pairs(system, starts, goals, duration)
    durations = np.broadcast_to(np.asarray(duration, dtype=np.float64), (b,))
    gv = _per_pair("goal_velocity", goal_velocity, b, system.n_task)
    v0 = _per_pair("initial_velocity", initial_velocity, b, system.n_q)
    if not callable(cost):
        raise TypeError(f"cost must be a function L(x, u, t, system), got {cost!r}")
    if not callable(wrench):
        raise TypeError(f"wrench must be a function (t, x, system) -> (force, torque), got {wrench!r}")
    sol = _solve_batch(system, x0, starts, goals, durations, solver, cost, cost_is_quadratic,
                       goal_velocities=gv, initial_velocities=v0, wrench=wrench)
    if throw and not np.all(np.asarray(sol.converged)):
        bad = np.flatnonzero(~np.asarray(sol.converged)).tolist()
        raise RuntimeError(f"pairs {bad} did not converge (residuals {np.asarray(sol.residual)[bad].tolist()})")
    return jax.tree.map(lambda a: a[0], sol) if single else sol


def _solve_batch(system, x0, starts, goals, durations, config, cost, quad, *, goal_velocities=None,
                 initial_velocities=None, wrench=ocp.no_wrench) -> Solution:
    """The whole pipeline for a batch (validated inputs).  ``durations``: a number or (B,)."""
    b = x0.shape[0]
    durations = np.broadcast_to(np.asarray(durations, dtype=np.float64), (b,))
    # The durations are traced: one compilation for every time of motion.
    static = _Static(Constant(system), None, cost, quad, config, mesh=pairs_mesh())
    dur = jnp.asarray(durations)
    extras = goal_velocities is not None or initial_velocities is not None or wrench is not ocp.no_wrench
    paper = _solve_paper_problem(static, np.asarray(x0), np.asarray(starts), np.asarray(goals), dur, record_ahead=not extras)
    if not extras:
        return _record(static, paper, jnp.asarray(x0), jnp.asarray(goals), None, dur)
    return _homotopy(static, paper, np.asarray(x0), np.asarray(goals), goal_velocities, initial_velocities, wrench, dur)


def _solve_paper_problem(static: _Static, x0, starts, goals, dur, record_ahead: bool = False) -> dict:
    """Rest to rest, no wrench: straight line, guess, fast path, then for the rest the
    continuation, the neighbour rounds and the collocation stage.  ``record_ahead``: the
    record (``_finalize``) follows with these pairs, compile it ahead too."""
    config = static.config
    if static.cost is not ocp.torque_norm:
        return _from_torque_optimum(static, x0, starts, goals, dur)
    x0j, sj, gj = jnp.asarray(x0), jnp.asarray(starts), jnp.asarray(goals)
    if _compiles_ahead(static, x0.shape[0]) and not _collocation_first(static):
        # The straight line traced here (its call below reuses the trace): the shape of its
        # guess is that of the later programs' unknowns.
        z_shape = _prepare.jitted.lower(x0j, sj, gj, static, dur).out_info[3]
        _submit_later_stages(static, x0, starts, goals, z_shape, dur, record_ahead)
    cost_s, peak_s, singular, z0 = _prepare(x0j, sj, gj, static, dur)
    if _collocation_first(static):
        b = x0.shape[0]
        out = dict(z=np.full(np.shape(z0), np.nan), residual=np.full(b, np.nan),
                   result=np.full(b, shooting.RESULTS.nonfinite), iterations=np.zeros(b, np.int64),
                   singular=np.array(singular), cost_straight=cost_s, peak_straight=peak_s, path=np.full(b, -1))
        _collocate_failed(static, out, np.zeros(b, bool), x0, starts, goals, dur)
        return out
    if _refills(static) and isinstance(config.root, shooting.LevenbergMarquardt):
        root = _shoot_in_slots(static, x0, goals, np.asarray(z0), dur)
    else:
        root = _shoot(jnp.asarray(x0), jnp.asarray(goals), z0, static, None, dur)
    out = dict(z=np.array(root.z), residual=np.array(root.residual), result=np.array(root.result),
               iterations=np.array(root.iterations), singular=np.array(singular), cost_straight=cost_s, peak_straight=peak_s)
    ok = (out["result"] == shooting.RESULTS.successful) & ~out["singular"]
    out["path"] = np.where(ok, 0, -1)
    _continue_failed(static, out, ok, x0, starts, goals, dur)
    _from_neighbours(static, out, x0, starts, goals, dur)
    if static.config.collocation == "fallback":
        _collocate_failed(static, out, out["path"] >= 0, x0, starts, goals, dur)
    return out


def _compiles_ahead(static: _Static, b: int) -> bool:
    """Whether the later stages' programs compile in the background (``SingleShooting.compile_ahead``)."""
    flag = static.config.compile_ahead
    return (jax.default_backend() != "cpu" and b > 1) if flag == "auto" else flag


def _submit_later_stages(static: _Static, x0, starts, goals, z: jax.ShapeDtypeStruct, dur, record: bool) -> None:
    """Submit to :mod:`ffjax.compile_ahead` the programs that the fast path, the robust mode
    and (with ``record``) the record of this batch call, for the arguments they will be
    called with (host arrays of the same shapes and dtypes; ``z``: the guesses')."""
    config = static.config
    b = x0.shape[0]
    width = _slot_width(static, b)  # the slots' and the continuation's calls
    lane_z = np.zeros((1,) + tuple(z.shape[1:]), z.dtype)
    d = None if dur is None else np.zeros(width, np.float64)

    tails = []  # the narrower calls' programs, after the others

    def root_finder(s: _Static, fast: bool):
        if _refills(s) and isinstance(s.config.root, shooting.LevenbergMarquardt):  # slots of _slot_width lanes
            d0 = None if dur is None else 0.0
            xs, gs, zs, fresh, state, it, ds = idle_slots(_lane_state(s, lane_z), width, x0[0], goals[0], lane_z[0], d0)
            compile_ahead.submit(_advance, xs, gs, zs, fresh, state, it + config.refill_trials, ds, s)
            narrow = _tail_width(s, width)
            if narrow is not None:
                tails.append((s, narrow))
        elif fast:  # the whole batch: the prepared guesses (device arrays), the batch's durations
            compile_ahead.submit(_shoot, x0, goals, z, s, None, dur)
        else:  # _robust_shooter's host arrays
            compile_ahead.submit(_shoot, *(np.zeros((width,) + a.shape[1:], a.dtype) for a in (x0, goals, lane_z)), s,
                                 None, d)

    root_finder(static, fast=True)
    if config.robust:
        root_finder(_robust_static(static), fast=False)
        if width != b:  # the continuation's straight line at its width
            compile_ahead.submit(_prepare, *(np.zeros((width,) + a.shape[1:], a.dtype) for a in (x0, starts, goals)), static, d)
    if record:
        compile_ahead.submit(_finalize, x0, goals, np.zeros((b,) + tuple(z.shape[1:]), z.dtype), static, None, dur)
    for s, narrow in tails:
        xs, gs, zs, fresh, state, it, ds = idle_slots(_lane_state(s, lane_z), narrow, x0[0], goals[0], lane_z[0],
                                                      None if dur is None else 0.0)
        compile_ahead.submit(_advance, xs, gs, zs, fresh, state, it + config.refill_trials, ds, s)


def _collocation_first(static: _Static) -> bool:
    return collocates_every_pair(static.system.value, static.config)


def collocates_every_pair(system: System, config: SingleShooting) -> bool:
    """Whether every pair goes to the collocation stage first (a spatial system): its
    pairs are then solved one after another on one device."""
    return config.collocation != "never" and not system.planar


def _collocate_failed(static: _Static, out: dict, ok, x0, starts, goals, dur) -> None:
    """The collocation stage for the lanes not ``ok``, one after another (in place); the
    multiple-shooting nodes of the lanes it solves (with their RK4 steps) go to
    ``out["nodes"]`` for the record."""
    nodes = out.setdefault("nodes", {})
    for i in np.flatnonzero(~np.asarray(ok)):
        d = static.duration if dur is None else float(np.asarray(dur)[i])

        def replay_miss(y_nodes, t_nodes, shoot, i=i):  # the record's own check of the lane
            lane = _lane_record(shoot, x0[i], goals[i], y_nodes, t_nodes, None if dur is None else dur[i])
            return max(float(lane[3]), float(lane[4]))

        r = solve_by_collocation(static, x0[i], starts[i], goals[i], d, replay_miss)
        out["iterations"][i] += r["iterations"]
        if r["result"] == shooting.RESULTS.successful:
            out["z"][i], out["residual"][i], out["result"][i], out["path"][i] = r["z"], r["residual"], r["result"], 5
            nodes[int(i)] = (r["y_nodes"], r["t_nodes"], r["steps"])


def nearest_solved(points: np.ndarray, durations: np.ndarray, solved: np.ndarray, lanes: np.ndarray) -> np.ndarray:
    """For each of ``lanes``, the nearest of the ``solved`` lanes by the Euclidean distance of
    their ``points`` (B, d) among those of the same ``durations`` (B,); -1 where none.  A
    tie of two goes to the lower lane index.  A k-d tree per time of motion
    (``scipy.spatial.cKDTree``; scipy comes with jax): a 20,000-pair chunk's neighbour
    rounds (about 3,800 lanes against 16,000 solved) took 5.2 s on one H200's host with
    every distance computed, which this takes in milliseconds."""
    from scipy.spatial import cKDTree

    lanes = np.asarray(lanes)
    out = np.full(lanes.shape, -1)
    if solved.size == 0 or lanes.size == 0:
        return out
    for d in np.unique(durations[lanes]):
        pool = solved[durations[solved] == d]
        mine = np.flatnonzero(durations[lanes] == d)
        if pool.size == 0:
            continue
        two = min(2, pool.size)
        dist, k = cKDTree(points[pool]).query(points[lanes[mine]], k=two)
        dist, k = dist.reshape(mine.size, two), k.reshape(mine.size, two)
        best = pool[k[:, 0]]
        if two == 2:  # the tree returns tied neighbours in any order
            best = np.where(dist[:, 1] == dist[:, 0], np.minimum(best, pool[k[:, 1]]), best)
        out[mine] = best
    return out


def _from_neighbours(static: _Static, out: dict, x0, starts, goals, dur) -> None:
    """The robust mode after the continuation (in place, ``SingleShooting.neighbour_rounds``):
    the lanes not yet solved (``out["path"] < 0``) from the unknowns of their nearest solved
    lane, with the continuation's root finder and calls (its compiled program)."""
    config = static.config
    if not config.robust or config.neighbour_rounds == 0:
        return
    b = x0.shape[0]
    points = np.concatenate([np.asarray(starts), np.asarray(goals)], axis=1)
    durations = np.zeros(b) if dur is None else np.asarray(dur, dtype=np.float64)
    dl = None if dur is None else durations
    tried = np.full(b, -1)  # the neighbour each lane last started from
    for _ in range(config.neighbour_rounds):
        todo = np.flatnonzero(out["path"] < 0)
        near = nearest_solved(points, durations, np.flatnonzero(out["path"] >= 0), todo)
        new = (near >= 0) & (near != tried[todo])
        lanes, near = todo[new], near[new]
        if lanes.size == 0:
            return
        tried[lanes] = near
        guess = np.full_like(out["z"], np.nan)
        guess[lanes] = out["z"][near]
        z, residual, result, it = _shoot_robust(static, lanes, x0, goals, guess, dl)
        out["iterations"][lanes] += it
        good = result == shooting.RESULTS.successful
        done = lanes[good]
        out["z"][done], out["residual"][done], out["result"][done], out["path"][done] = z[good], residual[good], result[good], 6


def _shoot_robust(static: _Static, lanes, x0, goals, z0, dl):
    """The robust root finder on ``lanes`` of the batch (host arrays of the batch; ``z0``
    NaN off them): in refilled slots, or in calls of ``_continuation_width`` lanes.
    Returns ``(z, residual, result, iterations)`` of those lanes."""
    if _refills(static):
        root = _shoot_in_slots(_robust_static(static), x0, goals, z0, dl, lanes)
        return root.z, root.residual, root.result, root.iterations
    devices = mesh_size(static.mesh)
    width = _continuation_width(static.config, x0.shape[0], devices)
    return _in_padded_groups(_robust_shooter(static), width, lanes, x0, goals, z0, dl, nan_padded=2, devices=devices)


def _robust_static(static: _Static) -> _Static:
    """``static`` with the robust root finder as its root finder."""
    return dataclasses.replace(static, config=dataclasses.replace(static.config, root=static.config.robust_root))


def _robust_shooter(static: _Static):
    """Single shooting with the robust root finder over host arrays ``(x0, goals, z0,
    durations or None) -> (z, residual, result, iterations)``: one compiled program for the
    neighbour rounds and the continuation's stages."""
    robust = _robust_static(static)

    def shoot(xx, gg, zz, dd):
        root = _shoot(jnp.asarray(xx), jnp.asarray(gg), jnp.asarray(zz), robust, None, None if dd is None else jnp.asarray(dd))
        return root.z, root.residual, root.result, root.iterations

    return shoot


def _continue_failed(static: _Static, out: dict, ok, x0, starts, goals, dur) -> None:
    """The robust mode for the lanes not ``ok``: continuation in the goal (in place)."""
    if static.config.robust and not np.all(ok):
        lanes = np.flatnonzero(~ok)
        zc, rc, resc, itc, okc = _continuation(static, x0, starts, goals, lanes, dur)
        for key, value in (("z", zc), ("residual", rc), ("result", resc)):
            out[key][lanes] = np.where(okc.reshape(okc.shape + (1,) * (value.ndim - 1)), value, out[key][lanes])
        out["iterations"][lanes] += itc
        out["path"][lanes] = np.where(okc, 1, -1)


@functools.partial(jax.jit, static_argnames=("static",))
def _guess_along(x0: Array, goals: Array, t: Array, x: Array, u: Array, static: _Static, durations: Array | None = None):
    """Linear-adjoint guesses along given trajectories (t (B, K), x (B, K, 2 n_q), u (B, K, n))."""

    def one(xi, g, tt, xx, uu, d):
        return linear_adjoint_guess(static.problem(xi, g, duration=d), tt, xx, uu)

    return over_devices(static.mesh, lambda *a: _over_batch(one, *a), x0, goals, t, x, u, durations)


def _from_torque_optimum(static: _Static, x0, starts, goals, dur) -> dict:
    """A cost other than the torque norm: the guess is the linear-adjoint guess along the
    torque optimum of the same pair (the paper's problem, solved first: one compilation
    shared by every cost), a dynamically consistent trajectory usually near the new
    optimum.  (From the straight line directly, the fast path missed the planar2 paper pair
    with ``BUILTIN["satellite_rate"]``.)  Lanes it misses go to the robust mode."""
    torque = dataclasses.replace(static, cost=ocp.torque_norm, cost_is_quadratic=None)
    first = _solve_paper_problem(torque, x0, starts, goals, dur)
    *_, traj = _finalize(jnp.asarray(x0), jnp.asarray(goals), jnp.asarray(first["z"]), torque, None, dur)
    z0 = _guess_along(jnp.asarray(x0), jnp.asarray(goals), traj.t, jnp.concatenate([traj.q, traj.qd], axis=-1), traj.u,
                      static, dur)
    root = _shoot(jnp.asarray(x0), jnp.asarray(goals), z0, static, None, dur)
    # Not the torque optimum's multiple-shooting nodes: the record integrates this cost's ``z``.
    out = dict({k: v for k, v in first.items() if k != "nodes"}, z=np.array(root.z), residual=np.array(root.residual),
               result=np.array(root.result), iterations=first["iterations"] + np.asarray(root.iterations))
    ok = (out["result"] == shooting.RESULTS.successful) & (first["path"] >= 0)
    out["path"] = np.where(ok, 4, -1)
    _continue_failed(static, out, ok, x0, starts, goals, dur)
    return out


def _homotopy(static: _Static, paper: dict, x0, goals, goal_velocities, initial_velocities, wrench, dur) -> Solution:
    """From the paper's optimum to the problem with a goal velocity, an initial velocity
    and a satellite wrench: the wrench on at once (warm start), then the velocities grown
    linearly in ``continuation_steps`` stages; a lane keeps its last converged unknowns."""
    config = static.config
    target = dataclasses.replace(static, wrench=wrench,
                                 config=dataclasses.replace(config, root=config.robust_root))
    nq = x0.shape[1] // 2
    x_rest = x0.copy()
    x_full = x0.copy()
    if initial_velocities is not None:
        x_full[:, nq:] = initial_velocities
    gv_full = np.zeros_like(goals) if goal_velocities is None else goal_velocities
    # Not the paper problem's multiple-shooting nodes: the record integrates the homotopy's ``z``.
    out = {k: (np.array(v) if isinstance(v, np.ndarray) else v) for k, v in paper.items() if k != "nodes"}
    alive = (out["result"] == shooting.RESULTS.successful) & (out["path"] >= 0)
    stages = config.continuation_steps if (goal_velocities is not None or initial_velocities is not None) else 0
    for stage in range(stages + 1):
        s = stage / stages if stages else 1.0
        xs = x_rest + s * (x_full - x_rest)
        root = _shoot(jnp.asarray(xs), jnp.asarray(goals), jnp.asarray(out["z"]), target, jnp.asarray(s * gv_full), dur)
        good = np.asarray(root.result) == shooting.RESULTS.successful
        # Lanes still in the homotopy take this stage's record (a failure stays on record).
        out["z"] = np.where((alive & good)[:, None], np.asarray(root.z), out["z"])
        for key, value in (("residual", root.residual), ("result", root.result)):
            out[key] = np.where(alive, np.asarray(value), out[key])
        out["iterations"] = out["iterations"] + np.where(alive, np.asarray(root.iterations), 0)
        alive = alive & good
    out["path"] = np.where(alive, 2, -1)
    return _record(target, out, jnp.asarray(x_full), jnp.asarray(goals), jnp.asarray(gv_full), dur, paper_reference=False)


def _record(static: _Static, out: dict, x0, goals, goal_velocities, dur, paper_reference: bool = True) -> Solution:
    """Finalize the lanes and apply the converged test (spec §2)."""
    config = static.config
    nodes = out.get("nodes", {})
    lanes = {}
    for i, (y_nodes, t_nodes, steps) in nodes.items():  # multiple-shooting lanes: segment by segment, at their steps
        lane = _lane_record(with_mesh(static, steps=steps), x0[i], goals[i], y_nodes, t_nodes,
                            None if dur is None else np.asarray(dur)[i])
        # The trajectory on the record's grid (every segment's samples at ``config.steps``
        # are among those at a multiple of it).
        lanes[i] = (*lane[:-1], jax.tree.map(lambda a, k=steps // config.steps: a[::k], lane[-1]))
    if len(lanes) == x0.shape[0]:  # no single-shooting lane (lemur4's single-shooting record compiles for minutes)
        record = jax.tree.map(lambda *one: jnp.stack(one), *(lanes[i] for i in range(x0.shape[0])))
    else:
        record = _finalize(x0, goals, jnp.asarray(out["z"]), static, goal_velocities, dur)
        for i, lane in lanes.items():
            record = jax.tree.map(lambda full, one: full.at[i].set(one), record, lane)
    objective, cost_o, peak_o, pos_err, vel_err, traj = record
    residual, result = out["residual"], out["result"]
    conv = (result == shooting.RESULTS.successful) & (residual <= config.root.tol) & (out["path"] >= 0) \
        & (np.asarray(pos_err) <= config.check_tol) & (np.asarray(vel_err) <= config.check_tol)
    singular = jnp.asarray(out["singular"])
    b = x0.shape[0]
    duration = jnp.full((b,), static.duration) if dur is None else jnp.asarray(dur)
    return Solution(
        converged=jnp.asarray(conv), result=jnp.asarray(result), residual=jnp.asarray(residual),
        iterations=jnp.asarray(out["iterations"]), path=jnp.asarray(out["path"]), reference_singular=singular,
        paper_problem=jnp.full((b,), paper_reference),
        cost_straight=jnp.where(singular, jnp.nan, out["cost_straight"]), cost_optimal=cost_o, objective=objective,
        duration=duration,
        peak_torque=peak_o, peak_torque_straight=jnp.where(singular, jnp.nan, out["peak_straight"]),
        openloop_position_error=pos_err, openloop_velocity_error=vel_err, unknowns=jnp.asarray(out["z"]), trajectory=traj,
    )


def _pad(a: np.ndarray, n: int) -> np.ndarray:
    return np.concatenate([a, np.repeat(a[:1], n - a.shape[0], axis=0)], axis=0) if a.shape[0] < n else a


def _continuation_width(config: SingleShooting, b: int, devices: int = 1) -> int:
    """Lanes per call of the continuation's stages (``SingleShooting.continuation_group``),
    a multiple of the ``devices`` that share the batch, if ``b`` is."""
    group = config.continuation_group
    if group == "auto":
        width = b if jax.default_backend() == "cpu" else -(-b // 4)
    else:
        width = b if group is None else min(group, b)
    return width if b % devices else min(b, -(-width // devices) * devices)


def _in_padded_groups(stage, width: int, lanes: np.ndarray, *arrays, nan_padded: int | None = None, devices: int = 1):
    """``stage(*arrays[lanes])`` (host arrays, leading lane axis, ``None`` passed through)
    in calls of ``width`` lanes, the last padded with copies of its first lane (with NaN in
    ``arrays[nan_padded]``): one compilation for every call.  The lanes of a call are dealt
    out over the ``devices`` that split it (:func:`ffjax.devices.spread`).  Returns the
    outputs for ``lanes`` as host arrays."""
    slots = spread(width, devices)
    parts = []
    for lo in range(0, lanes.shape[0], width):
        idx = lanes[lo:lo + width]
        args = []
        for i, a in enumerate(arrays):
            if a is None:
                args.append(None)
                continue
            packed = _pad(a[idx], width)
            if i == nan_padded:
                packed[idx.shape[0]:] = np.nan
            placed = np.empty_like(packed)
            placed[slots] = packed
            args.append(placed)
        out = stage(*args)
        parts.append(jax.tree.map(lambda o: np.asarray(o)[slots[:idx.shape[0]]], out))
    return jax.tree.map(lambda *p: np.concatenate(p), *parts)


def _continuation(static: _Static, x0, starts, goals, lanes, dur=None):
    """Continuation in the goal for the given lanes.  Every stage runs only the lanes still
    in it (a lane out of the continuation, singular at every nearer goal or failed at a
    stage, is not shot again), in calls of ``_continuation_width`` lanes: one compilation
    per batch size.  On a CPU, where pairs are shot in sequence and a padding lane (NaN
    guess) ends at once, one call holds the whole batch; on a GPU every lane of a call
    runs until its slowest stops, so calls of a quarter of the batch (the singular and
    failed lanes are about a third of a planar2 batch; the straight line and guess then
    compile once more, at that width)."""
    config = static.config
    b, k = x0.shape[0], lanes.shape[0]
    devices = mesh_size(static.mesh)
    width = _continuation_width(config, b, devices)
    x0l, sl, gl = x0[lanes], starts[lanes], goals[lanes]
    dl = None if dur is None else np.asarray(dur, dtype=np.float64)[lanes]

    def prepare(xx, ss, gg, dd):
        _, _, sing, z_try = _prepare(jnp.asarray(xx), jnp.asarray(ss), jnp.asarray(gg), static,
                                     None if dd is None else jnp.asarray(dd))
        return sing, z_try

    alpha0 = np.full(k, 0.5)
    z = None
    regular = np.zeros(k, bool)
    for _ in range(4):  # nearer goals until the straight line is regular
        todo = np.flatnonzero(~regular)
        sub = sl + alpha0[:, None] * (gl - sl)
        sing, z_try = _in_padded_groups(prepare, width, todo, x0l, sl, sub, dl, devices=devices)
        if z is None:
            z = np.full((k, z_try.shape[1]), np.nan)
        z[todo] = z_try
        regular[todo] = ~sing
        if np.all(regular):
            break
        alpha0 = np.where(regular, alpha0, 0.5 * alpha0)
    total_it = np.zeros(k, np.int64)
    residual = np.full(k, np.inf)
    result = np.full(k, shooting.RESULTS.nonfinite)
    ok = regular.copy()
    if _refills(static):
        _continue_in_slots(static, width, x0l, sl, gl, dl, alpha0, z, total_it, residual, result, ok)
        return z, residual, result, total_it, ok
    shoot = _robust_shooter(static)
    for stage in range(config.continuation_steps + 1):
        todo = np.flatnonzero(ok)
        if todo.size == 0:
            break
        alpha = alpha0 + (1.0 - alpha0) * stage / config.continuation_steps
        sub = sl + alpha[:, None] * (gl - sl)
        # Padding lanes start from NaN: their root finds end at once.
        z_new, residual[todo], result[todo], it = _in_padded_groups(shoot, width, todo, x0l, sub, z, dl, nan_padded=2,
                                                                    devices=devices)
        total_it[todo] += it
        good = result[todo] == shooting.RESULTS.successful
        z[todo[good]] = z_new[good]
        ok[todo[~good]] = False
    return z, residual, result, total_it, ok


def _refills(static: _Static) -> bool:
    """Whether the root finds run in refilled slots (``SingleShooting.refill``)."""
    refill = static.config.refill
    return jax.default_backend() != "cpu" if refill == "auto" else refill


@compile_ahead.ahead
@functools.partial(jax.jit, static_argnames=("static",))
def _advance(x0: Array, goals: Array, z0: Array, fresh: Array, state: dict, stop_at: Array, durations: Array | None,
             static: _Static):
    """``static.config.root`` (Levenberg-Marquardt) on every lane for at most ``stop_at``
    trials in all, lanes ``fresh`` from ``z0``, the others on from ``state`` (``ffjax.slots``)."""
    config = static.config

    def one(x, g, z, f, s, stop, d):
        state, finished, root = shooting.shooting_trials(static.problem(x, g, None, d), z, f, s, stop,
                                                         shooting_steps(config), config.root, _kernel(config),
                                                         config.shooting_method)
        return state, finished, root.z, root.residual, root.result, root.iterations

    return over_devices(static.mesh, lambda *a: _in_groups(one, config.shoot_group, *a), x0, goals, z0, fresh, state,
                        stop_at, durations)


def shooting_steps(config: SingleShooting) -> int:
    """The steps of the root finders' integration (``config.shooting_method``)."""
    if config.shooting_steps is not None:
        return config.shooting_steps
    return -(-config.steps // 8) if config.shooting_method == "rk8" else config.steps


def _kernel(config: SingleShooting) -> bool | str:
    """The ``kernel`` argument of the shooting functions for ``config.rk4_kernel``."""
    if config.rk4_kernel == "auto":
        return jax.default_backend() == "gpu" and config.shooting_method == "rk4"
    return config.rk4_kernel


def _lane_state(static: _Static, z: np.ndarray) -> dict:
    """The root finder's state of one lane, for its shapes (``ffjax.slots``)."""
    shapes = jax.eval_shape(lambda zz: shooting.levenberg_marquardt_start(None, zz, static.config.root),
                            jax.ShapeDtypeStruct(z.shape[1:], z.dtype))
    return jax.tree.map(lambda a: np.zeros(a.shape, a.dtype), shapes)


def _slot_width(static: _Static, b: int) -> int:
    return _continuation_width(static.config, b, mesh_size(static.mesh))


def _tail_width(static: _Static, width: int) -> int | None:
    """The width of a slot run's narrower last calls (``SingleShooting.refill_tail``): a
    quarter of ``width`` (a multiple of the devices that split it); ``None`` where off or
    no narrower."""
    flag = static.config.refill_tail
    if not (jax.default_backend() != "cpu" if flag == "auto" else flag):
        return None
    devices = mesh_size(static.mesh)
    narrow = -(-width // 4)
    if width % devices == 0:
        narrow = -(-narrow // devices) * devices
    return narrow if narrow < width else None


def _slot_tail(static: _Static, width: int, z: np.ndarray, x0: np.ndarray, goal: np.ndarray, duration) -> Tail | None:
    """The narrower calls of a slot run of ``width`` slots (:func:`_tail_width`), ready
    unless their program is still being compiled ahead; ``None`` where off or no
    narrower.  ``z`` (1, m), ``x0``, ``goal`` and ``duration`` (or ``None``): one lane's,
    for the shapes."""
    narrow = _tail_width(static, width)
    if narrow is None:
        return None
    devices = mesh_size(static.mesh)
    xs, gs, zs, fresh, state, it, ds = idle_slots(_lane_state(static, z), narrow, x0, goal, z[0], duration)
    stop_at = it + static.config.refill_trials

    def ready() -> bool:
        return not compile_ahead.compiling(_advance, xs, gs, zs, fresh, state, stop_at, ds, static)

    return Tail(narrow, spread(narrow, devices), ready)


def _shoot_in_slots(static: _Static, x0, goals, z0, dur, lanes=None) -> shooting.RootResult:
    """:func:`_shoot` of ``lanes`` (default: all) in refilled slots; host arrays of those lanes."""
    b = x0.shape[0]
    lanes = np.arange(b) if lanes is None else np.asarray(lanes)
    z0 = np.asarray(z0)
    dl = None if dur is None else np.broadcast_to(np.asarray(dur, dtype=np.float64), (b,))
    k = lanes.shape[0]
    where = np.full(b, -1)
    where[lanes] = np.arange(k)
    z = np.array(z0[lanes])
    residual, result, iterations = np.full(k, np.inf), np.full(k, shooting.RESULTS.nonfinite), np.zeros(k, np.int64)

    def record(lane, zz, res, code, its):
        i = where[lane]
        z[i], residual[i], result[i], iterations[i] = zz, res, code, its

    jobs = [(int(i), goals[i], z0[i]) for i in lanes]
    width = _slot_width(static, b)
    tail = _slot_tail(static, width, z0[:1], x0[0], goals[0], None if dl is None else 0.0)
    run_in_slots(functools.partial(_slot_call, static), _lane_state(static, z0), width, jobs, x0, dl,
                 static.config.refill_trials, record, tail)
    return shooting.RootResult(z=z, residual=residual, iterations=iterations, result=result)


def _slot_call(static, xs, gs, zs, fresh, state, stop_at, ds):
    """One call of :func:`_advance` on host arrays; host arrays out (the state too: its
    next call then sees the same placement, one compilation with several devices)."""
    out = _advance(jnp.asarray(xs), jnp.asarray(gs), jnp.asarray(zs), jnp.asarray(fresh), jax.tree.map(jnp.asarray, state),
                   jnp.asarray(stop_at), None if ds is None else jnp.asarray(ds), static)
    return jax.tree.map(np.asarray, out)


def _continue_in_slots(static: _Static, width, x0l, sl, gl, dl, alpha0, z, total_it, residual, result, ok) -> None:
    """The continuation's stages in refilled slots (in place): a lane's next stage starts
    from its last as soon as that converges; a lane that fails a stage leaves."""
    config = static.config
    steps = config.continuation_steps
    stage = np.zeros(ok.shape[0], np.int64)

    def goal(i):
        alpha = alpha0[i] + (1.0 - alpha0[i]) * stage[i] / steps
        return sl[i] + alpha * (gl[i] - sl[i])

    def follow(i, zz, res, code, its):
        total_it[i] += its
        residual[i], result[i] = res, code
        if code != shooting.RESULTS.successful:
            ok[i] = False
            return None
        z[i] = zz
        if stage[i] == steps:
            return None
        stage[i] += 1
        return goal(i), zz

    robust = _robust_static(static)
    jobs = [(int(i), goal(i), z[i]) for i in np.flatnonzero(ok)]
    if not jobs:
        return
    tail = _slot_tail(robust, width, z[:1], x0l[0], gl[0], None if dl is None else 0.0)
    run_in_slots(functools.partial(_slot_call, robust), _lane_state(robust, z), width, jobs, x0l, dl,
                 config.refill_trials, follow, tail)
