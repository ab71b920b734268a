"""When a new calibration replaces the active one, and which poses look mis-tagged.

Pure decisions, no I/O: the nightly job (:mod:`daq.nightly.run`) gathers the
figures and stores the outcome.

A new fit is promoted (``mode="auto"``) only when

* it converged,
* its poses fit the model: the χ² of its whitened residuals is probable under
  the noise model (:func:`fit_verdict`, :mod:`calibrate.gof`); an improbable
  fit is never promoted, not even with ``mode="always"``,
* its parameters are identifiable: its scaled Jacobian's condition number is
  below :attr:`PromotionPolicy.max_condition` and it leaves no parameter
  unidentified that the active calibration had identified,
* its held-out (cross-validated) ΣRMS beats the active calibration's ΣRMS on
  the same poses by :attr:`PromotionPolicy.min_gain_m` (and by
  :attr:`PromotionPolicy.min_gain_rel` of it), and on the poses of each
  recorded plate setup when they come from two or more (:func:`setup_verdict`).
  With no active calibration the baseline is the nominal arm,
* every estimate is plausible: within the station's ``plausible_sigmas``
  tolerances of nominal (:func:`plausibility_verdict`),
* it covers the working volume: its largest predicted tip uncertainty over
  every hole, height and elbow is under the limit, and not more than
  :attr:`PromotionPolicy.max_volume_ratio` times the active calibration's
  unless the active one is shown wrong on the new poses
  (:func:`volume_verdict`).

Otherwise the active calibration is kept.  Every outcome is a
:class:`~daq.store.record.Decision`: a :class:`~daq.store.record.DecisionCode`
a program branches on, and the reason a person reads.  A fit
that did not converge, that still holds an outlier pose, or that does not
cover the working volume is never promoted, not even with ``mode="always"``.

The outlier guard (:func:`find_outliers`) flags poses whose residual is far
beyond the others: more than ``k_sigma`` robust sigmas (1.4826 · MAD of the
residual lengths) above their median *and* more than ``min_residual_m``.
A mis-tagged hole (20 mm pitch) or a forgotten gauge block (40 mm) stands far
out of a calibrated arm's few-millimetre quantisation floor.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from calibrate.names import PARAM_NAMES
from calibrate.readiness import calibration_readiness
from daq.store.record import Decision, DecisionCode, OutlierRecord

__all__ = [
    "PROMOTE_MODES", "REMEDIES", "ActiveEvaluation", "Decision", "DecisionCode", "Outlier", "OutlierGuard",
    "PromotionPolicy", "decide_promotion", "find_outliers", "plausibility_verdict", "verification_blocks",
    "volume_verdict",
]

PromoteMode = Literal["auto", "never", "always"]
PROMOTE_MODES: tuple[str, ...] = ("auto", "never", "always")

MAD_TO_SIGMA = 1.4826
#: fewest poses of a plate setup on which a fit of several setups is compared with its baseline
MIN_SETUP_POSES = 10

REMEDIES: dict[str, str] = {
    "promote_never": "promotion mode 'never'",
    "promote_always": "promotion mode 'always'",
    "polish": "finishing a search method with lm (a polish) makes it converge",
    "outliers": "a robust fit or with the outliers excluded",
}
"""How a reason names what a person can do, in the library's own words.  A
front end passes its own (the CLI: its flags) as ``PromotionPolicy.remedies``,
so the library never names a command-line flag."""


@dataclass(frozen=True)
class PromotionPolicy:
    """How demanding promotion is.

    Attributes
    ----------
    mode : {"auto", "never", "always"}
        ``auto`` judges the fit; ``never`` only stores it; ``always`` makes it
        active whatever its figures (an operator's explicit choice).
    min_gain_m : float
        The new held-out ΣRMS must be at least this much (m) below the
        baseline's ΣRMS.
    min_gain_rel : float
        ... and at least this fraction of the baseline's ΣRMS below it.
    max_condition : float
        Largest acceptable condition number of the scaled Jacobian.
    max_volume_uncertainty_mm : float or None
        Largest acceptable predicted tip uncertainty (mm, 1 sigma) over the
        working volume; None takes the limit the report carries (the
        station's ``calibration.max_volume_uncertainty_mm``).
    max_volume_ratio : float
        A new fit may be at most this many times less certain over the
        volume than the active calibration ...
    active_wrong_ratio : float
        ... unless the active calibration's error on the new poses exceeds
        the new fit's held-out error this many times (the arm changed).
    significance_k : float
        The held-out gain must exceed this many standard errors of the
        paired comparison (each pose's squared held-out error against the
        baseline's on it, :func:`comparison_margin_m`): two fits of equal
        quality do not replace each other on the noise of the poses.
    remedies : mapping of str to str
        How the reasons name a remedy (keys of :data:`REMEDIES`).
    """

    mode: PromoteMode = "auto"
    min_gain_m: float = 0.0
    min_gain_rel: float = 0.0
    max_condition: float = 1e6
    max_volume_uncertainty_mm: float | None = None
    max_volume_ratio: float = 1.5
    active_wrong_ratio: float = 1.5
    significance_k: float = 2.0
    remedies: Mapping[str, str] = field(default_factory=lambda: dict(REMEDIES))

    def __post_init__(self) -> None:
        if self.mode not in PROMOTE_MODES:
            raise ValueError(f"mode must be one of {PROMOTE_MODES}, not {self.mode!r}")


@dataclass(frozen=True)
class ActiveEvaluation:
    """The baseline a new fit must beat, evaluated on the new fit's poses.

    Attributes
    ----------
    label : str
        ``"calibration 7"`` or ``"nominal"``, for messages.
    sum_rms_m : float
        ΣRMS (m) of the baseline's predicted tips on the same poses.
    identified : tuple of bool or None
        Which of the 15 parameters the baseline calibration identified
        (None for the nominal arm: nothing to lose).
    calibration_id : int or None
        The active calibration's id (None for the nominal arm).
    volume_max_mm : float or None
        The active calibration's largest predicted tip uncertainty over the
        working volume (None for the nominal arm or an older record).
    """

    label: str
    sum_rms_m: float
    identified: tuple[bool, ...] | None = None
    calibration_id: int | None = None
    volume_max_mm: float | None = None
    residuals_m: Any = None  # (N, 3) the baseline's residuals on the same poses, for the paired comparison
    plate_setups: tuple[int | None, ...] | None = None  # each pose's plate setup (None: not recorded)


def _get(report: Any, name: str, default: Any = None) -> Any:
    """A field of a CalibrationReport or of its ``to_dict()`` form."""
    if isinstance(report, Mapping):
        return report.get(name, default)
    return getattr(report, name, default)


def report_identified(report: Any) -> tuple[bool, ...] | None:
    """The 15 identified flags of a report (object or dict), or None if absent."""
    ident = _get(report, "identified")
    if ident is None:
        params = _get(report, "parameters")
        if isinstance(params, Mapping) and all(n in params for n in PARAM_NAMES):
            return tuple(bool(params[n].get("identified", False)) for n in PARAM_NAMES)
        return None
    if isinstance(ident, Mapping):
        return tuple(bool(ident.get(n, False)) for n in PARAM_NAMES)
    return tuple(bool(v) for v in ident)


def _mm(value_m: float) -> str:
    return f"{value_m * 1e3:.3f} mm"


def _kept(code: DecisionCode, why: str, active_eval: ActiveEvaluation) -> Decision:
    return Decision(code=code, reason=f"not promoted: {why}; {active_eval.label} kept")


def decide_promotion(
    new_report: Any,
    active_eval: ActiveEvaluation,
    policy: PromotionPolicy | None = None,
    outliers: Sequence[Outlier] = (),
) -> Decision:
    """Decide whether a new calibration becomes the active one.

    Parameters
    ----------
    new_report : CalibrationReport or dict
        The new fit; reads ``converged``, ``condition_number``,
        ``identified``, ``holdout_sum_rms_m`` and ``sum_rms_estimated_m``.
    active_eval : ActiveEvaluation
        The baseline on the same poses: the active calibration, or the
        nominal arm when none is active.
    policy : PromotionPolicy, optional
        Mode and thresholds (default ``PromotionPolicy()``).
    outliers : sequence of Outlier
        Poses the outlier guard flagged and that are still in the fit.  Any
        of them blocks an ``auto`` promotion.

    Returns
    -------
    Decision
        Its ``code`` (a :class:`DecisionCode`) says what was decided; its
        ``reason`` is one sentence a person reads in the journal.
    """
    policy = PromotionPolicy() if policy is None else policy
    mode = policy.mode
    failed = _data_verdict(new_report, active_eval, policy, outliers)
    if failed is not None:
        return failed
    if mode == "never":
        return Decision(code=DecisionCode.NOT_REQUESTED, reason=f"not promoted: {policy.remedies['promote_never']}")
    covered, why_volume = volume_verdict(new_report, active_eval, policy, relative=False)
    plausible, why = plausibility_verdict(new_report)
    if mode == "always":
        if not covered:  # not even on purpose: the arm would measure the volume it does not cover
            return _kept(DecisionCode.VOLUME_NOT_COVERED, why_volume, active_eval)
        return Decision(code=DecisionCode.PROMOTED_ON_REQUEST,
                        reason=f"promoted: {policy.remedies['promote_always']}"
                        + ("" if plausible else f" ({why}; not an improvement)"))
    cond = _get(new_report, "condition_number")
    if cond is not None and (not np.isfinite(cond) or cond > policy.max_condition):
        return _kept(DecisionCode.POORLY_DETERMINED, f"parameters poorly determined (condition number "
                                                     f"{float(cond):.3g} > {policy.max_condition:.3g})", active_eval)
    new_ident = report_identified(new_report)
    if active_eval.identified is not None and new_ident is not None:
        lost = [n for n, was, now in zip(PARAM_NAMES, active_eval.identified, new_ident) if was and not now]
        if lost:
            return _kept(DecisionCode.LOST_IDENTIFIABILITY,
                         f"{', '.join(lost)} no longer identifiable from these poses "
                         f"({active_eval.label} identified them)", active_eval)
    if not covered:
        return _kept(DecisionCode.VOLUME_NOT_COVERED, why_volume, active_eval)
    if not plausible:
        return _kept(DecisionCode.IMPLAUSIBLE, f"{why}, so not an improvement", active_eval)
    covered, why = volume_verdict(new_report, active_eval, policy)
    if not covered:
        return _kept(DecisionCode.VOLUME_LESS_CERTAIN, why, active_eval)
    holdout = _get(new_report, "holdout_sum_rms_m")
    if holdout is None:
        # in-sample error alone cannot show a fit better: with few poses it is
        # smallest exactly when the fit is most over-fitted
        n = _get(new_report, "n_poses")
        why = (calibration_readiness(n, _get(new_report, "n_locations")).reason if n is not None
               else "too few poses for a held-out error")
        return _kept(DecisionCode.NO_HOLDOUT, f"{why}; it cannot be shown better than {active_eval.label}; "
                                              f"capture more poses, or {policy.remedies['promote_always']}",
                     active_eval)
    return _held_out_decision(new_report, float(holdout), active_eval, policy)


def _held_out_decision(new_report: Any, new_err: float, active_eval: ActiveEvaluation,
                       policy: PromotionPolicy) -> Decision:
    """Promoted when the held-out ΣRMS beats the baseline's on the same poses by the margin, and on
    the poses of every plate setup (:func:`setup_verdict`); kept otherwise."""
    base_err = float(active_eval.sum_rms_m)
    margin = comparison_margin_m(new_report, active_eval, policy.significance_k)
    needed = max(policy.min_gain_m, policy.min_gain_rel * base_err, margin)
    if not np.isfinite(new_err) or new_err >= base_err - needed:
        within = (f" by more than the comparison's uncertainty ({policy.significance_k:g} standard errors: "
                  f"{_mm(margin)})" if margin > 0 and new_err < base_err else "")
        return _kept(DecisionCode.NOT_BETTER, f"held-out ΣRMS {_mm(new_err)} is not better than "
                                              f"{active_eval.label}'s {_mm(base_err)} on the same poses{within}",
                     active_eval)
    worse_setup = setup_verdict(new_report, active_eval)
    if worse_setup is not None:
        return _kept(DecisionCode.NOT_BETTER, worse_setup, active_eval)
    return Decision(code=DecisionCode.PROMOTED,
                    reason=f"promoted: held-out ΣRMS {_mm(new_err)} beats {active_eval.label}'s "
                           f"{_mm(base_err)} on the same poses")


def carried_setups(report: Any) -> set[int]:
    """The plate setups whose placement the fit carried (:mod:`calibrate.setups`)."""
    if isinstance(report, Mapping):
        return {int(p["setup"]) for p in report.get("plate_setups") or ()}
    return {int(p.setup) for p in getattr(report, "placements", ())}


def setup_verdict(new_report: Any, active_eval: ActiveEvaluation) -> str | None:
    """Why a fit of poses from more than one plate setup is not better on one setup's, or None.

    A setup whose placement the fit does not carry (:mod:`calibrate.setups`): when the plate was
    re-clamped, the arm's base parameters absorb part of the move and the fit is a compromise between the setups, better on
    the set as a whole than a calibration fitted on the old setup and worse on that setup's poses
    (where the old plate, and the arm, still are).  So when the poses come from two or more
    recorded setups, the held-out ΣRMS must also beat the baseline's on the poses of each setup
    that has at least :data:`MIN_SETUP_POSES` of them (docs/calibration.md, "the errors a real
    arm has", has the figure).  A fit that carries a setup's placement never replaces a
    calibration in service by itself: the placement takes up part of the arm's error on that
    setup's poses, which no comparison on them can see (on re-clamped sets 5 of the 8 it would
    have promoted were worse on fresh poses, docs/calibration.md); a person decides.
    """
    setups, held, base = active_eval.plate_setups, _get(new_report, "holdout_residuals_m"), active_eval.residuals_m
    if setups is None or held is None or base is None:
        return None
    h, b = np.asarray(held, float).reshape(-1, 3), np.asarray(base, float).reshape(-1, 3)
    keys = np.array([-1 if s is None else int(s) for s in setups])
    recorded = sorted({int(k) for k in keys if k >= 1})
    if h.shape != b.shape or len(keys) != len(h) or len(recorded) < 2:
        return None
    placed = sorted(carried_setups(new_report))
    if placed and active_eval.calibration_id is not None:
        return (f"its poses come from {len(recorded)} plate setups and it carries the placement of plate setup "
                f"{', '.join(str(c) for c in placed)}: a placement takes up part of the arm's own error on its "
                f"setup's poses, so no comparison on these poses shows it better than {active_eval.label} over the "
                "volume; kept (a person may put it in service: armcal activate)")
    for setup in recorded:
        rows = keys == setup
        if rows.sum() < MIN_SETUP_POSES:
            continue
        new_s, base_s = (float(np.sqrt(np.mean(np.sum(x[rows] ** 2, axis=1)))) for x in (h, b))
        if new_s >= base_s:
            carried = carried_setups(new_report)
            why = ("each against the holes where its own placement of that setup puts them" if setup in carried
                   else f"setup {setup} is the reference the fit's placements of the others are measured from"
                   if carried and setup == recorded[0]
                   else "the fit does not carry that setup's placement: a re-clamp it absorbed")
            return (f"its poses come from {len(recorded)} plate setups and on the {int(rows.sum())} of plate "
                    f"setup {setup} its held-out ΣRMS {_mm(new_s)} is not better than {active_eval.label}'s "
                    f"{_mm(base_s)} ({why})")
    return None


def _data_verdict(new_report: Any, active_eval: ActiveEvaluation, policy: PromotionPolicy,
                  outliers: Sequence[Outlier]) -> Decision | None:
    """The checks of the data, in their order, whatever the mode: convergence, then the χ² and
    the session checks, then the outlier poses (a session, setup or probe change that is off
    shows as many outlier poses: it is named as what it is, never as one pose), then the χ²'s
    other causes (before identifiability: the covariance an excess widens would mask them).
    ``mode="never"`` only reports what fails; None when nothing does."""
    never = policy.mode == "never"
    fits, why_fit = fit_verdict(new_report)
    if never:  # not asked to promote, but a person must know when the poses contradict the model
        return None if fits else Decision(code=DecisionCode.IMPROBABLE_FIT,
                                          reason=f"not promoted ({policy.remedies['promote_never']}); {why_fit}")
    if _get(new_report, "converged", True) is False:
        its = _get(new_report, "iterations")
        detail = f"its convergence test failed after {its} iterations" if its is not None else "its convergence test failed"
        method = _get(new_report, "method")
        hint = (f"; {policy.remedies['polish']}" if method not in (None, "lm") else "")
        return _kept(DecisionCode.NOT_CONVERGED, f"the fit did not converge ({detail}){hint}", active_eval)
    if not fits and whole_set_cause(new_report):
        return _kept(DecisionCode.IMPROBABLE_FIT, why_fit, active_eval)
    if outliers:
        names = ", ".join(o.describe() for o in outliers)
        also = f" (and {why_fit})" if not fits else ""
        return _kept(DecisionCode.OUTLIERS, f"outlier pose(s) {names}; re-tag or exclude them, or run with "
                                            f"{policy.remedies['outliers']}{also}", active_eval)
    if not fits:
        return _kept(DecisionCode.IMPROBABLE_FIT, why_fit, active_eval)
    return None


def comparison_margin_m(new_report: Any, active_eval: ActiveEvaluation, k: float) -> float:
    """How much (m of ΣRMS) a held-out error must beat the baseline's by to be shown better.

    ΣRMS² is the mean squared error per pose, so the comparison is paired:
    ``d_i = |held-out residual_i|² - |baseline residual_i|²`` on the same
    poses, with standard error ``sd(d) / sqrt(L)`` (``L`` distinct locations:
    copies are not independent).  The new fit is better when ``mean(d) + k se
    < 0``, i.e. its ΣRMS below ``sqrt(base² - k se)``; the margin is the
    difference.  0 when either side's residuals are not known.
    """
    held = _get(new_report, "holdout_residuals_m")
    base = active_eval.residuals_m
    if held is None or base is None:
        return 0.0
    h, b = np.asarray(held, float).reshape(-1, 3), np.asarray(base, float).reshape(-1, 3)
    if h.shape != b.shape or len(h) < 2:
        return 0.0
    d = np.sum(h * h, axis=1) - np.sum(b * b, axis=1)
    n = _get(new_report, "n_locations") or len(d)
    se = float(np.std(d, ddof=1)) / np.sqrt(max(int(n), 1))
    base2 = float(active_eval.sum_rms_m) ** 2
    return float(np.sqrt(base2) - np.sqrt(max(base2 - k * se, 0.0)))


def volume_limit_mm(new_report: Any, policy: PromotionPolicy) -> float | None:
    """The volume limit that applies: the policy's, else the one the report carries."""
    if policy.max_volume_uncertainty_mm is not None:
        return float(policy.max_volume_uncertainty_mm)
    limit = _get(new_report, "volume_limit_mm")
    return None if limit is None else float(limit)


def volume_verdict(new_report: Any, active_eval: ActiveEvaluation,
                   policy: PromotionPolicy | None = None, relative: bool = True) -> tuple[bool, str]:
    """Whether a new fit covers the working volume well enough to be promoted.

    ``(True, "")`` when its largest predicted tip uncertainty over the
    volume is under the limit and (with an active calibration that carries
    the figure) at most :attr:`PromotionPolicy.max_volume_ratio` times the
    active one's, or the active calibration is shown wrong on the new poses.
    Otherwise ``(False, reason)`` with the heights and elbows to capture.
    A report without the figure (made before it existed) passes.
    ``relative=False`` applies the absolute limit only.
    """
    policy = PromotionPolicy() if policy is None else policy
    volume = _get(new_report, "volume_uncertainty_mm")
    if not volume or volume.get("max") is None:
        return True, ""
    vmax = float(volume["max"])
    advice = _get(new_report, "coverage_advice") or "take poses at every plate height with both elbows"
    limit = volume_limit_mm(new_report, policy)
    if limit is not None and not vmax <= limit:
        return False, (f"the poses do not cover the working volume: predicted tip uncertainty up to "
                       f"{vmax:.2f} mm (limit {limit:g} mm); {advice}")
    act = active_eval.volume_max_mm
    if relative and act is not None and vmax > policy.max_volume_ratio * act:
        holdout = _get(new_report, "holdout_sum_rms_m")
        if holdout is not None and active_eval.sum_rms_m > policy.active_wrong_ratio * float(holdout):
            return True, ""  # the active calibration no longer fits the arm: certainty is not enough
        more = _get(new_report, "coverage_advice") or "take more poses spread over every height with both elbows"
        return False, (f"predicted tip uncertainty over the working volume up to {vmax:.2f} mm, more than "
                       f"{policy.max_volume_ratio:g}x {active_eval.label}'s {act:.2f} mm; {more}")
    return True, ""


def fit_verdict(new_report: Any) -> tuple[bool, str]:
    """``(False, advice)`` when the fit's χ² is improbable under its noise model, or a targeted
    test finds an error the model lacks (:mod:`calibrate.gof`, :mod:`calibrate.systematic`): the
    advice names the session, height, elbow, setup, probe change or encoder that carries it and
    what it likely is; ``(True, "")`` otherwise (and for a report made before the figure existed)."""
    gof = _get(new_report, "goodness_of_fit")
    if not gof or not (gof.get("improbable") or gof.get("systematic")):
        return True, ""
    cause = gof.get("cause") or "unknown"
    advice = str(gof.get("advice") or "the poses do not fit the model (χ² improbable)")
    return False, f"cause {cause}: {advice}"


def whole_set_cause(new_report: Any) -> bool:
    """The fit fails for a cause that names a session, a setup or the whole set
    (:data:`calibrate.gof.WHOLE_SET_CAUSES`): that is the decision, before any pose outlier."""
    from calibrate.gof import WHOLE_SET_CAUSES

    gof = _get(new_report, "goodness_of_fit")
    return bool(gof and (gof.get("improbable") or gof.get("systematic")) and gof.get("cause") in WHOLE_SET_CAUSES)


def plausibility_verdict(new_report: Any) -> tuple[bool, str]:
    """``(False, "implausible estimates: alpha1")`` when an estimate lies more
    than the station's ``plausible_sigmas`` tolerances from nominal."""
    names = list(_get(new_report, "implausible") or ())
    if not names:
        return True, ""
    return False, f"implausible estimates ({', '.join(names)} far outside their tolerances from nominal)"


# ------------------------------------------------------------- outlier guard


@dataclass(frozen=True)
class Outlier:
    """A pose whose residual stands far out of the others."""

    pose_id: int | None
    hole: str | None
    height_mm: float | None
    elbow: str | None
    residual_m: float
    robust_sigma_m: float

    def describe(self) -> str:
        """``"pose 12 (C7 @ 40 mm, up): 18.3 mm"``."""
        where = []
        if self.hole:
            where.append(self.hole + (f" @ {self.height_mm:g} mm" if self.height_mm is not None else ""))
        if self.elbow:
            where.append(self.elbow)
        tag = f" ({', '.join(where)})" if where else ""
        ident = f"pose {self.pose_id}" if self.pose_id is not None else "a pose"
        return f"{ident}{tag}: {self.residual_m * 1e3:.1f} mm"

    def record(self) -> OutlierRecord:
        """The outlier as stored with the calibration."""
        return OutlierRecord(pose_id=self.pose_id, hole=self.hole, height_mm=self.height_mm, elbow=self.elbow,
                             residual_m=self.residual_m, robust_sigma_m=self.robust_sigma_m)


@dataclass(frozen=True)
class OutlierGuard:
    """Which poses :func:`find_outliers` flags, and whether the nightly job excludes them.

    Attributes
    ----------
    k_sigma : float
        How many robust sigmas above the median a residual length must be.
    min_residual_m : float
        ... and how long it must be at least (m).
    exclude : bool
        Exclude the flagged poses (soft delete, with the reason) and refit without them.
    leave_out_share : float
        Without ``exclude``, flagged poses that are at most this share of the poses
        are left out of the fit (not excluded: the database is untouched, the
        journal names them) and do not block promotion; more block it.  One bad
        pose moves a fit by several standard uncertainties at any size (17 at
        1,000 poses, 2 at 100,000: ``benchmarks/README.md``, ``bench_nightly.py``),
        so it is never left in; 1 in 1,000 is an operator's slip, a share above it
        a pattern (a mis-tagged session is a third of its poses) a person must see.
    """

    k_sigma: float = 5.0
    min_residual_m: float = 5e-3
    exclude: bool = False
    leave_out_share: float = 1e-3

    def leaves_out(self, n_flagged: int, n_poses: int) -> bool:
        """Whether ``n_flagged`` flagged poses among ``n_poses`` are few enough to leave out of the fit."""
        return 0 < n_flagged <= self.leave_out_share * n_poses


def robust_sigma_m(lengths_m: np.ndarray) -> float:
    """1.4826 · median absolute deviation of residual lengths (m)."""
    lengths = np.asarray(lengths_m, dtype=float)
    if lengths.size == 0:
        return 0.0
    return float(MAD_TO_SIGMA * np.median(np.abs(lengths - np.median(lengths))))


def find_outliers(
    residuals_m: np.ndarray,
    pose_ids: Sequence[int | None] | None = None,
    holes: Sequence[str | None] | None = None,
    heights_mm: Sequence[float | None] | None = None,
    elbows: Sequence[str | None] | None = None,
    k_sigma: float = 5.0,
    min_residual_m: float = 5e-3,
) -> list[Outlier]:
    """Poses whose residual is far beyond the others (likely mis-tagged).

    Parameters
    ----------
    residuals_m : ndarray, shape (N, 3)
        Per-pose residual (predicted minus known tip, m) of a fit.
    pose_ids, holes, heights_mm, elbows : sequences of length N, optional
        Names for the message.
    k_sigma : float
        How many robust sigmas above the median a residual length must be.
    min_residual_m : float
        ... and how long it must be at least (m), so that a very tight fit
        does not flag ordinary quantisation error.

    Returns
    -------
    list of Outlier
        Largest residual first; empty when fewer than 4 poses.
    """
    res = np.asarray(residuals_m, dtype=float).reshape(-1, 3)
    n = res.shape[0]
    if n < 4:
        return []
    lengths = np.linalg.norm(res, axis=1)
    med = float(np.median(lengths))
    sigma = robust_sigma_m(lengths)
    limit = max(med + k_sigma * sigma, min_residual_m)
    none = [None] * n
    ids, hs, zs, es = (none if col is None else col for col in (pose_ids, holes, heights_mm, elbows))
    flagged = np.flatnonzero(lengths > limit)
    return [Outlier(ids[k], hs[k], zs[k], es[k], float(lengths[k]), sigma)
            for k in flagged[np.argsort(-lengths[flagged], kind="stable")].tolist()]


def parameter_shift_sigma(with_m: np.ndarray, without_m: np.ndarray, covariance: np.ndarray,
                          fitted: np.ndarray) -> float:
    """How far two fits' parameters are apart, in the first one's standard uncertainties.

    ``sqrt(d^T C^+ d)`` over the fitted parameters, with ``d`` the difference of the
    15 values (deg and m) and ``C`` the covariance (15 x 15, deg and m) of the fit
    ``with_m``: the Mahalanobis length of the shift (Cook's distance without its
    ``1/k``).  A shift of 0.1 moves every prediction by at most a tenth of its
    standard uncertainty.  How far flagged poses had moved a fit, and how far a
    sample's fit is from the fit of every pose.
    """
    idx = np.flatnonzero(np.asarray(fitted, dtype=bool))
    if not len(idx):
        return 0.0
    d = (np.asarray(with_m, float) - np.asarray(without_m, float))[idx]
    c = np.asarray(covariance, float)[np.ix_(idx, idx)]
    scale = np.sqrt(np.clip(np.diag(c), 1e-300, None))  # in units of each standard error, then correlated
    z = d / scale
    return float(np.sqrt(max(z @ np.linalg.pinv(c / np.outer(scale, scale)) @ z, 0.0)))


# ------------------------------------------------------------ verification


def verification_blocks(candidate: Any, baseline: Any, baseline_label: str, k: float = 2.0) -> Decision | None:
    """Why a candidate must not replace the baseline on the verification points, or None.

    Parameters
    ----------
    candidate, baseline : calibrate.verification.VerificationResult
        Both models measured on the same verification points.
    baseline_label : str
        ``"active calibration 7"`` or ``"nominal"``, for the sentence.
    k : float
        Coverage factor: worse means worse by more than k times the two
        figures' combined standard uncertainty (from each model's covariance).

    Returns
    -------
    Decision or None
        ``worse_on_verification`` with the journal sentence when its E max or
        L max is worse beyond the uncertainty; None when it is not.
    """
    from calibrate.verification import worse_beyond_uncertainty

    worse = worse_beyond_uncertainty(candidate, baseline, k=k)
    if not worse:
        return None
    return Decision(code=DecisionCode.WORSE_ON_VERIFICATION,
                    reason=f"not promoted: worse than {baseline_label} on the verification points "
                           f"({'; '.join(worse)}); {baseline_label} kept")
