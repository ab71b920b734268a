"""The nightly job on a station larger than a fit reads: the sample, the guard over every pose,
and the rule that flagged poses block promotion only when they moved the fit."""

import numpy as np
import pytest
from support import simulated_records

import calibrate.sample
from calibrate.errors import CalibrationError
from calibrate.station import StationConfig
from daq.nightly.promotion import OutlierGuard, parameter_shift_sigma
from daq.nightly.run import calibrate_and_promote
from daq.store.storage import open_store

STATION = StationConfig()
LOCATIONS, COPIES = 36, 3


@pytest.fixture(scope="module")
def large(tmp_path_factory, true_arm_params):
    """A night on 36 locations taken 3 times each, one pose mis-tagged (another location's hole
    and height), fitted with a limit of 2 poses a location: (result, the mis-tagged pose's id)."""
    path = tmp_path_factory.mktemp("sample") / "armcal.sqlite"
    recs = simulated_records(true_arm_params, LOCATIONS, seed=2) * COPIES
    wrong = recs[0].model_copy(update={k: getattr(recs[1], k) for k in ("hole", "height_mm", "x_m", "y_m", "z_m")})
    with open_store(path) as store:
        store.import_poses(recs)
        (bad,) = store.add_poses([wrong])
    limit = calibrate.sample.FIT_MAX_POSES
    calibrate.sample.FIT_MAX_POSES = 2 * LOCATIONS
    try:
        with open_store(path) as store:
            res = calibrate_and_promote(store, STATION)
            cal = store.calibration(res.calibration_id)
    finally:
        calibrate.sample.FIT_MAX_POSES = limit
    return res, cal, bad


@pytest.fixture(scope="module")
def true_arm_params():
    from calibrate.simulate import perturbed_arm

    return perturbed_arm(STATION, np.random.default_rng(11))


@pytest.mark.timeout(120)
def test_the_fit_reads_a_sample_that_keeps_every_location_and_says_so(large):
    res, cal, _ = large
    assert res.record.fit.n_poses == cal.n_poses == 2 * LOCATIONS
    assert any("stratified sample of 72 of the 109 poses" in note for note in res.record.fit.notes)


@pytest.mark.timeout(120)
def test_every_pose_is_judged_and_a_flagged_one_blocks_only_when_it_moved_the_fit(large):
    res, cal, bad = large
    assert bad in [o.pose_id for o in res.outliers]  # judged whether it was fitted or not
    fitted = bad in cal.pose_ids
    assert (res.outlier_shift_sigma > 0) == fitted  # a pose left out of the fit cannot move it
    blocks = res.outlier_shift_sigma > OutlierGuard().blocking_shift_sigma
    assert (res.decision.code.value == "outliers") == blocks
    assert (res.exit_code == CalibrationError.exit_code) == (blocks or res.decision.needs_a_person)
    if not blocks:
        assert "too few to move the fit" in res.log_line()


def test_the_shift_is_measured_in_the_fit_s_standard_uncertainties():
    cov = np.diag([4.0, 1.0, 9.0])
    fitted = np.array([True, True, False])
    base = np.zeros(3)
    assert parameter_shift_sigma(base, base, cov, fitted) == 0.0
    assert parameter_shift_sigma(base, np.array([2.0, 0.0, 100.0]), cov, fitted) == pytest.approx(1.0)
    assert parameter_shift_sigma(base, np.array([2.0, 1.0, 0.0]), cov, fitted) == pytest.approx(np.sqrt(2.0))
    correlated = np.array([[1.0, 0.9], [0.9, 1.0]])  # along the correlation: cheaper than across it
    along = parameter_shift_sigma(np.zeros(2), np.ones(2), correlated, np.ones(2, bool))
    across = parameter_shift_sigma(np.zeros(2), np.array([1.0, -1.0]), correlated, np.ones(2, bool))
    assert along < np.sqrt(2.0) < across
