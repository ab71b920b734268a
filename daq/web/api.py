"""The console's JSON API: what the page asks, and what a script may ask the same way.

Reads (``GET``) come from the daemon (``status``, ``next``) or from the
station's database (poses, sessions, calibrations, verifications, the
certificate); captures and cancels (``POST /api/capture``, ``POST
/api/cancel``) go to the daemon, which stays the only writer of poses; an
exclusion or inclusion of a pose (``POST /api/poses/{id}/exclude``) is the
store's, with its audit row, as ``armcal exclude`` makes it.  Every answer is
JSON; an error is ``{"error": {"type": ..., "message": ...}}`` with the
daemon's words and status 400 (bad input), 404, 409 (a refused capture: the
error also carries ``reason`` and, when the daemon names it, ``likely``) or
503 (daemon or database not reachable).  docs/web.md lists every route.
"""

from __future__ import annotations

import asyncio
import threading
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Any, Literal, TypeVar, overload

from pydantic import BaseModel, ConfigDict, Field, StringConstraints, ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.requests import Request
from starlette.responses import HTMLResponse, JSONResponse, Response, StreamingResponse

from armcal.errors import (
    ArmcalError,
    CalibrationError,
    CaptureRefused,
    InputError,
    NotFound,
    StorageError,
    TransportError,
)
from calibrate.json_safe import json_safe
from calibrate.readiness import MIN_POSES_TO_CALIBRATE, calibration_readiness
from calibrate.station import all_holes
from daq.display import shown
from daq.numbers import parse_int
from daq.service.ipc import DaemonClient
from daq.service.replies import NextReply, Reply, StatusReply
from daq.service.requests import (
    MAX_NAME_CHARS,
    MAX_NOTE_CHARS,
    CaptureRequest,
    NextRequest,
    StatusRequest,
    checked,
)
from daq.settings import Settings
from daq.store import queries
from daq.store.export import calibration_summary
from daq.store.storage import PURPOSES, Store, open_store
from daq.web.grants import Identity
from daq.web.live import LiveFeed
from daq.web.security import IDENTITY

T = TypeVar("T")

WEB_NOTE = "source: web"
"""Stored in the note of every pose captured from the page (the operator is the session's: the login)."""
CAPTURE_MARGIN_S = 10.0
"""How much longer than the daemon's longest settle wait a capture may take to answer."""
MAX_PLAN = 30
MAX_ID = 2**63 - 1
"""The largest row id SQLite stores: an id past it names nothing (404), never an overflow."""

_EXCLUDED: dict[str, queries.Excluded] = {"yes": "yes", "no": "no", "only": "only"}


class CaptureBody(BaseModel):
    """``POST /api/capture``: the tag, who and what for."""

    model_config = ConfigDict(extra="forbid", strict=True)

    hole: Annotated[str, StringConstraints(min_length=1, max_length=16)]
    height_mm: Annotated[float, Field(allow_inf_nan=False)]
    elbow: Literal["up", "down"] | None = None
    purpose: Literal["calibration", "verification"] = "calibration"
    operator: Annotated[str, StringConstraints(min_length=1, max_length=MAX_NAME_CHARS)] | None = None
    """A display name only: the session's operator is the token's login; a different name goes in the note."""
    force: bool = False
    note: Annotated[str, StringConstraints(max_length=MAX_NOTE_CHARS - len(WEB_NOTE) - MAX_NAME_CHARS - 20)] | None = None
    capture_id: Annotated[str, StringConstraints(min_length=1, max_length=64)] | None = None


class ExcludeBody(BaseModel):
    """``POST /api/poses/{id}/exclude`` (a reason is needed) or ``.../include`` (a reason is optional).

    No actor: the audit row names the token's login.
    """

    model_config = ConfigDict(extra="forbid", strict=True)

    reason: Annotated[str, StringConstraints(min_length=1, max_length=MAX_NOTE_CHARS)] | None = None


class ReleaseBody(BaseModel):
    """``POST /api/calibrations/{id}/release``: why (optional); the release is by the token's login."""

    model_config = ConfigDict(extra="forbid", strict=True)

    reason: Annotated[str, StringConstraints(min_length=1, max_length=MAX_NOTE_CHARS)] | None = None


