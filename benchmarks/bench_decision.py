"""The ISO 14253-1 decision with three outcomes over random arms, at the default and a tight MPE.

For each random arm (seeds from ``--first-seed``) and each calibration (12, 24
and 36 poses of the demo's capture plan, seating jitter on every reading), the
calibration is verified the way ``armcal verify`` does: the plate's
verification plan with the locations the calibration predicts worst, three
of its locations seated twice more in the same elbow (the repeatability),
and a 200 mm length bar in the seven positions of
:data:`calibrate.artefact.POSITIONS` (two positions' ends seated twice).
The bar's true length is its certificate's within its U, the room anywhere
in 18 to 22 °C, the temperature entered within 0.3 K of it.  ``--tight-arms``
more arms are verified at the tight MPE only, calibrated on ``--tight-poses``
(36, 72 and 144): at 2.2 mm the 10-bit encoders' quantisation alone takes
about 0.95 of MPE_E, so on 12 – 36 poses hardly a calibration is truly good
there, and a share of four says little.

Each verification is decided twice: with the prediction over the volume
conditioned on the plate's points only (the rule before the bar's lengths
took part), and on the points and the bar's seven lengths (``armcal
verify``'s rule).  The prediction is a test value of its own: its value the
median over the calibration's error samples of the worst ``(|E| + U_q) /
MPE_E``, its U the distance from there to its 95 % bound.

Only the benchmark knows the truth, over the whole volume (the 900 plate
locations of :class:`bench_trust.Truth`): a calibration *truly fails* when
some length has ``|E_cal| + U_q > MPE_E`` (its calibration error plus its
quantisation's k = 2 share), or when a length the test read is truly beyond
its MPE, or a spread beyond MPE_L (a reading's own quantisation can exceed
its k = 2 share: that reading is the arm's error there), and is *truly inside MPE − U* when every length
has ``|E_cal| + U_q <= MPE_E − U`` for the U of every value the decision
took: the measured test values' largest U, and the prediction's own U (as a
fraction of each length's MPE).  It prints, for each MPE and rule:

* false ``conforms``: conforms of a calibration that truly fails, as a share
  of all conforms (goal <= 2 %);
* of the calibrations truly inside MPE − U, the share that got ``conforms``
  (goal >= 95 %); and of every truly good one (inside MPE), the share;
* false ``does_not_conform``: of a calibration that truly does not fail
  (goal: none; the uncertain ones are ``not_proven``);
* beside it the two old rules: simple acceptance on the measured points, and
  the guard band of the articulation scatter.

    nice python3 benchmarks/bench_decision.py --jitter 0 --first-seed 5000   # 20 arms, the earlier figures' seeds
    nice python3 benchmarks/bench_decision.py --jitter 0 --first-seed 5200 --tight-arms 40   # 36, 72, 144 poses
    python3 benchmarks/bench_decision.py --smoke                             # 1 arm, a few seconds
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _bench import print_machine, print_table
from bench_trust import Truth

from calibrate.arm import ArmModel
from calibrate.artefact import POSITION_NAMES, ArtefactConfig
from calibrate.bar_test import BarSeating
from calibrate.conformity import Conformity, Temperature
from calibrate.fit import FitOptions, run_calibration
from calibrate.kinematics import float3
from calibrate.simulate import capture_plan, perturbed_arm, simulate_bar_seatings, simulate_poses
from calibrate.station import StationConfig
from calibrate.verification import (
    BarInput,
    VerificationConfig,
    VerificationPoses,
    VerificationResult,
    judged_model,
    measured_tips_m,
    verify_model,
    with_conformity,
    with_volume,
)
from calibrate.worst_case import weak_locations
from daq.service.capture import verification_plan

TIGHT = VerificationConfig(length_a_mm=2.2, length_k=500.0, articulation_mm=3.0)
BAR = ArtefactConfig(name="bar-200", length_mm=200.0, U_mm=0.002, certificate="simulated")
ROOM_C = (18.0, 22.0)
ENTERED_U_K = 0.3
#: the two rules: the volume's prediction conditioned on the plate's points, or on the bar's lengths too
RULES = ("plate", "plate and bar")


@dataclass(frozen=True)
class Row:
    """One verification decided by one rule, and the truth."""

    mpe: str
    rule: str
    arm: int
    poses: int
    decision: Conformity
    U_mm: float  # the measured test values' largest U (k = 2)
    U_ratio: float  # the prediction's U, a fraction of MPE_E
    u_rep: float | None
    true_fails: bool  # somewhere in the volume, or at a reading the test made (reading_over)
    reading_over: bool  # a length the test read is truly beyond its MPE: the arm's own error at that reading
    inside: bool  # truly inside MPE - U for every U the decision took
    true_ratio: float
    predicted_ratio_k2: float | None
    simple: bool
    guard: bool
    floor_ratio: float  # the true arm's own worst (|E| + U_q) / MPE_E: its quantisation's share alone


def bar_input(true: np.ndarray, est: ArmModel, station: StationConfig, rng: np.random.Generator,
              jitter: float) -> tuple[BarInput, float]:
    """The bar in every position, ends up, two positions' ends seated twice more; and its true length (mm)."""
    t_true = float(rng.uniform(*ROOM_C))
    cte = BAR.cte_per_k + float(rng.normal(0.0, BAR.cte_u_per_k))
    length = (BAR.length_mm + float(rng.normal(0.0, BAR.U_mm / 2))) * (1 + cte * (t_true - 20.0))
    plan = [(p, e, "up") for p in POSITION_NAMES for e in "AB"]
    plan += [(p, e, "up") for p in POSITION_NAMES[:2] for e in "AB"] * 2
    counts = simulate_bar_seatings(true, station, length, plan, rng, jitter)
    tips = measured_tips_m(est, counts)
    seat = tuple(BarSeating(p, e, el, float3(tip), None, float3(c)) for (p, e, el), tip, c in zip(plan, tips, counts))
    entered = t_true + float(rng.normal(0.0, ENTERED_U_K))
    return BarInput(BAR, seat, Temperature.of(entered, ROOM_C, ENTERED_U_K)), length


