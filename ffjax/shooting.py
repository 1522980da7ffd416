"""Single shooting for the PMP boundary value problem, with Newton-type root finders.

Unknowns ``z = [lam(t0), nu]`` (2 n_q + n_psi).  The residual integrates the state-costate
system (eq 31) from ``[x0, lam(t0)]`` with a fixed-step Runge-Kutta method (``method``:
RK4 by default, or the eighth-order ``"rk8"``, :mod:`ffjax.integrate`) and returns
``[psi(x(tf)), lam(tf) - (d psi/dx)^T nu]`` (square: 2 n_q + n_psi equations).

Root finders (fields of small solver objects, one ``solve_shooting`` entry point):

* :class:`LevenbergMarquardt` (default): dense Jacobian (forward differences of the flow
  by default, central differences, or forward-mode autodiff), all directions vectorized, Marquardt-scaled damping.  With tens of unknowns this measured far faster
  than matrix-free Krylov steps and converges from poorer guesses than plain Newton.
* :class:`NewtonKrylov`: matrix-free Newton with ``jax.linearize`` Jacobian-vector
  products, GMRES linear solves and a backtracking line search; the path for large unknown
  counts.

Both run in ``lax.while_loop`` with capped iterations and report per-lane result codes, so a
vmapped batch keeps every member's own status.
"""

from __future__ import annotations

import dataclasses
import logging

import jax
import jax.numpy as jnp

from ffjax import ocp, rk4_kernel
from ffjax.constant import Constant
from ffjax.integrate import integrate

log = logging.getLogger(__name__)

Array = jax.Array


class RESULTS:
    """Result codes of a root find (``int`` inside jit)."""

    successful = 0
    max_steps_reached = 1
    nonfinite = 2
    stagnated = 3

    names = {0: "successful", 1: "max_steps_reached", 2: "nonfinite", 3: "stagnated"}


def split_unknowns(problem: ocp.Problem, z: Array) -> tuple[Array, Array]:
    nx = problem.n_state
    return z[:nx], z[nx:]


def integrate_extremal(problem: ocp.Problem, lam0: Array, steps: int, save: bool = False, kernel: bool | str = False,
                       method: str = "rk4"):
    """Integrate ``y = [x, lam]`` over ``[0, tf]`` from ``[x0, lam0]`` in ``steps`` steps of
    ``method`` (``"rk4"``, ``"rk8"``: :func:`ffjax.integrate.integrate`).

    ``kernel`` (RK4's end state only): True runs the lanes of a ``vmap`` of this in one
    Pallas kernel (:mod:`ffjax.rk4_kernel`; no derivative rules), ``"interpret"`` the
    same in Pallas's interpreter (a check on a CPU); where the right-hand side does not
    scalarize (a batch of systems, a program over the limit) the ``lax.scan`` RK4 runs."""
    y0 = jnp.concatenate([problem.x0, lam0])
    if kernel and not save and method == "rk4":
        program = _lane_program(problem, y0)
        if program is not None:
            return rk4_kernel.rk4_final(program, y0, 0.0, problem.duration, steps, interpret=kernel == "interpret")
    return integrate(method, ocp.extremal_rhs_function(problem), y0, 0.0, problem.duration, steps, save=save)


def _lane_program(problem: ocp.Problem, y0: Array):
    free = ocp.lane_free(problem)
    if any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(free)):
        return None
    return rk4_kernel.lane_program(ocp.extremal_rhs, Constant(free), y0.shape[0], jnp.dtype(y0.dtype).name)


def shooting_residual(problem: ocp.Problem, z: Array, steps: int, kernel: bool | str = False,
                      method: str = "rk4") -> Array:
    """``[psi(x(tf)); lam(tf) - (d psi/dx)^T nu]`` for the unknowns ``z = [lam0, nu]``."""
    lam0, nu = split_unknowns(problem, z)
    return terminal_residual(problem, integrate_extremal(problem, lam0, steps, kernel=kernel, method=method), nu)


