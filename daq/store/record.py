"""A stored calibration's record: one versioned pydantic model, and the decision codes.

:class:`CalibrationRecord` is what the ``report_json`` column of a
calibration holds: the fit (:class:`FitRecord`, ``CalibrationReport.to_dict()``
typed), what the nightly run adds (best cost per iteration, outlier poses,
the baseline it was judged against), the verification of the candidate and
the baseline, and the promotion :class:`Decision`.  It is written with
``model_dump_json`` and read with ``model_validate_json``; non-finite numbers
are stored as null.

Versions (``record_version``)::

    1   (no record_version key) the fit's fields and the nightly run's at the
        top level, side by side; the decision only in the row's
        promoted_reason column
    2   fit / nightly fields / verification / decision, each under its key

A version-1 row loads as a version-2 record (:meth:`CalibrationRecord.upgrade`);
nothing is rewritten on disk.

Decisions are codes with words: :class:`DecisionCode` says what was decided
(a program branches on it), :attr:`Decision.reason` says it to a person.

Pure: pydantic only, numpy when a covariance is read as a matrix (the
promotion rules, which are pure too, use the codes).
"""

from __future__ import annotations

from enum import StrEnum
from typing import TYPE_CHECKING, Any

from pydantic import BaseModel, ConfigDict, Field, model_validator

from calibrate.names import PARAM_NAMES

if TYPE_CHECKING:
    import numpy as np

    from calibrate.encoder_model import EncoderTerms
    from calibrate.encoder_select import BoundModel

__all__ = [
    "RECORD_VERSION", "BaselineRecord", "CalibrationRecord", "Decision", "DecisionCode", "FitRecord",
    "OutlierRecord", "ParameterRecord", "VerificationPair", "VerificationSummary",
]

RECORD_VERSION = 2


class DecisionCode(StrEnum):
    """What the promotion of a calibration decided (stored, and printed by ``--json``)."""

    PROMOTED = "promoted"
    """Its held-out error beats the baseline's on the same poses."""
    PROMOTED_ON_REQUEST = "promoted_on_request"
    """Promotion mode ``always``: made active whatever its figures."""
    NOT_REQUESTED = "not_requested"
    """Promotion mode ``never``: stored only."""
    NOT_CONVERGED = "not_converged"
    OUTLIERS = "outliers"
    """Outlier poses are still in the fit."""
    POORLY_DETERMINED = "poorly_determined"
    """The scaled Jacobian's condition number is over the limit."""
    LOST_IDENTIFIABILITY = "lost_identifiability"
    """It leaves a parameter unidentified that the active calibration had identified."""
    VOLUME_NOT_COVERED = "volume_not_covered"
    """Its predicted tip uncertainty over the working volume is over the limit: a person must take more poses."""
    VOLUME_LESS_CERTAIN = "volume_less_certain"
    """Far less certain over the working volume than the active calibration."""
    IMPLAUSIBLE = "implausible"
    """An estimate lies far outside its tolerance from nominal."""
    NO_HOLDOUT = "no_holdout"
    """Too few poses for a held-out error: it cannot be shown better."""
    NOT_BETTER = "not_better"
    """Its held-out error does not beat the baseline's."""
    WORSE_ON_VERIFICATION = "worse_on_verification"
    """Worse than the baseline on the verification points beyond their uncertainty."""
    IMPROBABLE_FIT = "improbable_fit"
    """The poses do not fit the model: the χ² of its whitened residuals is improbable."""
    AWAITING_RELEASE = "awaiting_release"
    """Promotion mode ``release``: stored and verified, in service only once a person releases it."""
    UNRECORDED = "unrecorded"
    """A record from before decisions had codes: only the reason is known."""


PROMOTING = frozenset({DecisionCode.PROMOTED, DecisionCode.PROMOTED_ON_REQUEST})
NEEDS_A_PERSON = frozenset({DecisionCode.NOT_CONVERGED, DecisionCode.OUTLIERS, DecisionCode.VOLUME_NOT_COVERED,
                            DecisionCode.IMPROBABLE_FIT})
"""Decisions a scheduler reports as failures (exit 3): someone must act (more or re-tagged poses, a polish)."""


class _Record(BaseModel):
    # records written by an older armcal may carry keys since retired: ignored on reading
    model_config = ConfigDict(frozen=True, extra="ignore", ser_json_inf_nan="null")


