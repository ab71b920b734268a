"""The nightly recalibration: fit the stored poses, guard, store, and promote only when better.

:func:`calibrate_and_promote` is what ``armcal calibrate`` and ``armcal demo``
run.  It reads the non-excluded poses, fits them
(:func:`calibrate.fit.run_calibration`), looks for outlier poses
(:func:`daq.nightly.promotion.find_outliers`), and then, in one write transaction
(``BEGIN IMMEDIATE``), evaluates the calibration active at that moment (or the
nominal arm) on the same poses, lets :func:`daq.nightly.promotion.decide_promotion`
judge, and stores the calibration with its promotion reason (soft exclusions
of outlier poses included).  Two runs at once are serialised there: the second
is judged against what the first promoted.

Only calibration poses are fitted (``store.poses()``); verification poses
never reach a fit.  When there are verification points, the candidate and
the active calibration (or the nominal arm) are both verified on them
(:mod:`daq.nightly.verify`): a candidate whose E max or L max is worse than the
active one's by more than twice their combined uncertainty is not promoted
(:func:`daq.nightly.promotion.verification_blocks`), and both results are stored.

Outcome and exit code (for a scheduler)::

    promoted                          0
    kept the active one on purpose    0   (not better, not identifiable, --promote never)
    outlier pose(s) block promotion   3   (CalibrationError's code; calibration stored, not active)
    fit did not converge              3   (stored, not active)
    χ² improbable (poses misfit)      3   (stored, not active; the reason names the session, height or elbow)
    poses do not cover the volume     3   (stored, not active; the reason names the heights and elbows to take)
    worse on the verification points  0   (stored, not active; kept on purpose)
    too few poses, no database, ...   the error's code (nothing stored)
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from calibrate.errors import CalibrationError, InputError
from calibrate.json_safe import json_safe
from calibrate.metrics import evaluate_params
from calibrate.params import nominal_vector
from calibrate.progress import ProgressCallback, report_step
from calibrate.readiness import MIN_POSES_TO_FIT
from calibrate.report import cost_unit
from calibrate.station import StationConfig, target_problem
from daq.nightly.promotion import (
    ActiveEvaluation,
    Outlier,
    PromoteMode,
    PromotionPolicy,
    decide_promotion,
    find_outliers,
    verification_blocks,
    volume_verdict,
)
from daq.store.storage import PoseColumns, Store, StoredPose

MIN_POSES = MIN_POSES_TO_FIT  # a fit at all; promotion follows calibration_readiness
NightlyPromote = Literal["auto", "never", "always", "release"]
"""The promotion modes of a nightly run: the rules' (:data:`PromoteMode`) and ``release``."""
NIGHTLY_ACTOR = "nightly"
"""Who the audit trail names for an activation by the promotion rules."""
MAX_EXCLUSION_ROUNDS = 3


@dataclass
class NightlyResult:
    """What a nightly run did."""

    report: Any  # CalibrationReport
    result: dict[str, Any]  # JSON-safe: report.to_dict() plus the fields below
    calibration_id: int
    promoted: bool
    reason: str
    outliers: list[Outlier] = field(default_factory=list)
    excluded: list[Outlier] = field(default_factory=list)
    baseline: ActiveEvaluation | None = None
    exit_code: int = 0
    verification: dict[str, Any] | None = None  # {"candidate": {...}, "baseline": {...}} or {"skipped": why}

    def log_line(self) -> str:
        """One line for the journal summarising the run."""
        r = self.result
        held = r.get("holdout_sum_rms_m")
        held_txt = f"held-out ΣRMS {held * 1e3:.3f} mm" if held is not None else "no held-out error"
        parts = [
            f"calibration {self.calibration_id} ({r.get('method')}, {r.get('params')}, "
            f"{r.get('n_poses')} poses): ΣRMS {r['sum_rms_estimated_m'] * 1e3:.3f} mm in-sample, {held_txt}",
        ]
        if self.excluded:
            parts.append("excluded " + ", ".join(o.describe() for o in self.excluded))
        elif self.outliers and not self.exit_code:
            parts.append("outliers (robust fit) " + ", ".join(o.describe() for o in self.outliers))
        v = self.verification
        if v and "candidate" in v:
            parts.append(f"verification: candidate {_figures(v['candidate'])}, "
                         f"{v['baseline'].get('model')} {_figures(v['baseline'])}")
        elif v and "skipped" in v:
            parts.append(f"verification skipped: {v['skipped']}")
        parts.append(self.reason)
        return "; ".join(parts)