def terminal_residual(problem: ocp.Problem, y_f: Array, nu: Array) -> Array:
    """``[psi(x(tf)); lam(tf) - (d psi/dx)^T nu]`` at ``y_f = [x(tf), lam(tf)]``."""
    nx = problem.n_state
    x_f, lam_f = y_f[:nx], y_f[nx:]
    return jnp.concatenate([ocp.terminal_function(problem, x_f), lam_f - ocp.transversality(problem, x_f, nu)])


def flow_and_sensitivity(problem: ocp.Problem, lam0: Array, steps: int, difference: bool | str,
                         kernel: bool | str = False, method: str = "rk4") -> tuple[Array, Array]:
    """``y(tf)`` and ``d y(tf) / d lam0``: forward-mode autodiff (exact, ``difference``
    False), or forward (True) or central (``"central"``) differences computed as one
    vmapped integration of ``2 n_q + 1`` (``4 n_q + 1``) lanes (:func:`difference_jacobian`;
    with ``kernel``, in the integration kernel: :func:`integrate_extremal`)."""
    central = check_difference_mode(difference)
    if not difference:
        return value_and_jacobian(lambda l0: integrate_extremal(problem, l0, steps, method=method), lam0)
    return difference_jacobian(lambda l0: integrate_extremal(problem, l0, steps, kernel=kernel, method=method), lam0,
                               central)


def residual_and_jacobian(problem: ocp.Problem, z: Array, steps: int, difference: bool | str = False,
                          kernel: bool | str = False, method: str = "rk4") -> tuple[Array, Array]:
    """The shooting residual and its dense Jacobian.

    Only ``lam0`` is propagated through the integration (2 n_q directions, vectorized);
    ``nu`` enters the residual only through the transversality condition at ``tf``, whose
    derivatives come from autodiff of the terminal function alone.  The residual itself is
    always exact; the Jacobian only steers the Newton steps."""
    nx = problem.n_state
    lam0, nu = split_unknowns(problem, z)
    y_f, dy = flow_and_sensitivity(problem, lam0, steps, difference, kernel, method)
    x_f, lam_f = y_f[:nx], y_f[nx:]
    dx, dlam = dy[:nx], dy[nx:]
    psi, dpsi_dx = value_and_jacobian(lambda xx: ocp.terminal_function(problem, xx), x_f)
    tr, dtr_dx = value_and_jacobian(lambda xx: ocp.transversality(problem, xx, nu), x_f)
    dtr_dnu = jax.jacfwd(lambda n: ocp.transversality(problem, x_f, n))(nu)
    r = jnp.concatenate([psi, lam_f - tr])
    jac = jnp.block([[dpsi_dx @ dx, jnp.zeros((psi.shape[0], nu.shape[0]), z.dtype)], [dlam - dtr_dx @ dx, -dtr_dnu]])
    return r, jac


def value_and_jacobian(fun, z: Array) -> tuple[Array, Array]:
    """``fun(z)`` and its dense Jacobian by forward mode, all tangents vectorized.

    ``vmap`` of ``jvp`` rather than ``linearize``: through a ``lax.scan`` integration the
    latter stores every intermediate of every step for the tangent pass, while ``jvp``
    carries primal and tangents through one scan (the primal, independent of the tangent,
    stays unbatched).  Measured 2x faster on the shooting residual."""
    r, jac = jax.vmap(lambda t: jax.jvp(fun, (z,), (t,)), out_axes=(None, 1))(jnp.eye(z.shape[0], dtype=z.dtype))
    return r, jac


