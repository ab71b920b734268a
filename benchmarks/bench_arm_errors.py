"""The errors a real arm has, through the nightly flow, over random arms the fit was never tuned to.

For each random arm (new seeds: 5000 and up; ``bench_trust.py`` draws 1000
and up) and each family, a temporary station database is filled the way the
station fills it (a session a plate height, with its probe), the nightly job
runs (:func:`daq.nightly.run.calibrate_and_promote`) and the result is
judged against the truth, which only the benchmark knows:

* ``ordinary-12``, ``ordinary-60``: the arm as the model has it;
* ``encoder``: 60 poses, one joint's encoder with a first-harmonic error of
  0.3-0.5 deg at a random phase (:class:`calibrate.simulate.EncoderHarmonics`);
  the fresh error and the true worst error are those of the calibrated model
  with the encoder terms it carries (:mod:`calibrate.encoder_select`);
* ``reclamp``: 60 poses, the plate re-clamped by 1 mm (random direction in
  the plate's plane) and 0.2 deg about its normal after the first session,
  recorded (the later sessions' ``plate_setup`` 2): what the fit carried of
  it (:mod:`calibrate.setups`) or what the plate test said;
* ``probe-mid``: 60 poses, the probe 0.7 mm longer or shorter from the middle
  of the second session on, not recorded;
* ``heat``: 60 poses at 30 deg C, every link 11.5 ppm/K longer (steel, as
  the station's ``[station.thermal]`` says), the arm then used at 20 deg C;
* ``wrong-height``: 60 poses, the 40 mm session tagged 80 mm.

Flows: ``fresh`` (an empty station, the baseline the nominal arm) and
``replace`` (a good calibration in service from 24 ordinary poses, which are
then excluded; the new set alone is fitted and judged against it).

Per family and flow it prints the promotions, those worse than what they
replaced (ΣRMS on 90 fresh poses of the true arm over the volume), the
decisions and their exit codes, the causes named, and the coverage of the
k = 2 volume bound (the true worst tip error over all 900 locations at most
``max_k2``), over all fits and over those whose χ² is probable.

    nice python3 benchmarks/bench_arm_errors.py            # 20 arms (several minutes)
    nice python3 benchmarks/bench_arm_errors.py --smoke    # one arm, a few families: seconds
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

from daq.store.tables import ImportSource

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _bench import print_machine

from calibrate.encoder_model import EncoderTerms
from calibrate.ik import refine_batch_deg
from calibrate.kinematics import forward_kinematics_m
from calibrate.metrics import evaluate_params
from calibrate.params import INDEX, ZERO, A, D, nominal_vector
from calibrate.simulate import (
    EncoderHarmonics,
    PlateSetup,
    capture_plan,
    perturbed_arm,
    simulate_poses,
)
from calibrate.station import LinkExpansion, Probe, StationConfig, Thermal, plate_hole
from calibrate.volume import working_volume
from daq.nightly.run import calibrate_and_promote, pose_arrays
from daq.nightly.verify import calibration_values
from daq.store.storage import PoseRecord, open_store

FAMILIES = ("ordinary-12", "ordinary-60", "encoder", "reclamp", "probe-mid", "heat", "wrong-height")
FLOWS = ("fresh", "replace")
SMOKE_FAMILIES = ("ordinary-12", "encoder", "probe-mid")
FIRST_ARM_SEED = 5000
STEEL_PPM_PER_K = 11.5


class Truth:
    """The true arm over the working volume: where the tip is and what the encoders read there."""

    def __init__(self, true: np.ndarray, station: StationConfig, encoder: EncoderHarmonics | None):
        grid = working_volume(station)
        self.targets = np.array([plate_hole(station.plate, lab, h).position_m
                                 for lab, h in zip(grid.labels, grid.heights_mm)])
        ang, err = refine_batch_deg(true, self.targets, grid.angles_deg)
        self.ok = err < 1e-9
        signs = np.asarray(station.encoders.signs, float)
        self.phi = (ang - true[ZERO]) * signs  # each encoder's own angle
        if encoder is not None:
            self.phi = self.phi + encoder.error_deg(self.phi)
        self.signs = signs

    def worst_tip_error_mm(self, est: np.ndarray, terms: EncoderTerms | None = None) -> float:
        """The largest tip error (mm) over the volume of the calibration ``est`` (and its encoder terms)."""
        enc = self.signs * self.phi
        angles = est[ZERO] + enc + (0.0 if terms is None else terms.correction_deg(enc))
        tip = forward_kinematics_m(est, angles)
        return float(np.max(np.linalg.norm(tip[self.ok] - self.targets[self.ok], axis=1)) * 1e3)


def records(station, true, plan, rng, **simulated):
    counts, _ = simulate_poses(true, station, plan, rng, **simulated)
    out = []
    for (hole, z, elbow), c in zip(plan, counts):
        t = plate_hole(station.plate, hole, z)
        out.append(PoseRecord(hole=t.label, height_mm=z, elbow=elbow, x_m=t.x_m, y_m=t.y_m, z_m=t.z_m,
                              count1=int(c[0]), count2=int(c[1]), count3=int(c[2])))
    return out


def by_height(plan):
    heights = sorted({p[1] for p in plan})
    return [[p for p in plan if p[1] == h] for h in heights]


def add_session(store, station, recs, temperature_c=None, plate_setup=None):
    """A session of ``recs``; ``plate_setup`` the setup its station configuration records (None: none)."""
    station_json = None if plate_setup is None else station.model_copy(
        update={"plate": station.plate.model_copy(update={"setup": plate_setup})}).model_dump_json()
    store.poses.import_records(recs, ImportSource(probe_id=station.probe.id,
        probe_length_m=station.probe.nominal_length_m(station.arm), temperature_c=temperature_c,
        station_json=station_json))


def fill(store, family, station, true, rng):
    """Store the family's poses; returns (the true arm in use afterwards, its encoder error, the index of
    the first pose after a probe change, the re-clamped plate's placement)."""
    if family.startswith("ordinary-"):
        for part in by_height(capture_plan(station, int(family.split("-")[1]), rng)):
            add_session(store, station, records(station, true, part, rng))
        return true, None, None, None
    plan = capture_plan(station, 60, rng)
    parts = by_height(plan)
    if family == "encoder":
        enc = EncoderHarmonics.one_joint(int(rng.integers(1, 4)), float(rng.uniform(0.3, 0.5)),
                                         float(rng.uniform(0.0, 360.0)))
        for part in parts:
            add_session(store, station, records(station, true, part, rng, encoder_error=enc))
        return true, enc, None, None
    if family == "reclamp":
        direction = rng.uniform(0.0, 2 * np.pi)
        setup = PlateSetup(np.cos(direction), np.sin(direction), 0.0, float(rng.choice([-0.2, 0.2])))
        for k, part in enumerate(parts):
            add_session(store, station, records(station, true, part, rng, plate_setup=setup if k else None),
                        plate_setup=2 if k else 1)  # the re-clamp recorded: a new setup
        return true, None, None, setup
    if family == "probe-mid":
        changed = true.copy()
        changed[INDEX["a3"]] += float(rng.choice([-0.7e-3, 0.7e-3]))
        for k, part in enumerate(parts):
            cut = len(part) // 2 if k == 1 else (len(part) if k == 0 else 0)
            recs = records(station, true, part[:cut], rng) if cut else []
            recs += records(station, changed, part[cut:], rng) if cut < len(part) else []
            add_session(store, station, recs)
        return changed, None, len(parts[0]) + len(parts[1]) // 2, None
    if family == "heat":
        warm = true.copy()
        scale = 1.0 + STEEL_PPM_PER_K * 1e-6 * 10.0
        warm[A] *= scale
        warm[D] *= scale
        for part in parts:
            add_session(store, station, records(station, warm, part, rng), temperature_c=30.0)
        return true, None, None, None
    if family == "wrong-height":
        for part in parts:
            recs = records(station, true, part, rng)
            if part[0][1] == 40.0:
                recs = [r.model_copy(update={"height_mm": 80.0, "z_m": plate_hole(station.plate, r.hole, 80.0).z_m})
                        for r in recs]
            add_session(store, station, recs)
        return true, None, None, None
    raise ValueError(family)


