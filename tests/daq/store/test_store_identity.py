"""armcal opens only its own databases and notices when the file under it stops being the one opened."""

from __future__ import annotations

import os
import shutil
import sqlite3

import pytest

from calibrate.errors import DatabaseGone, StorageError
from daq.store.identity import ARMCAL_APPLICATION_ID
from daq.store.schema import PoseRecord
from daq.store.storage import open_store


def _pose(i: int) -> PoseRecord:
    return PoseRecord(hole="C7", height_mm=40.0, x_m=-0.3, y_m=0.1 + i * 1e-3, z_m=0.04,
                      count1=100 + i, count2=200, count3=300)


def _count(path) -> int:
    conn = sqlite3.connect(path)
    try:
        return int(conn.execute("SELECT count(*) FROM poses").fetchone()[0])
    finally:
        conn.close()


def test_a_foreign_database_is_refused_and_left_untouched(tmp_path):
    other = tmp_path / "inventory.sqlite"
    conn = sqlite3.connect(other)
    conn.execute("CREATE TABLE parts (id INTEGER PRIMARY KEY, name TEXT)")
    conn.execute("INSERT INTO parts (name) VALUES ('bolt')")
    conn.commit()
    conn.close()
    before = other.read_bytes()
    with pytest.raises(StorageError, match=r"is not an armcal database: it holds another program's tables \(parts\)"):
        open_store(other)
    assert other.read_bytes() == before
    conn = sqlite3.connect(other)
    assert [r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")] == ["parts"]
    conn.close()


def test_new_empty_and_older_armcal_files_open_and_are_claimed(tmp_path):
    empty = tmp_path / "empty.sqlite"
    empty.touch()
    with open_store(empty) as store:
        store.poses.add(_pose(0))
    older = tmp_path / "older.sqlite"
    with open_store(older) as store:
        store.poses.add(_pose(0))
        store.db.conn.execute("PRAGMA application_id = 0")  # as armcal wrote it before the id existed
        store.db.conn.execute("PRAGMA user_version = 0")
    for path in (empty, older):
        with open_store(path) as store:
            assert store.poses.count() == 1
            app_id = store.db.conn.execute("PRAGMA application_id").fetchone()[0]
            nonce = store.db.conn.execute("PRAGMA user_version").fetchone()[0]
        assert app_id == ARMCAL_APPLICATION_ID and nonce != 0
        assert path.read_bytes()[68:72] == ARMCAL_APPLICATION_ID.to_bytes(4, "big")  # in the file itself


def test_a_deleted_write_ahead_log_stops_writes_and_keeps_what_was_confirmed(tmp_path):
    db = tmp_path / "station.sqlite"
    store = open_store(db)
    confirmed = [store.poses.add(_pose(i)) for i in range(5)]
    os.unlink(str(db) + "-wal")
    with pytest.raises(DatabaseGone, match=r"write-ahead log .* was deleted while in use: nothing stored"):
        store.poses.add(_pose(9))
    assert "write-ahead log" in (store.gone or "")
    with pytest.raises(DatabaseGone):  # and every write after it
        store.poses.add(_pose(10))
    # a crash now must not lose the five confirmed poses: they were moved into the file itself
    assert _count(db) == len(confirmed)
    store.close()
    assert _count(db) == len(confirmed)


def test_a_replaced_write_ahead_log_stops_writes(tmp_path):
    db = tmp_path / "station.sqlite"
    store = open_store(db)
    store.poses.add(_pose(0))
    wal = tmp_path / "station.sqlite-wal"
    shutil.copy(wal, tmp_path / "copy")
    os.replace(tmp_path / "copy", wal)
    with pytest.raises(DatabaseGone, match=r"write-ahead log .* was replaced while in use"):
        store.poses.add(_pose(1))
    store.close()


@pytest.mark.parametrize("backup_poses", [40, 0])
def test_a_database_copied_over_in_place_is_noticed_and_the_copy_survives(tmp_path, backup_poses):
    db = tmp_path / "station.sqlite"
    backup = tmp_path / "backup.sqlite"
    with open_store(backup) as b:
        b.poses.add_many([_pose(i) for i in range(backup_poses)])
    store = open_store(db)
    store.poses.add_many([_pose(i) for i in range(60)])
    with open(backup, "rb") as src, open(db, "r+b") as dst:  # cp backup.sqlite station.sqlite
        dst.truncate(0)
        shutil.copyfileobj(src, dst)
    with pytest.raises(DatabaseGone, match=r"overwritten in place|shrank"):
        store.poses.add(_pose(99))
    store.close()
    # the backup's poses are what the path holds now, whole
    with open_store(db) as reopened:
        assert reopened.poses.count() == backup_poses
        assert reopened.integrity_problem() is None
    assert list(tmp_path.glob("station.sqlite-wal.orphaned-*"))  # the old log, kept aside, never replayed


def test_a_damaged_file_fails_the_quick_check(tmp_path):
    db = tmp_path / "station.sqlite"
    with open_store(db) as store:
        store.poses.add_many([_pose(i) for i in range(300)])
        store.db.conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        assert store.integrity_problem() is None
    data = bytearray(db.read_bytes())
    page = 4096
    last = len(data) // page - 1  # a page of the poses table, far from the schema
    for offset in range(last * page, last * page + 64):  # scribble over its b-tree page header
        data[offset] = 0xA5
    db.write_bytes(bytes(data))
    with pytest.raises(StorageError, match=r"fails SQLite's integrity check .*nothing was read or changed"):
        open_store(db)
    assert db.read_bytes() == bytes(data)


def test_pose_counts_kept_by_triggers_agree_with_the_rows(tmp_path):
    with open_store(tmp_path / "s.sqlite") as store:
        ids = store.poses.add_many([_pose(i) for i in range(7)])
        store.poses.add(_pose(20).model_copy(update={"purpose": "verification"}))
        store.poses.exclude(ids[0], "wrong hole")
        store.poses.exclude(ids[1], "wrong hole")
        store.poses.include(ids[1])
        store.poses.import_records([_pose(30), _pose(31)])

        def truth(where):
            return store.db.conn.execute(f"SELECT count(*) FROM poses WHERE {where}").fetchone()[0]

        assert store.poses.count() == truth("excluded = 0 AND purpose = 'calibration'") == 8
        assert store.poses.count(include_excluded=True) == truth("purpose = 'calibration'") == 9
        assert store.poses.count(purpose="verification") == 1
        assert store.poses.count(include_excluded=True, purpose=None) == truth("1") == 10
        assert store.poses.tags_at("C7", 40.0) == []  # no elbow known: not a location yet
        upped = store.poses.add(_pose(40).model_copy(update={"elbow": "up"}))
        assert store.poses.tags_at("C7", 40.0) == [("C7", 40.0, "up", upped)]
        store.poses.exclude(upped, "undone")
        assert store.poses.tags_at("C7", 40.0) == [] and store.poses.tags_at("C7", 0.0) == []


def test_a_station_written_before_the_counts_existed_gets_them_right(tmp_path):
    from sqlite_utils import Database

    from daq.store.migrations import migrations

    path = tmp_path / "old.sqlite"
    db = Database(path)
    migrations.apply(db, stop_before="m004_station_owner")  # armcal's schema before the counts
    for i in range(5):
        db.execute("INSERT INTO poses (hole, height_mm, x_m, y_m, z_m, elbow, count1, count2, count3, created_utc,"
                   " excluded) VALUES ('C7', 40, -0.3, 0.1, 0.04, 'up', ?, 200, 300, '2026-01-01T00:00:00Z', ?)",
                   [100 + i, int(i == 0)])
    db.conn.commit()
    db.close()
    with open_store(path) as store:
        assert store.poses.count() == 4 and store.poses.count(include_excluded=True) == 5
        store.poses.add(_pose(9))
        assert store.poses.count() == 5


def test_location_counts_kept_by_triggers_agree_with_the_rows(tmp_path):
    import numpy as np

    rng = np.random.default_rng(7)
    with open_store(tmp_path / "s.sqlite") as store:
        def distinct(purpose):
            return store.db.conn.execute(
                "SELECT count(DISTINCT CAST(round(x_m * 1e6) AS INTEGER) || ',' || CAST(round(y_m * 1e6) AS INTEGER)"
                " || ',' || CAST(round(z_m * 1e6) AS INTEGER) || ',' || coalesce(elbow, '')) FROM poses"
                " WHERE excluded = 0 AND purpose = ?", (purpose,)).fetchone()[0]

        ids = []
        for step in range(120):  # copies, other elbows, verification poses, exclusions and inclusions
            i = int(rng.integers(6))
            rec = _pose(i).model_copy(update={"elbow": ("up", "down", None)[int(rng.integers(3))],
                                              "purpose": ("calibration", "verification")[int(rng.integers(2))]})
            ids.append(store.poses.add(rec))
            if step % 7 == 3:
                store.poses.exclude(ids[int(rng.integers(len(ids)))], "undone")
            if step % 11 == 5:
                store.poses.include(ids[int(rng.integers(len(ids)))])
            for purpose in ("calibration", "verification"):
                assert store.poses.location_count(purpose) == distinct(purpose), (step, purpose)
        assert store.poses.location_count("calibration") > 0
