"""The nightly job's guards for data that do not fit the model, on hand-made stores."""

import numpy as np
import pytest

from calibrate.errors import CalibrationError
from calibrate.params import INDEX
from calibrate.simulate import capture_plan, perturbed_arm, simulate_poses
from calibrate.station import Probe, StationConfig, plate_hole
from daq.nightly.promotion import DecisionCode, PromotionPolicy
from daq.nightly.run import calibrate_and_promote
from daq.store.storage import PoseRecord, open_store
from daq.store.tables import ImportSource

STATION = StationConfig()


def records(true, plan, seed, tag_height=None, **extra):
    counts, _ = simulate_poses(true, STATION, plan, np.random.default_rng(seed))
    out = []
    for (hole, z, elbow), c in zip(plan, counts):
        t = plate_hole(STATION.plate, hole, tag_height if tag_height is not None else z)
        out.append(PoseRecord(hole=t.label, height_mm=t.height_mm, elbow=elbow, x_m=t.x_m, y_m=t.y_m, z_m=t.z_m,
                              count1=int(c[0]), count2=int(c[1]), count3=int(c[2]), **extra))
    return out


@pytest.fixture(scope="module")
def true_arm():
    return perturbed_arm(STATION, np.random.default_rng(4242))


def heights(plan, z):
    return [p for p in plan if p[1] == z]


@pytest.mark.timeout(120)
def test_a_session_tagged_at_the_wrong_height_is_stored_never_promoted_and_named(tmp_path, true_arm):
    plan = capture_plan(STATION, 45, np.random.default_rng(1))
    with open_store(tmp_path / "s.sqlite") as store:
        for k, z in enumerate((0.0, 40.0, 80.0)):
            store.poses.import_records(records(true_arm, heights(plan, z), k, tag_height=80.0 if z == 40.0 else None))
        res = calibrate_and_promote(store, STATION, policy=PromotionPolicy(mode="always"))
        assert not res.promoted and res.exit_code == CalibrationError.exit_code
        assert res.decision.code is DecisionCode.IMPROBABLE_FIT
        assert "session 2 (15 poses)" in res.reason and "40 mm too high" in res.reason
        assert store.calibrations.active() is None
        gof = store.calibrations.get(res.calibration_id).record.fit.goodness_of_fit
        assert gof["improbable"] and gof["cause"] == "session_height" and gof["p_value"] < 1e-3


@pytest.mark.timeout(120)
def test_a_session_that_is_off_is_named_as_that_session_against_a_calibration_in_service(tmp_path, true_arm):
    """The χ² comes before identifiability and the outlier poses: the session is the decision, exit 3,
    its cause in the journal line (not a lost parameter, exit 0, nor one of its poses)."""
    plan = capture_plan(STATION, 45, np.random.default_rng(2))
    with open_store(tmp_path / "s.sqlite") as store:
        for k, z in enumerate((0.0, 40.0, 80.0)):
            store.poses.import_records(records(true_arm, heights(plan, z), 10 + k))
        assert calibrate_and_promote(store, STATION).promoted
        for pid in store.poses.columns().ids.tolist():
            store.poses.exclude(int(pid), "the station starts over")
        for k, z in enumerate((0.0, 40.0, 80.0)):
            store.poses.import_records(records(true_arm, heights(plan, z), 20 + k, tag_height=80.0 if z == 40.0 else None))
        res = calibrate_and_promote(store, STATION)
        assert res.decision.code is DecisionCode.IMPROBABLE_FIT and res.exit_code == CalibrationError.exit_code
        line = res.log_line()
        assert "cause session_height" in line and "session 5 (15 poses)" in line and "outlier" not in line


@pytest.mark.timeout(120)
def test_a_fit_never_mixes_probes(tmp_path, true_arm):
    plan = capture_plan(STATION, 48, np.random.default_rng(2))
    longer = true_arm.copy()
    longer[INDEX["a3"]] += 0.002
    probe_b = Probe(id="probe-B", length_m=STATION.arm.a3_m + 0.002)
    station_b = StationConfig(probe=probe_b)
    with open_store(tmp_path / "s.sqlite") as store:
        store.poses.import_records(records(true_arm, plan[:24], 1), ImportSource(probe_id="standard",
            probe_length_m=STATION.arm.a3_m))
        first = calibrate_and_promote(store, STATION)
        assert first.promoted
        store.poses.import_records(records(longer, plan[24:], 2), ImportSource(probe_id="probe-B",
            probe_length_m=probe_b.length_m))
        res = calibrate_and_promote(store, station_b)
        assert res.report.n_poses == 24 and res.record.probe.other_probe_poses_left_out == 24
        assert not res.report.improbable
        # the old probe's calibration, moved to the new probe's length, is the baseline
        assert res.baseline.sum_rms_m < 3e-3
        mixed = calibrate_and_promote(store, STATION.model_copy(update={"probe": Probe(id="standard")}))
        assert mixed.report.n_poses == 24  # the default probe's poses only, again


