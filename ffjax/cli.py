"""Command line: ``ffjax reference | solve | study | plot | check-mjx | export-mjcf`` (spec §5).  Enables float64."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time


# XLA's compile threads recurse deeper than glibc's default thread stack on the lemur4
# collocation stage: `ffjax study --system lemur4` segfaulted compiling it under the default
# 8 MiB (`ulimit -s`; the same `solve` ran through), and `ffjax solve` under `ulimit -s
# unlimited` (2 MiB thread stacks).  Stack pages are only reserved, not touched, so a large
# default costs address space only.
THREAD_STACK_BYTES = 64 << 20


def large_thread_stacks(size: int = THREAD_STACK_BYTES) -> bool:
    """Make ``size`` bytes the stack of every thread created from now on (glibc's
    ``pthread_setattr_default_np``; XLA starts its threads after this, at the first
    computation), and let the main thread's stack grow as far (``RLIMIT_STACK``, within
    the hard limit).  Returns False where the C library has no such call (not glibc)."""
    import ctypes
    import resource

    soft, hard = resource.getrlimit(resource.RLIMIT_STACK)
    if soft != resource.RLIM_INFINITY and soft < size:
        resource.setrlimit(resource.RLIMIT_STACK, (size if hard == resource.RLIM_INFINITY else min(size, hard), hard))
    try:
        libc = ctypes.CDLL(None)
        attr = ctypes.create_string_buffer(256)  # >= sizeof(pthread_attr_t) (56 on x86-64)
        if libc.pthread_attr_init(attr) != 0:
            return False
        ok = libc.pthread_attr_setstacksize(attr, ctypes.c_size_t(size)) == 0 and libc.pthread_setattr_default_np(attr) == 0
        libc.pthread_attr_destroy(attr)
        return ok
    except (OSError, AttributeError):
        return False


# jaxlib's CPU decompositions (QR, eigh, LU, Cholesky: the collocation SQP's linear algebra)
# call the OpenBLAS bundled with scipy, which jax loads at its first such call.  OpenBLAS's
# threads busy-wait for work: with both cores of the 2-core machine already busy (XLA's
# threads, a second pytest worker, a second job) a 238 x 238 eigvalsh took 673 ms with
# OpenBLAS's default threads and 6 ms with one, and a planar2 SQP iteration (60 intervals)
# 5.3 s and 0.61 s.
def serial_lapack() -> bool:
    """One OpenBLAS thread for this process and the processes it starts: sets
    ``OPENBLAS_NUM_THREADS=1`` (read by an OpenBLAS when it is loaded: scipy's, which jax
    loads at its first CPU decomposition) and sets one thread in every OpenBLAS already
    loaded (numpy's; found in ``/proc/self/maps``, Linux only).  Leaves an
    ``OPENBLAS_NUM_THREADS`` already in the environment alone.  Returns whether it set it."""
    import ctypes
    import os

    if os.environ.get("OPENBLAS_NUM_THREADS"):
        return False
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    try:
        with open("/proc/self/maps") as maps:
            loaded = {line.split()[-1] for line in maps if "openblas" in line.rsplit("/", 1)[-1]}
    except OSError:
        return True
    names = ("scipy_openblas_set_num_threads", "scipy_openblas_set_num_threads64_", "openblas_set_num_threads",
             "openblas_set_num_threads64_")
    for path in loaded:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for name in names:
            if hasattr(lib, name):
                getattr(lib, name)(1)
                break
    return True


def cpu_devices() -> bool:
    """One XLA CPU device per core available to this process
    (``--xla_force_host_platform_device_count`` in ``XLA_FLAGS``, read when jax starts its
    CPU backend, so before the first computation): a study's chunk is then split over the
    cores, each solving its own pairs (:mod:`ffjax.devices`).  On a GPU machine the
    devices are the GPUs and this changes nothing.  Leaves an ``XLA_FLAGS`` that already
    sets the count alone.  Returns whether it set it."""
    import os

    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" in flags:
        return False
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    if cores < 2:
        return False
    os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={cores}".strip()
    return True


def log_stages() -> None:
    """ffjax's INFO records (the solver's stages) on stderr with their times; other
    libraries' loggers are left as they are."""
    logger = logging.getLogger("ffjax")
    if not any(getattr(h, "ffjax_stages", False) for h in logger.handlers):
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("%(asctime)s %(name)s: %(message)s"))
        handler.ffjax_stages = True
        logger.addHandler(handler)
    logger.setLevel(logging.INFO)


