"""Verification poses in the database, ``armcal verify``, and verification in the nightly job."""

import csv
import json
import sqlite3

import numpy as np
import pytest
from sqlite_utils import Database

from calibrate.simulate import capture_plan, perturbed_arm, simulate_poses
from calibrate.station import StationConfig
from daq.cli import main
from daq.nightly.promotion import (
    DecisionCode,
    OutlierGuard,
    PromotionPolicy,
    decide_promotion,
)
from daq.nightly.run import calibrate_and_promote
from daq.service.capture import verification_plan
from daq.store.migrations import migrations
from daq.store.storage import PoseRecord, open_store

STATION = StationConfig()


def _records(true_params, plan, seed=0, purpose="calibration", jitter=0.0):
    counts, targets = simulate_poses(true_params, STATION, plan, np.random.default_rng(seed), jitter)
    return [
        PoseRecord(hole=h, height_mm=z, elbow=e, x_m=t[0], y_m=t[1], z_m=t[2],
                   count1=int(c[0]), count2=int(c[1]), count3=int(c[2]), purpose=purpose)
        for (h, z, e), c, t in zip(plan, counts, targets)
    ]


def _vplan():
    return [(s.hole, s.height_mm, s.elbow) for s in verification_plan(STATION)]


@pytest.fixture
def true_arm():
    return perturbed_arm(STATION, np.random.default_rng(11))


@pytest.fixture
def db(tmp_path, true_arm):
    path = tmp_path / "armcal.sqlite"
    with open_store(path) as store:
        store.poses.import_records(_records(true_arm, capture_plan(STATION, 30, np.random.default_rng(1)), 1))
        store.poses.import_records(_records(true_arm, _vplan(), 2, purpose="verification"))
        store.poses.import_records(_records(true_arm, REPEATS, 3, purpose="verification"))  # the repeatability
    return path


REPEATS = _vplan()[:6:2]  # three locations seated again in the same elbow


def _run(argv, capsys):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_migration_makes_every_earlier_pose_a_calibration_pose(tmp_path):
    path = tmp_path / "old.sqlite"
    conn = sqlite3.connect(path, isolation_level=None)
    migrations.apply(Database(conn), stop_before="m003_verification")
    conn.execute("INSERT INTO sessions (started_utc, source) VALUES ('2026-01-01T00:00:00Z', 'import')")
    conn.execute("INSERT INTO poses (session_id, x_m, y_m, z_m, count1, count2, count3, created_utc)"
                 " VALUES (1, 0, 0, 0, 1, 2, 3, '2026-01-01T00:00:00Z')")
    conn.close()
    with open_store(path) as store:
        (pose,) = store.poses.rows(purpose=None)
        assert pose.purpose == "calibration"
        assert store.poses.rows() == [pose] and store.poses.rows(purpose="verification") == []
        with pytest.raises(sqlite3.IntegrityError):
            store.db.conn.execute("UPDATE poses SET purpose = 'other'")


@pytest.mark.timeout(120)
def test_a_verification_pose_never_reaches_a_fit(tmp_path, true_arm, capsys, monkeypatch):
    """Wildly wrong verification poses change nothing in calibrate, compare, the guard or the folds."""
    clean, dirty = tmp_path / "clean.sqlite", tmp_path / "dirty.sqlite"
    cal = _records(true_arm, capture_plan(STATION, 24, np.random.default_rng(1)), 1)
    wrong = [r.model_copy(update={"count1": (r.count1 + 40) % 1024, "purpose": "verification"})
             for r in _records(true_arm, _vplan(), 2)]
    for path, extra in ((clean, []), (dirty, wrong)):
        with open_store(path) as store:
            store.poses.import_records(cal)
            if extra:
                store.poses.import_records(extra)
    with open_store(clean) as a, open_store(dirty) as b:
        ra = calibrate_and_promote(a, STATION)
        rb = calibrate_and_promote(b, STATION)
        vids = {p.id for p in b.poses.rows(purpose="verification")}
        assert len(vids) == len(wrong)
        assert not vids & set(b.calibrations.get(rb.calibration_id).pose_ids)
        assert rb.record.fit.n_poses == 24 and rb.outliers == [] and rb.excluded == []
        assert np.allclose(ra.report.estimated, rb.report.estimated)
        assert ra.record.fit.holdout_sum_rms_m == pytest.approx(rb.record.fit.holdout_sum_rms_m)
        # with --exclude-outliers nothing of the verification set is touched either
        rc = calibrate_and_promote(b, STATION, policy=PromotionPolicy(mode="never"), guard=OutlierGuard(exclude=True))
        assert rc.excluded == [] and not any(p.excluded for p in b.poses.rows(purpose="verification"))
    # compare fits the calibration poses alone (what it fits is checked, not the five fits again)
    import daq.nightly.compare

    given = []
    monkeypatch.setattr(daq.nightly.compare, "compare_methods", lambda counts, *a, **kw: given.append(counts) or [])
    code, out, _ = _run(["compare", "--db", dirty, "--json"], capsys)
    assert code == 0 and json.loads(out)["n_poses"] == 24 and json.loads(out)["format"] == 1
    assert np.array_equal(given[0], [r.counts for r in cal])


