"""An encoder zero drifting between calibrations: the nightly job over a week, over random arms.

For each random arm (seeds 7200 + n by default) a station database is filled the
way a station fills it: day 0, 36 poses of the demo's capture plan and a
first nightly run (the calibration in service); then every night n = 1..7,
24 new poses (a new capture plan, captured that day: ``host_utc``) of the
true arm whose joint-2 zero has moved ``rate × n`` degrees, and the nightly
job (:func:`daq.nightly.run.calibrate_and_promote`, ``promote = "auto"``).
After each night the calibration in service is judged on 90 fresh poses of
that night's true arm: its ΣRMS over the *floor* (the true arm itself on the
same truncated readings).

Printed, for the drift-aware job and for the job without drift tracking
(``track_drift=False``, as before) at the same data:

* the in-service ΣRMS over the floor, night by night (median and worst over
  the arms), and the share of arms that stay <= 1.3x the floor all week;
* the night the drift is first named (joint, rate, start), and how often the
  named joint and rate are right;
* night 1: how often a candidate that is truly better than the calibration in
  service was kept as "not better";
* a control run without drift: nights with a drift named (false alarms).

    nice python3 benchmarks/bench_drift.py                  # 20 arms, 0.06 deg/day (about 10 minutes)
    nice python3 benchmarks/bench_drift.py --rate 0.15
    nice python3 benchmarks/bench_drift.py --cause plate-x --rate 0.1 --no-control   # what the residual means add
    python3 benchmarks/bench_drift.py --smoke               # 2 arms, 3 nights: a few seconds
"""

from __future__ import annotations

import argparse
import datetime as dt
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from daq.store.tables import ImportSource

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _bench import print_machine, print_table

from calibrate.drift import Drift
from calibrate.metrics import evaluate_params
from calibrate.params import INDEX, ZERO
from calibrate.simulate import capture_plan, perturbed_arm, simulate_poses
from calibrate.station import StationConfig, plate_hole
from daq.nightly.promotion import DecisionCode
from daq.nightly.run import NightlyOptions, calibrate_and_promote
from daq.nightly.verify import calibration_values
from daq.store.storage import PoseRecord, open_store

DAY0 = dt.date(2026, 12, 17)
JOINT = 2
#: what drifts (``--cause``): the parameter of the true arm, and its unit a day (the rate's) in its own units
CAUSES = {"zero": (ZERO.start + JOINT - 1, 1.0, "°/day of joint 2's zero"),
          "plate-x": (INDEX["a0"], 1e-3, "mm/day of the plate along x (the arm's base, as the poses see it)"),
          "link": (INDEX["a2"], 1e-3, "mm/day of link a2's length")}
FIRST_POSES, NIGHT_POSES = 36, 24


def records(true: np.ndarray, station: StationConfig, plan: list, rng: np.random.Generator,
            night: dt.date) -> list[PoseRecord]:
    counts, _ = simulate_poses(true, station, plan, rng)
    out = []
    for (hole, z, elbow), c in zip(plan, counts):
        t = plate_hole(station.plate, hole, z)
        out.append(PoseRecord(hole=t.label, height_mm=z, elbow=elbow, x_m=t.x_m, y_m=t.y_m, z_m=t.z_m,
                              count1=int(c[0]), count2=int(c[1]), count3=int(c[2]),
                              host_utc=f"{night.isoformat()}T14:00:00Z"))
    return out


def sum_rms_mm(params: np.ndarray, counts: np.ndarray, targets: np.ndarray, station: StationConfig) -> float:
    return evaluate_params(params, counts, targets, station)["sum_rms_m"] * 1e3


def week(seed: int, station: StationConfig, rate: float, nights: int, tracking: bool, tmp: str,
         cause: str = "zero") -> dict:
    """One arm's week: the in-service ratio to the floor each night, the first named drift, night 1's decision."""
    base = perturbed_arm(station, np.random.default_rng(seed))
    out: dict = {"ratios": [], "named": None, "night1_kept_better": False, "seed": seed, "reasons": []}
    db = Path(tmp) / f"{seed}-{rate}-{tracking}.sqlite"
    with open_store(db) as store:
        rng = np.random.default_rng([seed, 1])
        store.poses.import_records(records(base, station, capture_plan(station, FIRST_POSES, rng), rng, DAY0),
                                   ImportSource(probe_id=station.probe.id))
        calibrate_and_promote(store, station, options=NightlyOptions(track_drift=tracking))
        for n in range(1, nights + 1):
            true = base.copy()
            param, unit, _ = CAUSES[cause]
            true[param] += rate * unit * n
            night = DAY0 + dt.timedelta(days=n)
            store.poses.import_records(records(true, station, capture_plan(station, NIGHT_POSES, rng), rng, night),
                                       ImportSource(probe_id=station.probe.id))
            before = calibration_values(store.calibrations.active(), station)
            res = calibrate_and_promote(store, station, options=NightlyOptions(track_drift=tracking))
            erng = np.random.default_rng([seed, 99, n])
            ec, et = simulate_poses(true, station, capture_plan(station, 90, erng), erng)
            floor = sum_rms_mm(true, ec, et, station)
            active = calibration_values(store.calibrations.active(), station)
            out["ratios"].append(sum_rms_mm(active, ec, et, station) / floor)
            out["reasons"].append(res.reason)
            if n == 1:
                truly_better = sum_rms_mm(res.report.estimated, ec, et, station) < sum_rms_mm(before, ec, et, station)
                out["night1_kept_better"] = truly_better and res.decision.code is DecisionCode.NOT_BETTER
            if res.drift is not None and res.drift.named and out["named"] is None:
                d = res.drift.drifts[0]
                zero = isinstance(d, Drift)
                out["named"] = {"night": n, "joint": d.joint if zero else None, "since": d.since, "words": d.words(),
                                "rate": d.rate_deg_per_day if zero else d.rate_mm_per_day, "mean": not zero}
                out["false_nights"] = 0
            if res.drift is not None and out.get("zeros_named") is None and any(
                    isinstance(d, Drift) for d in res.drift.drifts):
                out["zeros_named"] = n  # the first night the zeros alone would have named it
            if res.drift is not None and res.drift.named:
                out.setdefault("alarms", 0)
                out["alarms"] = out.get("alarms", 0) + 1
    db.unlink()
    return out


