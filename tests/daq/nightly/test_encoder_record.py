"""A calibration that carries an encoder harmonic: stored with it by the nightly job, reloaded from the database, measured with."""

import datetime as dt

import numpy as np
import pytest
from support import simulated_records

from calibrate.arm import ArmModel
from calibrate.simulate import EncoderHarmonics, capture_plan, perturbed_arm, simulate_poses
from calibrate.station import StationConfig
from daq.nightly.run import calibrate_and_promote
from daq.store.storage import open_store

STATION = StationConfig()
TRUE = perturbed_arm(STATION, np.random.default_rng(91))
HARMONIC = EncoderHarmonics.one_joint(3, 0.45, 40.0)


@pytest.fixture(scope="module")
def stored(tmp_path_factory):
    db = tmp_path_factory.mktemp("enc") / "station.sqlite"
    with open_store(db) as store:
        store.poses.import_records(simulated_records(TRUE, 60, 92, STATION, encoder_error=HARMONIC))
        result = calibrate_and_promote(store, STATION)
    with open_store(db, create=False) as store:  # reopened: what a later command reads
        return result, store.calibrations.active(), db


def test_the_nightly_job_stores_the_terms_and_a_reopened_store_gives_them_back(stored):
    result, active, _ = stored
    assert result.promoted and active is not None
    terms = active.record.fit.encoder
    fitted = result.report.encoder
    assert terms is not None and fitted is not None and terms.terms == fitted.terms == ((3, 1),)
    assert np.allclose(terms.coefficients_deg, fitted.coefficients_deg, rtol=0, atol=1e-12)
    assert np.allclose(terms.covariance_deg2, fitted.covariance_deg2, rtol=0, atol=1e-15)
    (amplitude, phase), = terms.amplitude_phase_deg()
    # judged by the fit's own standard error (within 4), not a margin a seed may or may not leave
    (amplitude_sd,) = terms.amplitude_std_deg()
    assert abs(amplitude - 0.45) <= 4 * amplitude_sd and abs((phase - 40.0 + 180) % 360 - 180) < 25


def test_the_stored_model_measures_with_the_terms(stored):
    _, active, _ = stored
    arm = ArmModel.of(np.asarray(active.values, float), STATION, active.record.fit.encoder)
    plan = capture_plan(STATION, 30, np.random.default_rng(94))
    counts, targets = simulate_poses(TRUE, STATION, plan, np.random.default_rng(95), encoder_error=HARMONIC)
    with_terms = np.linalg.norm(arm.tip_m(counts) - targets, axis=1)
    without = np.linalg.norm(ArmModel.of(arm.params, STATION).tip_m(counts) - targets, axis=1)
    assert np.sqrt(np.mean(with_terms**2)) < np.sqrt(np.mean(without**2))


def _verification_poses(db):
    """The check locations in both elbows, read by the true arm with its harmonic, stored once as
    verification poses (plan, counts, holes' centres)."""
    from daq.nightly.check import check_locations
    from daq.store.storage import PoseRecord

    plan = [(h, z, e) for h, z in check_locations(STATION) for e in ("up", "down")]
    counts, targets = simulate_poses(TRUE, STATION, plan, np.random.default_rng(96), encoder_error=HARMONIC)
    with open_store(db) as store:
        if not store.poses.rows(purpose="verification"):
            store.poses.import_records([PoseRecord(hole=h, height_mm=z, elbow=e, x_m=t[0], y_m=t[1], z_m=t[2],
                                                   count1=int(c[0]), count2=int(c[1]), count3=int(c[2]),
                                                   purpose="verification")
                                        for (h, z, e), c, t in zip(plan, counts, targets)])
    return plan, counts, targets


def test_the_verification_and_the_interim_check_measure_with_the_terms(stored):
    """``armcal verify`` and ``armcal check`` read each point as ``armcal measure`` does: with the
    calibration's encoder terms (they had measured with its 15 parameters alone)."""
    from calibrate.mpe import VerificationConfig
    from daq.nightly.check import run_check
    from daq.nightly.verify import arm_of, verify_calibration

    _, active, db = stored
    arm = arm_of(active, STATION)
    plain = ArmModel.of(arm.params, STATION)
    plan, counts, targets = _verification_poses(db)
    with open_store(db) as store:
        result = verify_calibration(store, STATION, VerificationConfig(), active, record=False)
        check = run_check(store, STATION)
    measured = np.array([p.measured_m for p in result.points])
    assert np.allclose(measured, arm.tip_m(counts), rtol=0, atol=1e-12)
    assert np.max(np.abs(measured - plain.tip_m(counts))) > 1e-5  # the terms move these points by > 10 µm
    assert result.volume is not None and result.conformity is not None  # the prediction took the terms' columns
    rms = float(np.sqrt(np.mean(np.sum((arm.tip_m(counts) - targets) ** 2, axis=1)))) * 1e3
    assert check.n_points == len(plan) and check.value_mm == pytest.approx(rms, rel=1e-9)


