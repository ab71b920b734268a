"""The encoders' harmonic terms: the fit's parameter block, the rule that adds them, the model that measures with them."""

import numpy as np
import pytest

from calibrate.arm import ArmModel
from calibrate.encoder_model import EncoderProblem, EncoderTerms
from calibrate.encoder_select import MIN_LOCATIONS, Gate, skip_reason, term_price
from calibrate.errors import InputError
from calibrate.fit import run_calibration
from calibrate.options import FitOptions
from calibrate.params import N_PARAMS, nominal_vector
from calibrate.problem import Problem
from calibrate.simulate import EncoderHarmonics, capture_plan, perturbed_arm, simulate_poses
from calibrate.station import StationConfig
from calibrate.worst_case import worst_tip_error_bound_mm
from daq.nightly.measure import measurement
from daq.store.record import FitRecord

STATION = StationConfig()
TRUE = perturbed_arm(STATION, np.random.default_rng(81))
HARMONIC = EncoderHarmonics.one_joint(3, 0.45, 130.0)
TERMS = ((3, 1), (2, 2))


@pytest.fixture(scope="module")
def poses():
    plan = capture_plan(STATION, 24, np.random.default_rng(82))
    return simulate_poses(TRUE, STATION, plan, np.random.default_rng(83), encoder_error=HARMONIC)


def _problem(poses, terms=()):
    counts, targets = poses
    enc = STATION.encoders
    return EncoderProblem(counts.astype(float), targets, nominal_vector(STATION), np.arange(N_PARAMS), enc.signs,
                          enc.counts_per_turn, None, np.ones(N_PARAMS), terms=terms)


def test_without_terms_it_is_the_base_problem_exactly(poses):
    mine = _problem(poses)
    base = Problem(mine.counts, mine.targets_m, mine.base, mine.free_idx, mine.signs, mine.counts_per_turn,
                   None, mine.prior_sigma)
    x = base.x_of(TRUE)
    assert np.array_equal(mine.residuals(x), base.residuals(x))
    assert np.array_equal(mine.jacobian(x), base.jacobian(x))


def test_the_terms_jacobian_is_the_residuals_derivative(poses):
    problem = _problem(poses, TERMS)
    x = np.concatenate([problem.x_of(TRUE)[: N_PARAMS], [0.3, -0.2, 0.1, 0.05]])
    jac = problem.jacobian_mm(x)
    step = 1e-5
    for j in range(N_PARAMS, len(x)):
        dx = np.zeros_like(x)
        dx[j] = step
        numeric = (problem.residuals_mm(x + dx) - problem.residuals_mm(x - dx)) / (2 * step)
        assert np.max(np.abs(numeric - jac[:, j])) < 1e-6 * max(1.0, np.max(np.abs(numeric)))


def test_the_arm_measures_with_the_terms_as_the_fit_predicts(poses):
    problem = _problem(poses, TERMS)
    coefficients = np.array([0.3, -0.2, 0.1, 0.05])
    x = np.concatenate([problem.x_of(TRUE)[: N_PARAMS], coefficients])
    terms = EncoderTerms(TERMS, coefficients, signs=STATION.encoders.signs)
    arm = ArmModel.of(TRUE, STATION, terms)
    fit_tip = problem.targets_m - problem.residuals_mm(x).reshape(-1, 3) * 1e-3
    assert np.max(np.abs(arm.tip_m(problem.counts) - fit_tip)) < 1e-9
    # and the counts of a corrected angle read back within the chip's truncation
    angles = arm.angles_deg(problem.counts)
    assert np.array_equal(arm.counts_of(angles), problem.counts.astype(int))


