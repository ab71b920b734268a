"""File tricks under a running writer: what a station loses, with the store's guard and without it.

Run: ``python3 benchmarks/bench_file_tricks.py [--rounds 5] [--poses 20] [--smoke]`` (``--smoke``: one
round of 5 poses each).

Each round starts a *daemon* process (a store opened as the daemon opens it)
that confirms ``--poses`` poses, then one trick is played on its files from
outside, the daemon confirms ``--poses`` more (or is refused), and it is
killed with SIGKILL (a crash, a power cut: nothing is closed).  The database
is then read with plain ``sqlite3`` and every pose the daemon confirmed, and
every exclusion another command confirmed, is looked for:

* ``truncate``: ``truncate -s 0 DB-wal`` after the first poses;
* ``rm-shm``: ``rm DB-shm``, then a second writer (``armcal exclude``) excludes
  a confirmed pose and reports success, then the daemon goes on;
* ``hard-link``: ``ln DB OTHER``, then a second writer excludes a confirmed
  pose through ``OTHER`` (and reports success, or is refused), then the daemon
  goes on.

Each trick runs twice in the same process: as the store was before its guard
(no checkpoint after each commit, no check of the log against its index, no
check of the index's identity: the daemon's old behaviour), and as it is now.
Printed per trick and mode: poses confirmed, confirmed poses lost,
exclusions confirmed and lost, the daemon's writes refused, files left that
fail SQLite's quick check, and rounds whose second writer did not find the
pose the daemon had confirmed (``split``: it saw another station).  Goal:
0 lost (poses and exclusions) and 0 split now (exit 1 when missed).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import signal
import sqlite3
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _bench import add_smoke, print_machine, print_table

from calibrate.errors import InputError, StorageError
from daq.store import guard
from daq.store.schema import PoseRecord
from daq.store.storage import open_store


def _pose(i: int) -> PoseRecord:
    return PoseRecord(hole="C7", height_mm=40.0, x_m=-0.3, y_m=0.1 + i * 1e-4, z_m=0.04, count1=i % 1024,
                      count2=200, count3=300, elbow="up")


def _unguarded() -> None:
    """The store as it was before its guard: the log, the index and the file's names taken on trust."""
    guard.FileGuard.log_problem = lambda self: None  # type: ignore[method-assign]
    guard.check_placement = lambda path, serving=False: None  # type: ignore[assignment]
    companion, problem = guard.FileGuard._companion_problem, guard.FileGuard.problem

    def wal_only(self, name, held, now, what):  # type: ignore[no-untyped-def]
        return companion(self, name, held, now, what) if name == "wal" else None

    def any_names(self):  # type: ignore[no-untyped-def]
        found = problem(self)
        return None if found is not None and found.kind == "links" else found

    guard.FileGuard._companion_problem = wal_only  # type: ignore[method-assign]
    guard.FileGuard.problem = any_names  # type: ignore[method-assign]


def _daemon(db: str, pipe, old: bool, n: int) -> None:
    if old:
        _unguarded()
    store = open_store(db, serving=True)
    store.checkpoint_each_commit = not old
    ids = [store.poses.add(_pose(i)) for i in range(n)]
    pipe.send(ids)
    pipe.recv()  # the trick was played
    refused = 0
    for i in range(n):
        try:
            ids.append(store.poses.add(_pose(n + i)))
        except StorageError:
            refused += 1
    pipe.send((ids, refused))
    signal.pause()  # killed here: nothing is closed


def _exclude(db: Path, path: Path, pose_id: int, old: bool) -> list[int] | None:
    """A second writer (a process of its own) excludes ``pose_id`` through ``path``; the exclusions it
    confirmed (None: it did not find the pose, it sees another station)."""
    ctx = mp.get_context("fork")
    ours, theirs = ctx.Pipe()

    def second() -> None:
        if old:
            _unguarded()
        try:
            with open_store(path) as store:
                store.poses.exclude(pose_id, "wrong hole", actor="ana")
            theirs.send([pose_id])
        except StorageError:  # refused: the file is not to be trusted
            theirs.send([])
        except InputError:  # the pose the daemon confirmed is not in the file it sees: the station split in two
            theirs.send(None)

    proc = ctx.Process(target=second)
    proc.start()
    done = ours.recv()
    proc.join()
    return done


def _trick(name: str, db: Path, confirmed: list[int], old: bool) -> list[int] | None:
    """Play the trick; the exclusions another command confirmed."""
    if name == "truncate":
        os.truncate(str(db) + "-wal", 0)
        return []
    if name == "hard-link":
        other = db.with_name("other.sqlite")
        os.link(db, other)
        return _exclude(db, other, confirmed[1], old)
    os.unlink(str(db) + "-shm")
    return _exclude(db, db, confirmed[1], old)


def _read(db: Path) -> tuple[set[int], set[int], bool]:
    conn = sqlite3.connect(db)
    try:
        sound = conn.execute("PRAGMA quick_check").fetchall() == [("ok",)]
        ids = {r[0] for r in conn.execute("SELECT id FROM poses")}
        excluded = {r[0] for r in conn.execute("SELECT id FROM poses WHERE excluded = 1")}
        return ids, excluded, sound
    except sqlite3.DatabaseError:
        return set(), set(), False
    finally:
        conn.close()


def one_round(name: str, old: bool, n: int, folder: Path) -> dict[str, int]:
    db = folder / f"{name}-{'old' if old else 'now'}.sqlite"
    ctx = mp.get_context("fork")
    ours, theirs = ctx.Pipe()
    proc = ctx.Process(target=_daemon, args=(str(db), theirs, old, n))
    proc.start()
    try:
        first = ours.recv()
        excluded = _trick(name, db, first, old)
        ours.send("go")
        confirmed, refused = ours.recv()
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.join()
    ids, now_excluded, sound = _read(db)
    split = excluded is None
    excluded = excluded or []
    return {"confirmed": len(confirmed), "lost": len(set(confirmed) - ids), "excluded": len(excluded),
            "exclusions_lost": len(set(excluded) - now_excluded), "refused": refused, "unsound": int(not sound),
            "split": int(split)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--poses", type=int, default=20, help="poses confirmed before the trick, and tried after")
    add_smoke(ap)
    args = ap.parse_args(argv)
    rounds, poses = (1, 5) if args.smoke else (args.rounds, args.poses)
    if poses < 2:
        print("bench_file_tricks: --poses must be at least 2 (a trick's second writer excludes the second pose)",
              file=sys.stderr)
        return 2
    print_machine()
    rows, missed = [], 0
    for name in ("truncate", "rm-shm", "hard-link"):
        for old in (True, False):
            total = dict.fromkeys(("confirmed", "lost", "excluded", "exclusions_lost", "refused", "unsound",
                                   "split"), 0)
            for _ in range(rounds):
                with tempfile.TemporaryDirectory() as tmp:
                    for key, value in one_round(name, old, poses, Path(tmp)).items():
                        total[key] += value
            if not old:
                missed += total["lost"] + total["exclusions_lost"] + total["split"]
            rows.append([name, "before" if old else "now", total["confirmed"], total["lost"], total["excluded"],
                         total["exclusions_lost"], total["refused"], total["unsound"], total["split"]])
    print_table(["trick", "store", "confirmed", "lost", "excl.", "excl. lost", "refused", "unsound", "split"], rows)
    print(f"goal (now: 0 lost, 0 exclusions lost, 0 split): {'met' if missed == 0 else 'missed'}")
    return 0 if missed == 0 else 1

if __name__ == "__main__":
    sys.exit(main())
