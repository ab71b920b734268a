"""The station database: schema, transactions, soft deletes, durability."""

import json
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import threading
import time
from datetime import UTC
from pathlib import Path

import numpy as np
import pytest
from sqlite_utils import Database
from support import FakeClock

from calibrate.errors import InputError, StorageError
from calibrate.params import PARAM_NAMES
from daq.store.record import (
    RECORD_VERSION,
    BaselineRecord,
    CalibrationRecord,
    Decision,
    DecisionCode,
    FitRecord,
    ParameterRecord,
)
from daq.store.storage import PoseRecord, migrations, open_store
from daq.store.tables import FittedValues, ImportSource, NewSession


def _pose(i: int, **extra) -> PoseRecord:
    return PoseRecord(
        hole="C7", height_mm=40.0, x_m=-0.26, y_m=-0.02, z_m=0.04, elbow="up",
        count1=i % 1024, count2=(2 * i) % 1024, count3=(3 * i) % 1024, note=f"pose {i}", **extra,
    )


@pytest.fixture
def store(tmp_path):
    s = open_store(tmp_path / "sub" / "armcal.sqlite")
    yield s
    s.close()


def test_open_creates_parent_dir_and_wal_schema(tmp_path):
    path = tmp_path / "a" / "b" / "db.sqlite"
    with open_store(path) as s:
        assert path.exists()
        assert s.db.conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert s.db.conn.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
        assert {"sessions", "poses", "calibrations", "activations"} <= set(s.db.table_names())


def test_migrations_are_idempotent_on_reopen(tmp_path):
    path = tmp_path / "db.sqlite"
    with open_store(path) as s:
        pid = s.poses.add(_pose(1))
        applied = [m.name for m in migrations.applied(s.db)]
    with open_store(path) as s:
        assert [m.name for m in migrations.applied(s.db)] == applied
        assert migrations.pending(s.db) == []
        assert s.poses.get(pid).count1 == 1
        assert s.poses.count() == 1


def test_directory_or_non_database_is_a_storage_error(tmp_path):
    with pytest.raises(StorageError, match="is a directory"):
        open_store(tmp_path)
    junk = tmp_path / "junk.sqlite"
    junk.write_bytes(b"not a database at all " * 200)
    with pytest.raises(StorageError, match="not a database"):
        open_store(junk)


def test_add_poses_is_all_or_none(store):
    store.poses.add(_pose(0))
    bad = PoseRecord.model_construct(**{**_pose(9).model_dump(), "count1": -1})
    with pytest.raises(StorageError):
        store.poses.add_many([_pose(1), _pose(2), bad])
    assert [p.note for p in store.poses.rows(include_excluded=True)] == ["pose 0"]
    with pytest.raises(StorageError):
        store.poses.import_records([_pose(3), bad], ImportSource(operator="ann"))
    assert store.sessions.rows() == []
    assert store.poses.count(include_excluded=True) == 1


def test_import_poses_makes_an_import_session(store):
    sid, ids = store.poses.import_records([_pose(1), _pose(2)], ImportSource(operator="ann", station_json="{}"))
    session = store.sessions.get(sid)
    assert session.source == "import" and session.operator == "ann" and session.ended_utc
    assert [p.id for p in store.poses.rows(session_id=sid)] == ids
    assert all(p.session_id == sid for p in store.poses.rows())


def test_exclude_and_include_keep_the_row(store):
    ids = store.poses.add_many([_pose(i) for i in range(3)])
    store.poses.exclude(ids[1], "named the wrong hole")
    assert [p.id for p in store.poses.rows()] == [ids[0], ids[2]]
    assert store.poses.count() == 2 and store.poses.count(include_excluded=True) == 3
    p = store.poses.get(ids[1])
    assert p.excluded and p.excluded_reason == "named the wrong hole" and p.excluded_utc
    assert p.note == "pose 1"
    store.poses.include(ids[1])
    assert [p.id for p in store.poses.rows()] == ids and not store.poses.get(ids[1]).excluded
    with pytest.raises(InputError):
        store.poses.exclude(999, "x")
    with pytest.raises(sqlite3.IntegrityError, match="never deleted"):
        store.db.conn.execute("DELETE FROM poses WHERE id = ?", (ids[0],))
    assert store.poses.count(include_excluded=True) == 3


