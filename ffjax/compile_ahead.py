"""Jitted programs compiled in background threads before their first call.

A batch's first solve compiles its stages' programs one after another, each when the
pipeline reaches it (one H100, 20,000 planar2 pairs: 82 s of compile events in a first call
of 130 s; its compiled call 47.5 s).  The shapes of the later programs' inputs are known
as soon as the first program is traced, so :func:`submit` hands a later program to a
worker thread, which traces, lowers and compiles it (``jax.jit(...).lower(...).compile()``)
while the main thread compiles and runs the earlier stages: XLA's compilation releases
the GIL, so programs compile side by side and beside the device's work.  jax keeps what the
worker compiled in its own caches (the lowering and the executable): the program's call
later compiles nothing.  A function wrapped by :func:`ahead` waits, when called, for a
pending compilation of the same arguments' shapes, so that the call does not compile the
same program a second time.

Only the time of the first call changes: a compilation that fails in the worker is logged
and the call compiles as it would have; a worker that lowered other arguments than the
call's (another shape, another thread-local jax setting, which is part of jax's cache key)
has compiled a program nobody calls, and the call compiles its own.  A program submitted for
a stage the batch turns out not to need (no lane left for the continuation) goes on
compiling after the solve returns, for the next batch of the same shapes; the interpreter
waits for it at exit.
"""

from __future__ import annotations

import concurrent.futures
import functools
import logging
import os
import threading

import jax
import jax.numpy as jnp
import numpy as np

_LOG = logging.getLogger("ffjax")
_LOCK = threading.Lock()
_PENDING: dict = {}  # signature -> Future (kept when done: a program is submitted once per process)
_POOL: list = []


def _pool() -> concurrent.futures.ThreadPoolExecutor:
    with _LOCK:
        if not _POOL:
            # One worker per program the pipeline submits at once (four), at most one per core.
            _POOL.append(concurrent.futures.ThreadPoolExecutor(max_workers=min(4, os.cpu_count() or 1),
                                                               thread_name_prefix="ffjax-compile"))
        return _POOL[0]


def _shape_of(leaf):
    if isinstance(leaf, (np.ndarray, jax.Array, jax.ShapeDtypeStruct)):
        return ("array", tuple(leaf.shape), str(leaf.dtype), bool(getattr(leaf, "weak_type", False)))
    return ("static", leaf)


def _signature(jitted, args, kwargs) -> tuple:
    leaves, tree = jax.tree.flatten((args, dict(sorted(kwargs.items()))))
    return (jitted, tree, tuple(_shape_of(leaf) for leaf in leaves))


def _avals(args):
    return jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype) if isinstance(a, (np.ndarray, jax.Array)) else a,
                        args)


class Ahead:
    """A jitted function whose calls wait for a pending background compilation of their
    arguments' shapes (:func:`submit`); ``lower`` as the jitted function's."""

    def __init__(self, jitted):
        self.jitted = jitted
        functools.update_wrapper(self, jitted)

    def __call__(self, *args, **kwargs):
        wait(self, *args, **kwargs)
        return self.jitted(*args, **kwargs)

    def lower(self, *args, **kwargs):
        return self.jitted.lower(*args, **kwargs)


def ahead(jitted) -> Ahead:
    """``jitted`` (a ``jax.jit`` function) made able to be compiled ahead by :func:`submit`."""
    return Ahead(jitted)


def _compile(jitted, args, kwargs, precision) -> None:
    if jnp.result_type(float) != precision:  # another x64 setting in this thread: nothing to share
        return
    try:
        jitted.lower(*args, **kwargs).compile()
    except Exception:  # the call will compile (and raise) in its own thread
        _LOG.warning("compiling %s ahead failed; it compiles when called", getattr(jitted, "__name__", jitted),
                     exc_info=True)


def submit(fn: Ahead, *args, **kwargs) -> None:
    """Compile ``fn`` for arguments shaped like ``args`` and ``kwargs`` (arrays or
    ``jax.ShapeDtypeStruct``, the non-array arguments as the call will pass them, in the
    same places) in a worker thread, unless it was submitted before.  Returns at once."""
    key = _signature(fn.jitted, args, kwargs)
    pool = _pool()
    with _LOCK:
        if key not in _PENDING:
            _PENDING[key] = pool.submit(_compile, fn.jitted, _avals(args), _avals(kwargs), jnp.result_type(float))


def wait(fn: Ahead, *args, **kwargs) -> None:
    """Block until a submitted compilation of ``fn`` for arguments shaped like these has
    finished (at once where none was submitted)."""
    with _LOCK:
        future = _PENDING.get(_signature(fn.jitted, args, kwargs))
    if future is not None:
        future.result()


def compiling(fn: Ahead, *args, **kwargs) -> bool:
    """Whether a submitted compilation of ``fn`` for arguments shaped like these is still
    running (a call now would wait for it)."""
    with _LOCK:
        future = _PENDING.get(_signature(fn.jitted, args, kwargs))
    return future is not None and not future.done()


def pending() -> int:
    """The submitted compilations not finished yet."""
    with _LOCK:
        return sum(1 for f in _PENDING.values() if not f.done())
