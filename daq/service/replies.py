"""The daemon's replies, one pydantic model each, as the requests are typed.

:data:`REPLIES` maps each request model (:mod:`daq.service.requests`) to the
model of its reply's ``result``.  :class:`daq.service.commands.StationService`
answers with these models, the daemon sends them as the JSON it always sent
(``model_dump(mode="json")``: the wire format is unchanged), and
:meth:`daq.service.ipc.DaemonClient.send` reads them back typed::

    reply = client.send(CaptureRequest(cmd="capture", hole="C7", height_mm=40))  # -> CaptureReply
    reply.pose.id, reply.session_poses, reply.calibration_possible

A reply ignores a field it does not know (a newer daemon may say more);
a field it needs and does not get is a :class:`~armcal.errors.DaemonProtocolError`.

After ``subscribe`` the connection carries events, typed the same way
(:func:`parse_event`, which :meth:`daq.service.ipc.DaemonClient.subscribe`
applies to each line): a :class:`ReadingEvent` (``.data`` is a
:class:`Reading`), a :class:`BoardEvent` (a reset, an unplug, a reconnect),
a :class:`ClosingEvent` (the daemon drops the connection, and says why), and
an :class:`UnknownEvent` for an event this client does not know (a newer
daemon's), which keeps its name and its other members.

Beside :class:`Reading`: the one rule for a stale reading (:func:`is_stale`,
which the daemon applies and a client applies to an older daemon's reading)
and the words it is shown in (:func:`stale_words`).
"""

from __future__ import annotations

import math
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, JsonValue

from daq.board.events import LinkEvent, link_event
from daq.service.requests import (
    CancelRequest,
    CaptureRequest,
    EndRequest,
    LatestRequest,
    ListRequest,
    NextRequest,
    PlanRequest,
    Request,
    SeatRequest,
    SessionRequest,
    StatusRequest,
    SubscribeRequest,
    UndoRequest,
)
from daq.store.schema import StoredPose

__all__ = [
    "EVENTS", "REPLIES", "BoardEvent", "BoardStatus", "CalibrationStatus", "CancelReply", "CaptureReply",
    "ClosingEvent", "DaemonStatus", "EndReply", "Event", "Greeting", "LatestReply", "LikelyHole", "ListReply",
    "NextPose", "NextReply", "PlanReply", "PlanStep", "PoseStatus", "PoseSummary", "Reading", "ReadingEvent",
    "Reply", "SessionReply", "StatusReply", "StreamEvent", "SubscribeReply", "UndoReply", "UnknownEvent",
    "parse_event",
]

Purpose = Literal["calibration", "verification"]
Elbow = Literal["up", "down"]


class Reply(BaseModel):
    """What every reply's ``result`` is: a frozen record."""

    model_config = ConfigDict(extra="ignore", frozen=True)


BoardIdentity = dict[str, int | str | None]
"""The board's identity as the socket carries it: the INFO frame's fields (``serial``, ``fw_major``,
``max_rate_hz``, ...) and ``firmware`` ("1.4"); empty before the board answered."""


class Greeting(Reply):
    """The first line a client reads: who serves the socket (a greeting without ``armcal: "daemon"``,
    or of another ``protocol``, is refused before it is read as this model)."""

    armcal: str
    protocol: int
    pid: int | None = None
    version: str | None = None
    socket: str | None = None
    port: str | None = None
    board: BoardIdentity = Field(default_factory=dict)  # the board's identity (serial, firmware, ...)
    session_id: int | None = None  # the daemon's current capture session


class Readiness(Reply):
    """The one "enough poses" rule's answer (:func:`calibrate.readiness.calibration_readiness`)."""

    calibration_possible: bool
    calibration_reason: str


class LikelyHole(Reply):
    """The plate hole the tip is nearest to."""

    hole: str
    height_mm: float
    distance_mm: float


