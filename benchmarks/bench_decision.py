"""The ISO 14253-1 decision with three outcomes over random arms, at the default and a tight MPE.

For each random arm (new seeds, 5000 + n) and each calibration (12, 24 and 36
poses of the demo's capture plan, seating jitter on every reading), the
calibration is verified the way ``armcal verify`` does: the plate's
verification plan with the locations the calibration predicts worst, three
of its locations seated twice more in the same elbow (the repeatability),
and a 200 mm length bar in the seven positions of
:data:`calibrate.artefact.POSITIONS` (two positions' ends seated twice).
The bar's true length is its certificate's within its U, the room anywhere
in 18 to 22 °C, the temperature entered within 0.3 K of it.

Only the benchmark knows the truth, over the whole volume (the 900 plate
locations of :class:`bench_trust.Truth`): a calibration *truly fails* when
some length has ``|E_cal| + U_q > MPE_E`` (its calibration error plus its
quantisation's k = 2 share), and is *truly inside MPE − U* when every length
has ``|E_cal| + U_q <= MPE_E − U``, U the largest test-value U the
verification stated.  It prints, for each MPE:

* false ``conforms``: conforms of a calibration that truly fails, as a share
  of all conforms (goal <= 2 %);
* of the calibrations truly inside MPE − U, the share that got ``conforms``
  (goal >= 95 %);
* false ``does_not_conform``: of a calibration that truly does not fail
  (goal: none; the uncertain ones are ``not_proven``);
* beside it the two old rules: simple acceptance on the measured points, and
  the guard band of the articulation scatter.

    nice python3 benchmarks/bench_decision.py               # 20 arms (a few minutes)
    python3 benchmarks/bench_decision.py --smoke            # 2 arms, a few seconds
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _bench import print_machine, print_table
from bench_trust import Truth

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
    measured_tips_m,
    verify_model,
    with_conformity,
)
from calibrate.worst_case import weak_locations
from daq.service.capture import verification_plan

TIGHT = VerificationConfig(length_a_mm=2.2, length_k=500.0, articulation_mm=3.0)
BAR = ArtefactConfig(name="bar-200", length_mm=200.0, U_mm=0.002, certificate="simulated")
ROOM_C = (18.0, 22.0)
ENTERED_U_K = 0.3


def bar_input(true: np.ndarray, est: np.ndarray, station: StationConfig, rng: np.random.Generator,
              jitter: float) -> BarInput:
    """The bar in every position, ends up, two positions' ends seated twice more."""
    t_true = float(rng.uniform(*ROOM_C))
    cte = BAR.cte_per_k + float(rng.normal(0.0, BAR.cte_u_per_k))
    length = (BAR.length_mm + float(rng.normal(0.0, BAR.U_mm / 2))) * (1 + cte * (t_true - 20.0))
    plan = [(p, e, "up") for p in POSITION_NAMES for e in "AB"]
    plan += [(p, e, "up") for p in POSITION_NAMES[:2] for e in "AB"] * 2
    counts = simulate_bar_seatings(true, station, length, plan, rng, jitter)
    tips = measured_tips_m(est, counts, station)
    seat = tuple(BarSeating(p, e, el, float3(tip)) for (p, e, el), tip in zip(plan, tips))
    entered = t_true + float(rng.normal(0.0, ENTERED_U_K))
    return BarInput(BAR, seat, Temperature.of(entered, ROOM_C, ENTERED_U_K))


def truth_ratios(truth: Truth, est: np.ndarray, mpe: VerificationConfig, U_mm: float) -> tuple[float, float]:
    """(max (|E_cal| + U_q) / MPE_E, max (|E_cal| + U_q) / (MPE_E − U)) over the volume."""
    from calibrate.kinematics import forward_kinematics_m
    from calibrate.params import ZERO

    tip = forward_kinematics_m(est, truth.angles + (est[ZERO] - truth.true[ZERO]))
    e = np.abs(np.linalg.norm(tip[truth.i] - tip[truth.j], axis=1) * 1e3 - truth.length_mm) + truth.u_q
    limit = np.asarray(mpe.mpe_e_mm(truth.length_mm), float)
    return float(np.max(e / limit)), float(np.max(e / (limit - U_mm)))


def one_arm(n: int, station: StationConfig, mpes: dict[str, VerificationConfig], pose_counts: tuple[int, ...],
            jitter: float) -> list[dict]:
    seed = 5000 + n
    true = perturbed_arm(station, np.random.default_rng(seed))
    truths = {name: Truth(true, station, mpe) for name, mpe in mpes.items()}
    rows = []
    for n_poses in pose_counts:
        rng = np.random.default_rng([seed, n_poses])
        counts, targets = simulate_poses(true, station, capture_plan(station, n_poses, rng), rng, jitter)
        rep = run_calibration(counts, targets, station, FitOptions(method="lm", seed=seed))
        est, cov = rep.estimated, rep.covariance
        weak = weak_locations(est, cov, station)
        vplan = [(s.hole, s.height_mm, s.elbow) for s in verification_plan(station, weak)]
        vplan += vplan[:6:2]  # three locations seated again in the same elbow
        vc, vt = simulate_poses(true, station, vplan, rng, jitter)
        bar = bar_input(true, est, station, rng, jitter)
        kw = {"holes": [p[0] for p in vplan], "heights_mm": [p[1] for p in vplan], "elbows": [p[2] for p in vplan]}
        for name, mpe in mpes.items():
            r = with_conformity(verify_model(est, vc, vt, station, mpe, covariance=cov, **kw), station, bar)
            guard = verify_model(est, vc, vt, station, mpe.model_copy(update={"guard_band": True}), **kw)
            assert r.conformity is not None
            ratio, ratio_u = truth_ratios(truths[name], est, mpe, r.conformity.U_max_mm)
            measured_only = not any("lengths exceed" in f or "spread more" in f or "not done" in f
                                    for f in r.failures)
            bar_ok = r.bar is not None and all(abs(x.e_mm) <= x.mpe_mm for x in r.bar.lengths)
            rows.append({"mpe": name, "arm": seed, "poses": n_poses, "decision": r.conformity.outcome,
                         "U_mm": r.conformity.U_max_mm, "u_rep": r.repeatability.u_mm if r.repeatability else None,
                         "true_fails": ratio > 1.0, "inside": ratio_u <= 1.0, "simple": measured_only and bar_ok,
                         "guard": guard.passed, "bar_e_max": r.bar.e_max_mm if r.bar else None,
                         "true_ratio": ratio, "predicted_ratio_k2": (r.volume or {}).get("worst_ratio_k2")})
    return rows


