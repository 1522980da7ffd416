"""Scalarize a small-array function: the same function as a program of scalar operations.

The hot loop of ffjax (the state-costate right-hand side, eq 31) is a function of a few
dozen numbers built from 3x3 rotations, 6 x n Jacobians and their autodiff derivatives.
``jax.vmap`` of it keeps the small-matrix structure: thousands of tiny reductions,
broadcasts, pads and transposes over a leading batch axis, which XLA on CPU fuses poorly
(measured about 20 us per pair per evaluation at any batch size, memory-bound).

:func:`scalarize` traces the function to a jaxpr once and re-evaluates it element by
element: every array becomes a numpy object array of scalars, each scalar either a Python
number (folded at trace time) or a scalar JAX value.  Structural zeros and ones (skew
matrices, the planar embedding in 3-D, identity blocks, the zero padding of autodiff
transposes) disappear, and what is left is a flat program of scalar arithmetic.  Under
``vmap`` each scalar becomes a batch vector and the whole program is elementwise, which XLA
fuses into a few long vectorized loops.

The transformation is exact (the same operations on the same numbers; only ``0 * x``,
``1 * x``, ``x + 0`` and operations on constants are simplified), so results agree with
the original function to rounding.  ``0 * x`` is folded to 0 even for non-finite ``x``.

Supported: the primitives that appear in ffjax's dynamics and their derivatives
(arithmetic, trigonometric, comparisons, select, broadcasts, reshapes, slices, pads,
concatenation, stacking, reductions, ``dot_general``, nested ``jit`` and custom
derivative calls).  Anything else raises ``NotImplementedError`` naming the primitive.
"""

from __future__ import annotations

import functools
import math
import operator
import warnings
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from jax.extend.core import Literal, jaxpr_as_fun

from ffjax.constant import Constant

_Tracer = jax.core.Tracer


def _is_const(x) -> bool:
    return not isinstance(x, (_Tracer, jax.Array))


# --- scalar operations with constant folding ------------------------------------------


def _arith(lax_fun, a, b):
    """``a op b`` for scalar operands, at least one traced: the ``lax`` primitive bound
    directly where both are traced scalars of one floating dtype, or one is of the default
    float dtype and the other a Python float: the equation ``jnp``'s operator would
    record, without its jitted promotion wrapper around each of the scalar program's
    thousands of operations.  Anything else goes through the operator."""
    if _is_const(a):
        ref, other = b, a
    else:
        ref, other = a, b
    if ref.shape == () and jnp.issubdtype(ref.dtype, jnp.floating):
        if type(other) is float and ref.dtype == jnp.result_type(float):  # lax makes other that dtype
            return lax_fun(a, b)
        if not _is_const(other) and other.shape == () and other.dtype == ref.dtype:
            return lax_fun(a, b)
    return _OPERATORS[lax_fun](a, b)


_OPERATORS = {lax.add: operator.add, lax.sub: operator.sub, lax.mul: operator.mul, lax.div: operator.truediv}


def _add(a, b):
    if _is_const(a):
        if _is_const(b):
            return a + b
        if a == 0:
            return b
    elif _is_const(b) and b == 0:
        return a
    return _arith(lax.add, a, b)


def _sub(a, b):
    if _is_const(b):
        if _is_const(a):
            return a - b
        if b == 0:
            return a
    elif _is_const(a) and a == 0:
        return _neg(b)
    return _arith(lax.sub, a, b)


def _mul(a, b):
    if _is_const(a):
        if _is_const(b):
            return a * b
        if a == 0:
            return 0.0 if not isinstance(a, (bool, np.bool_)) else False
        if a == 1:
            return b
        if a == -1:
            return _neg(b)
    elif _is_const(b):
        if b == 0:
            return 0.0
        if b == 1:
            return a
        if b == -1:
            return _neg(a)
    return _arith(lax.mul, a, b)


def _div(a, b):
    if _is_const(b):
        if _is_const(a):
            return int(a / b) if isinstance(a, int) and isinstance(b, int) else a / b  # lax.div truncates
        if b == 1:
            return a
    elif _is_const(a) and a == 0:
        return 0.0
    return _arith(lax.div, a, b)


def _neg(a):
    return lax.neg(a) if not _is_const(a) and jnp.issubdtype(a.dtype, jnp.floating) else -a


def _integer_pow(a, y):
    if _is_const(a):
        return a**y
    if y == 0:
        return 1.0
    if y == 1:
        return a
    if y == 2:
        return _mul(a, a)
    return lax.integer_pow(a, y)


