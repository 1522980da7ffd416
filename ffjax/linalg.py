"""Unrolled dense factorizations for the tiny matrices of the hot loop.

``jnp.linalg.solve`` on batches of 5x5 or 10x10 matrices dispatches to LAPACK-style
kernels with per-matrix overhead that dominates on CPU under ``vmap``.  These loops are
unrolled at trace time (the size is static) into scalar arithmetic that XLA fuses and
vectorizes over the batch.  Differentiable by ordinary autodiff.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

Array = jax.Array


def cholesky_solve(a: Array, b: Array) -> Array:
    """Solve ``a x = b`` for a symmetric positive-definite ``a`` (m, m); ``b`` (m,) or (m, k)."""
    m = a.shape[0]
    low = [[None] * m for _ in range(m)]
    for j in range(m):
        s = a[j, j] - sum(low[j][k] * low[j][k] for k in range(j))
        d = jnp.sqrt(s)
        low[j][j] = d
        for i in range(j + 1, m):
            low[i][j] = (a[i, j] - sum(low[i][k] * low[j][k] for k in range(j))) / d
    y = []
    for i in range(m):
        y.append((b[i] - sum(low[i][k] * y[k] for k in range(i))) / low[i][i])
    x = [None] * m
    for i in reversed(range(m)):
        x[i] = (y[i] - sum(low[k][i] * x[k] for k in range(i + 1, m))) / low[i][i]
    return jnp.stack(x)


# Tiny products as broadcast-multiply-and-sum.  XLA fuses these into loops; the
# equivalent dot_generals, once vmapped over the tangents of a Jacobian, become batched
# matmuls with per-batch kernel overhead that measured 10-20x slower on CPU.


def mm(a: Array, b: Array) -> Array:
    """``a @ b`` for (..., m, k) x (..., k, p)."""
    return jnp.sum(a[..., :, :, None] * b[..., None, :, :], axis=-2)


def mv(a: Array, v: Array) -> Array:
    """``a @ v`` for (..., m, k) x (..., k)."""
    return jnp.sum(a * v[..., None, :], axis=-1)


def tmv(a: Array, v: Array) -> Array:
    """``a.T @ v`` for (..., k, m) x (..., k)."""
    return jnp.sum(a * v[..., :, None], axis=-2)


def tmm(a: Array, b: Array) -> Array:
    """``a.T @ b`` for (..., k, m) x (..., k, p)."""
    return jnp.sum(a[..., :, :, None] * b[..., :, None, :], axis=-3)


def solve(a: Array, b: Array) -> Array:
    """Solve ``a x = b`` for a general square ``a`` (m, m); ``b`` (m,) or (m, k).

    Gaussian elimination with partial pivoting, unrolled at trace time: the pivot search
    is a sequence of compare-and-select swaps, so the whole solve is plain elementwise
    arithmetic (scalarizable, differentiable by ordinary autodiff)."""
    m = a.shape[0]
    vec = b.ndim == 1
    bb = b[:, None] if vec else b
    k_rhs = bb.shape[1]
    rows = [[a[i, j] for j in range(m)] + [bb[i, j] for j in range(k_rhs)] for i in range(m)]
    width = m + k_rhs
    for k in range(m):
        for i in range(k + 1, m):
            swap = jnp.abs(rows[i][k]) > jnp.abs(rows[k][k])
            for j in range(k, width):
                rk, ri = rows[k][j], rows[i][j]
                rows[k][j], rows[i][j] = jnp.where(swap, ri, rk), jnp.where(swap, rk, ri)
        for i in range(k + 1, m):
            f = rows[i][k] / rows[k][k]
            for j in range(k + 1, width):
                rows[i][j] = rows[i][j] - f * rows[k][j]
    x = [[None] * k_rhs for _ in range(m)]
    for i in reversed(range(m)):
        for c in range(k_rhs):
            s = rows[i][m + c] - sum(rows[i][j] * x[j][c] for j in range(i + 1, m))
            x[i][c] = s / rows[i][i]
    out = jnp.stack([jnp.stack(r) for r in x])
    return out[:, 0] if vec else out


def lstsq_tall(a: Array, b: Array) -> Array:
    """``jnp.linalg.lstsq(a, b)[0]`` for a tall ``a`` (m, n) with few columns, ``b`` (m,):
    the minimum-norm least-squares solution, singular values below ``eps * m`` times the
    largest cut off (``jnp``'s default ``rcond`` for m >= n), without an SVD of ``a``.

    A thin QR by classical Gram-Schmidt with one reorthogonalization (elementwise sums over
    the m rows; a column left with almost nothing of its own after the projections gets a
    zero in Q), then ``lstsq`` of the n x n ``R`` with the same cut-off: ``R`` has ``a``'s
    singular values.  ``jnp.linalg.lstsq`` on a GPU runs an SVD that allocates the full
    m x m U for n <= 32 (jax's Jacobi path, which has no economy mode there): for the
    linear-adjoint guess of a planar2 pair (m = 606, n = 4) 2.9 MB per pair: at 20,000 pairs
    the straight line and guess peaked at 61.7 GB in 8.17 s on one H200, with this 10.3 GB
    in 0.217 s (``benchmarks/prepare_bench.py``)."""
    m, n = a.shape
    cut = jnp.finfo(a.dtype).eps * max(m, n)
    scale = jnp.max(jnp.sqrt(jnp.sum(a * a, axis=0)))
    qs, r = [], jnp.zeros((n, n), a.dtype)
    for j in range(n):
        v, coef = a[:, j], jnp.zeros(n, a.dtype)
        for _ in range(2 if j else 0):  # classical Gram-Schmidt, twice
            q = jnp.stack(qs, axis=1)
            c = jnp.sum(q * v[:, None], axis=0)
            v = v - jnp.sum(q * c[None, :], axis=1)
            coef = coef.at[:j].add(c)
        norm = jnp.sqrt(jnp.sum(v * v))
        own = norm > cut * scale
        qs.append(jnp.where(own, v / jnp.where(own, norm, 1.0), 0.0))
        r = r.at[:, j].set(coef.at[j].set(jnp.where(own, norm, 0.0)))
    q = jnp.stack(qs, axis=1)
    return jnp.linalg.lstsq(r, jnp.sum(q * b[:, None], axis=0), rcond=cut)[0]
