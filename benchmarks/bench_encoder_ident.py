"""Why a first harmonic on joint 1 or 2 is neither modelled nor named, and what the station can do about it.

For each random arm (new seeds: 9700 and up) and each *layout* of 60 poses
(``--poses``) it
prints, per joint, the data fraction of each encoder term (``1 - posterior /
prior variance`` of its cos and sin coefficients, :func:`calibrate.plan.term_hold`;
the selection rule needs both at least 0.9, :mod:`calibrate.encoder_select`)
and the parameter that absorbs each coefficient (the largest correlation in
the fit's covariance); then it fits (:func:`calibrate.fit.run_calibration`)

* the arm with a 0.3-0.5 deg first harmonic on joint 1, then on joint 2, at a
  random phase: the harmonic *modelled* (the right term carried) or *named*
  (the goodness of fit's cause ``encoder_error``), a wrong term carried, or
  the joint's other harmonic carried in its place;
* the same arm without it: the fresh error (ΣRMS on 90 fresh poses over the
  volume) over the true arm's own, and whether a term was carried.

Layouts (what the station allows: every hole at three heights with either
elbow; the plate re-clamped as a recorded second setup, whose placement the fit
carries as nuisance parameters, :mod:`calibrate.setups`):

* ``default``: the demo's and benchmarks' plan (:func:`calibrate.simulate.capture_plan`);
* ``extremes``: the corner and edge-middle holes (A1 A8 A15 E1 E15 J1 J8 J15)
  at every height with both elbows, 48 poses, the rest from the default plan;
* ``greedy``: the 60 locations of the volume that most lower the variances of
  joints 1 and 2's first-harmonic coefficients, chosen one at a time (one
  clamping's poses chosen for these terms);
* ``second-setup``: 30 poses of the default plan, then the plate re-clamped
  100 mm towards the arm and 200 mm along +y (joint 1's angles 12-72 deg
  against -34-34 deg as clamped first; where it really lies 1 mm and 0.2 deg off, as a hand
  re-clamps) and 30 poses there, recorded as setup 2;
* ``second-greedy``: both clampings, the greedy choice taking a pose from each in turn.

    nice python3 benchmarks/bench_encoder_ident.py              # 10 arms, 5 layouts (about 10 s)
    nice python3 benchmarks/bench_encoder_ident.py --poses 240  # the same at 240 poses a layout
    nice python3 benchmarks/bench_encoder_ident.py --layouts greedy second-greedy --heights 0 40 80 120 160
                                                                # taller gauge stacks than the station's
    nice python3 benchmarks/bench_encoder_ident.py --smoke      # one arm, the default layout

It exits 1 when no layout has both joints' harmonics named or modelled in at
least 9 of 10 arms (the issue's goal).
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _bench import add_smoke, print_machine

from calibrate.encoder_model import CANDIDATES
from calibrate.encoder_select import MIN_DATA_FRACTION
from calibrate.fit import run_calibration
from calibrate.gof import PoseTags
from calibrate.kinematics import counts_to_angles_deg
from calibrate.metrics import evaluate_params
from calibrate.options import FitOptions
from calibrate.params import ZERO, nominal_vector
from calibrate.plan import TermHold, term_hold, term_prior, whitened_columns
from calibrate.setups import placement_columns_mm
from calibrate.simulate import (
    EncoderHarmonics,
    PlanEntry,
    PlateSetup,
    capture_plan,
    perturbed_arm,
    simulate_poses,
)
from calibrate.station import StationConfig, plate_centre_xy_m, plate_hole
from calibrate.volume import VolumeGrid, reachable_locations

FIRST_ARM_SEED = 9700
N_POSES = 60
LAYOUTS = ("default", "extremes", "greedy", "second-setup", "second-greedy")
EDGE_HOLES = ("A1", "A8", "A15", "E1", "E15", "J1", "J8", "J15")
#: the second clamping: the plate's origin moved by this much (mm), all but a few of its locations reachable
SECOND_SETUP_SHIFT_MM = (-100.0, 200.0)
WEAK_TERMS = ((1, 1), (2, 1))


@dataclass(frozen=True)
class Layout:
    """The poses of one layout: each one's plan entry, plate setup (1 as clamped first) and station."""

    name: str
    entries: tuple[PlanEntry, ...]
    setups: tuple[int, ...]
    stations: tuple[StationConfig, ...]  # per setup, index setup - 1


