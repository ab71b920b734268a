"""The store's work for one capture, as the station grows.

Run: ``python3 benchmarks/bench_capture_store.py [--poses 1000 100000 1000000] [--captures 50]``.

For each station size a temporary database is filled with that many poses
(one import session, spread over every plate location), then ``--captures``
captures' worth of store work is done the way the daemon does it
(:meth:`StationService.capture_now`): the duplicate check at the named hole
and height (one indexed look-up), the commit of the pose, reading it back,
the poses of the operator's session and the station's two pose counts.
Printed: milliseconds per capture (median and worst), and the same for the
way the duplicate check worked before (every pose of the station read to
find the taken locations), as a ratio in the same process; then the cost of
the checkpoint after each commit (a confirmed pose is in the database file
itself, not only in its log), as the median with it over the median without
it, interleaved on the same store; and what opening the store costs with its
quick check (every command pays it once).

Target: at most 50 ms of store work per capture at 1 M poses.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

from daq.store.tables import NewSession

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _bench import add_smoke, print_machine, print_table

from calibrate.station import StationConfig, all_holes
from daq.store.schema import PoseRecord
from daq.store.storage import open_store

TARGET_MS = 50.0


def fill(path: Path, n: int, station: StationConfig) -> None:
    """``n`` poses over every (hole, height, elbow) of the plate, in one transaction."""
    plate = station.plate
    locations = [(h, e) for height in plate.heights_mm for h in all_holes(plate, height) for e in ("up", "down")]
    with open_store(path) as store:
        sid = store.sessions.start(NewSession(operator="bench", source="import"))
        conn = store.db.conn
        conn.execute("BEGIN IMMEDIATE")
        rows = []
        for i in range(n):
            hole, elbow = locations[i % len(locations)]
            rows.append((sid, hole.label, hole.height_mm, hole.x_m, hole.y_m, hole.z_m, elbow,
                         i % 1024, (i * 7) % 1024, (i * 13) % 1024, "2026-01-01T00:00:00Z"))
            if len(rows) == 50_000:
                conn.executemany("INSERT INTO poses (session_id, hole, height_mm, x_m, y_m, z_m, elbow, count1,"
                                 " count2, count3, created_utc) VALUES (?,?,?,?,?,?,?,?,?,?,?)", rows)
                rows.clear()
        if rows:
            conn.executemany("INSERT INTO poses (session_id, hole, height_mm, x_m, y_m, z_m, elbow, count1,"
                             " count2, count3, created_utc) VALUES (?,?,?,?,?,?,?,?,?,?,?)", rows)
        conn.execute("COMMIT")


def one_capture(store, session_id: int, i: int, old_way: bool) -> float:
    t0 = time.perf_counter()
    if old_way:
        taken = [(p.hole, p.height_mm, p.elbow) for p in store.poses.rows() if p.hole and p.elbow]
    else:
        taken = store.poses.tags_at("C7", 40.0)
    assert isinstance(taken, list)
    pid = store.poses.add(PoseRecord(session_id=session_id, hole="C7", height_mm=40.0, x_m=-0.26, y_m=-0.02,
                                    z_m=0.04, elbow="up", count1=i % 1024, count2=200, count3=300))
    store.poses.get(pid)
    store.poses.rows(session_id=session_id, purpose=None)
    store.poses.count()
    store.poses.count(purpose="verification")
    return (time.perf_counter() - t0) * 1e3


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, nargs="+", default=[1000, 100_000, 1_000_000])
    ap.add_argument("--captures", type=int, default=50)
    ap.add_argument("--old-captures", type=int, default=3, help="captures timed the old way (slow at 1 M)")
    add_smoke(ap)
    args = ap.parse_args(argv)
    if args.smoke:
        args.poses, args.captures, args.old_captures = [1000], 3, 1
    print_machine()
    station = StationConfig()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.poses:
            path = Path(tmp) / f"s{n}.sqlite"
            fill(path, n, station)
            t0 = time.perf_counter()
            with open_store(path) as store:
                opened_ms = (time.perf_counter() - t0) * 1e3
                sid = store.sessions.start(NewSession(operator="operator"))
                new, log_only = [], []
                for i in range(args.captures):  # interleaved: the load changes both alike
                    store.checkpoint_each_commit = bool(i % 2 == 0)
                    (new if store.checkpoint_each_commit else log_only).append(
                        one_capture(store, sid, i, old_way=False))
                store.checkpoint_each_commit = True
                old = [one_capture(store, sid, i, old_way=True) for i in range(args.old_captures)]
            p50, p50_old = statistics.median(new), statistics.median(old)
            verdict = "ok" if p50 <= TARGET_MS and max(new) <= 4 * TARGET_MS else "OVER"
            ratio = p50 / statistics.median(log_only) if log_only else float("nan")
            rows.append([f"{n:,}", f"{p50:.2f}", f"{max(new):.2f}", f"{p50_old:.1f}", f"{p50_old / p50:.0f}", verdict,
                         f"{ratio:.2f}", f"{opened_ms:.0f}"])
    print_table(["poses", "ms/capture p50", "max", "old way p50", "old/new", f"target <= {TARGET_MS:g} ms",
                 "checkpoint each commit / log only", "open with its quick check ms"], rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