def _unary(np_fun, lax_fun):
    def f(a):
        return np_fun(a) if _is_const(a) else lax_fun(a)

    return f


def _compare(op, lax_fun):
    def f(a, b):
        if _is_const(a) and _is_const(b):
            return bool(op(a, b))
        return lax_fun(*_promote(a, b))

    return f


def _promote(a, b):
    ref = b if _is_const(a) else a
    a = jnp.asarray(a, ref.dtype) if _is_const(a) else a
    b = jnp.asarray(b, ref.dtype) if _is_const(b) else b
    return a, b


def _select(pred, *cases):
    if _is_const(pred):
        return cases[int(pred)]
    if len(cases) == 2 and _is_const(cases[0]) and _is_const(cases[1]) and cases[0] == cases[1]:
        return cases[0]
    ref = next((c for c in cases if not _is_const(c)), None)
    dtype = ref.dtype if ref is not None else jnp.result_type(type(cases[0]))
    return lax.select_n(pred, *[jnp.asarray(c, dtype) if _is_const(c) else c for c in cases])


def _max(a, b):
    if _is_const(a) and _is_const(b):
        return max(a, b)
    return jnp.maximum(a, b)


def _min(a, b):
    if _is_const(a) and _is_const(b):
        return min(a, b)
    return jnp.minimum(a, b)


def _atan2(a, b):
    if _is_const(a) and _is_const(b):
        return math.atan2(a, b)
    return jnp.arctan2(a, b)


def _convert(dtype):
    def f(a):
        if _is_const(a):
            return np.asarray(a).astype(dtype).item()
        return lax.convert_element_type(a, dtype) if a.dtype != dtype else a

    return f


def _and(a, b):
    if _is_const(a) and _is_const(b):
        return a & b
    return jnp.logical_and(a, b) if jnp.result_type(a) == bool else a & b


def _or(a, b):
    if _is_const(a) and _is_const(b):
        return a | b
    return jnp.logical_or(a, b) if jnp.result_type(a) == bool else a | b


def _not(a):
    if _is_const(a):
        return (not a) if isinstance(a, (bool, np.bool_)) else ~a
    return jnp.logical_not(a) if a.dtype == bool else ~a


def _elementwise(fun, *arrays):
    res = np.frompyfunc(fun, len(arrays), 1)(*arrays)
    if isinstance(res, np.ndarray):
        return res
    out = np.empty((), object)
    out[()] = res
    return out


def _fold_sum(items):
    total = 0.0
    for x in items:
        total = _add(total, x)
    return total


# --- structural primitives on object arrays -------------------------------------------


def _reduce(x, axes, combine, start):
    axes = tuple(axes)
    keep = [d for d in range(x.ndim) if d not in axes]
    xt = np.transpose(x, keep + list(axes)).reshape([x.shape[d] for d in keep] + [-1])
    out = np.empty(xt.shape[:-1], object)
    for idx in np.ndindex(out.shape):
        acc = start
        for v in xt[idx]:
            acc = combine(acc, v)
        out[idx] = acc
    return out


def _dot_general(a, b, dimension_numbers, **_):
    (lc, rc), (lb, rb) = dimension_numbers
    la = [d for d in range(a.ndim) if d not in lc and d not in lb]
    ra = [d for d in range(b.ndim) if d not in rc and d not in rb]
    at = np.transpose(a, list(lb) + la + list(lc))
    bt = np.transpose(b, list(rb) + ra + list(rc))
    nb, k = len(lb), int(np.prod([a.shape[d] for d in lc], dtype=int))
    bshape = at.shape[:nb]
    fa, fb = at.shape[nb : nb + len(la)], bt.shape[nb : nb + len(ra)]
    at = at.reshape(bshape + fa + (k,))
    bt = bt.reshape(bshape + fb + (k,))
    out = np.empty(bshape + fa + fb, object)
    for bi in np.ndindex(bshape):
        for ia in np.ndindex(fa):
            for ib in np.ndindex(fb):
                out[bi + ia + ib] = _fold_sum(_mul(at[bi + ia + (j,)], bt[bi + ib + (j,)]) for j in range(k))
    return out


def _broadcast_in_dim(x, shape, broadcast_dimensions, **_):
    expanded = [1] * len(shape)
    for src, dst in enumerate(broadcast_dimensions):
        expanded[dst] = x.shape[src]
    return np.broadcast_to(x.reshape(expanded), shape).copy()