def test_the_drift_check_reads_the_nights_with_the_terms(stored):
    """A night's zero offsets against the calibration's whole model: a zero moved 0.3° since is
    found within its standard error, and the gains carry the terms' columns, judged with their
    covariance."""
    from calibrate.drift import detect_drift, night_offsets
    from calibrate.params import ZERO
    from daq.nightly.verify import arm_of

    _, active, _ = stored
    arm = arm_of(active, STATION)
    moved = TRUE.copy()
    moved[ZERO.start + 1] += 0.3
    plan = capture_plan(STATION, 24, np.random.default_rng(97))
    counts, targets = simulate_poses(moved, STATION, plan, np.random.default_rng(98), encoder_error=HARMONIC)
    cov = active.record.fit.covariance_matrix
    night = night_offsets(dt.date(2026, 12, 20), arm, cov, counts, targets)
    assert night.zero_offset_deg[1] == pytest.approx(0.3, abs=4 * night.zero_se_deg[1])
    assert len(night.gain[0]) == 15 + arm.encoder.n_coefficients
    found = detect_drift([night], dt.date(2026, 12, 19), arm.model_covariance(cov))
    assert [getattr(d, "joint", None) for d in found] == [2]


def test_a_harmonic_the_poses_cannot_hold_is_allowed_for_in_the_verification_as_in_the_bound(stored):
    """The record keeps the fit's bound model (joints 1 and 2's harmonics, which 60 plate poses
    cannot hold, at 0 with the datasheet's prior, the covariance widened for them); the verification
    judges the calibration with it: the same points, a wider prediction over the volume."""
    from calibrate.mpe import VerificationConfig
    from calibrate.verification import VerificationPoses, verify_model
    from daq.nightly.verify import arm_of, model_of

    result, active, _ = stored
    bound = active.record.fit.bound
    assert bound is not None and result.report.bound is not None
    # the carried term first, with its fitted coefficients; then joints 1 and 2's, at 0
    assert bound.encoder.terms[0] == (3, 1) and {j for j, _ in bound.encoder.terms[1:]} == {1, 2}
    assert np.allclose(bound.encoder.coefficients_deg[:2], active.record.fit.encoder.coefficients_deg, rtol=0, atol=0)
    assert not np.any(bound.encoder.coefficients_deg[2:])
    assert np.allclose(bound.covariance15, result.report.bound.covariance15, rtol=0, atol=1e-18)
    model = model_of(active, STATION)
    assert model.covariance is not None and np.allclose(model.covariance, bound.covariance15, rtol=0, atol=0)
    plan = capture_plan(STATION, 12, np.random.default_rng(99))
    counts, targets = simulate_poses(TRUE, STATION, plan, np.random.default_rng(100), encoder_error=HARMONIC)
    fitted = arm_of(active, STATION)
    assert np.allclose(model.arm.tip_m(counts), fitted.tip_m(counts), rtol=0, atol=1e-15)
    poses = VerificationPoses.of(counts, targets, holes=[p[0] for p in plan], heights_mm=[p[1] for p in plan],
                                 elbows=[p[2] for p in plan])
    judged = verify_model(model.arm, poses, STATION, VerificationConfig(), covariance=model.covariance)
    plain = verify_model(fitted, poses, STATION, VerificationConfig(), covariance=active.record.fit.covariance_matrix)
    assert judged.volume is not None and plain.volume is not None
    assert judged.volume.worst_ratio_k2 > plain.volume.worst_ratio_k2
    assert judged.length.error_mm.tolist() == plain.length.error_mm.tolist()


def test_the_verification_says_which_harmonics_it_allowed_for(stored):
    """``armcal verify``'s text and JSON, and the certificate, name the harmonics the prediction allowed for."""
    import html

    from calibrate.mpe import VerificationConfig
    from daq.nightly.conformity_pages import conformity_html
    from daq.nightly.verification_model import VerificationRecord
    from daq.nightly.verify import format_verification, model_of, verify_calibration

    _, active, db = stored
    _verification_poses(db)
    with open_store(db) as store:
        result = verify_calibration(store, STATION, VerificationConfig(), active, record=False)
    allowed = model_of(active, STATION).allowed_for
    assert allowed and all(t.startswith(("joint 1", "joint 2")) for t in allowed)
    document = result.to_dict(include_pairs=False)
    assert document["volume"]["allowed_for"] == list(allowed)
    record = VerificationRecord.parse(document)
    assert f"allowing for the encoders' {'; '.join(allowed)}" in format_verification(record)
    page = conformity_html(record)  # the certificate's decision section
    assert "id=volume-allowance" in page and html.escape("; ".join(allowed)) in page
