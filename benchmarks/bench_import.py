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

Prints rows/s, peak MB, and the ratios. Targets: 1 M rows in under 400 MB
and under a minute.
"""

from __future__ import annotations

import argparse
import random
import sys
import tempfile
from pathlib import Path

from _bench import add_smoke, armcal_command, print_machine, print_table, run_child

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


def run(argv: list[str]) -> tuple[float, float, str]:
    """(wall s, peak RSS MB, stdout) of one subprocess, its own peak (``wait4``)."""
    wall, rss_mb, _, out = run_child(argv)
    return wall, rss_mb, out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=1_000_000, help="rows of the streamed import (default 1,000,000)")
    ap.add_argument("--baseline-rows", type=int, default=250_000,
                    help="rows of the read-all baseline (default 250,000: it needs several GB for 1 M)")
    add_smoke(ap)
    args = ap.parse_args(argv)
    if args.smoke:
        args.rows = args.baseline_rows = 100  # one streamed import serves as both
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
            wall, mb, out = run(argv)
            results[label] = (n, wall, mb)
            rows.append([label, f"{n:,}", f"{wall:.1f}", f"{n / wall:,.0f}", f"{mb:.1f}", out[:60].replace("|", "/")])
        print_table(["run", "rows", "s", "rows/s", "MB peak", "its output"], rows)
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
