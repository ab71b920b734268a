"""The calibration report (``armcal report``) at 100,000 and 1,000,000 poses: time and size.

Run: ``python3 benchmarks/bench_report.py [--sizes 100000 1000000] [--baseline-sizes 100000] [--keep DIR]``.

For each size a simulated arm's poses (plate holes, all heights, both
elbows, 10-bit readings) are written straight into a fresh database and
fitted once by the nightly job (setup, not timed); then the report of that
calibration is written, as ``armcal report`` does (the other methods fitted
for the convergence plot included), and timed, with the size of
``index.html`` and of the whole folder.

The baseline, run in the same process on the same calibration, is the
report's old path: the poses read one by one (``Store.pose`` for each id),
every stored pose read again as objects for the certificate's excluded
list, every pose drawn in the error plot and the plate map, one table row
a pose on the page, and the other methods fitted to every pose.  It is the
same code with its limits lifted, so it runs by default only at the smaller
size (at 1 M poses it took 4 min 34 s and wrote a 101 MB page).

Targets: 100,000 poses in at most 10 s and 3 MB of HTML; 1,000,000 in at
most 60 s.  Under each new path's line, where its time went, from the
report's own progress steps (reading the poses, the other methods' fits,
the certificate, the errors per pose, the plots and then the page and
``poses.csv``, writing the files).
"""

from __future__ import annotations

import argparse
import importlib
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from daq.store.tables import NewSession

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _bench import add_smoke, print_machine, print_table

from calibrate.simulate import capture_plan, perturbed_arm, simulate_poses
from calibrate.station import StationConfig
from daq.nightly.run import calibrate_and_promote
from daq.settings import Settings
from daq.store.storage import PoseColumns, open_store

TARGETS = {100_000: (10.0, 3.0), 1_000_000: (60.0, None)}  # poses: (s, MB of index.html)
UNLIMITED = 10**12


def make_db(path: Path, n: int, station: StationConfig) -> None:
    """``n`` simulated poses in a new database (straight SQL: setup, not what is measured), fitted once."""
    rng = np.random.default_rng(2026)
    true = perturbed_arm(station, rng)
    plan = capture_plan(station, n, rng)
    counts, targets = simulate_poses(true, station, plan, rng)
    with open_store(path) as store, store.transaction() as conn:
        sid = store.sessions.start(NewSession(operator="bench", source="import"))
        conn.executemany(
            "INSERT INTO poses (session_id, hole, height_mm, x_m, y_m, z_m, elbow, count1, count2, count3,"
            " created_utc) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, '2026-01-01T00:00:00Z')",
            ((sid, h, z, float(t[0]), float(t[1]), float(t[2]), e, int(c[0]), int(c[1]), int(c[2]))
             for (h, z, e), c, t in zip(plan, counts, targets)),
        )
        store.sessions.end(sid)
    with open_store(path) as store:
        calibrate_and_promote(store, station)


class StageClock:
    """The report's progress steps as a clock: seconds spent in each stage (until the next one starts)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self._stage: str | None = None
        self._since = time.perf_counter()

    def __call__(self, step) -> None:
        self._lap(step.stage)

    def _lap(self, stage: str | None) -> None:
        now = time.perf_counter()
        if self._stage is not None:
            self.seconds[self._stage] = self.seconds.get(self._stage, 0.0) + now - self._since
        self._stage, self._since = stage, now

    def done(self) -> str:
        self._lap(None)
        words = {"plots": "plots, then the page and poses.csv"}
        return ", ".join(f"{words.get(k, k)} {v:.1f} s" for k, v in self.seconds.items() if v >= 0.05)


def new_report(store, cal, settings: Settings, out: Path, progress=None, fit_missing: bool = True) -> None:
    from daq.nightly.compare import OtherMethods
    from daq.nightly.publish import build_report

    build_report(store, cal, settings, out, OtherMethods(fit_missing=fit_missing), progress=progress)


def old_report(store, cal, settings: Settings, out: Path, fit_missing: bool = True) -> None:
    """The report's old path: poses one by one, everything drawn and tabulated, fits on every pose."""
    from daq.nightly.certificate import gather_certificate
    from daq.nightly.compare import OtherMethods, report_histories
    from daq.nightly.report import ReportLimits, report_data, write_report

    poses = PoseColumns.of([store.poses.get(pid) for pid in cal.pose_ids])
    histories = report_histories(store, cal, poses, settings.station,
                                 OtherMethods(fit_missing=fit_missing, max_poses=UNLIMITED))
    store.poses.rows(include_excluded=True)  # the certificate's excluded list read every pose as an object
    cert = gather_certificate(store, cal, settings.station, settings.verification)
    data = report_data(cal, poses, settings.station, histories, certificate=cert)
    write_report(data, settings.station, out, protect=[settings.db],
                 limits=ReportLimits(table_rows=UNLIMITED, plot_poses=UNLIMITED))


