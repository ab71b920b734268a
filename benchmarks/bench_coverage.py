"""Coverage of the volume's k = 2 max: does ``max_k2`` bound the true worst tip error in 95 % of fits?

Ordinary pose sets (one session a plate height, every height, both elbows:
:func:`calibrate.simulate.capture_plan`) are taken by random arms
(:func:`calibrate.simulate.perturbed_arm`: manufacturing errors the software
does not know) with 10-bit readings, and fitted with armcal's default fit
(:func:`calibrate.fit.run_calibration`, ``FitOptions()``: the nightly job's
path; the held-out error is left out, it does not touch the covariance), and
on a subset with the robust loss (``soft_l1``); and, with the robust loss,
36 poses of which 3 carry the tag of the next hole along the plate's x (a
pitch, 20 mm, off: the outliers the robust loss is for).  With
``--other-draws`` also two sets of ``bench_trust.py`` that fit the model:
8 locations taken 3 times, and 36 poses with 1 count of joint jitter whose
spreads are stored (the default fit, weighted with them).  For each fit the true worst
tip error over the working volume (every hole, height and elbow the true arm
reaches: the calibration's tip against the hole, computed as
``benchmarks/bench_trust.py`` computes it) is compared with the report's
``volume_uncertainty_mm["max_k2"]``.  Printed per pose count and loss: the
fraction of fits covered with its 95 % Wilson interval (fits as independent)
and its 95 % interval resampling whole arms (a bootstrap: the fits of one arm
share its errors), and the median of true worst / max_k2.

    nice python3 benchmarks/bench_coverage.py                       # 30 arms, 1650 fits (about 7 min)
    nice python3 benchmarks/bench_coverage.py --arms 15 --save a.json &   # the same over two processes
    nice python3 benchmarks/bench_coverage.py --arms 15 --first 15 --save b.json
    python3 benchmarks/bench_coverage.py --load a.json b.json
    python3 benchmarks/bench_coverage.py --load a.json b.json --before a0.json b0.json   # the same fits, two versions
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _bench import add_smoke, print_machine, print_table
from bench_trust import Truth

from calibrate.fit import FitOptions, run_calibration
from calibrate.gof import PoseTags
from calibrate.simulate import capture_plan, perturbed_arm, simulate_poses
from calibrate.station import StationConfig
from calibrate.verification import VerificationConfig

SIZES = (12, 24, 36, 60)
ROBUST_SIZES = (24, 60)
MISTAGGED = (36, 3)  # poses, of which this many tagged one hole off
#: sets of bench_trust that fit the model, with the default fit (``--other-draws``): 8 locations
#: taken 3 times; 36 poses with 1 count of joint jitter, its spreads stored
OTHER_SETS = (("repeated-3", 8), ("jitter-spreads", 36))
Z95 = 1.959964


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The 95 % Wilson score interval of a binomial proportion ``k / n``."""
    if n == 0:
        return float("nan"), float("nan")
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return centre - half, centre + half


def fit_one(true: np.ndarray, truth: Truth, station: StationConfig, n: int, rng: np.random.Generator,
            loss: str, kind: str = "ordinary") -> dict:
    """One pose set of ``kind`` (``ordinary``, ``mistagged-K``, ``repeated-3`` or ``jitter-spreads``)
    fitted with ``loss``, against the truth."""
    plan = capture_plan(station, n, rng)
    if kind == "repeated-3":  # every location taken three times (the same counts: no jitter)
        plan = plan * 3
    jitter = 1.0 if kind == "jitter-spreads" else 0.0
    counts, targets = simulate_poses(true, station, plan, rng, jitter_counts=jitter)
    noise = None
    if jitter:  # the spreads the daemon stores: standard deviations of 20 readings that wander by the jitter
        noise = np.std(rng.normal(0.0, jitter, (len(plan), 20, 3)), axis=1, ddof=1)
    if kind.startswith("mistagged-"):  # the hole one pitch along x (the counts are of the right one)
        wrong = rng.choice(n, int(kind.split("-")[1]), replace=False)
        targets[wrong, 0] += np.where(targets[wrong, 0] > np.median(targets[:, 0]), -1.0, 1.0) * station.plate.pitch_m
    heights = [h for _, h, _ in plan]
    tags = PoseTags(sessions=[station.plate.heights_mm.index(h) for h in heights], heights_mm=heights,
                    elbows=[e for *_, e in plan], holes=[lab for lab, *_ in plan])
    rep = run_calibration(counts, targets, station, FitOptions(loss=loss, holdout=False), tags=tags,
                          joint_noise_counts=noise)
    _, worst_mm = truth.volume(rep.estimated)
    vol = rep.volume_uncertainty_mm or {}
    gof = rep.goodness_of_fit or {}
    return {"set": kind, "n": n, "loss": loss, "worst_mm": worst_mm, "max_k2": vol.get("max_k2"),
            "max": vol.get("max"), "improbable": bool(gof.get("improbable")),
            "chi2_per_dof": gof.get("chi2_per_dof"),
            "estimated": [float(v) for v in rep.estimated], "true": [float(v) for v in true],
            "covariance": np.asarray(rep.covariance, float).ravel().tolist()}