def _enable_x64():
    import jax

    jax.config.update("jax_enable_x64", True)


def _shooting_args(p: argparse.ArgumentParser) -> None:
    """The root finders' integration of the extremal (``SingleShooting.shooting_method``)."""
    p.add_argument("--shooting", choices=("rk4", "rk8"), default="rk4",
                   help="the root finders' integration: rk4, or rk8 (DOP853's eighth-order formula, fixed steps); "
                        "the record (cost, trajectory, replay check) integrates their root with the same formula at "
                        "--steps")
    p.add_argument("--shooting-steps", type=int, default=None,
                   help="its steps (default: steps for rk4, ceil(steps / 8) for rk8)")


def _common(p: argparse.ArgumentParser, pair: bool = True, free_time: bool = False) -> None:
    p.add_argument("--system", required=True, help="preset name: planar2 or lemur4")
    if pair:
        p.add_argument("--start", type=float, nargs="+", required=True, help="end-effector start point (m)")
        p.add_argument("--goal", type=float, nargs="+", required=True, help="end-effector goal point (m)")
    if free_time:
        p.add_argument("--time", type=_time_arg, default=4.0, help="time of motion T (s), or 'free' (with --time-weight)")
    else:
        p.add_argument("--time", type=float, default=4.0, help="time of motion T (s)")


def _print_json(obj) -> None:
    print(json.dumps(obj, indent=2, allow_nan=False))


def cmd_reference(args) -> int:
    from ffjax.reference import reference
    from ffjax.system import preset

    t = time.perf_counter()
    out = reference(preset(args.system), args.start, args.goal, args.time)
    out["wall_s"] = time.perf_counter() - t
    _print_json(out) if args.json else print(_human(out))
    return 0


def cmd_solve(args) -> int:
    import ffjax.solution as fs
    from ffjax.costs import BUILTIN
    from ffjax.system import preset

    system = preset(args.system)
    args.steps = args.steps or fs.default_steps(system)
    config = fs.SingleShooting(steps=args.steps, shooting_method=args.shooting, shooting_steps=args.shooting_steps)
    cost = BUILTIN[args.cost]
    t = time.perf_counter()
    if args.time == "free":
        from ffjax.free_time import solve_free_time

        if args.time_weight is None:
            raise ValueError("--time free needs --time-weight W (the price of a second; W > 0)")
        # With --goal-velocity: the grasp point drifts at that velocity through --goal at --goal-time.
        if args.goal_time is not None and args.goal_velocity is None:
            raise ValueError("--goal-time goes with --goal-velocity (the time the drifting grasp point is at --goal)")
        sol = solve_free_time(system, args.start, args.goal, time_weight=args.time_weight, time_guess=args.time_guess,
                              solver=config, cost=cost, goal_velocity=args.goal_velocity, goal_time=args.goal_time)
    else:
        if args.time_weight is not None or args.goal_time is not None:
            raise ValueError(f"{'--time-weight' if args.time_weight is not None else '--goal-time'} goes with --time free")
        sol = fs.solve(system, args.start, args.goal, args.time, solver=config, cost=cost, goal_velocity=args.goal_velocity)
    rec = sol.to_dicts()[0]
    out = dict(system=system.name, start=list(args.start), goal=list(args.goal), **rec, cost=args.cost, steps=args.steps,
               shooting=config.shooting_method, shooting_steps=fs.shooting_steps(config))
    if args.time == "free":
        out.update(time_free=True, time_weight=args.time_weight,
                   total_objective=None if rec["objective"] is None else rec["objective"] + args.time_weight * rec["time"])
        if args.goal_velocity is not None:  # where the drifting grasp point is met (null: not converged)
            t_goal = args.time_guess if args.goal_time is None else args.goal_time
            out["capture_point"] = None if not rec["converged"] else [
                g + v * (rec["time"] - t_goal) for g, v in zip(args.goal, args.goal_velocity)]
    out["wall_s"] = time.perf_counter() - t
    _print_json(out) if args.json else print(_human(out))
    return 0


