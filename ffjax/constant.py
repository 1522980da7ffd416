"""Compile-time constants: a pytree of arrays, hashable by value.

The hot loop of ffjax folds the physical parameters of the system into the compiled
program (:mod:`ffjax.scalarize`): zero inertia products, unit axes and the planar
embedding then cost nothing.  A :class:`Constant` carries such a pytree as a static
argument of ``jax.jit``: equal values hit the compile cache, a changed mass compiles anew.
(A batch of *different* systems is solved with the parameters as traced leaves instead.)
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np


class Constant:
    """``value`` (a pytree whose leaves become numpy arrays), hashed and compared by value."""

    __slots__ = ("value", "_key")

    def __init__(self, value: Any):
        leaves, tree = jax.tree.flatten(value)
        arrays = [np.asarray(x) for x in leaves]
        self.value = jax.tree.unflatten(tree, arrays)
        self._key = (tree, tuple((a.dtype.str, a.shape, a.tobytes()) for a in arrays))

    def __hash__(self) -> int:
        return hash(self._key)

    def __eq__(self, other) -> bool:
        return isinstance(other, Constant) and self._key == other._key

    def __repr__(self) -> str:
        return f"Constant({type(self.value).__name__})"