def summarise(rows: list[dict], mpes: dict[str, VerificationConfig]) -> None:
    table_rows = []
    for name, mpe in mpes.items():
        sel = [r for r in rows if r["mpe"] == name]
        conf = [r for r in sel if r["decision"] is Conformity.CONFORMS]
        dnc = [r for r in sel if r["decision"] is Conformity.DOES_NOT_CONFORM]
        npv = [r for r in sel if r["decision"] is Conformity.NOT_PROVEN]
        false_conf = sum(r["true_fails"] for r in conf)
        inside = [r for r in sel if r["inside"]]
        inside_conf = sum(r["decision"] is Conformity.CONFORMS for r in inside)
        false_dnc = sum(not r["true_fails"] for r in dnc)
        fails = sum(r["true_fails"] for r in sel)
        print(f"\nMPE_E = {mpe.length_a_mm:g} mm + L/{mpe.length_k:g}, MPE_L = {mpe.articulation_mm:g} mm "
              f"({name}): {len(sel)} verifications, {fails} truly fail somewhere in the volume, "
              f"{len(inside)} truly inside MPE - U")
        print(f"  three outcomes: conforms {len(conf)}, does_not_conform {len(dnc)}, not_proven {len(npv)}")
        print(f"  false conforms {false_conf} of {len(conf)} ({100 * false_conf / max(len(conf), 1):.1f} %, "
              f"goal <= 2 %); truly inside MPE - U that conform {inside_conf} of {len(inside)} "
              f"({100 * inside_conf / max(len(inside), 1):.1f} %, goal >= 95 %); false does_not_conform "
              f"{false_dnc} of {len(dnc)}")
        missed = [r for r in inside if r["decision"] is not Conformity.CONFORMS]
        if missed:
            print("  truly inside MPE - U, not conforming: true worst ratio "
                  + ", ".join(f"{r['true_ratio']:.3f} (predicted 95 % bound {r['predicted_ratio_k2']:.3f}, "
                              f"{r['decision'].value})" for r in missed))
        for rule in ("simple", "guard"):
            passes = [r for r in sel if r[rule]]
            fa = sum(r["true_fails"] for r in passes)
            good = [r for r in sel if not r["true_fails"]]
            print(f"  old rule {'simple acceptance' if rule == 'simple' else 'guard band of the scatter'}: "
                  f"{len(passes)} passes, {fa} false ({100 * fa / max(len(passes), 1):.1f} %); truly good "
                  f"passed {sum(r[rule] for r in good)} of {len(good)}")
        simple = [r for r in sel if r["simple"]]
        table_rows.append([name, len(conf), false_conf,
                           f"{inside_conf} of {len(inside)} ({100 * inside_conf / max(len(inside), 1):.1f} %)",
                           f"{len(dnc)} ({false_dnc})", len(npv),
                           f"{len(simple)} ({sum(r['true_fails'] for r in simple)})"])
        us = [r["U_mm"] for r in sel]
        reps = [r["u_rep"] for r in sel if r["u_rep"] is not None]
        print(f"  U (k = 2) of the test values: {min(us):.3f} .. {max(us):.3f} mm; repeatability u "
              f"{min(reps):.3f} .. {max(reps):.3f} mm")
    print()
    print_table(["MPE", "conforms", "false conforms", "truly inside MPE − U that conform", "does_not_conform (false)",
                 "not_proven", "simple acceptance: passes (false)"], table_rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arms", type=int, default=20)
    ap.add_argument("--jitter", type=float, default=0.2, help="seating jitter of every reading (counts, 1 sigma)")
    ap.add_argument("--smoke", action="store_true", help="2 arms, 24 poses only: a few seconds")
    args = ap.parse_args(argv)
    print_machine()
    station = StationConfig()
    mpes = {"default": VerificationConfig(), "tight": TIGHT}
    arms, pose_counts = (2, (24,)) if args.smoke else (args.arms, (12, 24, 36))
    t0 = time.perf_counter()
    rows: list[dict] = []
    for n in range(arms):
        rows += one_arm(n, station, mpes, pose_counts, args.jitter)
        print(f"arm {n + 1}/{arms} ({time.perf_counter() - t0:.0f} s)", flush=True)
    summarise(rows, mpes)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
