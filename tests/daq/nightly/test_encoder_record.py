"""A calibration that carries an encoder harmonic: stored with it by the nightly job, reloaded from the database, measured with."""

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
        return result, store.calibrations.active()


def test_the_nightly_job_stores_the_terms_and_a_reopened_store_gives_them_back(stored):
    result, active = stored
    assert result.promoted and active is not None
    terms = active.record.fit.encoder
    fitted = result.report.encoder
    assert terms is not None and fitted is not None and terms.terms == fitted.terms == ((3, 1),)
    assert np.allclose(terms.coefficients_deg, fitted.coefficients_deg, rtol=0, atol=1e-12)
    assert np.allclose(terms.covariance_deg2, fitted.covariance_deg2, rtol=0, atol=1e-15)
    (amplitude, phase), = terms.amplitude_phase_deg()
    assert amplitude == pytest.approx(0.45, abs=0.1) and abs((phase - 40.0 + 180) % 360 - 180) < 25


def test_the_stored_model_measures_with_the_terms(stored):
    _, active = stored
    arm = ArmModel.of(np.asarray(active.values, float), STATION, active.record.fit.encoder)
    plan = capture_plan(STATION, 30, np.random.default_rng(94))
    counts, targets = simulate_poses(TRUE, STATION, plan, np.random.default_rng(95), encoder_error=HARMONIC)
    with_terms = np.linalg.norm(arm.tip_m(counts) - targets, axis=1)
    without = np.linalg.norm(ArmModel.of(arm.params, STATION).tip_m(counts) - targets, axis=1)
    assert np.sqrt(np.mean(with_terms**2)) < np.sqrt(np.mean(without**2))