@dataclass(frozen=True)
class Captured:
    """A layout's poses as read by one arm."""

    counts: np.ndarray
    targets_m: np.ndarray
    tags: PoseTags


@dataclass(frozen=True)
class Outcome:
    """One arm, one layout: the terms' data fractions, and what the fits did."""

    arm: int
    layout: str
    held: dict[tuple[int, int], TermHold]
    found: tuple[bool, bool]  # the harmonic on joint 1, on joint 2: modelled or named
    wrong: tuple[bool, bool]  # ... a term carried, not the harmonic's
    same_joint: tuple[bool, bool]  # ... a term of the harmonic's joint carried (either harmonic)
    causes: tuple[str, str]  # ... the cause the goodness of fit named ("" none)
    fresh_ratio: float  # ordinary arm: fresh error / the true arm's
    ordinary_terms: int  # ordinary arm: terms carried


#: the planned locations keep this far inside every joint limit (deg) and inside the reach (m, the
#: last two links this much shorter still reach them), so that a true arm, a few mm off nominal and
#: on a re-clamped plate 1 mm off its place, still reaches each
LIMIT_MARGIN_DEG = 5.0
REACH_MARGIN_M = 0.004


def _locations(grid: VolumeGrid) -> list[tuple[str, float, str]]:
    return list(zip(grid.labels, grid.heights_mm.tolist(), grid.elbows))


def reachable_with_margin(station: StationConfig) -> VolumeGrid:
    """The nominal arm's locations of the plate of ``station`` with the margins above to spare."""
    limits = tuple((lo + LIMIT_MARGIN_DEG, hi - LIMIT_MARGIN_DEG) for lo, hi in station.arm.joint_limits_deg)
    narrow = station.model_copy(update={"arm": station.arm.model_copy(update={"joint_limits_deg": limits})})
    grid = reachable_locations(narrow, nominal_vector(station))
    short = narrow.model_copy(update={"arm": narrow.arm.model_copy(update={
        "a2_m": narrow.arm.a2_m - REACH_MARGIN_M, "a3_m": narrow.arm.a3_m - REACH_MARGIN_M})})
    inner = set(_locations(reachable_locations(short, nominal_vector(short))))
    keep = [k for k, loc in enumerate(_locations(grid)) if loc in inner]
    return VolumeGrid(grid.angles_deg[keep], tuple(grid.labels[k] for k in keep), grid.heights_mm[keep],
                      tuple(grid.elbows[k] for k in keep))


def moved_station(station: StationConfig, shift_mm: tuple[float, float]) -> StationConfig:
    plate = station.plate
    return station.model_copy(update={"plate": plate.model_copy(update={
        "origin_x_m": plate.origin_x_m + shift_mm[0] * 1e-3, "origin_y_m": plate.origin_y_m + shift_mm[1] * 1e-3})})


def _candidates(station: StationConfig, setup: int, n_setups: int, p: np.ndarray):
    """(entries, (K, 3, 19 + 4 (S - 1)) whitened columns) of every location of one clamping: the 15
    parameters, the weak terms' coefficients, then the extra setups' placements."""
    grid = reachable_with_margin(station)
    placement = np.zeros((len(grid.labels), 3, 4 * (n_setups - 1)))
    if setup > 1:
        cx, cy = plate_centre_xy_m(station.plate)
        targets_mm = np.array([plate_hole(station.plate, lab, z).position_m
                               for lab, z in zip(grid.labels, grid.heights_mm)]) * 1e3
        placement[:, :, 4 * (setup - 2): 4 * (setup - 1)] = placement_columns_mm(targets_mm, (cx * 1e3, cy * 1e3))
    a = whitened_columns(station, p, grid.angles_deg, WEAK_TERMS, placement)
    entries = [((lab, float(z), e), setup) for lab, z, e in zip(grid.labels, grid.heights_mm, grid.elbows)]
    return entries, a


