"""The nightly job's cost at 1,000, 10,000 and 100,000 poses.

For each size a simulated arm's poses are stored in a fresh database and
``armcal calibrate``'s job (:func:`daq.nightly.run.calibrate_and_promote`: read
the poses, fit, identifiability, covariance, 5-fold cross-validation,
working-volume uncertainty, outlier guard, store) is timed, with its peak
Python memory (tracemalloc, numpy included).  The baseline, run in the same
process on the same poses, does the fit's work the way it used to be done:
the identifiability analysis redone for every fold and every fold's lm fit
started cold from nominal.  Figures are printed as ratios to that baseline.

    python3 benchmarks/bench_nightly.py            # 1k, 10k, 100k (a few minutes)
    python3 benchmarks/bench_nightly.py --sizes 1000 10000
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from calibrate import fit
from calibrate.metrics import cv_folds
from calibrate.params import free_mask
from calibrate.simulate import capture_plan, perturbed_arm, simulate_poses
from calibrate.station import StationConfig
from daq.nightly.run import calibrate_and_promote
from daq.store.storage import PoseRecord, open_store


def cold_baseline(counts, targets, station) -> None:
    """The fit's work done the old way: identifiability in every fit, folds from nominal."""
    free = free_mask("full")
    setup = fit._setup(counts, targets, station, free, "joint", "tolerances")
    fit._solve(setup, setup.problem, "lm", np.random.default_rng(0), False, "linear", None)
    for test in cv_folds(len(counts), np.random.default_rng([0, 1])):
        train = np.setdiff1d(np.arange(len(counts)), test)
        s = fit._setup(counts[train], targets[train], station, free, "joint", "tolerances")
        fit._solve(s, s.problem, "lm", np.random.default_rng(0), False, "linear", None)


def measure(fn) -> tuple[float, float]:
    """(wall time s, peak traced memory MB) of one call."""
    tracemalloc.start()
    t0 = time.perf_counter()
    fn()
    elapsed = time.perf_counter() - t0
    peak = tracemalloc.get_traced_memory()[1] / 1e6
    tracemalloc.stop()
    return elapsed, peak


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000, 100000])
    args = ap.parse_args(argv)
    station = StationConfig()
    rng = np.random.default_rng(2026)
    true = perturbed_arm(station, rng)
    print(f"{'poses':>8}{'job (s)':>10}{'job peak (MB)':>15}{'fit alone (s)':>15}"
          f"{'baseline (s)':>14}{'baseline peak (MB)':>20}{'job / baseline':>16}")
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.sizes:
            plan = capture_plan(station, n, rng)
            counts, targets = simulate_poses(true, station, plan, rng)
            db = Path(tmp) / f"poses{n}.sqlite"
            with open_store(db) as store:
                store.import_poses([
                    PoseRecord(hole=h, height_mm=z, elbow=e, x_m=t[0], y_m=t[1], z_m=t[2],
                               count1=int(c[0]), count2=int(c[1]), count3=int(c[2]))
                    for (h, z, e), c, t in zip(plan, counts, targets)
                ])
            with open_store(db) as store:
                job_s, job_mb = measure(lambda: calibrate_and_promote(store, station))
            fit_s, _ = measure(lambda c=counts, t=targets: fit.run_calibration(c, t, station))
            base_s, base_mb = measure(lambda c=counts, t=targets: cold_baseline(c, t, station))
            print(f"{n:>8}{job_s:>10.2f}{job_mb:>15.0f}{fit_s:>15.2f}{base_s:>14.2f}{base_mb:>20.0f}"
                  f"{job_s / base_s:>16.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