# Relative steps of the difference Jacobians (times ``max(1, |z_i|)``).  Forward: the
# planar2 default.  Central: its truncation error is second order, ``O(h^2)`` against
# ``O(h)``; on the lemur4 paper case's multiple shooting (40 graded segments, 400 steps,
# nodes perturbed by 1e-7 relative) the relative error of the whole Jacobian against
# forward mode was 1.3e-5 forward, 1.8e-6 central at 1e-5 and 1.8e-8 central at 1e-6
# (truncation-bound: the flow's third derivatives are large in the theta1/theta3 swing),
# and one Newton step from max |r| 3.7e-4 reached 1.1e-7 forward, 2.1e-9 central (1e-6)
# and 2.1e-9 exact.
FORWARD_STEP = 1e-7
CENTRAL_STEP = 1e-6


def difference_jacobian(fun, z: Array, central: bool = False) -> tuple[Array, Array]:
    """``fun(z)`` and its dense Jacobian by forward (``n + 1`` evaluations) or central
    (``2 n + 1``) differences, all evaluations as one ``vmap`` (relative steps
    ``FORWARD_STEP`` or ``CENTRAL_STEP``)."""
    n = z.shape[0]
    eps = (CENTRAL_STEP if central else FORWARD_STEP) * jnp.maximum(1.0, jnp.abs(z))
    dirs = [jnp.zeros((1, n), z.dtype), jnp.diag(eps)] + ([jnp.diag(-eps)] if central else [])
    ys = jax.vmap(lambda d: fun(z + d))(jnp.concatenate(dirs))
    if central:
        return ys[0], (ys[1 : n + 1] - ys[n + 1 :]).T / (2.0 * eps[None, :])
    return ys[0], (ys[1:] - ys[0]).T / eps[None, :]


def jacobian_mode(solver: "LevenbergMarquardt"):
    """The ``difference`` argument of the residual-and-Jacobian functions for ``solver``:
    False (forward-mode autodiff), True (forward differences) or ``"central"``."""
    return ("central" if solver.central_differences else True) if solver.difference_jacobian else False


def check_difference_mode(difference) -> bool:
    """Validate a ``difference`` argument; True for central differences."""
    if difference not in (False, True, "central"):
        raise ValueError(f"difference must be False (forward-mode autodiff), True (forward differences) or "
                         f"'central', got {difference!r}")
    return difference == "central"