def fresh_error_mm(est, counts, targets, station, terms: EncoderTerms | None = None) -> float:
    return evaluate_params(est, counts, targets, station, terms)["sum_rms_m"] * 1e3


def run_one(arm_seed: int, family: str, flow: str, station: StationConfig, tmp: str) -> dict:
    rng = np.random.default_rng([arm_seed, FAMILIES.index(family), FLOWS.index(flow)])
    true = perturbed_arm(station, np.random.default_rng(arm_seed))
    out: dict = {"family": family, "flow": flow, "arm": arm_seed}
    db = Path(tmp) / f"{arm_seed}-{family}-{flow}.sqlite"
    with open_store(db) as store:
        before, before_terms = nominal_vector(station), None
        if flow == "replace":
            for part in by_height(capture_plan(station, 24, rng)):
                add_session(store, station, records(station, true, part, rng))
            first = calibrate_and_promote(store, station)
            active = store.calibrations.active()
            if first.promoted and active is not None:
                before, before_terms = calibration_values(active, station), active.record.fit.encoder
            for pid in store.poses.columns().ids.tolist():
                store.poses.exclude(int(pid), "the station starts over")
        in_use, enc, cut, plate = fill(store, family, station, true, rng)
        eval_plan = capture_plan(station, 90, np.random.default_rng([arm_seed, 99]))
        ec, et = simulate_poses(in_use, station, eval_plan, np.random.default_rng([arm_seed, 98]), encoder_error=enc)
        t0 = time.perf_counter()
        res = calibrate_and_promote(store, station)
        out["nightly_s"] = time.perf_counter() - t0
        rep = res.report
        gof = rep.goodness_of_fit or {}
        true_counts, _ = simulate_poses(in_use, station, eval_plan, np.random.default_rng([arm_seed, 98]))
        floor = fresh_error_mm(in_use, true_counts, et, station)
        vol = rep.volume_uncertainty_mm or {}
        terms = rep.encoder
        worst = Truth(in_use, station, enc).worst_tip_error_mm(np.asarray(rep.estimated, float), terms)
        if family == "heat":  # the same poses fitted as if the links did not grow
            from calibrate.fit import run_calibration

            counts, targets = pose_arrays(store.poses.columns())
            raw = run_calibration(counts, targets, station.model_copy(update={"thermal": Thermal()}))
            out["err_uncompensated"] = fresh_error_mm(raw.estimated, ec, et, station)
        if enc is not None:  # what was built, and what the encoder test says of it
            amp = np.asarray(enc.amplitude_deg)
            joint = int(np.argmax(amp[:, 0]))
            found = next((f for f in gof.get("findings", ()) if f["cause"] == "encoder_error"), None)
            out.update(enc_joint=joint + 1, enc_amp=float(amp[joint, 0]), enc_phase=float(enc.phase_deg[joint][0]),
                       enc_modelled=terms is not None and (joint + 1, 1) in terms.terms,
                       enc_allowed=f"joint {joint + 1}, first harmonic (data fraction" in " ".join(rep.notes),
                       enc_where=None if found is None else found["where"],
                       enc_estimate=None if found is None else found["estimate"])
        if plate is not None:  # what the fit carried of the re-clamp, or what the plate test says of it
            built = np.array([plate.dx_mm, plate.dy_mm, plate.dz_mm, plate.rotation_deg])
            placed = [np.array(p.terms) - built for p in rep.placements]
            out.update(plate_carried=bool(placed), plate_error=placed[0] if placed else None,
                       plate_std=np.array(rep.placements[0].std) if placed else None)
        if cut is not None:
            found = next((f for f in gof.get("findings", ()) if f["cause"] == "probe_changed"), None)
            out.update(probe_cut=cut, probe_found=None if found is None else found["first_pose"])
        out.update(promoted=res.promoted, code=str(res.decision.code), exit=res.exit_code,
                   improbable=bool(gof.get("improbable")), fails=bool(gof.get("fails", gof.get("improbable"))),
                   cause=gof.get("cause", ""),
                   err_before=fresh_error_mm(before, ec, et, station, before_terms),
                   err_candidate=fresh_error_mm(rep.estimated, ec, et, station, terms), floor=floor,
                   terms=[] if terms is None else [list(t) for t in terms.terms],
                   worst_mm=worst, max_k2=vol.get("max_k2"),
                   k2_covers=None if vol.get("max_k2") is None else bool(worst <= vol["max_k2"]))
    os.unlink(db)
    return out


