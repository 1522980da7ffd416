"""Root finds of many lanes in a fixed number of vmapped slots, refilled as lanes finish.

Under ``jax.vmap`` a ``while_loop`` runs every lane until the slowest one stops: in a call
of lanes that take 2-30 Levenberg-Marquardt trials each, every lane costs the slowest's
(planar2: the fast path's median lane takes 5 trials, its cap is 30; the continuation
shoots a lane in up to four stages, each stage a barrier for all its lanes).

Here a jitted program advances ``width`` slots by at most ``trials`` trials each
(:func:`ffjax.shooting.levenberg_marquardt_trials`: the same trials as one uninterrupted
solve, in pieces); between calls the host takes the finished slots' results and gives
those slots the next jobs of a queue.  A job is one root find (a lane, its goal and guess);
``follow`` may queue another job for the same lane from its result (the continuation's
next stage), so lanes run through their stages without waiting for each other.  Every
lane's trials are those of its own root find alone, whatever shares its call: on a CPU the
results equal a solve without slots to the bit (``tests/test_solver.py``).  One
compilation per width and root finder.

A run's last lanes (``tail``): once its running and queued lanes fit in a narrower width,
the run goes on in calls of that width, its lanes moved into slots of the narrower arrays
(host arrays: a copy; dealt out over the devices), so that its last calls stop paying for
idle slots.
Every lane still makes the same trials, so its result is the same to rounding (another
width of a vmapped program may round its last bits otherwise).  On one H200, of a
20,000-pair chunk's 134 compiled calls of 5,000 slots, 58 ran with fewer than 1,250 lanes
(most of the continuation's 72), and a call's time hardly depends on its running lanes
(the fast path's 90 ms, the continuation's 77 ms, the neighbour rounds' 85-110 ms; 2026-12-24,
``benchmarks/neighbour_trials_bench.py --n 20000 --slots``).
"""

from __future__ import annotations

import collections
import dataclasses
from typing import Callable

import jax
import numpy as np

# A job: (lane, goal, z0); ``follow(lane, z, residual, result, iterations)`` returns the
# lane's next (goal, z0) or None.
Job = tuple[int, np.ndarray, np.ndarray]


@dataclasses.dataclass(frozen=True)
class Tail:
    """The narrower calls of a run's last lanes: ``width`` slots, its lanes moved to the
    slots ``order[:k]`` (:func:`ffjax.devices.spread`, each device its share), once
    ``ready()`` (its program compiled, or not being compiled ahead: no wait)."""

    width: int
    order: np.ndarray
    ready: Callable[[], bool] = lambda: True