@pytest.mark.timeout(120)
def test_verify_json_contract_and_exit_codes(db, capsys):
    code, out, err = _run(["verify", "--db", db, "--nominal", "--json"], capsys)
    nominal = json.loads(out)
    assert code == 1 and not nominal["passed"] and nominal["calibration_id"] is None and nominal["format"] == 1
    assert nominal["decision"] == "does_not_conform" and nominal["U_mm"] > 0
    assert nominal["repeatability"]["dof"] == len(REPEATS) and "repeated seatings" in nominal["repeatability"]["source"]
    assert nominal["n_points"] == len(_vplan()) + len(REPEATS)
    for key in ("n_pairs", "e_max_mm", "e_rms_mm", "worst"):
        assert key in nominal["length"]
    assert set(nominal["articulation"]) >= {"n_locations", "l_max_mm", "worst"}
    assert set(nominal["mpe"]) == {"length_a_mm", "length_k", "articulation_mm"}
    n = nominal["n_points"]
    at = [(p["hole"], p["height_mm"]) for p in nominal["points"]]
    locs = len(set(at))
    assert nominal["length"]["n_pairs"] == n * (n - 1) // 2 - sum(at.count(a) * (at.count(a) - 1) // 2 for a in set(at))
    assert nominal["articulation"]["n_locations"] == locs

    assert _run(["calibrate", "--db", db], capsys)[0] == 0
    code, out, _ = _run(["verify", "--db", db, "--json"], capsys)
    active = json.loads(out)
    assert code == 0 and active["passed"] and active["calibration_id"] == 1 and active["decision"] == "conforms"
    assert active["conformity"]["governing"]["value_mm"] <= active["conformity"]["governing"]["mpe_mm"] - active["U_mm"]
    assert active["length"]["e_max_mm"] < nominal["length"]["e_max_mm"]
    assert active["articulation"]["l_max_mm"] < nominal["articulation"]["l_max_mm"]
    code, text, _ = _run(["verify", "--db", db, "--calibration", 1], capsys)
    assert code == 0 and "result: PASSED" in text and "worst pair" in text and "decision (ISO 14253-1): conforms" in text

    # the MPEs come from [verification] of the config file
    cfg = db.parent / "tight.toml"
    cfg.write_text("[verification]\nlength_a_mm = 0.1\nlength_k = 10000\narticulation_mm = 0.1\n")
    code, out, _ = _run(["verify", "--db", db, "--config", cfg, "--json"], capsys)
    assert code == 1 and json.loads(out)["decision"] == "does_not_conform" and json.loads(out)["mpe"] == {"length_a_mm": 0.1, "length_k": 10000.0, "articulation_mm": 0.1}
    cfg.write_text("[verification]\nlength_k = -1\n")
    code, _, err = _run(["verify", "--db", db, "--config", cfg], capsys)
    assert code == 2 and "verification.length_k" in err and len(err.strip().splitlines()) == 1