def truth_ratios(truth: Truth, est: np.ndarray, mpe: VerificationConfig, U_mm: float,
                 U_ratio: float) -> tuple[float, float]:
    """(max (|E_cal| + U_q) / MPE_E, max (|E_cal| + U_q) / (MPE_E − U)) over the volume, U of each
    length the larger of the test values' ``U_mm`` and the prediction's ``U_ratio`` of its MPE."""
    from calibrate.kinematics import forward_kinematics_m
    from calibrate.params import ZERO

    tip = forward_kinematics_m(est, truth.angles + (est[ZERO] - truth.true[ZERO]))
    e = np.abs(np.linalg.norm(tip[truth.i] - tip[truth.j], axis=1) * 1e3 - truth.length_mm) + truth.u_q
    limit = np.asarray(mpe.mpe_e_mm(truth.length_mm), float)
    return float(np.max(e / limit)), float(np.max(e / (limit - np.maximum(U_mm, U_ratio * limit))))


@dataclass(frozen=True)
class Verified:
    """One calibration's verification data, decided by each rule."""

    est: np.ndarray
    arm: ArmModel  # est with the fit's encoder terms (and any unheld harmonic at 0): what measures
    cov: np.ndarray
    poses: VerificationPoses
    bar: BarInput
    bar_true_mm: float


def verified(true: np.ndarray, seed: int, n_poses: int, station: StationConfig, jitter: float) -> Verified:
    """A calibration on ``n_poses`` and its verification: the plan, three repeats and the bar."""
    rng = np.random.default_rng([seed, n_poses])
    counts, targets = simulate_poses(true, station, capture_plan(station, n_poses, rng), rng, jitter)
    rep = run_calibration(counts, targets, station, FitOptions(method="lm", seed=seed))
    est = rep.estimated
    judged = judged_model(est, rep.covariance, rep.encoder, rep.bound, station)  # as armcal verify judges it
    arm, cov = judged.arm, judged.covariance
    vplan = [(s.hole, s.height_mm, s.elbow) for s in verification_plan(station, weak_locations(est, cov, station))]
    vplan += vplan[:6:2]  # three locations seated again in the same elbow
    vc, vt = simulate_poses(true, station, vplan, rng, jitter)
    poses = VerificationPoses.of(vc, vt, holes=[p[0] for p in vplan], heights_mm=[p[1] for p in vplan],
                                 elbows=[p[2] for p in vplan])
    return Verified(est, arm, cov, poses, *bar_input(true, arm, station, rng, jitter))