def _calibrate(store, activate, value=0.0, reason="test"):
    record = CalibrationRecord(fit=FitRecord(holdout_sum_rms_m=0.001, sum_rms_estimated_m=0.0008, method="lm"))
    return store.calibrations.add(record, FittedValues([value] * 15, [1, 2, 3], method="lm", param_set="full",
        seed=4, station_json="{}"), activate=activate, reason=reason)


def test_only_one_calibration_is_active(store):
    assert store.calibrations.active() is None
    c1 = _calibrate(store, True, 1.0, "first")
    c2 = _calibrate(store, True, 2.0, "better")
    c3 = _calibrate(store, False, 3.0, "worse")
    assert store.calibrations.active().id == c2
    store.calibrations.set_active(c1, reason="rollback")
    active = [c.id for c in store.calibrations.rows() if c.active]
    assert active == [c1]
    assert [a.calibration_id for a in store.calibrations.activations()] == [c1, c2, c1]
    cal = store.calibrations.get(c3)
    assert not cal.active and not cal.promoted and cal.reason == "worse"
    assert cal.values == (3.0,) * 15 and list(cal.values_by_name) == list(PARAM_NAMES)
    assert cal.pose_ids == (1, 2, 3) and cal.n_poses == 3 and cal.seed == 4
    assert cal.holdout_sum_rms_m == 0.001 and cal.record.fit.method == "lm"
    with pytest.raises(sqlite3.IntegrityError):
        store.db.conn.execute("UPDATE calibrations SET active = 1")
    with pytest.raises(InputError):
        store.calibrations.set_active(999)
    assert store.calibrations.active().id == c1


@pytest.mark.timeout(60)
def test_reader_reads_while_a_writer_holds_a_transaction(tmp_path):
    path = tmp_path / "db.sqlite"
    writer, reader = open_store(path), open_store(path)
    try:
        writer.poses.add(_pose(0))
        with writer.transaction():
            writer.poses.add(_pose(1))  # joins the open transaction
            # the write lock is held: a reader still sees the committed state at once
            assert [p.note for p in reader.poses.rows()] == ["pose 0"]
            assert reader.poses.count() == 1
        assert reader.poses.count() == 2
    finally:
        writer.close()
        reader.close()


@pytest.mark.timeout(60)
def test_a_second_writer_waits_for_the_lock(tmp_path):
    path = tmp_path / "db.sqlite"
    first, second = open_store(path), open_store(path)
    done = []
    try:
        with first.transaction():
            first.poses.add(_pose(1))  # joins the open transaction
            t = threading.Thread(target=lambda: done.append(second.poses.add(_pose(2))))
            t.start()
            time.sleep(0.3)
        t.join(30)
        assert len(done) == 1
        assert [p.note for p in first.poses.rows()] == ["pose 1", "pose 2"]
    finally:
        first.close()
        second.close()