class CancelBody(BaseModel):
    """``POST /api/cancel``: one pending capture (its ``capture_id``), or every one of the caller's login."""

    model_config = ConfigDict(extra="forbid", strict=True)

    capture_id: Annotated[str, StringConstraints(min_length=1, max_length=64)] | None = None


ERROR_STATUS: dict[type[ArmcalError], int] = {
    CaptureRefused: 409, NotFound: 404, InputError: 400, TransportError: 503, StorageError: 503,
    CalibrationError: 409, ArmcalError: 500}
"""The HTTP status of each class of the exception tree (a subclass answers with its nearest class's;
a calibration error is a release refused: the calibration is not fit for service)."""


def _reply(err: BaseException, status: int) -> JSONResponse:
    """A project error as the API's error reply (the daemon's words, its refusal details)."""
    body: dict[str, Any] = {"type": type(err).__name__, "message": shown(err, 2000)}
    if isinstance(err, CaptureRefused):
        body.update(json_safe(err.detail))
        body["refused"] = True
    return JSONResponse({"error": body}, status_code=status)


def _answer_with(status: int) -> Callable[[Request, Exception], Response]:
    def answer(request: Request, err: Exception) -> Response:
        return _reply(err, status)
    return answer


EXCEPTION_HANDLERS = {cls: _answer_with(status) for cls, status in ERROR_STATUS.items()}
"""Starlette's ``exception_handlers``: it answers an error with the handler of its nearest class."""


def _by_id(lookup: Callable[[], T]) -> T:
    """A store's change or lookup of one row by its id: its InputError (the id names no row, the
    only input such a call refuses) as NotFound."""
    try:
        return lookup()
    except NotFound:
        raise
    except InputError as err:
        raise NotFound(err.fact, remedy=err.remedy) from err


def identity(request: Request) -> Identity:
    """Who sent ``request`` (the token gate put it in the scope; the API is never reached without one)."""
    who = request.scope.get(IDENTITY)
    if not isinstance(who, Identity):
        raise TypeError("a request reached the API without an identity")
    return who


def capture_note(who: Identity, display_name: str | None, note: str | None) -> str:
    """The note of a pose captured from the page: the source, the name shown if it is not the login, the note."""
    parts = [WEB_NOTE]
    if display_name and display_name.strip() and display_name.strip() != who.login:
        parts.append(f"shown as {display_name.strip()}")
    if note:
        parts.append(note)
    return "; ".join(parts)


def error_response(err: BaseException) -> JSONResponse:
    """A project error as the API's error reply (the daemon's words, its refusal details), its status
    by class (:data:`ERROR_STATUS`, the nearest class's); anything else is a 500."""
    status = next((ERROR_STATUS[c] for c in type(err).__mro__ if c in ERROR_STATUS), 500)
    return _reply(err, status)


def _bad(message: str) -> JSONResponse:
    return JSONResponse({"error": {"type": "InputError", "message": message}}, status_code=400)


def row_id(text: str, what: str) -> int:
    """A row id from a path or query: ASCII digits (ValueError otherwise), 1..2^63-1 (NotFound otherwise)."""
    n = parse_int(text)
    if not 1 <= n <= MAX_ID:
        raise NotFound(f"no {what} with id {shown(text, 30)}")
    return n


def _id_or_error(text: str, what: str) -> int | JSONResponse:
    try:
        return row_id(text, what)
    except InputError as err:
        return error_response(err)
    except ValueError as err:
        return _bad(f"{what} id: {shown(err, 200)}")


@dataclass(frozen=True)
class Paging:
    """A list request's page: after ``cursor`` (None: the first), ``limit`` rows, in ``order``."""

    cursor: int | None
    limit: int
    order: Literal["oldest", "newest"]

    @property
    def newest_first(self) -> bool:
        return self.order == "newest"


def _paging(request: Request, default_limit: int = queries.DEFAULT_PAGE) -> Paging | Response:
    """``limit``, ``cursor`` and ``order`` of a list request, or the 400 that names the one refused."""
    q = request.query_params
    try:
        limit = parse_int(q["limit"]) if q.get("limit") else default_limit
    except ValueError as err:
        return _bad(f"limit: {shown(err, 200)}")
    try:
        cursor = parse_int(q["cursor"]) if q.get("cursor") else None
    except ValueError as err:
        return _bad(f"cursor: {shown(err, 200)}")
    order = q.get("order") or "oldest"
    if order not in ("oldest", "newest"):
        return _bad("order must be oldest or newest")
    try:
        queries.check_page(cursor, limit)
    except InputError as err:
        return _bad(str(err))
    return Paging(cursor, limit, "newest" if order == "newest" else "oldest")


