"""Every method on the same poses: the paper's comparison, and the convergence histories of a report.

:func:`compare_methods` fits the five methods to one set of poses (``armcal
compare`` and ``armcal demo`` print it); :func:`report_histories` gathers the
other methods' best cost per iteration on a calibration's poses for the
report's convergence plot (stored runs first, fitting the missing ones).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np

from calibrate.gof import location_groups
from calibrate.json_safe import json_safe
from calibrate.names import METHODS
from calibrate.options import FitOptions
from calibrate.progress import ProgressCallback, report_step
from daq.nightly.run import MIN_POSES
from daq.store.storage import PoseColumns, Store, StoredCalibration

PLOT_FIT_POSES = 2_000
"""Most poses a method is fitted to only to draw its convergence (every location kept: :func:`plot_fit_poses`)."""


def plot_fit_poses(groups: np.ndarray, n_locations: int, max_poses: int) -> np.ndarray:
    """Indices of at most ``max_poses`` poses that keep every location, in pose order.

    The fit counts each location (target and elbow) once, so a few poses of
    every location give the convergence of all of them: each location keeps
    its first ``max_poses // n_locations`` poses (at least one).  With more
    locations than ``max_poses``, the first pose of locations evenly spaced
    through them (:func:`calibrate.sample.stratified_rows`).
    """
    from calibrate.sample import stratified_rows

    return stratified_rows(groups, n_locations, max_poses)


def compare_methods(counts, targets_m, station, options: FitOptions | None = None,
                    progress: ProgressCallback | None = None):
    """Run every method on the same poses, each with ``options`` but its method (``progress``
    told each fit's iterations and folds).

    Returns
    -------
    list of dict
        One JSON-safe report per method (``CalibrationReport.to_dict()``)
        with its ``history``: the best cost per iteration (in its ``final_cost_unit``).
    """
    from calibrate.fit import run_calibration
    from daq.nightly.run import fit_steps

    options = FitOptions() if options is None else options
    rows = []
    for method in METHODS:
        rep = run_calibration(counts, targets_m, station, replace(options, method=method),
                              callback=fit_steps(f"{method} fit", None, progress, options.cost_unit), progress=progress)
        row = json_safe(rep.to_dict())
        row["history"] = json_safe(np.asarray(rep.history, dtype=float))
        rows.append(row)
    return rows


def other_histories(store: Store, cal: StoredCalibration) -> dict[str, list[float]]:
    """Best-cost histories of the latest other run of each method on the same poses."""
    out: dict[str, list[float]] = {}
    for other in reversed(store.calibrations.rows()):
        if other.id == cal.id or other.pose_ids != cal.pose_ids:
            continue
        label = f"{other.method} (calibration {other.id})"
        if any(k.startswith(other.method + " ") for k in out):
            continue
        hist = other.record.finite_history
        if hist:
            out[label] = [float(h) for h in hist]
    return out


def _elbows(poses) -> list:
    return list(poses.elbows) if isinstance(poses, PoseColumns) else [p.elbow for p in poses]


@dataclass(frozen=True)
class OtherMethods:
    """Which other methods the convergence plot shows, and how the missing ones are fitted.

    ``fitted``: method -> history (best cost per iteration, in the fit's cost unit) of runs
    just made on the same poses (``armcal demo``'s comparison). ``fit_missing``: fit each
    method that has neither a stored run on the same poses nor an entry in ``fitted``
    (seeded with the calibration's seed, no held-out refits, nothing stored), so the plot
    shows every method (the paper's Figs. 8 and 11). Past ``max_poses`` poses these fits
    take at most that many, keeping every location (:func:`plot_fit_poses`; the label says
    how many of how many).
    """

    fitted: Mapping[str, Sequence[float]] | None = None
    fit_missing: bool = True
    max_poses: int = PLOT_FIT_POSES


def report_histories(store: Store, cal: StoredCalibration, poses, station, others: OtherMethods | None = None,
                     progress: ProgressCallback | None = None,
                     locations: tuple[np.ndarray, int] | None = None) -> dict[str, list[float]]:
    """The other methods' best cost per iteration on ``cal``'s poses, for the convergence plot.

    Parameters
    ----------
    store, cal
        The database and the calibration reported.
    poses : list of StoredPose, or PoseColumns
        ``cal``'s poses.
    station : StationConfig
    others : OtherMethods, optional
        Runs just made, and whether to fit the missing methods (default ``OtherMethods()``).
    progress : callable(Step), optional
        Told each of those fits done (stage ``other methods``, k of K).
    locations : (groups (N,), number of locations), optional
        ``calibrate.gof.location_groups`` of ``poses``, when already known.

    Returns
    -------
    dict of label -> history
        Stored runs are labelled ``"pso (calibration 4)"``, the others
        ``"pso (same poses, not stored)"``.
    """
    others = others or OtherMethods()
    fit_missing, max_poses = others.fit_missing, others.max_poses
    out = other_histories(store, cal)
    have = {label.split(" ", 1)[0] for label in out} | {cal.method}
    for method, hist in (others.fitted or {}).items():
        if method not in have and len(hist):
            out[f"{method} (same poses, not stored)"] = [float(h) for h in hist]
            have.add(method)
    missing = [m for m in METHODS if m not in have]
    if fit_missing and missing and len(poses) == len(cal.pose_ids) and len(poses) >= MIN_POSES:
        from calibrate.fit import run_calibration
        from daq.nightly.run import pose_arrays

        counts, targets = pose_arrays(poses)
        label = "same poses, not stored"
        if len(counts) > max_poses:
            groups, n_locations = locations or location_groups(targets, _elbows(poses))
            pick = plot_fit_poses(groups, n_locations, max_poses)
            counts, targets = counts[pick], targets[pick]
            label = f"{len(pick):,} of the {len(poses):,} poses, all {n_locations:,} locations, not stored"
        for k, method in enumerate(missing):
            report_step(progress, "other methods", k, len(missing), "fits", detail=method)
            rep = run_calibration(counts, targets, station,
                                  FitOptions(method=method, param_set=cal.param_set, seed=cal.seed or 0, holdout=False))
            out[f"{method} ({label})"] = [float(h) for h in rep.history]
        report_step(progress, "other methods", len(missing), len(missing), "fits")
    return out
