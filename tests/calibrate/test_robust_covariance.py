"""A robust fit's covariance is Huber's sandwich, on hand-made data.

The robust loss solves ``sum psi(r_i) J_i = 0``: a pose it sets aside carries
no information, and its bounded pull is an error of the fit.  For the linear
loss the sandwich is the ordinary covariance.
"""

import numpy as np
import pytest

from calibrate.fit import FitOptions, _covariance, _robust_sandwich, _setup, _solve
from calibrate.simulate import capture_plan, perturbed_arm, simulate_poses
from calibrate.solver_base import loss_derivatives
from calibrate.station import StationConfig
from calibrate.volume import volume_uncertainty_mm

STATION = StationConfig()


@pytest.mark.parametrize("loss", ["linear", "soft_l1", "huber"])
def test_psi_is_the_weighted_residual_and_its_slope_the_derivative(loss):
    r = np.array([-7.0, -2.5, -0.3, 0.0, 0.4, 1.9, 6.0])
    rho1, psi, dpsi = loss_derivatives(r, loss, 2.0)
    assert np.allclose(psi, rho1 * r)
    h = 1e-6
    numeric = (loss_derivatives(r + h, loss, 2.0)[1] - loss_derivatives(r - h, loss, 2.0)[1]) / (2 * h)
    assert np.allclose(dpsi, numeric, atol=1e-6)


def _fitted(loss: str, n: int = 60, jitter: float = 0.0, mistag: int = 0, seed: int = 3):
    rng = np.random.default_rng(seed)
    true = perturbed_arm(STATION, rng)
    counts, targets = simulate_poses(true, STATION, capture_plan(STATION, n, rng), rng, jitter_counts=jitter)
    targets[:mistag, 0] += STATION.plate.pitch_m  # tagged one hole along x
    options = FitOptions(loss=loss, holdout=False)
    setup = _setup(counts, targets, STATION, options)
    res = _solve(setup, setup.problem, options, np.random.default_rng(0))
    return setup.problem, res, counts, targets


def test_the_sandwich_is_the_ordinary_covariance_for_the_linear_loss():
    # jitter above quantisation: the residuals' variance per dof is above 1, so the scale is the data's
    problem, res, _, _ = _fitted("linear", jitter=0.6)
    r = problem.residuals(res.x)[: 3 * problem.n_poses]
    dof = r.size - len(problem.free_idx)
    s2 = float(r @ r) / dof
    sigma = 1.4826 * np.median(np.abs(r))
    assert s2 > 1.2 and np.all(np.abs(r) <= 5 * sigma)  # no coordinate left out of the ordinary scale
    _, _, ordinary = _covariance(problem, res.x)
    sandwich = _robust_sandwich(problem, res.x, "linear", 1.0, dof, weighted=True)
    assert np.allclose(sandwich, ordinary, rtol=1e-9, atol=1e-15)
    jtj, _, _ = problem.normal_equations(res.x)
    assert np.allclose(ordinary, s2 * np.linalg.inv(jtj), rtol=1e-8)
    # a robust loss whose threshold no residual reaches is the linear loss
    _, _, wide = _covariance(problem, res.x, loss="soft_l1", f_scale=1e6)
    assert np.allclose(wide, ordinary, rtol=1e-6)


def test_clean_poses_give_the_robust_fit_about_the_least_squares_covariance():
    problem, res, _, _ = _fitted("soft_l1")
    linear = _covariance(problem, res.x)[0]
    robust = _covariance(problem, res.x, loss="soft_l1", f_scale=res.f_scale)[0]
    params = problem.params_of(res.x)
    ratio = volume_uncertainty_mm(params, robust, STATION)["max"] / volume_uncertainty_mm(params, linear, STATION)["max"]
    # the loss's small loss of efficiency on Gaussian-like residuals (a few per cent), never narrower
    # than the noise model allows
    assert 1.0 <= ratio < 1.15


def test_poses_the_robust_loss_sets_aside_carry_no_information():
    """6 of 60 poses tagged one hole off: the robust fit's ± is at least that of a least-squares fit of
    the 54 right ones alone (the least-squares covariance of all 60 counted the 6 in full)."""
    problem, res, counts, targets = _fitted("soft_l1", mistag=6)
    params = problem.params_of(res.x)
    _, psi_slope = loss_derivatives(problem.residuals(res.x), "soft_l1", res.f_scale)[1:]
    assert np.mean(psi_slope[:18]) < 0.2 < 0.7 < np.mean(psi_slope[18:3 * 60])  # the loss set the 6 aside
    robust = _covariance(problem, res.x, loss="soft_l1", f_scale=res.f_scale)[0]
    options = FitOptions(holdout=False)
    setup = _setup(counts[6:], targets[6:], STATION, options)
    clean_res = _solve(setup, setup.problem, options, np.random.default_rng(0))
    clean = _covariance(setup.problem, clean_res.x)[0]
    assert (volume_uncertainty_mm(params, robust, STATION)["max"]
            >= volume_uncertainty_mm(params, clean, STATION)["max"])