class CaptureReply(Readiness):
    """A pose stored (committed before this reply)."""

    pose: StoredPose
    predicted_tip_m: tuple[float, float, float]
    distance_mm: float  # from the tagged hole
    model: str  # "calibration 3" or "nominal"
    likely: LikelyHole
    session_id: int | None
    session_poses: int
    pose_count: int  # calibration poses stored at the station
    purpose: Purpose
    verification_count: int
    temperature_c: float | None = None  # the session's, °C (None: not given)
    temperature_warning: str | None = None  # why it is outside the station's allowed range, or None


class UndoReply(Reply):
    """The pose excluded by an undo (soft delete)."""

    pose: StoredPose
    session_poses: int
    pose_count: int


class PoseSummary(Reply):
    """One pose of a session, as ``list`` shows it."""

    id: int
    hole: str | None
    height_mm: float | None
    elbow: Elbow | None
    counts: tuple[int, int, int]
    forced: bool
    excluded: bool
    created_utc: str
    purpose: Purpose


class ListReply(Readiness):
    """A session's poses (undone ones marked) and the station's counts."""

    session_id: int
    operator: str | None
    poses: tuple[PoseSummary, ...]
    session_poses: int
    pose_count: int


class NextPose(Reply):
    """One pose the plan suggests, with what it would bring."""

    hole: str
    height_mm: float
    elbow: Elbow
    predicted_max_u_mm: float
    gain_pct: float
    pays: bool


class NextReply(Reply):
    """The poses to take next (:class:`calibrate.plan.Plan`)."""

    plan: tuple[NextPose, ...]
    current_max_u_mm: float | None
    n_taken: int
    stops_paying_at: int | None
    good_enough_at: int | None
    advice: str
    model: str


class PlanStep(Reply):
    """One pose of the verification plan, and why it is there."""

    hole: str
    height_mm: float
    elbow: Elbow
    why: str


class PlanReply(Reply):
    """The verification plan, and what this session has not taken of it yet."""

    plan: tuple[PlanStep, ...]
    remaining: tuple[PlanStep, ...]


class SessionReply(Reply):
    session_id: int
    operator: str | None
    temperature_c: float | None = None  # °C (None: not given)
    temperature_warning: str | None = None


class EndReply(Reply):
    session_id: int
    ended: bool


class Reading(Reply):
    """A reading as the daemon sends it (``latest`` and the ``reading`` events), with angles
    and tip from the daemon's model (None while an encoder's word is not valid)."""

    seq: int
    t_us: int
    flags: int
    words: tuple[int, int, int]
    counts: tuple[int, int, int]
    valid: tuple[bool, bool, bool]
    reasons: tuple[str | None, str | None, str | None]
    warnings: tuple[bool, bool, bool]
    host_utc: str | None
    host_monotonic_s: float
    age_s: float
    model: str
    angles_deg: tuple[float, float, float] | None = None
    tip_m: tuple[float, float, float] | None = None
    elbow: Elbow | None = None
    tip_u_mm: float | None = None
    stale: bool | None = None  # older than the station's freshness limit: no angles or tip shown
    fresh_limit_s: float | None = None


def is_stale(age_s: float | None, fresh_s: float) -> bool:
    """Whether a reading ``age_s`` seconds old (None: no age known) is too old to show as the arm's position.

    ``fresh_s`` is the station's freshness limit (``reading_fresh_s``): the
    board streams many readings a second, so a last reading older than that
    means the board stopped (unplugged, reset, a stalled link) and the arm may
    have moved since.
    """
    return age_s is None or not math.isfinite(age_s) or age_s > fresh_s


def stale_words(age_s: float | None) -> str:
    """What a stale reading is shown as, instead of the position: ``STALE (18.2 s old): board gone?``."""
    if age_s is None or not math.isfinite(age_s):
        return "STALE (age unknown): board gone?"
    return f"STALE ({age_s:.1f} s old): board gone?"


class LatestReply(Reply):
    reading: Reading


class DaemonStatus(Reply):
    pid: int
    socket: str
    db: str
    uptime_s: float
    clients: int
    subscribers: int
    dropped_events: int
    session_id: int | None
    operator: str | None
    capture_stopped: str | None


