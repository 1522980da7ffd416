"""Refilled slots (``ffjax.slots``): every job gets the trials it would get alone, a lane's
follow-up jobs run in order, and the calls keep one width.  A host-side model of a root
finder (no jax) stands in for the compiled program; ``tests/test_solver.py`` checks the
real one against a solve without slots."""

import numpy as np

from ffjax.slots import Tail, run_in_slots

WIDTH = 3


def _model(calls):
    """A root find that needs ``z0[0]`` trials (NaN: ends at its first) and returns
    ``z0 + goal * trials``; ``calls`` records the widths, the fresh flags and the NaN
    guesses of idle slots."""

    def advance(xs, goals, z0, fresh, state, stop_at, ds):
        calls.append(dict(width=xs.shape[0], fresh=fresh.copy(), idle_nan=np.isnan(z0[:, 0]) & fresh, xs=xs[:, 0].copy()))
        need = np.where(fresh, z0[:, 0], state["need"])
        need = np.where(np.isnan(need), 1, need).astype(int)
        it = np.minimum(stop_at, need)  # the driver's stop_at: the trials so far + its trials per call
        base = np.where(fresh[:, None], z0, state["base"])
        finished = it >= need
        z = base + goals * it[:, None]
        state = dict(it=it, need=need, base=base)
        return state, finished, z, np.zeros(len(it)), np.zeros(len(it), int), it - 1

    return advance


def test_every_job_gets_its_own_trials_and_follow_ups_run_in_order():
    calls = []
    needs = [5, 1, 2, 7, 3, 2]
    x0 = np.zeros((len(needs), 1))
    jobs = [(i, np.array([1.0 + i, 0.0]), np.array([float(n), 10.0 * i])) for i, n in enumerate(needs)]
    seen = []

    def follow(lane, z, residual, result, iterations):
        seen.append((lane, z.copy(), iterations))
        if lane == 1 and len([s for s in seen if s[0] == 1]) < 3:  # lane 1: three stages
            return np.array([100.0, 0.0]), np.array([4.0, z[1]])
        return None

    state = dict(it=0, need=0, base=np.zeros(2))
    run_in_slots(_model(calls), state, WIDTH, jobs, x0, None, 2, follow)
    by_lane = {}
    for lane, z, its in seen:
        by_lane.setdefault(lane, []).append((z, its))
    # Each job alone: its trials are its need, its z = z0 + goal * need.
    for i, n in enumerate(needs):
        z, its = by_lane[i][0]
        assert its == n - 1
        np.testing.assert_array_equal(z, jobs[i][2] + jobs[i][1] * n)
    stages = by_lane[1]
    assert [its for _, its in stages] == [0, 3, 3]  # its first job, then two follow-ups of 4 trials
    assert stages[2][0][1] == stages[1][0][1] == stages[0][0][1]  # each started from the last one's z
    assert {c["width"] for c in calls} == {WIDTH}
    assert calls[0]["fresh"].all()
    # Every call but the first refilled only slots that had finished, and an idle slot
    # started from NaN; 6 jobs + 2 follow-ups of 2-8 trials in 3 slots, 2 trials a call.
    assert sum(int(c["fresh"].sum()) for c in calls) >= len(jobs) + 2
    assert len(calls) < sum(-(-n // 2) for n in needs) + 4


def test_no_jobs_no_call():
    calls = []
    run_in_slots(_model(calls), dict(it=0, need=0, base=np.zeros(2)), WIDTH, [], np.zeros((0, 1)), None, 2)
    assert calls == []


def test_last_lanes_move_to_narrower_calls_with_their_own_trials():
    """With a ``Tail`` of 2 slots in order [1, 0], a run of 5 slots goes on in calls of 2
    once its lanes fit (and only when ready): every job ends as in the run without it, the
    narrow calls are the last, the lanes keep their inputs in the order's slots, and an
    idle narrow slot starts from NaN."""
    needs = [9, 1, 2, 11, 3, 2, 6]
    x0 = np.arange(len(needs), dtype=float)[:, None]
    jobs = [(i, np.array([1.0 + i, 0.5]), np.array([float(n), 10.0 * i])) for i, n in enumerate(needs)]
    state = dict(it=0, need=0, base=np.zeros(2))
    results = {}
    for name, tail in (("plain", None), ("tail", Tail(2, np.array([1, 0]))), ("not ready", Tail(2, np.array([1, 0]), lambda: False)),
                       ("idle", Tail(4, np.array([3, 2, 1, 0])))):
        calls, seen = [], {}
        run_in_slots(_model(calls), state, 5, jobs, x0, None, 2,
                     lambda lane, z, r, c, its, seen=seen: seen.__setitem__(lane, (z.copy(), its)), tail)
        results[name] = (calls, seen)
    for name in ("tail", "not ready", "idle"):
        for i in range(len(needs)):
            np.testing.assert_array_equal(results[name][1][i][0], results["plain"][1][i][0])
            assert results[name][1][i][1] == results["plain"][1][i][1] == needs[i] - 1
    widths = [c["width"] for c in results["tail"][0]]
    assert set(widths) == {5, 2} and widths == sorted(widths, reverse=True), widths
    assert {c["width"] for c in results["not ready"][0]} == {5}
    narrow = [c for c in results["tail"][0] if c["width"] == 2]
    assert len(narrow) >= 2 and len(results["tail"][0]) == len(results["plain"][0])
    # The two longest jobs (needs 9 and 11) are the last running: lane 0 (the first kept)
    # goes to slot 1, lane 3 to slot 0, each with its own inputs, neither restarted.
    assert narrow[0]["xs"].tolist() == [3.0, 0.0] and not narrow[0]["fresh"].any()
    # In 4 narrow slots (order 3, 2, 1, 0) the three lanes left, in their old slots' order
    # (lanes 0, 6, 3), fill slots 3, 2, 1; slot 0 idles, fresh from NaN (with lane 0's x0).
    first = next(c for c in results["idle"][0] if c["width"] == 4)
    assert first["xs"].tolist() == [0.0, 3.0, 6.0, 0.0]
    assert first["idle_nan"].tolist() == [True, False, False, False]