def summarise(label: str, runs: list[dict], rate: float, nights: int, cause: str = "zero") -> list[str]:
    """Print one job's week; return its row of the table (median (worst) by night, the goal's counts)."""
    ratios = np.array([r["ratios"] for r in runs])
    by_night = [f"{np.median(ratios[:, n]):.2f} ({ratios[:, n].max():.2f})" for n in range(nights)]
    print(f"\n{label}: {len(runs)} arms, {rate:g} {CAUSES[cause][2]}")
    print("  in-service ΣRMS / floor by night, median (worst): "
          + ", ".join(f"{n + 1}: {cell}" for n, cell in enumerate(by_night)))
    within = int(np.sum(np.all(ratios <= 1.3, axis=1)))
    named = [r["named"] for r in runs if r["named"] is not None]
    by2 = sum(1 for x in named if x["night"] <= 2)
    right = sum(1 for x in named if (x["joint"] == JOINT if cause == "zero" else x["mean"])
                and abs(x["rate"] - rate) <= 0.5 * rate)
    ok = sum(1 for r in runs if np.all(np.array(r["ratios"]) <= 1.3) or (r["named"] and r["named"]["night"] <= 2))
    print(f"  <= 1.3x the floor all week: {within} of {len(runs)}; drift named by night 2: {by2} of {len(runs)} "
          f"(named at all {len(named)}; joint and rate within 50 % right {right}); the goal (<= 1.3x all week "
          f"or named by night 2) met by {ok} of {len(runs)}")
    if named:
        print(f"  e.g. {named[0]['words']}")
    zeros = [r.get("zeros_named") for r in runs]
    print(f"  the zeros alone named it by night 2 on {sum(1 for z in zeros if z is not None and z <= 2)} of "
          f"{len(runs)} (at all {sum(z is not None for z in zeros)})")
    worst = max(runs, key=lambda r: max(r["ratios"]))
    print(f"  the worst arm (seed {worst['seed']}, {max(worst['ratios']):.2f}x): night by night")
    for n, (ratio, why) in enumerate(zip(worst["ratios"], worst["reasons"]), start=1):
        print(f"    {n}: {ratio:.2f}x  {why[:220]}")
    kept = sum(r["night1_kept_better"] for r in runs)
    print(f"  night 1: a truly better candidate kept as 'not better' in {kept} of {len(runs)}")
    return [f"{label}, median (worst)", *by_night, f"{by2} of {len(runs)}", f"{within} of {len(runs)}",
            f"{ok} of {len(runs)}"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arms", type=int, default=20)
    ap.add_argument("--nights", type=int, default=7)
    ap.add_argument("--rate", type=float, default=0.06, help="the drift a day: deg of joint 2's zero, or mm")
    ap.add_argument("--cause", choices=sorted(CAUSES), default="zero",
                    help="what drifts: joint 2's zero, the plate along x, or link a2's length")
    ap.add_argument("--no-control", action="store_true", help="skip the control run without drift")
    ap.add_argument("--first-seed", type=int, default=7200, help="the first arm's seed")
    ap.add_argument("--smoke", action="store_true", help="2 arms, 3 nights: a few seconds")
    args = ap.parse_args(argv)
    print_machine()
    arms, nights = (2, 3) if args.smoke else (args.arms, args.nights)
    station = StationConfig()
    t0 = time.perf_counter()
    runs: dict[str, list[dict]] = {"drift tracking": [], "without drift tracking (before)": [], "control": []}
    with tempfile.TemporaryDirectory() as tmp:
        for a in range(arms):
            seed = args.first_seed + a
            runs["drift tracking"].append(week(seed, station, args.rate, nights, True, tmp, args.cause))
            runs["without drift tracking (before)"].append(week(seed, station, args.rate, nights, False, tmp,
                                                                 args.cause))
            if not args.no_control:
                runs["control"].append(week(seed, station, 0.0, nights, True, tmp))
            print(f"arm {a + 1}/{arms} ({time.perf_counter() - t0:.0f} s)", flush=True)
    rows = [summarise(label, runs[label], args.rate, nights, args.cause)
            for label in ("drift tracking", "without drift tracking (before)")]
    print()
    print_table(["", *(f"night {n}" for n in range(1, nights + 1)), "drift named by night 2", "≤ 1.3× all week",
                 "goal met"], rows)
    if args.no_control:
        return 0
    alarms = sum(r.get("alarms", 0) for r in runs["control"])
    ctrl = np.array([r["ratios"] for r in runs["control"]])
    print(f"\ncontrol (no drift): a drift named on {alarms} of {arms * nights} nights (false alarms); in service / "
          f"floor median {np.median(ctrl):.2f}, worst {ctrl.max():.2f}; <= 1.3x all week "
          f"{int(np.sum(np.all(ctrl <= 1.3, axis=1)))} of {arms}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