def _pad(x, pv, padding_config):
    pv = pv.item()
    for axis, (lo, hi, interior) in enumerate(padding_config):
        lo, hi, interior = int(lo), int(hi), int(interior)
        n = x.shape[axis]
        size = n + max(n - 1, 0) * interior
        shape = list(x.shape)
        shape[axis] = size
        mid = np.full(shape, pv, dtype=object)
        idx = [slice(None)] * x.ndim
        idx[axis] = slice(0, size, interior + 1)
        mid[tuple(idx)] = x
        parts = []
        if lo > 0:
            s = list(shape)
            s[axis] = lo
            parts.append(np.full(s, pv, dtype=object))
        parts.append(mid)
        if hi > 0:
            s = list(shape)
            s[axis] = hi
            parts.append(np.full(s, pv, dtype=object))
        x = np.concatenate(parts, axis=axis)
        cut = [slice(None)] * x.ndim
        cut[axis] = slice(-lo if lo < 0 else 0, x.shape[axis] + hi if hi < 0 else None)
        x = x[tuple(cut)]
    return x


def _iota(dtype, shape, dimension, **_):
    a = np.arange(shape[dimension], dtype=dtype)
    expanded = [1] * len(shape)
    expanded[dimension] = shape[dimension]
    return _objects(np.broadcast_to(a.reshape(expanded), shape))


def _split(x, sizes, axis):
    cuts = np.cumsum([int(s) for s in sizes])[:-1]
    return list(np.split(x, cuts, axis=axis))


def _objects(a) -> np.ndarray:
    """A concrete array as an object array of Python scalars."""
    a = np.asarray(a)
    out = np.empty(a.shape, object)
    for idx in np.ndindex(a.shape):
        out[idx] = a[idx].item()
    return out


_ELEMENTWISE = {
    "add": _add,
    "add_any": _add,
    "sub": _sub,
    "mul": _mul,
    "div": _div,
    "neg": _neg,
    "max": _max,
    "min": _min,
    "atan2": _atan2,
    "and": _and,
    "or": _or,
    "not": _not,
    "sin": _unary(math.sin, lax.sin),
    "cos": _unary(math.cos, lax.cos),
    "tan": _unary(math.tan, lax.tan),
    "asin": _unary(math.asin, lax.asin),
    "acos": _unary(math.acos, lax.acos),
    "atan": _unary(math.atan, lax.atan),
    "sinh": _unary(math.sinh, lax.sinh),
    "cosh": _unary(math.cosh, lax.cosh),
    "tanh": _unary(math.tanh, lax.tanh),
    "sqrt": _unary(math.sqrt, lax.sqrt),
    "rsqrt": _unary(lambda a: 1.0 / math.sqrt(a), lax.rsqrt),
    "exp": _unary(math.exp, lax.exp),
    "log": _unary(math.log, lax.log),
    "log1p": _unary(math.log1p, lax.log1p),
    "expm1": _unary(math.expm1, lax.expm1),
    "abs": _unary(abs, lax.abs),
    "sign": _unary(lambda a: float(np.sign(a)), lax.sign),
    "square": _unary(lambda a: a * a, lambda a: _mul(a, a)),
    "eq": _compare(lambda a, b: a == b, lax.eq),
    "ne": _compare(lambda a, b: a != b, lax.ne),
    "lt": _compare(lambda a, b: a < b, lax.lt),
    "le": _compare(lambda a, b: a <= b, lax.le),
    "gt": _compare(lambda a, b: a > b, lax.gt),
    "ge": _compare(lambda a, b: a >= b, lax.ge),
    "select_n": _select,
    "copy": lambda a: a,
    "copy_p": lambda a: a,
}

_SUBJAXPR_PARAMS = ("jaxpr", "call_jaxpr", "fun_jaxpr")