_WRITER = textwrap.dedent(
    """
    import sys
    from daq.store.storage import PoseRecord, open_store
    store = open_store(sys.argv[1])
    k = 0
    while True:
        k += 1
        recs = [PoseRecord(hole="A1", height_mm=0.0, x_m=k * 1e-3, y_m=-k * 1e-3, z_m=0.0,
                           count1=k % 1024, count2=j, count3=(k * 7) % 1024, note=f"{k}:{j}")
                for j in range(3)]
        ids = store.poses.add_many(recs)
        single = store.poses.add(recs[0].model_copy(update={"note": f"{k}:single"}))
        print(*ids, single, flush=True)
    """
)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("lines_before_kill", [3, 40])
def test_kill_9_of_a_writer_loses_no_committed_pose_and_leaves_no_partial_one(tmp_path, lines_before_kill):
    path = tmp_path / "db.sqlite"
    open_store(path).close()
    proc = subprocess.Popen(
        [sys.executable, "-c", _WRITER, str(path)], stdout=subprocess.PIPE, text=True,
    )
    printed = []
    try:
        for _ in range(lines_before_kill):
            line = proc.stdout.readline()
            assert line, "writer died early"
            printed.extend(int(t) for t in line.split())
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(30)
        proc.stdout.close()
    with open_store(path) as s:
        rows = s.poses.rows(include_excluded=True)
    by_id = {p.id: p for p in rows}
    assert set(printed) <= set(by_id)
    groups: dict[int, list[str]] = {}
    for p in rows:
        k, tag = p.note.split(":")
        k = int(k)
        assert (p.x_m, p.y_m, p.count1, p.count3) == pytest.approx((k * 1e-3, -k * 1e-3, k % 1024, (k * 7) % 1024))
        assert p.created_utc and p.hole == "A1"
        groups.setdefault(k, []).append(tag)
    for k, tags in groups.items():
        # a batch is whole; the single pose may be missing only for the last batch
        assert sorted(t for t in tags if t != "single") == ["0", "1", "2"], k
        assert tags.count("single") == 1 or k == max(groups)
    assert len(printed) == 4 * lines_before_kill


@pytest.mark.timeout(60)
def test_concurrent_first_opens_apply_the_schema_once(tmp_path):
    path = tmp_path / "fresh.sqlite"
    results, errors = [], []

    def opener():
        try:
            s = open_store(path)
            results.append(s.poses.count())
            s.close()
        except Exception as err:  # noqa: BLE001 - any failure of a thread is reported below
            errors.append(err)

    threads = [threading.Thread(target=opener) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert errors == [] and results == [0, 0, 0, 0]
    with open_store(path) as s:
        rows = list(s.db["_sqlite_migrations"].rows)
    assert [r["name"] for r in rows] == [m.name for m in migrations._migrations]


def test_non_finite_report_numbers_are_stored_as_null(store):
    record = CalibrationRecord(fit=FitRecord(sum_rms_estimated_m=float("nan"),
                                             parameters={"alpha3": ParameterRecord(std=float("inf"))}))
    cid = store.calibrations.add(record, FittedValues([0.0] * 15, [1], method="lm", param_set="full"))
    cal = store.calibrations.get(cid)
    assert cal.sum_rms_estimated_m is None and cal.record.fit.parameters["alpha3"].std is None
    stored = json.loads(store.db.conn.execute("SELECT report_json FROM calibrations").fetchone()[0])
    assert stored["fit"]["parameters"]["alpha3"]["std"] is None  # JSON has no NaN or infinity
    assert not cal.active and store.calibrations.active() is None
    with pytest.raises(ValueError, match="15 parameter values"):
        store.calibrations.add(CalibrationRecord(), FittedValues([0.0] * 12, [], method="lm", param_set="full"))
    with pytest.raises(TypeError, match="CalibrationRecord"):
        store.calibrations.add({"method": "lm"}, FittedValues([0.0] * 15, [], method="lm", param_set="full"))


def test_transaction_groups_calls_all_or_nothing(store):
    pid = store.poses.add(_pose(1))
    with pytest.raises(RuntimeError), store.transaction():
        store.poses.exclude(pid, "outlier")
        _calibrate(store, True)
        raise RuntimeError("the fit was refused after all")
    assert not store.poses.get(pid).excluded and store.calibrations.rows() == []
    with store.transaction():
        store.poses.exclude(pid, "outlier")
        cid = _calibrate(store, True)
    assert store.poses.get(pid).excluded and store.calibrations.active().id == cid


def test_an_older_database_is_upgraded_in_place(tmp_path):
    path = tmp_path / "old.sqlite"
    conn = sqlite3.connect(path, isolation_level=None)
    old = Database(conn)
    migrations.apply(old, stop_before="m002_import_source")
    conn.execute("INSERT INTO sessions (started_utc, source) VALUES ('2026-01-01T00:00:00Z', 'capture')")
    assert "source_sha256" not in old["sessions"].columns_dict
    conn.close()
    with open_store(path) as s:
        assert [m.name for m in migrations.pending(s.db)] == []
        (session,) = s.sessions.rows()
        assert session.source == "capture" and session.source_sha256 is None
        sid, _ = s.poses.import_records([_pose(1)], ImportSource(source_file="p.csv", source_sha256="ab" * 32))
        assert [x.id for x in s.sessions.imports_of("ab" * 32)] == [sid]


def test_the_database_lives_in_the_data_directory_unless_the_config_env_or_db_flag_say(tmp_path, monkeypatch):
    from daq.settings import load_settings

    for var in ("ARMCAL_DB", "ARMCAL_CONFIG", "XDG_DATA_HOME"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert load_settings().db == tmp_path / "home" / ".local" / "share" / "armcal" / "armcal.sqlite"
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "data"))
    assert load_settings().db == tmp_path / "data" / "armcal" / "armcal.sqlite"
    cfg = tmp_path / "armcal.toml"
    cfg.write_text(f'[armcal]\ndb = "{tmp_path / "from-config.sqlite"}"\n')
    assert load_settings(cfg).db == tmp_path / "from-config.sqlite"
    monkeypatch.setenv("ARMCAL_DB", str(tmp_path / "from-env.sqlite"))
    assert load_settings(cfg).db == tmp_path / "from-env.sqlite"
    assert load_settings(cfg, db=str(tmp_path / "flag.sqlite")).db == tmp_path / "flag.sqlite"


