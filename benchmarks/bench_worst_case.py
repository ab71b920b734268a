"""The worst tip error's k = 2 bound (``worst_tip_error_bound_mm``): time per calibration.

Run: ``python3 benchmarks/bench_worst_case.py [--arms 20] [--repeats 5]``.

Every calibration (``armcal calibrate``, the nightly job, each fit of the
coverage benchmarks) computes this bound: 4000 draws of the parameter error
carried to 900 locations of the working volume.  For each of ``--arms``
simulated arms (24 well-spread poses, the default fit, not timed) the bound
is computed by the current code and by the baseline, the previous path run
in the same process: each draw formed in all 15 parameters (``dp = R z``)
and multiplied by the stacked (2700, 15) Jacobian in blocks of 1000, the
squared tip errors summed over a middle axis.  Printed: CPU seconds per
bound for each, their ratio, and the largest relative difference between
the two bounds (the same draws: only the rounding differs; the current path
multiplies in single precision, about 1e-7 of the bound).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _bench import add_smoke, print_machine, print_table

from calibrate.fit import FitOptions, run_calibration
from calibrate.jacobian import joint_space_jacobian
from calibrate.simulate import capture_plan, perturbed_arm, simulate_poses
from calibrate.station import StationConfig
from calibrate.volume import working_volume
from calibrate.worst_case import COVERAGE, SEED, TIP_SAMPLES, worst_tip_error_bound_mm


def baseline_bound_mm(params15, covariance15, station, n_samples=TIP_SAMPLES) -> float:
    """The previous path (the same draws, the same quantile)."""
    grid = working_volume(station)
    jac = joint_space_jacobian(np.asarray(params15, float), grid.angles_deg)
    m = jac.shape[0]
    flat = jac.reshape(3 * m, -1)
    cov = np.asarray(covariance15, float)
    w, v = np.linalg.eigh(0.5 * (cov + cov.T))
    dp = (v * np.sqrt(np.clip(w, 0.0, None))) @ np.random.default_rng(SEED).standard_normal((cov.shape[0], n_samples))
    worst = np.empty(n_samples)
    for start in range(0, n_samples, 1000):
        e = (flat @ dp[:, start:start + 1000]).reshape(m, 3, -1)
        worst[start:start + 1000] = np.sqrt(np.max(np.sum(e * e, axis=1), axis=0)) * 1e3
    return float(np.quantile(worst, COVERAGE))


def _cpu_per_call(fn, cases, station, repeats: int) -> tuple[float, list[float]]:
    for p, c in cases[:2]:
        fn(p, c, station)  # warm: the working volume's grid is cached
    t0 = time.process_time()
    for _ in range(repeats):
        out = [fn(p, c, station) for p, c in cases]
    return (time.process_time() - t0) / (repeats * len(cases)), out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arms", type=int, default=20, help="simulated arms (default 20)")
    ap.add_argument("--repeats", type=int, default=5, help="passes over the arms (default 5)")
    add_smoke(ap)
    args = ap.parse_args(argv)
    if args.smoke:
        args.arms, args.repeats = 2, 1
    print_machine()
    station = StationConfig()
    cases = []
    for seed in range(args.arms):
        rng = np.random.default_rng([seed, 5])
        true = perturbed_arm(station, rng)
        counts, targets = simulate_poses(true, station, capture_plan(station, 24, rng), rng)
        rep = run_calibration(counts, targets, station, FitOptions(holdout=False))
        cases.append((rep.estimated, rep.covariance))
    base_s, base = _cpu_per_call(baseline_bound_mm, cases, station, args.repeats)
    new_s, new = _cpu_per_call(worst_tip_error_bound_mm, cases, station, args.repeats)
    diff = max(abs(a - b) / b for a, b in zip(new, base))
    print(f"{len(cases)} calibrations x {args.repeats}, {TIP_SAMPLES} draws each")
    print_table(["path", "ms CPU a bound", "baseline / path"],
                [["baseline (previous path)", f"{base_s * 1e3:.1f}", "1.00"],
                 ["current", f"{new_s * 1e3:.1f}", f"{base_s / new_s:.2f}"]])
    print(f"largest relative difference of the bounds: {diff:.1e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