@dataclasses.dataclass(frozen=True)
class LevenbergMarquardt:
    """Dense Levenberg-Marquardt with Marquardt scaling.

    ``line_search`` (the fast path): near-Newton steps with backtracking, damping raised
    only when backtracking fails.  Without it (the robust mode): Nielsen's damping update
    from ``initial_damping = 1e-6``, slower near the solution but better at finding it
    from a poor guess (on the hard planar2 pairs of the 30-pair study it converged where
    the fast path did not).

    ``difference_jacobian``: forward differences of the flow instead of forward-mode
    autodiff for the Jacobian.  The residual (hence every reported number and the
    converged test) is exact either way.  On planar2 (100 steps, one pair, 2-core CPU)
    differences measured 0.13 s per Jacobian against 0.35 s, and 14 s to compile against
    44 s, because the tangent of the state-costate right-hand side (itself a second
    derivative of the dynamics) is a graph several times larger."""

    # A vmapped while_loop runs every lane until the slowest stops.  From the straight-line
    # guess the fast-path pairs of the planar2 30-pair study took 2-22 iterations (median
    # 5; harder ones go to the robust mode), so the cap bounds the slowest lane's cost.
    max_iterations: int = 30
    tol: float = 1e-9  # max |residual|
    # Relative to diag(J^T J).  The planar2 shooting Jacobian has cond ~2e4, so cond(J^T J)
    # ~4e8: a damping of 1e-6 already swamps its weak directions (linear convergence at a
    # rate of 0.85 was measured), hence a near-Newton start and a floor of 1e-14.
    initial_damping: float = 1e-10
    difference_jacobian: bool = True
    line_search: bool = True
    # With ``difference_jacobian``: central instead of forward differences (twice the
    # integrations, a Jacobian accurate to second order: the multiple shooting of lemur4).
    central_differences: bool = False
    # The Jacobian only at accepted points (``lax.cond``): a rejected trial then costs one
    # residual instead of a residual and Jacobian, with the same iterates (to rounding).  For
    # unbatched solves with expensive Jacobians (lemur4's multiple shooting, 1,586
    # unknowns, 40 segments: a residual is 40 of the 1,640 segment integrations of a
    # forward-difference Jacobian, 25 s on the 2-core CPU; central 40 s, forward mode
    # 100 s; an accepted trial's residual is computed again with its Jacobian; pair 0: 99
    # lazy central trials in 1258 s, 39 eager ones in 1427 s); under ``vmap`` the cond runs
    # both branches, and the compiled loop holds the integration twice.
    lazy_jacobian: bool = False
    # Every trial on the ``ffjax.shooting`` logger at INFO (a host callback per trial; the
    # record is written only where that level is enabled, e.g. ``ffjax ... --verbose``):
    # progress for unbatched solves whose trials take seconds (lemur4's multiple shooting).
    log_trials: bool = False
    # Progress check (0: off): every ``stall_trials`` trials the iterate's max |r| must have
    # fallen to at most ``stall_factor`` times its value at the previous check, else the
    # solve stops ``stagnated``: a stalled solve hands on to the next root finder (the
    # collocation stage's exact Jacobian) instead of spending its trial budget.  lemur4
    # study pair 15's multiple shooting (central differences, 1,600 steps) went from max |r|
    # 3.3e-5 to 2.9e-5 in 34 trials, each full step 100x worse; with 20-trial windows it
    # stopped at trial 60 (README).  Off by default: on planar2 batches every setting that
    # saved more than 6 % of the iterations lost pairs (``benchmarks/root_variants_bench.py``).
    stall_trials: int = 0
    stall_factor: float = 0.5
    # Broyden updates (0: off): after an accepted trial the Jacobian is updated by Broyden's
    # rank-one formula from the step and the change of the residual instead of being
    # recomputed, so such a trial costs one integration instead of ``2 n_q + 1``.  The full
    # Jacobian is computed again at the current point where a trial with an updated
    # Jacobian is rejected, and at the trial after ``broyden`` updates in a row.  The
    # residual, hence every reported number and the converged test, is exact either way.
    # It saves work only where the lanes run one at a time (a CPU's ``shoot_group`` 1):
    # under ``vmap`` both branches of its ``lax.cond`` run.
    broyden: int = 0

    def __post_init__(self):
        for name in ("stall_trials", "broyden"):
            value = getattr(self, name)
            if not (isinstance(value, int) and not isinstance(value, bool) and value >= 0):
                raise ValueError(f"LevenbergMarquardt.{name} must be an integer >= 0, got {value!r}")
        if self.broyden and (self.stall_trials or self.lazy_jacobian):
            raise ValueError("LevenbergMarquardt.broyden does not combine with stall_trials or lazy_jacobian")
        if not 0.0 < self.stall_factor <= 1.0:
            raise ValueError(f"LevenbergMarquardt.stall_factor must be in (0, 1], got {self.stall_factor!r}")


def _log_trial(it, trial_residual, residual, accepted, damping) -> None:
    if log.isEnabledFor(logging.INFO):
        log.info("Levenberg-Marquardt trial %d: max |r| %.3g (%s), iterate %.3g, damping %.2g", int(it),
                 float(trial_residual), "accepted" if bool(accepted) else "rejected", float(residual), float(damping))


@dataclasses.dataclass(frozen=True)
class NewtonKrylov:
    """Matrix-free Newton: GMRES on ``J d = -r`` with JVPs, backtracking line search."""

    max_iterations: int = 40
    tol: float = 1e-9
    gmres_restart: int = 30
    gmres_tol: float = 1e-12
    max_backtracks: int = 12


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class RootResult:
    z: Array
    residual: Array  # () max |r|
    iterations: Array  # () int
    result: Array  # () int, RESULTS code