def decided(v: Verified, station: StationConfig, mpe: VerificationConfig, rule: str) -> VerificationResult:
    """The verification decided by ``rule``: ``armcal verify``'s (the bar conditions the prediction too), or
    the earlier one (the prediction on the plate's points; the bar a test value only)."""
    if rule == "plate and bar":
        return verify_model(v.arm, v.poses, station, mpe, covariance=v.cov, bar=v.bar)
    plate = verify_model(v.arm, v.poses, station, mpe)
    return with_conformity(with_volume(plate, v.arm, v.cov, v.poses, station), station, v.bar)


def reading_over(r: VerificationResult, bar_true_mm: float, mpe: VerificationConfig) -> bool:
    """Whether a value the test read is truly beyond its MPE: a plate length (the simulated holes are
    where the plate says), a spread, or a bar position against the bar's true length.  The volume's
    truth takes quantisation by its k = 2 share; a reading has its own, which can be larger."""
    lt = r.length
    plate = bool(np.any(np.abs(lt.error_mm) > np.asarray(mpe.mpe_e_mm(lt.nominal_mm), float)))
    spread = any(x.spread_mm > mpe.articulation_mm for x in r.locations)
    bar = r.bar is not None and any(abs(x.measured_mm - bar_true_mm) > x.mpe_mm for x in r.bar.lengths)
    return plate or spread or bar


def one_arm(seed: int, station: StationConfig, mpes: dict[str, VerificationConfig], pose_counts: tuple[int, ...],
            jitter: float) -> list[Row]:
    true = perturbed_arm(station, np.random.default_rng(seed))
    truths = {name: Truth(true, station, mpe) for name, mpe in mpes.items()}
    floors = {name: truth.volume(true)[0] for name, truth in truths.items()}
    rows = []
    for n_poses in pose_counts:
        v = verified(true, seed, n_poses, station, jitter)
        for name, mpe in mpes.items():
            guard = verify_model(v.arm, v.poses, station, mpe.model_copy(update={"guard_band": True}))
            for rule in RULES:
                r = decided(v, station, mpe, rule)
                assert r.conformity is not None and r.volume is not None
                u_ratio = r.volume.U_ratio
                ratio, ratio_u = truth_ratios(truths[name], v.est, mpe, r.conformity.U_max_mm, u_ratio)
                measured_only = not any("lengths exceed" in f or "spread more" in f or "not done" in f
                                        for f in r.failures)
                bar_ok = r.bar is not None and all(abs(x.e_mm) <= x.mpe_mm for x in r.bar.lengths)
                over = reading_over(r, v.bar_true_mm, mpe)
                rows.append(Row(name, rule, seed, n_poses, r.conformity.outcome, r.conformity.U_max_mm, u_ratio,
                                r.repeatability.u_mm if r.repeatability else None, ratio > 1.0 or over, over,
                                ratio_u <= 1.0 and not over,
                                ratio, r.volume.worst_ratio_k2, measured_only and bar_ok, guard.passed,
                                floors[name]))
    return rows


def pct(n: int, d: int) -> str:
    return f"{n} of {d} ({100 * n / max(d, 1):.1f} %)"


def summarise_one(sel: list[Row], label: str) -> list[object]:
    """Print one MPE and rule's figures; its row of the table."""
    conf = [r for r in sel if r.decision is Conformity.CONFORMS]
    dnc = [r for r in sel if r.decision is Conformity.DOES_NOT_CONFORM]
    npv = [r for r in sel if r.decision is Conformity.NOT_PROVEN]
    false_conf = sum(r.true_fails for r in conf)
    inside = [r for r in sel if r.inside]
    inside_conf = sum(r.decision is Conformity.CONFORMS for r in inside)
    good = [r for r in sel if not r.true_fails]
    good_conf = sum(r.decision is Conformity.CONFORMS for r in good)
    false_dnc = sum(not r.true_fails for r in dnc)
    read = sum(r.reading_over and r.true_ratio <= 1.0 for r in sel)
    print(f"\n{label}: {len(sel)} verifications, {len(sel) - len(good)} truly fail ({read} of them at a reading "
          f"of the test only, the volume's truth within MPE), {len(inside)} truly inside MPE - U")
    print(f"  three outcomes: conforms {len(conf)}, does_not_conform {len(dnc)}, not_proven {len(npv)}")
    print(f"  false conforms {pct(false_conf, len(conf))}, goal <= 2 %; truly inside MPE - U that conform "
          f"{pct(inside_conf, len(inside))}, goal >= 95 %; truly good that conform {pct(good_conf, len(good))}; "
          f"false does_not_conform {false_dnc} of {len(dnc)}")
    missed = [r for r in inside if r.decision is not Conformity.CONFORMS]
    if missed:
        print("  truly inside MPE - U, not conforming: true worst ratio "
              + ", ".join(f"{r.true_ratio:.3f} (predicted 95 % bound {r.predicted_ratio_k2:.3f}, "
                          f"{r.decision.value})" for r in missed))
    us = [r.U_ratio for r in sel]
    fl = [r.floor_ratio for r in sel]
    print(f"  the prediction's U: {min(us):.3f} .. {max(us):.3f} of MPE_E (median {np.median(us):.3f}); the true "
          f"arms' own quantisation floor {min(fl):.3f} .. {max(fl):.3f} of MPE_E")
    by_poses = sorted({r.poses for r in sel})
    print("  by calibration poses: " + "; ".join(
        f"{n}: {sum(not r.true_fails for r in sel if r.poses == n)} truly good, "
        f"{sum(r.inside for r in sel if r.poses == n)} truly inside MPE - U, "
        f"{sum(r.decision is Conformity.CONFORMS for r in sel if r.poses == n)} conform" for n in by_poses))
    return [len(conf), false_conf, pct(inside_conf, len(inside)), pct(good_conf, len(good)),
            f"{len(dnc)} ({false_dnc})", len(npv)]


