"""The console's part of verification, apart from the rest of the API: the interim checks' chart and
banner (``GET /api/checks``), the check itself (``POST /api/check``, what ``armcal check`` runs),
and a seating of the tip in a calibrated bar's end (``POST /api/seat``, the daemon's ``seat``).

``GET /api/checks`` answers ``{calibration_id, locations, checks: [{created_utc, verdict}],
out_of_control: [line], banner}`` for the calibration in service (``checks`` empty
without one); ``POST /api/check`` (optional body ``{"session_id": N}``) runs the
check on the latest session holding the check poses and answers its result,
``armcal check --json``'s object.  ``POST /api/seat`` (``{artefact, position, end,
elbow?, operator?, force?}``) is ``armcal capture --verify --artefact NAME
--position P --end A|B``: the daemon's reply, or its refusal (409).  The
``artefacts`` of ``GET /api/checks`` name the configured bars and the positions
each fits, for the page's control.  The web console's token is needed as for
every change.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.requests import Request
from starlette.responses import JSONResponse, Response
from starlette.routing import Route

from calibrate.errors import ArmcalError, ConfigError, InputError
from calibrate.json_safe import json_safe
from daq.web.api import capture_note, identity

if TYPE_CHECKING:
    from daq.web.api import Console


class CheckBody(BaseModel):
    """``POST /api/check``: which session holds the check poses (default: the latest), and with
    ``artefact`` the bar check with that configured bar instead of the plate's."""

    model_config = ConfigDict(extra="forbid", strict=True)

    session_id: Annotated[int, Field(ge=1)] | None = None
    artefact: Annotated[str, Field(min_length=1, max_length=64)] | None = None


async def _answer(fn: Callable[[], dict[str, Any]]) -> Response:
    """``fn`` on a worker thread; a project error as the API's error reply."""
    from daq.web.api import error_response

    try:
        return JSONResponse(json_safe(await run_in_threadpool(fn)))
    except ArmcalError as err:
        return error_response(err)


class SeatBody(BaseModel):
    """``POST /api/seat``: which bar, position and end, and who."""

    model_config = ConfigDict(extra="forbid", strict=True)

    artefact: Annotated[str, Field(min_length=1, max_length=40)]
    position: Annotated[str, Field(min_length=1, max_length=4)]
    end: Literal["A", "B"]
    elbow: Literal["up", "down"] | None = None
    operator: Annotated[str, Field(min_length=1, max_length=64)] | None = None  # a display name only
    force: bool = False


def _bad(what: str, err: ValidationError) -> JSONResponse:
    first = err.errors()[0]
    field = ".".join(str(p) for p in first["loc"]) or "body"
    return JSONResponse({"error": {"type": "InputError", "message": f"{what}: field '{field}' refused: {first['msg']}"}},
                        status_code=400)


def verification_routes(console: Console) -> list[Route]:
    """The three routes, served by the console's store and the daemon."""

    async def checks(request: Request) -> Response:
        def get() -> dict[str, Any]:
            from calibrate.artefact import fitting_positions
            from daq.nightly.check import chart_of, check_locations, out_of_control_since
            from daq.nightly.conformity_pages import banner_html

            store = console.store()
            active = store.calibrations.active()
            locations = [{"hole": h, "height_mm": z} for h, z in check_locations(console.settings.station)]
            bars = [{"name": a.name, "length_mm": a.length_mm,
                     "positions": [p.name for p in fitting_positions(console.settings.station, a.length_mm)]}
                    for a in console.settings.artefacts]
            if active is None:
                return {"calibration_id": None, "locations": locations, "checks": [], "bar_checks": [],
                        "out_of_control": [], "banner": "", "artefacts": bars}
            lines = out_of_control_since(store, active.id)
            return {"calibration_id": active.id, "locations": locations, "artefacts": bars,
                    "checks": [{"created_utc": when, "verdict": v.to_dict()} for when, v in chart_of(store, active.id)],
                    "bar_checks": [{"created_utc": when, "verdict": v.to_dict()}
                                   for when, v in chart_of(store, active.id, "bar")],
                    "out_of_control": lines, "banner": banner_html(lines)}
        return await _answer(get)

    async def run(request: Request) -> Response:
        try:
            raw = await request.body()
            body = CheckBody.model_validate_json(raw) if raw.strip() else CheckBody()
        except ValidationError as err:
            return _bad("check", err)

        who = identity(request)  # the check is the token's login's

        def check() -> dict[str, Any]:
            from daq.nightly.check import run_bar_check, run_check
            from daq.settings import artefact_named

            station = console.settings.station
            if body.artefact is None:
                return run_check(console.store(), station, body.session_id, who.login).to_dict()
            try:
                bar = artefact_named(console.settings, body.artefact)
            except ConfigError as err:  # a name the request gives: the request's error, not the config's
                raise InputError(f"check: {err}") from err
            return run_bar_check(console.store(), station, bar, body.session_id, who.login).to_dict()
        return await _answer(check)

    async def seat(request: Request) -> Response:
        try:
            body = SeatBody.model_validate_json(await request.body())
        except ValidationError as err:
            return _bad("seat", err)

        who = identity(request)  # the seating is the token's login's; a typed name is only shown in the note
        note = capture_note(who, body.operator, None)

        def send() -> dict[str, Any]:
            from daq.service.ipc import DaemonClient
            from daq.service.requests import SeatRequest, checked

            s = console.settings
            req = checked(SeatRequest, artefact=body.artefact, position=body.position.upper(), end=body.end,
                          elbow=body.elbow, operator=who.login, force=body.force, note=note)
            with DaemonClient(s.socket, timeout_s=10.0) as client:
                reply = client.send(req, timeout_s=max(s.settle_timeout_s, s.max_request_timeout_s) + 10.0)
            return reply.model_dump(mode="json")
        return await _answer(send)

    return [Route("/api/checks", checks), Route("/api/check", run, methods=["POST"]),
            Route("/api/seat", seat, methods=["POST"])]
