"""Damaged copies of a station database: every command says one line, none shows a traceback.

Copies of a real station file are damaged in the ways disks and careless copies
damage them (one byte flipped, bytes flipped, a page scribbled over, the file cut
short, pages zeroed) at offsets drawn from a fixed seed, and each read or fit
command is run on each copy.  A copy that fails SQLite's quick check is refused
by every command, in one line with exit code 4, before anything is read or
written (no certificate, no export, no exclusion); on a copy that passes it a
command may succeed (the damage missed what it reads) or fail, but a failure is
one line on stderr with a non-zero exit.
"""

from __future__ import annotations

import shutil
import sqlite3

import numpy as np
import pytest

from daq.cli import main
from daq.store.storage import open_store
from tests.support import simulated_records

COMMANDS = (
    ("calibrations", "--db", "{db}", "--json"),
    ("export", "--db", "{db}", "--out", "{out}"),
    ("verify", "--db", "{db}", "--json"),
    ("plan", "--db", "{db}", "--n", "4", "--json"),
    ("poses", "--db", "{db}", "--json"),
    ("exclude", "--db", "{db}", "3", "--reason", "seen on the plate"),
)
ON_DAMAGED_ONLY = (("report", "--db", "{db}", "--out", "{report}"), ("calibrate", "--db", "{db}", "--json"))
"""Commands whose run on a sound copy costs a second or more (the report's plots, a fit): run where refusing
is the point (on a sound copy they read what any read command reads)."""


KINDS = ("flip", "scribble", "truncate", "zero-page", "one-byte")


def _damage(data: bytearray, rng: np.random.Generator, kind: str, page: int = 4096) -> tuple[str, bytearray]:
    n_pages = max(1, len(data) // page)
    if kind == "one-byte":
        data[int(rng.integers(100, len(data)))] ^= 1 << int(rng.integers(8))
    elif kind == "flip":
        for off in rng.integers(100, len(data), size=16):
            data[int(off)] ^= 0xFF
    elif kind == "scribble":
        p = int(rng.integers(1, n_pages))
        data[p * page: p * page + 512] = rng.integers(0, 256, 512, dtype=np.uint8).tobytes()
    elif kind == "truncate":
        del data[int(rng.integers(page, len(data))):]
    else:
        p = int(rng.integers(1, n_pages))
        data[p * page:(p + 1) * page] = bytes(page)
    return kind, data


@pytest.fixture(scope="module")
def station_file(tmp_path_factory, true_arm):
    path = tmp_path_factory.mktemp("station") / "station.sqlite"
    with open_store(path) as store:
        store.poses.import_records(simulated_records(true_arm, 40, seed=5))
        store.db.conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    return path


def _fails_quick_check(path) -> bool:
    conn = sqlite3.connect(path)  # SQLite's own verdict, not armcal's
    try:
        return conn.execute("PRAGMA quick_check").fetchall() != [("ok",)]
    except (sqlite3.DatabaseError, UnicodeDecodeError):
        return True
    finally:
        conn.close()


@pytest.mark.timeout(300)
def test_every_command_on_every_damaged_copy_says_one_line(station_file, tmp_path, capsys):
    rng = np.random.default_rng(20261225)
    original = station_file.read_bytes()
    seen = {"ok": 0, "refused": 0, "damaged": 0}
    for copy in range(15):
        kind, data = _damage(bytearray(original), rng, KINDS[copy % len(KINDS)])  # three of each kind
        db = tmp_path / f"copy{copy}.sqlite"
        db.write_bytes(bytes(data))
        damaged = _fails_quick_check(db)
        seen["damaged"] += damaged
        for command in COMMANDS + (ON_DAMAGED_ONLY if damaged else ()):
            work = tmp_path / "work.sqlite"
            shutil.copy(db, work)  # each command on a fresh copy of the same damage
            out_file, report = tmp_path / f"out{copy}.json", tmp_path / f"report{copy}"
            argv = [a.format(db=work, out=out_file, report=report) for a in command]
            code = main(argv)
            out, err = capsys.readouterr()
            assert "Traceback" not in err + out, (kind, argv, err)
            lines = [ln for ln in err.splitlines() if ln.strip()]
            if damaged:  # refused before anything is read or written
                assert code == 4 and len(lines) == 1 and "fails SQLite's integrity check" in err, (kind, argv, err)
                assert not out_file.exists() and not report.exists(), (kind, argv)
                assert work.read_bytes() == bytes(data), (kind, argv)
            elif code != 0:
                assert len(lines) == 1, (kind, argv, err)
            seen["ok" if code == 0 else "refused"] += 1
    assert seen["refused"] > 0 and seen["ok"] > 0  # the damage was real, and some of it missed
    assert 0 < seen["damaged"] < 15