@pytest.mark.timeout(60)
def test_measured_positions_are_what_predict_gives(db, tmp_path, capsys):
    assert _run(["calibrate", "--db", db], capsys)[0] == 0
    code, out, _ = _run(["verify", "--db", db, "--json"], capsys)
    points = json.loads(out)["points"]
    with open_store(db) as store:
        poses = {p.id: p for p in store.poses.rows(purpose="verification")}
    counts_csv = tmp_path / "counts.csv"
    with counts_csv.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["pose_id", "count1", "count2", "count3"])
        for p in points:
            w.writerow([p["pose_id"], *poses[p["pose_id"]].counts])
    code, out, _ = _run(["predict", "--db", db, "--csv", counts_csv], capsys)
    assert code == 0
    rows = list(csv.DictReader(out.splitlines()))
    for p, row in zip(points, rows):
        assert int(row["pose_id"]) == p["pose_id"]
        assert [float(row[c]) for c in ("x_m", "y_m", "z_m")] == pytest.approx(p["measured_m"], abs=1e-9)


def test_no_verification_point_is_one_clear_error(tmp_path, true_arm, capsys):
    path = tmp_path / "only-cal.sqlite"
    with open_store(path) as store:
        store.poses.import_records(_records(true_arm, capture_plan(STATION, 10, np.random.default_rng(1)), 1))
    code, out, err = _run(["verify", "--db", path, "--nominal"], capsys)
    assert code == 2 and out == "" and "no verification points" in err and len(err.strip().splitlines()) == 1
    code, _, err = _run(["verify", "--db", path], capsys)
    assert code == 2 and "no active calibration" in err


def test_import_verify_stores_verification_poses(tmp_path, true_arm, capsys):
    path = tmp_path / "armcal.sqlite"
    f = tmp_path / "verify.csv"
    recs = _records(true_arm, _vplan()[:6], 2)
    with f.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["hole", "height_mm", "elbow", "count1", "count2", "count3"])
        for r in recs:
            w.writerow([r.hole, r.height_mm, r.elbow, *r.counts])
    code, out, _ = _run(["import", "--db", path, "--verify", f], capsys)
    assert code == 0 and "imported 6 verification poses" in out
    with open_store(path) as store:
        assert store.poses.count() == 0 and store.poses.count(purpose="verification") == 6


@pytest.mark.timeout(180)
def test_nightly_verifies_both_and_blocks_a_candidate_worse_on_verification(db, true_arm, capsys):
    with open_store(db) as store:
        first = calibrate_and_promote(store, STATION)
        assert first.promoted
        v = first.record.verification
        assert v is not None and v.candidate.model == "candidate" and v.baseline.model == "nominal arm"
        line = first.log_line()
        assert "verification: candidate E max" in line and "nominal arm E max" in line
        stored = store.verifications.rows()
        assert [(s.calibration_id, s.source) for s in stored] == [(first.calibration_id, "nightly"), (None, "nightly")]
        assert stored[0].result["calibration_id"] == first.calibration_id and stored[1].result["calibration_id"] is None
        assert stored[0].e_max_mm == v.candidate.e_max_mm
        # a candidate fitted on poses whose targets are 1 % too far from the base (a plate declared
        # with the wrong pitch and origin): it fits them better than calibration 1 does, held out,
        # but the plate's true lengths show it is worse
        off = [r.model_copy(update={"x_m": r.x_m * 1.01, "y_m": r.y_m * 1.01, "z_m": r.z_m * 1.01})
               for r in _records(true_arm, capture_plan(STATION, 30, np.random.default_rng(5)), 5)]
        for p in store.poses.rows():
            store.poses.exclude(p.id, "replaced")
        store.poses.import_records(off)
        second = calibrate_and_promote(store, STATION)
        assert second.decision.code is DecisionCode.WORSE_ON_VERIFICATION and not second.promoted
        assert second.exit_code == 0  # kept on purpose
        # the held-out rule alone would have promoted it: the verification rule is what kept calibration 1
        assert decide_promotion(second.report, second.baseline).code is DecisionCode.PROMOTED
        assert "worse than active calibration 1 on the verification points" in second.reason, second.reason
        assert store.calibrations.active().id == first.calibration_id
    code, out, _ = _run(["calibrations", "--db", db, "--json"], capsys)
    assert code == 0
    rows = json.loads(out)["calibrations"]
    assert rows[0]["last_verification"]["passed"] is True and rows[1]["last_verification"] is not None
    last = rows[0]["last_verification"]
    assert last["decision"] in ("conforms", "does_not_conform", "not_proven") and last["U_mm"] >= 0
    code, out, _ = _run(["calibrations", "--db", db], capsys)
    assert code == 0
    assert "last verification" in out and "E " in out and "nominal arm, last verification" in out
