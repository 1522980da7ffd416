"""The Levenberg-Marquardt root finder's options: the progress check (``stall_trials``), on
linear systems whose supplied Jacobian is wrong by a known factor (each near-Newton step then
shrinks the residual by a known rate, so when the check must stop the solve is known), the
lazy Jacobian, and Broyden updates (``broyden``) on a nonlinear system."""

import jax
import jax.numpy as jnp
import pytest

from ffjax import shooting

A = jnp.array([[2.0, 1.0, 0.0], [0.5, 3.0, -1.0], [0.0, 1.0, 4.0]])
B = jnp.array([1.0, -2.0, 0.5])


def _solve(rate: float, **options):
    """``A z = B`` from z = 0 with the Jacobian ``A / (1 - rate)``: every accepted full step
    multiplies the residual by ``rate`` exactly."""
    fun = lambda z: A @ z - B  # noqa: E731
    solver = shooting.LevenbergMarquardt(initial_damping=1e-14, line_search=True, **options)
    return shooting.levenberg_marquardt(fun, jnp.zeros(3), solver, lambda z: (fun(z), A / (1.0 - rate)))


def test_slow_linear_convergence_stops_stagnated_at_the_first_check():
    # 0.9^5 = 0.59 > 0.5: the first window of five trials fails the check.
    root = _solve(0.9, stall_trials=5, stall_factor=0.5)
    assert int(root.result) == shooting.RESULTS.stagnated
    assert int(root.iterations) == 5
    # Without the check the same solve runs to its cap.
    capped = _solve(0.9, max_iterations=30)
    assert int(capped.result) == shooting.RESULTS.max_steps_reached
    assert int(capped.iterations) == 29
    assert float(capped.residual) < float(root.residual)


def test_progress_faster_than_the_factor_is_not_stopped():
    # 0.8^5 = 0.33 < 0.5: every window passes and the solve converges.
    root = _solve(0.8, stall_trials=5, stall_factor=0.5, max_iterations=200, tol=1e-10)
    assert int(root.result) == shooting.RESULTS.successful
    assert float(jnp.max(jnp.abs(A @ root.z - B))) <= 1e-10
    # The exact Jacobian converges in one step with or without the check.
    exact = _solve(0.0, stall_trials=5)
    assert int(exact.result) == shooting.RESULTS.successful
    assert int(exact.iterations) == 1


@pytest.mark.parametrize("rate", [0.85, 0.95])
def test_check_compares_against_the_previous_check(rate):
    # A window of n trials shrinks the residual by rate^n; the solve stops at the first
    # check whose window shrank it by less than the factor.
    n, factor = 4, 0.6
    root = _solve(rate, stall_trials=n, stall_factor=factor, max_iterations=100)
    passes = rate**n <= factor
    if passes:
        assert int(root.result) in (shooting.RESULTS.successful, shooting.RESULTS.max_steps_reached)
        assert int(root.iterations) > n
    else:
        assert int(root.result) == shooting.RESULTS.stagnated
        assert int(root.iterations) == n


@pytest.mark.parametrize("options", [dict(stall_trials=-1), dict(stall_trials=2.5), dict(stall_factor=0.0),
                                     dict(stall_factor=1.5)])
def test_bad_progress_check_options_are_refused(options):
    with pytest.raises(ValueError, match="stall_"):
        shooting.LevenbergMarquardt(**options)


@pytest.mark.parametrize("rate, stall, cap, jacobians", [(0.0, 0, 30, 1), (0.9, 5, 100, 5), (0.9, 0, 8, 7)])
def test_lazy_jacobian_is_not_evaluated_where_the_solve_ends(rate, stall, cap, jacobians):
    # Lazy: the Jacobian only at accepted trials that the loop goes on from; every trial
    # here is accepted, so that is every trial but the last (converged, stopped by the
    # check, or at the cap).
    calls = []
    fun = lambda z: A @ z - B  # noqa: E731

    def fun_and_jac(z):
        jax.debug.callback(lambda: calls.append(1))
        return fun(z), A / (1.0 - rate)

    solver = shooting.LevenbergMarquardt(initial_damping=1e-14, line_search=True, lazy_jacobian=True,
                                         stall_trials=stall, max_iterations=cap)
    root = shooting.levenberg_marquardt(fun, jnp.zeros(3), solver, fun_and_jac)
    jax.block_until_ready(root.z)
    assert len(calls) == jacobians
    assert int(root.iterations) == jacobians


def _nonlinear(z):
    """A square nonlinear system with one root near the start (its Jacobian is not constant,
    so Broyden's rank-one updates are approximations)."""
    return jnp.array([jnp.exp(z[0]) - 2.0 + 0.1 * z[1], z[1] ** 3 + z[1] - z[0] - 1.0, jnp.sin(z[2]) + z[2] - 0.5 * z[0]])


@pytest.mark.parametrize("line_search", [True, False])
def test_broyden_updates_reach_the_same_root_with_fewer_full_jacobians(line_search):
    calls = []

    def fun_and_jac(z):
        jax.debug.callback(lambda: calls.append(1))
        return shooting.value_and_jacobian(_nonlinear, z)

    z0 = jnp.array([0.2, 0.3, 0.1])
    damping = 1e-10 if line_search else 1e-6
    exact = shooting.levenberg_marquardt(_nonlinear, z0, shooting.LevenbergMarquardt(
        initial_damping=damping, line_search=line_search, tol=1e-12), fun_and_jac)
    jax.block_until_ready(exact.z)
    exact_calls, calls[:] = len(calls), []
    broyden = shooting.levenberg_marquardt(_nonlinear, z0, shooting.LevenbergMarquardt(
        initial_damping=damping, line_search=line_search, tol=1e-12, broyden=8), fun_and_jac)
    jax.block_until_ready(broyden.z)
    assert int(exact.result) == int(broyden.result) == shooting.RESULTS.successful
    assert float(jnp.max(jnp.abs(_nonlinear(broyden.z)))) <= 1e-12
    assert float(jnp.max(jnp.abs(broyden.z - exact.z))) <= 1e-10
    # Exact mode: one full Jacobian per trial.  Broyden: the guess's, then updates (and a
    # refresh where an updated Jacobian's trial is rejected): fewer than its trials.
    assert exact_calls == int(exact.iterations) + 1
    assert 1 <= len(calls) < int(broyden.iterations) + 1


def test_broyden_with_the_exact_jacobian_of_a_linear_system_is_newton():
    # The update of an exact Jacobian of a linear map is zero: one step, as without it.
    fun = lambda z: A @ z - B  # noqa: E731
    solver = shooting.LevenbergMarquardt(initial_damping=1e-14, broyden=8)
    root = shooting.levenberg_marquardt(fun, jnp.zeros(3), solver, lambda z: (fun(z), A))
    assert int(root.result) == shooting.RESULTS.successful
    assert int(root.iterations) == 1


@pytest.mark.parametrize("options", [dict(broyden=-1), dict(broyden=2.5), dict(broyden=4, stall_trials=5),
                                     dict(broyden=4, lazy_jacobian=True)])
def test_bad_broyden_options_are_refused(options):
    with pytest.raises(ValueError, match="broyden"):
        shooting.LevenbergMarquardt(**options)
