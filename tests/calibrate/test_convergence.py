"""One convergence test for every method: the optimality gap, and what a polish gains."""

import numpy as np
import pytest

from calibrate.arm import ArmModel
from calibrate.fit import pose_weights, run_calibration
from calibrate.params import N_PARAMS, nominal_vector, tolerance_vector
from calibrate.problem import SCALE, Problem
from calibrate.simulate import capture_plan, perturbed_arm, simulate_poses
from calibrate.solvers import CONVERGENCE_TOL, SEARCH_SIGMAS, solve, solve_lm
from calibrate.station import StationConfig

STATION = StationConfig()
NOMINAL = nominal_vector(STATION)


@pytest.fixture(scope="module")
def problem():
    rng = np.random.default_rng(8)
    true = perturbed_arm(STATION, rng)
    counts, targets = simulate_poses(true, STATION, capture_plan(STATION, 24, rng), rng)
    idx = np.array([0, 1, 2, 4, 5, 6, 7, 8, 9, 12, 13, 14])  # what the full set identifies
    weights = pose_weights(ArmModel.nominal(STATION), counts, STATION.calibration.tip_sigma_m)
    tol_x = tolerance_vector(STATION)[idx] * SCALE[idx]
    return Problem(counts, targets, NOMINAL, idx, STATION.encoders.signs, 1024, weights, tol_x)


@pytest.mark.parametrize("method", ["pso", "ga", "qpso", "sapso"])
@pytest.mark.parametrize("settings", [{"iterations": 15, "gap_tol": None}, {}])  # a short fixed run; the defaults
def test_the_flag_agrees_with_what_a_polish_gains(problem, method, settings):
    res = solve(method, problem, np.random.default_rng(1), **settings)
    fine = solve_lm(problem, x0=res.x)
    gain = (res.cost - fine.cost) / res.cost
    # the gap is the decrease a Gauss-Newton step predicts: for the arm's nearly
    # quadratic cost it is what lm then finds
    assert res.optimality_gap == pytest.approx(gain, rel=0.2, abs=1e-9)
    assert res.converged == (res.optimality_gap < CONVERGENCE_TOL)
    if res.converged:
        assert gain < 2 * CONVERGENCE_TOL
    else:
        assert gain > 0.5 * CONVERGENCE_TOL and "not converged" in res.message


def test_lm_and_polished_runs_are_converged(problem):
    lm = solve("lm", problem, np.random.default_rng(0))
    assert lm.converged and lm.optimality_gap < 1e-10
    short = solve("pso", problem, np.random.default_rng(0), iterations=15, polish=True)
    assert short.converged and short.cost == pytest.approx(lm.cost, rel=1e-9)


def test_search_space_comes_from_the_tolerances(problem):
    """Swarm boxes span several tolerances: lm's optimum lies well inside them."""
    lm = solve("lm", problem, np.random.default_rng(0))
    half = SEARCH_SIGMAS * problem.prior_sigma
    assert np.all(np.abs(lm.x - problem.x_prior) < half)
    assert np.all(half[problem.scale == 1000.0] == pytest.approx(SEARCH_SIGMAS * 5.0))  # mm


def test_a_method_that_stops_on_a_bound_says_so(problem):
    """A box too narrow for the arm (±0.05 tolerance) pins the swarm on it."""
    x0 = problem.x_prior
    narrow = (x0 - 0.05 * problem.prior_sigma, x0 + 0.05 * problem.prior_sigma)
    res = solve("qpso", problem, np.random.default_rng(2), bounds=narrow, space="physical", iterations=60)
    assert res.on_bound and "search bound" in res.message
    assert not res.converged


def test_the_report_carries_the_gap_and_names_the_bound():
    rng = np.random.default_rng(4)
    true = perturbed_arm(STATION, rng)
    counts, targets = simulate_poses(true, STATION, capture_plan(STATION, 24, rng), rng)
    rep = run_calibration(counts, targets, STATION, method="lm", holdout=False)
    d = rep.to_dict()
    assert d["optimality_gap"] is not None and d["optimality_gap"] < CONVERGENCE_TOL and d["converged"]
    assert d["on_bound"] == [] and len(d["covariance"]) == N_PARAMS


def test_the_basis_jacobian_equals_the_analytic_one(problem):
    from calibrate.jacobian import tip_jacobian

    x = problem.x_prior + 0.3 * problem.prior_sigma
    params = problem.params_of(x)
    analytic = tip_jacobian(params, problem.counts, problem.signs)[:, :, problem.free_idx]
    analytic = -(analytic * (1000.0 / problem.scale)).reshape(-1, len(problem.free_idx))
    np.testing.assert_allclose(problem.jacobian_mm(x), analytic, rtol=1e-8, atol=1e-9)
    tips = ArmModel.of(params, STATION).tip_m(problem.counts)
    np.testing.assert_allclose(problem.residuals_mm(x), ((problem.targets_m - tips) * 1000).ravel(), atol=1e-9)
