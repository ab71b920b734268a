"""The nightly job on a station larger than a fit reads: the sample, the guard over every pose,
and a flagged pose left out of the fit when it is one of very many, blocking otherwise."""

import shutil

import numpy as np
import pytest
from support import simulated_records

import calibrate.sample
from calibrate.errors import CalibrationError
from calibrate.sample import fit_sample
from calibrate.simulate import perturbed_arm
from calibrate.station import StationConfig
from daq.nightly.promotion import DecisionCode, OutlierGuard, parameter_shift_sigma
from daq.nightly.run import calibrate_and_promote
from daq.store.storage import open_store

STATION = StationConfig()
LOCATIONS, COPIES = 36, 3  # 108 poses and the mis-tagged one: 109
LENIENT = OutlierGuard(leave_out_share=0.01)  # 1 in 109 is few enough to leave out


@pytest.fixture(scope="module")
def nights(tmp_path_factory):
    """One night on 36 locations taken 3 times each, one pose mis-tagged (another location's
    hole and height), with a fit limit of 2 poses a location, under the default guard and a
    lenient one (each on its own copy): {guard: (result, its calibration, store path)}, the
    mis-tagged pose's id, and the rows the first fit sampled."""
    folder = tmp_path_factory.mktemp("sample")
    path = folder / "armcal.sqlite"
    recs = simulated_records(perturbed_arm(STATION, np.random.default_rng(11)), LOCATIONS, seed=2) * COPIES
    wrong = recs[0].model_copy(update={k: getattr(recs[1], k) for k in ("hole", "height_mm", "x_m", "y_m", "z_m")})
    with open_store(path) as store:
        store.poses.import_records(recs)
        (bad,) = store.poses.add_many([wrong])
    shutil.copyfile(path, folder / "lenient.sqlite")
    limit = calibrate.sample.FIT_MAX_POSES
    calibrate.sample.FIT_MAX_POSES = 2 * LOCATIONS
    out = {}
    try:
        with open_store(path) as store:
            poses = store.poses.columns()
            first_ids = set(poses.ids[fit_sample(poses.targets_m, poses.elbows, 0).rows].tolist())
        for name, guard, db in (("default", OutlierGuard(), path), ("lenient", LENIENT, folder / "lenient.sqlite")):
            with open_store(db) as store:
                res = calibrate_and_promote(store, STATION, guard=guard)
                out[name] = (res, store.calibrations.get(res.calibration_id), db)
    finally:
        calibrate.sample.FIT_MAX_POSES = limit
    return out, bad, first_ids


@pytest.mark.timeout(120)
def test_the_fit_reads_a_sample_that_keeps_every_location_and_says_so(nights):
    res, cal, _ = nights[0]["default"]
    assert res.record.fit.n_poses == cal.n_poses == 2 * LOCATIONS
    assert any("stratified sample of 72 of the 109 poses" in note for note in res.record.fit.notes)


@pytest.mark.timeout(120)
def test_a_flagged_pose_among_too_few_blocks_as_ever_whether_it_was_fitted_or_not(nights):
    out, bad, _ = nights
    res, _, db = out["default"]
    assert [o.pose_id for o in res.outliers] == [bad]  # judged whether it was in the sample or not
    assert res.decision.code is DecisionCode.OUTLIERS and res.exit_code == CalibrationError.exit_code
    assert res.left_out == [] and res.record.left_out_outliers == () and res.record.outlier_shift_sigma is None
    with open_store(db) as store:
        assert not store.poses.get(bad).excluded


@pytest.mark.timeout(120)
def test_one_among_enough_is_left_out_of_the_fit_named_and_the_night_goes_on(nights):
    out, bad, first_ids = nights
    res, cal, db = out["lenient"]
    assert [o.pose_id for o in res.left_out] == [o.pose_id for o in res.record.left_out_outliers] == [bad]
    assert res.outliers == [] and res.decision.code is not DecisionCode.OUTLIERS
    assert bad not in cal.pose_ids
    assert (res.record.outlier_shift_sigma > 0) == (bad in first_ids)  # a pose not fitted moved nothing
    line = res.log_line()
    assert "left out of the fit, not excluded" in line and f"pose {bad} (" in line
    with open_store(db) as store:
        assert not store.poses.get(bad).excluded  # the database as it was: a person decides


def test_how_many_flagged_poses_are_few_enough_to_leave_out():
    guard = OutlierGuard()
    assert guard.leaves_out(1, 1000) and guard.leaves_out(1, 1_000_000) and guard.leaves_out(1000, 1_000_000)
    assert not guard.leaves_out(1, 999) and not guard.leaves_out(1, 24) and not guard.leaves_out(0, 10**6)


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