def _apply(eqn, args):
    name = eqn.primitive.name
    p = eqn.params
    if name in _ELEMENTWISE:
        return _elementwise(_ELEMENTWISE[name], *args)
    if name == "integer_pow":
        return _elementwise(lambda a: _integer_pow(a, p["y"]), *args)
    if name == "pow":
        return _elementwise(lambda a, b: a**b if _is_const(a) and _is_const(b) else jnp.power(a, b), *args)
    if name == "convert_element_type":
        return _elementwise(_convert(p["new_dtype"]), *args)
    if name == "broadcast_in_dim":
        return _broadcast_in_dim(args[0], p["shape"], p["broadcast_dimensions"])
    if name == "reshape":
        return args[0].reshape(p["new_sizes"])
    if name == "squeeze":
        return np.squeeze(args[0], axis=tuple(p["dimensions"]))
    if name == "expand_dims":
        return np.expand_dims(args[0], tuple(p["dimensions"]))
    if name == "transpose":
        return np.transpose(args[0], p["permutation"])
    if name == "rev":
        return np.flip(args[0], axis=tuple(p["dimensions"]))
    if name == "slice":
        strides = p["strides"] or (1,) * args[0].ndim
        return args[0][tuple(slice(int(s), int(e), int(st)) for s, e, st in zip(p["start_indices"], p["limit_indices"], strides))]
    if name == "concatenate":
        return np.concatenate(args, axis=p["dimension"])
    if name == "pad":
        return _pad(args[0], args[1], p["padding_config"])
    if name == "iota":
        return _iota(p["dtype"], p["shape"], p["dimension"])
    if name == "stack":
        return np.stack(args, axis=p["axis"])
    if name == "unstack":
        return [np.take(args[0], i, axis=p["axis"]) for i in range(args[0].shape[p["axis"]])]
    if name == "split":
        return _split(args[0], p["sizes"], p["axis"])
    if name == "reduce_sum":
        return _reduce(args[0], p["axes"], _add, 0.0)
    if name == "reduce_max":
        return _reduce(args[0], p["axes"], _max, -math.inf)
    if name == "reduce_min":
        return _reduce(args[0], p["axes"], _min, math.inf)
    if name == "dot_general":
        return _dot_general(args[0], args[1], p["dimension_numbers"])
    for key in _SUBJAXPR_PARAMS:
        if key in p:
            sub = p[key]
            closed_consts = [_objects(c) if _is_const(c) else _split_leaf(c) for c in getattr(sub, "consts", ())]
            return _eval(getattr(sub, "jaxpr", sub), closed_consts, args)
    raise NotImplementedError(f"scalarize: primitive {name!r} is not supported")


def _eval(jaxpr, consts, args) -> list[np.ndarray]:
    env = {}

    def read(v):
        if isinstance(v, Literal):
            return _objects(v.val)
        return env[v]

    for v, val in zip(jaxpr.constvars, consts):
        env[v] = val
    for v, val in zip(jaxpr.invars, args):
        env[v] = val
    for eqn in jaxpr.eqns:
        out = _apply(eqn, [read(v) for v in eqn.invars])
        outs = out if eqn.primitive.multiple_results else [out]
        for v, val in zip(eqn.outvars, outs):
            if not isinstance(val, np.ndarray):  # numpy returns a 0-d element itself
                val, item = np.empty((), object), val
                val[()] = item
            if val.shape != tuple(v.aval.shape):
                raise AssertionError(f"scalarize: {eqn.primitive.name} gave shape {val.shape}, expected {v.aval.shape}")
            env[v] = val
    return [read(v) for v in jaxpr.outvars]


def _split_leaf(leaf) -> np.ndarray:
    """An array argument as an object array of its scalar elements."""
    shape = np.shape(leaf)
    flat = jnp.reshape(leaf, (-1,))
    out = np.empty(shape, object)
    for k, idx in enumerate(np.ndindex(shape)):
        out[idx] = lax.squeeze(lax.slice(flat, (k,), (k + 1,)), (0,))
    return out


def _join(obj: np.ndarray, aval) -> jax.Array:
    dtype = aval.dtype
    if obj.size == 0:
        return jnp.zeros(aval.shape, dtype)
    items = [jnp.asarray(x, dtype) if _is_const(x) else x.astype(dtype) for x in obj.reshape(-1)]
    return jnp.reshape(jnp.stack(items), aval.shape)


# Above this many scalar operations XLA's compile time grows out of proportion (lemur4's
# state-costate right-hand side did not compile in 10 minutes); the original function is
# used instead.
MAX_OPERATIONS = 30_000


def _traced(fun: Callable, avals):
    """``fun``'s closed jaxpr at ``avals``, its output shapes and its constants as object
    arrays of Python scalars (:func:`_eval`'s form)."""
    closed, out_shape = jax.make_jaxpr(fun, return_shape=True)(*avals)
    if any(isinstance(c, _Tracer) for c in closed.consts):
        raise ValueError("scalarize: the function closes over traced values; pass them as arguments")
    return closed, out_shape, [_objects(c) for c in closed.consts]


