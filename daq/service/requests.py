"""The daemon's requests, one pydantic model each: every field checked before anything is done.

A request line is validated by :func:`parse_request` into the model of its
``cmd``: strict types (no ``"40"`` for 40, no ``true`` for 1, no object or
list where a name goes), finite numbers, bounded strings and integers that fit
SQLite's 64-bit rows, and no field the command does not know.  A request that
fails gets one error reply naming the field and touches nothing (no session
is started or ended, no pose stored).
"""

from __future__ import annotations

from typing import Annotated, Any, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, StringConstraints, ValidationError

from armcal.errors import InputError
from daq.display import shown
from daq.numbers import SQLITE_MAX_ROWID

MAX_NAME_CHARS = 64
"""Longest operator name."""
MAX_LABEL_CHARS = 16
"""Longest hole label (the plate's are like ``C7`` or ``A14``)."""
MAX_NOTE_CHARS = 1000
"""Longest note stored with a pose, or reason stored with an undo."""
MAX_SUBSCRIBE_HZ = 30.0
MIN_SUBSCRIBE_HZ = 0.1

Name = Annotated[str, StringConstraints(min_length=1, max_length=MAX_NAME_CHARS)]
Label = Annotated[str, StringConstraints(min_length=1, max_length=MAX_LABEL_CHARS)]
Note = Annotated[str, StringConstraints(max_length=MAX_NOTE_CHARS)]
RowId = Annotated[int, Field(ge=1, le=SQLITE_MAX_ROWID)]
Finite = Annotated[float, Field(allow_inf_nan=False)]
Temperature = Annotated[float, Field(ge=-50.0, le=80.0, allow_inf_nan=False)]
"""The temperature at capture, °C (a room's: -50 to 80)."""


class Request(BaseModel):
    """What every request carries: ``id`` (echoed in the reply) and ``cmd`` (each model's
    own, by default: ``CaptureRequest(hole="C7", height_mm=40.0)``)."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)

    id: Annotated[int, Field(ge=-SQLITE_MAX_ROWID - 1, le=SQLITE_MAX_ROWID)] | Label | None = None
    cmd: str


class CaptureRequest(Request):
    cmd: Literal["capture"] = "capture"
    hole: Label
    height_mm: Finite
    elbow: Literal["up", "down"] | None = None
    operator: Name | None = None
    force: bool = False
    note: Note | None = None
    settle_timeout_s: Annotated[float, Field(gt=0, allow_inf_nan=False)] | None = None
    purpose: Literal["calibration", "verification"] = "calibration"
    temperature_c: Temperature | None = None  # another than the session's starts a new session


class SeatRequest(Request):
    """A seating of the tip in one end of a calibrated bar (``[[artefacts]]``) in one of its
    positions: a verification pose whose x, y, z are where the position puts that end."""

    cmd: Literal["seat"] = "seat"
    artefact: Name
    position: Label
    end: Literal["A", "B"]
    elbow: Literal["up", "down"] | None = None
    operator: Name | None = None
    force: bool = False
    note: Note | None = None
    settle_timeout_s: Annotated[float, Field(gt=0, allow_inf_nan=False)] | None = None
    temperature_c: Temperature | None = None


class UndoRequest(Request):
    cmd: Literal["undo"] = "undo"
    session_id: RowId | None = None
    reason: Note | None = None


class ListRequest(Request):
    cmd: Literal["list"] = "list"
    session_id: RowId | None = None


class NextRequest(Request):
    cmd: Literal["next"] = "next"
    session_id: RowId | None = None
    n: Annotated[int, Field(ge=1, le=30)] = 5


class PlanRequest(Request):
    cmd: Literal["plan"] = "plan"
    session_id: RowId | None = None


class SessionRequest(Request):
    cmd: Literal["session"] = "session"
    operator: Name | None = None
    temperature_c: Temperature | None = None  # at capture, °C (default: the station's configured one)


class CancelRequest(Request):
    """Cancel this connection's pending capture (nothing is stored)."""

    cmd: Literal["cancel"] = "cancel"


class EndRequest(Request):
    """End a capture session (the operator quit)."""

    cmd: Literal["end"] = "end"
    session_id: RowId | None = None


class LatestRequest(Request):
    cmd: Literal["latest"] = "latest"


class StatusRequest(Request):
    cmd: Literal["status"] = "status"


class SubscribeRequest(Request):
    cmd: Literal["subscribe"] = "subscribe"
    rate_hz: Annotated[float, Field(gt=0, allow_inf_nan=False)] = 5.0


MODELS: dict[str, type[Request]] = {
    m.model_fields["cmd"].annotation.__args__[0]: m  # type: ignore[union-attr]
    for m in (CaptureRequest, SeatRequest, UndoRequest, ListRequest, NextRequest, PlanRequest, SessionRequest, LatestRequest,
              StatusRequest, SubscribeRequest, CancelRequest, EndRequest)
}


def request_id(raw: dict[str, Any]) -> Any:
    """The ``id`` to echo in the reply: the client's, when it is a valid id, else None."""
    try:
        return Request.model_validate({"id": raw.get("id"), "cmd": ""}).id
    except ValidationError:
        return None


def parse_request(raw: dict[str, Any]) -> Request:
    """The model of ``raw``'s command, validated.

    Raises
    ------
    InputError
        Unknown command, unknown field, or a field of the wrong type, too long,
        out of range or not finite: one line naming the field.
    """
    cmd = raw.get("cmd")
    model = MODELS.get(cmd) if isinstance(cmd, str) else None
    if model is None:
        raise InputError(f"unknown command {shown(repr(cmd), 40)} (known: {', '.join(sorted(MODELS))})")
    return _validated(model, raw)


R = TypeVar("R", bound=Request)


def checked(model: type[R], **fields: Any) -> R:
    """``model(**fields)`` (fields that are None left out), refused as the daemon refuses it.

    What a client builds from a person's input: a bad value is the same one
    line :func:`parse_request` gives, not a validation traceback.

    Raises
    ------
    InputError
        A field of the wrong type, too long, out of range or not finite.
    """
    cmd = model.model_fields["cmd"].default
    return _validated(model, {"cmd": cmd, **{k: v for k, v in fields.items() if v is not None}})


def _validated(model: type[R], raw: dict[str, Any]) -> R:
    cmd = raw.get("cmd")
    try:
        return model.model_validate(raw)
    except ValidationError as err:
        first = err.errors()[0]
        field = ".".join(str(p) for p in first["loc"]) or "request"
        if first["type"] == "extra_forbidden":
            raise InputError(f"{cmd}: unknown field {shown(field, 40)!s} "
                             f"(known: {', '.join(f for f in model.model_fields)})") from None
        value = shown(repr(first.get("input")), 40)
        raise InputError(f"{cmd}: field '{field}' {value} refused: {first['msg']}") from None