def _finish(z, r, it, stalled, tol):
    res = jnp.max(jnp.abs(r))
    code = jnp.where(
        ~jnp.all(jnp.isfinite(r)) | ~jnp.all(jnp.isfinite(z)),
        RESULTS.nonfinite,
        jnp.where(res <= tol, RESULTS.successful, jnp.where(stalled, RESULTS.stagnated, RESULTS.max_steps_reached)),
    )
    return RootResult(z=z, residual=jnp.where(jnp.isfinite(res), res, jnp.inf), iterations=it, result=code)


def levenberg_marquardt(fun, z0: Array, solver: LevenbergMarquardt, fun_and_jac=None) -> RootResult:
    """Solve ``fun(z) = 0`` (square) by Levenberg-Marquardt steps
    ``(J^T J + mu D) d = -J^T r`` with Marquardt scaling ``D = diag(J^T J)``.

    ``solver.line_search`` (fast path): ``mu`` starts tiny (nearly a Newton step) and falls
    tenfold after every accepted step, to a floor of 1e-14; a trial that does not lower
    ``|r|^2`` enough halves the step along the same direction, and after four halvings
    ``mu`` rises a hundredfold (to at least 1e-6) and the direction is recomputed.
    Otherwise (robust mode): Nielsen's update of ``mu`` from the ratio of actual to
    predicted decrease, a new direction after every trial.

    Every iteration evaluates the residual *and* Jacobian at the trial point in one pass
    (the Jacobian is then ready if the step is accepted), so the compiled loop holds a
    single copy of the integration: half the compile time of a separate trial residual.
    With ``solver.lazy_jacobian`` the trial gets its residual alone and the Jacobian
    follows only where it is accepted and the loop goes on from it.  ``it`` counts trials
    either way.  With ``solver.stall_trials`` the solve stops ``stagnated`` where a window
    of that many trials has not lowered max |r| by ``solver.stall_factor``."""
    init, cond, body = _levenberg_marquardt_loop(fun, z0.shape[0], z0.dtype, solver, fun_and_jac)
    return levenberg_marquardt_result(jax.lax.while_loop(cond, body, init(z0)), solver)


def levenberg_marquardt_start(fun, z0: Array, solver: LevenbergMarquardt) -> dict:
    """The state of :func:`levenberg_marquardt` before its first trial (no evaluation), for
    :func:`levenberg_marquardt_trials`."""
    return _levenberg_marquardt_loop(fun, z0.shape[0], z0.dtype, solver, None)[0](z0)


def levenberg_marquardt_trials(fun, state: dict, solver: LevenbergMarquardt, stop_at: Array, fun_and_jac=None) -> dict:
    """:func:`levenberg_marquardt` from ``state`` until it stops or has made ``stop_at``
    trials in all: the same trials as one uninterrupted solve, in pieces (a solve resumed
    from the state it returned goes on exactly as if it had not stopped)."""
    _, cond, body = _levenberg_marquardt_loop(fun, state["z"].shape[0], state["z"].dtype, solver, fun_and_jac)
    return jax.lax.while_loop(lambda s: cond(s) & (s["it"] < stop_at), body, state)


def levenberg_marquardt_finished(state: dict, solver: LevenbergMarquardt) -> Array:
    """Whether a :func:`levenberg_marquardt_trials` state has stopped for good."""
    return state["done"] | state["stalled"] | (state["it"] >= solver.max_iterations)


def levenberg_marquardt_result(state: dict, solver: LevenbergMarquardt) -> RootResult:
    # ``it`` counts residual-and-Jacobian evaluations; the first is at the guess.
    return _finish(state["z"], state["r"], state["it"] - 1, state["stalled"], solver.tol)