def scalarize(fun: Callable, max_operations: int = MAX_OPERATIONS) -> Callable:
    """``fun`` re-expressed as scalar operations (see the module docstring).

    Values ``fun`` closes over that are concrete (numpy arrays, JAX arrays not being
    traced) are folded as constants; the arguments stay inputs.  The scalar program is
    built once per argument structure and shapes and cached on the returned function, so
    retracing it (inside ``vmap``, ``scan``, ``while_loop`` bodies) costs one jaxpr
    evaluation.  ``fun`` must not close over traced values.  A program of more than
    ``max_operations`` scalar operations is not used: ``fun`` itself runs instead."""
    cache: dict = {}

    def build(tree, avals):
        closed, out_shape, consts = _traced(lambda *xs: fun(*jax.tree.unflatten(tree, xs)), avals)

        def program(*xs):
            outs = _eval(closed.jaxpr, consts, [_split_leaf(x) for x in xs])
            return [_join(o, v.aval) for o, v in zip(outs, closed.jaxpr.outvars)]

        try:
            scalar = jax.make_jaxpr(program)(*avals)
        except NotImplementedError as err:  # a primitive the scalar evaluator lacks
            warnings.warn(f"{err}; {getattr(fun, '__name__', fun)!r} runs unscalarized (slower hot loop)", stacklevel=3)
            return None, None
        if len(scalar.jaxpr.eqns) > max_operations:
            return None, None
        # A nested jit: vmap, scan and while_loop transform its jaxpr once per batching
        # pattern (cached by JAX) instead of re-tracing thousands of scalar operations.
        return jax.jit(jaxpr_as_fun(scalar)), jax.tree.structure(out_shape)

    def scalarized(*args):
        leaves, tree = jax.tree.flatten(args)
        avals = tuple(jax.ShapeDtypeStruct(np.shape(x), jnp.result_type(x)) for x in leaves)
        key = (tree, tuple((a.shape, a.dtype) for a in avals))
        if key not in cache:
            cache[key] = build(tree, avals)
        program, out_tree = cache[key]
        if program is None:
            return fun(*args)
        return jax.tree.unflatten(out_tree, program(*leaves))

    return scalarized


def elements(fun: Callable, *avals, max_operations: int = MAX_OPERATIONS) -> Callable | None:
    """``fun``'s scalar program as a function of the scalar elements of its array
    arguments (shapes ``avals``, in order, each flattened in C order) to the flat scalar
    elements of its outputs (a tuple of scalars of the outputs' dtype); None where it does
    not scalarize or is longer than ``max_operations``.  Under ``vmap`` every operation is
    elementwise on lane vectors, with no slicing or stacking of arrays: the form a kernel
    of lanes (:mod:`ffjax.rk4_kernel`) evaluates."""
    closed, out_shape, consts = _traced(fun, avals)
    sizes = [int(np.prod(a.shape)) for a in avals]
    out_avals = jax.tree.leaves(out_shape)

    def program(*scalars):
        args, k = [], 0
        for a, size in zip(avals, sizes):
            obj = np.empty(size, object)
            for j in range(size):
                obj[j] = scalars[k + j]
            args.append(obj.reshape(a.shape))
            k += size
        outs = _eval(closed.jaxpr, consts, args)
        return tuple(jnp.asarray(x, o.dtype) if _is_const(x) else x.astype(o.dtype)
                     for obj, o in zip(outs, out_avals) for x in obj.reshape(-1))

    try:
        count = len(jax.make_jaxpr(program)(*[jax.ShapeDtypeStruct((), a.dtype) for a, s in zip(avals, sizes)
                                              for _ in range(s)]).jaxpr.eqns)
    except NotImplementedError as err:
        warnings.warn(f"{err}; {getattr(fun, '__name__', fun)!r} has no scalar program", stacklevel=2)
        return None
    return program if count <= max_operations else None


def fold(fun: Callable, value) -> Callable:
    """``(*args) -> fun(value, *args)``, scalarized with the pytree ``value`` folded in as
    constants when it is concrete (one system for a whole batch), or the plain partial
    when ``value`` is traced (a batch of systems).  Scalarized versions are cached by
    ``fun`` and the value of ``value`` (so ``fun`` should be a module-level function)."""
    if any(isinstance(leaf, _Tracer) for leaf in jax.tree.leaves(value)):
        return functools.partial(fun, value)
    return _folded(fun, Constant(value))


@functools.lru_cache(maxsize=64)
def _folded(fun: Callable, value) -> Callable:
    return scalarize(functools.partial(fun, value.value))
