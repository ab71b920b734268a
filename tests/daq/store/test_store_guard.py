"""The store writes only through files it has just checked: its log, its index, one name, trusted owners."""

from __future__ import annotations

import logging
import os
import shutil
import sqlite3

import pytest

from calibrate.errors import DatabaseGone, StorageError
from daq.store.schema import PoseRecord
from daq.store.storage import open_store

needs_root = pytest.mark.skipif(os.geteuid() != 0, reason="giving a file to another uid needs root (CI runs as root)")
OTHER_UID = 65534  # nobody


def _pose(i: int) -> PoseRecord:
    return PoseRecord(hole="C7", height_mm=40.0, x_m=-0.3, y_m=0.1 + i * 1e-3, z_m=0.04,
                      count1=100 + i, count2=200, count3=300)


def _in_the_file_alone(db, tmp_path) -> int:
    """Poses in the main file without its log: what survives the log's loss."""
    alone = tmp_path / "alone.sqlite"
    shutil.copy(db, alone)
    conn = sqlite3.connect(alone)
    try:
        return int(conn.execute("SELECT count(*) FROM poses").fetchone()[0])
    finally:
        conn.close()
        for suffix in ("-wal", "-shm"):
            (tmp_path / f"alone.sqlite{suffix}").unlink(missing_ok=True)


def test_a_confirmed_pose_is_in_the_database_file_itself(tmp_path):
    db = tmp_path / "station.sqlite"
    with open_store(db) as store:
        for i in range(3):
            store.poses.add(_pose(i))
            assert _in_the_file_alone(db, tmp_path) == i + 1  # not only in the log


def test_a_log_cut_short_under_the_store_loses_no_confirmed_pose(tmp_path, caplog):
    db = tmp_path / "station.sqlite"
    store = open_store(db)
    for i in range(5):
        store.poses.add(_pose(i))
    os.truncate(str(db) + "-wal", 0)  # truncate -s 0 DB-wal
    with caplog.at_level(logging.WARNING, logger="armcal.store"):
        store.poses.add(_pose(5))
    assert "was cut short or rewritten while in use" in caplog.text and "nothing lost" in caplog.text
    assert _in_the_file_alone(db, tmp_path) == 6
    store.close()
    with open_store(db) as reopened:
        assert reopened.poses.count() == 6 and reopened.integrity_problem() is None


def test_a_log_cut_short_before_its_checkpoint_refuses_and_names_what_it_lost(tmp_path):
    db = tmp_path / "station.sqlite"
    store = open_store(db)
    store.poses.add(_pose(0))
    reader = sqlite3.connect(db, isolation_level=None)
    reader.execute("BEGIN")
    reader.execute("SELECT count(*) FROM poses").fetchone()  # an older snapshot holds the checkpoint back
    held = store.poses.add(_pose(1))
    os.truncate(str(db) + "-wal", 0)
    reader.execute("COMMIT")
    reader.close()
    with pytest.raises(DatabaseGone, match=rf"cut short .*is lost \(poses {held}\): nothing stored"):
        store.poses.add(_pose(2))
    with pytest.raises(DatabaseGone):  # and every write after it
        store.poses.add(_pose(3))
    store.close()


def test_a_deleted_index_and_a_second_writer_lose_no_exclusion(tmp_path):
    db = tmp_path / "station.sqlite"
    daemon = open_store(db)
    ids = daemon.poses.add_many([_pose(i) for i in range(4)])
    os.unlink(str(db) + "-shm")  # rm DB-shm
    with open_store(db) as second:  # armcal exclude, while the daemon serves
        second.poses.exclude(ids[1], "wrong hole", actor="ana")
    with pytest.raises(DatabaseGone, match=r"write-ahead log's index .* was deleted while in use"):
        daemon.poses.add(_pose(9))
    daemon.close()
    with open_store(db) as reopened:
        assert reopened.poses.get(ids[1]).excluded and reopened.poses.count() == 3
        assert [a.action for a in reopened.audit.rows(pose_id=ids[1])] == ["exclude"]


def test_a_database_with_a_second_name_is_refused_under_both(tmp_path):
    db = tmp_path / "station.sqlite"
    daemon = open_store(db)
    daemon.serve_exclusively()
    daemon.poses.add(_pose(0))
    other = tmp_path / "copy.sqlite"
    os.link(db, other)
    for name in (other, db):
        with pytest.raises(StorageError, match=r"has 2 names \(a hard link to it exists\): refused"):
            open_store(name, create=False)
    with pytest.raises(StorageError, match="a hard link to it was made"):
        daemon.poses.add(_pose(1))
    other.unlink()
    daemon.poses.add(_pose(2))  # the refusal lasts as long as the other name
    assert daemon.poses.count() == 2
    daemon.close()


@needs_root
@pytest.mark.parametrize("serving", [False, True])
def test_a_database_another_user_may_change_is_refused(tmp_path, serving):
    sticky = tmp_path / "shared"
    sticky.mkdir()
    sticky.chmod(0o1777)  # /tmp: anyone may add a file, only its owner may move it
    theirs = sticky / "station.sqlite"
    open_store(theirs).close()
    os.chown(theirs, OTHER_UID, OTHER_UID)
    with pytest.raises(StorageError, match=rf"database file .* belongs to uid {OTHER_UID}.*: refused"):
        open_store(theirs, serving=serving)
    ours = sticky / "ours.sqlite"
    open_store(ours).close()  # our own file in a sticky folder is ours alone
    planted = sticky / "ours.sqlite-wal"  # a log planted beside it by another user
    planted.write_bytes(b"")
    os.chown(planted, OTHER_UID, OTHER_UID)
    with pytest.raises(StorageError, match=rf"ours.sqlite-wal belongs to uid {OTHER_UID}"):
        open_store(ours, serving=serving)
    folder = tmp_path / "their-folder"
    folder.mkdir()
    open_store(folder / "station.sqlite").close()
    folder.chmod(0o755)
    os.chown(folder, OTHER_UID, OTHER_UID)  # they may mv, rm or replace it
    with pytest.raises(StorageError, match=rf"the database folder .* belongs to uid {OTHER_UID}"):
        open_store(folder / "station.sqlite", serving=serving)


@pytest.mark.timeout(120)
def test_a_log_cut_under_a_running_daemon_loses_no_confirmed_pose(tmp_path, caplog):
    from daemon_support import move_to, running_daemon, settings_for, sim_board

    from daq.service.ipc import DaemonClient

    with sim_board(tmp_path, seed=1) as board, running_daemon(settings_for(tmp_path, board)) as daemon, \
            DaemonClient(daemon.socket_path) as client:
        confirmed = []
        for hole, elbow in (("C7", "up"), ("D8", "down"), ("E5", "up")):
            move_to(board, client, hole, 40, elbow)
            reply = client.request("capture", timeout_s=30, hole=hole, height_mm=40, settle_timeout_s=5)
            confirmed.append(reply["pose"]["id"])
            if hole == "D8":
                os.truncate(str(settings_for(tmp_path, board).db) + "-wal", 0)  # truncate -s 0 DB-wal
        assert "was cut short or rewritten while in use" in caplog.text  # said, in the daemon's log
        assert _in_the_file_alone(settings_for(tmp_path, board).db, tmp_path) == len(confirmed) == 3