def _levenberg_marquardt_loop(fun, n: int, dtype, solver: LevenbergMarquardt, fun_and_jac):
    """``(init, cond, body)`` of the Levenberg-Marquardt while loop: ``init(z0)`` is the
    state before the first trial."""
    fun_and_jac = (lambda z: value_and_jacobian(fun, z)) if fun_and_jac is None else fun_and_jac
    mu_min = jnp.asarray(1e-14, dtype)

    def direction(j, r, mu):
        a = j.T @ j
        g = j.T @ r
        scale = jnp.maximum(jnp.diag(a), 1e-12 * jnp.max(jnp.diag(a)))
        return jnp.linalg.solve(a + mu * jnp.diag(scale), -g)

    def cond(s):
        return ~s["done"] & (s["it"] < solver.max_iterations) & ~s["stalled"]

    def body(s):
        z_t = s["z"] + s["alpha"] * s["step"]
        if solver.broyden:
            return broyden_body(s, z_t)
        r_t, j_t = (fun(z_t), None) if solver.lazy_jacobian else fun_and_jac(z_t)
        f, f_t = s["r"] @ s["r"], r_t @ r_t
        first = s["it"] == 0
        sufficient = (1.0 - 1e-4 * s["alpha"]) if solver.line_search else 1.0
        accept = first | (jnp.isfinite(f_t) & (f_t < sufficient * f))
        z = jnp.where(accept, z_t, s["z"])
        r = jnp.where(accept, r_t, s["r"])
        res = jnp.max(jnp.abs(r))
        done = (res <= solver.tol) | ~jnp.all(jnp.isfinite(r))
        it = s["it"] + 1
        if solver.stall_trials:
            # The first trial is the guess itself: windows count from it (``it`` = 1).
            check = (it > 1) & ((it - 1) % solver.stall_trials == 0)
            no_progress = check & (res > solver.stall_factor * s["res_check"])
            res_check = jnp.where(check | first, res, s["res_check"])
        else:
            no_progress, res_check = jnp.asarray(False), s["res_check"]
        if solver.lazy_jacobian:
            # Not where the loop ends here: nothing would use that Jacobian.
            last = done | no_progress | (it >= solver.max_iterations)
            j = jax.lax.cond(accept & ~last, lambda: fun_and_jac(z_t)[1], lambda: s["j"])
        else:
            j = jnp.where(accept, j_t, s["j"])
        if solver.line_search:
            give_up_line = ~accept & (s["alpha"] < 0.1)
            mu = jnp.where(accept, jnp.maximum(0.1 * s["mu"], mu_min),
                           jnp.where(give_up_line, jnp.maximum(100.0 * s["mu"], 1e-6), s["mu"]))
            fac = s["fac"]
            new_dir = accept | give_up_line
            alpha = jnp.where(new_dir, 1.0, 0.5 * s["alpha"])
        else:  # Nielsen: rho = actual / predicted decrease of |r|^2
            rho = (f - f_t) / jnp.maximum(s["predicted"], 1e-300)
            mu = jnp.where(first, s["mu"], jnp.where(accept, s["mu"] * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3),
                                                     s["mu"] * s["fac"]))
            fac = jnp.where(accept, 2.0, 2.0 * s["fac"])
            new_dir = jnp.asarray(True)
            alpha = jnp.ones_like(s["alpha"])
        if solver.log_trials:
            jax.debug.callback(_log_trial, s["it"], jnp.max(jnp.abs(r_t)), res, accept, mu)
        step = jnp.where(new_dir, direction(j, r, mu), s["step"])
        predicted = -(2.0 * (j.T @ r) @ step + jnp.sum((j @ step) ** 2))
        return dict(z=z, r=r, j=j, step=step, alpha=alpha, mu=mu, fac=fac, predicted=predicted, it=it,
                    stalled=~done & ((mu > 1e16) | no_progress), done=done, res_check=res_check)

    def broyden_body(s, z_t):
        """One trial with Broyden updates (``solver.broyden``): the full Jacobian only where
        ``s["exact"]`` asks for it; a refresh trial (``s["refresh"]``) is the current point
        itself, evaluated with its full Jacobian and accepted."""
        r_t, j_t = jax.lax.cond(s["exact"], lambda: fun_and_jac(z_t), lambda: (fun(z_t), jnp.zeros((n, n), dtype)))
        f, f_t = s["r"] @ s["r"], r_t @ r_t
        first = s["it"] == 0
        sufficient = (1.0 - 1e-4 * s["alpha"]) if solver.line_search else 1.0
        accept = first | s["refresh"] | (jnp.isfinite(f_t) & (f_t < sufficient * f))
        dz, dr = z_t - s["z"], r_t - s["r"]
        updated = s["j"] + jnp.outer(dr - s["j"] @ dz, dz) / jnp.maximum(dz @ dz, jnp.finfo(dtype).tiny)
        j = jnp.where(accept, jnp.where(s["exact"], j_t, updated), s["j"])
        fresh = jnp.where(accept, s["exact"], s["fresh"])
        updates = jnp.where(accept, jnp.where(s["exact"], 0, s["updates"] + 1), s["updates"])
        z = jnp.where(accept, z_t, s["z"])
        r = jnp.where(accept, r_t, s["r"])
        res = jnp.max(jnp.abs(r))
        done = (res <= solver.tol) | ~jnp.all(jnp.isfinite(r))
        it = s["it"] + 1
        # A trial rejected with an updated Jacobian: the next trial is a refresh at ``z``.
        refresh = ~accept & ~s["fresh"]
        if solver.line_search:
            give_up_line = ~accept & ~refresh & (s["alpha"] < 0.1)
            mu = jnp.where(accept & ~s["refresh"], jnp.maximum(0.1 * s["mu"], mu_min),
                           jnp.where(give_up_line, jnp.maximum(100.0 * s["mu"], 1e-6), s["mu"]))
            fac = s["fac"]
            new_dir = accept | give_up_line
            alpha = jnp.where(new_dir | refresh, 1.0, 0.5 * s["alpha"])
        else:
            rho = (f - f_t) / jnp.maximum(s["predicted"], 1e-300)
            grow = accept & ~first & ~s["refresh"]
            mu = jnp.where(grow, s["mu"] * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3),
                           jnp.where(accept | refresh, s["mu"], s["mu"] * s["fac"]))
            fac = jnp.where(accept, 2.0, jnp.where(refresh, s["fac"], 2.0 * s["fac"]))
            new_dir = ~refresh
            alpha = jnp.ones_like(s["alpha"])
        if solver.log_trials:
            jax.debug.callback(_log_trial, s["it"], jnp.max(jnp.abs(r_t)), res, accept, mu)
        step = jnp.where(refresh, jnp.zeros_like(s["step"]), jnp.where(new_dir, direction(j, r, mu), s["step"]))
        predicted = -(2.0 * (j.T @ r) @ step + jnp.sum((j @ step) ** 2))
        exact = refresh | (accept & (updates >= solver.broyden))
        return dict(s, z=z, r=r, j=j, step=step, alpha=alpha, mu=mu, fac=fac, predicted=predicted, it=it,
                    stalled=~done & (mu > 1e16), done=done, exact=exact, refresh=refresh, fresh=fresh, updates=updates)

    def init(z0):
        s = dict(z=z0, r=jnp.full((n,), jnp.inf, dtype), j=jnp.zeros((n, n), dtype), step=jnp.zeros((n,), dtype),
                 alpha=jnp.asarray(1.0, dtype), mu=jnp.asarray(solver.initial_damping, dtype), fac=jnp.asarray(2.0, dtype),
                 predicted=jnp.zeros((), dtype), it=jnp.asarray(0), stalled=jnp.asarray(False),
                 done=jnp.asarray(False), res_check=jnp.asarray(jnp.inf, dtype))
        if solver.broyden:
            s.update(exact=jnp.asarray(True), refresh=jnp.asarray(False), fresh=jnp.asarray(True), updates=jnp.asarray(0))
        return s

    return init, cond, body


