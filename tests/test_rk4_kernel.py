"""The RK4 kernel of many lanes (``ffjax.rk4_kernel``, run here in Pallas's interpreter)
integrates as ``ffjax.integrate.rk4`` does, under any depth of ``vmap``, and the shooting
residual and difference Jacobian through it equal the ``lax.scan`` ones."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ffjax import integrate, ocp, rk4_kernel, shooting
from ffjax import solution as fs
from ffjax.constant import Constant
from ffjax.ik import initial_state
from ffjax.system import planar2

SYSTEM = planar2()
STEPS = 12


@pytest.fixture(scope="module")
def problem():
    x0 = initial_state(SYSTEM, np.array([0.6, 0.4]))
    return fs.make_problem(SYSTEM, x0, jnp.array([0.8, 0.5]), 4.0)


def _lanes(problem, n, seed):
    rng = np.random.default_rng(seed)
    nx = problem.x0.shape[0]
    ys = np.concatenate([np.tile(np.asarray(problem.x0), (n, 1)), 0.003 * rng.normal(size=(n, nx))], axis=1)
    return jnp.asarray(ys), jnp.asarray(3.5 + rng.random(n))


def test_kernel_integrates_as_scan_rk4_at_any_vmap_depth(problem):
    program = rk4_kernel.lane_program(ocp.extremal_rhs, Constant(ocp.lane_free(problem)), 2 * problem.x0.shape[0],
                                      "float64")
    assert program is not None
    scalar = ocp.extremal_rhs_function(problem)
    ys, ts = _lanes(problem, 6, 0)  # 6 lanes: one block, padded
    scan = lambda y, t: integrate.rk4(scalar, y, 0.0, t, STEPS)  # noqa: E731
    kernel = lambda y, t: rk4_kernel.rk4_final(program, y, 0.0, t, STEPS, interpret=True)  # noqa: E731
    ref = jax.jit(jax.vmap(scan))(ys, ts)
    assert bool(jnp.all(jnp.isfinite(ref)))
    scale = float(jnp.max(jnp.abs(ref)))
    out = jax.jit(jax.vmap(kernel))(ys, ts)
    assert float(jnp.max(jnp.abs(out - ref))) <= 1e-13 * scale
    # Two levels of vmap, the time unbatched at the inner one: the lanes folded together.
    nested = jax.jit(jax.vmap(jax.vmap(kernel, in_axes=(0, None))))(ys.reshape(2, 3, -1), ts[:2])
    nested_ref = jax.vmap(jax.vmap(scan, in_axes=(0, None)))(ys.reshape(2, 3, -1), ts[:2])
    assert float(jnp.max(jnp.abs(nested - nested_ref))) <= 1e-13 * scale
    # One lane, no vmap.
    assert float(jnp.max(jnp.abs(kernel(ys[4], ts[4]) - ref[4]))) <= 1e-13 * scale


def test_shooting_residual_and_difference_jacobian_through_the_kernel(problem):
    nx = problem.n_state
    rng = np.random.default_rng(3)
    n_psi = ocp.terminal_function(problem, problem.x0).shape[0]
    z = jnp.asarray(np.concatenate([0.003 * rng.normal(size=nx), 0.01 * rng.normal(size=n_psi)]))
    r, jac = shooting.residual_and_jacobian(problem, z, STEPS, True)
    rk, jk = shooting.residual_and_jacobian(problem, z, STEPS, True, kernel="interpret")
    np.testing.assert_allclose(np.asarray(rk), np.asarray(r), rtol=0, atol=1e-13 * float(jnp.max(jnp.abs(r))))
    # forward differences of step 1e-7: rounding of the flow differences, amplified 1e7
    np.testing.assert_allclose(np.asarray(jk), np.asarray(jac), rtol=0, atol=1e-7 * float(jnp.max(jnp.abs(jac))))
    residual = shooting.shooting_residual(problem, z, STEPS, kernel="interpret")
    np.testing.assert_allclose(np.asarray(residual), np.asarray(r), rtol=0, atol=1e-13 * float(jnp.max(jnp.abs(r))))


def test_solver_option_is_checked():
    with pytest.raises(ValueError, match="rk4_kernel"):
        fs.SingleShooting(rk4_kernel="gpu")


@pytest.mark.parametrize("name", ["torque", "reaction_wrench", "burn"])
def test_kernel_lowers_to_triton_for_the_problems_a_gpu_default_meets(name):
    """``rk4_kernel="auto"`` (the default) runs the kernel on every GPU solve whose
    right-hand side scalarizes: the paper's cost, the largest builtin alternative and a
    thruster burn with a hard switch (a select on the time) must lower to Triton (for CUDA,
    from this CPU)."""
    from ffjax import costs
    from ffjax.wrench import ThrusterBurn

    cost = costs.BUILTIN.get(name, costs.torque_norm)
    wrench = ThrusterBurn(force=(0.1, 0.0, 0.0), t_on=1.0, t_off=2.0) if name == "burn" else ocp.no_wrench
    x0 = initial_state(SYSTEM, np.array([0.6, 0.4]))
    prob = fs.make_problem(SYSTEM, x0, jnp.array([0.8, 0.5]), 4.0, cost, None, None, wrench)
    n = 2 * x0.shape[0]
    program = rk4_kernel.lane_program(ocp.extremal_rhs, Constant(ocp.lane_free(prob)), n, "float64")
    assert program is not None
    lanes = jax.vmap(lambda y, t: rk4_kernel.rk4_final(program, y, 0.0, t, 4))
    lowered = jax.jit(lanes).trace(jnp.zeros((256, n)), jnp.ones(256)).lower(lowering_platforms=("cuda",))
    assert "ffjax_rk4" in lowered.as_text()


def test_lemur4_root_finders_keep_the_scan():
    """lemur4's state-costate right-hand side is over the scalar programs' operation limit:
    no kernel program, so ``integrate_extremal`` integrates it with ``lax.scan`` even where
    the kernel is asked for (the GPU default)."""
    from ffjax.system import lemur4

    spatial = lemur4()
    xs = initial_state(spatial, np.array([0.8, -0.1, 0.4]))
    ps = fs.make_problem(spatial, xs, jnp.array([0.8, -0.1, 0.6]), 4.0)
    lam0 = jnp.zeros(xs.shape[0])
    assert shooting._lane_program(ps, jnp.concatenate([ps.x0, lam0])) is None
    with_kernel = jax.make_jaxpr(lambda l0: shooting.integrate_extremal(ps, l0, 2, kernel=True))(lam0)
    assert "pallas_call" not in str(with_kernel)
