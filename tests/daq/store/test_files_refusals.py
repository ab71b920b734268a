"""The atomic writer refuses every target that is not a plain file of the caller's choosing."""

from __future__ import annotations

import os
import sqlite3
import stat

import pytest

from calibrate.errors import InputError
from daq.store.files import check_writable, write_atomic


def _wal_database(folder):
    db = folder / "live.sqlite"
    conn = sqlite3.connect(db)
    conn.execute("PRAGMA journal_mode = WAL")
    conn.execute("CREATE TABLE t (x)")
    conn.execute("INSERT INTO t VALUES (1)")
    conn.commit()
    return db, conn


def test_another_databases_sidecars_are_refused_by_name_and_by_header(tmp_path):
    db, conn = _wal_database(tmp_path)
    try:
        for suffix in ("-wal", "-shm"):
            side = tmp_path / f"live.sqlite{suffix}"
            assert side.exists()
            before = side.read_bytes()
            with pytest.raises(InputError, match="a file SQLite keeps beside the database"):
                write_atomic(side, "{}")
            assert side.read_bytes() == before
        # a copy of a write-ahead log under another name is still one
        stray = tmp_path / "renamed.log"
        stray.write_bytes((tmp_path / "live.sqlite-wal").read_bytes())
        with pytest.raises(InputError, match="a file SQLite keeps beside the database"):
            write_atomic(stray, "{}")
        # a -journal name beside a database, even before SQLite made one
        with pytest.raises(InputError, match="beside the database"):
            write_atomic(tmp_path / "live.sqlite-journal", "{}")
    finally:
        conn.close()
    assert [r[0] for r in sqlite3.connect(db).execute("SELECT x FROM t")] == [1]


def test_device_nodes_fifos_and_folders_are_refused(tmp_path):
    with pytest.raises(InputError, match="it is a device, not a regular file"):
        write_atomic("/dev/full", "{}")
    assert stat.S_ISCHR(os.stat("/dev/full").st_mode)  # still the device
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    with pytest.raises(InputError, match="it is a FIFO"):
        write_atomic(fifo, "{}")
    assert stat.S_ISFIFO(os.stat(fifo).st_mode)
    (tmp_path / "dir").mkdir()
    with pytest.raises(InputError, match="it is a folder"):
        write_atomic(tmp_path / "dir", "{}")


def test_a_symlink_in_the_last_component_is_never_followed(tmp_path):
    victim = tmp_path / "secret"
    victim.write_text("root's\n")
    victim.chmod(0o600)
    link = tmp_path / "index.html"
    link.symlink_to(victim)
    with pytest.raises(InputError, match="it is a symbolic link"):
        write_atomic(link, "<html>")
    assert victim.read_text() == "root's\n" and link.is_symlink()
    # a dangling link is refused too (it would create the file it names)
    dangling = tmp_path / "out.csv"
    dangling.symlink_to(tmp_path / "elsewhere.csv")
    with pytest.raises(InputError, match="it is a symbolic link"):
        write_atomic(dangling, "a,b\n")
    assert not (tmp_path / "elsewhere.csv").exists()
    # a linked folder on the way is fine: only the last component matters
    real = tmp_path / "real"
    real.mkdir()
    (tmp_path / "via").symlink_to(real)
    write_atomic(tmp_path / "via" / "f.txt", "ok\n")
    assert (real / "f.txt").read_text() == "ok\n"


def test_a_folder_others_may_write_without_the_sticky_bit_is_refused(tmp_path):
    shared = tmp_path / "shared"
    shared.mkdir()
    shared.chmod(0o777)
    with pytest.raises(InputError, match="may be written by every user"):
        check_writable(shared / "report.html")
    shared.chmod(0o1777)  # as /tmp: only a file's owner may remove or rename it
    write_atomic(shared / "report.html", "<html>")
    foreign = tmp_path / "alice"
    foreign.mkdir()
    foreign.chmod(0o770)
    os.chown(foreign, 65534, 65534) if os.getuid() == 0 else pytest.skip("chown needs root")
    with pytest.raises(InputError, match="may be written by other users"):
        write_atomic(foreign / "report.html", "<html>")