def newton_krylov(fun, z0: Array, solver: NewtonKrylov) -> RootResult:
    """Solve ``fun(z) = 0`` by matrix-free Newton-GMRES with a backtracking line search."""

    def cond(s):
        z, r, it, stalled = s
        return (jnp.max(jnp.abs(r)) > solver.tol) & (it < solver.max_iterations) & jnp.all(jnp.isfinite(r)) & ~stalled

    def body(s):
        z, r, it, _ = s
        _, lin = jax.linearize(fun, z)
        step, _ = jax.scipy.sparse.linalg.gmres(lin, -r, tol=solver.gmres_tol, atol=0.0, restart=solver.gmres_restart, maxiter=2, solve_method="batched")
        f = r @ r

        def ls_cond(c):
            alpha, r_try, k = c
            return ~(jnp.isfinite(r_try @ r_try) & (r_try @ r_try < (1.0 - 1e-4 * alpha) * f)) & (k < solver.max_backtracks)

        def ls_body(c):
            alpha, _, k = c
            alpha = 0.5 * alpha
            return alpha, fun(z + alpha * step), k + 1

        alpha, r_new, k = jax.lax.while_loop(ls_cond, ls_body, (jnp.asarray(1.0, z.dtype), fun(z + step), jnp.asarray(0)))
        ok = jnp.isfinite(r_new @ r_new) & (r_new @ r_new < f)
        return jnp.where(ok, z + alpha * step, z), jnp.where(ok, r_new, r), it + 1, ~ok

    z, r, it, stalled = jax.lax.while_loop(cond, body, (z0, fun(z0), jnp.asarray(0), jnp.asarray(False)))
    return _finish(z, r, it, stalled, solver.tol)