def _validation_message(err: ValidationError) -> str:
    first = err.errors()[0]
    field = ".".join(str(p) for p in first["loc"]) or "body"
    return f"field '{shown(field, 40)}' refused: {first['msg']}"


class Console:
    """The console's state: settings, the live feed, the database, the pending captures.

    Parameters
    ----------
    settings : Settings
        The daemon's socket, the database, the station.
    feed : LiveFeed
        The live feed the event stream hands out.
    """

    def __init__(self, settings: Settings, feed: LiveFeed):
        self.settings = settings
        self.feed = feed
        self._store: Store | None = None
        self._store_lock = threading.Lock()
        self._pending: dict[str, tuple[str, DaemonClient]] = {}  # capture id: (login, connection)
        self._pending_lock = threading.Lock()
        self._certificates: dict[tuple[int, str | None, int], str] = {}
        self._plans: dict[tuple[Any, ...], dict[str, Any]] = {}
        self._slot_cache: tuple[queries.Marks, list[queries.SlotState]] | None = None
        self._plan_lock = threading.Lock()

    # ------------------------------------------------------------ helpers

    def store(self) -> Store:
        """The station's database, opened on first use (the daemon creates it)."""
        with self._store_lock:
            if self._store is None:
                self._store = open_store(self.settings.db, create=False)
            return self._store

    def close(self) -> None:
        with self._store_lock:
            if self._store is not None:
                self._store.close()
                self._store = None

    @overload
    def ask_daemon(self, req: StatusRequest) -> StatusReply: ...
    @overload
    def ask_daemon(self, req: NextRequest) -> NextReply: ...

    def ask_daemon(self, req: StatusRequest | NextRequest) -> Reply:
        """One request on a connection of its own; its reply model."""
        with DaemonClient(self.settings.socket, timeout_s=30.0) as client:
            return client.send(req)

    async def _run(self, fn: Callable[..., Any], *args: Any, **kw: Any) -> Response:
        result = await run_in_threadpool(fn, *args, **kw)  # an ArmcalError: EXCEPTION_HANDLERS answer it
        if isinstance(result, Response):
            return result
        return JSONResponse(json_safe(result))

    # ------------------------------------------------------------ reads

    async def station(self, request: Request) -> Response:
        """``GET /api/station``: the plate (every hole), the heights, the settle rule."""
        s = self.settings
        plate = s.station.plate
        holes = [{"hole": h.label, "x_mm": round(h.x_m * 1000, 3), "y_mm": round(h.y_m * 1000, 3)}
                 for h in all_holes(plate, plate.heights_mm[0])]
        return JSONResponse({
            "columns": plate.columns, "rows": plate.rows, "pitch_mm": plate.pitch_m * 1000,
            "heights_mm": list(plate.heights_mm), "holes": holes, "elbows": ["up", "down"],
            "settle_s": s.settle_s, "settle_timeout_s": s.settle_timeout_s,
            "min_poses_to_calibrate": MIN_POSES_TO_CALIBRATE, "purposes": list(PURPOSES),
        })

    async def status(self, request: Request) -> Response:
        """``GET /api/status``: the daemon's status, and this console's pages."""
        def get() -> dict[str, Any]:
            st = self.ask_daemon(StatusRequest()).model_dump(mode="json")
            st["web"] = {"pages": self.feed.pages, "events_sent": self.feed.events_sent}
            return st
        return await self._run(get)

    async def events(self, request: Request) -> Response:
        """``GET /api/events``: the live feed as Server-Sent Events (reading, board, board_event, status)."""
        feed = self.feed
        q = feed.open_page()

        async def stream():
            try:
                while True:
                    try:
                        yield await asyncio.wait_for(q.get(), timeout=15.0)
                    except TimeoutError:
                        yield b": keep-alive\n\n"
            finally:
                feed.close_page(q)

        return StreamingResponse(stream(), media_type="text/event-stream",
                                 headers={"cache-control": "no-store", "x-accel-buffering": "no"})

    async def poses(self, request: Request) -> Response:
        """``GET /api/poses?session=N&purpose=...&excluded=yes|no|only&limit=N&cursor=ID&order=oldest|newest``:
        one page of poses (docs/web.md, paging)."""
        q = request.query_params
        session_id = None
        if q.get("session"):
            checked_id = _id_or_error(q["session"], "session")
            if isinstance(checked_id, JSONResponse):
                return checked_id
            session_id = checked_id
        purpose = q.get("purpose") or None
        if purpose is not None and purpose not in PURPOSES:
            return _bad(f"purpose must be one of {', '.join(PURPOSES)}")
        excluded = _EXCLUDED.get(q.get("excluded") or "yes")
        if excluded is None:
            return _bad("excluded must be yes, no or only")
        paging = _paging(request)
        if isinstance(paging, Response):
            return paging
        try:
            which = queries.PoseFilter(session_id=session_id, purpose=purpose, excluded=excluded)
        except InputError as err:
            return _bad(str(err))

        def get() -> dict[str, Any]:
            store = self.store()
            page = store.poses.page(which, paging.cursor, paging.limit, paging.newest_first)
            sessions = store.sessions.by_id({p.session_id for p in page.rows if p.session_id is not None})
            out = []
            for p in page.rows:
                s = sessions.get(p.session_id) if p.session_id is not None else None
                out.append({
                    "id": p.id, "session_id": p.session_id, "operator": s.operator if s else None,
                    "source": s.source if s else None, "hole": p.hole, "height_mm": p.height_mm,
                    "elbow": p.elbow, "purpose": p.purpose, "counts": list(p.counts), "forced": p.forced,
                    "status": p.status, "note": p.note, "excluded": p.excluded,
                    "excluded_reason": p.excluded_reason, "excluded_utc": p.excluded_utc,
                    "created_utc": p.created_utc,
                })
            return {"poses": out, "count": len(out), "total": store.poses.total(which),
                    "next_cursor": page.next_cursor, "order": paging.order}
        return await self._run(get)

    async def slots(self, request: Request) -> Response:
        """``GET /api/slots``: what each (hole, height, elbow) holds, one row a slot (the plate map)."""
        def get() -> dict[str, Any]:
            return {"slots": [{"hole": s.hole, "height_mm": s.height_mm, "elbow": s.elbow,
                               "calibration": s.calibration, "verification": s.verification, "excluded": s.excluded}
                              for s in self._slots()]}
        return await self._run(get)

    def _slots(self) -> list[queries.SlotState]:
        """The slots, counted again only when a pose was stored or excluded since (one look-up to know)."""
        store = self.store()
        mark = queries.marks(store)
        with self._plan_lock:
            if self._slot_cache is not None and self._slot_cache[0] == mark:
                return self._slot_cache[1]
        found = store.poses.slot_states()
        with self._plan_lock:
            self._slot_cache = (mark, found)
        return found

    async def sessions(self, request: Request) -> Response:
        """``GET /api/sessions?limit=N&cursor=ID&order=oldest|newest``: one page of sessions."""
        paging = _paging(request)
        if isinstance(paging, Response):
            return paging

        def get() -> dict[str, Any]:
            page = self.store().sessions.page(paging.cursor, paging.limit, paging.newest_first)
            return {"sessions": [
                {"id": s.id, "operator": s.operator, "source": s.source, "started_utc": s.started_utc,
                 "ended_utc": s.ended_utc, "duration_s": s.duration_s,
                 "wall_clock_stepped_back": s.wall_clock_stepped_back,
                 "board_serial": s.board_serial, "source_file": s.source_file}
                for s in page.rows], "next_cursor": page.next_cursor, "order": paging.order}
        return await self._run(get)

    async def plan(self, request: Request) -> Response:
        """``GET /api/plan?n=8``: the planner's next poses (the daemon's ``next``) and the readiness rule."""
        try:
            n = parse_int(request.query_params.get("n") or "8")
        except ValueError as err:
            return _bad(f"n: {shown(err, 200)}")
        if not 1 <= n <= MAX_PLAN:
            return _bad(f"n must be 1..{MAX_PLAN}")

        def get() -> dict[str, Any]:
            store = self.store()
            active = store.calibrations.active_head()
            # the plan changes only with the poses and the model: pages opened meanwhile share it
            key = (n, queries.marks(store), None if active is None else (active.id, active.values))
            with self._plan_lock:
                cached = self._plans.get(key)
            if cached is not None:
                return cached
            plan = self.ask_daemon(NextRequest(n=n)).model_dump(mode="json")
            total, locations = store.poses.count(), store.poses.location_count()
            r = calibration_readiness(total, locations)  # copies of a pose at one location count once
            plan["readiness"] = {"n_poses": total, "n_locations": locations, "needed": MIN_POSES_TO_CALIBRATE,
                                 "ok": r.ok, "reason": r.reason}
            with self._plan_lock:
                self._plans = {key: plan}
            return plan
        return await self._run(get)

    async def calibrations(self, request: Request) -> Response:
        """``GET /api/calibrations?limit=N&cursor=ID&order=oldest|newest``: one page of calibrations,
        each with its last verification."""
        paging = _paging(request)
        if isinstance(paging, Response):
            return paging

        def get() -> dict[str, Any]:
            store = self.store()
            page = store.calibrations.heads(paging.cursor, paging.limit, paging.newest_first)
            last = store.verifications.last_of([c.id for c in page.rows], nominal=True)
            nominal = last.get(None)
            return {
                "calibrations": [calibration_summary(c, last.get(c.id)) for c in page.rows],
                "nominal_verification": None if nominal is None else {
                    "id": nominal.id, "created_utc": nominal.created_utc, "e_max_mm": nominal.e_max_mm,
                    "l_max_mm": nominal.l_max_mm, "passed": nominal.passed},
                "next_cursor": page.next_cursor, "order": paging.order,
            }
        return await self._run(get)

    async def trend(self, request: Request) -> Response:
        """``GET /api/trend?limit=N``: held-out ΣRMS of the newest ``N`` calibrations, E max and L max of
        the newest ``N`` verifications, oldest first."""
        paging = _paging(request, default_limit=queries.DEFAULT_TREND)
        if isinstance(paging, Response):
            return paging

        def get() -> dict[str, Any]:
            t = queries.trend(self.store(), paging.limit)
            return {"calibrations": [
                        {"id": c.id, "created_utc": c.created_utc, "active": c.active,
                         "holdout_sum_rms_mm": None if c.holdout_sum_rms_m is None else c.holdout_sum_rms_m * 1000}
                        for c in t.calibrations],
                    "verifications": [
                        {"id": v.id, "created_utc": v.created_utc, "calibration_id": v.calibration_id,
                         "e_max_mm": v.e_max_mm, "l_max_mm": v.l_max_mm, "passed": v.passed}
                        for v in t.verifications],
                    "complete": t.complete}
        return await self._run(get)

    async def certificate(self, request: Request) -> Response:
        """``GET /certificate/{id}``: the calibration's report and certificate, one printable page.

        A read: the page shows the certificate number the report's writing issued,
        or that none was issued yet; nothing is written to the database.
        """
        cid = _id_or_error(request.path_params["cid"], "calibration")
        if isinstance(cid, JSONResponse):
            return cid

        def get() -> Response:
            store = self.store()
            cal = _by_id(lambda: store.calibrations.get(cid))
            key = (cal.id, cal.activated_utc, store.certificates.last_number())  # a number issued since: anew
            page = self._certificates.get(key)
            if page is None:
                from daq.nightly.publish import report_page  # matplotlib: only when asked

                page = report_page(store, cal, self.settings)
                self._certificates[key] = page
            return HTMLResponse(page, headers={
                "content-security-policy": "default-src 'none'; style-src 'unsafe-inline'; img-src data:; "
                                           "frame-ancestors 'none'"})
        return await self._run(get)

    # ------------------------------------------------------------ writes (to the daemon)

    async def capture(self, request: Request) -> Response:
        """``POST /api/capture``: the daemon's capture, answered when the arm settled (or not)."""
        try:  # pydantic's own JSON parser: bounded nesting, so a deeply nested body is a 400, never a crash
            body = CaptureBody.model_validate_json(await request.body())
        except ValidationError as err:
            return _bad(f"capture: {_validation_message(err)}")
        who = identity(request)
        capture_id = body.capture_id or uuid.uuid4().hex
        note = capture_note(who, body.operator, body.note)
        # the daemon waits for the arm up to its own settle timeout, never longer than its request maximum
        timeout_s = max(self.settings.settle_timeout_s, self.settings.max_request_timeout_s) + CAPTURE_MARGIN_S

        def run() -> dict[str, Any]:
            req = checked(CaptureRequest, hole=body.hole, height_mm=body.height_mm, elbow=body.elbow,
                          operator=who.login, force=body.force, note=note, purpose=body.purpose)
            client = DaemonClient(self.settings.socket, timeout_s=10.0)
            client.connect()
            with self._pending_lock:
                if capture_id in self._pending:
                    client.close()
                    raise InputError(f"capture {capture_id} is already pending")
                self._pending[capture_id] = (who.login, client)
            try:
                reply = client.send(req, timeout_s=timeout_s)
            finally:
                with self._pending_lock:
                    self._pending.pop(capture_id, None)
                client.close()
            return {**reply.model_dump(mode="json"), "capture_id": capture_id}
        return await self._run(run)

    async def exclude(self, request: Request) -> Response:
        """``POST /api/poses/{id}/exclude`` and ``.../include``: the store's change and its audit row."""
        action = request.path_params["action"]
        if action not in ("exclude", "include"):
            return JSONResponse({"error": {"type": "InputError", "message": f"no such change: {shown(action, 40)}"}},
                                status_code=404)
        pid = _id_or_error(request.path_params["pid"], "pose")
        if isinstance(pid, JSONResponse):
            return pid
        try:
            body = ExcludeBody.model_validate_json(await request.body())
        except ValidationError as err:
            return _bad(f"{action}: {_validation_message(err)}")
        if action == "exclude" and not (body.reason or "").strip():
            return _bad("exclude: a reason is needed (it is kept with the pose and in the audit trail)")

        who = identity(request)

        def change() -> dict[str, Any]:
            store = self.store()
            if action == "exclude":
                _by_id(lambda: store.poses.exclude(pid, str(body.reason), actor=who.login))
            else:
                _by_id(lambda: store.poses.include(pid, actor=who.login, reason=body.reason))
            p = store.poses.get(pid)
            return {"id": p.id, "excluded": p.excluded, "excluded_reason": p.excluded_reason,
                    "excluded_utc": p.excluded_utc}
        return await self._run(change)

    async def cancel(self, request: Request) -> Response:
        """``POST /api/cancel``: cancel a pending capture (nothing of it is stored)."""
        try:
            raw = await request.body()
            body = CancelBody.model_validate_json(raw) if raw.strip() else CancelBody()
        except ValidationError as err:
            return _bad(f"cancel: {_validation_message(err)}")
        login = identity(request).login
        with self._pending_lock:  # only the caller's own captures: never another person's
            clients = {k: c for k, (owner, c) in self._pending.items()
                       if owner == login and body.capture_id in (None, k)}
        sent = [k for k, c in clients.items() if c.send_cancel()]
        return JSONResponse({"cancelled": sent})

    async def me(self, request: Request) -> Response:
        """``GET /api/me``: the login of this token, whether it may release, its pending captures."""
        who = identity(request)
        with self._pending_lock:
            pending = [k for k, (owner, _) in self._pending.items() if owner == who.login]
        return JSONResponse({"login": who.login, "may_release": who.may_release, "pending": pending})

    async def release(self, request: Request) -> Response:
        """``POST /api/calibrations/{id}/release``: the token's login releases it (as ``armcal release``)."""
        who = identity(request)
        if not who.may_release:
            return JSONResponse({"error": {"type": "InputError", "message": (
                f"{who.login} may not release a calibration (armcal web grant {who.login} --release)")}},
                status_code=403)
        cid = _id_or_error(request.path_params["cid"], "calibration")
        if isinstance(cid, JSONResponse):
            return cid
        try:
            body = ReleaseBody.model_validate_json((await request.body()) or b"{}")
        except ValidationError as err:
            return _bad(f"release: {_validation_message(err)}")

        def run() -> dict[str, Any]:
            from daq.nightly.releasing import check_releasable

            store = self.store()
            before = store.calibrations.active()
            cal = store.calibrations.get(cid)
            check_releasable(store, cal)
            store.calibrations.release(cal.id, by=who.login, reason=body.reason)
            cal = store.calibrations.get(cal.id)
            return {"released": cal.id, "released_by": cal.released_by, "released_utc": cal.released_utc,
                    "active": cal.id, "before": None if before is None else before.id, "reason": body.reason}
        return await self._run(run)
