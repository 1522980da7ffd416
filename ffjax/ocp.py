"""The optimal control problem and its necessary conditions, all by autodiff (eq 25-32).

State ``x = [q, q_dot]`` (2 n_q,), costate ``lam = [lam_q, lam_v]`` of the same shape,
control ``u`` the joint torques (n,).  (The paper orders the state ``[q_v, q_p]``; only the
order differs.)  With the dynamics ``g(x, u, t)`` of eq 26 and a running cost
``L(x, u, t, system)``:

* ``H = L + lam^T g`` (eq 28);
* the control solves ``dH/du = 0`` (eq 29).  ``g`` is affine in ``u`` (joint torques enter
  the generalized forces linearly), so ``d2H/du2 = d2L/du2``: a Newton iteration with the
  autodiff Hessian of ``L`` in ``u``, started at ``u = 0``, is exact after one step when
  ``L`` is quadratic in ``u`` and converges quadratically otherwise;
* costates ``lam_dot = -dH/dx`` (eq 31) by reverse-mode autodiff, ``u`` held at its optimum
  (the envelope theorem makes this the total derivative);
* terminal conditions ``psi(x(tf)) = 0`` (eq 32) and transversality
  ``lam(tf) = (d psi / dx)^T nu`` by autodiff of ``nu^T psi``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import field
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ffjax import kinematics as kin
from ffjax.costs import is_quadratic, torque_norm
from ffjax.dynamics import forward_dynamics
from ffjax.linalg import cholesky_solve
from ffjax.scalarize import fold
from ffjax.system import System

Array = jax.Array


__all__ = ["Problem", "dynamics", "hamiltonian", "optimal_control", "extremal_rhs", "terminal_function",
           "transversality", "torque_norm", "no_wrench", "is_quadratic"]


def no_wrench(t, x, system: System) -> tuple[Array, Array]:
    """No force or torque on the satellite (free floating).  A wrench model is any
    ``(t, x, system) -> (force, torque)`` (inertial frame, torque about the satellite CoM;
    see :mod:`ffjax.wrench`)."""
    return jnp.zeros(3), jnp.zeros(3)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Problem:
    """A fixed-time end-effector transfer.  Array fields are pytree leaves (vmappable);
    the cost, the satellite wrench and the terminal structure are static.

    ``terminal`` names the parts of psi: ``"position"`` (r_ee - goal) and ``"velocity"``
    (v_ee - goal_velocity) are the paper's default (spec §2).
    """

    system: System
    x0: Array  # (2 n_q,) initial state, fully fixed
    goal: Array  # (n_task,) final end-effector position
    goal_velocity: Array  # (n_task,) final end-effector velocity (a moving grasp point)
    duration: Array  # () final time tf (t0 = 0)
    cost: Callable = field(metadata=dict(static=True), default=torque_norm)
    # None: ask the cost (:func:`ffjax.costs.is_quadratic`); True: one Newton step for u.
    cost_is_quadratic: bool | None = field(metadata=dict(static=True), default=None)
    wrench: Callable = field(metadata=dict(static=True), default=no_wrench)
    terminal: tuple = field(metadata=dict(static=True), default=("position", "velocity"))
    control_newton_steps: int = field(metadata=dict(static=True), default=12)

    @property
    def n_state(self) -> int:
        return 2 * self.system.n_q

    @property
    def n_terminal(self) -> int:
        return self.system.n_task * len(self.terminal)


def dynamics(problem: Problem, x: Array, u: Array, t) -> Array:
    """``g(x, u, t) = [q_dot, M^{-1}(Q - C q_dot)]`` (eq 26), with the satellite wrench."""
    sys = problem.system
    q, qd = x[: sys.n_q], x[sys.n_q :]
    force, torque = problem.wrench(t, x, sys)
    return jnp.concatenate([qd, forward_dynamics(sys, q, qd, u, force, torque)])


def hamiltonian(problem: Problem, x: Array, u: Array, lam: Array, t) -> Array:
    """``H = L + lam^T g`` (eq 28)."""
    return problem.cost(x, u, t, problem.system) + jnp.dot(lam, dynamics(problem, x, u, t))


def optimal_control(problem: Problem, x: Array, lam: Array, t) -> Array:
    """The torque solving ``dH/du = 0`` (eq 29): Newton from ``u = 0`` with
    ``d2H/du2 = d2L/du2`` (g is affine in u); one step is exact for a quadratic cost."""
    sys = problem.system
    dh_du = jax.grad(lambda u: hamiltonian(problem, x, u, lam, t))
    d2l_du2 = jax.hessian(lambda u: problem.cost(x, u, t, sys))
    u = jnp.zeros(sys.n_joints, dtype=x.dtype)
    quadratic = is_quadratic(problem.cost) if problem.cost_is_quadratic is None else problem.cost_is_quadratic
    steps = 1 if quadratic else problem.control_newton_steps
    for _ in range(steps):
        u = u - cholesky_solve(d2l_du2(u), dh_du(u))
    return u


def extremal_rhs(problem: Problem, t, y: Array) -> Array:
    """State-costate system (eq 31) for ``y = [x, lam]``: ``[g, -dH/dx]`` at the optimal ``u``."""
    nx = problem.n_state
    x, lam = y[:nx], y[nx:]
    u = optimal_control(problem, x, lam, t)
    xdot, pullback = jax.vjp(lambda xx: dynamics(problem, xx, u, t), x)
    lam_dot = -(pullback(lam)[0] + jax.grad(lambda xx: problem.cost(xx, u, t, problem.system))(x))
    return jnp.concatenate([xdot, lam_dot])


def lane_free(problem: Problem) -> Problem:
    """The problem without its per-pair data (x0, goal, goal velocity, time): the part a
    right-hand side depends on, for :func:`ffjax.scalarize.fold`."""
    empty = np.zeros(0)
    return dataclasses.replace(problem, x0=empty, goal=empty, goal_velocity=empty, duration=empty)


def extremal_rhs_function(problem: Problem) -> Callable:
    """``(t, y) -> extremal_rhs(problem, t, y)`` for the hot loop.

    When the system parameters are concrete (one system for the whole batch) this is the
    scalarized right-hand side with the parameters folded in (:mod:`ffjax.scalarize`;
    planar2, 2-core CPU, batch 256: 1.96 us instead of 34 us per pair and evaluation,
    ``benchmarks/rhs_bench.py``).
    Otherwise the plain one."""
    return fold(extremal_rhs, lane_free(problem))


def terminal_function(problem: Problem, x: Array) -> Array:
    """``psi(x(tf))`` (eq 32): the stacked terminal conditions named in ``problem.terminal``."""
    sys = problem.system
    q, qd = x[: sys.n_q], x[sys.n_q :]
    parts = []
    for name in problem.terminal:
        if name == "position":
            parts.append(kin.end_effector_position(sys, q) - problem.goal)
        elif name == "velocity":
            parts.append(kin.end_effector_velocity(sys, q, qd) - problem.goal_velocity)
        else:
            raise ValueError(f"unknown terminal condition {name!r}")
    return jnp.concatenate(parts)


def transversality(problem: Problem, x: Array, nu: Array) -> Array:
    """``lam(tf) = (d psi/dx)^T nu`` by autodiff of ``nu^T psi``."""
    return jax.grad(lambda xx: jnp.dot(nu, terminal_function(problem, xx)))(x)
