"""Measure the working-volume rule: predicted tip uncertainty against the real error.

For many simulated arms (manufacturing errors as in calibrate.simulate) and
several kinds of capture session (well spread, one plate height, one elbow,
a few poses), fit with the default (whitened, MAP) calibration and print,
per kind of session:

* the largest predicted standard uncertainty of the tip over the working
  volume (``volume_uncertainty_mm["max"]``), min / median / max over arms;
* the real error over the whole volume (ΣRMS at every hole, height and
  elbow, the true arm's counts) of the fit, as a ratio to the nominal arm's
  (below 1: the calibration is better everywhere than no calibration);
* how many sets the configured limit
  (``station.calibration.max_volume_uncertainty_mm``) passes, and whether
  any set that passes predicts the volume worse than the nominal arm.

The default limit of armcal was chosen from these figures (docs/calibration.md).

    python3 benchmarks/bench_volume.py              # 40 arms, about a minute
    python3 benchmarks/bench_volume.py --seeds 10
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _bench import add_smoke, print_machine, print_table

from calibrate.fit import FitOptions, predict_tip_m, run_calibration
from calibrate.params import nominal_vector
from calibrate.simulate import capture_plan, perturbed_arm, simulate_poses
from calibrate.station import StationConfig
from calibrate.volume import working_volume


def volume_error_m(params15, counts, targets, station) -> float:
    err = targets - predict_tip_m(params15, counts, station)
    return float(np.linalg.norm(np.sqrt(np.mean(err**2, axis=0))))


def sessions(station, rng):
    """(name, plan) of each kind of session for one arm."""
    spread = lambda n: capture_plan(station, n, rng)  # noqa: E731
    out = [(f"well spread, {n} poses", spread(n)) for n in (12, 24, 60)]
    for h in station.plate.heights_mm:
        out.append((f"height {h:g} only, 60 poses", [(lab, h, e) for lab, _, e in spread(60)]))
    for e in ("up", "down"):
        out.append((f"elbow {e} only, 60 poses", [(lab, h, e) for lab, h, _ in spread(60)]))
    out.append(("6 random poses", spread(6)))
    out.append(("8 random poses", spread(8)))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=40, help="number of simulated arms (default 40)")
    add_smoke(ap)
    args = ap.parse_args(argv)
    if args.smoke:
        args.seeds = 1
    print_machine()
    station = StationConfig()
    limit = station.calibration.max_volume_uncertainty_mm
    grid = working_volume(station)
    grid_plan = [(lab, h, e) for lab, h, e in zip(grid.labels, grid.heights_mm.tolist(), grid.elbows)]
    nominal = nominal_vector(station)
    rows: dict[str, list[tuple[float, float]]] = {}
    start = time.perf_counter()
    for seed in range(args.seeds):
        rng = np.random.default_rng([seed, 77])
        true = perturbed_arm(station, rng)
        vc, vt = simulate_poses(true, station, grid_plan, rng)
        base = volume_error_m(nominal, vc, vt, station)
        for name, plan in sessions(station, rng):
            counts, targets = simulate_poses(true, station, plan, rng)
            rep = run_calibration(counts, targets, station, FitOptions(holdout=False))
            ratio = volume_error_m(rep.estimated, vc, vt, station) / base
            rows.setdefault(name, []).append((rep.volume_uncertainty_mm["max"], ratio))
    print(f"{args.seeds} simulated arms, {len(grid_plan)} volume locations, limit {limit:g} mm, "
          f"{time.perf_counter() - start:.1f} s")
    out = []
    for name, vals in rows.items():
        sig = np.array([v[0] for v in vals])
        ratio = np.array([v[1] for v in vals])
        passed = sig <= limit
        bad = int(np.sum(passed & (ratio >= 1.0)))
        out.append([name, f"{sig.min():.3f}", f"{np.median(sig):.3f}", f"{sig.max():.3f}",
                    f"{np.median(ratio):.3f}", f"{ratio.max():.3f}", f"{int(passed.sum())}/{len(sig)}", bad])
    print_table(["session", "volume max σ mm: min", "median", "max", "volume error / nominal: median", "max",
                 "pass", "worse & pass"], out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
