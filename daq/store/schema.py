"""The database's rows as pydantic models: what :class:`daq.store.storage.Store` takes and returns.

The tables themselves are made by the migrations (:mod:`daq.store.migrations`);
this module needs no sqlite, so that a client of the daemon reads a stored pose
without loading the store.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from calibrate.names import PARAM_NAMES
from daq.store.record import CalibrationRecord

# --------------------------------------------------------------------- rows


class _Row(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class PoseRecord(_Row):
    """What a capture or an import writes: one tagged pose.

    ``x_m, y_m, z_m`` are the known tip position (the plate hole's centre, or
    given directly); ``count1..3`` the encoder counts; ``word1..3`` the raw
    16-bit encoder words (None for imports); ``angle*_deg`` the joint angles
    with the station's nominal encoder zeros.
    """

    session_id: int | None = None
    hole: str | None = None
    height_mm: float | None = None
    x_m: float
    y_m: float
    z_m: float
    elbow: Literal["up", "down"] | None = None
    count1: int = Field(ge=0)
    count2: int = Field(ge=0)
    count3: int = Field(ge=0)
    word1: int | None = Field(None, ge=0, le=0xFFFF)
    word2: int | None = Field(None, ge=0, le=0xFFFF)
    word3: int | None = Field(None, ge=0, le=0xFFFF)
    angle1_deg: float | None = None
    angle2_deg: float | None = None
    angle3_deg: float | None = None
    status: str | None = None
    t_us: int | None = None
    host_utc: str | None = None
    host_monotonic_s: float | None = None
    window_n: int | None = Field(None, ge=0)
    window_spread_counts: int | None = Field(None, ge=0)
    spread1_counts: int | None = Field(None, ge=0)  # per joint: max - min of the counts while the arm settled
    spread2_counts: int | None = Field(None, ge=0)
    spread3_counts: int | None = Field(None, ge=0)
    sd1_counts: float | None = Field(None, ge=0)  # per joint: standard deviation of those counts
    sd2_counts: float | None = Field(None, ge=0)
    sd3_counts: float | None = Field(None, ge=0)
    forced: bool = False
    note: str | None = None
    purpose: Literal["calibration", "verification"] = "calibration"
    # a seating in one end of a calibrated bar (a verification pose; x, y, z: where its position puts that end)
    artefact: str | None = None
    artefact_position: str | None = None
    artefact_end: Literal["A", "B"] | None = None

    @model_validator(mode="after")
    def _a_seating_is_whole(self) -> PoseRecord:
        given = (self.artefact, self.artefact_position, self.artefact_end)
        if any(v is not None for v in given):
            if any(v is None for v in given):
                raise ValueError("a bar seating needs its artefact, position and end")
            if self.purpose != "verification":
                raise ValueError("a bar seating is a verification pose")
        return self

    @property
    def counts(self) -> tuple[int, int, int]:
        return (self.count1, self.count2, self.count3)

    @property
    def position_m(self) -> tuple[float, float, float]:
        return (self.x_m, self.y_m, self.z_m)


class StoredPose(PoseRecord):
    """A pose as stored: the record plus its id and bookkeeping."""

    id: int
    created_utc: str
    excluded: bool = False
    excluded_reason: str | None = None
    excluded_utc: str | None = None


class StoredSession(_Row):
    """A capture session, or the session an import created."""

    id: int
    operator: str | None
    started_utc: str
    ended_utc: str | None
    board_serial: str | None
    firmware: str | None
    station_json: str | None
    source: Literal["capture", "import"]
    source_file: str | None = None  # import: the file's name as given
    source_sha256: str | None = None  # import: SHA-256 of the file's bytes
    rows_sha256: str | None = None  # import: SHA-256 of its poses' content (tables.poses.RowsDigest)
    probe_id: str | None = None  # the probe the session's poses were taken with (None: not recorded)
    probe_length_m: float | None = None  # its nominal length along the last link
    temperature_c: float | None = None  # the room (or arm) temperature at capture, deg C, as entered
    plate_setup: int | None = None  # the plate's clamping it was captured on ([station.plate] setup); None: not recorded
    login: str | None = None  # the login that started it (the daemon's peer credentials); None: unknown
    # seconds from start to end by the monotonic clock of the process that started and ended it
    # (None: still open, or ended by another process); wall-clock steps do not change it
    duration_s: float | None = None

    @property
    def wall_clock_stepped_back(self) -> bool:
        """Whether the recorded end reads before the start: the wall clock was set back meanwhile."""
        return self.ended_utc is not None and self.ended_utc < self.started_utc


class StoredVerification(_Row):
    """A verification of a calibration (or of the nominal arm) on the verification points."""

    id: int
    created_utc: str
    calibration_id: int | None  # None: the nominal arm
    source: str  # "verify" (armcal verify) or "nightly" (the nightly job)
    n_points: int
    e_max_mm: float | None
    l_max_mm: float | None
    passed: bool
    result: dict[str, Any]  # calibrate.verification.VerificationResult.to_dict(include_pairs=False)

    @property
    def decision(self) -> str | None:
        """The ISO 14253-1 decision (``conforms``, ``does_not_conform``, ``not_proven``); None for a
        result stored before verifications decided with three outcomes."""
        d = self.result.get("decision")
        return d if isinstance(d, str) else None

    @property
    def U_mm(self) -> float | None:
        """The expanded uncertainty (k = 2) of the test value that governs the decision."""
        u = self.result.get("U_mm")
        return float(u) if isinstance(u, int | float) else None


class StoredCheck(_Row):
    """An interim check (``armcal check``): its value and its verdict against the control limits."""

    id: int
    created_utc: str
    calibration_id: int | None
    session_id: int | None
    kind: Literal["plate", "bar"]
    value_mm: float
    in_control: bool
    result: dict[str, Any]  # the check and its calibrate.control.ControlVerdict, as armcal check --json has them


class CalibrationHead(_Row):
    """A stored calibration less the ids of the poses it was fitted to (``n_poses`` says how
    many) and the station it was fitted for: what a list or a status needs
    (:meth:`daq.store.tables.calibrations.CalibrationsTable.heads`), without reading a nightly fit's million ids.

    ``record`` is the typed record (:class:`daq.store.record.CalibrationRecord`):
    read ``cal.record.fit.covariance_matrix``, ``cal.record.decision``, ...,
    never keys of its JSON.  A record from before decisions had codes carries
    the row's reason with the code ``unrecorded``.
    """

    id: int
    created_utc: str
    method: str
    param_set: str
    seed: int | None
    values: tuple[float, ...]  # 15, PARAM_NAMES order, deg and m
    record: CalibrationRecord
    n_poses: int
    holdout_sum_rms_m: float | None
    sum_rms_estimated_m: float | None
    active: bool
    promoted: bool
    activated_utc: str | None
    released_by: str | None = None  # the person who released it (promote = "release"), or None
    released_utc: str | None = None
    revoked_by: str | None = None  # the person who revoked that release, or None
    revoked_utc: str | None = None

    @property
    def values_by_name(self) -> dict[str, float]:
        return dict(zip(PARAM_NAMES, self.values))

    @property
    def revoked(self) -> bool:
        """Withdrawn from service: revoked, and not released again since (by an audited override)."""
        return self.revoked_utc is not None and (self.released_utc is None or self.released_utc <= self.revoked_utc)

    @property
    def released(self) -> bool:
        """A person released it and that release stands (nobody revoked it since)."""
        return self.released_utc is not None and not self.revoked

    @property
    def reason(self) -> str | None:
        """Why it is in the state it is in, in words: the promotion's decision until a person
        released or revoked it, then that (with the decision's words after it)."""
        decided = None if self.record.decision is None else self.record.decision.reason
        if self.revoked:
            return f"revoked by {self.revoked_by} at {self.revoked_utc}" + (f"; {decided}" if decided else "")
        if self.released:
            prefix = "awaiting release by a person; "
            if decided and decided.startswith(prefix):
                decided = decided[len(prefix):]
            return f"released by {self.released_by} at {self.released_utc}" + (f"; {decided}" if decided else "")
        return decided

    @classmethod
    def fields_of(cls, r: Mapping[str, Any]) -> dict[str, Any]:
        """The head's fields from a ``calibrations`` row (its record read and typed)."""
        from pydantic import ValidationError

        from calibrate.errors import StorageError
        from daq.store.record import Decision, DecisionCode

        by_name = json.loads(r["values_json"])
        try:
            record = CalibrationRecord.model_validate_json(r["report_json"])
        except ValidationError as err:
            raise StorageError(f"calibration {r['id']}: its stored record cannot be read: {err}") from err
        if record.decision is None and r["promoted_reason"] is not None:  # written before decisions had codes
            record = record.model_copy(update={
                "decision": Decision(code=DecisionCode.UNRECORDED, reason=r["promoted_reason"])})
        return {**{k: r[k] for k in CalibrationHead.model_fields if k not in ("values", "record")},
                "values": tuple(float(by_name[n]) for n in PARAM_NAMES), "record": record}


class StoredCalibration(CalibrationHead):
    """A stored calibration: the fit's values, its record, its status, and the poses it was fitted to."""

    pose_ids: tuple[int, ...]
    station_json: str | None


class StoredAudit(_Row):
    """One row of the audit trail: who did what to which calibration or pose, when and why.

    ``action`` is a short word: ``activate`` (a calibration made the active one,
    by a promotion, a rollback or a release), ``release`` (a person released a
    calibration), ``revoke`` (a person withdrew a release), ``exclude`` and
    ``include`` (a pose taken out of, or put back into, the fits).
    ``calibration_from`` and ``calibration_to`` are the active calibration
    before and after (None: none, or not a change of the active one);
    ``detail`` holds whatever else the action records.
    """

    id: int
    utc: str
    actor: str | None
    action: str
    calibration_from: int | None = None
    calibration_to: int | None = None
    pose_id: int | None = None
    reason: str | None = None
    detail: dict[str, Any] = Field(default_factory=dict)


class StoredCertificate(_Row):
    """A certificate number: one of the station's sequence, issued for one calibration
    (None: the nominal arm) and the verification it reports (the SHA-256 of its
    result; None: no verification)."""

    number: int
    issued_utc: str
    calibration_id: int | None
    verification_sha256: str | None
    simulated: bool


class StoredActivation(_Row):
    """One switch of the active calibration (promotion, rollback, release or a revoke's return)."""

    id: int
    calibration_id: int
    activated_utc: str
    reason: str | None


POSE_COLUMNS: tuple[str, ...] = tuple(PoseRecord.model_fields)  # what a writer supplies
