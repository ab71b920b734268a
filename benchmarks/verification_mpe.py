"""Measure E max and L max of nominal and calibrated simulated arms (choosing the MPE defaults).

Not a speed benchmark: for each seed, the simulated board's arm
(``perturbed_arm(station, default_rng(seed))``, the arm ``armcal sim`` and
``armcal demo`` use) is calibrated with lm on a capture plan as the demo
takes it, then measured on the capture session's verification plan
(:func:`daq.service.capture.verification_plan`), 10-bit truncated counts, with and
without seating jitter.  Prints one row per seed and model, then the worst
figures, so the ``[verification]`` defaults can be set between what a good
calibration reaches and what the nominal arm shows::

    python benchmarks/verification_mpe.py [--seeds 10] [--poses 36] [--jitter 0.3]
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
from _bench import add_smoke, print_machine, print_table

from calibrate.arm import ArmModel
from calibrate.fit import FitOptions, run_calibration
from calibrate.simulate import capture_plan, perturbed_arm, simulate_poses
from calibrate.station import StationConfig
from calibrate.verification import VerificationConfig, VerificationPoses, verify_model
from daq.service.capture import verification_plan


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--poses", type=int, default=36)
    ap.add_argument("--jitter", type=float, default=0.3, help="seating jitter (counts, 1 sigma) of a second run")
    add_smoke(ap)
    args = ap.parse_args(argv)
    if args.smoke:
        args.seeds, args.poses = 1, 12
    print_machine()
    station = StationConfig()
    mpe = VerificationConfig()
    plan = [(s.hole, s.height_mm, s.elbow) for s in verification_plan(station)]
    rows = []
    print(f"MPE_E = {mpe.length_a_mm:g} mm + L/{mpe.length_k:g}, MPE_L = {mpe.articulation_mm:g} mm; "
          f"{len(plan)} verification poses, {args.poses} calibration poses")
    table_rows = []
    for seed in range(args.seeds):
        true = perturbed_arm(station, np.random.default_rng(seed))
        for jitter in (0.0, args.jitter):
            rng = np.random.default_rng([seed, 7])
            counts, targets = simulate_poses(true, station, capture_plan(station, args.poses, rng), rng, jitter)
            rep = run_calibration(counts, targets, station, FitOptions(method="lm", seed=seed))
            vrng = np.random.default_rng([seed, 11])
            vc, vt = simulate_poses(true, station, plan, vrng, jitter)
            kw = {"holes": [p[0] for p in plan], "heights_mm": [p[1] for p in plan], "elbows": [p[2] for p in plan]}
            for name, arm, held in (("nominal", ArmModel.nominal(station), None),
                                    ("calibrated", ArmModel.of(rep.estimated, station, rep.encoder),
                                     rep.holdout_sum_rms_m)):
                r = verify_model(arm, VerificationPoses.of(vc, vt, **kw), station, mpe)
                ratio_e = float(np.max(np.abs(r.length.error_mm) / mpe.mpe_e_mm(r.length.nominal_mm)))
                rows.append((name, jitter, r.e_max_mm, ratio_e, r.l_max_mm, r.passed))
                held_txt = f"{held * 1e3:.3f}" if held is not None else "-"
                table_rows.append([seed, f"{jitter:.2f}", name, held_txt, f"{r.e_max_mm:.3f}", f"{ratio_e:.2f}",
                                   f"{r.l_max_mm:.3f}", f"{r.l_max_mm / mpe.articulation_mm:.2f}", r.passed])
    print_table(["seed", "jitter", "model", "ΣRMS held-out mm", "E max mm", "E/MPE", "L max mm", "L/MPE", "passed"],
                table_rows)
    for jitter in (0.0, args.jitter):
        for name in ("nominal", "calibrated"):
            sel = [r for r in rows if r[0] == name and r[1] == jitter]
            e = [r[2] for r in sel]
            l_ = [r[4] for r in sel]
            print(f"{name:<10} jitter {jitter:.2f} counts: E max {min(e):.3f}..{max(e):.3f} mm (|E|/MPE_E up to "
                  f"{max(r[3] for r in sel):.2f}, at least {min(r[3] for r in sel):.2f}), L max "
                  f"{min(l_):.3f}..{max(l_):.3f} mm; passed {sum(r[5] for r in sel)} of {len(sel)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
