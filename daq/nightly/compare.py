"""Every method on the same poses: the paper's comparison, and the convergence histories of a report.

:func:`compare_methods` fits the five methods to one set of poses (``armcal
compare`` and ``armcal demo`` print it); :func:`report_histories` gathers the
other methods' best cost per iteration on a calibration's poses for the
report's convergence plot (stored runs first, fitting the missing ones).
"""

from __future__ import annotations

import numpy as np

from calibrate.json_safe import json_safe
from calibrate.params import METHODS
from daq.nightly.run import MIN_POSES
from daq.store.storage import Store, StoredCalibration


def compare_methods(counts, targets_m, station, param_set="full", seed=0, polish=False, progress=True,
                    weighting="joint", prior="tolerances"):
    """Run every method on the same poses.

    Returns
    -------
    list of dict
        One JSON-safe report per method (``CalibrationReport.to_dict()``)
        with its ``history``: the best cost per iteration (in its ``final_cost_unit``).
    """
    from calibrate.fit import run_calibration
    from calibrate.report import cost_unit
    from daq.nightly.run import Progress

    rows = []
    for method in METHODS:
        bar = Progress(f"{method}", enabled=None if progress else False, unit=cost_unit(weighting, prior))
        rep = run_calibration(counts, targets_m, station, method=method, param_set=param_set, seed=seed,
                              polish=polish, callback=bar, weighting=weighting, prior=prior)
        bar.done()
        row = json_safe(rep.to_dict())
        row["history"] = json_safe(np.asarray(rep.history, dtype=float))
        rows.append(row)
    return rows


def other_histories(store: Store, cal: StoredCalibration) -> dict[str, list[float]]:
    """Best-cost histories of the latest other run of each method on the same poses."""
    out: dict[str, list[float]] = {}
    for other in reversed(store.calibrations()):
        if other.id == cal.id or other.pose_ids != cal.pose_ids:
            continue
        label = f"{other.method} (calibration {other.id})"
        if any(k.startswith(other.method + " ") for k in out):
            continue
        hist = other.history
        if hist:
            out[label] = [float(h) for h in hist]
    return out


def report_histories(store: Store, cal: StoredCalibration, poses: list, station,
                     fitted: dict[str, list[float]] | None = None,
                     fit_missing: bool = True) -> dict[str, list[float]]:
    """The other methods' best cost per iteration on ``cal``'s poses, for the convergence plot.

    Parameters
    ----------
    store, cal
        The database and the calibration reported.
    poses : list of StoredPose
        ``cal``'s poses.
    station : StationConfig
    fitted : dict of method -> history (best cost per iteration, in the fit's cost unit), optional
        Runs just made on the same poses (``armcal demo``'s comparison).
    fit_missing : bool
        Fit each method that has neither a stored run on the same poses nor
        an entry in ``fitted`` (seeded with ``cal``'s seed, no held-out
        refits, nothing stored), so the plot shows every method (the paper's
        Figs. 8 and 11).

    Returns
    -------
    dict of label -> history
        Stored runs are labelled ``"pso (calibration 4)"``, the others
        ``"pso (same poses, not stored)"``.
    """
    out = other_histories(store, cal)
    have = {label.split(" ", 1)[0] for label in out} | {cal.method}
    for method, hist in (fitted or {}).items():
        if method not in have and len(hist):
            out[f"{method} (same poses, not stored)"] = [float(h) for h in hist]
            have.add(method)
    missing = [m for m in METHODS if m not in have]
    if fit_missing and missing and len(poses) == len(cal.pose_ids) and len(poses) >= MIN_POSES:
        from calibrate.fit import run_calibration
        from daq.nightly.run import pose_arrays

        counts, targets = pose_arrays(poses)
        for method in missing:
            rep = run_calibration(counts, targets, station, method=method, param_set=cal.param_set,
                                  seed=cal.seed or 0, holdout=False)
            out[f"{method} (same poses, not stored)"] = [float(h) for h in rep.history]
    return out
