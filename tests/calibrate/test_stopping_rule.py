"""The swarms' stopping rule on a hand-made linear least-squares problem.

For residuals ``r = A x - b`` a Gauss-Newton step is exact, so the
optimality gap of a point is ``(cost - cost_min) / cost``, known in closed
form: the tests recompute, from the best cost the callback sees each
iteration, where the rule had to stop, and check that the run stopped
exactly there, whatever the swarm's random draws did.
"""

import numpy as np
import pytest

from calibrate.solver_base import CONVERGENCE_TOL, STATUS_MESSAGES, SolverStatus, finish_result
from calibrate.solvers import solve
from calibrate.swarm import (
    BUDGET_FACTOR,
    STOP_GAP,
    SWARM_SOLVERS,
    gap_check_interval,
    swarm_options,
)

A = np.array([[2.0, 0.3, 0.0], [0.0, 1.0, -0.4], [0.5, 0.0, 3.0], [1.0, 1.0, 1.0], [0.0, -2.0, 0.5]])
B = np.array([4.0, -1.0, 2.5, 3.0, 1.0])  # not in the range of A: the minimum cost is > 0
X_MIN = np.linalg.lstsq(A, B, rcond=None)[0]
COST_MIN = float(np.sum((A @ X_MIN - B) ** 2))
BATCH = {"pso": 40, "qpso": 41, "sapso": 100, "ga": 14}  # points each method evaluates an iteration
INITIAL = {"pso": 40, "qpso": 40, "sapso": 100, "ga": 16}  # and in its first swarm or population
CHECK = 2 * 3 + 1  # a check of the best point is counted as 2k + 1 evaluations


class LinearProblem:
    """What the swarms ask of a problem, for ``|A x - b|^2`` (nominal: x = 0)."""

    base = np.zeros(3)
    free_idx = np.arange(3)

    def x_of(self, params):
        return np.asarray(params, float)

    def residuals(self, x):
        return A @ x - B

    def jacobian(self, x):
        return A

    def cost(self, x):
        r = self.residuals(x)
        return float(r @ r)

    def swarm_cost(self, xs):
        r = np.atleast_2d(xs) @ A.T - B
        return np.sum(r * r, axis=1)

    def normal_equations(self, x):
        r = self.residuals(x)
        return A.T @ A, A.T @ r, float(r @ r)


WIDE = (np.full(3, -50.0), np.full(3, 50.0))


def _gap(cost):
    return (cost - COST_MIN) / cost


def _expected_stop(best, every, gap_tol, budget):
    """(iteration at which the rule stops, checks made, stopped by the gap) from
    the best cost after each iteration: a check every ``every`` iterations
    when the best has improved since the last check."""
    checked, checks = np.inf, 0
    for k, c in enumerate(best, start=1):
        if k % every == 0 and c < checked:
            checked, checks = c, checks + 1
            if _gap(c) < gap_tol:
                return k, checks, True
    return budget, checks, False


@pytest.mark.parametrize("method", sorted(SWARM_SOLVERS))
@pytest.mark.parametrize("gap_tol", [1e-2, STOP_GAP])
def test_a_swarm_stops_at_the_first_check_below_the_gap(method, gap_tol):
    best = []
    res = SWARM_SOLVERS[method](LinearProblem(), np.random.default_rng(0), WIDE,
                                lambda k, c: best.append(c), swarm_options(method, iterations=60, gap_tol=gap_tol))
    budget = BUDGET_FACTOR * 60
    stop, checks, by_gap = _expected_stop(best, gap_check_interval(60), gap_tol, budget)
    assert res.iterations == stop == len(best)
    assert res.evaluations == INITIAL[method] + BATCH[method] * stop + CHECK * checks
    assert res.optimality_gap == pytest.approx(_gap(res.cost), rel=1e-6, abs=1e-12)
    if by_gap:
        assert res.optimality_gap < gap_tol and "stopped: optimality gap" in res.message
    else:
        assert "budget of 180 spent" in res.message


@pytest.mark.parametrize("method", sorted(SWARM_SOLVERS))
def test_an_optimum_outside_the_bounds_spends_the_whole_budget(method):
    """With the minimum outside the box every point's gap stays large: the run
    goes past its schedule to the budget, and says so."""
    narrow = (X_MIN - 3.0, X_MIN - 2.0)
    res = SWARM_SOLVERS[method](LinearProblem(), np.random.default_rng(1), narrow, None,
                                swarm_options(method, iterations=20, max_iterations=70, space="physical"))
    assert res.iterations == 70 and len(res.history) == 70
    assert not res.converged and res.optimality_gap > 0.5
    assert "budget of 70 spent, schedule 20" in res.message


@pytest.mark.parametrize("method", sorted(SWARM_SOLVERS))
def test_without_the_rule_a_swarm_runs_its_schedule_exactly(method):
    res = SWARM_SOLVERS[method](LinearProblem(), np.random.default_rng(2), WIDE, None,
                                swarm_options(method, iterations=25, gap_tol=None))
    assert res.iterations == 25 and res.evaluations == INITIAL[method] + BATCH[method] * 25
    assert "stopped" not in res.message and "budget" not in res.message


def test_ten_checks_over_a_schedule_and_the_rule_stops_inside_the_test():
    assert [gap_check_interval(n) for n in (400, 800, 108, 60, 5)] == [40, 80, 11, 6, 1]
    assert STOP_GAP < CONVERGENCE_TOL  # a stopped run passes the convergence test with a margin


@pytest.mark.parametrize("bad", [{"iterations": 0}, {"iterations": 10, "max_iterations": 5},
                                 {"iterations": 10, "gap_tol": 0.0}])
def test_bad_settings_are_refused(bad):
    with pytest.raises(ValueError):
        SWARM_SOLVERS["pso"](LinearProblem(), np.random.default_rng(0), WIDE, None, swarm_options("pso", **bad))


def test_the_outcome_is_a_status_code_and_its_words_come_from_the_table():
    """scipy's pattern: a program reads ``status``; ``message`` is the method's own words and the
    status's words from STATUS_MESSAGES, composed once and never parsed back (a polish replaces
    the gap's words, it does not add a second)."""
    at_min = finish_result(LinearProblem(), solve("pso", LinearProblem(), np.random.default_rng(1), WIDE,
                                                  iterations=30, gap_tol=1e-2), WIDE)
    assert at_min.status in (SolverStatus.CONVERGED, SolverStatus.NOT_CONVERGED)
    assert at_min.converged is (at_min.status is SolverStatus.CONVERGED)
    words = STATUS_MESSAGES[at_min.status].format(gap=at_min.optimality_gap, tol=CONVERGENCE_TOL)
    assert at_min.message == f"{at_min.stop_message}; {words}"
    polished = solve("pso", LinearProblem(), np.random.default_rng(1), WIDE, iterations=30, gap_tol=1e-2,
                     polish=True)
    assert polished.status is SolverStatus.CONVERGED and polished.message.count("; optimality gap") == 1
    assert polished.stop_message.startswith("pso: ") and "; polished by lm (" in polished.stop_message
    assert polished.message.endswith(STATUS_MESSAGES[SolverStatus.CONVERGED].format(
        gap=polished.optimality_gap, tol=CONVERGENCE_TOL))