class BoardStatus(Reply):
    port: str | None
    connected: bool
    info: BoardIdentity = Field(default_factory=dict)  # the board's identity (serial, firmware, ...)
    stats: dict[str, int | dict[str, int]] = Field(default_factory=dict)  # the link's counters (LinkStats)
    events: dict[str, int] = Field(default_factory=dict)  # how many board events of each kind
    last_reading_age_s: float | None
    last_reading_stale: bool | None = None
    reading_fresh_s: float | None = None  # the freshness limit readings are judged by


class PoseStatus(Readiness):
    stored: int
    session: int


class CalibrationStatus(Reply):
    """The active calibration, as ``status`` names it."""

    id: int
    created_utc: str
    method: str
    param_set: str
    n_poses: int
    holdout_sum_rms_m: float | None
    activated_utc: str | None


class StatusReply(Reply):
    """Daemon, board and database health."""

    daemon: DaemonStatus
    board: BoardStatus
    poses: PoseStatus
    calibration: CalibrationStatus | None


class SubscribeReply(Reply):
    rate_hz: float  # the rate granted, within the daemon's bounds


class CancelReply(Reply):
    pending: bool  # a capture was waiting and is cancelled


REPLIES: dict[type[Request], type[Reply]] = {
    CaptureRequest: CaptureReply,
    SeatRequest: CaptureReply,
    CancelRequest: CancelReply,
    UndoRequest: UndoReply,
    ListRequest: ListReply,
    NextRequest: NextReply,
    PlanRequest: PlanReply,
    SessionRequest: SessionReply,
    EndRequest: EndReply,
    LatestRequest: LatestReply,
    StatusRequest: StatusReply,
    SubscribeRequest: SubscribeReply,
}
"""The model of each request's reply."""


# ---------------------------------------------------------------- the stream's events


class Event(BaseModel):
    """What every line of the stream is: a frozen record named by its ``event``."""

    model_config = ConfigDict(extra="ignore", frozen=True)

    event: str


class ReadingEvent(Event):
    """The board's last reading, at the subscriber's rate."""

    event: Literal["reading"] = "reading"
    data: Reading


class BoardEvent(Event):
    """Something the board's link did: a :mod:`daq.board.events` record on the wire, its ``kind``
    (``boot``, ``disconnected``, ``reconnected``, ``stall``, ``wrong_board``, ``port_refused``: a
    kind of :data:`~daq.board.events.LINK_EVENTS`) and its fields in ``detail``."""

    event: Literal["board"] = "board"
    kind: str
    detail: dict[str, JsonValue] = Field(default_factory=dict)  # the record's fields: JSON values

    @classmethod
    def of(cls, record: LinkEvent) -> BoardEvent:
        """The stream's event for a board event's record."""
        return cls(kind=record.kind, detail=record.detail())

    def link_event(self) -> LinkEvent | None:
        """The record this event stands for; None for a kind this version does not know."""
        return link_event(self.kind, self.detail)


class ClosingEvent(Event):
    """The daemon closes this connection (idle, or the most behind of its subscribers), and why."""

    event: Literal["closing"] = "closing"
    reason: str


class UnknownEvent(Event):
    """An event this client does not know: its name, and every other member of its line in ``data``."""

    data: dict[str, JsonValue] = Field(default_factory=dict)  # whatever the line held: JSON values


StreamEvent = ReadingEvent | BoardEvent | ClosingEvent | UnknownEvent
"""What :meth:`daq.service.ipc.DaemonClient.subscribe` yields."""

EVENTS: dict[str, type[ReadingEvent | BoardEvent | ClosingEvent]] = {
    "reading": ReadingEvent,
    "board": BoardEvent,
    "closing": ClosingEvent,
}
"""The model of each event the daemon sends."""


def parse_event(line: dict[str, Any]) -> StreamEvent:
    """One stream line as its event model; an event not in :data:`EVENTS` as an :class:`UnknownEvent`.

    Raises
    ------
    pydantic.ValidationError
        When a known event lacks what its model needs.
    """
    name = line.get("event")
    model = EVENTS.get(name) if isinstance(name, str) else None
    if model is not None:
        return model.model_validate(line)
    return UnknownEvent(event=str(name), data={k: v for k, v in line.items() if k != "event"})