def run(arms: range, draws: int, robust_draws: int, station: StationConfig, verbose: bool, save: Path | None,
        sizes: tuple[int, ...] = SIZES, other_draws: int = 0):
    """Fit every set of every arm; the rows, saved after each arm."""
    mpe = VerificationConfig()
    rows: list[dict] = []
    t0 = time.perf_counter()
    for arm in arms:
        true = perturbed_arm(station, np.random.default_rng(1000 + arm))
        truth = Truth(true, station, mpe)
        jobs = [(n, d, "linear", "ordinary") for n in sizes for d in range(draws)]
        jobs += [(n, d, "soft_l1", "ordinary") for n in ROBUST_SIZES for d in range(robust_draws)]
        jobs += [(MISTAGGED[0], d, "soft_l1", f"mistagged-{MISTAGGED[1]}") for d in range(robust_draws)]
        jobs += [(n, d, "linear", kind) for kind, n in OTHER_SETS for d in range(other_draws)]
        for n, d, loss, kind in jobs:
            salt = {"ordinary": 17, f"mistagged-{MISTAGGED[1]}": 17 + MISTAGGED[1]}.get(kind, 40 + len(kind))
            r = fit_one(true, truth, station, n, np.random.default_rng([1000 + arm, n, d, salt]), loss, kind)
            r.update(arm=arm, draw=d)
            rows.append(r)
            if verbose:
                print(f"arm {arm} {r['set']} n {n} draw {d} {loss}: worst {r['worst_mm']:.3f} mm, max_k2 "
                      f"{r['max_k2']:.3f} mm", flush=True)
        print(f"arm {arm} done ({time.perf_counter() - t0:.0f} s)", flush=True)
        if save:
            save.write_text(json.dumps(rows))
    return rows


GROUPS = (("ordinary", "linear"), ("ordinary", "soft_l1"), (f"mistagged-{MISTAGGED[1]}", "soft_l1"),
          ("repeated-3", "linear"), ("jitter-spreads", "linear"))


def _name(group: str, loss: str) -> str:
    return loss if group == "ordinary" else f"{loss}, {group}"


def arm_bootstrap(covered_by_arm: list[list[bool]], n: int = 2000) -> tuple[float, float]:
    """95 % interval of the coverage resampling whole arms (fits of one arm are not independent)."""
    if len(covered_by_arm) < 2:
        return float("nan"), float("nan")
    rng = np.random.default_rng(0)
    k = np.array([sum(c) for c in covered_by_arm], float)
    m = np.array([len(c) for c in covered_by_arm], float)
    pick = rng.integers(0, len(k), (n, len(k)))
    lo, hi = np.quantile(k[pick].sum(axis=1) / m[pick].sum(axis=1), [0.025, 0.975])
    return float(lo), float(hi)


def _line(label: str, sel: list[dict]) -> list[object]:
    ok = [r for r in sel if r.get("max_k2") is not None and np.isfinite(r["max_k2"])]
    k = sum(r["worst_mm"] <= r["max_k2"] for r in ok)
    lo, hi = wilson(k, len(ok))
    blo, bhi = arm_bootstrap([[r["worst_mm"] <= r["max_k2"] for r in ok if r["arm"] == a]
                              for a in sorted({r["arm"] for r in ok})])
    ratio = np.median([r["worst_mm"] / r["max_k2"] for r in ok]) if ok else float("nan")
    return [label, len(ok), f"{k / max(len(ok), 1):.3f}", f"[{lo:.3f}, {hi:.3f}]", f"[{blo:.3f}, {bhi:.3f}]",
            f"{ratio:.3f}", sum(r["improbable"] for r in sel)]


