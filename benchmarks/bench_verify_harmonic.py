"""Whether a verification's prediction over the volume covers an encoder harmonic its calibration could not hold.

For each random arm (new seeds: 9900 and up) with a 0.3-0.5 deg first
harmonic on joint 1 or joint 2 (alternately, at a random phase: the terms
the plate's poses cannot hold, docs/calibration.md), 60 poses of the demo's
plan are fitted (``lm``, the encoder selection on) and the calibration is
verified as ``armcal verify`` does: the plate's verification plan with the
locations it predicts worst, three seated again, read by the true arm with
its harmonic.  The truth is the calibration's worst ``(|E| + U_q) / MPE_E``
over every length between the volume's 900 locations, the counts read with
the harmonic (continuous: quantisation by its k = 2 share, as
:class:`bench_trust.Truth`).

Each verification is judged twice, in the same process:

* ``fitted covariance``: the calibration's own covariance and carried terms
  (how the verification judged before);
* ``harmonic allowed for``: the record's ``bound_model``, the covariance
  widened by the harmonics the poses could not hold (the rule now,
  :func:`calibrate.verification.judged_model`).

It prints, per rule and MPE (the default, and the tight 2.2 mm + L/500), how
often the prediction's 95 % bound covers the truth (goal >= 0.95), the false
``conforms`` (a conforms whose truth exceeds the MPE; goal 0), the conforms,
and the bound over the truth (median).

    nice python3 benchmarks/bench_verify_harmonic.py              # 20 arms (about 15 s)
    nice python3 benchmarks/bench_verify_harmonic.py --smoke      # one arm, the default MPE

It exits 1 when the rule's coverage is under 0.95 or it gives a false conforms.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _bench import add_smoke, print_machine, print_table
from bench_trust import Truth

from calibrate.arm import ArmModel
from calibrate.fit import FitOptions, run_calibration
from calibrate.kinematics import forward_kinematics_m
from calibrate.mpe import VerificationConfig
from calibrate.params import ZERO
from calibrate.simulate import EncoderHarmonics, capture_plan, perturbed_arm, simulate_poses
from calibrate.station import StationConfig
from calibrate.verification import JudgedModel, VerificationPoses, judged_model, verify_model
from calibrate.worst_case import weak_locations
from daq.service.capture import verification_plan

MPES = {"default": VerificationConfig(),
        "tight": VerificationConfig(length_a_mm=2.2, length_k=500.0, articulation_mm=3.0)}
RULES = ("fitted covariance", "harmonic allowed for")


@dataclass(frozen=True)
class Judged:
    """One verification judged by one rule at one MPE."""

    rule: str
    mpe: str
    truth: float  # the true worst (|E| + U_q) / MPE_E over the volume
    bound: float  # the prediction's 95 % bound of it
    outcome: str


def true_ratio(true: np.ndarray, harmonic: EncoderHarmonics, arm: ArmModel, truth: Truth) -> float:
    """The calibration ``arm``'s true worst (|E| + U_q) / MPE_E over the volume, each location's
    encoders reading its true angles with the harmonic."""
    phi = truth.angles - true[ZERO]  # each encoder's own angle (signs +1, the station's)
    read = phi + harmonic.error_deg(phi)
    angles = arm.params[ZERO] + read
    if arm.encoder is not None:
        angles = angles + arm.encoder.correction_deg(read)
    tip = forward_kinematics_m(arm.params, angles)
    e = np.linalg.norm(tip[truth.i] - tip[truth.j], axis=1) * 1e3 - truth.length_mm
    return float(np.max((np.abs(e) + truth.u_q) / truth.mpe.mpe_e_mm(truth.length_mm)))


def _pair(judged: JudgedModel) -> tuple[ArmModel, np.ndarray]:
    return judged.arm, judged.covariance


def one_arm(seed: int, station: StationConfig, mpes: dict[str, VerificationConfig]) -> list[Judged]:
    rng = np.random.default_rng(seed)
    true = perturbed_arm(station, rng)
    joint = 1 + seed % 2
    harmonic = EncoderHarmonics.one_joint(joint, float(rng.uniform(0.3, 0.5)), float(rng.uniform(0.0, 360.0)))
    counts, targets = simulate_poses(true, station, capture_plan(station, 60, rng), rng, encoder_error=harmonic)
    rep = run_calibration(counts, targets, station, FitOptions(method="lm", seed=seed))
    models = {RULES[0]: (ArmModel.of(rep.estimated, station, rep.encoder), np.asarray(rep.covariance, float)),
              RULES[1]: _pair(judged_model(rep.estimated, rep.covariance, rep.encoder, rep.bound, station))}
    weak = weak_locations(rep.estimated, rep.covariance, station)
    plan = [(s.hole, s.height_mm, s.elbow) for s in verification_plan(station, weak)]
    plan += plan[:6:2]  # three locations seated again in the same elbow
    vc, vt = simulate_poses(true, station, plan, rng, encoder_error=harmonic)
    poses = VerificationPoses.of(vc, vt, holes=[p[0] for p in plan], heights_mm=[p[1] for p in plan],
                                 elbows=[p[2] for p in plan])
    out = []
    for name, mpe in mpes.items():
        truth = true_ratio(true, harmonic, models[RULES[0]][0], Truth(true, station, mpe))
        for rule, (arm, cov) in models.items():
            r = verify_model(arm, poses, station, mpe, covariance=cov)
            assert r.volume is not None and r.conformity is not None
            out.append(Judged(rule, name, truth, r.volume.worst_ratio_k2, r.conformity.outcome.value))
    return out


def summary(rows: list[Judged]) -> tuple[list[list[object]], list[str]]:
    """The table's rows, and the targets the rule now misses."""
    table, missed = [], []
    for mpe in MPES:
        for rule in RULES:
            sel = [r for r in rows if r.rule == rule and r.mpe == mpe]
            if not sel:
                continue
            covers = sum(r.truth <= r.bound for r in sel) / len(sel)
            false = sum(r.outcome == "conforms" and r.truth > 1.0 for r in sel)
            conforms = sum(r.outcome == "conforms" for r in sel)
            ratio = float(np.median([r.bound / r.truth for r in sel]))
            table.append([mpe, rule, len(sel), f"{covers:.3f}", false, conforms, f"{ratio:.2f}"])
            if rule == RULES[1] and (covers < 0.95 or false):
                missed.append(f"{mpe}: covers {covers:.3f}, false conforms {false}")
    return table, missed


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arms", type=int, default=20, help="random arms (default 20)")
    ap.add_argument("--first-seed", type=int, default=9900, help="the first arm's seed (default 9900)")
    add_smoke(ap)
    args = ap.parse_args(argv)
    arms, mpes = (1, {"default": MPES["default"]}) if args.smoke else (args.arms, MPES)
    station = StationConfig()
    print_machine()
    print(f"{arms} arms (seeds {args.first_seed}..), a 0.3-0.5 deg first harmonic on joint 1 or 2, 60 poses")
    rows = [r for seed in range(args.first_seed, args.first_seed + arms) for r in one_arm(seed, station, mpes)]
    table, missed = summary(rows)
    print_table(["MPE", "prediction's covariance", "verifications", "95 % bound covers the truth",
                 "false conforms", "conforms", "bound / truth (median)"], table)
    print("targets: " + ("missed: " + "; ".join(missed) if missed else "all met"))
    return 1 if missed else 0


if __name__ == "__main__":
    sys.exit(main())