def greedy_entries(stations: tuple[StationConfig, ...], n: int) -> tuple[tuple[PlanEntry, int], ...]:
    """The ``n`` locations over the clampings ``stations`` (nominal arm, as many from each) that most
    lower the summed variance of the weak terms' coefficients, each term fitted with the 15
    parameters and the extra setups' placements (the rule's way), chosen one at a time."""
    p = nominal_vector(stations[0])
    parts = [_candidates(st, k, len(stations), p) for k, st in enumerate(stations, start=1)]
    entries = [e for part in parts for e in part[0]]
    a = np.concatenate([part[1] for part in parts])
    n_place = 4 * (len(stations) - 1)
    infos, blocks = [], []
    for t in range(len(WEAK_TERMS)):
        cols = list(range(15)) + [15 + 2 * t, 16 + 2 * t] + list(range(19, 19 + n_place))
        at = a[:, :, cols]
        blocks.append(np.einsum("kip,kiq->kpq", at, at))
        prior = term_prior(stations[0], 1, n_place)
        prior[17:, 17:] = np.eye(n_place) * 1e-6  # the placements: free (a vanishing prior keeps the start finite)
        infos.append(prior)
    setup_of = np.array([s for _, s in entries])
    chosen: list[int] = []
    for i in range(n):
        score = sum(np.trace(np.linalg.inv(m[None] + b)[:, 15:17, 15:17], axis1=1, axis2=2)
                    for m, b in zip(infos, blocks))
        score[chosen] = np.inf
        score[setup_of != 1 + i % len(stations)] = np.inf  # the clampings in turn (one pose of a new
        # clamping buys nothing alone, its placement takes it: a free choice would never start one)
        k = int(np.argmin(score))
        chosen.append(k)
        infos = [m + b[k] for m, b in zip(infos, blocks)]
    return tuple(entries[k] for k in chosen)


@dataclass(frozen=True)
class Design:
    """What every arm's layouts share: the poses a layout, the clampings, the greedy choices (nominal arm)."""

    n: int
    stations: tuple[StationConfig, StationConfig]  # as clamped first, and re-clamped
    greedy: dict[str, tuple[tuple[PlanEntry, int], ...]]  # layout name -> (entry, setup) a pose

    @classmethod
    def of(cls, station: StationConfig, n: int, layouts: list[str]) -> Design:
        both = (station, moved_station(station, SECOND_SETUP_SHIFT_MM))
        greedy = {name: greedy_entries(both[: 1 + name.startswith("second")], n)
                  for name in layouts if name.endswith("greedy")}
        return cls(n, both, greedy)