def summarise(rows: list[Row], mpes: dict[str, VerificationConfig]) -> None:
    table_rows = []
    for name, mpe in mpes.items():
        words = f"MPE_E = {mpe.length_a_mm:g} mm + L/{mpe.length_k:g}, MPE_L = {mpe.articulation_mm:g} mm ({name})"
        for rule in RULES:
            sel = [r for r in rows if r.mpe == name and r.rule == rule]
            table_rows.append([name, rule] + summarise_one(sel, f"{words}, prediction on the {rule}"))
        sel = [r for r in rows if r.mpe == name and r.rule == RULES[0]]
        good = [r for r in sel if not r.true_fails]
        for rule in ("simple", "guard"):
            passes = [r for r in sel if getattr(r, rule)]
            fa = sum(r.true_fails for r in passes)
            print(f"  old rule {'simple acceptance' if rule == 'simple' else 'guard band of the scatter'}: "
                  f"{len(passes)} passes, {fa} false ({100 * fa / max(len(passes), 1):.1f} %); truly good "
                  f"passed {sum(getattr(r, rule) for r in good)} of {len(good)}")
        us = [r.U_mm for r in sel]
        reps = [r.u_rep for r in sel if r.u_rep is not None]
        print(f"  U (k = 2) of the test values: {min(us):.3f} .. {max(us):.3f} mm; repeatability u "
              f"{min(reps):.3f} .. {max(reps):.3f} mm")
    print()
    print_table(["MPE", "prediction conditioned on", "conforms", "false conforms", "truly inside MPE − U that conform",
                 "truly good that conform", "does_not_conform (false)", "not_proven"], table_rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arms", type=int, default=20, help="arms verified at both MPEs")
    ap.add_argument("--tight-arms", type=int, default=0, help="more arms verified at the tight MPE only")
    ap.add_argument("--tight-poses", type=int, nargs="+", default=[36, 72, 144],
                    help="calibration poses of the arms verified at the tight MPE only")
    ap.add_argument("--first-seed", type=int, default=5000, help="the first arm's seed (the next ones follow)")
    ap.add_argument("--jitter", type=float, default=0.2, help="seating jitter of every reading (counts, 1 sigma)")
    ap.add_argument("--smoke", action="store_true", help="1 arm, 24 poses only: a few seconds")
    args = ap.parse_args(argv)
    print_machine()
    station = StationConfig()
    both = {"default": VerificationConfig(), "tight": TIGHT}
    arms, extra, pose_counts = (1, 0, (24,)) if args.smoke else (args.arms, args.tight_arms, (12, 24, 36))
    t0 = time.perf_counter()
    rows: list[Row] = []
    for n in range(arms + extra):
        mpes, counts = (both, pose_counts) if n < arms else ({"tight": TIGHT}, tuple(args.tight_poses))
        rows += one_arm(args.first_seed + n, station, mpes, counts, args.jitter)
        print(f"arm {n + 1}/{arms + extra} ({time.perf_counter() - t0:.0f} s)", flush=True)
    summarise(rows, both)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
