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
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _bench import add_smoke, print_machine

from calibrate.arm import ArmModel
from calibrate.fit import FitOptions, run_calibration
from calibrate.metrics import rms_per_axis_m, sum_rms_m
from calibrate.params import ZERO, nominal_vector
from calibrate.plan import (
    EXCHANGE_PASSES,
    PlanChoice,
    candidate_poses,
    design_bound_mm,
    design_terms,
    plan_poses,
    volume_rms_mm,
)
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


def predicted(terms, idx_sets):
    """Median predicted RMS tip uncertainty over the volume (mm) of designs (lists of candidate indices)."""
    return float(np.median([volume_rms_mm(terms.prior + terms.pose_info[list(i)].sum(axis=0), terms.volume_q)
                            for i in idx_sets]))


@dataclass(frozen=True, eq=False)
class _Plans:
    """What every simulated arm is measured against: the plan of N from an empty station
    (the nominal model), the space-filling N, the candidates and the run's settings."""

    args: argparse.Namespace
    station: StationConfig
    nominal: np.ndarray
    candidates: Any  # calibrate.plan.Candidates at the nominal arm
    planned: list[tuple[str, float, str]]
    spaced: list[tuple[str, float, str]]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arms", type=int, default=20)
    ap.add_argument("--n", type=int, default=12)
    ap.add_argument("--draws", type=int, default=11)
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--criterion", default="average", help="average, worst or d")
    ap.add_argument("--prior", default="weak", help="the plan's prior: weak or tolerances")
    ap.add_argument("--passes", type=int, default=EXCHANGE_PASSES, help="exchange passes after the greedy choice")
    add_smoke(ap)
    args = ap.parse_args(argv)
    if args.smoke:
        args.arms, args.draws, args.passes, args.n = 1, 1, 0, 8
    print_machine()
    plans = _plans(args)
    n, half = args.n, args.n // 2
    print()
    print("| arm | floor | planned N | random 2N median [min..max] | planned / random 2N | random N median "
          f"| space-filling N | {half} random + {n - half} planned | + {n - half} random | + {2 * n - half} random |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    _summary(np.array([_arm_row(plans, a) for a in range(args.arms)]), n, half)
    return 0


def _plans(args: argparse.Namespace) -> _Plans:
    """The plan from an empty station and what the plan's own linear model predicts of it."""
    station = StationConfig()
    nominal = nominal_vector(station)
    n = args.n
    print(f"{args.arms} arms, N = {n}, {args.draws} random draws of 2N")
    t = time.perf_counter()
    cand_nominal = candidate_poses(station, nominal)
    plan = plan_poses(station, nominal, np.zeros((0, 3)), (), PlanChoice(n=n, candidates=cand_nominal,
                      criterion=args.criterion, prior=args.prior, exchange_passes=args.passes))
    t_plan = time.perf_counter() - t
    planned = [(p.hole, p.height_mm, p.elbow) for p in plan.poses]
    spaced = [(s.hole, s.height_mm, s.elbow) for s in suggest_next(station, [], n=n)]
    print(f"plan of {n} from an empty station: {t_plan * 1e3:.0f} ms ({len(cand_nominal.tags)} candidates); "
          f"predicted worst tip uncertainty {plan.current_max_u_mm:.2f} -> {plan.poses[-1].predicted_max_u_mm:.3f} mm")
    print(f"  {' '.join(p.tag().replace(' ', '/') for p in plan.poses)}")
    # what the plan's own linear model predicts, at the nominal arm: the RMS tip
    # uncertainty over the volume of the plan, of random sets, and the least any N poses can give
    terms = design_terms(station, nominal, cand_nominal, args.prior)
    index = {tag: i for i, tag in enumerate(cand_nominal.tags)}
    pick_rng = np.random.default_rng([args.seed, 999])
    k = len(cand_nominal.tags)
    pred = {"planned N": predicted(terms, [[index[t] for t in planned]]),
            "any N poses (bound)": design_bound_mm(terms.pose_info, terms.volume_q, terms.prior, n),
            "random N": predicted(terms, [pick_rng.choice(k, n, replace=False) for _ in range(200)]),
            "random 2N": predicted(terms, [pick_rng.choice(k, 2 * n, replace=False) for _ in range(200)])}
    print("predicted RMS tip uncertainty over the volume (the plan's noise model, nominal arm, mm): "
          + ", ".join(f"{name} {v:.3f}" for name, v in pred.items()))
    return _Plans(args, station, nominal, cand_nominal, planned, spaced)


def _arm_row(plans: _Plans, a: int) -> tuple[float, ...]:
    """One simulated arm: the model and held-out errors of every design, printed as a table row."""
    args, station = plans.args, plans.station
    n, half = args.n, args.n // 2
    rng = np.random.default_rng([args.seed, a])
    true_p = perturbed_arm(station, rng)
    cand = candidate_poses(station, true_p)  # the volume the true arm reaches
    read_c, targets_v = simulate_poses(true_p, station, list(cand.tags), rng)
    floor = sum_rms_m(rms_per_axis_m(targets_v - ArmModel.of(true_p, station).tip_m(read_c))) * 1e3
    volume = (cand.angles_deg, read_c, targets_v)
    reachable = set(cand.tags)
    e_plan = fit_errors_mm(true_p, station, [t for t in plans.planned if t in reachable], rng, volume)
    e_space = fit_errors_mm(true_p, station, [t for t in plans.spaced if t in reachable], rng, volume)
    e_rand2, e_rand1 = [], []
    for _ in range(args.draws):
        pick = rng.choice(len(cand.tags), 2 * n, replace=False)
        e_rand2.append(fit_errors_mm(true_p, station, [cand.tags[i] for i in pick], rng, volume))
        e_rand1.append(fit_errors_mm(true_p, station, [cand.tags[i] for i in pick[:n]], rng, volume))
    # a session already under way: half the poses taken at random, the rest planned
    # from them (the nominal model, as on a station with no active calibration)
    first = [cand.tags[i] for i in rng.choice(len(cand.tags), half, replace=False)]
    first_counts, _ = simulate_poses(true_p, station, first, rng)
    rest = plan_poses(station, plans.nominal, first_counts, first, PlanChoice(
        n=n - half, candidates=plans.candidates, criterion=args.criterion, prior=args.prior,
        exchange_passes=args.passes))
    e_part = fit_errors_mm(true_p, station, first + [t for t in
                           ((p.hole, p.height_mm, p.elbow) for p in rest.poses) if t in reachable], rng, volume)
    others = [i for i, t in enumerate(cand.tags) if t not in set(first)]
    e_part1, e_part2 = [], []
    for _ in range(args.draws):
        pick = rng.choice(others, 2 * n - half, replace=False)
        e_part2.append(fit_errors_mm(true_p, station, first + [cand.tags[i] for i in pick], rng, volume))
        e_part1.append(fit_errors_mm(true_p, station, first + [cand.tags[i] for i in pick[:n - half]],
                                     rng, volume))
    r2, r1 = np.array(e_rand2), np.array(e_rand1)
    med2, med1 = np.median(r2, axis=0), np.median(r1, axis=0)
    p1, p2 = np.median(np.array(e_part1), axis=0), np.median(np.array(e_part2), axis=0)
    print(f"| {a} | {floor:.3f} | {e_plan[0]:.3f} ({e_plan[1]:.3f}) | {med2[0]:.3f} ({med2[1]:.3f}) "
          f"[{r2[:, 0].min():.3f}..{r2[:, 0].max():.3f}] | {e_plan[0] / med2[0]:.2f} ({e_plan[1] / med2[1]:.3f}) "
          f"| {med1[0]:.3f} ({med1[1]:.3f}) | {e_space[0]:.3f} ({e_space[1]:.3f}) "
          f"| {e_part[0]:.3f} ({e_part[1]:.3f}) | {p1[0]:.3f} ({p1[1]:.3f}) | {p2[0]:.3f} ({p2[1]:.3f}) |",
          flush=True)
    return (floor, *e_plan, *med2, *med1, *e_space, *e_part, *p1, *p2)


def _summary(r: np.ndarray, n: int, half: int) -> None:
    """The medians over the arms, and how often the plan beats random designs."""
    med = np.median(r, axis=0)
    print()
    print("model error over the working volume, ΣRMS mm (in brackets the held-out error with the reading's "
          "own quantisation, whose floor is the true arm's)")
    print(f"median over arms: floor {med[0]:.3f}; planned N {med[1]:.3f} ({med[2]:.3f}), random 2N {med[3]:.3f} "
          f"({med[4]:.3f}); random N {med[5]:.3f} ({med[6]:.3f}); space-filling N {med[7]:.3f} ({med[8]:.3f})")
    for label, j in (("model error", 0), ("held-out error", 1)):
        ratio = r[:, 1 + j] / r[:, 3 + j]
        part1 = r[:, 9 + j] / r[:, 11 + j]
        part2 = r[:, 9 + j] / r[:, 13 + j]
        print(f"{label}: planned N <= median of random 2N on {int(np.sum(ratio <= 1))} of {len(r)} arms, "
              f"median ratio {np.median(ratio):.3f}, worst {ratio.max():.2f}; "
              f"after {half} random poses, {n - half} planned <= {n - half} random on {int(np.sum(part1 <= 1))} "
              f"(median ratio {np.median(part1):.3f}), <= {2 * n - half} random on {int(np.sum(part2 <= 1))} "
              f"(median ratio {np.median(part2):.3f})")


if __name__ == "__main__":
    sys.exit(main())