def test_the_terms_are_stored_and_reloaded_with_the_calibration_and_widen_its_bound():
    cross = np.zeros((N_PARAMS, 2))
    cross[12, 0] = 1e-4
    terms = EncoderTerms(((3, 1),), [0.2, -0.3], [[0.01, 0.0], [0.0, 0.02]], cross, STATION.encoders.signs)
    record = FitRecord.model_validate({"encoder_terms": terms.to_dict()})
    back = record.encoder
    assert back is not None and back.terms == terms.terms
    assert np.array_equal(back.coefficients_deg, terms.coefficients_deg)
    assert np.array_equal(back.covariance_deg2, terms.covariance_deg2)
    assert np.array_equal(back.cross_covariance, terms.cross_covariance)
    assert FitRecord.model_validate({}).encoder is None
    cov = np.diag(np.full(N_PARAMS, 1e-10))
    assert (worst_tip_error_bound_mm(TRUE, cov, STATION, n_samples=500, encoder=terms)
            > worst_tip_error_bound_mm(TRUE, cov, STATION, n_samples=500))
    m = measurement([500, 300, 700], TRUE, cov, STATION, "calibration 1", back)
    assert list(m.tip_m) == pytest.approx(ArmModel.of(TRUE, STATION, terms).tip_m([500, 300, 700]).tolist(), abs=1e-12)
    plain = measurement([500, 300, 700], TRUE, cov, STATION, "calibration 1")
    assert m.tip_m != plain.tip_m and sum(m.sigma_calibration_m) > sum(plain.sigma_calibration_m)


def test_a_stored_record_that_does_not_fit_says_so():
    with pytest.raises(InputError, match="encoder terms"):
        EncoderTerms.from_dict({"terms": [[4, 1]], "coefficients_deg": [0.0, 0.0]})
    with pytest.raises(InputError, match="encoder terms"):
        EncoderTerms.from_dict({"coefficients_deg": [0.0]})


def test_the_rule_never_adds_a_term_at_twelve_poses_however_large_the_harmonic():
    plan = capture_plan(STATION, 12, np.random.default_rng(84))
    counts, targets = simulate_poses(TRUE, STATION, plan, np.random.default_rng(85),
                                     encoder_error=EncoderHarmonics.one_joint(3, 0.5, 0.0))
    report = run_calibration(counts, targets, STATION, FitOptions(holdout=False))
    assert report.encoder is None
    assert report.encoder_selection["skipped"] == f"12 locations (at least {MIN_LOCATIONS} needed)"
    assert report.encoder_selection["trials"] == []


def test_the_bound_allows_for_the_harmonics_the_poses_cannot_hold():
    plan = capture_plan(STATION, 40, np.random.default_rng(86))
    counts, targets = simulate_poses(TRUE, STATION, plan, np.random.default_rng(87))
    report = run_calibration(counts, targets, STATION, FitOptions(holdout=False))
    assert report.encoder is None  # an ordinary arm carries no term
    assert any(n.startswith("encoder terms the poses cannot separate from the zeros and lengths: joint 1, "
                            "first harmonic") for n in report.notes)
    assert (report.volume_uncertainty_mm["max_k2"]
            > worst_tip_error_bound_mm(report.estimated, report.covariance, STATION))


def test_the_rules_price_and_when_it_does_not_apply(poses):
    assert term_price() == pytest.approx(2 * np.log(6 / 1e-3))
    problem = _problem(poses)
    assert skip_reason(problem, Gate(60)) == ""
    assert skip_reason(problem, Gate(60, "pso")) == "method pso fits the 15 parameters only"
    assert skip_reason(problem, Gate(60, weighting="none")) == "the unweighted fit has no χ² to judge them by"
    assert skip_reason(problem, Gate(60, enabled=False)) == "turned off in the fit's options"
    assert skip_reason(problem, Gate(60, named="noise")) == ""
    assert skip_reason(problem, Gate(60, named="probe_changed")) == "the fit without them is probe_changed"
    held_zeros = EncoderProblem(problem.counts, problem.targets_m, problem.base, np.arange(12))
    assert skip_reason(held_zeros, Gate(60)) == "the encoder zeros are not fitted"