class Decision(_Record):
    """A promotion decision: a code a program branches on, the words a person reads."""

    code: DecisionCode
    reason: str

    @property
    def promoted(self) -> bool:
        """The calibration became the active one."""
        return self.code in PROMOTING

    @property
    def needs_a_person(self) -> bool:
        """The run failed in a way someone must act on (see :data:`NEEDS_A_PERSON`)."""
        return self.code in NEEDS_A_PERSON


class ParameterRecord(_Record):
    """One of the 15 parameters as fitted (deg or m, as ``unit`` says)."""

    value: float | None = None
    nominal: float | None = None
    std: float | None = None
    unit: str | None = None
    identified: bool = False
    free: bool | None = None  # older records: the identified flag stands for it
    fitted: bool | None = None
    data_fraction: float | None = None
    tolerance: float | None = None


class VolumeFigures(_Record):
    """Predicted tip uncertainty (mm, 1 sigma) over the working volume."""

    max: float | None = None
    mean: float | None = None
    max_k2: float | None = None  # 95 % bound of the worst tip error over the volume (mm)


class PlacementRecord(_Record):
    """A plate setup's placement the fit carried (:class:`calibrate.setups.Placement`): mm and deg
    against the reference setup, with their standard errors."""

    setup: int
    reference: int
    n_poses: int = 0
    x_mm: float | None = None
    y_mm: float | None = None
    z_mm: float | None = None
    rotation_deg: float | None = None
    x_mm_std: float | None = None
    y_mm_std: float | None = None
    z_mm_std: float | None = None
    rotation_deg_std: float | None = None


class EncoderTermsRecord(_Record):
    """The encoder terms a fit carried (:class:`calibrate.encoder_model.EncoderTerms`, as stored)."""

    terms: tuple[tuple[int, int], ...] = ()
    coefficients_deg: tuple[float, ...] = ()
    covariance_deg2: tuple[tuple[float, ...], ...] = ()
    cross_covariance: tuple[tuple[float, ...], ...] = ()
    signs: tuple[int, int, int] = (1, 1, 1)
    amplitude_phase_deg: tuple[tuple[float, float], ...] = ()


class BoundModelRecord(_Record):
    """The fit's error with the harmonics its poses cannot hold allowed for
    (:class:`calibrate.encoder_select.BoundModel`, as stored)."""

    covariance: tuple[tuple[float, ...], ...] = ()
    encoder_terms: EncoderTermsRecord = Field(default_factory=EncoderTermsRecord)