def test_every_stored_time_has_one_format_and_older_rows_still_read(store):
    from datetime import datetime

    from daq.timestamps import utc_now

    new = store.poses.add(_pose(1, host_utc=utc_now()))
    store.poses.exclude(new, "bumped")
    old = store.poses.add(_pose(2, host_utc="2026-01-01T00:00:00.000001+00:00"))  # as older rows hold it
    pose = store.poses.get(new)
    for text in (pose.host_utc, pose.created_utc, pose.excluded_utc):
        assert text.endswith("Z") and datetime.fromisoformat(text).tzinfo == UTC
    assert datetime.fromisoformat(store.poses.get(old).host_utc) == datetime(2026, 1, 1, 0, 0, 0, 1, UTC)


def test_a_calibration_stored_in_the_old_shape_loads_typed(store):
    """A row written before covariance, free flags, volume figures and the baseline were kept."""
    from calibrate.params import PARAM_NAMES as NAMES
    from daq.store.export import export_rows

    params = {n: {"value": 1.0 + i, "nominal": float(i), "std": None if i == 3 else 0.01 * i,
                  "unit": "deg", "identified": i != 3} for i, n in enumerate(NAMES)}
    old = {"method": "lm", "params": "full", "n_poses": 3, "sum_rms_estimated_m": 0.002,
           "holdout_sum_rms_m": 0.003, "converged": True, "final_cost": 4.5, "parameters": params}
    with store.transaction() as conn:
        conn.execute(
            "INSERT INTO calibrations (created_utc, method, param_set, seed, values_json, report_json, pose_ids_json,"
            " n_poses, holdout_sum_rms_m, sum_rms_estimated_m, promoted, promoted_reason, station_json)"
            " VALUES ('2025-01-01T00:00:00Z', 'lm', 'full', 0, ?, ?, '[1, 2, 3]', 3, 0.003, 0.002, 0, 'old', NULL)",
            (json.dumps({n: 1.0 + i for i, n in enumerate(NAMES)}), json.dumps(old)))
    (cal,) = store.calibrations.rows()
    fit = cal.record.fit
    report = fit.report()
    assert report is not None and report.method == "lm" and report.holdout_sum_rms_m == 0.003
    assert report.estimated.tolist() == [1.0 + i for i in range(15)]
    assert fit.identified == tuple(i != 3 for i in range(15)) and fit.free == fit.identified
    assert fit.nominal == tuple(float(i) for i in range(15)) and np.isnan(fit.std[3]) and fit.std[4] == 0.04
    assert fit.covariance_matrix is None and fit.volume_max_mm is None and cal.record.baseline is None
    assert cal.record.finite_history == () and fit.converged is True and fit.final_cost == 4.5
    assert fit.final_cost_unit == "mm^2"  # a record from before the weighted fit: Eq. 3's unit
    assert cal.record.record_version == 1
    assert cal.record.decision == Decision(code=DecisionCode.UNRECORDED, reason="old")
    rows = export_rows(cal)
    assert rows[3]["std"] is None and rows[3]["identified"] is False and rows[4]["nominal"] == 4.0