def summarise(rows: list[dict]) -> None:
    lines = []
    for group, loss in GROUPS:
        sel = [r for r in rows if r["loss"] == loss and r.get("set", "ordinary") == group]
        if not sel:
            continue
        for n in sorted({r["n"] for r in sel}):
            lines.append(_line(f"{_name(group, loss)}, {n}", [r for r in sel if r["n"] == n]))
        if len({r["n"] for r in sel}) > 1:
            lines.append(_line(f"{_name(group, loss)}, all", sel))
        if any(r["improbable"] for r in sel):
            lines.append(_line(f"{_name(group, loss)}, χ² probable", [r for r in sel if not r["improbable"]]))
    ordinary = [r for r in rows if r.get("set", "ordinary") == "ordinary"]
    if ordinary:
        lines.append(_line("ordinary, all", ordinary))
    print()
    print_table(["fits (loss, set, poses)", "n", "coverage", "Wilson 95 %", "over arms 95 %", "true/max_k2",
                 "improbable"], lines)


def compare(rows: list[dict], before: list[dict]) -> None:
    """The same fits (arm, pose count, draw, loss) before and after: coverage of each, and the fits whose
    verdict changed."""
    key = lambda r: (r.get("set", "ordinary"), r["arm"], r["n"], r["draw"], r["loss"])  # noqa: E731
    old = {key(r): r for r in before}
    pairs = [(old[key(r)], r) for r in rows if key(r) in old]
    print(f"\nthe same {len(pairs)} fits before and after")
    print(f"{'fits':<34}{'before':>8}{'after':>8}{'lost':>6}{'gained':>8}{'after/before max_k2':>22}")
    for group, loss in GROUPS:
        mine = [(a, b) for a, b in pairs if a["loss"] == loss and a.get("set", "ordinary") == group]
        sizes = sorted({a["n"] for a, _ in mine})
        for n in sizes + ([None] if len(sizes) > 1 else []):
            sel = [(a, b) for a, b in mine if n is None or a["n"] == n]
            if not sel:
                continue
            was = [a["worst_mm"] <= a["max_k2"] for a, _ in sel]
            now = [b["worst_mm"] <= b["max_k2"] for _, b in sel]
            lost = sum(w and not x for w, x in zip(was, now))
            gained = sum(x and not w for w, x in zip(was, now))
            ratio = np.median([b["max_k2"] / a["max_k2"] for a, b in sel])
            label = f"{_name(group, loss)}, {n if n else 'all'}"
            print(f"{label:<34}{np.mean(was):>8.3f}{np.mean(now):>8.3f}{lost:>6}{gained:>8}{ratio:>22.4f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arms", type=int, default=30)
    ap.add_argument("--first", type=int, default=0, help="the first arm's number (split a run over processes)")
    ap.add_argument("--draws", type=int, default=10, help="pose sets an arm and pose count (default loss)")
    ap.add_argument("--robust-draws", type=int, default=5, help="pose sets an arm and pose count (soft_l1)")
    ap.add_argument("--other-draws", type=int, default=0,
                    help="pose sets an arm of the repeated and the jittered sets (default fit)")
    ap.add_argument("--sizes", type=int, nargs="+", default=list(SIZES), help="pose counts (default loss)")
    ap.add_argument("--save", type=Path, help="also write the fits to this JSON file")
    ap.add_argument("--load", type=Path, nargs="+", help="summarise saved fits instead of fitting")
    ap.add_argument("--before", type=Path, nargs="+", help="with --load: saved fits of another version to compare")
    ap.add_argument("--verbose", action="store_true", help="one line a fit")
    add_smoke(ap)
    args = ap.parse_args(argv)
    if args.smoke:
        args.arms, args.draws, args.robust_draws, args.other_draws, args.sizes = 1, 1, 0, 0, [12]
    if args.load:
        rows = [r for f in args.load for r in json.loads(f.read_text())]
        summarise(rows)
        if args.before:
            compare(rows, [r for f in args.before for r in json.loads(f.read_text())])
        return 0
    print_machine()
    print(f"arms {args.first}..{args.first + args.arms - 1}, "
          f"{args.draws} draws of {', '.join(map(str, args.sizes))} poses, {args.robust_draws} robust of "
          f"{', '.join(map(str, ROBUST_SIZES))} and of {MISTAGGED[0]} with {MISTAGGED[1]} mis-tagged")
    t0 = time.perf_counter()
    rows = run(range(args.first, args.first + args.arms), args.draws, args.robust_draws, StationConfig(),
               args.verbose, args.save, tuple(args.sizes), args.other_draws)
    summarise(rows)
    print(f"{len(rows)} fits in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
