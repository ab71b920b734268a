"""The quick check's remembered verdict: bytes that passed are not checked again, any other bytes are.

A station file is built once; each test works on a copy of it.  What is
asserted is the decision (checked or remembered, refused or opened), never a
time: the check is counted by wrapping the store's own quick check.
"""

from __future__ import annotations

import json
import os
import shutil
import sqlite3
import stat
import subprocess
import sys

import pytest
from support import armcal_here, damaging_flip, flip_in_place, simulated_records

from daq.store import guard, storage
from daq.store.schema import PoseRecord
from daq.store.storage import open_store

REFUSING = (
    ("poses", "--db", "{db}", "--json"),
    ("calibrations", "--db", "{db}", "--json"),
    ("export", "--db", "{db}", "--out", "{out}"),
    ("plan", "--db", "{db}", "--n", "4", "--json"),
    ("exclude", "--db", "{db}", "3", "--reason", "seen on the plate"),
    ("report", "--db", "{db}", "--out", "{report}"),
    ("calibrate", "--db", "{db}", "--json"),
    ("verify", "--db", "{db}", "--json"),
)


@pytest.fixture(scope="module")
def sound(tmp_path_factory, true_arm):
    """A station file (40 poses) with nothing in its log, and the offset of a byte whose flip damages it."""
    path = tmp_path_factory.mktemp("sound") / "station.sqlite"
    with open_store(path) as store:
        store.poses.import_records(simulated_records(true_arm, 40, seed=9))
    guard.verdict_path(path).unlink(missing_ok=True)
    return path, damaging_flip(path)


@pytest.fixture
def checks(monkeypatch):
    """How many times the store ran SQLite's quick check."""
    ran = []
    real = storage._quick_check

    def counted(conn: sqlite3.Connection) -> str | None:
        ran.append(1)
        return real(conn)

    monkeypatch.setattr(storage, "_quick_check", counted)
    return ran


@pytest.fixture
def checked(sound, tmp_path, checks):
    """A copy of the station file, opened once: its verdict is remembered beside it."""
    db = tmp_path / "station.sqlite"
    shutil.copyfile(sound[0], db)
    open_store(db, create=False).close()
    assert len(checks) == 1 and guard.verdict_path(db).exists()
    return db


def _refused(db, tmp_path, command=REFUSING[0]) -> None:
    out, report = tmp_path / "out.csv", tmp_path / "report"
    before = db.read_bytes()
    done = armcal_here(*(a.format(db=db, out=out, report=report) for a in command))
    lines = [ln for ln in done.stderr.splitlines() if ln.strip()]
    assert done.returncode == 4 and len(lines) == 1, (command, done.stderr)
    assert "fails SQLite's integrity check" in done.stderr and "Traceback" not in done.stderr + done.stdout
    assert done.stdout == "" and not out.exists() and not report.exists() and db.read_bytes() == before


def test_a_file_unchanged_since_its_check_is_not_checked_again(checked, checks):
    first = armcal_here("poses", "--db", checked, "--json")
    again = armcal_here("poses", "--db", checked, "--json")
    assert first.returncode == again.returncode == 0 and first.stdout == again.stdout
    assert first.stdout.count("\n") == 40
    assert len(checks) == 1  # the open in the fixture checked it; neither command did
    verdict = json.loads(guard.verdict_path(checked).read_text())
    assert verdict["format"] == guard.VERDICT_FORMAT and verdict["sqlite"] == sqlite3.sqlite_version
    with guard.holding() as held:
        assert [e["db_sha256"] for e in verdict["passed"]] == [guard.ContentDigest.of(checked, held).db_sha256]
    assert stat.S_IMODE(guard.verdict_path(checked).stat().st_mode) == 0o644


def test_a_byte_flipped_in_place_with_its_times_restored_is_refused_by_every_command(checked, sound, tmp_path, checks):
    before = os.stat(checked)
    flip_in_place(checked, sound[1])
    after = os.stat(checked)
    assert (after.st_ino, after.st_size, after.st_mtime_ns) == (before.st_ino, before.st_size, before.st_mtime_ns)
    for command in REFUSING:  # every command that opens the database, each checking the file in full
        _refused(checked, tmp_path, command)
    assert len(checks) == 1 + len(REFUSING)


def test_a_flipped_copy_with_the_verdict_copied_beside_it_is_refused(checked, sound, tmp_path, checks):
    copy = tmp_path / "copy.sqlite"
    shutil.copy2(checked, copy)
    shutil.copy2(guard.verdict_path(checked), guard.verdict_path(copy))
    flip_in_place(copy, sound[1])
    _refused(copy, tmp_path)
    assert len(checks) == 2
    shutil.copyfile(checked, copy)  # the same bytes as the ones checked, under another name: believed
    assert armcal_here("poses", "--db", copy, "--json").returncode == 0 and len(checks) == 2