def _figures(r: dict[str, Any]) -> str:
    ln, art = r["length"], r["articulation"]
    lmax = art.get("l_max_mm")
    return (f"E max {ln['e_max_mm']:.3f} mm, L max {'-' if lmax is None else f'{lmax:.3f} mm'} "
            f"({'passed' if r['passed'] else 'failed'})")


def pose_arrays(poses: list[StoredPose] | PoseColumns,
                station: StationConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(counts (N,3) int, targets (N,3) m) of stored poses (a list, or the columns of
    :meth:`daq.store.storage.Store.pose_columns`).

    With ``station``, every target is checked first (finite, within the arm's
    reach, on the plate): a database written before targets were checked on
    import may hold one that no fit can use (a file in millimetres, 1e308).

    Raises
    ------
    CalibrationError
        Naming the first such pose and how many there are.
    """
    if isinstance(poses, PoseColumns):
        ids, counts, targets = poses.ids.tolist(), np.asarray(poses.counts, int), np.asarray(poses.targets_m, float)
    else:
        ids = [p.id for p in poses]
        counts = np.array([p.counts for p in poses], dtype=int).reshape(-1, 3)
        targets = np.array([p.position_m for p in poses], dtype=float).reshape(-1, 3)
    counts, targets = counts.reshape(-1, 3), targets.reshape(-1, 3)
    if station is not None and len(targets):
        # the full check for the rows a quick vectorised one cannot clear
        (x0, x1), (y0, y1), (z0, z1) = station.plate.volume_m()
        inside = (np.all(np.isfinite(targets), axis=1) & (targets[:, 0] >= x0) & (targets[:, 0] <= x1)
                  & (targets[:, 1] >= y0) & (targets[:, 1] <= y1) & (targets[:, 2] >= z0) & (targets[:, 2] <= z1))
        with np.errstate(over="ignore", invalid="ignore"):  # 1e308 and NaN are what this looks for
            reach = np.linalg.norm(targets - np.asarray(station.arm.shoulder_m()), axis=1) < 0.9 * station.arm.reach_m()
        suspects = np.flatnonzero(~(inside & reach))
        bad = [(ids[k], tuple(targets[k].tolist()), why) for k in suspects
               if (why := target_problem(station, tuple(targets[k].tolist())))]
        if bad:
            pid, xyz, why = bad[0]
            more = f" (and {len(bad) - 1} more such pose{'s' if len(bad) > 2 else ''})" if len(bad) > 1 else ""
            raise CalibrationError(
                f"stored pose {pid}: target x_m,y_m,z_m ({', '.join(f'{v:g}' for v in xyz)}) "
                f"{why}{more}; no calibration can be fitted to it: import the poses again, in metres, "
                "into a new database"
            )
    return counts, targets


def sum_rms_m(params15: np.ndarray, counts: np.ndarray, targets_m: np.ndarray, station: StationConfig) -> float:
    """ΣRMS (m): length of the per-axis RMS vector of a parameter vector's errors on the poses."""
    return evaluate_params(params15, counts, targets_m, station)["sum_rms_m"]


def baseline_on(store: Store, counts: np.ndarray, targets_m: np.ndarray, station: StationConfig) -> ActiveEvaluation:
    """The active calibration (or the nominal arm) evaluated on these poses (for the probe in use)."""
    from daq.nightly.verify import calibration_values

    active = store.active_calibration()
    if active is None:
        nominal = evaluate_params(nominal_vector(station), counts, targets_m, station)
        return ActiveEvaluation("nominal", nominal["sum_rms_m"], residuals_m=nominal["residuals_m"])
    ev = evaluate_params(calibration_values(active, station), counts, targets_m, station)
    return ActiveEvaluation(
        f"active calibration {active.id}",
        ev["sum_rms_m"],
        identified=active.identified,
        calibration_id=active.id,
        volume_max_mm=active.volume_max_mm,
        residuals_m=ev["residuals_m"],
    )


def calibrate_and_promote(
    store: Store,
    station: StationConfig,
    method: str = "lm",
    param_set: str = "full",
    seed: int = 0,
    polish: bool = False,
    promote: NightlyPromote = "auto",
    robust: bool = False,
    exclude_outliers: bool = False,
    callback: Callable[[int, float], object] | None = None,
    progress: ProgressCallback | None = None,
    policy: PromotionPolicy | None = None,
    outlier_k_sigma: float = 5.0,
    outlier_min_m: float = 5e-3,
    weighting: str = "joint",
    prior: str = "tolerances",
    verification_mpe: Any = None,
) -> NightlyResult:
    """Run one nightly recalibration on ``store``.

    Parameters
    ----------
    store : Store
        The station database.
    station : StationConfig
        Nominal arm and encoder mounting.
    method, param_set, seed, polish, weighting, prior
        As for :func:`calibrate.fit.run_calibration`.
    promote : {"auto", "never", "always", "release"}
        The promotion mode (see :mod:`daq.nightly.promotion`).  ``release``
        judges the candidate as ``auto`` does but never makes it active: it is
        stored, verified and left for a person to release; the reason says
        whether the rules recommend it.
    robust : bool
        Fit with a robust loss (``soft_l1``): outlier poses are flagged but
        weigh little, so they do not block promotion.
    exclude_outliers : bool
        Exclude flagged poses (soft delete with the reason) and refit without
        them.
    callback : callable(iteration, best_cost), optional
        Told each iteration of each fit.
    progress : callable(Step), optional
        Told the steps of the run: each fit's iterations (stage ``lm fit``,
        with its best cost), the cross-validation folds (fold k of K), the
        verification and the storing.
    policy : PromotionPolicy, optional
        Thresholds; its mode is replaced by ``promote``.
    verification_mpe : calibrate.verification.VerificationConfig, optional
        The MPEs of the stored verification results (default: the built-in ones).

    Returns
    -------
    NightlyResult

    Raises
    ------
    CalibrationError
        Fewer than 4 usable poses (before or after excluding outliers).
    InputError
        ``robust`` with a method other than ``lm``, or with ``exclude_outliers``.
    """
    from calibrate.fit import run_calibration  # scipy: only when fitting

    if robust and method != "lm":
        raise InputError(
            f"the robust loss needs method lm (it is an lm option; {method} minimises the plain "
            "sum of squares); exclude the outliers instead with the search methods"
        )
    if robust and exclude_outliers:
        raise InputError("a robust fit and excluding the outliers are two answers to the same poses: choose one")

    from calibrate.fit import joint_noise_from_spreads
    from calibrate.gof import PoseTags
    from daq.nightly.verify import takes_probe

    mode: PromoteMode
    if promote == "release":  # judged as auto, put in service only by a person
        release, mode = True, "auto"
    else:
        release, mode = False, promote
    policy = PromotionPolicy(mode=mode) if policy is None else dataclasses.replace(policy, mode=mode)
    report_step(progress, "reading poses", 0)
    store.check_integrity()  # never fit from a damaged file
    poses = store.pose_columns()  # columns, not 100,000 pose objects
    # a fit never mixes probes: the poses of the probe in use only
    of_probe = np.array([takes_probe(p, station) for p in poses.probes], dtype=bool) if poses.probes else None
    other_probes = 0 if of_probe is None else int((~of_probe).sum())
    if other_probes:
        poses = poses.subset(of_probe)
    fit_callback = fit_steps(f"{method} fit", callback, progress, cost_unit(weighting, prior))
    excluded: list[Outlier] = []
    loss = "soft_l1" if robust else "linear"
    for _round in range(MAX_EXCLUSION_ROUNDS + 1):
        if len(poses) < MIN_POSES:
            what = f" after excluding {len(excluded)} outlier pose(s)" if excluded else ""
            raise CalibrationError(
                f"{len(poses)} pose{'s' if len(poses) != 1 else ''} usable{what}; calibration needs "
                f"at least {MIN_POSES} (import or capture more)"
            )
        counts, targets = pose_arrays(poses, station)
        tags = PoseTags(sessions=poses.sessions or None, heights_mm=poses.heights_mm, elbows=poses.elbows,
                        holes=poses.holes, probes=poses.probes or None)
        noise = None if poses.sd_counts is None else joint_noise_from_spreads(poses.sd_counts)
        report = run_calibration(
            counts, targets, station, method=method, param_set=param_set, seed=seed,
            polish=polish, loss=loss, callback=fit_callback, weighting=weighting, prior=prior,
            tags=tags, joint_noise_counts=noise, progress=progress,
        )
        outliers = find_outliers(  # on the fit's own residuals
            report.residuals_estimated_m, poses.ids.tolist(), poses.holes, poses.heights_mm,
            poses.elbows, k_sigma=outlier_k_sigma, min_residual_m=outlier_min_m,
        )
        if not (outliers and exclude_outliers) or _round == MAX_EXCLUSION_ROUNDS:
            break
        excluded.extend(outliers)
        poses = poses.without(o.pose_id for o in outliers)

    blocking = [] if robust else outliers
    # a fit that does not cover the working volume needs a person too: more poses (this
    # absolute limit needs no baseline; the comparison with the active one is in decide_promotion)
    uncovered = not volume_verdict(report, ActiveEvaluation("the active calibration", float("nan")), policy,
                                   relative=False)[0]
    failed = bool(blocking) or getattr(report, "converged", True) is False
    result = json_safe(report.to_dict())
    result["history"] = json_safe(np.asarray(getattr(report, "history", ()), dtype=float))
    result["outliers"] = [o.to_dict() for o in outliers]
    result["excluded_outliers"] = [o.to_dict() for o in excluded]
    result["loss"] = loss
    result["probe"] = {"id": station.probe.id, "length_m": station.probe.nominal_length_m(station.arm),
                       "other_probe_poses_left_out": other_probes}
    # The decision and the promotion are one write transaction: the baseline is
    # the calibration active at the moment of promoting, not when the fit began
    # (another run may have promoted one meanwhile; it waits for this one to end).
    # The verification of both is inside it too, against that same baseline.
    verification = None
    report_step(progress, "verifying and storing", 0)
    with store.transaction():  # the decision, exclusions and the calibration: all or nothing
        baseline = baseline_on(store, counts, targets, station)
        promoted, reason = decide_promotion(report, baseline, policy, outliers=blocking)
        cand_v, base_v, skipped = _verify_both(store, station, report, verification_mpe)
        if cand_v is not None and promoted and policy.mode == "auto":
            blocked = verification_blocks(cand_v, base_v, baseline.label)
            if blocked is not None:
                promoted, reason = False, blocked
        result["baseline"] = {"label": baseline.label, "sum_rms_m": baseline.sum_rms_m,
                              "calibration_id": baseline.calibration_id}
        if cand_v is not None:
            verification = {"candidate": cand_v.to_dict(include_pairs=False),
                            "baseline": base_v.to_dict(include_pairs=False)}
            result["verification"] = {
                "candidate": {k: verification["candidate"][k] for k in ("n_points", "length", "articulation", "passed")},
                "baseline": {k: verification["baseline"][k]
                             for k in ("model", "n_points", "length", "articulation", "passed")},
            }
        elif skipped:
            verification = {"skipped": skipped}
        if release:
            recommended = promoted and not failed
            reason = (f"awaiting release by a person; the promotion rules "
                      f"{'recommend it' if recommended else 'do not recommend it'}: {reason}")
            promoted = False
            result["awaiting_release"], result["recommended"] = True, recommended
        for o in excluded:
            if o.pose_id is None:  # every stored pose has an id: find_outliers was given them
                continue
            store.exclude_pose(o.pose_id, f"outlier in nightly calibration: residual {o.residual_m * 1e3:.1f} mm "
                                          f"(robust sigma {o.robust_sigma_m * 1e3:.2f} mm); mis-tagged?",
                               actor="nightly calibration")
        cid = store.add_calibration(
            result, np.asarray(report.estimated, dtype=float), poses.ids.tolist(),
            method=method, param_set=param_set, seed=seed, station_json=station.model_dump_json(),
            activate=promoted and not failed, reason=reason, actor=NIGHTLY_ACTOR,
        )
        if verification is not None and "candidate" in verification:
            verification["candidate"]["calibration_id"] = cid
            store.add_verification(verification["candidate"], cid, source="nightly")
            store.add_verification(verification["baseline"], baseline.calibration_id, source="nightly")
    promoted = promoted and not failed
    # refused because the poses do not cover the working volume: a person must take more poses
    failed = failed or (uncovered and not promoted and "do not cover the working volume" in reason)
    # refused because the poses do not fit the model: a person must look at the sessions it names
    gof_advice = (getattr(report, "goodness_of_fit", None) or {}).get("advice")
    failed = failed or bool(report.improbable and not promoted and gof_advice and gof_advice in reason)
    result.update(calibration_id=cid, promoted=promoted, promoted_reason=reason, promotion_reason=reason)
    return NightlyResult(
        report=report, result=result, calibration_id=cid, promoted=promoted, reason=reason,
        outliers=outliers, excluded=excluded, baseline=baseline,
        exit_code=CalibrationError.exit_code if failed else 0, verification=verification,
    )


def fit_steps(stage: str, callback: Callable[[int, float], object] | None, progress: ProgressCallback | None,
              cost_unit: str) -> Callable[[int, float], object] | None:
    """The solver's callback(iteration, best_cost): ``callback``, and the fit's steps for
    ``progress`` (the best cost in ``cost_unit``, ``mm^2`` or ``chi^2``)."""
    if progress is None:
        return callback
    unit = "mm²" if cost_unit == "mm^2" else "χ²"

    def each_iteration(iteration: int, best_cost: float) -> None:
        if callback is not None:
            callback(iteration, best_cost)
        report_step(progress, stage, iteration, unit="iterations", detail=f"best cost {best_cost:.6g} {unit}")

    return each_iteration


def _verify_both(store: Store, station: StationConfig, report: Any, mpe: Any) -> tuple[Any, Any, str | None]:
    """(candidate, baseline, None) verified on the verification points, or (None, None, why not)."""
    from calibrate.verification import VerificationConfig, verify_model
    from daq.nightly.verify import verification_poses, verify_calibration

    pts = verification_poses(store, station)  # those taken with the probe in use
    if not pts:
        return None, None, None
    mpe = mpe or VerificationConfig()
    counts = np.array([p.counts for p in pts], dtype=float)
    nominal = np.array([p.position_m for p in pts], dtype=float)
    try:
        cand = verify_model(
            np.asarray(report.estimated, float), counts, nominal, station, mpe,
            covariance=np.asarray(report.covariance, float), label="candidate",
            pose_ids=[p.id for p in pts], holes=[p.hole for p in pts], heights_mm=[p.height_mm for p in pts],
            elbows=[p.elbow for p in pts],
        )
        base = verify_calibration(store, station, mpe, store.active_calibration(), poses=pts, record=False)
    except InputError as err:
        return None, None, str(err)
    return cand, base, None