def _time_arg(value: str):
    """``--time``: seconds, or ``free`` (solve only)."""
    if value == "free":
        return value
    try:
        return float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--time takes seconds or 'free', got {value!r}") from None


def cmd_study(args) -> int:
    import jax

    if args.distributed:
        # jax.distributed tells this process its place in the job (detected from the cluster's
        # launcher, or from the flags), then lets go before any computation: the processes
        # exchange nothing, so none waits at the end for the slowest (the client's shutdown
        # barrier gives up after 300 s and ends the job) or dies with another host.
        jax.distributed.initialize(coordinator_address=args.coordinator, num_processes=args.num_processes,
                                   process_id=args.process_id)
        part = (jax.process_index(), jax.process_count())
        jax.distributed.shutdown()
    elif args.coordinator:
        raise SystemExit("ffjax study: --coordinator goes with --distributed")
    elif (args.num_processes is None) != (args.process_id is None):
        raise SystemExit("ffjax study: give --num-processes and --process-id together")
    else:  # without a coordinator: each process started (and resumed) on its own
        part = (0, 1) if args.num_processes is None else (args.process_id, args.num_processes)

    import ffjax.solution as fs
    from ffjax.study import run_study
    from ffjax.system import preset

    args.steps = args.steps or fs.default_steps(preset(args.system))
    summary = run_study(system_name=args.system, n=args.n, seed=args.seed, pairs_file=args.pairs, duration=args.time,
                        out=args.out, chunk=args.chunk, resume=args.resume, quiet=args.quiet, steps=args.steps,
                        robust=not args.no_robust, fallback=not args.no_fallback, neighbours=not args.no_neighbours,
                        part=part, shooting_method=args.shooting, shooting_steps=args.shooting_steps)
    print(json.dumps(summary, indent=2, allow_nan=False))
    return 0


def cmd_plot(args) -> int:
    import ffjax.solution as fs
    from ffjax.plot import plot_pair
    from ffjax.system import preset

    args.steps = args.steps or fs.default_steps(preset(args.system))
    files = plot_pair(args.system, args.start, args.goal, args.time, args.out, steps=args.steps)
    print("\n".join(files))
    return 0


def cmd_check_mjx(args) -> int:
    from ffjax.mjx_check import check_mjx
    from ffjax.system import preset

    out = check_mjx(preset(args.system), args.start, args.goal, args.time, knots=args.knots, substeps=args.substeps,
                    optimal=args.optimal, convergence_study=args.convergence)
    _print_json(out) if args.json else print(_human(out))
    return 0


def cmd_export_mjcf(args) -> int:
    from ffjax.mjcf import to_mjcf
    from ffjax.system import preset

    sys.stdout.write(to_mjcf(preset(args.system), timestep=args.timestep, actuator=args.actuator))
    return 0


def _human(d: dict) -> str:
    return "\n".join(f"{k:>24s}: {v}" for k, v in d.items())