def run_in_slots(advance: Callable, state: dict, width: int, jobs: list[Job], x0: np.ndarray,
                 durations: np.ndarray | None, trials: int, follow: Callable | None = None,
                 tail: Tail | None = None) -> None:
    """Run ``jobs`` through ``width`` slots of ``advance``.

    ``advance(x0, goals, z0, fresh, state, stop_at, durations) -> (state, finished, z,
    residual, result, iterations)`` is the jitted program over ``width`` lanes (host arrays
    in and out); ``fresh`` lanes start a new root find from ``z0``, the others go
    on from ``state``; ``stop_at`` is each lane's total trial count to stop at.  ``state``:
    the root finder's state of one lane (any values; its shapes and dtypes).  ``x0`` and
    ``durations`` are per lane of the caller (indexed by a job's lane).  Every finished job
    calls ``follow(lane, z, residual, result, iterations)``, which may return the lane's
    next ``(goal, z0)``.  Idle slots start from NaN (their root find ends at its first
    trial) and copy the first job's other inputs.  ``tail``: narrower calls once the run's
    lanes fit in ``tail.width`` (:class:`Tail`)."""
    if not jobs:
        return
    queue = collections.deque(jobs)
    lane0, goal0, z00 = jobs[0]
    slot_lane = np.full(width, -1)
    xs, goals, z0, fresh, state, it, ds = idle_slots(state, width, x0[lane0], goal0, z00,
                                                     None if durations is None else durations[lane0])
    while True:
        for slot in np.flatnonzero(slot_lane < 0):
            if not queue:
                break
            lane, goal, guess = queue.popleft()
            slot_lane[slot] = lane
            goals[slot], z0[slot], xs[slot] = goal, guess, x0[lane]
            if ds is not None:
                ds[slot] = durations[lane]
            fresh[slot], it[slot] = True, 0
        if np.all(slot_lane < 0):
            return
        if tail is not None and tail.width < width and not queue and np.sum(slot_lane >= 0) <= tail.width and tail.ready():
            width, slot_lane, (xs, goals, z0, fresh, state, it, ds) = _narrow(tail, slot_lane, (xs, goals, z0, fresh, state, it, ds))
        stop_at = it + trials
        state, finished, z, residual, result, iterations = advance(xs, goals, z0, fresh, state, stop_at, ds)
        finished, it = np.asarray(finished), np.array(state["it"])
        fresh[:] = False
        ended = np.flatnonzero(finished & (slot_lane >= 0))
        if ended.size:
            z, residual, result, iterations = (np.asarray(a) for a in (z, residual, result, iterations))
        for slot in ended:
            lane = int(slot_lane[slot])
            slot_lane[slot] = -1
            nxt = None if follow is None else follow(lane, z[slot], residual[slot], int(result[slot]), int(iterations[slot]))
            if nxt is not None:
                queue.appendleft((lane, nxt[0], nxt[1]))


def _narrow(tail: Tail, slot_lane: np.ndarray, arrays: tuple) -> tuple:
    """The running slots of ``arrays`` (``(xs, goals, z0, fresh, state, it, durations)``,
    host arrays) moved to the slots ``tail.order[:k]`` of ``tail.width``; the other new
    slots idle (NaN guess, fresh, as :func:`idle_slots` makes them).  Returns ``(width,
    slot_lane, arrays)``."""
    keep = np.flatnonzero(slot_lane >= 0)
    to = np.asarray(tail.order)[: keep.size]
    first = keep[0]

    def move(a):
        if a is None:
            return None
        out = np.repeat(a[first:first + 1], tail.width, axis=0)
        out[to] = a[keep]
        return out

    xs, goals, z0, fresh, state, it, ds = arrays
    new = [move(a) for a in (xs, goals, z0, fresh, it, ds)]
    idle = np.ones(tail.width, bool)
    idle[to] = False
    new[2][idle], new[3][idle], new[4][idle] = np.nan, True, 0
    lanes = np.full(tail.width, -1)
    lanes[to] = slot_lane[keep]
    xs, goals, z0, fresh, it, ds = new
    return tail.width, lanes, (xs, goals, z0, fresh, jax.tree.map(move, state), it, ds)


def idle_slots(state: dict, width: int, x0: np.ndarray, goal: np.ndarray, z: np.ndarray, duration) -> tuple:
    """The host arrays of ``width`` idle slots as :func:`run_in_slots` starts them: ``(xs,
    goals, z0, fresh, state, it, durations)``, ``x0``, ``goal`` and ``duration`` (or
    ``None``) of one lane in every slot, NaN guesses of ``z``'s shape, every slot fresh at
    trial 0; ``advance`` is called with ``stop_at = it + trials``.  Their shapes and dtypes
    are those of every call (:mod:`ffjax.compile_ahead` compiles ``advance`` for them)."""
    xs = np.repeat(np.asarray(x0)[None], width, axis=0)
    goals = np.repeat(np.asarray(goal)[None], width, axis=0)
    z0 = np.full((width,) + np.shape(z), np.nan)
    fresh = np.ones(width, bool)
    state = jax.tree.map(lambda a: np.zeros((width,) + np.shape(a), np.asarray(a).dtype), state)
    it = np.zeros(width, np.int64)
    ds = None if duration is None else np.full(width, duration, dtype=np.float64)
    return xs, goals, z0, fresh, state, it, ds
