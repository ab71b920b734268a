"""``armcal poses --json`` on a large station with and without the quick check's remembered verdict.

Run: ``nice -n 10 python3 benchmarks/bench_verdict.py [--sizes 1000 1000000] [--repeats 3] [--whole]``
(``--smoke``: one small store with no calibrations, checked in process, one run with its verdict: seconds).

For each size a station database is built once, as ``bench_scale.py`` builds
it (simulated 10-bit readings in import sessions of 10,000, 1 % verification
poses, 0.1 % excluded, three nightly calibrations listing every pose), then,
on that file and in this one run:

* in process: SHA-256 of the database and its log (what a remembered verdict
  costs: :class:`daq.store.guard.ContentDigest`) and SQLite's ``PRAGMA
  quick_check`` alone, each the median of ``--repeats``;
* ``armcal poses --json`` (its own process), alternately with no verdict
  beside the file (the full quick check runs, and its verdict is remembered)
  and with the verdict the previous run left: the time to its first line and
  its CPU time (user + system) and peak RSS (``VmHWM``) then; with ``--whole`` each run goes to its last
  line and the peak is the whole run's (``wait4``);
* the same command on the file with one byte flipped in place and its times
  put back (``touch -r``), the verdict still beside it: refused (exit 4) and
  how long the refusal took.

Targets at the larger size (issue: ``poses --json`` first line <= 2 s, peak
<= 150 MB, while a damaged file is refused): met with the verdict; the full
check's figures are printed beside them.  Exit 1 when a target is missed.
"""

from __future__ import annotations

import argparse
import os
import sqlite3
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

import bench_scale as scale  # noqa: E402 - the store builder, the fitted calibration, the launcher
from _bench import add_smoke, print_machine, print_table  # noqa: E402

from calibrate.station import StationConfig  # noqa: E402
from daq.store import guard  # noqa: E402

TARGETS = {"first_line_s": 2.0, "peak_mb": 150.0}
VARIANTS = ("full check", "verdict remembered")