def coverage(sel) -> str:
    c = [r["k2_covers"] for r in sel if r["k2_covers"] is not None]
    return f"{np.mean(c):.3f} ({len(c)})" if c else "-"


def summarise(rows) -> bool:
    """Print the table a family and flow, then each family's figures in words; whether every
    target (:func:`_missed_targets`) is met."""
    worse_total = _family_table(rows)
    missed = _missed_targets(rows)
    _encoder_lines(rows)
    _probe_lines(rows)
    _plate_lines(rows)
    _heat_lines(rows)
    improbable = [r for r in rows if r["fails"]]
    print(f"\npromotions worse than the calibration they replaced: {worse_total} (goal 0)")
    print(f"fits that fail (χ² improbable or an error found) that did not exit 3: {sum(r['exit'] != 3 for r in improbable)} of {len(improbable)} "
          f"(goal 0)")
    print(f"nightly job: median {np.median([r['nightly_s'] for r in rows]):.2f} s a run")
    print("targets: " + ("all met" if not missed else "missed: " + "; ".join(missed)))
    return not missed


def _family_table(rows) -> int:
    """The table, one row a family and flow; the promotions worse than what they replaced."""
    print("\n| family | flow | runs | promoted | worse | fresh error / floor (median) | χ² improbable | "
          "k = 2 covers: all | χ² probable | trusted | exit 3 | decisions | causes |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    worse_total = 0
    for family in FAMILIES:
        for flow in FLOWS:
            sel = [r for r in rows if r["family"] == family and r["flow"] == flow]
            if not sel:
                continue
            prom = [r for r in sel if r["promoted"]]
            worse = [r for r in prom if r["err_candidate"] > r["err_before"]]
            worse_total += len(worse)
            ratio = np.median([r["err_candidate"] / r["floor"] for r in sel])
            codes = Counter(r["code"] for r in sel)
            causes = Counter(r["cause"] for r in sel if r["cause"])
            print(f"| {family} | {flow} | {len(sel)} | {len(prom)} | {len(worse)} | {ratio:.3f} | "
                  f"{sum(r['improbable'] for r in sel)} | {coverage(sel)} | "
                  f"{coverage([r for r in sel if not r['improbable']])} | "
                  f"{coverage([r for r in sel if not r['fails']])} | {sum(r['exit'] == 3 for r in sel)} | "
                  f"{dict(codes)} | {dict(causes) if causes else '-'} |")
    return worse_total


def _encoder_lines(rows) -> None:
    """The encoder family's terms modelled, named or allowed for, and the bound's width."""
    built_rows = [r for r in rows if "enc_joint" in r]
    if built_rows:
        named_or = [r for r in built_rows if r["enc_modelled"] or r["cause"] == "encoder_error"]
        wrong = [r for r in built_rows if r["terms"] and not r["enc_modelled"]]
        allowed = [r for r in built_rows if r not in named_or and r["enc_allowed"]]
        print(f"\nencoder: the harmonic modelled (the right joint's first harmonic carried) in "
              f"{sum(r['enc_modelled'] for r in built_rows)} of {len(built_rows)} runs, named or modelled in "
              f"{len(named_or)}, otherwise allowed for in the bound (the poses cannot hold it) in {len(allowed)}; "
              f"a term carried but not the right one in {len(wrong)}")
    carried = [r for r in rows if r["family"].startswith("ordinary") and r.get("terms")]
    print(f"encoder terms carried on ordinary arms: {len(carried)} of "
          f"{sum(r['family'].startswith('ordinary') for r in rows)} fits")
    print("k = 2 bound / true worst tip error, median per family: " + ", ".join(
        f"{family} {np.median([r['max_k2'] / r['worst_mm'] for r in rows if r['family'] == family]):.2f}"
        for family in FAMILIES if any(r["family"] == family and r["max_k2"] for r in rows)))
    enc = [r for r in rows if r.get("enc_where") and r["cause"] == "encoder_error"]
    if enc:
        right = [r for r in enc if r["enc_where"] == f"joint {r['enc_joint']}, first harmonic"]
        d_amp = [abs(r["enc_estimate"][0] - r["enc_amp"]) for r in right]
        d_phase = [abs((r["enc_estimate"][1] - r["enc_phase"] + 180) % 360 - 180) for r in right]
        named = Counter(r["enc_joint"] for r in enc)
        built = Counter(r["enc_joint"] for r in rows if "enc_joint" in r)
        print(f"\nencoder: named on joint 1, 2, 3 in {named[1]}/{built[1]}, {named[2]}/{built[2]}, "
              f"{named[3]}/{built[3]} runs; the joint and harmonic right in {len(right)} of {len(enc)}, "
              f"amplitude within {max(d_amp, default=0):.3f}° (median {np.median(d_amp) if d_amp else 0:.3f}), "
              f"phase within {max(d_phase, default=0):.1f}°")


def _probe_lines(rows) -> None:
    probe = [r for r in rows if r["family"] == "probe-mid"]
    if probe:
        named = [r for r in probe if r["cause"] == "probe_changed"]
        off = [abs(r["probe_found"] - r["probe_cut"]) for r in named]
        print(f"probe: named in {len(named)} of {len(probe)} runs; the first pose after the change found within "
              f"{max(off, default=0)} poses (median {np.median(off) if off else 0:.0f})")


def _plate_lines(rows) -> None:
    """The re-clamp family: the placements carried or named, their errors, and each fit the bound misses."""
    plate = [r for r in rows if "plate_carried" in r]
    if not plate:
        return
    carried = [r for r in plate if r["plate_carried"]]
    named = [r for r in plate if not r["plate_carried"] and r["cause"] == "plate_moved"]
    z = np.array([r["plate_error"] / r["plate_std"] for r in carried]).reshape(-1, 4)
    err = np.array([r["plate_error"] for r in carried]).reshape(-1, 4)
    print(f"re-clamp: placement carried in {len(carried)}, named plate_moved in {len(named)}, neither in "
          f"{len(plate) - len(carried) - len(named)} of {len(plate)} runs"
          + (f"; carried: error in x, y, z, turn RMS {', '.join(f'{v:.3f}' for v in np.sqrt(np.mean(err**2, 0)))}"
             f" (mm, mm, mm, deg), within 2 standard errors in {np.mean(np.abs(z) <= 2):.3f} of the terms"
             if carried else ""))
    if carried:
        std = np.array([r["plate_std"] for r in carried]).reshape(-1, 4)
        print(f"re-clamp: the carried placements' standard errors in x, y, z, turn: median "
              f"{', '.join(f'{v:.3f}' for v in np.median(std, 0))}, largest "
              f"{', '.join(f'{v:.3f}' for v in np.max(std, 0))} (mm, mm, mm, deg)")
    for r in (r for r in plate if r["k2_covers"] is False):
        print(f"re-clamp: arm {r['arm']} {r['flow']}: worst tip error {r['worst_mm']:.3f} mm over the k = 2 bound "
              f"{r['max_k2']:.3f} mm" + ("" if r["plate_error"] is None else ", placement off by "
              + ", ".join(f"{e / s:+.1f}" for e, s in zip(r["plate_error"], r["plate_std"]))
              + " standard errors in x, y, z, turn"))


def _heat_lines(rows) -> None:
    heat = [r for r in rows if "err_uncompensated" in r]
    if heat:
        gain = [r["err_uncompensated"] / r["err_candidate"] for r in heat]
        print(f"\nheat: fresh error at 20 °C of the fit at 30 °C, without / with the links referred to 20 °C: "
              f"median {np.median(gain):.4f}, range {min(gain):.4f}-{max(gain):.4f} ({len(heat)} fits); "
              f"with it / floor median {np.median([r['err_candidate'] / r['floor'] for r in heat]):.4f}, "
              f"without {np.median([r['err_uncompensated'] / r['floor'] for r in heat]):.4f}")


#: the issue's goals for the encoder family and the ordinary sets (docs/calibration.md)
ENCODER_FRESH_MAX, ENCODER_COVERAGE_MIN, ENCODER_NAMED_MIN, ORDINARY_COVERAGE_MIN = 1.05, 0.93, 0.9, 0.95


def _missed_targets(rows) -> list[str]:
    """The goals these rows miss: the encoder family's fresh error, bound coverage and cause named or
    modelled; the ordinary sets' coverage; no promotion worse than what it replaced."""
    missed = []
    for flow in FLOWS:
        enc = [r for r in rows if r["family"] == "encoder" and r["flow"] == flow]
        if enc:
            ratio = float(np.median([r["err_candidate"] / r["floor"] for r in enc]))
            cover = float(np.mean([bool(r["k2_covers"]) for r in enc]))
            named = float(np.mean([r["enc_modelled"] or r["cause"] == "encoder_error" for r in enc]))
            missed += [f"encoder {flow} fresh/floor {ratio:.3f} > {ENCODER_FRESH_MAX}"] * (ratio > ENCODER_FRESH_MAX)
            missed += [f"encoder {flow} coverage {cover:.3f} < {ENCODER_COVERAGE_MIN}"] * (cover < ENCODER_COVERAGE_MIN)
            missed += [f"encoder {flow} named or modelled {named:.3f} < {ENCODER_NAMED_MIN}"] * (named < ENCODER_NAMED_MIN)
        for family in ("ordinary-12", "ordinary-60"):
            sel = [bool(r["k2_covers"]) for r in rows if r["family"] == family and r["flow"] == flow]
            if sel and np.mean(sel) < ORDINARY_COVERAGE_MIN:
                missed.append(f"{family} {flow} coverage {np.mean(sel):.3f} < {ORDINARY_COVERAGE_MIN}")
    worse = sum(r["promoted"] and r["err_candidate"] > r["err_before"] for r in rows)
    return missed + [f"{worse} promotions worse than what they replaced"] * (worse > 0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arms", type=int, default=20, help="random arms (default 20)")
    ap.add_argument("--first-seed", type=int, default=FIRST_ARM_SEED,
                    help=f"the first arm's seed (default {FIRST_ARM_SEED}; another draws arms no rule was chosen on)")
    ap.add_argument("--families", nargs="+", default=list(FAMILIES), choices=FAMILIES)
    ap.add_argument("--flows", nargs="+", default=list(FLOWS), choices=FLOWS)
    ap.add_argument("--smoke", action="store_true",
                    help=f"one arm, the fresh flow, {', '.join(SMOKE_FAMILIES)}: runs in seconds")
    args = ap.parse_args(argv)
    if args.smoke:
        args.arms, args.families, args.flows = 1, list(SMOKE_FAMILIES), ["fresh"]
    print_machine()
    steel = LinkExpansion(**dict.fromkeys(("a0", "a1", "a2", "a3", "d1", "d2", "d3", "de"), STEEL_PPM_PER_K))
    station = StationConfig(probe=Probe(id="probe-A"), thermal=Thermal(expansion_ppm_per_k=steel))
    print(f"{args.arms} arms (seeds {args.first_seed}..) x "
          f"{len(args.families)} families x {len(args.flows)} flows")
    rows = []
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for arm in range(args.arms):
            for family in args.families:
                for flow in args.flows:
                    rows.append(run_one(args.first_seed + arm, family, flow, station, tmp))
            print(f"arm {arm + 1}/{args.arms} done ({time.perf_counter() - t0:.0f} s)", flush=True)
    return 0 if summarise(rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
