"""Multi-start: perturbed guesses per pair in one vmapped batch, the best extremal kept."""

import numpy as np

from ffjax import solution as fs
from ffjax.multistart import solve_multistart
from ffjax.system import planar2

SYSTEM = planar2()
CONFIG = fs.SingleShooting(steps=100, reference_steps=50)


def test_multistart_keeps_the_best_converged_extremal():
    # Batch of 4 starts for one pair: the compiled batch-4 stages of the solver tests.
    ms = solve_multistart(SYSTEM, np.array([[0.5, 0.3]]), np.array([[0.8, 0.6]]), 4.0, n_starts=4, spread=0.2,
                          seed=1, solver=CONFIG)
    assert ms.n_converged_starts[0] >= 1
    assert ms.n_extremals[0] >= 1
    assert ms.best_cost[0] <= ms.default_cost[0]
    best = ms.best.to_dicts()[0]
    assert best["converged"] and best["residual"] <= 1e-9
    assert best["cost_optimal"] == ms.best_cost[0]
    assert best["path"] == ("multi_start" if ms.improved[0] else "single_shooting")