class FitRecord(_Record):
    """The fit: :meth:`calibrate.report.CalibrationReport.to_dict`, typed."""

    method: str = ""
    params: str = "full"
    n_poses: int = 0
    rms_nominal_m: tuple[float | None, ...] = ()
    rms_estimated_m: tuple[float | None, ...] = ()
    sum_rms_nominal_m: float | None = None
    sum_rms_estimated_m: float | None = None
    improvement_pct: tuple[float | None, ...] = ()
    sum_improvement_pct: float | None = None
    max_error_nominal_m: float | None = None
    max_error_estimated_m: float | None = None
    holdout_sum_rms_m: float | None = None
    holdout_note: str = ""
    iterations: int = 0
    evaluations: int = 0
    elapsed_s: float | None = None
    final_cost: float | None = None
    final_cost_unit: str = "mm^2"  # the paper's Eq. 3, and every record made before the weighted fit
    converged: bool | None = None
    optimality_gap: float | None = None
    weighting: str = "none"
    prior: str = "none"
    loss: str = "linear"
    volume_uncertainty_mm: VolumeFigures | None = None
    volume_where: str = ""
    volume_limit_mm: float | None = None
    covers_volume: bool | None = None
    coverage: dict[str, Any] | None = None
    coverage_advice: str = ""
    implausible: tuple[str, ...] = ()
    plausible: bool | None = None
    on_bound: tuple[str, ...] = ()
    condition_number: float | None = None
    identified_combinations: tuple[str, ...] = ()
    notes: tuple[str, ...] = ()
    n_locations: int | None = None  # distinct (location, elbow) of the poses; repeats count once
    goodness_of_fit: dict[str, Any] | None = None  # calibrate.gof.GoodnessOfFit.to_dict()
    noise: dict[str, Any] | None = None  # calibrate.fit.NoiseEstimate.to_dict()
    plate_setups: tuple[PlacementRecord, ...] = ()  # the extra plate setups' placements, fitted beside the arm
    parameters: dict[str, ParameterRecord] = Field(default_factory=dict)
    covariance: tuple[tuple[float | None, ...], ...] | None = None
    encoder_terms: EncoderTermsRecord | None = None  # None: the encoders read exactly (no term carried)
    encoder_selection: dict[str, Any] | None = None  # calibrate.encoder_select.Selection.to_dict()
    bound_model: BoundModelRecord | None = None  # None: no harmonic unheld (or a record made before)

    @property
    def encoder(self) -> EncoderTerms | None:
        """The encoder terms to measure with (:class:`calibrate.encoder_model.EncoderTerms`), or None."""
        if self.encoder_terms is None or not self.encoder_terms.terms:
            return None
        from calibrate.encoder_model import EncoderTerms

        return EncoderTerms.from_dict(self.encoder_terms.model_dump())

    @property
    def bound(self) -> BoundModel | None:
        """What the k = 2 bound sampled and a verification's prediction over the volume carries: the
        covariance widened by the harmonics the poses could not hold, with them at 0
        (:class:`calibrate.encoder_select.BoundModel`); None when none was unheld."""
        if self.bound_model is None:
            return None
        from calibrate.encoder_select import BoundModel

        return BoundModel.from_dict(self.bound_model.model_dump())

    # -- the 15 parameters as columns (PARAM_NAMES order)

    @property
    def complete(self) -> bool:
        """Every one of the 15 parameters is recorded."""
        return all(n in self.parameters for n in PARAM_NAMES)

    def _column(self, key: str, default: Any) -> tuple[Any, ...] | None:
        if not self.complete:
            return None
        values = (getattr(self.parameters[n], key) for n in PARAM_NAMES)
        return tuple(default if v is None else v for v in values)

    @property
    def nominal(self) -> tuple[float, ...] | None:
        """The 15 nominal values the fit started from (deg and m), or None when not recorded."""
        col = self._column("nominal", float("nan"))
        return None if col is None else tuple(float(v) for v in col)

    @property
    def std(self) -> tuple[float, ...]:
        """The 15 standard uncertainties (deg and m); NaN where not identified or not recorded."""
        col = self._column("std", float("nan"))
        return (float("nan"),) * len(PARAM_NAMES) if col is None else tuple(float(v) for v in col)

    @property
    def identified(self) -> tuple[bool, ...] | None:
        """Which of the 15 parameters the fit identified, or None when not recorded."""
        col = self._column("identified", False)
        return None if col is None else tuple(bool(v) for v in col)

    @property
    def free(self) -> tuple[bool, ...] | None:
        """Which of the 15 parameters were free in the fit (older records: the identified ones)."""
        if not self.complete:
            return None
        return tuple(p.identified if p.free is None else p.free for p in (self.parameters[n] for n in PARAM_NAMES))

    @property
    def covariance_matrix(self) -> np.ndarray | None:
        """The 15x15 parameter covariance (deg and m), or None when absent or not finite."""
        if not self.covariance:
            return None
        import numpy as np

        arr = np.asarray([[np.nan if v is None else v for v in row] for row in self.covariance], dtype=float)
        return arr if arr.shape == (len(PARAM_NAMES),) * 2 and np.all(np.isfinite(arr)) else None

    @property
    def volume_max_mm(self) -> float | None:
        """The largest predicted tip uncertainty over the working volume (mm), or None."""
        return None if self.volume_uncertainty_mm is None else self.volume_uncertainty_mm.max

    def report(self):
        """The fit as a :class:`~calibrate.report.CalibrationReport` (residuals and history
        come back empty), or None for a record without its 15 parameters."""
        from calibrate.report import CalibrationReport

        if not self.complete or not self.method:
            return None
        try:
            return CalibrationReport.from_dict(self.model_dump(mode="json", exclude_defaults=True, exclude_none=True))
        except (KeyError, TypeError, ValueError):
            return None


class OutlierRecord(_Record):
    """A pose the outlier guard flagged (:class:`daq.nightly.promotion.Outlier`)."""

    pose_id: int | None = None
    hole: str | None = None
    height_mm: float | None = None
    elbow: str | None = None
    residual_m: float | None = None
    robust_sigma_m: float | None = None


