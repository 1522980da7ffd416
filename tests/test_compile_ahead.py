"""Programs compiled in background threads (``ffjax.compile_ahead``): the calls find them
compiled and compile nothing again, and the solve's results are those of the same programs."""

import collections
import dataclasses
import threading

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ffjax import compile_ahead
from ffjax import solution as fs
from ffjax.system import planar2

BACKEND = "/jax/core/compile/backend_compile_duration"
PIPELINE = ("jit(_prepare)", "jit(_shoot)", "jit(_advance)", "jit(_finalize)")


class _Compiles:
    """The backend compilations during the block, as (thread name, program name)."""

    def __enter__(self):
        self.events = []
        self._listen = lambda event, duration, **k: self.events.append(
            (threading.current_thread().name, k.get("fun_name"))) if event == BACKEND else None
        jax.monitoring.register_event_duration_secs_listener(self._listen)
        return self

    def __exit__(self, *exc):
        jax.monitoring.unregister_event_duration_listener(self._listen)

    def by_thread(self, main: bool, names=None) -> collections.Counter:
        return collections.Counter(name for thread, name in self.events
                                   if (thread == "MainThread") == main and (names is None or name in names))


def test_a_submitted_program_compiles_once_in_a_worker():
    @compile_ahead.ahead
    @jax.jit
    def polynomial(x, y):
        return jnp.sum(x ** 3 - 2.0 * x * y[:, None])

    x, y = np.linspace(0.0, 1.0, 12).reshape(4, 3), np.arange(4.0)
    with _Compiles() as seen:
        compile_ahead.submit(polynomial, x, y)
        compile_ahead.submit(polynomial, jax.ShapeDtypeStruct(x.shape, x.dtype), y)  # the same signature: not again
        value = polynomial(jnp.asarray(x), jnp.asarray(y))  # waits for the worker
        again = polynomial(x[:2], y[:2])  # another shape: compiles here
    assert float(value) == pytest.approx(float(np.sum(x ** 3 - 2.0 * x * y[:, None])), rel=1e-14)
    assert float(again) == pytest.approx(float(np.sum(x[:2] ** 3 - 2.0 * x[:2] * y[:2, None])), rel=1e-14)
    assert seen.by_thread(main=False) == {"jit(polynomial)": 1}
    assert seen.by_thread(main=True)["jit(polynomial)"] == 1
    assert compile_ahead.pending() == 0


SYSTEM = planar2()
# Two regular pairs and a singular straight line (the continuation and the neighbour rounds run).
STARTS = np.array([[0.5, 0.3], [0.5, 0.3], [0.9, 0.25]])
GOALS = np.array([[0.8, 0.6], [0.9, 0.7], [0.75, 0.45]])
# A configuration of its own (reference_steps), so that no other test has compiled its
# programs in this process; refilled slots of 2 lanes, as on an accelerator.
CONFIG = fs.SingleShooting(steps=100, reference_steps=40, collocation="spatial", refill=True, refill_trials=3,
                           continuation_group=2)


def test_the_later_stages_compile_in_workers_while_the_straight_line_compiles():
    with _Compiles() as seen:
        ahead = fs.solve(SYSTEM, STARTS, GOALS, 4.0, solver=dataclasses.replace(CONFIG, compile_ahead=True))
    paths = [r["path"] for r in ahead.to_dicts()]
    assert paths[0] == paths[2] == "single_shooting" and paths[1] in ("continuation", "neighbour", "none")
    # The main thread compiled the batch's straight line only; the workers the fast path's
    # and the robust root finder's slots, the continuation's straight line at its width and
    # the record, each once.
    # (Eager operations compile tiny programs of their own in the main thread.)
    assert seen.by_thread(True, PIPELINE) == {"jit(_prepare)": 1}
    assert seen.by_thread(False) == {"jit(_advance)": 2, "jit(_prepare)": 1, "jit(_finalize)": 1}
    with _Compiles() as again:
        plain = fs.solve(SYSTEM, STARTS, GOALS, 4.0, solver=dataclasses.replace(CONFIG, compile_ahead=False))
    assert not again.by_thread(True, PIPELINE) + again.by_thread(False)
    for name in ("path", "iterations", "residual", "cost_optimal", "unknowns", "converged"):
        np.testing.assert_array_equal(np.asarray(getattr(ahead, name)), np.asarray(getattr(plain, name)))
    with pytest.raises(ValueError, match="compile_ahead must be True, False or 'auto'"):
        fs.SingleShooting(compile_ahead="yes")
