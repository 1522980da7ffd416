"""ffjax: optimal trajectory planning of free-floating space manipulators in JAX.

The library never changes ``jax_enable_x64``; entry points (the CLI, benchmarks,
notebooks, tests) enable float64.
"""

from ffjax import costs, multiple_shooting, wrench
from ffjax.free_time import solve_free_time
from ffjax.multistart import MultiStart, solve_multistart
from ffjax.ocp import Problem, hamiltonian, optimal_control, torque_norm
from ffjax.reference import StraightLine, reference, straight_line
from ffjax.shooting import RESULTS, LevenbergMarquardt, NewtonKrylov
from ffjax.solution import SingleShooting, Solution, Trajectory, solve
from ffjax.system import System, lemur4, make_system, planar2, preset

__all__ = [
    "costs", "multiple_shooting", "wrench", "solve_free_time", "MultiStart", "solve_multistart",
    "Problem", "hamiltonian", "optimal_control", "torque_norm",
    "StraightLine", "reference", "straight_line",
    "RESULTS", "LevenbergMarquardt", "NewtonKrylov",
    "SingleShooting", "Solution", "Trajectory", "solve",
    "System", "lemur4", "make_system", "planar2", "preset",
]