def median_s(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    """The median wall and CPU (this process's) seconds of ``repeats`` calls of ``fn``."""
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return statistics.median(wall), statistics.median(cpu)


def raw_quick_check(db: Path) -> None:
    conn = sqlite3.connect(db)  # SQLite's own check, no armcal around it
    try:
        assert conn.execute("PRAGMA quick_check(5)").fetchall() == [("ok",)]
    finally:
        conn.close()


@dataclass(frozen=True)
class FirstLine:
    """One run of ``armcal poses --json``: wall and CPU seconds to its first line, its peak RSS, its exit."""

    wall_s: float
    cpu_s: float  # user + system of the command up to its first line (nan with --whole: the launcher's child)
    peak_mb: float  # at the first line, or of the whole run with --whole
    code: int


def cpu_s(pid: int) -> float:
    """A live process's CPU time so far (user + system), from ``/proc/PID/stat``."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def first_line(db: Path, whole: bool) -> FirstLine:
    """``armcal poses --json`` on ``db`` (see :class:`FirstLine`)."""
    argv = [sys.executable, "-m", "daq", "poses", "--db", str(db), "--json"]
    t0 = time.perf_counter()
    proc = scale.launched(argv) if whole else subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                                                text=True)
    assert proc.stdout is not None
    line = proc.stdout.readline()
    first = time.perf_counter() - t0
    cpu = float("nan") if whole or not line else cpu_s(proc.pid)
    if not line:  # refused: nothing on stdout
        proc.wait()
        return FirstLine(first, cpu, float("nan"), proc.returncode)
    if whole:
        for _ in proc.stdout:
            pass
        mb, _ = scale.peak_of(proc)
        return FirstLine(first, cpu, mb, 0)
    mb = scale.peak_mb(proc.pid)
    proc.kill()
    proc.communicate()
    return FirstLine(first, cpu, mb, 0)


def one_size(n: int, args: argparse.Namespace, tmp: Path, record_row: tuple | None) -> dict:
    db = tmp / f"n{n}" / "armcal.sqlite"
    db.parent.mkdir()
    out: dict = {"n": n, "build_s": scale.build_store(db, n, [], StationConfig(), record_row)}
    out["mb"] = db.stat().st_size / 1e6
    with guard.holding() as held:
        out["digest_s"], out["digest_cpu_s"] = median_s(lambda: guard.ContentDigest.of(db, held), args.repeats)
    out["quick_check_s"], out["quick_check_cpu_s"] = median_s(lambda: raw_quick_check(db), args.repeats)
    variants = VARIANTS[1:] if args.smoke else VARIANTS  # a smoke run checks in process, then runs with the verdict
    if args.smoke:
        from daq.store.storage import open_store

        open_store(db, create=False).close()
    runs: dict[str, list[FirstLine]] = {v: [] for v in variants}
    for _ in range(args.repeats):
        for variant in variants:
            if variant == "full check":
                guard.verdict_path(db).unlink(missing_ok=True)
            elif not guard.verdict_path(db).exists():
                raise SystemExit("the full check left no verdict beside the file")
            run = first_line(db, args.whole)
            if run.code != 0:
                raise SystemExit(f"armcal poses failed on the sound file (exit {run.code})")
            runs[variant].append(run)
        print(f"  {n:,} poses: " + ", ".join(f"{v} {runs[v][-1].wall_s:.2f} s" for v in variants), flush=True)
    out["runs"] = runs
    flip_root_page_type(db)
    refused = first_line(db, False)
    out["refused_s"], out["refused_code"] = refused.wall_s, refused.code
    return out


def flip_root_page_type(db: Path) -> None:
    """Flip the page-type byte of the poses table's root page in place, its times put back; check SQLite
    now refuses the file."""
    conn = sqlite3.connect(db)
    try:
        page_size = int(conn.execute("PRAGMA page_size").fetchone()[0])
        root = int(conn.execute("SELECT rootpage FROM sqlite_master WHERE name = 'poses'").fetchone()[0])
    finally:
        conn.close()
    before = os.stat(db)
    offset = (root - 1) * page_size + (100 if root == 1 else 0)
    with open(db, "r+b") as fh:
        fh.seek(offset)
        byte = fh.read(1)[0]
        fh.seek(offset)
        fh.write(bytes([byte ^ 0xFF]))
    os.utime(db, ns=(before.st_atime_ns, before.st_mtime_ns))
    try:
        raw_quick_check(db)
    except (AssertionError, sqlite3.DatabaseError):
        return
    raise SystemExit("the flipped byte did not damage the file")


def report(sizes: list[dict]) -> tuple[list[str], list[list[str]], bool]:
    """One row a figure, one column a size; whether the targets at the largest size are met."""
    med = statistics.median
    rows: list[tuple[str, Callable[[dict], float], str]] = [
        ("database file, MB", lambda r: r["mb"], ""),
        ("SHA-256 of the file and its log (in process), s", lambda r: r["digest_s"], ""),
        ("SHA-256 of the file and its log (in process), CPU s", lambda r: r["digest_cpu_s"], ""),
        ("PRAGMA quick_check alone (in process), s", lambda r: r["quick_check_s"], ""),
        ("PRAGMA quick_check alone (in process), CPU s", lambda r: r["quick_check_cpu_s"], ""),
    ]
    for variant in (v for v in VARIANTS if v in sizes[-1]["runs"]):
        rows += [(f"poses --json first line, {variant}, s (median)",
                  lambda r, v=variant: med(x.wall_s for x in r["runs"][v]), "first_line_s"),
                 (f"poses --json CPU to its first line, {variant}, s (median)",
                  lambda r, v=variant: med(x.cpu_s for x in r["runs"][v]), ""),
                 (f"poses --json peak RSS, {variant}, MB (worst)",
                  lambda r, v=variant: max(x.peak_mb for x in r["runs"][v]), "peak_mb")]
    rows.append(("one byte flipped, times put back: refused (exit 4) after, s", lambda r: r["refused_s"], ""))
    header = ["figure", *(f"{r['n']:,} poses" for r in sizes), f"target at {sizes[-1]['n']:,}"]
    lines, met_all = [], all(r["refused_code"] == 4 for r in sizes)
    for name, value, target in rows:
        big = value(sizes[-1])
        verdict = ""
        if target and "remembered" in name:
            met = big <= TARGETS[target]
            met_all = met_all and met
            verdict = f"<= {TARGETS[target]:g} {'met' if met else 'MISSED'}"
        lines.append([name, *(f"{value(r):.3f}" for r in sizes), verdict])
    lines.append(["refused with exit 4", *("yes" if r["refused_code"] == 4 else f"NO (exit {r['refused_code']})"
                                            for r in sizes), ""])
    return header, lines, met_all


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 1_000_000], metavar="POSES",
                    help="station sizes, poses (default 1000 1000000)")
    ap.add_argument("--repeats", type=int, default=3, help="runs of each variant at each size (default 3)")
    ap.add_argument("--whole", action="store_true",
                    help="let each run print every line: the peak RSS is the whole run's (minutes at 1 M)")
    add_smoke(ap)
    args = ap.parse_args(argv)
    if args.smoke:
        args.sizes, args.repeats = [300], 1
    print_machine()
    print(f"bench_verdict: sizes {', '.join(f'{n:,}' for n in args.sizes)} poses, {args.repeats} runs of each",
          flush=True)
    with tempfile.TemporaryDirectory(prefix="armcal-verdict-") as tmp:
        record_row = None if args.smoke else scale.fitted_record(Path(tmp), StationConfig())
        sizes = [one_size(n, args, Path(tmp), record_row) for n in args.sizes]
    header, lines, met = report(sizes)
    print_table(header, lines)
    return 0 if met else 1


if __name__ == "__main__":
    raise SystemExit(main())
