"""Honest uncertainty, on many simulated arms.

Every test here draws arms with manufacturing errors (calibrate.simulate),
fits them with the default calibration (whitened residuals, tolerance
priors), and checks what the calibration *says* against what is *true*:
the parameters' and the tip predictions' ±1.96 sigma cover the truth about
95 % of the time.  Everything is vectorised over poses; each test runs in a
few seconds.
"""

import numpy as np
import pytest

from calibrate.arm import ArmModel, prior_covariance
from calibrate.fit import FitOptions, run_calibration
from calibrate.params import INDEX, PARAM_NAMES, nominal_vector
from calibrate.simulate import capture_plan, perturbed_arm, simulate_poses
from calibrate.station import StationConfig

STATION = StationConfig()
NOMINAL = nominal_vector(STATION)


def _expected(true):
    """What the identified parameters stand for: d2 carries d2 + d3 + de, and
    alpha3, d3, de are held at nominal."""
    exp = true.copy()
    exp[INDEX["d2"]] = true[INDEX["d2"]:INDEX["de"] + 1].sum() - NOMINAL[INDEX["d3"]] - NOMINAL[INDEX["de"]]
    return exp


@pytest.fixture(scope="module")
def many_fits():
    """150 arms, 24 well-spread poses each, with 30 fresh poses to predict."""
    out = []
    for seed in range(150):
        rng = np.random.default_rng([seed, 5])
        true = perturbed_arm(STATION, rng)
        counts, targets = simulate_poses(true, STATION, capture_plan(STATION, 24, rng), rng)
        rep = run_calibration(counts, targets, STATION, FitOptions(holdout=False))
        fresh = simulate_poses(true, STATION, capture_plan(STATION, 30, rng), rng)
        out.append((true, rep, fresh))
    return out


@pytest.mark.slow
def test_parameter_coverage_is_about_95_percent(many_fits):
    z = np.array([np.where(rep.identified, (rep.estimated - _expected(true)) / rep.std, np.nan)
                  for true, rep, _ in many_fits])
    covered = {}
    for i, name in enumerate(PARAM_NAMES):
        col = z[:, i][np.isfinite(z[:, i])]
        if len(col) == len(many_fits):  # identified in every set
            covered[name] = float(np.mean(np.abs(col) < 1.96))
    assert set(covered) == {"alpha0", "alpha1", "alpha2", "a0", "a1", "a2", "a3", "d1", "d2",
                            "zero1", "zero2", "zero3"}
    assert all(0.90 <= c <= 0.99 for c in covered.values()), covered
    assert 0.93 <= np.mean(list(covered.values())) <= 0.97, covered


def test_tip_prediction_coverage_is_about_95_percent(many_fits):
    """Parameter covariance plus the fresh reading's own quantisation."""
    ratios = []
    for _, rep, (counts, targets) in many_fits:
        arm = ArmModel.of(rep.estimated, STATION)
        ratios.append((targets - arm.tip_m(counts)) / arm.tip_uncertainty_m(counts, rep.covariance))
    covered = float(np.mean(np.abs(np.concatenate(ratios)) < 1.96))
    # the quantisation share is a sum of uniform errors: a little more than 95 % lies within 1.96 sigma
    assert 0.93 <= covered <= 0.99, covered


def test_the_nominal_arm_uncertainty_is_the_prior_and_covers_its_real_error():
    """What armcal predict --nominal and armcal measure before a calibration say."""
    cov = prior_covariance(STATION)
    nominal = ArmModel.nominal(STATION)
    errs, us, qs = [], [], []
    for seed in range(40):
        rng = np.random.default_rng([seed, 6])
        true = perturbed_arm(STATION, rng)
        counts, targets = simulate_poses(true, STATION, capture_plan(STATION, 30, rng), rng)
        errs.append(targets - nominal.tip_m(counts))
        us.append(nominal.tip_uncertainty_m(counts, cov))
        qs.append(nominal.tip_uncertainty_m(counts, None))  # quantisation alone: the old ±
    err, u, q = (np.concatenate(a) for a in (errs, us, qs))
    assert np.mean(np.abs(err) < 1.96 * u) >= 0.95
    assert np.mean(np.abs(err) < 1.96 * q) < 0.6  # the old ± covered the nominal arm's error far too rarely


def test_zeros_carry_no_half_count_bias(many_fits):
    """A count reads as the centre of its bin: the fitted zeros are the physical mounting."""
    dz = np.array([rep.estimated[12:15] - true[12:15] for true, rep, _ in many_fits])
    half = 0.5 * 360 / 1024
    assert np.all(np.abs(dz.mean(axis=0)) < 0.2 * half)  # reading the bin's lower edge gave a bias of one half


def test_data_fraction_and_identified(many_fits):
    _, rep, _ = many_fits[0]
    assert np.all(rep.data_fraction[rep.identified] >= 0.9)
    assert np.all(rep.data_fraction[~rep.fitted] == 0.0)
    d = rep.to_dict()
    for name in PARAM_NAMES:
        assert 0.0 <= d["parameters"][name]["data_fraction"] <= 1.0