def test_a_partial_calibration_record_has_no_typed_fit(store):
    cid = store.calibrations.add(CalibrationRecord(fit=FitRecord(method="lm")), FittedValues([0.0] * 15, [1],
        method="lm", param_set="full"))
    fit = store.calibrations.get(cid).record.fit
    assert fit.report() is None and fit.identified is None and fit.nominal is None and fit.covariance_matrix is None
    assert all(np.isnan(fit.std))


GOLDEN = Path(__file__).parent / "golden"


def _insert_row(store, row):
    columns = [c for c in row if c != "id"]
    with store.transaction() as conn:
        conn.execute(f"INSERT INTO calibrations ({', '.join(columns)}) VALUES ({', '.join('?' * len(columns))})",
                     [row[c] for c in columns])


def test_a_calibration_row_of_record_version_1_loads_typed(store):
    """The row the nightly job wrote before the record was versioned (the fit's and the nightly
    run's fields side by side, the decision only in promoted_reason), as it wrote it."""
    row = json.loads((GOLDEN / "calibration_v1.json").read_text())
    old = json.loads(row["report_json"])
    _insert_row(store, row)
    (cal,) = store.calibrations.rows()
    rec = cal.record
    assert rec.record_version == 1 and rec.fit.method == "lm" and rec.fit.n_poses == old["n_poses"] == 29
    assert rec.fit.holdout_sum_rms_m == old["holdout_sum_rms_m"] and rec.fit.loss == old["loss"] == "linear"
    assert rec.fit.weighting == "joint" and rec.fit.final_cost_unit == "chi^2"
    assert rec.fit.identified == tuple(old["parameters"][n]["identified"] for n in PARAM_NAMES)
    assert rec.fit.covariance_matrix is not None and rec.fit.covariance_matrix.shape == (15, 15)
    assert rec.fit.volume_max_mm == old["volume_uncertainty_mm"]["max"]
    assert len(rec.history) == len(old["history"]) > 0
    assert [o.pose_id for o in rec.excluded_outliers] == [o["pose_id"] for o in old["excluded_outliers"]] == [5]
    assert rec.baseline == BaselineRecord(label="nominal", sum_rms_m=old["baseline"]["sum_rms_m"])
    assert rec.verification is not None and rec.verification.baseline.model == "nominal arm"
    assert rec.verification.candidate.e_max_mm == old["verification"]["candidate"]["length"]["e_max_mm"]
    assert rec.decision is not None and rec.decision.code is DecisionCode.UNRECORDED
    assert rec.decision.reason == row["promoted_reason"] and cal.reason.startswith("promoted: held-out")
    report = rec.fit.report()
    assert report is not None and report.estimated.tolist() == [old["parameters"][n]["value"] for n in PARAM_NAMES]


def test_a_calibration_record_round_trips_through_its_json(store):
    row = json.loads((GOLDEN / "calibration_v1.json").read_text())
    _insert_row(store, row)
    old = store.calibrations.rows()[0].record
    record = old.model_copy(update={"record_version": RECORD_VERSION,
                                    "decision": Decision(code=DecisionCode.PROMOTED, reason="promoted: better")})
    cid = store.calibrations.add(record, FittedValues([0.0] * 15, [1], method="lm", param_set="full"),
        activate=True)
    again = store.calibrations.get(cid)
    assert again.record == CalibrationRecord.model_validate_json(record.model_dump_json()) == record
    assert again.reason == "promoted: better" and again.record.decision.promoted and again.active
    stored = json.loads(store.db.conn.execute("SELECT report_json FROM calibrations WHERE id = ?", (cid,)).fetchone()[0])
    assert stored["record_version"] == RECORD_VERSION == 2
    assert set(stored) == {"record_version", "fit", "history", "outliers", "excluded_outliers", "baseline",
                           "verification", "verification_skipped", "decision", "recommended", "probe",
                           "left_out_outliers", "outlier_shift_sigma"}
    assert stored["decision"] == {"code": "promoted", "reason": "promoted: better"}


