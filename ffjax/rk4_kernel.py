"""RK4 of many lanes in one Pallas kernel: each lane's whole integration in registers.

Under ``vmap`` the scalarized right-hand side (:mod:`ffjax.scalarize`) becomes a program of
elementwise operations on lane vectors, which XLA on a GPU splits into many kernels: every
evaluation writes and reads its intermediates through the device's memory, and every RK4
stage of every step is a round of launches (planar2 on an H200, 2026-12-13: 2.8 ns per
lane and evaluation at 131,072 lanes, 39 ns at 1,024, ``benchmarks/rhs_bench.py``).  Here
one kernel program integrates a block of lanes from ``t0`` to ``t1`` (all steps, all
stages) with the state in registers, reading the start once and writing the end once.

The arithmetic is the same as :func:`ffjax.integrate.rk4`'s (the same scalar program,
stage inputs ``y + (c h) k``, weights ``1/6, 2/6, 2/6, 1/6``), so the two agree to
rounding.  :func:`rk4_final` is a function of one lane; its ``vmap`` (any depth) runs the
kernel over all lanes at once (``jax.custom_batching.custom_vmap``).  It has no
derivative rules: it serves the root finders' residuals and difference Jacobians, not
forward-mode autodiff.
"""

from __future__ import annotations

import functools
from typing import Callable

import jax
import jax.numpy as jnp
from jax import lax

from ffjax import scalarize
from ffjax.constant import Constant

Array = jax.Array

# Lanes per kernel program.  Each program's lanes are the vector width of its operations.
BLOCK = 128
# Warps per program (32 lanes each): one lane per thread.
NUM_WARPS = BLOCK // 32


@functools.lru_cache(maxsize=32)
def lane_program(fun: Callable, value: Constant, n: int, dtype: str) -> Callable | None:
    """``(t, y_0, ..., y_{n-1}) -> (f_0, ..., f_{n-1})`` on scalars: ``fun(value, t, y)``'s
    scalar program (:func:`ffjax.scalarize.elements`), or None where ``fun`` does not
    scalarize."""
    return scalarize.elements(functools.partial(fun, value.value), jax.ShapeDtypeStruct((), dtype),
                              jax.ShapeDtypeStruct((n,), dtype))


def _kernel(y_ref, t_ref, out_ref, *, program: Callable, n: int, steps: int):
    """One block of lanes: ``steps`` RK4 steps from ``t_ref[0]`` to ``t_ref[1]``."""
    ys = tuple(y_ref[i, :] for i in range(n))
    t0, t1 = t_ref[0, :], t_ref[1, :]
    h = (t1 - t0) / steps
    rhs = jax.vmap(program)

    def step(k, y):
        t = t0 + k.astype(h.dtype) * h

        def stage(s, carry):
            k_prev, acc = carry
            # c = 0, 1/2, 1/2, 1 and b = 1/6, 2/6, 2/6, 1/6 from integer arithmetic (exact; a
            # select on scalars does not lower to Triton)
            node = lax.div(s + 1, 2).astype(h.dtype) * 0.5
            weight = (1 + lax.min(lax.rem(s, 3), 1)).astype(h.dtype) / 6.0
            ch = node * h
            k_new = rhs(t + node * h, *[ch * kp + yi for kp, yi in zip(k_prev, y)])
            return tuple(k_new), tuple(weight * kn + a for kn, a in zip(k_new, acc))

        zero = tuple(jnp.zeros_like(yi) for yi in y)
        _, acc = lax.fori_loop(0, 4, stage, (zero, zero))
        return tuple(h * a + yi for a, yi in zip(acc, y))

    ys = lax.fori_loop(0, steps, step, ys)
    for i in range(n):
        out_ref[i, :] = ys[i]


def integrate_lanes(program: Callable, y0: Array, t0: Array, t1: Array, steps: int, interpret: bool = False) -> Array:
    """``y(t1)`` of every lane (rows of ``y0``, shape ``(lanes, n)``; ``t0``, ``t1`` of shape
    ``(lanes,)``) by one kernel over blocks of :data:`BLOCK` lanes (the last padded)."""
    from jax.experimental import pallas as pl  # here: ffjax imports without Pallas
    from jax.experimental.pallas import triton as pl_triton

    lanes, n = y0.shape
    if lanes == 0:
        return y0
    width = -(-lanes // BLOCK) * BLOCK
    pad = width - lanes
    ys = jnp.pad(y0.T, ((0, 0), (0, pad)), mode="edge")
    ts = jnp.pad(jnp.stack([t0, t1]), ((0, 0), (0, pad)), mode="edge")
    out = pl.pallas_call(
        functools.partial(_kernel, program=program, n=n, steps=steps),
        out_shape=jax.ShapeDtypeStruct((n, width), y0.dtype),
        grid=(width // BLOCK,),
        in_specs=[pl.BlockSpec((n, BLOCK), lambda i: (0, i)), pl.BlockSpec((2, BLOCK), lambda i: (0, i))],
        out_specs=pl.BlockSpec((n, BLOCK), lambda i: (0, i)),
        interpret=interpret,
        compiler_params=None if interpret else pl_triton.CompilerParams(num_warps=NUM_WARPS),
        name="ffjax_rk4",
    )(ys, ts)
    return out[:, :lanes].T


def _batched(axis_size: int, in_batched, *args) -> list:
    """A vmap rule's arguments, each with the new leading axis (broadcast where it had none)."""
    return [x if b else jnp.broadcast_to(x, (axis_size,) + x.shape) for x, b in zip(args, in_batched)]


@functools.lru_cache(maxsize=32)
def _lanes_function(program: Callable, steps: int, interpret: bool) -> Callable:
    """``(y0 (L, n), t0 (L,), t1 (L,)) -> y(t1) (L, n)``, whose ``vmap`` folds the new axis
    into the lanes."""

    @jax.custom_batching.custom_vmap
    def lanes(y0, t0, t1):
        return integrate_lanes(program, y0, t0, t1, steps, interpret)

    @lanes.def_vmap
    def _(axis_size, in_batched, y0, t0, t1):
        y0, t0, t1 = _batched(axis_size, in_batched, y0, t0, t1)
        inner = y0.shape[1]
        out = lanes(y0.reshape((axis_size * inner,) + y0.shape[2:]), t0.reshape(-1), t1.reshape(-1))
        return out.reshape((axis_size, inner) + out.shape[1:]), True

    return lanes


@functools.lru_cache(maxsize=32)
def _one_lane_function(program: Callable, steps: int, interpret: bool) -> Callable:
    lanes = _lanes_function(program, steps, interpret)

    @jax.custom_batching.custom_vmap
    def one(y0, t0, t1):
        return lanes(y0[None], t0[None], t1[None])[0]

    @one.def_vmap
    def _(axis_size, in_batched, y0, t0, t1):
        y0, t0, t1 = _batched(axis_size, in_batched, y0, t0, t1)
        return lanes(y0, t0, t1), True

    return one


def rk4_final(program: Callable, y0: Array, t0, t1, steps: int, interpret: bool = False) -> Array:
    """``y(t1)`` of one lane from ``y(t0) = y0`` in ``steps`` RK4 steps of the scalar
    program ``program`` (:func:`lane_program`); ``vmap`` of it runs all lanes in one kernel."""
    dtype = y0.dtype
    t0 = jnp.asarray(t0, dtype)
    t1 = jnp.asarray(t1, dtype)
    return _one_lane_function(program, steps, interpret)(y0, t0, t1)
