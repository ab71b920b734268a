"""Damaged copies of a station database: every command says one line, none shows a traceback.

Copies of a real station file are damaged in the ways disks and careless copies
damage them (bytes flipped, a page scribbled over, the file cut short, pages
zeroed) at offsets drawn from a fixed seed, and each read or fit command is run
on each copy.  A command may succeed (the damage missed what it reads) or fail,
but a failure is one line on stderr with a non-zero exit; a fit never runs on a
file that fails SQLite's quick check.
"""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from daq.cli import main
from daq.store.storage import open_store
from tests.support import simulated_records

COMMANDS = (
    ("calibrations", "--db", "{db}", "--json"),
    ("export", "--db", "{db}", "--out", "{out}"),
    ("calibrate", "--db", "{db}", "--json"),
    ("verify", "--db", "{db}", "--json"),
    ("plan", "--db", "{db}", "--n", "4", "--json"),
)


def _damage(data: bytearray, rng: np.random.Generator, page: int = 4096) -> tuple[str, bytearray]:
    kind = ("flip", "scribble", "truncate", "zero-page")[int(rng.integers(4))]
    n_pages = max(1, len(data) // page)
    if kind == "flip":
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
        store.import_poses(simulated_records(true_arm, 40, seed=5))
        store.db.conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    return path


@pytest.mark.timeout(300)
def test_every_command_on_every_damaged_copy_says_one_line(station_file, tmp_path, capsys):
    rng = np.random.default_rng(20261221)
    original = station_file.read_bytes()
    seen = {"ok": 0, "refused": 0}
    fitted_from_damaged = []
    for copy in range(24):
        kind, data = _damage(bytearray(original), rng)
        db = tmp_path / f"copy{copy}.sqlite"
        db.write_bytes(bytes(data))
        sound = None
        for command in COMMANDS:
            argv = [a.format(db=db, out=tmp_path / f"out{copy}.json") for a in command]
            work = tmp_path / "work.sqlite"
            shutil.copy(db, work)  # each command on a fresh copy of the same damage
            argv = [str(work) if a == str(db) else a for a in argv]
            code = main(argv)
            out, err = capsys.readouterr()
            assert "Traceback" not in err + out, (kind, argv, err)
            if code == 0:
                seen["ok"] += 1
            else:
                seen["refused"] += 1
                lines = [ln for ln in err.splitlines() if ln.strip()]
                assert len(lines) == 1, (kind, argv, err)
            if command[0] == "calibrate" and code == 0:
                if sound is None:
                    with open_store(db, create=False) as check:
                        sound = check.integrity_problem() is None
                if not sound:
                    fitted_from_damaged.append((copy, kind))
    assert not fitted_from_damaged
    assert seen["refused"] > 0 and seen["ok"] > 0  # the damage was real, and some of it missed
