"""How often each swarm method's default run passes the convergence test, before and after the stopping rule.

Run:  nice python3 benchmarks/bench_convergence.py [--seeds 30] [--poses 12 29 60]
                                                   [--methods pso ga qpso sapso]

For every pose count and seed it simulates an arm with manufacturing errors
(:func:`calibrate.simulate.perturbed_arm`), a well-spread capture session
(:func:`calibrate.simulate.capture_plan`: every height, both elbows, holes
drawn over the whole plate) read by 10-bit encoders, and runs each swarm
method as ``armcal calibrate --method NAME --seed SEED`` does (the default
fit: ``full`` parameter set, joint-noise weighting, tolerance priors,
:func:`calibrate.fit.run_calibration` without cross-validation), twice:

* **now**: the methods' defaults (the stopping rule on the optimality gap
  with its budget, the whitened box of twice the nominal residual norm);
* **before**: the same code with the stopping rule off (exactly the paper's
  iteration count) and the box of once the nominal residual norm, the
  defaults before the rule.

It prints, per method and pose count, the share of runs that pass the
convergence test (optimality gap < 1e-3), the median and worst gap, the
median evaluations and iterations, and the solver's wall time now against
before (total over the seeds, same process, same data and seeds).  Target:
>= 95 % of the runs pass for every method at every pose count.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import sys
from pathlib import Path
from unittest import mock

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _bench import add_smoke, print_machine

from calibrate import swarm
from calibrate.fit import FitOptions, run_calibration
from calibrate.simulate import capture_plan, perturbed_arm, simulate_poses
from calibrate.solver_base import CONVERGENCE_TOL
from calibrate.station import StationConfig

METHODS = ("pso", "ga", "qpso", "sapso")


@contextlib.contextmanager
def before_the_rule():
    """The swarms as they were: a fixed iteration count and the box of one nominal residual norm."""
    fixed = {name: functools.partial(_without_the_rule, fn, swarm.SWARM_OPTIONS[name])
             for name, fn in swarm.SWARM_SOLVERS.items()}
    with mock.patch.dict(swarm.SWARM_SOLVERS, fixed), mock.patch.object(swarm, "WHITENED_BOX", 1.0):
        yield


def _without_the_rule(fn, options_type, problem, rng, bounds, callback=None, options=None):
    """A swarm method run for exactly its schedule (its options with no gap rule)."""
    return fn(problem, rng, bounds, callback, dataclasses.replace(options or options_type(), gap_tol=None))


def session(station: StationConfig, n_poses: int, seed: int):
    rng = np.random.default_rng([2026, n_poses, seed])
    true = perturbed_arm(station, rng)
    return simulate_poses(true, station, capture_plan(station, n_poses, rng), rng)


def run(counts, targets, station, method, seed):
    rep = run_calibration(counts, targets, station, FitOptions(method=method, seed=seed, holdout=False))
    return rep.optimality_gap, rep.evaluations, rep.iterations, rep.elapsed_s


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=30)
    ap.add_argument("--poses", type=int, nargs="+", default=[12, 29, 60])
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    add_smoke(ap)
    args = ap.parse_args(argv)
    if args.smoke:
        args.seeds, args.poses, args.methods = 1, [12], ["sapso"]
    station = StationConfig()
    print_machine()
    print(f"{args.seeds} seeds per pose count; convergence test: optimality gap < {CONVERGENCE_TOL:g}; "
          f"stopping rule: gap < {swarm.STOP_GAP:g}, checked {swarm.CHECKS_PER_SCHEDULE} times a schedule, "
          f"budget {swarm.BUDGET_FACTOR}x the schedule")
    print()
    print("| poses | method | pass now (before) | median gap now (before) | worst gap now (before) "
          "| median evaluations now (before) | median iterations now (max) | time now / before |")
    print("|---|---|---|---|---|---|---|---|")
    failed = []
    for n in args.poses:
        data = [session(station, n, s) for s in range(args.seeds)]
        for method in args.methods:
            now, old = [], []
            for s, (c, t) in enumerate(data):  # interleaved, so the machine's load falls on both alike
                now.append(run(c, t, station, method, s))
                with before_the_rule():
                    old.append(run(c, t, station, method, s))
            now, old = np.array(now), np.array(old)
            pass_now, pass_old = np.mean(now[:, 0] < CONVERGENCE_TOL), np.mean(old[:, 0] < CONVERGENCE_TOL)
            if pass_now < 0.95:
                failed.append(f"{method} at {n} poses")
            print(f"| {n} | {method} | {pass_now:.0%} ({pass_old:.0%}) "
                  f"| {np.median(now[:, 0]):.1e} ({np.median(old[:, 0]):.1e}) "
                  f"| {now[:, 0].max():.1e} ({old[:, 0].max():.1e}) "
                  f"| {np.median(now[:, 1]):.0f} ({np.median(old[:, 1]):.0f}) "
                  f"| {np.median(now[:, 2]):.0f} ({now[:, 2].max():.0f}) "
                  f"| {now[:, 3].sum() / old[:, 3].sum():.2f} |", flush=True)
    print()
    print("target (>= 95 % pass for every method and pose count): "
          + ("met" if not failed else "NOT met for " + ", ".join(failed)))
    return 0 if not failed else 1


if __name__ == "__main__":
    raise SystemExit(main())