@pytest.mark.timeout(120)
def test_repeated_poses_count_once(tmp_path, true_arm):
    plan = capture_plan(STATION, 6, np.random.default_rng(3)) * 4
    with open_store(tmp_path / "s.sqlite") as store:
        store.poses.import_records(records(true_arm, plan, 3))
        res = calibrate_and_promote(store, STATION)
        assert not res.promoted and res.report.n_locations == 6
        # refused by the first rule that applies, each counting locations, not copies
        assert "only 6 distinct locations (24 poses" in res.reason
        assert any("24 poses at 6 distinct locations (18 repeats)" in n for n in res.report.notes)
        assert "too few distinct locations for a held-out error (6 locations for 24 poses" in res.report.holdout_note


@pytest.mark.timeout(120)
def test_stored_spreads_weight_the_fit(tmp_path, true_arm):
    plan = capture_plan(STATION, 36, np.random.default_rng(5))
    counts, _ = simulate_poses(true_arm, STATION, plan, np.random.default_rng(5), jitter_counts=1.0)
    recs = []
    for (hole, z, elbow), c in zip(plan, counts):
        t = plate_hole(STATION.plate, hole, z)
        recs.append(PoseRecord(hole=hole, height_mm=z, elbow=elbow, x_m=t.x_m, y_m=t.y_m, z_m=t.z_m,
                               count1=int(c[0]), count2=int(c[1]), count3=int(c[2]),
                               sd1_counts=1.0, sd2_counts=1.0, sd3_counts=1.0,
                               spread1_counts=3, spread2_counts=3, spread3_counts=3))
    with open_store(tmp_path / "s.sqlite") as store:
        store.poses.import_records(recs)
        assert np.all(store.poses.columns().sd_counts == 1.0)
        res = calibrate_and_promote(store, STATION)
        assert res.report.noise["source"] == "spreads" and not res.report.improbable
        assert res.promoted


def test_a_held_out_gain_within_the_comparisons_noise_does_not_replace_the_active_one():
    from calibrate.params import PARAM_NAMES
    from daq.nightly.promotion import ActiveEvaluation, comparison_margin_m, decide_promotion

    ident = tuple(n not in ("alpha3", "d3", "de") for n in PARAM_NAMES)
    base = np.zeros((24, 3))
    base[:, 0] = 1e-3  # the active calibration: 1 mm on every pose
    active = ActiveEvaluation("active calibration 3", 1e-3, identified=ident, calibration_id=3, residuals_m=base)

    def report(held):
        return {"holdout_sum_rms_m": float(np.sqrt(np.mean(np.sum(held**2, axis=1)))), "identified": list(ident),
                "converged": True, "condition_number": 50.0, "n_locations": 24, "holdout_residuals_m": held}

    scattered = np.zeros((24, 3))
    scattered[:, 0] = np.where(np.arange(24) % 2, 1.3e-3, 0.45e-3)  # ΣRMS 0.97 mm, pose by pose far apart
    noisy = report(scattered)
    assert noisy["holdout_sum_rms_m"] < 1e-3
    assert comparison_margin_m(noisy, active, 2.0) > 1e-3 - noisy["holdout_sum_rms_m"]
    d = decide_promotion(noisy, active)
    assert d.code is DecisionCode.NOT_BETTER and "comparison's uncertainty (2 standard errors" in d.reason
    clear = report(base * 0.97)  # every pose 3 % better: the same gain, no scatter
    assert comparison_margin_m(clear, active, 2.0) == pytest.approx(0.0, abs=1e-12)
    assert decide_promotion(clear, active).code is DecisionCode.PROMOTED


def test_each_pose_carries_its_sessions_plate_setup_to_the_comparison(tmp_path, true_arm):
    from daq.nightly.run import session_plate_setups

    plan = capture_plan(STATION, 12, np.random.default_rng(3))
    reclamped = STATION.model_copy(update={"plate": STATION.plate.model_copy(update={"setup": 2})})
    with open_store(tmp_path / "s.sqlite") as store:
        store.poses.import_records(records(true_arm, plan[:4], 1),
            ImportSource(station_json=STATION.model_dump_json()))
        store.poses.import_records(records(true_arm, plan[4:9], 2),
            ImportSource(station_json=reclamped.model_dump_json()))
        store.poses.import_records(records(true_arm, plan[9:], 3))  # no configuration recorded
        poses = store.poses.columns()
        assert session_plate_setups(store, poses) == [1] * 4 + [2] * 5 + [None] * 3
        assert session_plate_setups(store, store.poses.rows()) == [1] * 4 + [2] * 5 + [None] * 3
