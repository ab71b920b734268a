"""The nightly job's cost from 1,000 to 1,000,000 poses, one of them mis-tagged.

For each size a simulated arm's poses (every plate location in turn, 0.3
counts of seating jitter, 10-bit readings) are imported into a fresh
database with one pose mis-tagged (the next pose's hole and height), and ``armcal
calibrate``'s job (:func:`daq.nightly.run.calibrate_and_promote`: read the
poses, fit, identifiability, covariance, 5-fold cross-validation, working
volume, outlier guard, store) runs:

* **job**: ``armcal calibrate --json`` itself, a child process of this one:
  its wall time, CPU time (user + system: what the machine's load moves
  least) and peak RSS (the station's targets: 100 k <= 5 s and 250 MB, 1 M <=
  60 s and 1.5 GB), its decision, how far the mis-tagged pose had moved the
  fit before it was left out (``outlier_shift_sigma``) and how many poses it
  fitted;
* **baseline** (the sizes of ``--baseline-sizes``): the same command the way it
  ran before the fit's sample (:mod:`calibrate.sample` with its limit lifted:
  every pose fitted), on a copy of the same database, right after the job in
  the same run; the ratio of their CPU times; and how far the sample's fit is
  from the fit of every pose, in the latter's standard uncertainties (the
  Mahalanobis length of the parameters' difference: what justifies
  :data:`calibrate.sample.FIT_MAX_POSES`).

    python3 benchmarks/bench_nightly.py        # 1k, 10k, 100k, 1M (baseline up to 100k; about 10 minutes)
    python3 benchmarks/bench_nightly.py --sizes 1000 10000
    python3 benchmarks/bench_nightly.py --smoke     # 40 poses, both commands run in this process
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _bench import Child, add_smoke, armcal_command, child, print_machine, print_table

import calibrate.sample
from calibrate.simulate import capture_plan, perturbed_arm, simulate_poses
from calibrate.station import StationConfig
from daq.nightly.promotion import OutlierGuard, parameter_shift_sigma
from daq.store.storage import PoseRecord, open_store

SIZES = (1000, 10_000, 100_000, 1_000_000)
BASELINE_SIZES = (1000, 10_000, 100_000)
CHUNK = 50_000
JITTER_COUNTS = 0.3  # the seating jitter, stored as each pose's spread while it settled (as the daemon does)
SPREADS = {f"sd{j}_counts": JITTER_COUNTS for j in (1, 2, 3)}


def poses(station: StationConfig, n: int, seed: int) -> Iterator[PoseRecord]:
    """``n`` simulated poses, simulated a chunk at a time; the first one mis-tagged (the
    second one's hole and height: a real location of the plate, where the arm was not)."""
    rng = np.random.default_rng(seed)
    true = perturbed_arm(station, rng)
    for start in range(0, n, CHUNK):
        plan = capture_plan(station, min(CHUNK, n - start), rng)
        counts, targets = simulate_poses(true, station, plan, rng, jitter_counts=JITTER_COUNTS)
        if start == 0:
            plan[0], targets[0] = plan[1], targets[1]
        for (h, z, e), c, t in zip(plan, counts.tolist(), targets.tolist()):
            yield PoseRecord(hole=h, height_mm=z, elbow=e, x_m=t[0], y_m=t[1], z_m=t[2],
                             count1=c[0], count2=c[1], count3=c[2], **SPREADS)


#: ``armcal calibrate`` the way it ran before the fit's sample: every pose fitted
EVERY_POSE = ("import sys, calibrate.sample; calibrate.sample.FIT_MAX_POSES = 10**12; "
              "from daq.cli import main; sys.exit(main(sys.argv[1:]))")


def calibrate_child(db: Path, tmp: Path, every_pose: bool, in_process: bool = False) -> Child:
    """``armcal calibrate --json`` on ``db`` as a child process (now, or with every pose fitted);
    ``in_process``: the same command in this process (the smoke size: no interpreter started,
    so no figure but the decision means anything)."""
    if in_process:
        return calibrate_here(db, every_pose)
    env = {k: v for k, v in os.environ.items() if not k.startswith("ARMCAL_")} | {
        "ARMCAL_SYSTEM_CONFIG": str(tmp / "none.toml")}
    argv = [sys.executable, "-c", EVERY_POSE] if every_pose else armcal_command()
    run = child([*argv, "calibrate", "--db", str(db), "--json"], env, check=False)
    if run.exit_code not in (0, 3):
        raise SystemExit(f"armcal calibrate failed ({run.exit_code}) on {db.name}")
    return run


def _shift(value: float | None) -> str:
    return "not left out" if value is None else f"{value:.2g}"


def calibrate_here(db: Path, every_pose: bool) -> Child:
    """``armcal calibrate --json`` on ``db`` in this process (``every_pose``: the sample's limit lifted)."""
    from daq.cli import main as armcal

    limit = calibrate.sample.FIT_MAX_POSES
    calibrate.sample.FIT_MAX_POSES = 10**12 if every_pose else limit
    out = io.StringIO()
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(io.StringIO()):
            code = armcal(["calibrate", "--db", str(db), "--json"])
    finally:
        calibrate.sample.FIT_MAX_POSES = limit
    return Child(time.perf_counter() - t0, time.process_time() - c0, float("nan"), code, out.getvalue())


def one_size(n: int, tmp: Path, station: StationConfig, with_baseline: bool, seed: int,
             in_process: bool = False) -> list[object]:
    """Store ``n`` poses, run the job (and the baseline) on copies of them: the table's row."""
    db = tmp / f"poses{n}.sqlite"
    with open_store(db) as store:
        store.poses.import_records(poses(station, n, seed))
    copies = {label: tmp / f"poses{n}-{label}.sqlite" for label in ("job", "baseline")}
    runs = {}
    for label in ("job", "baseline") if with_baseline else ("job",):  # one at a time, on the same poses
        shutil.copyfile(db, copies[label])
        runs[label] = calibrate_child(copies[label], tmp, every_pose=label == "baseline", in_process=in_process)
    job = runs["job"]
    outcome = json.loads(job.stdout)
    with open_store(copies["job"]) as store:
        cal = store.calibrations.get(outcome["calibration_id"])
    row: list[object] = [f"{n:,}", f"{job.wall_s:.2f}", f"{job.cpu_s:.2f}", f"{job.rss_mb:.0f}",
                         outcome["promotion_code"], _shift(outcome.get("outlier_shift_sigma")), cal.n_poses]
    if not with_baseline:
        return [*row, "-", "-", "-", "-", "-"]
    base = runs["baseline"]
    with open_store(copies["baseline"]) as store:
        every = store.calibrations.get(json.loads(base.stdout)["calibration_id"])
    cov = every.record.fit.covariance_matrix
    assert cov is not None
    shift = parameter_shift_sigma(np.asarray(every.values), np.asarray(cal.values), cov, np.diag(cov) > 0)
    return [*row, f"{base.wall_s:.2f}", f"{base.cpu_s:.2f}", f"{base.rss_mb:.0f}",
            f"{job.cpu_s / base.cpu_s:.2f}", f"{shift:.2g}"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=list(SIZES), help="pose counts (default 1k to 1M)")
    ap.add_argument("--baseline-sizes", type=int, nargs="*", default=list(BASELINE_SIZES),
                    help="the sizes the baseline runs at too (default up to 100k: at 1M it needs minutes and GB)")
    ap.add_argument("--seed", type=int, default=2026, help="the simulated arm's and poses' seed")
    add_smoke(ap)
    args = ap.parse_args(argv)
    if args.smoke:
        args.sizes = args.baseline_sizes = [40]  # the job and the baseline, in this process
    print_machine()
    station = StationConfig()
    rows = []
    with tempfile.TemporaryDirectory(prefix="armcal-bench-nightly-") as tmp:
        for n in args.sizes:
            rows.append(one_size(n, Path(tmp), station, n in args.baseline_sizes, args.seed, in_process=args.smoke))
    print_table(["poses", "armcal calibrate s", "CPU s", "peak RSS MB", "decision", "mis-tag shift σ", "poses fitted",
                 "baseline s", "baseline CPU s", "baseline peak RSS MB", "CPU job / baseline", "sample vs all σ"],
                rows)
    print(f"targets: armcal calibrate at 100,000 poses <= 5 s and 250 MB, at 1,000,000 <= 60 s and 1.5 GB; "
          f"a fit reads at most {calibrate.sample.FIT_MAX_POSES:,} poses; flagged poses up to "
          f"{OutlierGuard().leave_out_share:.1%} of them are left out of the fit, more block promotion; "
          "'mis-tag shift σ': how far the mis-tagged pose had moved the fit before it was left out")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
