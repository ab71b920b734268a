"""Memory and speed of ``armcal import`` on a large CSV file.

Run: ``python3 benchmarks/bench_import.py [--rows 1000000] [--baseline-rows 250000]``.

Writes a CSV of plate-tagged poses (``count1,count2,count3,hole,height_mm,
elbow,note``), then imports it, each run in its own subprocess so that its
peak resident memory (``ru_maxrss`` from ``wait4``) is its own:

- ``armcal import``: the command as a user runs it (the file streamed in
  chunks inside one transaction);
- baseline *read-all*: the way the import worked before, written out here:
  the whole file read into a string, every row checked and kept as a
  ``PoseRecord`` list, then stored in one transaction;
- baseline *csv only*: Python's ``csv.reader`` over the file, nothing checked
  or stored: the floor of any CSV import in Python.

Then the import as it is against the code path it replaced (``--compare-rows``,
default 200,000 rows; written out here: the per-row count parser, the digest
that formats every row's place, the per-field row copy and SQLite's default
page cache), each in its own child process, alternating, the best of two
each: CPU seconds (user + system), wall seconds and their ratio.

Prints rows/s, peak MB, and the ratios. Targets: 1 M rows in under 400 MB
and under a minute.
"""

from __future__ import annotations

import argparse
import hashlib
import random
import sys
import tempfile
from pathlib import Path

from _bench import Child, add_smoke, armcal_command, child, print_machine, print_table

TARGET_MB = 400.0
TARGET_S = 60.0

READ_ALL = r"""
import csv, io, sys
from calibrate.station import StationConfig
from daq.store import csvio
from daq.store.storage import PoseRecord, open_store
from daq.store.tables import ImportSource
path, db = sys.argv[1], sys.argv[2]
station = StationConfig()
text = open(path, encoding="utf-8-sig").read()
rows = list(csv.reader(io.StringIO(text, newline="")))
keys = [h.strip().lower() for h in rows[0]]
records = []
for cells in rows[1:]:
    row = {k: c.strip() for k, c in zip(keys, cells)}
    records.append(PoseRecord(**csvio._pose_from_row(row, station, True, False)))
with open_store(db) as store:
    store.poses.import_records(records, ImportSource(source_file=path))
print(len(records))
"""

CSV_ONLY = r"""
import csv, sys
n = 0
with open(sys.argv[1], newline="", encoding="utf-8-sig") as fh:
    for _ in csv.reader(fh):
        n += 1
print(n - 1)
"""


USE_PATH = r"""
import sys
sys.path.insert(0, "benchmarks")
from bench_import import use_code_path
from daq.cli import main
use_code_path(sys.argv[1])
sys.exit(main(["import", "--db", sys.argv[3], sys.argv[2]]))
"""


# The old code's names, bound once by use_code_path("before") as the old modules bound them at import:
# an import statement in each call would charge the baseline a cost the old code never paid.
parse_int = _RowError = POSE_COLUMNS = None  # type: ignore[assignment]


def _count_before(row: dict[str, str], col: str, counts_per_turn: int) -> int:
    """The count parser before: :func:`daq.numbers.parse_int` for every cell."""
    text = row[col]
    if not text:
        raise _RowError(f"{col} is empty")
    try:
        value = parse_int(text)
    except ValueError:
        raise _RowError(f"{col} {text!r} is not a whole number (ASCII digits 0-9)") from None
    if not 0 <= value < counts_per_turn:
        raise _RowError(f"{col} {value} is outside 0..{counts_per_turn - 1}")
    return value


class _DigestBefore:
    """The content digest before: every row's place formatted again, the sum reduced at every row."""

    def __init__(self) -> None:
        self._sum = 0
        self.rows = 0

    @staticmethod
    def key(rec) -> bytes:
        hole = "" if rec.hole is None else rec.hole.strip().upper()
        height = "" if rec.height_mm is None else f"{rec.height_mm:.6f}"
        xyz = ",".join(str(round(v * 1e9)) for v in (rec.x_m, rec.y_m, rec.z_m))
        return f"{hole}|{height}|{rec.elbow or ''}|{xyz}|{rec.count1},{rec.count2},{rec.count3}".encode()

    def add(self, rec) -> None:
        digest = hashlib.sha256(self.key(rec)).digest()
        self._sum = (self._sum + int.from_bytes(digest, "big")) % (1 << 256)
        self.rows += 1

    def hexdigest(self) -> str:
        return f"{self._sum:064x}"


