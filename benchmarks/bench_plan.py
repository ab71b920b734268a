"""Benchmark of the capture plan: N planned poses against 2N random ones, same arms.

Run:  python3 benchmarks/bench_plan.py [--arms 10] [--n 12] [--draws 11]

For each simulated arm (manufacturing errors as in calibrate.simulate), it
captures (10-bit readings, a count read as the centre of its bin, with a
little seating noise):

* the N poses of :func:`calibrate.plan.plan_poses` chosen from an empty
  station at the nominal arm (what ``armcal plan`` suggests before any pose);
* ``--draws`` random sets of 2N distinct poses (random hole, height and
  elbow among the reachable ones), the baseline;
* the space-filling suggestions the session gave before the plan
  (:func:`daq.service.capture.suggest_next`), N poses, for reference;

fits each with lm (the ``full`` parameter set) and measures the fitted
model's tip error against the true arm over the whole working volume: every
hole, height and elbow the true arm reaches, held out from every fit
(ΣRMS over the axes, mm).  Target: the planned N at least as good as the
median of the random 2N on most arms, and on the median arm.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from calibrate.arm import ArmModel
from calibrate.fit import FitOptions, run_calibration
from calibrate.metrics import rms_per_axis_m, sum_rms_m
from calibrate.params import ZERO, nominal_vector
from calibrate.plan import EXCHANGE_PASSES, candidate_poses, plan_poses
from calibrate.simulate import perturbed_arm, simulate_poses
from calibrate.station import StationConfig
from daq.service.capture import suggest_next

SEATING_COUNTS = 0.0  # 1-sigma of the tip seating, counts of each joint (0: pure 10-bit quantisation)


def model_error_mm(est, true_p, station, angles_deg, targets_m):
    """ΣRMS (mm) of the fitted arm over the volume with perfect joint readings.

    The fitted model reads a rotation from its own encoder zeros; the shaft
    turned ``angles_deg - true zeros`` from the true mounting, so the fitted
    arm sees ``est zeros + that`` (no quantisation, no counts convention).
    """
    seen_deg = np.asarray(angles_deg) - true_p[ZERO] + est[ZERO]
    return sum_rms_m(rms_per_axis_m(targets_m - ArmModel.of(est, station).tip_from_angles_m(seen_deg))) * 1e3


def fit_errors_mm(true_p, station, tags, rng, volume):
    """(model error, reading error) over the volume, ΣRMS mm, of an lm fit to ``tags``."""
    counts, targets = simulate_poses(true_p, station, list(tags), rng, jitter_counts=SEATING_COUNTS)
    est = run_calibration(counts, targets, station, FitOptions(method="lm", holdout=False)).estimated
    angles_v, read_c, targets_v = volume
    e_model = model_error_mm(est, true_p, station, angles_v, targets_v)
    e_read = sum_rms_m(rms_per_axis_m(targets_v - ArmModel.of(est, station).tip_m(read_c))) * 1e3
    return e_model, e_read


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arms", type=int, default=10)
    ap.add_argument("--n", type=int, default=12)
    ap.add_argument("--draws", type=int, default=11)
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--criterion", default="average", help="average, worst or d")
    ap.add_argument("--prior", default="weak", help="the plan's prior: weak or tolerances")
    ap.add_argument("--passes", type=int, default=EXCHANGE_PASSES, help="exchange passes after the greedy choice")
    args = ap.parse_args()
    station = StationConfig()
    nominal = nominal_vector(station)
    print(f"load average {os.getloadavg()[0]:.2f}; {args.arms} arms, N = {args.n}, {args.draws} random draws of 2N")
    t = time.perf_counter()
    cand_nominal = candidate_poses(station, nominal)
    plan = plan_poses(station, nominal, np.zeros((0, 3)), (), n=args.n, candidates=cand_nominal,
                      criterion=args.criterion, prior=args.prior, exchange_passes=args.passes)
    t_plan = time.perf_counter() - t
    planned = [(p.hole, p.height_mm, p.elbow) for p in plan.poses]
    spaced = [(s.hole, s.height_mm, s.elbow) for s in suggest_next(station, [], n=args.n)]
    print(f"plan of {args.n} from an empty station: {t_plan * 1e3:.0f} ms (900 candidates); "
          f"predicted worst tip uncertainty {plan.current_max_u_mm:.2f} -> {plan.poses[-1].predicted_max_u_mm:.3f} mm")
    print(f"  {' '.join(p.tag().replace(' ', '/') for p in plan.poses)}")
    print()
    print("| arm | planned N | random 2N median (min..max) | random N median | space-filling N | planned <= median 2N |")
    print("|---|---|---|---|---|---|")
    rows = []
    for a in range(args.arms):
        rng = np.random.default_rng([args.seed, a])
        true_p = perturbed_arm(station, rng)
        cand = candidate_poses(station, true_p)  # the volume the true arm reaches
        read_c, targets_v = simulate_poses(true_p, station, list(cand.tags), rng)
        volume = (cand.angles_deg, read_c, targets_v)
        reachable = set(cand.tags)
        e_plan = fit_errors_mm(true_p, station, [t for t in planned if t in reachable], rng, volume)
        e_space = fit_errors_mm(true_p, station, [t for t in spaced if t in reachable], rng, volume)
        e_rand2, e_rand1 = [], []
        for _ in range(args.draws):
            pick = rng.choice(len(cand.tags), 2 * args.n, replace=False)
            e_rand2.append(fit_errors_mm(true_p, station, [cand.tags[i] for i in pick], rng, volume))
            e_rand1.append(fit_errors_mm(true_p, station, [cand.tags[i] for i in pick[:args.n]], rng, volume))
        r2, r1 = np.array(e_rand2), np.array(e_rand1)
        med2, med1 = np.median(r2, axis=0), np.median(r1, axis=0)
        rows.append((*e_plan, *med2, *med1, *e_space))
        print(f"| {a} | {e_plan[0]:.3f} ({e_plan[1]:.3f}) | {med2[0]:.3f} ({med2[1]:.3f}) "
              f"[{r2[:, 0].min():.3f}..{r2[:, 0].max():.3f}] | {med1[0]:.3f} ({med1[1]:.3f}) | "
              f"{e_space[0]:.3f} ({e_space[1]:.3f}) | {'yes' if e_plan[0] <= med2[0] else 'no'} |")
    r = np.array(rows)
    wins = int(np.sum(r[:, 0] <= r[:, 2]))
    med = np.median(r, axis=0)
    print()
    print("model error over the working volume, ΣRMS mm (with the reading's own quantisation in brackets)")
    print(f"median over arms: planned N {med[0]:.3f} ({med[1]:.3f}), random 2N {med[2]:.3f} ({med[3]:.3f}), "
          f"ratio {med[0] / med[2]:.2f}; random N {med[4]:.3f} ({med[5]:.3f}); "
          f"space-filling N {med[6]:.3f} ({med[7]:.3f})")
    print(f"planned N <= median of random 2N on {wins} of {len(r)} arms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