def test_an_unreadable_calibration_record_is_a_storage_error(store):
    row = json.loads((GOLDEN / "calibration_v1.json").read_text())
    row["report_json"] = json.dumps({"record_version": 2, "fit": {"n_poses": "many"}})
    _insert_row(store, row)
    with pytest.raises(StorageError, match="calibration 1: its stored record cannot be read"):
        store.calibrations.rows()


def test_every_activation_is_an_audit_row_from_the_calibration_before(store):
    c1 = _calibrate(store, True, 1.0, "first")
    c2 = _calibrate(store, True, 2.0, "better")
    store.calibrations.set_active(c1, reason="rollback", actor="ana")
    rows = store.audit.rows(action="activate")
    assert [(r.calibration_from, r.calibration_to, r.reason) for r in rows] == [
        (None, c1, "first"), (c1, c2, "better"), (c2, c1, "rollback")]
    assert rows[-1].actor == "ana" and rows[-1].utc.endswith("Z")
    assert [r.id for r in store.audit.rows(calibration_id=c2)] == [rows[1].id, rows[2].id]


def test_the_audit_trail_is_general_typed_and_never_changed(store):
    pid = store.poses.add(_pose(1))
    with store.transaction():
        store.poses.exclude(pid, "probe slipped", actor="ana")  # writes its own audit row
        aid = store.audit.add("note", actor="ana", pose_id=pid, reason="seen on the plate map",
                              detail={"session_id": 3, "spread": float("nan")})
    excluded, row = store.audit.rows(pose_id=pid)
    assert (excluded.action, excluded.actor, excluded.pose_id, excluded.reason) == ("exclude", "ana", pid,
                                                                                    "probe slipped")
    assert (row.id, row.action, row.actor, row.pose_id) == (aid, "note", "ana", pid)
    assert row.detail == {"session_id": 3, "spread": None}  # JSON has no NaN
    store.poses.exclude(pid, "again")  # already excluded: its first reason and row stay
    assert store.poses.get(pid).excluded_reason == "probe slipped" and len(store.audit.rows(action="exclude")) == 1
    assert store.audit.rows(action="include") == []
    for sql in ("DELETE FROM audit", "UPDATE audit SET actor = 'eve'"):
        with pytest.raises(sqlite3.IntegrityError, match="never"):
            store.db.conn.execute(sql)
    with pytest.raises(ValueError, match="lowercase word"):
        store.audit.add("Drop table")
    with pytest.raises(RuntimeError), store.transaction():  # part of the change it records
        store.poses.include(pid, actor="ana")
        raise RuntimeError("refused")
    assert store.audit.rows(action="include") == [] and store.poses.get(pid).excluded
    store.poses.include(pid, actor="ben", reason="the slip was in another pose")
    (back,) = store.audit.rows(action="include")
    assert (back.actor, back.reason, back.detail) == ("ben", "the slip was in another pose",
                                                      {"excluded_reason": "probe slipped"})
    assert not store.poses.get(pid).excluded