def _pose_values_before(rec, created_utc: str, session_id: int | None = None) -> list:
    fields = rec.__dict__
    values = [fields[c] for c in POSE_COLUMNS]
    if session_id is not None:
        values[POSE_COLUMNS.index("session_id")] = session_id
    values.append(created_utc)
    return values


def use_code_path(which: str) -> None:
    """``before``: the import's code path before (see the module docstring) patched in; ``now``: as it is."""
    from daq.store import csvio
    from daq.store.tables import poses

    if which == "before":
        global parse_int, _RowError, POSE_COLUMNS
        from daq.numbers import parse_int
        from daq.store.csvio import _RowError
        from daq.store.schema import POSE_COLUMNS

        csvio._count = _count_before
        poses.RowsDigest = _DigestBefore
        poses._pose_values = _pose_values_before
        poses.IMPORT_CACHE_KIB = None
    elif which != "now":
        raise SystemExit(f"unknown code path {which!r}")


def _in_this_process(which: str, csv_path: Path, db: str) -> Child:
    """The import by one code path in this process (``--smoke``: no interpreter started), patches undone."""
    import contextlib
    import io
    import time

    from daq.cli import main
    from daq.store import csvio
    from daq.store.tables import poses

    saved = (csvio._count, poses.RowsDigest, poses._pose_values, poses.IMPORT_CACHE_KIB)
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        use_code_path(which)
        with contextlib.redirect_stdout(io.StringIO()) as out:
            code = main(["import", "--db", db, str(csv_path)])
    finally:
        csvio._count, poses.RowsDigest, poses._pose_values, poses.IMPORT_CACHE_KIB = saved
    return Child(time.perf_counter() - t0, time.process_time() - c0, 0.0, code, out.getvalue())


def compare_paths(tmp: str, csv_path: Path, rows: int,
                  smoke: bool) -> tuple[list[list[object]], dict[str, tuple[float, float]]]:
    """The import before and now, alternating, each in its own process: table rows and the best
    (CPU s, wall s) of each path."""
    best: dict[str, tuple[float, float]] = {}
    table: list[list[object]] = []
    for k, which in enumerate(("before", "now") if smoke else ("before", "now", "before", "now")):
        db = f"{tmp}/{which}{k}.sqlite"
        ran = (_in_this_process(which, csv_path, db) if smoke
               else child([sys.executable, "-c", USE_PATH, which, str(csv_path), db]))
        cpu, wall = best.get(which, (float("inf"), float("inf")))
        best[which] = (min(cpu, ran.cpu_s), min(wall, ran.wall_s))
        table.append([f"import, code path {which}", f"{rows:,}", f"{ran.wall_s:.1f}", f"{ran.cpu_s:.1f}",
                      f"{rows / ran.cpu_s:,.0f}", f"{ran.rss_mb:.1f}"])
    return table, best