def layout_of(name: str, design: Design, rng: np.random.Generator) -> Layout:
    """The layout ``name`` of ``design.n`` poses (module docstring)."""
    n, station = design.n, design.stations[0]
    plan = capture_plan(station, n, rng)
    if name == "default":
        return Layout(name, tuple(plan), (1,) * n, (station,))
    if name == "extremes":
        edges = [(h, float(z), e) for h in EDGE_HOLES for z in station.plate.heights_mm for e in ("up", "down")]
        rest = [p for p in plan if p[0] not in EDGE_HOLES][: max(n - len(edges), 0)]
        return Layout(name, tuple((edges + rest)[:n]), (1,) * n, (station,))
    if name in design.greedy:
        chosen = design.greedy[name]
        return Layout(name, tuple(e for e, _ in chosen), tuple(s for _, s in chosen),
                      design.stations[: 1 + name.startswith("second")])
    there = reachable_with_margin(design.stations[1])
    pick = rng.choice(len(there.labels), n // 2, replace=False)
    second = [(there.labels[k], float(there.heights_mm[k]), there.elbows[k]) for k in pick]
    first = plan[: n - n // 2]
    return Layout(name, tuple(first + second), (1,) * len(first) + (2,) * len(second), design.stations)


def reclamp_error(rng: np.random.Generator) -> PlateSetup:
    """Where a re-clamped plate really is against its configured place: 1 mm in a random direction
    of its plane and 0.2 deg about its normal (the lab's hand, :mod:`calibrate.setups`)."""
    direction = rng.uniform(0.0, 2 * np.pi)
    return PlateSetup(np.cos(direction), np.sin(direction), 0.0, float(rng.choice([-0.2, 0.2])))


def capture(layout: Layout, true: np.ndarray, rng: np.random.Generator,
            encoder: EncoderHarmonics | None = None) -> Captured:
    """The layout's poses as the arm ``true`` reads them (a session per setup and height)."""
    counts, targets = [], []
    setups = np.asarray(layout.setups)
    for s, station in enumerate(layout.stations, start=1):
        entries = [e for e, k in zip(layout.entries, setups) if k == s]
        c, t = simulate_poses(true, station, entries, rng, encoder_error=encoder,
                              plate_setup=None if s == 1 else reclamp_error(rng))
        counts.append(c)
        targets.append(t)
    order = np.concatenate([np.flatnonzero(setups == s) for s in range(1, len(layout.stations) + 1)])
    entries = [layout.entries[k] for k in order]
    setup_of = [int(setups[k]) for k in order]
    tags = PoseTags(sessions=[100 * s + int(e[1]) for e, s in zip(entries, setup_of)],
                    heights_mm=[e[1] for e in entries], elbows=[e[2] for e in entries],
                    holes=[e[0] for e in entries],
                    plate_setups=None if len(layout.stations) == 1 else setup_of)
    return Captured(np.concatenate(counts), np.concatenate(targets), tags)


def holds(layout: Layout, captured: Captured, true: np.ndarray, station: StationConfig) -> dict:
    """Every term's :class:`calibrate.plan.TermHold` at the captured poses (the true arm's angles)."""
    angles = counts_to_angles_deg(captured.counts, true[ZERO], station.encoders.signs,
                                  station.encoders.counts_per_turn)
    cols = None
    if len(layout.stations) > 1:
        cx, cy = plate_centre_xy_m(station.plate)
        d = placement_columns_mm(captured.targets_m * 1e3, (cx * 1e3, cy * 1e3))
        extra = np.asarray(captured.tags.plate_setups) != 1
        cols = np.where(extra[:, None, None], d, 0.0)
    return {t: term_hold(station, true, angles, t, cols) for t in CANDIDATES}


def fresh_ratio(report, true: np.ndarray, station: StationConfig, seed: int) -> float:
    """ΣRMS on 90 fresh poses over the volume of the fit, over the true arm's own (its floor)."""
    plan = capture_plan(station, 90, np.random.default_rng([seed, 99]))
    counts, targets = simulate_poses(true, station, plan, np.random.default_rng([seed, 98]))
    est = evaluate_params(np.asarray(report.estimated, float), counts, targets, station, report.encoder)
    return float(est["sum_rms_m"] / evaluate_params(true, counts, targets, station)["sum_rms_m"])


def run_one(seed: int, name: str, design: Design) -> Outcome:
    station = design.stations[0]
    rng = np.random.default_rng([seed, LAYOUTS.index(name)])
    true = perturbed_arm(station, np.random.default_rng(seed))
    layout = layout_of(name, design, rng)
    options = FitOptions(holdout=False)
    found, wrong, same, causes = [], [], [], []
    for joint in (1, 2):
        enc = EncoderHarmonics.one_joint(joint, float(rng.uniform(0.3, 0.5)), float(rng.uniform(0.0, 360.0)))
        bad = capture(layout, true, rng, enc)
        rep = run_calibration(bad.counts, bad.targets_m, station, options, tags=bad.tags)
        modelled = rep.encoder is not None and (joint, 1) in rep.encoder.terms
        causes.append(str((rep.goodness_of_fit or {}).get("cause") or ""))
        found.append(modelled or causes[-1] == "encoder_error")
        wrong.append(rep.encoder is not None and not modelled)
        same.append(rep.encoder is not None and any(t[0] == joint for t in rep.encoder.terms))
    plain = capture(layout, true, rng)
    ordinary = run_calibration(plain.counts, plain.targets_m, station, options, tags=plain.tags)
    return Outcome(seed, name, holds(layout, plain, true, station), (found[0], found[1]), (wrong[0], wrong[1]), (same[0], same[1]), (causes[0], causes[1]),
                   fresh_ratio(ordinary, true, station, seed),
                   0 if ordinary.encoder is None else len(ordinary.encoder.terms))


#: the issue's goal: the cause named or modelled in at least this share of the arms
NAMED_MIN = 0.9


def summarise(rows: list[Outcome], layouts: list[str]) -> bool:
    """The table a layout; whether a layout meets :data:`NAMED_MIN` on both joints."""
    print("\n| layout | arms | data fraction j1 h1 cos, sin (median) | j2 h1 cos, sin | j3 h1 cos, sin | "
          f"held (both >= {MIN_DATA_FRACTION}) j1 h1 / j2 h1 / j3 h1 | absorbed by (j1 h1 cos, sin; j2 h1 cos, sin) | "
          "named or modelled: joint 1 / joint 2 | a wrong term carried: joint 1 / joint 2 | the joint's either harmonic carried: joint 1 / joint 2 | ordinary: fresh / floor median (max) | ordinary: terms carried |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name in layouts:
        sel = [r for r in rows if r.layout == name]
        if not sel:
            continue

        def med(term, k, sel=sel):
            return f"{np.median([r.held[term].data_fraction[k] for r in sel]):.2f}"

        def held(term, sel=sel):
            return sum(r.held[term].held >= MIN_DATA_FRACTION for r in sel)

        first = sel[0].held
        absorbed = "; ".join(f"{first[t].absorbed_by[0]} {first[t].correlation[0]:+.2f}, "
                             f"{first[t].absorbed_by[1]} {first[t].correlation[1]:+.2f}" for t in WEAK_TERMS)
        found = {j: [r.found[j - 1] for r in sel] for j in (1, 2)}
        ratios = [r.fresh_ratio for r in sel]
        print(f"| {name} | {len(sel)} | {med((1, 1), 0)}, {med((1, 1), 1)} | {med((2, 1), 0)}, {med((2, 1), 1)} | "
              f"{med((3, 1), 0)}, {med((3, 1), 1)} | {held((1, 1))} / {held((2, 1))} / {held((3, 1))} | {absorbed} | "
              f"{sum(found[1])} of {len(found[1])} / {sum(found[2])} of {len(found[2])} | "
              f"{sum(r.wrong[0] for r in sel)} / {sum(r.wrong[1] for r in sel)} | "
              f"{sum(r.same_joint[0] for r in sel)} / {sum(r.same_joint[1] for r in sel)} | "
              f"{np.median(ratios):.3f} ({max(ratios):.3f}) | {sum(r.ordinary_terms for r in sel)} |")
    for name in layouts:
        named = Counter(c for r in rows if r.layout == name for c in r.causes if c)
        if named:
            print(f"{name}: causes named on the harmonic's fits: {dict(named)}")
    meets = [name for name in layouts if any(r.layout == name for r in rows)
             and all(np.mean([r.found[j] for r in rows if r.layout == name]) >= NAMED_MIN for j in (0, 1))]
    print(f"\nnamed or modelled in at least {NAMED_MIN:.0%} of the arms on joints 1 and 2: "
          + (", ".join(meets) if meets else "no layout"))
    return bool(meets)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arms", type=int, default=10, help="random arms (default 10)")
    ap.add_argument("--first-seed", type=int, default=FIRST_ARM_SEED,
                    help=f"the first arm's seed (default {FIRST_ARM_SEED})")
    ap.add_argument("--layouts", nargs="+", default=list(LAYOUTS), choices=LAYOUTS, help="the layouts to try (default all)")
    ap.add_argument("--poses", type=int, default=N_POSES, help=f"poses a layout (default {N_POSES})")
    ap.add_argument("--heights", type=float, nargs="+", default=None,
                    help="plate heights (mm; default the station's 0 40 80): what taller gauge stacks would give")
    add_smoke(ap)
    args = ap.parse_args(argv)
    if args.smoke:
        args.arms, args.layouts = 1, ["default"]
    print_machine()
    station = StationConfig()
    if args.heights:
        station = station.model_copy(update={"plate": station.plate.model_copy(update={"heights_mm": tuple(args.heights)})})
    design = Design.of(station, args.poses, args.layouts)
    print(f"{args.arms} arms (seeds {args.first_seed}..), {args.poses} poses a layout, plate heights "
          f"{', '.join(f'{h:g}' for h in station.plate.heights_mm)} mm")
    rows = []
    for arm in range(args.arms):
        for name in args.layouts:
            rows.append(run_one(args.first_seed + arm, name, design))
        print(f"arm {arm + 1}/{args.arms} done", flush=True)
    return 0 if summarise(rows, args.layouts) else 1


if __name__ == "__main__":
    raise SystemExit(main())