def folder_mb(out: Path) -> tuple[float, float]:
    """(index.html MB, whole folder MB)."""
    return ((out / "index.html").stat().st_size / 1e6, sum(p.stat().st_size for p in out.iterdir()) / 1e6)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[100_000, 1_000_000])
    ap.add_argument("--baseline-sizes", type=int, nargs="*", default=[100_000],
                    help="sizes at which the old path runs too (default 100,000; it is slow)")
    ap.add_argument("--keep", metavar="DIR", help="keep the databases and reports in DIR")
    add_smoke(ap)
    args = ap.parse_args(argv)
    if args.smoke:
        args.sizes = args.baseline_sizes = [24]  # and no other method fitted for the convergence plot
    station = StationConfig()
    tmp = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="armcal-bench-report-"))
    tmp.mkdir(parents=True, exist_ok=True)
    # imports (matplotlib, scipy) paid before anything is timed, so the first path timed is not charged them
    for name in ("calibrate.fit", "daq.nightly.certificate", "daq.nightly.publish", "daq.nightly.report"):
        importlib.import_module(name)

    print_machine()
    rows: list[list[object]] = []
    notes: list[str] = []
    ok = True
    try:
        for n in args.sizes:
            db = tmp / f"poses{n}.sqlite"
            if not db.exists():
                t0 = time.perf_counter()
                make_db(db, n, station)
                notes.append(f"{n:,} poses: setup {time.perf_counter() - t0:.1f} s (poses stored and fitted once)")
            settings = Settings(db=db)
            results = {}
            with open_store(db) as store:
                cal = store.calibrations.active()
                assert cal is not None
                runs = [("new", new_report)] + ([("old", old_report)] if n in args.baseline_sizes else [])
                stages = ""
                for label, fn in runs:
                    out = tmp / f"report{n}-{label}"
                    shutil.rmtree(out, ignore_errors=True)
                    clock = StageClock()
                    t0 = time.perf_counter()
                    if label == "new":
                        fn(store, cal, settings, out, progress=clock, fit_missing=not args.smoke)
                        stages = clock.done()
                    else:
                        fn(store, cal, settings, out, fit_missing=not args.smoke)
                    wall = time.perf_counter() - t0
                    html_mb, all_mb = folder_mb(out)
                    results[label] = (wall, html_mb)
                    target = ""
                    if label == "new" and n in TARGETS:
                        t_s, t_mb = TARGETS[n]
                        met = wall <= t_s and (t_mb is None or html_mb <= t_mb)
                        ok = ok and met
                        target = (f"≤ {t_s:g} s" + (f", ≤ {t_mb:g} MB" if t_mb else "")
                                  + (": met" if met else ": MISSED"))
                    rows.append([f"{n:,}", label, f"{wall:.1f}", f"{html_mb:.2f}", f"{all_mb:.1f}", target or "-"])
                    if label == "new":
                        notes.append(f"{n:,} poses, new path: where: {stages}")
            if "old" in results:
                (nw, nh), (ow, oh) = results["new"], results["old"]
                notes.append(f"{n:,} poses, new / old: time {nw / ow:.2f}, index.html {nh / oh:.3f} "
                             f"({ow / nw:.1f}x faster, {oh / nh:.0f}x smaller)")
    finally:
        if not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)
    print_table(["poses", "path", "time s", "index.html MB", "folder MB", "target"], rows)
    for note in notes:
        print(note)
    print("targets met" if ok else "TARGET MISSED")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