def shooting_trials(problem: ocp.Problem, z0: Array, fresh: Array, state: dict, stop_at: Array, steps: int,
                    solver: LevenbergMarquardt, kernel: bool | str = False,
                    method: str = "rk4") -> tuple[dict, Array, RootResult]:
    """:func:`solve_shooting` (Levenberg-Marquardt) in pieces: from ``z0`` where ``fresh``,
    else on from ``state``, until the solve stops or has made ``stop_at`` trials in all.
    Returns the state, whether the solve has stopped for good, and its result so far."""
    kernel = kernel if jacobian_mode(solver) else False  # the kernel has no forward mode
    fun = lambda z: shooting_residual(problem, z, steps, kernel, method)  # noqa: E731
    start = levenberg_marquardt_start(fun, z0, solver)
    state = jax.tree.map(lambda a, b: jnp.where(fresh, a, b), start, state)
    state = levenberg_marquardt_trials(fun, state, solver, stop_at,
                                       lambda z: residual_and_jacobian(problem, z, steps, jacobian_mode(solver), kernel,
                                                                       method))
    return state, levenberg_marquardt_finished(state, solver), levenberg_marquardt_result(state, solver)


def solve_shooting(problem: ocp.Problem, z0: Array, steps: int, solver=LevenbergMarquardt(),
                   kernel: bool | str = False, method: str = "rk4") -> RootResult:
    """Single shooting from the guess ``z0 = [lam0, nu]`` with ``steps`` steps of ``method``
    (``kernel``: the integrations of Levenberg-Marquardt with a difference Jacobian in the
    kernel of :mod:`ffjax.rk4_kernel`, :func:`integrate_extremal`)."""
    if isinstance(solver, NewtonKrylov):
        return newton_krylov(lambda z: shooting_residual(problem, z, steps, method=method), z0, solver)
    kernel = kernel if jacobian_mode(solver) else False
    return levenberg_marquardt(lambda z: shooting_residual(problem, z, steps, kernel, method), z0, solver,
                               lambda z: residual_and_jacobian(problem, z, steps, jacobian_mode(solver), kernel,
                                                               method))