def test_a_release_and_a_revoke_are_audited_and_the_calibration_before_comes_back(store):
    c1 = _calibrate(store, True, 1.0, "first")
    c2 = _calibrate(store, False, 2.0, "awaiting release")
    store.calibrations.release(c2, by="Ana Lima", reason="verification passed")
    cal = store.calibrations.get(c2)
    assert cal.active and cal.released_by == "Ana Lima" and cal.released_utc.endswith("Z")
    assert [(r.action, r.actor, r.calibration_from, r.calibration_to) for r in store.audit.rows()][-2:] == [
        ("release", "Ana Lima", c1, c2), ("activate", "Ana Lima", c1, c2)]
    assert store.calibrations.revoke(by="Bo Chen", reason="probe was loose") == c1
    assert store.calibrations.active().id == c1
    cal = store.calibrations.get(c2)
    assert not cal.active and cal.revoked_by == "Bo Chen" and cal.released_by == "Ana Lima"
    revoke = store.audit.rows(action="revoke")[-1]
    assert (revoke.actor, revoke.calibration_from, revoke.calibration_to, revoke.reason) == (
        "Bo Chen", c2, c1, "probe was loose")
    with pytest.raises(InputError, match="already revoked"):
        store.calibrations.revoke(by="Bo Chen", reason="again", calibration_id=c2)
    assert store.calibrations.revoke(by="Bo Chen", reason="plate moved") is None  # nothing left: the nominal arm
    assert store.calibrations.active() is None
    assert store.audit.rows(action="activate")[-1].calibration_to is None


def test_a_certificate_number_is_issued_once_per_calibration_and_verification(store):
    c1 = _calibrate(store, True, 1.0, "first")
    c2 = _calibrate(store, False, 2.0, "second")
    store.calibrations.release(c1, by="Ana Lima")
    store.calibrations.release(c2, by="Ana Lima")
    a = store.certificates.number_for(c1, "ab" * 32, simulated=True)
    assert store.certificates.number_for(c1, "ab" * 32, simulated=True) == a
    b = store.certificates.number_for(c1, "cd" * 32, simulated=True)
    n = store.certificates.number_for(c2, None, simulated=False)
    assert (a.number, b.number, n.number) == (1, 2, 3) and a.simulated and not n.simulated


def test_a_session_keeps_its_temperature(store):
    sid = store.sessions.start(NewSession(operator="ana", temperature_c=20.5))
    assert store.sessions.get(sid).temperature_c == 20.5
    isid, _ = store.poses.import_records([_pose(1)], ImportSource(temperature_c=19.0))
    assert store.sessions.get(isid).temperature_c == 19.0


def test_a_session_records_the_plate_setup_its_station_names(store):
    from calibrate.station import StationConfig

    first = StationConfig()
    reclamped = first.model_copy(update={"plate": first.plate.model_copy(update={"setup": 2})})
    sid = store.sessions.start(NewSession(operator="ana", station_json=reclamped.model_dump_json()))
    isid, _ = store.poses.import_records([_pose(1)], ImportSource(station_json=first.model_dump_json()))
    bare = store.sessions.start(NewSession(operator="ana"))
    older = store.sessions.start(NewSession(station_json=json.dumps({"plate": {"rows": 15}})))  # before the setting
    assert [store.sessions.get(i).plate_setup for i in (sid, isid, bare, older)] == [2, 1, None, None]


def test_a_session_duration_follows_the_monotonic_clock_when_the_wall_clock_steps_back(store):
    clock = FakeClock(100.0)
    store.monotonic = clock
    sid = store.sessions.start(NewSession(operator="ana", started_utc="2026-12-21T12:00:10.000000Z"))
    clock.advance(30.25)
    store.sessions.end(sid, ended_utc="2026-12-21T12:00:05.000000Z")  # the clock was set back 35 s meanwhile
    s = store.sessions.get(sid)
    assert s.duration_s == 30.25 and s.wall_clock_stepped_back
    other = store.sessions.start(NewSession(operator="bo"))
    assert store.sessions.get(other).duration_s is None and not store.sessions.get(other).wall_clock_stepped_back


def test_the_certificate_gives_a_session_its_monotonic_duration_and_says_the_clock_stepped_back():
    from daq.nightly.certificate import CertificateSession, _session_span

    def session(duration_s, stepped_back):
        return CertificateSession(id=1, source="capture", operator="ana", started_utc="", ended_utc=None,
                                  board_serial=None, firmware=None, source_file=None, n_poses=0, n_verification=0,
                                  temperature_c=None, duration_s=duration_s, wall_clock_stepped_back=stepped_back,
                                  purposes=())

    assert _session_span(session(30.25, False)) == "30 s"
    stepped = _session_span(session(30.25, True))
    assert stepped.startswith("30 s") and "wall clock stepped back" in stepped
    assert _session_span(session(None, False)) == "—"