class BaselineRecord(_Record):
    """What the calibration was judged against, on the same poses."""

    label: str
    sum_rms_m: float | None = None
    calibration_id: int | None = None  # None: the nominal arm


class VerificationSummary(_Record):
    """One model's figures on the verification points (``VerificationResult.to_dict()``'s
    summary; the whole result is in the verifications table)."""

    model: str | None = None
    n_points: int = 0
    length: dict[str, Any] = Field(default_factory=dict)  # n_pairs, e_max_mm, e_rms_mm, u_e_max_mm, worst
    articulation: dict[str, Any] = Field(default_factory=dict)  # n_locations, l_max_mm, u_l_max_mm, worst, ...
    passed: bool = False

    @property
    def e_max_mm(self) -> float | None:
        return self.length.get("e_max_mm")

    @property
    def l_max_mm(self) -> float | None:
        return self.articulation.get("l_max_mm")


class ProbeRecord(_Record):
    """The probe the calibration was fitted with."""

    id: str | None = None
    length_m: float | None = None
    other_probe_poses_left_out: int = 0


class VerificationPair(_Record):
    """The candidate and the baseline on the same verification points."""

    candidate: VerificationSummary
    baseline: VerificationSummary


_NIGHTLY_KEYS = ("history", "outliers", "excluded_outliers", "baseline", "verification", "probe", "recommended",
                 "awaiting_release")


class CalibrationRecord(_Record):
    """A stored calibration's record (see the module docstring).

    Attributes
    ----------
    record_version : int
        :data:`RECORD_VERSION` for a record written now.
    fit : FitRecord
        The fit.
    history : tuple of float
        Best cost per iteration of the fit, in ``fit.final_cost_unit``.
    outliers, excluded_outliers : tuple of OutlierRecord
        Poses the outlier guard flagged in the final fit, and those excluded
        (soft delete) before it.
    baseline : BaselineRecord or None
        What it was judged against (None: a record from before that was kept).
    verification : VerificationPair or None
        Both models on the verification points (None: none stored, or skipped).
    verification_skipped : str or None
        Why the verification points could not be measured.
    decision : Decision or None
        The promotion decision (None only for a record stored outside the nightly job).
    recommended : bool or None
        With the ``release`` mode: whether the promotion rules recommend it (None otherwise).
    probe : ProbeRecord or None
        The probe in use, and how many poses of other probes the fit left out.
    left_out_outliers : tuple of OutlierRecord
        Poses the guard flagged and the fit left out, too few to block promotion
        (at most 1 in 1,000 of the poses); not excluded in the database.
    outlier_shift_sigma : float or None
        How far the poses left out had moved the fit: the parameters' shift, in the
        fit's standard uncertainties (0 when none of them was in its sample; None
        when none was left out).
    """

    record_version: int = RECORD_VERSION
    fit: FitRecord = Field(default_factory=FitRecord)
    history: tuple[float | None, ...] = ()
    outliers: tuple[OutlierRecord, ...] = ()
    excluded_outliers: tuple[OutlierRecord, ...] = ()
    baseline: BaselineRecord | None = None
    verification: VerificationPair | None = None
    verification_skipped: str | None = None
    decision: Decision | None = None
    recommended: bool | None = None
    probe: ProbeRecord | None = None
    left_out_outliers: tuple[OutlierRecord, ...] = ()
    outlier_shift_sigma: float | None = None

    @model_validator(mode="before")
    @classmethod
    def upgrade(cls, data: Any) -> Any:
        """A version-1 record (no ``record_version``: the fit's fields at the top level) as version 2."""
        if not isinstance(data, dict) or "record_version" in data or "fit" in data:
            return data  # version 2 (or built in code): a version-1 record has neither key
        fit = {k: v for k, v in data.items() if k not in _NIGHTLY_KEYS}
        if "loss" in data and data["loss"] is not None:
            fit["loss"] = data["loss"]
        out = {k: data[k] for k in _NIGHTLY_KEYS if data.get(k) is not None and k != "awaiting_release"}
        if isinstance(out.get("verification"), dict) and "candidate" not in out["verification"]:
            out.pop("verification")
        return {"record_version": 1, "fit": fit, **out}

    @property
    def finite_history(self) -> tuple[float, ...]:
        """The best cost per iteration, without the values JSON could not hold."""
        return tuple(float(v) for v in self.history if v is not None)