def write_csv(path: Path, rows: int, seed: int = 1) -> None:
    rng = random.Random(seed)
    holes = [f"{c}{r}" for c in "ABCDEFGHIJ" for r in range(1, 16)]
    with path.open("w") as fh:
        fh.write("count1,count2,count3,hole,height_mm,elbow,note\n")
        for i in range(rows):
            fh.write(
                f"{rng.randrange(1024)},{rng.randrange(1024)},{rng.randrange(1024)},"
                f"{rng.choice(holes)},{rng.choice((0, 40, 80))},{rng.choice(('up', 'down'))},row {i}\n"
            )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=1_000_000, help="rows of the streamed import (default 1,000,000)")
    ap.add_argument("--compare-rows", type=int, default=200_000,
                    help="rows of the import run with the code path before and as it is (default 200,000)")
    ap.add_argument("--baseline-rows", type=int, default=250_000,
                    help="rows of the read-all baseline (default 250,000: it needs several GB for 1 M)")
    add_smoke(ap)
    args = ap.parse_args(argv)
    if args.smoke:
        args.rows = args.baseline_rows = args.compare_rows = 100  # one streamed import serves as both
    print_machine()
    armcal = armcal_command()
    with tempfile.TemporaryDirectory(prefix="armcal-bench-") as tmp:
        big, small = Path(tmp) / "big.csv", Path(tmp) / "small.csv"
        write_csv(big, args.rows)
        if args.baseline_rows == args.rows:
            small = big
        else:
            write_csv(small, args.baseline_rows, seed=2)
        print(f"{args.rows:,} rows ({big.stat().st_size / 1e6:.1f} MB), "
              f"baseline {args.baseline_rows:,} rows ({small.stat().st_size / 1e6:.1f} MB)")
        results = {}
        rows: list[list[object]] = []
        runs = [
            ("csv only", [sys.executable, "-c", CSV_ONLY, str(big)], args.rows),
            ("armcal import", [*armcal, "import", "--db", f"{tmp}/stream.sqlite", str(big)], args.rows),
            ("armcal import (baseline rows)", [*armcal, "import", "--db", f"{tmp}/stream_small.sqlite", str(small)],
             args.baseline_rows),
            ("read-all baseline", [sys.executable, "-c", READ_ALL, str(small), f"{tmp}/readall.sqlite"],
             args.baseline_rows),
        ]
        for label, argv, n in runs:
            if small == big and label == "armcal import (baseline rows)":  # the same file: the same run
                results[label] = results["armcal import"]
                continue
            ran = child(argv)
            wall, mb, out = ran.wall_s, ran.rss_mb, ran.stdout
            results[label] = (n, wall, mb)
            rows.append([label, f"{n:,}", f"{wall:.1f}", f"{ran.cpu_s:.1f}", f"{n / wall:,.0f}", f"{mb:.1f}",
                         out[:60].replace("|", "/")])
        print_table(["run", "rows", "s", "CPU s", "rows/s", "MB peak", "its output"], rows)
        mid = Path(tmp) / "compare.csv"
        write_csv(mid, args.compare_rows, seed=3)
        paths, best = compare_paths(tmp, mid, args.compare_rows, args.smoke)
        print_table(["run", "rows", "wall s", "CPU s", "rows per CPU s", "MB peak"], paths)
    (b_cpu, b_wall), (n_cpu, n_wall) = best["before"], best["now"]
    print(f"import at {args.compare_rows:,} rows, best of two: CPU {n_cpu:.1f} s now against {b_cpu:.1f} s before "
          f"({n_cpu / b_cpu:.2f}x), wall {n_wall:.1f} s against {b_wall:.1f} s ({n_wall / b_wall:.2f}x); "
          f"at 1 M rows that is {n_cpu / args.compare_rows * 1e6:.0f} CPU s now, {b_cpu / args.compare_rows * 1e6:.0f} "
          "before")
    n, wall, mb = results["armcal import"]
    _, csv_wall, _ = results["csv only"]
    sn, s_wall, s_mb = results["armcal import (baseline rows)"]
    bn, b_wall, b_mb = results["read-all baseline"]
    print(f"armcal import at {n:,} rows: {wall:.1f} s ({wall / TARGET_S:.2f} of the {TARGET_S:.0f} s target), "
          f"{mb:.0f} MB ({mb / TARGET_MB:.2f} of the {TARGET_MB:.0f} MB target)")
    print(f"speed: {n / wall:,.0f} rows/s = {(n / wall) / (n / csv_wall):.2f}x a bare csv.reader, "
          f"{(sn / s_wall) / (bn / b_wall):.2f}x the read-all baseline at {bn:,} rows")
    print(f"memory at {bn:,} rows: {s_mb:.0f} MB streamed vs {b_mb:.0f} MB read-all ({b_mb / s_mb:.1f}x); "
          f"read-all grows by {(b_mb - s_mb) / bn * 1e6 / 1024:.2f} GB per million rows")
    ok = wall < TARGET_S and mb < TARGET_MB
    print("targets met" if ok else "TARGET MISSED")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