def test_copies_of_a_pose_count_once_as_locations(tmp_path):
    rec = {"hole": "A1", "height_mm": 0.0, "x_m": -0.3, "y_m": -0.14, "z_m": 0.0, "elbow": "up", "count1": 1, "count2": 2, "count3": 3}
    with open_store(tmp_path / "a.sqlite") as store:
        ids = store.poses.import_records([PoseRecord(**rec), PoseRecord(**rec), PoseRecord(**{**rec, "elbow": "down"}),
                                  PoseRecord(**{**rec, "hole": "B1", "x_m": -0.28})])[1]
        assert store.poses.count() == 4 and store.poses.location_count() == 3
        store.poses.exclude(ids[3], "test")
        assert store.poses.location_count() == 2


def test_sessions_record_their_probe_and_poses_their_spreads(tmp_path):
    rec = {"hole": "A1", "height_mm": 0.0, "x_m": -0.3, "y_m": -0.14, "z_m": 0.0, "elbow": "up", "count1": 1, "count2": 2, "count3": 3}
    with open_store(tmp_path / "a.sqlite") as store:
        sid, _ = store.poses.import_records([PoseRecord(**rec, sd1_counts=0.5, sd2_counts=0.0, sd3_counts=1.5,
                                                spread1_counts=1, spread2_counts=0, spread3_counts=4)],
            ImportSource(probe_id="probe-B", probe_length_m=0.152))
        store.poses.import_records([PoseRecord(**{**rec, "elbow": "down"})])
        assert store.sessions.get(sid).probe_id == "probe-B" and store.sessions.get(sid).probe_length_m == 0.152
        cols = store.poses.columns()
        assert cols.probes == ("probe-B", None) and cols.sessions == (sid, sid + 1)
        assert cols.sd_counts[0].tolist() == [0.5, 0.0, 1.5] and np.all(np.isnan(cols.sd_counts[1]))
        light = store.poses.columns(extras=False)  # what a report reads: the same poses, without the extras
        assert light.ids.tolist() == cols.ids.tolist() and np.array_equal(light.counts, cols.counts)
        assert np.array_equal(light.targets_m, cols.targets_m) and light.elbows == cols.elbows
        assert light.holes == cols.holes and light.heights_mm == cols.heights_mm
        assert light.sessions == () and light.sd_counts is None and light.probes == ()
        assert store.poses.rows()[0].spread3_counts == 4


def test_an_imports_content_digest_is_the_sum_of_its_rows_keys_whatever_is_cached():
    """The digest keeps each tagged place's text once; it must equal the sum of every row's
    own key's hash (what earlier imports stored), -0.0 and 0.0 heights and a hole's spelling
    included, in any order."""
    import hashlib

    from daq.store.tables.poses import RowsDigest

    recs = [PoseRecord(hole=h, height_mm=z, elbow=e, x_m=0.1, y_m=-0.2, z_m=z / 1000, count1=c, count2=7, count3=9)
            for h in ("C7", " c7", None) for z in (0.0, -0.0, 40.0) for e in ("up", None) for c in (1, 2)]
    expected = sum(int.from_bytes(hashlib.sha256(RowsDigest.key(r)).digest(), "big") for r in recs) % (1 << 256)
    forward, backward = RowsDigest(), RowsDigest()
    for r in recs:
        forward.add(r)
    for r in reversed(recs):
        backward.add(r)
    assert forward.hexdigest() == backward.hexdigest() == f"{expected:064x}"
    assert RowsDigest.key(recs[0]) == b"C7|0.000000|up|100000000,-200000000,0|1,7,9"
    assert RowsDigest.key(recs[4]).startswith(b"C7|-0.000000|up|")  # z = -0.0
