"""When the data don't fit the model: adversarial pose sets through the nightly flow, over random arms.

For each random arm (manufacturing errors the software does not know) and
each pose set, a temporary station database is filled the way the station
fills it (sessions with their probe, poses with their count spread where the
daemon would have stored one), the nightly job runs
(:func:`daq.nightly.run.calibrate_and_promote`), and the calibration in
service afterwards is verified the way ``armcal verify`` does
(:func:`daq.nightly.verify.verify_calibration`) on a verification plan that
adds the locations the calibration predicts worst
(:func:`calibrate.worst_case.weak_locations`).  Every figure is then judged
against the truth, which only the benchmark knows:

* a promotion is *worse* when the promoted calibration's error on 90 fresh
  poses of the true arm (ΣRMS over the whole volume) exceeds that of the
  calibration it replaced (or of the nominal arm);
* a verification *pass is false* when the true arm, measured with the
  calibration, fails the MPE somewhere in the volume: some length between two
  of the 900 locations (every hole, height and elbow) with
  ``|E_cal| + U_q > MPE_E`` (its calibration error plus its quantisation's
  k = 2 share); a *reject is false* when no length does;
* *coverage* of the volume uncertainty: the fraction of fits whose k = 2 max
  (``volume_uncertainty_mm.max_k2``) is at least the true worst tip error of
  the calibration over the volume.

Sets: ordinary 12, 24, 60 poses (one session a plate height); repeated 8 × 3;
a whole 40 mm session tagged 80 mm (60 poses); ±1 count of joint jitter
(σ = 1 count, 36 poses) with the spreads stored, and imported without them;
the probe swapped +2 mm after 24 poses, 24 more with the new probe, once with
the configuration updated (the sessions record the new probe) and once not.
Flows: ``fresh`` (an empty station: the baseline is the nominal arm),
``replace`` (a station with a good calibration in service, from 24 ordinary
poses; those poses are excluded and the new set alone is fitted and judged
against it), ``add`` (the same station, its old poses kept: the nightly job
fits old and new together) and ``robust`` (fresh, with the robust loss).

    nice python3 benchmarks/bench_trust.py              # 20 arms (about 20 min; 10 min over two processes, below)
    nice python3 benchmarks/bench_trust.py --arms 3     # a quick look
    nice python3 benchmarks/bench_trust.py --arms 10 --save a.json &   # one run over two processes
    nice python3 benchmarks/bench_trust.py --arms 10 --first 10 --save b.json
    python3 benchmarks/bench_trust.py --load a.json b.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

from daq.store.tables import ImportSource

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _bench import add_smoke, print_machine, print_table

from calibrate.ik import refine_batch_deg
from calibrate.jacobian import joint_space_jacobian
from calibrate.kinematics import forward_kinematics_m
from calibrate.metrics import evaluate_params
from calibrate.options import FitOptions
from calibrate.params import INDEX, ZERO, nominal_vector
from calibrate.simulate import capture_plan, perturbed_arm, simulate_poses
from calibrate.station import Probe, StationConfig, plate_hole
from calibrate.verification import VerificationConfig
from calibrate.volume import working_volume
from calibrate.worst_case import length_quantisation_k2_mm, weak_locations
from daq.nightly.run import calibrate_and_promote
from daq.nightly.verify import calibration_values, verify_calibration
from daq.service.capture import verification_plan
from daq.store.storage import PoseRecord, open_store

SETS = ("ordinary-12", "ordinary-24", "ordinary-60", "repeated-8x3", "wrong-height", "jitter-spreads",
        "jitter-imported", "probe-swap", "probe-swap-unrecorded")
FLOWS = ("fresh", "replace", "add", "robust")
WINDOW_READINGS = 20
PROBE_A = Probe(id="probe-A")


# ------------------------------------------------------------------ truth


class Truth:
    """The true arm over the whole working volume (every hole, height and elbow)."""

    def __init__(self, true: np.ndarray, station: StationConfig, mpe: VerificationConfig):
        self.true, self.station, self.mpe = true, station, mpe
        grid = working_volume(station)
        targets = np.array([plate_hole(station.plate, lab, h).position_m
                            for lab, h in zip(grid.labels, grid.heights_mm)])
        ang, err = refine_batch_deg(true, targets, grid.angles_deg)
        ok = err < 1e-9
        i, j = np.triu_indices(len(targets), k=1)
        labels = np.array(grid.labels)
        keep = ~((labels[i] == labels[j]) & (grid.heights_mm[i] == grid.heights_mm[j])) & ok[i] & ok[j]
        self.i, self.j = i[keep], j[keep]
        d = targets[self.i] - targets[self.j]
        self.length_mm = np.linalg.norm(d, axis=1) * 1e3
        g = d / np.linalg.norm(d, axis=1)[:, None]
        self.u_q = length_quantisation_k2_mm(joint_space_jacobian(true, ang), g, self.i, self.j, station)
        self.angles, self.targets, self.ok = ang, targets, ok

    def volume(self, est: np.ndarray) -> tuple[float, float]:
        """(worst (|E_cal| + U_q) / MPE_E over the volume, worst tip error mm) of a calibration."""
        est = np.asarray(est, float)
        tip = forward_kinematics_m(est, self.angles + (est[ZERO] - self.true[ZERO]))
        e = np.linalg.norm(tip[self.i] - tip[self.j], axis=1) * 1e3 - self.length_mm
        ratio = float(np.max((np.abs(e) + self.u_q) / self.mpe.mpe_e_mm(self.length_mm)))
        return ratio, float(np.max(np.linalg.norm(tip[self.ok] - self.targets[self.ok], axis=1)) * 1e3)


_TRUTHS: dict[tuple, Truth] = {}


def truth_of(true: np.ndarray, station: StationConfig, mpe: VerificationConfig) -> Truth:
    key = tuple(np.round(true, 12))
    if key not in _TRUTHS:
        if len(_TRUTHS) > 4:
            _TRUTHS.clear()
        _TRUTHS[key] = Truth(true, station, mpe)
    return _TRUTHS[key]


# --------------------------------------------------------------- the station


def records(station, true, plan, rng, *, jitter=0.0, spreads=False, shift_z_mm=None):
    """PoseRecords of ``plan`` taken by the true arm (tags as planned, optionally mis-tagged)."""
    counts, _ = simulate_poses(true, station, plan, rng, jitter_counts=jitter)
    out = []
    for (hole, z, elbow), c in zip(plan, counts):
        tag_z = shift_z_mm.get(z, z) if shift_z_mm else z
        t = plate_hole(station.plate, hole, tag_z)
        extra = {}
        if spreads:  # the readings the daemon saw while the arm settled: they wander by the jitter
            draws = rng.normal(0.0, max(jitter, 1e-9), (WINDOW_READINGS, 3))
            extra = {f"sd{k + 1}_counts": float(np.std(draws[:, k], ddof=1)) for k in range(3)}
            extra |= {f"spread{k + 1}_counts": int(np.ptp(np.round(draws[:, k]))) for k in range(3)}
        out.append(PoseRecord(hole=t.label, height_mm=tag_z, elbow=elbow, x_m=t.x_m, y_m=t.y_m, z_m=t.z_m,
                              count1=int(c[0]), count2=int(c[1]), count3=int(c[2]), **extra))
    return out


def add_session(store, station, recs):
    store.poses.import_records(recs, ImportSource(probe_id=station.probe.id,
        probe_length_m=station.probe.nominal_length_m(station.arm)))


def by_height(plan):
    groups = defaultdict(list)
    for p in plan:
        groups[p[1]].append(p)
    return [groups[h] for h in sorted(groups)]


def fill(store, name, station, true, rng):
    """Store the set ``name``; returns (station in use afterwards, true arm afterwards)."""
    if name.startswith("ordinary-"):
        for part in by_height(capture_plan(station, int(name.split("-")[1]), rng)):
            add_session(store, station, records(station, true, part, rng))
    elif name == "repeated-8x3":
        plan = capture_plan(station, 8, rng)
        for _ in range(3):
            add_session(store, station, records(station, true, plan, rng))
    elif name == "wrong-height":
        for part in by_height(capture_plan(station, 60, rng)):
            add_session(store, station, records(station, true, part, rng, shift_z_mm={40.0: 80.0}))
    elif name.startswith("jitter-"):
        spreads = name == "jitter-spreads"
        for part in by_height(capture_plan(station, 36, rng)):
            add_session(store, station, records(station, true, part, rng, jitter=1.0, spreads=spreads))
    elif name.startswith("probe-swap"):
        plan = capture_plan(station, 48, rng)
        for part in by_height(plan[:24]):
            add_session(store, station, records(station, true, part, rng))
        true = true.copy()
        true[INDEX["a3"]] += 0.002
        if name == "probe-swap":  # the operator updated the configuration: the sessions record it
            station = station.model_copy(update={"probe": Probe(id="probe-B", length_m=station.arm.a3_m + 0.002)})
        for part in by_height(plan[24:]):
            add_session(store, station, records(station, true, part, rng))
    else:
        raise ValueError(name)
    return station, true


def fresh_error(est, true, station, eval_counts, eval_targets):
    """ΣRMS (mm) of a parameter vector on fresh poses of the true arm."""
    return evaluate_params(est, eval_counts, eval_targets, station)["sum_rms_m"] * 1e3


# ------------------------------------------------------------------ one run


def run_one(arm_seed, name, flow, base_station, mpe, tmp):
    rng = np.random.default_rng([arm_seed, SETS.index(name), FLOWS.index(flow)])
    true = perturbed_arm(base_station, np.random.default_rng(arm_seed))
    station = base_station
    db = Path(tmp) / f"{arm_seed}-{name}-{flow}.sqlite"
    out = {"set": name, "flow": flow, "arm": arm_seed}
    with open_store(db) as store:
        previous = None
        if flow in ("replace", "add"):  # a good calibration in service, from 24 ordinary poses
            for part in by_height(capture_plan(station, 24, rng)):
                add_session(store, station, records(station, true, part, rng))
            first = calibrate_and_promote(store, station)
            previous = store.calibrations.active() if first.promoted else None
            if flow == "replace":
                for pid in store.poses.columns().ids.tolist():
                    store.poses.exclude(int(pid), "the station starts over")
        station, true = fill(store, name, station, true, rng)
        truth = truth_of(true, station, mpe)
        eval_plan = capture_plan(station, 90, np.random.default_rng([arm_seed, 99]))
        ec, et = simulate_poses(true, station, eval_plan, np.random.default_rng([arm_seed, 98]))
        before = calibration_values(previous, station) if previous is not None else nominal_vector(station)
        t0 = time.perf_counter()
        try:
            res = calibrate_and_promote(store, station, FitOptions(loss="soft_l1") if flow == "robust" else None)
        except Exception as err:  # noqa: BLE001 - a benchmark reports what happened
            out.update(error=f"{type(err).__name__}: {err}")
            return out
        out["nightly_s"] = time.perf_counter() - t0
        rep = res.report
        gof = rep.goodness_of_fit or {}
        out.update(promoted=res.promoted, reason=res.reason, improbable=bool(gof.get("improbable")),
                   cause=gof.get("cause", ""), chi2_per_dof=gof.get("chi2_per_dof"))
        out["err_before"] = fresh_error(before, true, station, ec, et)
        out["err_candidate"] = fresh_error(rep.estimated, true, station, ec, et)
        _, tip_err = truth.volume(rep.estimated)
        vol = rep.volume_uncertainty_mm or {}
        out["k2_covers"] = None if vol.get("max_k2") is None else bool(tip_err <= vol["max_k2"])
        out["max1_ratio"] = None if not vol.get("max") else tip_err / vol["max"]
        active = store.calibrations.active()
        if active is not None:
            params = calibration_values(active, station)
            cov = active.record.fit.covariance_matrix
            weak = weak_locations(params, cov, station) if cov is not None else []
            vplan = [(s.hole, s.height_mm, s.elbow) for s in verification_plan(station, weak)]
            vrecs = [r.model_copy(update={"purpose": "verification"}) for r in records(station, true, vplan, rng)]
            add_session(store, station, vrecs)
            v = verify_calibration(store, station, mpe, active)
            true_ratio, _ = truth.volume(params)
            measured_only = not any("lengths exceed" in f or "spread more" in f or "not done" in f
                                    for f in v.failures)
            out.update(verified=True, passed=v.passed, passed_measured_only=measured_only,
                       true_fails=true_ratio > 1.0, true_ratio=true_ratio,
                       predicted_ratio_k2=None if v.volume is None else v.volume.worst_ratio_k2, e_max=v.e_max_mm,
                       pred_worst_e=None if v.volume is None else v.volume.worst_e_mm)
    os.unlink(db)
    return out


# ------------------------------------------------------- repeated poses, held out


def repeated_cv(arms: int, station: StationConfig) -> None:
    """Held-out ΣRMS of 8 poses taken 3 times: folds by location against the ungrouped folds
    (every copy its own location), beside the truth (the fit's error on 90 fresh poses)."""
    from calibrate import fit
    from calibrate.gof import PoseTags

    grouped, ungrouped, truth = [], [], []
    for arm in range(arms):
        true = perturbed_arm(station, np.random.default_rng(1000 + arm))
        rng = np.random.default_rng([arm, 83])
        plan = capture_plan(station, 8, rng) * 3
        counts, targets = simulate_poses(true, station, plan, rng)
        tags = PoseTags(elbows=[e for *_, e in plan])
        rep = fit.run_calibration(counts, targets, station, tags=tags)
        ec, et = simulate_poses(true, station, capture_plan(station, 90, rng), rng)
        truth.append(fresh_error(rep.estimated, true, station, ec, et))
        grouped.append(rep.holdout_sum_rms_m * 1e3)
        options = FitOptions()  # the default fit, as run_calibration made it
        setup = fit._setup(counts, targets, station, options)
        x = setup.problem.x_of(rep.estimated)
        hold, _, _ = fit._holdout(counts, targets, station, setup, options, x, groups=None)
        ungrouped.append(hold * 1e3)
    t, g, u = np.median(truth), np.median(grouped), np.median(ungrouped)
    print(f"repeated 8 x 3 over {arms} arms: held-out ΣRMS median {g:.3f} mm with folds by location, "
          f"{u:.3f} mm with every copy its own fold (the old folds), true error on fresh poses {t:.3f} mm")


# ------------------------------------------------------------------ report


def summarise(rows) -> None:
    errors = [r for r in rows if "error" in r]
    rows = [r for r in rows if "error" not in r]
    print(f"\nruns {len(rows)} (+{len(errors)} refused with an error)")
    for r in errors[:5]:
        print(f"  error: {r['set']} {r['flow']} arm {r['arm']}: {r['error'][:160]}")
    table_rows = []
    worse_total = promoted_total = 0
    for name in SETS:
        for flow in FLOWS:
            sel = [r for r in rows if r["set"] == name and r["flow"] == flow]
            if not sel:
                continue
            prom = [r for r in sel if r["promoted"]]
            worse = [r for r in prom if r["err_candidate"] > r["err_before"]]
            worst = max((r["err_candidate"] / r["err_before"] for r in prom), default=float("nan"))
            causes = Counter(r["cause"] for r in sel if r["improbable"])
            worse_total += len(worse)
            promoted_total += len(prom)
            table_rows.append([name, flow, len(sel), len(prom), len(worse), f"{worst:.2f}",
                               sum(r["improbable"] for r in sel), dict(causes) if causes else ""])
    print()
    print_table(["set", "flow", "n", "promoted", "worse", "worst×", "improbable", "causes"], table_rows)
    print(f"\npromotions worse than the calibration they replaced: {worse_total} of {promoted_total} (goal 0)")
    ver = [r for r in rows if r.get("verified")]
    for rule, key in (("decision rule (measured and the volume)", "passed"),
                      ("simple acceptance (measured points only)", "passed_measured_only")):
        passes = [r for r in ver if r[key]]
        rejects = [r for r in ver if not r[key]]
        fa = sum(r["true_fails"] for r in passes)
        fr = sum(not r["true_fails"] for r in rejects)
        print(f"verify, {rule}: {len(ver)} verifications, {len(passes)} passes of which {fa} false "
              f"({100 * fa / max(len(passes), 1):.1f} %, goal <= 2 %), {len(rejects)} rejects of which {fr} "
              f"false ({100 * fr / max(len(ver), 1):.1f} % of verifications, goal <= 5 %)")
    truly_fail = sum(r["true_fails"] for r in ver)
    print(f"  calibrations in service that truly fail the MPE somewhere in the volume: {truly_fail} of {len(ver)}")
    seen = [r["e_max"] / r["pred_worst_e"] for r in ver if r.get("pred_worst_e")]
    if seen:
        print(f"  measured E max / predicted worst E over the volume: median {np.median(seen):.2f}")
    def coverage(sel):
        c = [r["k2_covers"] for r in sel if r.get("k2_covers") is not None]
        return f"{np.mean(c):.3f} of {len(c)}" if c else "-"

    under = [r["max1_ratio"] for r in rows if r.get("max1_ratio")]
    print(f"coverage of the volume's k = 2 max (true worst tip error <= max_k2; goal >= 0.95): all fits "
          f"{coverage(rows)}, fits whose χ² is probable {coverage([r for r in rows if not r['improbable']])}, "
          f"ordinary sets {coverage([r for r in rows if r['set'].startswith('ordinary')])}; "
          f"true worst / 1-sigma max: median {np.median(under):.2f}")
    nightly = [r["nightly_s"] for r in rows]
    print(f"nightly job: median {np.median(nightly):.2f} s a run")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arms", type=int, default=20)
    ap.add_argument("--sets", nargs="+", default=list(SETS), choices=SETS)
    ap.add_argument("--flows", nargs="+", default=list(FLOWS), choices=FLOWS)
    ap.add_argument("--first", type=int, default=0, help="the first arm's number (split a run over processes)")
    ap.add_argument("--save", type=Path, help="also write the runs to this JSON file")
    ap.add_argument("--load", type=Path, nargs="+", help="summarise saved runs instead of running")
    ap.add_argument("--verbose", action="store_true", help="one line a run")
    ap.add_argument("--repeated-cv", action="store_true", help="only the held-out error of repeated poses")
    add_smoke(ap)
    args = ap.parse_args(argv)
    if args.smoke:
        args.arms, args.sets, args.flows = 1, ["ordinary-12"], ["fresh"]
    print_machine()
    if args.repeated_cv:
        repeated_cv(args.arms, StationConfig())
        return 0
    if args.load:
        summarise([r for f in args.load for r in json.loads(f.read_text())])
        return 0
    station = StationConfig(probe=PROBE_A)
    mpe = VerificationConfig()
    print(f"{args.arms} arms x {len(args.sets)} sets x {len(args.flows)} flows")
    rows = []
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for arm in range(args.first, args.first + args.arms):
            for name in args.sets:
                for flow in args.flows:
                    r = run_one(1000 + arm, name, flow, station, mpe, tmp)
                    rows.append(r)
                    if args.verbose:
                        print({k: (round(v, 3) if isinstance(v, float) else v) for k, v in r.items()
                               if k not in ("reason",)}, flush=True)
            print(f"arm {arm + 1 - args.first}/{args.arms} done ({time.perf_counter() - t0:.0f} s)", flush=True)
            if args.save:
                args.save.write_text(json.dumps(rows))
    summarise(rows)
    repeated_cv(args.arms, StationConfig())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
