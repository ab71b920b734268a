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

Only calibration poses are fitted (``store.poses.rows()``); verification poses
never reach a fit.  When there are verification points, the candidate and
the active calibration (or the nominal arm) are both verified on them
(:mod:`daq.nightly.verify`): a candidate whose E max or L max is worse than the
active one's by more than twice their combined uncertainty is not promoted
(:func:`daq.nightly.promotion.verification_blocks`), and both results are stored.

How to fit is one :class:`~calibrate.options.FitOptions`, how to promote one
:class:`~daq.nightly.promotion.PromotionPolicy`, which poses are outliers one
:class:`~daq.nightly.promotion.OutlierGuard`.  What is stored is one
:class:`~daq.store.record.CalibrationRecord`, its decision a code with words.

Outcome (the decision's code) and exit code (for a scheduler)::

    promoted, promoted_on_request      0
    awaiting_release                   0   (stored, verified, left for a person; 3 when the rules found a
                                            failure a person must act on)
    kept the active one on purpose     0   (not_better, poorly_determined, lost_identifiability,
                                            implausible, volume_less_certain, no_holdout,
                                            not_requested)
    outliers                           3   (CalibrationError's code; calibration stored, not active)
    not_converged                      3   (stored, not active; also when promotion was not requested)
    volume_not_covered                 3   (stored, not active; the reason names the heights and elbows to take)
    improbable_fit                     3   (χ² improbable: stored, not active; the reason names the session,
                                            height or elbow)
    worse_on_verification              0   (stored, not active; kept on purpose)
    too few poses, no database, ...    the error's code (nothing stored)
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from calibrate.errors import CalibrationError, InputError
from calibrate.json_safe import json_safe
from calibrate.metrics import evaluate_params
from calibrate.options import FitOptions
from calibrate.params import nominal_vector
from calibrate.progress import ProgressCallback, report_step
from calibrate.readiness import MIN_POSES_TO_FIT
from calibrate.station import StationConfig, target_problem
from calibrate.thermal import reference_targets_m
from daq.nightly.promotion import (
    ActiveEvaluation,
    Decision,
    DecisionCode,
    Outlier,
    OutlierGuard,
    PromotionPolicy,
    decide_promotion,
    find_outliers,
    parameter_shift_sigma,
    verification_blocks,
)
from daq.store.record import (
    BaselineRecord,
    CalibrationRecord,
    FitRecord,
    ProbeRecord,
    VerificationPair,
    VerificationSummary,
)
from daq.store.storage import PoseColumns, Store, StoredPose
from daq.store.tables import FittedValues

if TYPE_CHECKING:
    from calibrate.encoder_model import EncoderTerms
    from calibrate.verification import VerificationResult

MIN_POSES = MIN_POSES_TO_FIT  # a fit at all; promotion follows calibration_readiness
NightlyPromote = Literal["auto", "never", "always", "release"]
"""The promotion modes of a nightly run: the rules' (:data:`PromoteMode`) and ``release``."""
NIGHTLY_ACTOR = "nightly"
"""Who the audit trail names for an activation by the promotion rules."""
MAX_EXCLUSION_ROUNDS = 3


@dataclass
class NightlyResult:
    """What a nightly run did: the fit, its stored record and the decision."""

    report: Any  # CalibrationReport
    record: CalibrationRecord  # as stored
    calibration_id: int
    decision: Decision
    outliers: list[Outlier] = field(default_factory=list)
    excluded: list[Outlier] = field(default_factory=list)
    left_out: list[Outlier] = field(default_factory=list)  # flagged, left out of the fit, not excluded
    baseline: ActiveEvaluation | None = None
    exit_code: int = 0
    verification: NightlyVerification | None = None  # both results on the verification points, or why not
    drift: Any = None  # daq.nightly.drift.DriftFinding: tonight against the calibration in service

    @property
    def promoted(self) -> bool:
        """The calibration became the active one."""
        return self.decision.promoted


    @property
    def reason(self) -> str:
        """The decision in words."""
        return self.decision.reason

    def log_line(self) -> str:
        """One line for the journal summarising the run."""
        fit = self.record.fit
        held = fit.holdout_sum_rms_m
        held_txt = f"held-out ΣRMS {held * 1e3:.3f} mm" if held is not None else "no held-out error"
        in_sample = fit.sum_rms_estimated_m
        in_txt = "-" if in_sample is None else f"{in_sample * 1e3:.3f}"
        parts = [
            f"calibration {self.calibration_id} ({fit.method}, {fit.params}, "
            f"{fit.n_poses} poses): ΣRMS {in_txt} mm in-sample, {held_txt}",
        ]
        if self.excluded:
            parts.append("excluded " + ", ".join(o.describe() for o in self.excluded))
        if self.left_out:
            shift = self.record.outlier_shift_sigma
            parts.append(f"left out of the fit, not excluded (too few to block; they had moved it by "
                         f"{0.0 if shift is None else shift:.2g} standard uncertainties): " + _named(self.left_out))
        elif self.outliers and not self.exit_code:
            parts.append("outliers (robust fit) " + _named(self.outliers))
        v = self.record.verification
        if v is not None:
            parts.append(f"verification: candidate {_figures(v.candidate)}, "
                         f"{v.baseline.model} {_figures(v.baseline)}")
        elif self.record.verification_skipped:
            parts.append(f"verification skipped: {self.record.verification_skipped}")
        parts.append(self.reason)
        return "; ".join(parts)


def _named(outliers: list[Outlier], most: int = 10) -> str:
    more = f" and {len(outliers) - most} more" if len(outliers) > most else ""
    return ", ".join(o.describe() for o in outliers[:most]) + more


def _figures(v: VerificationSummary) -> str:
    emax, lmax = v.e_max_mm, v.l_max_mm
    return (f"E max {'-' if emax is None else f'{emax:.3f} mm'}, L max {'-' if lmax is None else f'{lmax:.3f} mm'} "
            f"({'passed' if v.passed else 'failed'})")


def pose_arrays(poses: list[StoredPose] | PoseColumns,
                station: StationConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(counts (N,3) int, targets (N,3) m) of stored poses (a list, or the columns of
    :meth:`daq.store.tables.poses.PosesTable.columns`).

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


def _per_pose(known: dict[int, Any], poses: PoseColumns | list[StoredPose]) -> list[Any]:
    """Each pose's value of its session in ``known`` (None: no session, or not recorded)."""
    if isinstance(poses, PoseColumns):
        return _temperatures_of(poses, known)
    return [None if p.session_id is None else known.get(p.session_id) for p in poses]


def _temperatures_of(poses: PoseColumns, known: dict[int, Any]) -> list[Any]:
    """Each pose's value of its session in ``known`` (None: not recorded), for the columns of poses
    (its sessions' temperatures, °C, as :func:`_run_fit` uses them)."""
    return [known.get(sid) for sid in poses.sessions] if poses.sessions else [None] * len(poses)


def session_temperatures_c(store: Store, poses: PoseColumns | list[StoredPose]) -> list[float | None]:
    """Each pose's session temperature (°C, None: not recorded), for :mod:`calibrate.thermal`."""
    return _per_pose({s.id: s.temperature_c for s in store.sessions.rows()}, poses)


def session_plate_setups(store: Store, poses: PoseColumns | list[StoredPose]) -> list[int | None]:
    """Each pose's plate setup (its session's ``plate_setup``; None: not recorded)."""
    return _per_pose({s.id: s.plate_setup for s in store.sessions.rows()}, poses)


def sum_rms_m(params15: np.ndarray, counts: np.ndarray, targets_m: np.ndarray, station: StationConfig) -> float:
    """ΣRMS (m): length of the per-axis RMS vector of a parameter vector's errors on the poses."""
    return evaluate_params(params15, counts, targets_m, station)["sum_rms_m"]


def baseline_on(store: Store, counts: np.ndarray, targets_m: np.ndarray, station: StationConfig,
                plate_setups: Sequence[int | None] | None = None, carried: Sequence[int] = ()) -> ActiveEvaluation:
    """The active calibration (or the nominal arm) evaluated on these poses (for the probe in use);
    ``plate_setups`` each pose's plate setup, for the comparison setup by setup; ``carried`` the
    setups whose placement the new fit carries: on their poses the baseline is judged against the
    holes where its own best placement puts them (:func:`calibrate.setups.with_own_placements_m`)."""
    from daq.nightly.verify import calibration_values

    setups = None if plate_setups is None else tuple(plate_setups)
    active = store.calibrations.active()
    params = nominal_vector(station) if active is None else calibration_values(active, station)
    encoder = None if active is None else active.record.fit.encoder
    ev = _evaluated_on_setups(params, counts, targets_m, station, setups, carried, encoder)
    if active is None:
        return ActiveEvaluation("nominal", ev["sum_rms_m"], residuals_m=ev["residuals_m"], plate_setups=setups)
    return ActiveEvaluation(
        f"active calibration {active.id}",
        ev["sum_rms_m"],
        identified=active.record.fit.identified,
        calibration_id=active.id,
        volume_max_mm=active.record.fit.volume_max_mm,
        residuals_m=ev["residuals_m"],
        plate_setups=setups,
    )


def _evaluated_on_setups(params: np.ndarray, counts: np.ndarray, targets_m: np.ndarray, station: StationConfig,
                         setups: Sequence[int | None] | None, carried: Sequence[int],
                         encoder: EncoderTerms | None = None) -> dict:
    """:func:`evaluate_params` (with the calibration's ``encoder`` terms), with each carried setup's own best
    placement taken out of the residuals."""
    ev = evaluate_params(params, counts, targets_m, station, encoder)
    if not carried or setups is None:
        return ev
    from calibrate.metrics import error_measures
    from calibrate.setups import with_own_placements_m
    from calibrate.station import plate_centre_xy_m

    return error_measures(with_own_placements_m(ev["residuals_m"], targets_m, setups, carried,
                                                plate_centre_xy_m(station.plate)))


def one_blas_thread() -> AbstractContextManager[Any]:
    """The BLAS library on one thread while a calibration or a report is made: their matrices
    are small (a swarm's cost, N x 27 by 27, 81 x 81), and a second thread waiting on a shared,
    busy core made them several times slower (a 20,000-pose nightly job 12.5 s with two threads,
    2.2 s with one, load average 15).  (An environment installed before threadpoolctl was a
    dependency runs the same code, without the limit.)"""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


@dataclass(frozen=True)
class NightlyOptions:
    """How a nightly run treats its candidate, besides the fit, the policy and the guard.

    ``release``: judge the candidate by the policy but never make it active: it is stored,
    verified and left for a person to release (the ``release`` promotion mode); the record
    says whether the rules recommend it. ``verification_mpe``: the MPEs of the stored
    verification results (a :class:`calibrate.verification.VerificationConfig`; default the
    built-in ones). ``track_drift``: track the nights since the calibration in service
    against it (:func:`_after_drift`).
    """

    release: bool = False
    verification_mpe: Any = None
    track_drift: bool = True


def calibrate_and_promote(
    store: Store,
    station: StationConfig,
    fit: FitOptions | None = None,
    policy: PromotionPolicy | None = None,
    guard: OutlierGuard | None = None,
    options: NightlyOptions | None = None,
    *,
    progress: ProgressCallback | None = None,
    callback: Callable[[int, float], object] | None = None,
) -> NightlyResult:
    """Run one nightly recalibration on ``store``: check, fit, assess, decide, record.

    Parameters
    ----------
    store : Store
        The station database.
    station : StationConfig
        Nominal arm and encoder mounting.
    fit : FitOptions, optional
        How to fit (default ``FitOptions()``).  A robust loss (``soft_l1``,
        lm only): outlier poses are flagged but weigh little, so they do not
        block promotion.
    policy : PromotionPolicy, optional
        The promotion mode and thresholds (default ``PromotionPolicy()``: auto).
    guard : OutlierGuard, optional
        Which poses are outliers, and whether to exclude them (soft delete
        with the reason) and refit without them.
    options : NightlyOptions, optional
        Release only, the verification's MPEs, drift tracking (default ``NightlyOptions()``).
    callback : callable(iteration, best_cost), optional
        Told each iteration of each fit.
    progress : callable(Step), optional
        Told the steps of the run: each fit's iterations (stage ``lm fit``,
        with its best cost), the cross-validation folds (fold k of K), the
        verification and the storing.

    Returns
    -------
    NightlyResult

    Raises
    ------
    CalibrationError
        Fewer than 4 usable poses (before or after excluding outliers).
    InputError
        A robust loss with a method other than ``lm``, or with excluding the outliers.
    """
    fit = FitOptions() if fit is None else fit
    policy = PromotionPolicy() if policy is None else policy
    guard = OutlierGuard() if guard is None else guard
    options = NightlyOptions() if options is None else options
    _check_options(fit, guard)
    finding, only, policy = _after_drift(store, station, policy) if options.track_drift else (None, None, policy)
    with one_blas_thread():
        guarded = _fit_guarded(store, station, fit, guard, callback, progress, only)
    report, poses, outliers = guarded.report, guarded.fitted, guarded.outliers
    counts, targets = _at_reference_temperature(store, station, poses)
    blocking = [] if fit.robust else outliers
    # The decision and the promotion are one write transaction: the baseline is the calibration
    # active at the moment of promoting, not when the fit began (another run may have promoted
    # one meanwhile; it waits for this one to end), and both are verified against it in there.
    report_step(progress, "verifying and storing", 0)
    with store.transaction():  # the decision, exclusions and the calibration: all or nothing
        baseline = baseline_on(store, counts, targets, station, session_plate_setups(store, poses),
                               [p.setup for p in report.placements])
        decision = _drift_named(finding, decide_promotion(report, baseline, policy, outliers=blocking))
        checked = _verify_both(store, station, report, options.verification_mpe)
        decision = _verified_decision(decision, checked, policy, baseline)
        rules = decision
        if options.release:  # judged by the rules, put in service only by a person
            decision = _awaiting_release(rules)
        record = _calibration_record(station, guarded, baseline, checked, decision,
                                     rules.promoted if options.release else None)
        cid = _store(store, station, record, guarded, fit, checked, baseline)
    return NightlyResult(
        report=report, record=record, calibration_id=cid, decision=decision,
        outliers=outliers, excluded=guarded.excluded, left_out=guarded.left_out, baseline=baseline,
        exit_code=_exit_code(rules, blocking, report), verification=checked, drift=finding,
    )


def _verified_decision(decision: Decision, checked: NightlyVerification, policy: PromotionPolicy,
                       baseline: ActiveEvaluation) -> Decision:
    """The rules' decision once the verification is known: in the ``auto`` mode a promotion the
    verification blocks (:func:`daq.nightly.promotion.verification_blocks`) is not made."""
    if checked.candidate is not None and decision.promoted and policy.mode == "auto":
        return verification_blocks(checked.candidate, checked.baseline, baseline.label) or decision
    return decision


def _at_reference_temperature(store: Store, station: StationConfig, poses: PoseColumns
                              ) -> tuple[np.ndarray, np.ndarray]:
    """The fitted poses' counts and targets (m) at the reference temperature: the baseline is
    judged on the same poses as the fit."""
    counts, targets = pose_arrays(poses)
    return counts, reference_targets_m(counts, targets, session_temperatures_c(store, poses), station)


def _exit_code(rules: Decision, blocking: list[Outlier], report: Any) -> int:
    """The run failed, for a scheduler, when a person must act: re-tag or exclude poses, take
    more poses over the volume, or finish a search with lm (even when promotion was not asked)."""
    failed = rules.needs_a_person or bool(blocking) or getattr(report, "converged", True) is False
    return CalibrationError.exit_code if failed else 0


def _awaiting_release(rules: Decision) -> Decision:
    """The decision of a run in the ``release`` mode: stored, awaiting a person, with the rules' verdict."""
    verdict = "recommend it" if rules.promoted else "do not recommend it"
    return Decision(code=DecisionCode.AWAITING_RELEASE,
                    reason=f"awaiting release by a person; the promotion rules {verdict}: {rules.reason}")


def _calibration_record(station: StationConfig, guarded: _Guarded, baseline: ActiveEvaluation,
                        checked: NightlyVerification, decision: Decision, recommended: bool | None) -> CalibrationRecord:
    """The calibration's record as stored: the fit, its outliers, the baseline, the verification, the decision."""
    report = guarded.report
    return CalibrationRecord(
        fit=FitRecord.model_validate(json_safe(report.to_dict())),
        history=json_safe(np.asarray(getattr(report, "history", ()), dtype=float)),
        outliers=tuple(o.record() for o in guarded.outliers),
        excluded_outliers=tuple(o.record() for o in guarded.excluded),
        baseline=BaselineRecord(label=baseline.label, sum_rms_m=json_safe(baseline.sum_rms_m),
                                calibration_id=baseline.calibration_id),
        verification=checked.summary(), verification_skipped=checked.skipped, decision=decision,
        recommended=recommended,
        probe=ProbeRecord(id=station.probe.id, length_m=station.probe.nominal_length_m(station.arm),
                          other_probe_poses_left_out=guarded.other_probes),
        left_out_outliers=tuple(o.record() for o in guarded.left_out), outlier_shift_sigma=guarded.shift_sigma,
    )


def _after_drift(store: Store, station: StationConfig, policy: PromotionPolicy
                 ) -> tuple[Any, set[int] | None, PromotionPolicy]:
    """(the drift finding, the poses to fit, the policy) of tonight: each night since the calibration
    in service tracked against it (:func:`daq.nightly.drift.track_drift`); a drift named tonight makes
    the candidate a fit of the latest poses since the drift began (when there are
    :data:`calibrate.volume.WELL_SPREAD_POSES` of them; else every pose) and takes the significance
    margin off the comparison, so that the margin never keeps a calibration the drift has made worse."""
    from calibrate.volume import WELL_SPREAD_POSES
    from daq.nightly.drift import track_drift

    finding = track_drift(store, station)
    if not finding.named:
        return finding, None, policy
    ids = set(finding.poses_since)
    return finding, ids if len(ids) >= WELL_SPREAD_POSES else None, dataclasses.replace(policy, significance_k=0.0)


def _drift_named(finding: Any, decision: Decision) -> Decision:
    """The decision's words with the drift named tonight first (the journal, the record)."""
    if finding is None or not finding.named:
        return decision
    return decision.model_copy(update={"reason": f"{finding.words()}; {decision.reason}"})


def _check_options(fit: FitOptions, guard: OutlierGuard) -> None:
    if fit.robust and fit.method != "lm":
        raise InputError(
            f"the robust loss needs method lm (it is an lm option; {fit.method} minimises the plain "
            "sum of squares); exclude the outliers instead with the search methods"
        )
    if fit.robust and guard.exclude:
        raise InputError("a robust fit and excluding the outliers are two answers to the same poses: choose one")


def _fit_guarded(store: Store, station: StationConfig, fit: FitOptions, guard: OutlierGuard,
                 callback, progress: ProgressCallback | None = None, only: set[int] | None = None) -> _Guarded:
    """Fit the usable poses of the probe in use (after a drift, ``only`` those since it began;
    a stratified sample of them on a very large station, :func:`calibrate.sample.fit_sample`)
    and flag outliers among all of them; with ``guard.exclude``, or when they are few enough
    to leave out (:meth:`OutlierGuard.leaves_out`), fit again without the flagged ones, up to
    :data:`MAX_EXCLUSION_ROUNDS` times.
    """
    report_step(progress, "reading poses", 0)
    store.check_integrity()  # never fit from a damaged file
    poses, other_probes = _poses_of_probe(store, station)
    if only is not None:  # after a drift: the latest poses since it began
        poses = poses.subset(np.isin(poses.ids, np.fromiter(only, dtype=np.int64)))
    sessions = store.sessions.rows()
    known = _SessionValues({sess.id: sess.temperature_c for sess in sessions},
                           {sess.id: sess.plate_setup for sess in sessions})
    excluded: list[Outlier] = []
    left_out: list[Outlier] = []
    first: _Guarded | None = None
    for _round in range(MAX_EXCLUSION_ROUNDS + 1):
        if len(poses) < MIN_POSES:
            what = f" after excluding {len(excluded)} outlier pose(s)" if excluded else ""
            raise CalibrationError(
                f"{len(poses)} pose{'s' if len(poses) != 1 else ''} usable{what}; calibration needs "
                f"at least {MIN_POSES} (import or capture more)"
            )
        one = _fit_once(poses, station, fit, guard, fit_steps(f"{fit.method} fit", callback, progress, fit.cost_unit),
                        progress, known)
        first = first or one
        if not one.outliers or fit.robust or _round == MAX_EXCLUSION_ROUNDS:
            break
        if guard.exclude:
            excluded.extend(one.outliers)
        elif guard.leaves_out(len(left_out) + len(one.outliers), len(poses) + len(left_out)):
            left_out.extend(one.outliers)
        else:
            break
        poses = poses.without(o.pose_id for o in one.outliers)
    shift = None
    if left_out and first is not None:  # how far they had moved the fit (0: none of them was in its sample)
        fitted_ids = set(first.fitted.ids.tolist())
        moved = any(o.pose_id in fitted_ids for o in left_out)
        shift = parameter_shift_sigma(first.report.estimated, one.report.estimated, first.report.covariance,
                                      first.report.fitted) if moved else 0.0
    return _Guarded(one.report, one.fitted, one.outliers, excluded, other_probes, left_out, shift)


def _poses_of_probe(store: Store, station: StationConfig) -> tuple[PoseColumns, int]:
    """The stored calibration poses taken with the probe in use (a fit never mixes probes),
    and how many of other probes were left out."""
    from daq.nightly.verify import takes_probe

    poses = store.poses.columns()  # columns, not 100,000 pose objects
    if not poses.probes:
        return poses, 0
    probe_ok = {p: takes_probe(p, station) for p in set(poses.probes)}  # a few probes, a million poses
    of_probe = np.fromiter((probe_ok[p] for p in poses.probes), dtype=bool, count=len(poses))
    other = int((~of_probe).sum())
    return (poses.subset(of_probe) if other else poses), other


@dataclass(frozen=True)
class _Guarded:
    """A guarded fit: the report, the poses it fitted, its outliers (among all the poses),
    the poses excluded, how many poses of other probes were left out, the flagged poses the
    fit left out (too few to block) and how far they had moved it
    (:func:`daq.nightly.promotion.parameter_shift_sigma`; None when none was left out)."""

    report: Any  # CalibrationReport
    fitted: PoseColumns
    outliers: list[Outlier]
    excluded: list[Outlier] = field(default_factory=list)
    other_probes: int = 0
    left_out: list[Outlier] = field(default_factory=list)
    shift_sigma: float | None = None


@dataclass(frozen=True)
class _SessionValues:
    """What the fit reads of each session: its temperature (°C, :mod:`calibrate.thermal`) and its
    plate setup (:mod:`calibrate.setups`), by session id."""

    temperatures_c: dict[int, float | None]
    plate_setups: dict[int, int | None]


def _fit_once(poses: PoseColumns, station: StationConfig, fit: FitOptions, guard: OutlierGuard, steps,
              progress: ProgressCallback | None, known: _SessionValues) -> _Guarded:
    """Fit ``poses`` (or their stratified sample) and flag outliers among all of them
    (``known``: each session's temperature and plate setup)."""
    import dataclasses

    from calibrate.sample import fit_sample

    counts_all, targets_all = pose_arrays(poses, station)
    sample = fit_sample(targets_all, poses.elbows, fit.seed)
    fitted = poses if sample.everything else poses.rows(sample.rows)
    report = _run_fit(fitted, station, fit, steps, progress, known)
    if sample.everything:
        residuals = report.residuals_estimated_m
    else:  # every pose judged, the fitted ones and the rest
        report = dataclasses.replace(report, notes=(*report.notes, sample.describe()))
        residuals = guard_residuals_m(report.estimated, counts_all, targets_all, station)
    outliers = find_outliers(  # on the fit's own residuals
        residuals, poses.ids.tolist(), poses.holes, poses.heights_mm,
        poses.elbows, k_sigma=guard.k_sigma, min_residual_m=guard.min_residual_m,
    )
    return _Guarded(report, fitted, outliers)


def _run_fit(poses: PoseColumns, station: StationConfig, fit: FitOptions, steps, progress: ProgressCallback | None,
             known: _SessionValues):
    """:func:`calibrate.fit.run_calibration` on stored poses, with their tags, their sessions'
    temperatures and plate setups, and measured noise."""
    from calibrate.fit import joint_noise_from_spreads, run_calibration  # scipy: only when fitting
    from calibrate.gof import PoseTags

    counts, targets = pose_arrays(poses, station)
    tags = PoseTags(sessions=poses.sessions or None, heights_mm=poses.heights_mm, elbows=poses.elbows,
                    holes=poses.holes, probes=poses.probes or None, pose_ids=poses.ids.tolist(),
                    temperatures_c=_temperatures_of(poses, known.temperatures_c),
                    plate_setups=_temperatures_of(poses, known.plate_setups))
    noise = None if poses.sd_counts is None else joint_noise_from_spreads(poses.sd_counts)
    return run_calibration(counts, targets, station, fit, callback=steps, tags=tags, joint_noise_counts=noise,
                           progress=progress)


def guard_residuals_m(params15: np.ndarray, counts: np.ndarray, targets_m: np.ndarray, station: StationConfig,
                      chunk: int = 100_000) -> np.ndarray:
    """Residuals (N, 3, m: target - predicted) of a parameter vector on every pose, a chunk at a
    time (a million poses in bounded memory)."""
    from calibrate.fit import predict_tip_m

    out = np.empty((len(counts), 3))
    for start in range(0, len(counts), chunk):
        part = slice(start, start + chunk)
        out[part] = targets_m[part] - predict_tip_m(params15, counts[part], station)
    return out


def _store(store: Store, station: StationConfig, record: CalibrationRecord, guarded: _Guarded,
           fit: FitOptions, checked: NightlyVerification, baseline: ActiveEvaluation) -> int:
    """Exclude the outliers, store the calibration (active when promoted) and both verifications."""
    report, poses = guarded.report, guarded.fitted
    for o in guarded.excluded:
        if o.pose_id is None:  # every stored pose has an id: find_outliers was given them
            continue
        store.poses.exclude(o.pose_id, f"outlier in nightly calibration: residual {o.residual_m * 1e3:.1f} mm "
                                      f"(robust sigma {o.robust_sigma_m * 1e3:.2f} mm); mis-tagged?",
                           actor="nightly calibration")
    assert record.decision is not None
    cid = store.calibrations.add(record, FittedValues(
        np.asarray(report.estimated, dtype=float), poses.ids.tolist(), method=fit.method,
        param_set=fit.param_set_name, seed=fit.seed, station_json=station.model_dump_json(),
    ), activate=record.decision.promoted, actor=NIGHTLY_ACTOR)
    if checked.candidate is not None and checked.baseline is not None:
        store.verifications.add(checked.candidate_document(cid), cid, source="nightly")
        store.verifications.add(checked.baseline.to_dict(include_pairs=False), baseline.calibration_id,
                               source="nightly")
    return cid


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


@dataclass(frozen=True)
class NightlyVerification:
    """The candidate and the baseline on the verification points, or why they were not measured
    (neither, and no reason: there were no verification points)."""

    candidate: VerificationResult | None = None
    baseline: VerificationResult | None = None
    skipped: str | None = None

    def candidate_document(self, calibration_id: int) -> dict[str, Any]:
        """The candidate's result as the verifications table holds it, named by its calibration."""
        assert self.candidate is not None
        return {**self.candidate.to_dict(include_pairs=False), "calibration_id": calibration_id}

    def document(self, calibration_id: int) -> dict[str, Any] | None:
        """Both results as the verifications table holds them (``{"candidate", "baseline"}``), or why
        they were not measured (``{"skipped"}``); None: no verification points."""
        if self.candidate is None or self.baseline is None:
            return None if self.skipped is None else {"skipped": self.skipped}
        return {"candidate": self.candidate_document(calibration_id),
                "baseline": self.baseline.to_dict(include_pairs=False)}

    def summary(self) -> VerificationPair | None:
        if self.candidate is None or self.baseline is None:
            return None
        keys = ("model", "n_points", "length", "articulation", "passed")
        cand = {k: v for k, v in json_safe(self.candidate.to_dict(include_pairs=False)).items() if k in keys}
        base = {k: v for k, v in json_safe(self.baseline.to_dict(include_pairs=False)).items() if k in keys}
        return VerificationPair(candidate=VerificationSummary.model_validate(cand),
                                baseline=VerificationSummary.model_validate(base))


def _verify_both(store: Store, station: StationConfig, report: Any, mpe: Any) -> NightlyVerification:
    """The candidate and the baseline verified on the verification points (none: nothing to verify)."""
    from calibrate.verification import VerificationConfig, judged_model, verify_judged
    from daq.nightly.verify import poses_of, verification_poses, verify_calibration

    pts = verification_poses(store, station)  # those taken with the probe in use
    if not pts:
        return NightlyVerification()
    mpe = mpe or VerificationConfig()
    # the candidate measures with its encoder terms, as it will once in service, and is judged as model_of
    # judges it once stored (a harmonic its poses cannot hold allowed for)
    judged = judged_model(report.estimated, report.covariance, report.encoder, report.bound, station, "candidate")
    try:
        cand = verify_judged(judged, poses_of(pts), station, mpe)
        base = verify_calibration(store, station, mpe, store.calibrations.active(), poses=pts, record=False)
    except InputError as err:
        return NightlyVerification(skipped=str(err))
    return NightlyVerification(cand, base)