def test_a_log_changed_after_the_verdict_is_checked_again_and_refused(checked, checks, tmp_path):
    writer = sqlite3.connect(checked, isolation_level=None)  # another program's writer, not armcal's store
    try:
        writer.execute("PRAGMA wal_autocheckpoint = 0")
        roots = dict(writer.execute("SELECT name, rootpage FROM sqlite_master WHERE type = 'index'"))
        first, second = sorted(roots)[:2]
        writer.execute("PRAGMA writable_schema = ON")
        writer.execute("UPDATE sqlite_master SET rootpage = ? WHERE name = ?", (roots[second], first))
        assert os.path.getsize(guard.verdict_path(checked)) > 0
        assert os.path.getsize(checked.with_name(checked.name + "-wal")) > 0  # the change is in the log alone
        _refused(checked, tmp_path)  # the main file is the one checked, byte for byte
        assert len(checks) == 2
    finally:
        writer.close()


def test_through_a_link_the_log_and_the_verdict_are_the_linked_file_s(checked, checks, tmp_path):
    """SQLite follows a link to the database and keeps its log beside the linked file: the verdict is
    that file's, and a log damaged after it is checked again and refused through the link too."""
    link = tmp_path / "link.sqlite"
    link.symlink_to(checked)
    open_store(link, create=False).close()
    assert len(checks) == 1 and not guard.verdict_path(link).exists()  # the linked file's own verdict
    writer = sqlite3.connect(checked, isolation_level=None)
    try:
        writer.execute("PRAGMA wal_autocheckpoint = 0")
        roots = dict(writer.execute("SELECT name, rootpage FROM sqlite_master WHERE type = 'index'"))
        first, second = sorted(roots)[:2]
        writer.execute("PRAGMA writable_schema = ON")
        writer.execute("UPDATE sqlite_master SET rootpage = ? WHERE name = ?", (roots[second], first))
        assert os.path.getsize(checked.with_name(checked.name + "-wal")) > 0  # the change is in the log alone
        _refused(link, tmp_path)
        assert len(checks) == 2
    finally:
        writer.close()


def test_another_program_s_database_gets_no_verdict_beside_it(tmp_path, checks):
    other = tmp_path / "places.sqlite"
    conn = sqlite3.connect(other)
    conn.execute("CREATE TABLE moz_places (id INTEGER PRIMARY KEY, url TEXT)")
    conn.commit()
    conn.close()
    with pytest.raises(storage.StorageError, match="is not an armcal database"):
        open_store(other, create=False)
    assert len(checks) == 1 and sorted(p.name for p in tmp_path.iterdir()) == ["places.sqlite"]


def test_a_log_that_grew_is_checked_again_then_remembered(checked, checks):
    writer = sqlite3.connect(checked, isolation_level=None)
    try:
        writer.execute("PRAGMA wal_autocheckpoint = 0")
        writer.execute("UPDATE sessions SET operator = 'kim'")
        for _ in range(2):
            open_store(checked, create=False).close()
        assert len(checks) == 2  # checked once for the new log, then remembered
        assert len(json.loads(guard.verdict_path(checked).read_text())["passed"]) == 2
    finally:
        writer.close()


@pytest.mark.parametrize("spoil", ["others may write it", "a hard link", "a symbolic link", "another file"])
def test_a_verdict_file_not_to_be_trusted_is_not_believed_nor_replaced(checked, checks, tmp_path, spoil):
    verdict = guard.verdict_path(checked)
    if spoil == "others may write it":
        verdict.chmod(0o666)
    elif spoil == "a hard link":
        os.link(verdict, tmp_path / "elsewhere")
    elif spoil == "a symbolic link":
        shutil.move(verdict, tmp_path / "target")
        verdict.symlink_to(tmp_path / "target")
    else:
        verdict.write_text("station notes\n")
    before = verdict.read_bytes()
    open_store(checked, create=False).close()
    assert len(checks) == 2 and verdict.read_bytes() == before


def test_another_sqlite_s_verdict_is_not_this_one_s(checked, checks):
    verdict = guard.verdict_path(checked)
    doc = json.loads(verdict.read_text())
    verdict.write_text(json.dumps({**doc, "sqlite": "3.0.0"}))
    open_store(checked, create=False).close()
    assert len(checks) == 2 and json.loads(verdict.read_text())["sqlite"] == sqlite3.sqlite_version


def test_checks_in_a_second_store_leave_the_first_one_s_locks_and_its_log_alone(checked):
    """A daemon's store, a second store of the same file in the same process (its checks read the file),
    then another program's reader that closes: the daemon's log is still there and still its own."""
    with open_store(checked, create=False) as serving:
        serving.poses.add(PoseRecord(hole="C7", height_mm=40.0, x_m=-0.3, y_m=0.1, z_m=0.04,
                                    count1=1, count2=2, count3=3))
        open_store(checked, create=False).close()  # a closed descriptor would drop the serving store's locks
        reader = "import sqlite3, sys; c = sqlite3.connect(sys.argv[1]); c.execute('PRAGMA user_version'); c.close()"
        subprocess.run([sys.executable, "-c", reader, str(checked)], check=True, timeout=60)
        assert checked.with_name(checked.name + "-wal").exists() and serving._guard.problem() is None
