"""ffjax's scalar programs written out as plain numpy source: the necessary conditions as a
user without XLA would evaluate them.

:func:`ffjax.scalarize.elements` turns a small-array function (the state-costate
right-hand side, the boundary conditions, their Jacobian) into a program of scalar
operations.  :func:`numpy_function` traces that program once and writes it as Python
source, one numpy operation per line (``v17 = v3 * v12``; each value deleted after its last
use), compiled by ``exec``: every input scalar may be a numpy array of any shape (the
collocation mesh), and every line is then one vectorized numpy call over it.  No JAX runs in the generated function, so its
time is what a plain-numpy formulation of the same equations costs, op by op in the
interpreter (a hand-derived right-hand side would be shorter; the generated one has the
autodiff-expanded costate equations, about 7,000 operations for planar2).

Only elementwise primitives occur in such programs; any other raises
``NotImplementedError`` naming it.
"""

from __future__ import annotations

import math
import re
from typing import Callable

import jax
import numpy as np
from jax.extend.core import Literal

from ffjax.scalarize import elements

_BINARY = {"add": "{} + {}", "sub": "{} - {}", "mul": "{} * {}", "div": "{} / {}", "pow": "{} ** {}",
           "max": "np.maximum({}, {})", "min": "np.minimum({}, {})", "atan2": "np.arctan2({}, {})",
           "eq": "{} == {}", "ne": "{} != {}", "lt": "{} < {}", "le": "{} <= {}", "gt": "{} > {}", "ge": "{} >= {}",
           "and": "np.logical_and({}, {})", "or": "np.logical_or({}, {})", "rem": "np.fmod({}, {})",
           "nextafter": "np.nextafter({}, {})"}
_UNARY = {"neg": "-{}", "sin": "np.sin({})", "cos": "np.cos({})", "tan": "np.tan({})", "sqrt": "np.sqrt({})",
          "rsqrt": "1.0 / np.sqrt({})", "exp": "np.exp({})", "log": "np.log({})", "log1p": "np.log1p({})",
          "expm1": "np.expm1({})", "tanh": "np.tanh({})", "asin": "np.arcsin({})", "acos": "np.arccos({})",
          "atan": "np.arctan({})", "abs": "np.abs({})", "sign": "np.sign({})", "square": "{0} * {0}",
          "not": "np.logical_not({})", "copy": "{}", "copy_p": "{}", "floor": "np.floor({})", "ceil": "np.ceil({})"}
_SUBJAXPR_PARAMS = ("jaxpr", "call_jaxpr", "fun_jaxpr")
_NAME = re.compile(r"\b[vx]\d+\b")


def _literal(val) -> str:
    val = np.asarray(val)
    if val.shape != ():
        raise NotImplementedError(f"numpy_codegen: non-scalar literal of shape {val.shape}")
    if val.dtype == np.bool_:
        return repr(bool(val))
    if np.issubdtype(val.dtype, np.integer):
        return repr(int(val))
    x = float(val)
    return repr(x) if math.isfinite(x) else f"float({str(x)!r})"


def _integer_pow(a: str, y: int) -> str:
    if y == 0:
        return f"np.ones_like({a})"
    body = " * ".join([a] * abs(y)) if abs(y) <= 4 else f"{a} ** {abs(y)}"
    return body if y > 0 else f"1.0 / ({body})"


