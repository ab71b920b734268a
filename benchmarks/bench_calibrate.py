"""Benchmark of the calibration methods against naive baselines, same process.

Run:  python3 benchmarks/bench_calibrate.py [--quick]

For 12 and 200 simulated poses (a perturbed arm, 10-bit truncated readings
at plate holes, both elbows, all heights) it prints each method's wall time,
final cost (Eq. 3, mm^2), evaluations and held-out ΣRMS, unpolished and
polished, next to:

* lm baseline: scipy ``least_squares`` with a numeric (2-point) Jacobian and
  a residual that loops over the poses in Python (its "evals" are residual
  calls, the finite differences included);
* swarm baseline: the same swarm code and seed, but the cost evaluated one
  particle at a time (a loop over particles, each vectorised over poses).

Targets: lm < 10 ms at 200 poses and >= 10x faster than its baseline; each
swarm < 0.2 s at the paper's iteration counts, unpolished within 5% of lm's
cost, polished within 0.1%.  Times are the best of a few repeats (the
baselines run once); the load average is printed, since other work on the
machine inflates every figure.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _bench import add_smoke, print_machine, print_table

from calibrate.fit import METHODS, FitOptions, evaluate_params, run_calibration
from calibrate.identify import analyse
from calibrate.kinematics import counts_to_angles_deg, forward_kinematics_m
from calibrate.params import N_PARAMS, free_mask, nominal_vector
from calibrate.problem import Problem
from calibrate.simulate import capture_plan, perturbed_arm, simulate_poses
from calibrate.solvers import solve
from calibrate.station import StationConfig

PAPER_ITERATIONS = {"pso": 400, "ga": 800, "qpso": 400, "sapso": 108}


class LoopProblem(Problem):
    """The same problem with the swarm evaluated particle by particle."""

    def swarm_cost(self, xs):
        return np.array([self.cost(x) for x in np.atleast_2d(xs)])


def baseline_lm(problem: Problem):
    """least_squares, 2-point numeric Jacobian, residuals by a per-pose loop."""
    start = time.perf_counter()
    x0 = problem.x_of(problem.base)

    calls = [0]

    def residuals(x):
        calls[0] += 1
        params = problem.params_of(x)
        out = []
        for count, target in zip(problem.counts, problem.targets_m):
            angles = counts_to_angles_deg(count[None, :], params[12:15], problem.signs, problem.counts_per_turn)
            out.append((target - forward_kinematics_m(params, angles)[0]) * 1000.0)
        return np.concatenate(out)

    res = least_squares(residuals, x0, jac="2-point", method="lm", xtol=1e-12, ftol=1e-12, gtol=1e-12)
    return time.perf_counter() - start, float(2 * res.cost), calls[0]


def timed(fn, repeats):
    """Best wall time of ``repeats`` runs (as timeit reports: the machine's
    other load only ever adds time) and the first run's result."""
    runs = [fn() for _ in range(repeats)]
    return min(r.elapsed_s for r in runs), runs[0]


def bench(n_poses: int, repeats: int, quick: bool, methods: tuple[str, ...] = METHODS, swarm_holdout: bool = True) -> None:
    station = StationConfig()
    rng = np.random.default_rng(2011)
    true = perturbed_arm(station, rng)
    counts, targets = simulate_poses(true, station, capture_plan(station, n_poses, rng), rng)
    nominal = nominal_vector(station)
    full = Problem(counts, targets, nominal, np.arange(N_PARAMS))
    ident = analyse(full.jacobian_mm(full.x_of(nominal)), free_mask("full"), n_poses)
    idx = np.flatnonzero(ident.identified)
    problem = Problem(counts, targets, nominal, idx)
    loop_problem = LoopProblem(counts, targets, nominal, idx)

    # counts read as bin centres: the true arm itself is the floor
    floor = evaluate_params(true, counts, targets, station)["sum_rms_m"]
    nominal_sum = evaluate_params(nominal, counts, targets, station)["sum_rms_m"]
    print(f"\n== {n_poses} poses, {len(idx)} identified parameters; nominal cost "
          f"{problem.cost(problem.x_of(nominal)):.1f} mm^2, nominal ΣRMS {nominal_sum * 1e3:.3f} mm, "
          f"quantisation floor ΣRMS {floor * 1e3:.3f} mm ==")
    solve("lm", problem, np.random.default_rng(0))  # warm-up
    lm_t, lm = timed(lambda: solve("lm", problem, np.random.default_rng(0)), max(repeats, 5))
    holdout = {}
    for method in methods:
        for pol in ((False,) if method == "lm" else (False, True)):
            held = swarm_holdout or method == "lm"  # --smoke: no swarm's five refits
            rep = run_calibration(counts, targets, station, FitOptions(method=method, seed=1, polish=pol, holdout=held))
            holdout[(method, pol)] = rep.holdout_sum_rms_m

    rows: list[list[object]] = []
    notes: list[str] = []

    def row(label, wall_s, cost, evals, hold):
        hold_txt = "-" if hold is None else f"{hold * 1e3:.4f}"
        rows.append([n_poses, label, f"{wall_s * 1e3:.2f}", f"{cost:.4f}", f"{cost / lm.cost:.5f}", evals, hold_txt])

    row("lm", lm_t, lm.cost, lm.evaluations, holdout[("lm", False)])
    base_t, base_cost, base_nfev = baseline_lm(problem)
    row("  baseline", base_t, base_cost, base_nfev, None)
    notes.append(f"lm is {base_t / lm_t:.1f}x faster than least_squares + numeric Jacobian + per-pose loop")

    for method in methods[1:]:
        iters = PAPER_ITERATIONS[method]
        t_plain, plain = timed(lambda method=method: solve(method, problem, np.random.default_rng(1)), repeats)
        t_pol, pol = timed(lambda method=method: solve(method, problem, np.random.default_rng(1), polish=True),
                             repeats)
        row(f"{method} ({iters})", t_plain, plain.cost, plain.evaluations, holdout[(method, False)])
        row(f"{method}+polish", t_pol, pol.cost, pol.evaluations, holdout[(method, True)])
        if quick and n_poses > 12:
            continue
        start = time.perf_counter()
        loop = solve(method, loop_problem, np.random.default_rng(1))
        t_loop = time.perf_counter() - start
        row("  baseline", t_loop, loop.cost, loop.evaluations, None)
        notes.append(f"vectorised {method} is {t_loop / t_plain:.1f}x faster than a per-particle loop")
    print_table(["poses", "method", "wall ms", "cost mm^2", "vs lm", "evals", "held-out ΣRMS mm"], rows)
    for note in notes:
        print(f"  -> {note}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="one repeat, swarm baselines at 12 poses only")
    add_smoke(ap)
    args = ap.parse_args(argv)
    repeats = 1 if args.quick or args.smoke else 3
    print_machine()
    if args.smoke:  # lm and the cheapest swarm, 12 poses
        bench(12, repeats, True, ("lm", "sapso"), swarm_holdout=False)
        return 0
    for n in (12, 200):
        bench(n, repeats, args.quick)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