def main(argv=None) -> int:
    large_thread_stacks()
    serial_lapack()
    cpu_devices()
    from ffjax.costs import BUILTIN

    parser = argparse.ArgumentParser(prog="ffjax", description="Optimal trajectories of free-floating space manipulators")
    sub = parser.add_subparsers(dest="command", required=True)
    verbose = argparse.ArgumentParser(add_help=False)
    verbose.add_argument("--verbose", action="store_true",
                         help="log the solver's stages on stderr (collocation, multiple shooting, RK4 steps)")

    p = sub.add_parser("reference", help="straight-line reference of one pair (spec §3)")
    _common(p)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_reference)

    p = sub.add_parser("solve", help="optimal trajectory of one pair", parents=[verbose])
    _common(p, free_time=True)
    p.add_argument("--time-weight", type=float, default=None, help="free time: price W of a second, cost int (L + W) dt")
    p.add_argument("--time-guess", type=float, default=4.0, help="free time: the first guess of T (s)")
    p.add_argument("--cost", default="torque", choices=sorted(BUILTIN),
                   help="running cost (ffjax.costs.BUILTIN; 'torque' is the paper's)")
    p.add_argument("--goal-velocity", type=float, nargs="+", default=None,
                   help="final end-effector velocity (m/s), the grasp point's; with --time free the grasp point drifts "
                        "at it through --goal at --goal-time")
    p.add_argument("--goal-time", type=float, default=None,
                   help="free time with --goal-velocity: when the grasp point is at --goal (s; default --time-guess)")
    p.add_argument("--steps", type=int, default=None, help="RK4 steps of the extremal (default 200 planar, 400 spatial)")
    _shooting_args(p)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_solve)

    p = sub.add_parser("study", help="Monte Carlo study over random or given pairs", parents=[verbose])
    _common(p, pair=False)
    p.add_argument("--n", type=int, default=None, help="number of random pairs")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--pairs", default=None, help="CSV with start_x,start_y[,start_z],goal_x,goal_y[,goal_z]")
    p.add_argument("--out", required=True)
    p.add_argument("--chunk", type=int, default=32, help="pairs per vmapped chunk")
    p.add_argument("--steps", type=int, default=None, help="RK4 steps (default 200 planar, 400 spatial)")
    _shooting_args(p)
    p.add_argument("--resume", action="store_true")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--no-robust", action="store_true",
                   help="single shooting only: no continuation, neighbour or collocation retry of failed pairs")
    p.add_argument("--no-neighbours", action="store_true",
                   help="no guesses from the chunk's solved pairs for the pairs that single shooting and the "
                        "continuation miss: every pair's result independent of its chunk (more pairs left to the "
                        "collocation stage, or unconverged)")
    p.add_argument("--no-fallback", action="store_true",
                   help="no collocation stage for the pairs that single shooting and the continuation miss (planar "
                        "systems: faster large studies, fewer converged pairs)")
    p.add_argument("--distributed", action="store_true",
                   help="one of several processes (hosts) sharing --out, placed by jax.distributed.initialize(): "
                        "each solves its share of the chunks on its own devices, the last to finish merges")
    p.add_argument("--coordinator", default=None, help="with --distributed: HOST:PORT of process 0 (else detected)")
    p.add_argument("--num-processes", type=int, default=None,
                   help="processes sharing --out (with --distributed: else detected; without: no coordinator)")
    p.add_argument("--process-id", type=int, default=None, help="this process's index, 0 .. num-processes - 1")
    p.set_defaults(func=cmd_study)

    p = sub.add_parser("plot", help="paper-style figures of one pair", parents=[verbose])
    _common(p)
    p.add_argument("--out", required=True)
    p.add_argument("--steps", type=int, default=None, help="RK4 steps (default 200 planar, 400 spatial)")
    p.set_defaults(func=cmd_plot)

    p = sub.add_parser("check-mjx", help="replay the paper case in MuJoCo MJX and in ffjax, compare")
    p.add_argument("--system", required=True, help="preset name: planar2 or lemur4")
    p.add_argument("--start", type=float, nargs="+", default=None, help="end-effector start (default: paper case)")
    p.add_argument("--goal", type=float, nargs="+", default=None, help="end-effector goal (default: paper case)")
    p.add_argument("--time", type=float, default=None, help="time of motion T (s; default: paper case)")
    p.add_argument("--knots", type=int, default=80, help="uniform torque knots (piecewise linear torque)")
    p.add_argument("--substeps", type=int, default=50, help="RK4 steps per knot interval")
    p.add_argument("--optimal", action="store_true", help="also replay the optimal trajectory (runs the solver)")
    p.add_argument("--convergence", action="store_true", help="add the error-vs-timestep table")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_check_mjx)

    p = sub.add_parser("export-mjcf", help="print the MJCF model of a preset")
    p.add_argument("--system", required=True, help="preset name: planar2 or lemur4")
    p.add_argument("--timestep", type=float, default=1e-3)
    p.add_argument("--actuator", choices=["motor", "rate"], default="motor",
                   help="motor: ctrl is the joint torque; rate: ctrl is its rate, the torque is act")
    p.set_defaults(func=cmd_export_mjcf)

    args = parser.parse_args(argv)
    if getattr(args, "verbose", False):
        log_stages()
    _enable_x64()
    try:
        return args.func(args)
    except (ValueError, NotImplementedError) as err:
        print(f"ffjax: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