class _Writer:
    """Source lines of one function; values named ``v1, v2, ...``, inputs ``x0, x1, ...``."""

    def __init__(self):
        self.lines: list[str] = []
        self.count = 0
        self.ops = 0

    def new(self) -> str:
        self.count += 1
        return f"v{self.count}"

    def emit(self, jaxpr, env: dict, consts: list[str]) -> None:
        for v, c in zip(jaxpr.constvars, consts):
            env[v] = c

        def read(v):
            return _literal(v.val) if isinstance(v, Literal) else env[v]

        for eqn in jaxpr.eqns:
            name, p = eqn.primitive.name, eqn.params
            args = [read(v) for v in eqn.invars]
            sub = next((p[k] for k in _SUBJAXPR_PARAMS if k in p), None)
            if sub is not None:  # nested jit / custom derivative: inline
                inner = getattr(sub, "jaxpr", sub)
                sub_env = dict(zip(inner.invars, args))
                self.emit(inner, sub_env, [_literal(c) for c in getattr(sub, "consts", ())])
                for v, w in zip(eqn.outvars, inner.outvars):
                    env[v] = _literal(w.val) if isinstance(w, Literal) else sub_env[w]
                continue
            if name in _BINARY:
                expr = _BINARY[name].format(*args)
            elif name in _UNARY:
                expr = _UNARY[name].format(*args)
            elif name == "integer_pow":
                expr = _integer_pow(args[0], int(p["y"]))
            elif name == "convert_element_type":
                dtype = np.dtype(p["new_dtype"])
                expr = args[0] if dtype == np.float64 else f"np.asarray({args[0]}).astype(np.{dtype.name})"
            elif name == "select_n":  # select_n(pred, on_false, on_true, ...)
                expr = (f"np.where({args[0]}, {args[2]}, {args[1]})" if len(args) == 3
                        else f"np.choose({args[0]}, [{', '.join(args[1:])}])")
            else:
                raise NotImplementedError(f"numpy_codegen: primitive {name!r} is not elementwise")
            out = self.new()
            self.lines.append(f"    {out} = {expr}")
            self.ops += 1
            env[eqn.outvars[0]] = out


def _free_after_last_use(lines: list[str], keep: set[str]) -> list[str]:
    """``del`` each value after the line that reads it last (the outputs kept): a mesh of
    thousands of points would otherwise hold every intermediate array of the program at once."""
    names = [set(_NAME.findall(line.split("=", 1)[1])) for line in lines]
    last = {}
    for i, used in enumerate(names):
        for v in used:
            last[v] = i
    out = []
    for i, line in enumerate(lines):
        out.append(line)
        dead = sorted(v for v in names[i] if last[v] == i and v not in keep)
        if dead:
            out.append(f"    del {', '.join(dead)}")
    return out


def numpy_function(fun: Callable, *avals: jax.ShapeDtypeStruct) -> tuple[Callable, int, str]:
    """``fun`` (of arrays of shapes ``avals``) as generated numpy code.

    Returns ``(g, n_ops, source)``: ``g(*scalars)`` takes the flat scalar elements of the
    arguments in order (each a number or a numpy array, all of one shape, e.g. one value
    per mesh point) and returns the tuple of the flat scalar elements of the outputs, each
    of that shape (an output that does not depend on the inputs is a number);
    ``n_ops`` is the number of numpy operations per call."""
    program = elements(fun, *avals, max_operations=10**7)
    if program is None:
        raise NotImplementedError(f"numpy_codegen: {getattr(fun, '__name__', fun)!r} has no scalar program")
    scalars = [jax.ShapeDtypeStruct((), a.dtype) for a in avals for _ in range(int(np.prod(a.shape)))]
    closed = jax.make_jaxpr(program)(*scalars)
    w = _Writer()
    env = {v: f"x{i}" for i, v in enumerate(closed.jaxpr.invars)}
    w.emit(closed.jaxpr, env, [_literal(c) for c in closed.consts])
    outs = [_literal(v.val) if isinstance(v, Literal) else env[v] for v in closed.jaxpr.outvars]
    params = ", ".join(f"x{i}" for i in range(len(closed.jaxpr.invars)))
    body = _free_after_last_use(w.lines, set(outs))
    source = "\n".join([f"def generated({params}):", *body, f"    return ({', '.join(outs)},)", ""])
    namespace = {"np": np}
    exec(compile(source, f"<numpy_codegen {getattr(fun, '__name__', 'fun')}>", "exec"), namespace)
    return namespace["generated"], w.ops, source
