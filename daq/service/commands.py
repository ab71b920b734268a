"""The station service: what the daemon does for each request, and the state it needs.

:class:`StationService` owns the board, the window of recent readings, the
database, the current capture session and the model readings are shown
with; :data:`COMMANDS` maps each request model of :mod:`daq.service.requests`
to the one method that answers it, so the daemon's dispatch is one lookup on
the request's type.  A method returns the reply's ``result``, or a marker the
connection acts on (:class:`Stream`, :class:`CancelPending`,
:class:`CaptureJob`), and raises a project error (a refused capture is a
:class:`armcal.errors.CaptureRefused`) that the daemon turns into a failed
reply.  The request is already validated by its model.

The socket side (:mod:`daq.service.daemon`: listener, clients, queues, idle
timeouts, signals, the watchdog, the delivery of the stream) talks to the
service only through its public methods, and the service to it only through
the two callables it is given (board events to pass on, client figures for
``status``).  The pure decisions (is the arm still, is the tag right, what to
take next) are in :mod:`daq.service.capture`; this module gathers their inputs
and stores the result.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import math
import os
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, TypedDict

import numpy as np

from armcal.errors import CaptureRefused, ConfigError, InputError, Refusal, Remedy, StorageError
from calibrate.arm import ArmModel, reading_uncertainty_m, tip_uncertainty_radius_mm
from calibrate.ik import elbow_of
from calibrate.json_safe import json_safe
from calibrate.kinematics import float3
from calibrate.params import nominal_vector
from calibrate.plan import Candidates, PlanChoice, candidate_poses, plan_from_taken
from calibrate.readiness import calibration_readiness
from calibrate.station import PlateHole, plate_hole
from daq.board.events import LINK_BREAKS, LinkEvent, Reconnected, WrongBoard
from daq.display import shown
from daq.enc3.codec import serial_problem
from daq.service import capture
from daq.service.capture import StableReading
from daq.service.planning import TakenState, model_of, plan_dict, taken_state
from daq.service.replies import (
    BoardIdentity,
    CalibrationStatus,
    CaptureReply,
    EndReply,
    LatestReply,
    LikelyHole,
    ListReply,
    NextReply,
    PlanReply,
    PlanStep,
    PoseStatus,
    PoseSummary,
    Reply,
    SessionReply,
    StatusReply,
    UndoReply,
    is_stale,
)
from daq.service.replies import Reading as ReadingReply
from daq.service.requests import (
    MAX_SUBSCRIBE_HZ,
    MIN_SUBSCRIBE_HZ,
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
from daq.settings import Settings
from daq.store.queries import marks, session_pose_count
from daq.store.storage import PoseRecord, Store, open_store
from daq.store.tables import NewSession

if TYPE_CHECKING:
    from calibrate.encoder_model import EncoderTerms
    from daq.board.driver import BoardDriver
    from daq.enc3.link_stats import Reading
    from daq.store.storage import StoredPose

log = logging.getLogger("armcal.daemon")

WINDOW_S = 10.0  # seconds of readings kept
MODEL_REFRESH_S = 2.0
STATUS_DB_S = 1.0
WARM_PLAN_POSES = 50_000
"""From how many planned poses the daemon plans at start: the sum of the stored poses grows with their
distinct readings, 0.05 s at 1,000 poses, 0.7 s at 50,000 (21,000 distinct) on the shared machine at
load 18 (benchmarks/README.md, bench_scale); a smaller station plans when first asked."""
WARM_PLAN_N = 8
"""The plan made at start: as many poses as the web page asks for (the capture session's ``next``
asks 5; the candidate poses and the sum of the stored poses it reuses are the slow part)."""
"""How long ``status`` reuses the figures it reads from the database (this daemon's own changes show at once)."""
FRESH_AFTER_S = 0.05
MIN_WINDOW_FRACTION = 0.5
"""Board events after which the readings received before them no longer count for a capture."""


@dataclass(frozen=True)
class Stream:
    """Subscribe: the connection follows the reading stream at ``rate_hz`` (already within bounds)."""

    rate_hz: float


@dataclass(frozen=True)
class CancelPending:
    """Cancel: the connection cancels its own pending capture (nothing of it is stored)."""


@dataclass(frozen=True)
class CaptureJob:
    """Capture: ``run(cancel)`` on a thread of its own, so the connection still reads ``cancel``.

    ``cancel`` is set when the client sends ``cancel`` or goes away; ``run``
    returns the reply's result.
    """

    run: Callable[[threading.Event], Reply]


Outcome = Reply | Stream | CancelPending | CaptureJob
"""What a command returns: a reply (a model of :mod:`daq.service.replies`), or a marker the connection acts on."""


@dataclass(frozen=True)
class ClientFigures:
    """What the connection layer tells ``status`` about its clients."""

    clients: int = 0
    subscribers: int = 0
    dropped_events: int = 0


def check_database_folder(db: Path) -> None:
    """Refuse a database folder that anyone but the daemon's user may write
    (:func:`daq.store.guard.folder_problem`: whoever may write the folder may
    move, replace or delete the database under the daemon).

    Raises
    ------
    StorageError
    """
    from daq.store.guard import folder_problem

    problem = folder_problem(db.expanduser().parent, serving=True)
    if problem:
        raise StorageError(problem)


@dataclass(frozen=True)
class Caller:
    """Who sent a request: the peer credentials of its socket (``SO_PEERCRED``).

    ``privileged``: the daemon's own user or root, who may act on any
    operator's session; anyone else acts on their own sessions only.
    """

    uid: int
    login: str
    privileged: bool = False

    @classmethod
    def of_uid(cls, uid: int) -> Caller:
        import pwd

        try:
            login = pwd.getpwuid(uid).pw_name
        except KeyError:
            login = f"uid {uid}"
        return cls(uid, login, uid in (0, os.geteuid()))


SERVICE = Caller.of_uid(os.geteuid())
"""The daemon itself (its first session, requests made in the same process)."""


BoardEventSink = Callable[[LinkEvent], None]
"""Called with each board event's record, after the service has counted and logged it."""


class ReadinessFields(TypedDict):
    """Whether a calibration can be made of the poses stored, and why not: fields of several replies."""

    calibration_possible: bool
    calibration_reason: str


class TemperatureFields(TypedDict):
    """The session's temperature and what is wrong with it: fields of several replies."""

    temperature_c: float | None
    temperature_warning: str | None


@dataclass(frozen=True)
class StatusFromDatabase:
    """What ``status`` reads from the database (:meth:`StationService._status_database`): the
    poses and the calibration in service, as the reply has them."""

    poses: PoseStatus
    calibration: CalibrationStatus | None


def readiness_fields(n_poses: int, n_locations: int | None = None) -> ReadinessFields:
    """``calibration_possible`` and ``calibration_reason``: the one rule's answer (copies of a
    pose at one location count once)."""
    r = calibration_readiness(n_poses, n_locations)
    return {"calibration_possible": r.ok, "calibration_reason": r.reason}


def settle_hint(settings: Settings, reason: capture.Unsettled | None) -> str:
    """What to do when a joint's counts keep spreading past the settle tolerance (the
    remedy, :attr:`Remedy.SETTLE_TOLERANCE`, follows it)."""
    if reason is None or reason.code is not capture.UnsettledCode.MOVED:
        return ""
    return (
        f" (settle tolerance {settings.settle_tolerance_counts} count(s) over {settings.settle_s:g} s): "
        f"rest the tip firmly and let go of the links"
    )


def _cancelled() -> CaptureRefused:
    return CaptureRefused("capture cancelled: nothing stored", {"reason": Refusal.CANCELLED})


@dataclass(frozen=True)
class ServedModel:
    """The model the daemon measures with: the active calibration's 15 values (or the nominal arm's),
    its name, the tag tolerance (m), its covariance (None: the prior, as armcal measure) and its
    encoder terms (the live tip, a capture's position and a seating's are measured with them)."""

    params15: np.ndarray
    name: str
    tolerance_m: float
    covariance: np.ndarray | None = None
    encoder: EncoderTerms | None = None


class StationService:
    """The station behind the daemon's socket: board, readings, database, session, model.

    Parameters
    ----------
    settings : Settings
        Port, baud, rate, database, settle and tag tolerances, station.
    driver_factory : callable, optional
        ``driver_factory(port, baud=, link=, on_sample=, on_event=)``
        returning a :class:`daq.board.driver.BoardDriver`-like object (tests).
    on_board_event : callable, optional
        ``on_board_event(event)`` for each board event's record (the daemon passes
        it on to the clients that follow the stream).
    client_figures : callable, optional
        ``client_figures()`` -> :class:`ClientFigures` for ``status``.

    Threads: the driver's reading thread calls :meth:`on_reading` and
    :meth:`on_board_event`; any client thread calls :meth:`handle`.  Captures,
    undos and session changes are serialised by :attr:`capture_lock`.
    """

    def __init__(self, settings: Settings, driver_factory: Callable[..., BoardDriver] | None = None,
                 on_board_event: BoardEventSink | None = None,
                 client_figures: Callable[[], ClientFigures] | None = None):
        self.settings = settings
        self.station = settings.station
        self.capture_lock = threading.Lock()
        self.stopping = threading.Event()  # set: a capture waiting for the arm gives up
        self.store: Store | None = None
        self.driver: BoardDriver | None = None
        self.session_id: int | None = None
        self.session_operator: str | None = None
        self.session_login: str | None = None  # who started the current session (peer credentials)
        self.wrong_board: WrongBoard | None = None  # a different board answers at the port (not read)
        self.session_temperature_c: float | None = None
        self.capture_stopped: str | None = None  # why captures are refused for good (the database is gone)
        self.board_events: collections.Counter[str] = collections.Counter()
        self.started_monotonic = time.monotonic()
        self._driver_factory = driver_factory
        self._board_event_sink = on_board_event
        self._client_figures = client_figures or ClientFigures
        self._readings: collections.deque[Reading] = collections.deque(
            maxlen=int(WINDOW_S * settings.rate_hz) + 16)
        self._readings_lock = threading.Lock()
        # host monotonic time of the last break in the stream: readings up to it never settle a capture
        self._link_break_s: float | None = None
        self._model_cache: tuple[float, ServedModel] | None = None
        # status's database part: (monotonic time, changes counted when read, the part)
        self._status_db: tuple[float, int, StatusFromDatabase] | None = None
        self._db_changes = 0  # this service's writes (captures, undos, sessions): each makes that part old
        # the plan: what the station's poses give it, brought up to date at each ``next``, and the last plan
        self._plan_lock = threading.Lock()
        self._taken_state: TakenState | None = None
        self._last_plan: tuple[tuple[Any, ...], NextReply] | None = None
        self._candidates: tuple[tuple[float, ...], Candidates] | None = None

    # ------------------------------------------------------------ lifecycle

    def open_board(self) -> None:
        """Open the board and start its stream (readings go to the window)."""
        from daq.board.driver import BoardDriver, LinkSettings

        factory = self._driver_factory or BoardDriver
        port = self.settings.port
        if not port:
            raise ConfigError("no board port is configured")
        self.driver = factory(
            port, baud=self.settings.baud, link=LinkSettings(rate_hz=self.settings.rate_hz),
            on_sample=self.on_reading, on_event=self.on_board_event,
        )
        self.driver.open()
        self.driver.start()

    def open_database(self) -> None:
        """Open (or create) the station's database."""
        check_database_folder(Path(self.settings.db))
        store = open_store(self.settings.db, serving=True)
        try:
            store.serve_exclusively()
        except StorageError:
            store.close()
            raise
        self.store = store

    def stop(self) -> None:
        """A capture waiting for the arm stops waiting (and is refused): the daemon is stopping."""
        self.stopping.set()

    def close(self) -> None:
        """Close the board, end the current session, close the database (each only once)."""
        self.stop()
        if self.driver is not None:
            steps = ("stop", "close") if getattr(self.driver, "connected", False) else ("close",)
            for step in steps:
                try:
                    getattr(self.driver, step)()
                except Exception as err:  # noqa: BLE001 - logged; the store must still close after it
                    log.warning("board %s failed while stopping: %s", step, err)
            self.driver = None
        if self.store is not None:
            # a capture in flight stops waiting (stopping) or finishes its commit first
            locked = self.capture_lock.acquire(timeout=10.0)
            try:
                if self.session_id is not None:
                    try:
                        self.store.sessions.end(self.session_id)
                        log.info("session %s ended", self.session_id)
                    except StorageError as err:
                        log.error("session %s end not stored: %s", self.session_id, err)
                    self.session_id = None
                self.store.close()
                self.store = None
            finally:
                if locked:
                    self.capture_lock.release()

    # ------------------------------------------------------------ the board

    def on_reading(self, reading: Reading) -> None:
        """Keep one reading in the window (the driver's thread)."""
        with self._readings_lock:
            self._readings.append(reading)

    def on_board_event(self, event: LinkEvent) -> None:
        """Count and log a board event, mark a break in the stream, pass it on."""
        if type(event) in LINK_BREAKS:
            self._link_break_s = time.monotonic()
        if isinstance(event, WrongBoard):
            self.wrong_board = event
        elif isinstance(event, Reconnected):
            self.wrong_board = None
        self.board_events[event.kind] += 1
        level = logging.INFO if isinstance(event, Reconnected) else logging.WARNING
        log.log(level, "board %s %s", event.kind, " ".join(f"{k}={v}" for k, v in event.detail().items()))
        if self._board_event_sink is not None:
            self._board_event_sink(event)

    def snapshot(self, n: int) -> list[Reading]:
        """The last ``n`` readings, oldest first."""
        with self._readings_lock:
            k = len(self._readings)
            return [self._readings[i] for i in range(max(0, k - n), k)]

    def last_reading(self) -> Reading | None:
        """The last reading received, or None before the first."""
        last = self.snapshot(1)
        return last[-1] if last else None

    def board_info(self) -> BoardIdentity:
        """The board's identity (serial, firmware, ...), or ``{}`` before it answered."""
        info = getattr(self.driver, "info", None)
        if info is None:
            return {}
        out = json_safe(info)
        out["firmware"] = getattr(info, "firmware", None)
        return out

    # ------------------------------------------------------------ the model

    def current_model(self, refresh: bool = False) -> ServedModel:
        """The active calibration, or the nominal arm (:class:`ServedModel`, one record: a
        calibration activated meanwhile never mixes one's parameters with another's terms)."""
        cached = self._model_cache
        now = time.monotonic()
        if cached and not refresh and now - cached[0] < MODEL_REFRESH_S:
            return cached[1]
        cal = self._db().calibrations.active_head()  # without the ids of the poses it was fitted to
        s = self.settings
        if cal is not None:
            model = ServedModel(np.asarray(cal.values, float), f"calibration {cal.id}", s.tag_tolerance_mm / 1000.0,
                                cal.record.fit.covariance_matrix, cal.record.fit.encoder)
        else:
            model = ServedModel(nominal_vector(self.station), "nominal", s.tag_tolerance_nominal_mm / 1000.0)
        self._model_cache = (now, model)
        return model

    def _angles_deg(self, params15: np.ndarray, counts: Sequence[int], encoder: EncoderTerms | None = None) -> np.ndarray:
        return ArmModel.of(params15, self.station, encoder).angles_deg(counts)

    def reading_reply(self, r: Reading) -> ReadingReply:
        """A reading as ``latest`` and the ``reading`` events send it (:meth:`reading_dict`, typed)."""
        return ReadingReply.model_validate(self.reading_dict(r))

    def reading_dict(self, r: Reading) -> dict[str, Any]:
        """A reading as the protocol sends it, with angles and tip from the current model.

        ``age_s`` is how long ago it reached the host; one older than the station's
        ``reading_fresh_s`` is ``stale`` and carries its counts but no angles, tip or elbow.
        """
        served = self.current_model()
        age_s = round(time.monotonic() - float(r.host_monotonic_s), 3)
        stale = is_stale(age_s, self.settings.reading_fresh_s)
        out: dict[str, Any] = {
            "seq": int(r.seq), "t_us": int(r.t_us), "flags": int(r.flags),
            "words": [int(w) for w in r.words], "counts": [int(c) for c in r.counts],
            "valid": [bool(v) for v in r.valid], "reasons": list(r.reasons),
            "warnings": [bool(w) for w in r.warnings], "host_utc": r.host_utc,
            "host_monotonic_s": float(r.host_monotonic_s),
            "age_s": age_s, "stale": stale, "fresh_limit_s": self.settings.reading_fresh_s, "model": served.name,
            "angles_deg": None, "tip_m": None, "elbow": None, "tip_u_mm": None,
        }
        if all(r.valid) and not stale:  # a stale reading is not where the arm is: no angles, no tip
            arm = ArmModel.of(served.params15, self.station, served.encoder)
            ang = arm.angles_deg(r.counts)
            out["angles_deg"] = [round(float(a), 4) for a in ang]
            out["tip_m"] = [round(float(v), 6) for v in arm.tip_from_angles_m(ang)]
            out["elbow"] = str(elbow_of(ang))
            u_cal, u_q = reading_uncertainty_m(arm, r.counts, served.covariance, self.station)
            out["tip_u_mm"] = round(tip_uncertainty_radius_mm(u_cal, u_q), 3)
        return out

    # ------------------------------------------------------------ the database and sessions

    def _db(self) -> Store:
        if self.store is None:
            raise StorageError("the database is not open")
        return self.store

    def new_session(self, operator: str | None, temperature_c: float | None = None,
                    caller: Caller = SERVICE) -> int:
        """Start a capture session for ``operator``, then end the previous one (if any).

        ``temperature_c`` (°C) is stored with it; None takes the station's
        configured temperature (none when not configured).  The session records
        the caller's login (its peer credentials); the operator is the name
        given, shown beside it (the login when none is given).  The new session
        is started first: if that fails, the current one goes on.
        """
        store = self._db()
        info = getattr(self.driver, "info", None)  # the board's INFO, None before it answered
        if temperature_c is None:
            temperature_c = self.station.environment.temperature_c
        operator = operator or (None if caller is SERVICE else caller.login)
        new_id = store.sessions.start(NewSession(
            operator=operator, board_serial=None if info is None else str(info.serial),
            firmware=None if info is None else info.firmware,
            station_json=self.station.model_dump_json(), probe_id=self.station.probe.id,
            probe_length_m=self.station.probe.nominal_length_m(self.station.arm), temperature_c=temperature_c,
            login=caller.login))
        old_id, self.session_id, self.session_operator = self.session_id, new_id, operator
        self._db_changes += 1
        self.session_temperature_c = temperature_c
        self.session_login = caller.login
        log.info("session %s started operator=%s login=%s temperature_c=%s", new_id, operator, caller.login,
                 temperature_c)
        if old_id is not None:
            store.sessions.end(old_id)
            log.info("session %s ended", old_id)
        return new_id

    def check_database(self) -> None:
        """Stop capturing (with a line in the journal) as soon as the database file is gone."""
        store = self.store
        if store is None or self.capture_stopped is not None:
            return
        try:
            store.check_file()
        except StorageError:
            self._stop_capturing_if_gone()

    def store_failed(self, cmd: str | None, req: Request | None, err: BaseException) -> None:
        """Log a refused or failed store with its reason; stop capturing when the database is gone."""
        what = ""
        if isinstance(req, CaptureRequest):
            what = f" hole={req.hole} height_mm={req.height_mm:g}"
        log.error("%s not stored session=%s%s: %s", cmd, self.session_id, what, err)
        self._stop_capturing_if_gone()

    def _stop_capturing_if_gone(self) -> None:
        gone = getattr(self.store, "gone", None)
        if gone and self.capture_stopped is None:
            self.capture_stopped = (
                f"{gone}; capturing stopped: nothing more is stored until armcal serve is restarted"
            )
            log.error("capturing stopped: %s; nothing more is stored until armcal serve is restarted", gone)

    def _refuse_if_stopped(self) -> None:
        """Refuse any store once the database file is gone (the daemon then stops capturing)."""
        self.check_database()  # before waiting for the arm: the commit would be refused anyway
        if self.capture_stopped:
            raise StorageError(self.capture_stopped)

    def _taken(self, session_id: int | None = None, purpose: str | None = "calibration") -> list[capture.Tag]:
        sid = self.session_id if session_id is None else session_id
        if sid is None:  # no session open (the last one was ended)
            return []
        poses = self._db().poses.rows(session_id=sid, purpose=purpose)
        return [(p.hole, p.height_mm, p.elbow) for p in poses
                if p.hole and p.height_mm is not None and p.elbow]

    def _station_taken(self, hole: str, height_mm: float) -> list[capture.TakenTag]:
        """Tags and ids of the station's non-excluded poses (all sessions) at this hole and height.

        One indexed look-up: a capture's cost does not grow with the station's size.
        A hole that is not on the plate has none (the tag check then says why).
        """
        try:
            where = plate_hole(self.station.plate, hole, height_mm)
        except InputError:
            return []
        return list(self._db().poses.tags_at(where.label, where.height_mm))

    def _check_board(self) -> None:
        """Refuse a pose from a board that is not the station's (one database, one arm, one board).

        The first board that serves the station is recorded; a capture from
        another one (a board swapped in, a second arm on the same file) is
        refused naming both.
        """
        wrong = self.wrong_board
        if wrong is not None:
            raise CaptureRefused(
                f"a different board answers at {shown(wrong.port)}: serial {shown(wrong.serial)}, "
                f"not {shown(wrong.expected)}; its readings are not taken: nothing stored",
                {"reason": Refusal.WRONG_BOARD, "board_serial": wrong.serial, "station_board": wrong.expected})
        info = getattr(self.driver, "info", None)
        if info is None:
            return
        serial = str(info.serial)
        problem = serial_problem(serial)
        if problem:
            raise CaptureRefused(
                f"the board answering cannot be identified: its serial {shown(serial)} is {problem}: nothing "
                "stored; one database belongs to one arm and board, told by the board's serial",
                {"reason": Refusal.UNIDENTIFIED_BOARD, "board_serial": serial})
        station_serial, first_utc = self._db().board.claim(str(serial))
        if station_serial != serial:
            raise CaptureRefused(
                f"the board answering is {shown(serial)}, not this station's board {shown(station_serial)} "
                f"(its poses since {first_utc}): nothing stored; one database belongs to one arm and board",
                {"reason": Refusal.WRONG_BOARD, "board_serial": serial, "station_board": station_serial})

    def _check_own(self, sid: int, caller: Caller, what: str) -> None:
        """Refuse ``what`` on another login's session, unless the caller is the daemon's user or root."""
        if caller.privileged:
            return
        owner = self._db().sessions.get(sid).login
        if owner is not None and owner != caller.login:
            raise CaptureRefused(
                f"session {sid} is {shown(owner)}'s: {caller.login} may {what} only in a session of their own",
                {"reason": Refusal.NOT_YOUR_SESSION, "session_id": sid, "owner": owner})

    def _session_of(self, req: UndoRequest | ListRequest | PlanRequest | EndRequest) -> int:
        """The capture session a request names (``session_id``), else the current one.

        A client that started its own session names it, so that another client
        starting a session meanwhile (``armcal capture --operator``) does not
        make its ``undo`` take back someone else's pose.
        """
        sid = req.session_id
        if sid is None:
            if self.session_id is None:
                raise InputError("no capture session is open: the next capture starts one")
            return self.session_id
        if self._db().sessions.get(sid).source != "capture":
            raise InputError(f"session {sid} is an import, not a capture session")
        return sid

    # ------------------------------------------------------------ the commands

    def handle(self, req: Request, caller: Caller = SERVICE) -> Outcome:
        """Answer one validated request: the handler :data:`COMMANDS` names for its model.

        ``caller`` is who sent it (the socket's peer credentials): captures
        record it, undo and end act on the caller's own sessions only.
        """
        handler = COMMANDS[type(req)]
        if type(req) in CALLER_COMMANDS:
            return handler(self, req, caller)
        return handler(self, req)

    def wait_stable(self, timeout_s: float, cancel: threading.Event | None = None,
                    asked_s: float | None = None) -> capture.StableReading:
        """Wait until the settle window is stable; refuse with the reason at the timeout.

        The window must end with a reading received at least
        :data:`FRESH_AFTER_S` (or three sample periods) after the request, so a
        capture never rests only on what the board latched before it was asked.
        ``cancel`` set by the client stops the wait: the capture is refused as
        cancelled.
        """
        s = self.settings
        asked = time.monotonic()
        deadline = asked + timeout_s
        # readings already on their way when the request came may predate it: wait a little past them
        fresh_after = asked + max(FRESH_AFTER_S, 3.0 / s.rate_hz)
        max_gap_s = max(0.25, 5.0 / s.rate_hz)
        keep = int((s.settle_s + 1.0) * s.rate_hz) + 8
        # the window is enforced in count as well as in time: at least half the readings the rate promises
        min_readings = math.ceil(s.settle_s * s.rate_hz * MIN_WINDOW_FRACTION)
        while True:
            snapshot = self.snapshot(keep)
            judged = capture.stable_reading(
                snapshot, time.monotonic(), s.settle_s, max_gap_s=max_gap_s,
                fresh_after_s=self._link_break_s, min_readings=min_readings,
                tolerance_counts=s.settle_tolerance_counts,
            )
            if isinstance(judged, capture.StableReading):
                if judged.host_monotonic_s > fresh_after:
                    return judged
                reason = capture.Unsettled(capture.UnsettledCode.STALE,
                                           "no reading from the board since the capture was asked")
            else:
                reason = judged
            if cancel is not None and cancel.is_set():
                raise _cancelled()
            if time.monotonic() >= deadline or self.stopping.is_set():
                hint = settle_hint(s, reason)
                raise CaptureRefused(
                    f"the arm did not settle within {timeout_s if asked_s is None else asked_s:g} s: "
                    f"{reason}{hint}",
                    {"reason": Refusal.NOT_SETTLED, "why": str(reason), "settle_tolerance_counts": s.settle_tolerance_counts},
                    remedy=Remedy.SETTLE_TOLERANCE if hint else None,
                )
            time.sleep(0.05)

    def capture(self, req: CaptureRequest, caller: Caller = SERVICE) -> CaptureJob:
        """A capture runs on a thread of its own (:meth:`capture_now`), cancellable meanwhile."""
        return CaptureJob(lambda cancel: self.capture_now(req, cancel, caller))

    def capture_now(self, req: CaptureRequest, cancel: threading.Event | None = None,
                    caller: Caller = SERVICE) -> CaptureReply:
        """Check the tag, wait for a stable reading, check it against the hole, store it.

        Duplicates are checked against the whole station (every session);
        ``force`` repeats one on purpose.  ``cancel`` (set when the client
        sends ``cancel`` or disconnects) refuses the capture as cancelled up to
        the moment the pose is committed: a cancelled capture is never stored.

        A capture naming another operator than the current session's is checked
        against an empty session, and the new session is started only once the
        pose is accepted: a refused capture starts and ends no session.
        """
        s = self.settings
        timeout_s = s.settle_timeout_s if req.settle_timeout_s is None else req.settle_timeout_s
        if timeout_s > s.max_request_timeout_s:
            raise InputError(
                f"settle_timeout_s {timeout_s:g} is more than this daemon's maximum of "
                f"{s.max_request_timeout_s:g} s (max_request_timeout_s)"
            )
        height, elbow, force, operator = req.height_mm, req.elbow, req.force, req.operator
        asked, asked_s = time.monotonic(), timeout_s
        # the capture waits for another one at most its own timeout, lock and settling together
        if not self.capture_lock.acquire(timeout=timeout_s):
            raise CaptureRefused(
                f"another capture (or an undo or a session change) was still under way after {timeout_s:g} s: "
                "nothing stored; try again", {"reason": Refusal.BUSY})
        with _held(self.capture_lock):
            timeout_s = max(0.0, timeout_s - (time.monotonic() - asked))
            self._refuse_if_stopped()
            store = self._db()
            self._check_board()
            # a capture by another login, naming another operator or another temperature goes into a
            # session of its own
            switch = (self.session_id is None or (operator is not None and operator != self.session_operator)
                      or (req.temperature_c is not None and req.temperature_c != self.session_temperature_c)
                      or (caller is not SERVICE and caller.login != self.session_login))
            # duplicates are checked against the whole station; a verification may repeat a location
            # (repeats feed the articulation test)
            taken: list[capture.TakenTag] = (self._station_taken(req.hole, height)
                                             if req.purpose == "calibration" else [])
            target = capture.check_tag(self.station.plate, req.hole, height, elbow, [] if force else taken)
            stable = self.wait_stable(timeout_s, cancel, asked_s)
            served = self.current_model(refresh=True)
            params, model, tolerance_m = served.params15, served.name, served.tolerance_m
            angles_model = self._angles_deg(params, stable.counts, served.encoder)
            seen_elbow: Literal["up", "down"] = "up" if elbow_of(angles_model) == "up" else "down"
            check = capture.check_position(self.station, params, stable.counts, target, tolerance_m, model,
                                           margin_m=s.tag_nearer_margin_mm / 1000.0, encoder=served.encoder)
            decision = capture.decide_capture(capture.CaptureFacts(
                target=target, elbow_tagged=elbow, elbow_seen=seen_elbow, force=force, taken=taken, position=check))
            if not decision.stored:
                raise decision.refused()
            elbow, forced = decision.elbow, decision.forced
            likely = capture.likely_hole(check)
            if cancel is not None and cancel.is_set():  # the last moment a cancel can still win
                raise _cancelled()
            if switch:
                self.new_session(operator if operator is not None else self.session_operator, req.temperature_c,
                                 caller)
            rec = self._pose_record(req, target, elbow, stable, forced)
            pid = store.poses.add(rec)  # committed before the reply says stored
            self._db_changes += 1
            pose = store.poses.get(pid)
        _log_capture(pose, check)
        n_session = session_pose_count(store, self.session_id, purpose=None)
        total = store.poses.count()
        return CaptureReply(
            pose=pose, predicted_tip_m=float3(check.tip_m),
            distance_mm=round(check.distance_m * 1e3, 3), model=model, likely=LikelyHole.model_validate(likely),
            session_id=self.session_id, session_poses=n_session, pose_count=total,
            **readiness_fields(total, store.poses.location_count()), purpose=req.purpose,
            verification_count=store.poses.count(purpose="verification"),
            **self._temperature_fields(),
        )

    def _pose_record(self, req: CaptureRequest, target: PlateHole, elbow: Literal["up", "down"],
                     stable: StableReading, forced: Sequence[str]) -> PoseRecord:
        """The pose as stored: the hole's target, the stable reading (counts, words, nominal angles,
        its window's spreads), whether it was forced and why, in the current session."""
        nominal = nominal_vector(self.station)
        angles_nominal = self._angles_deg(nominal, stable.counts)
        return PoseRecord(
            session_id=self.session_id, hole=target.label, height_mm=target.height_mm,
            x_m=target.x_m, y_m=target.y_m, z_m=target.z_m, elbow=elbow,
            count1=stable.counts[0], count2=stable.counts[1], count3=stable.counts[2],
            word1=stable.words[0], word2=stable.words[1], word3=stable.words[2],
            angle1_deg=float(angles_nominal[0]), angle2_deg=float(angles_nominal[1]),
            angle3_deg=float(angles_nominal[2]),
            status="forced: " + "; ".join(forced) if forced else "ok",
            t_us=stable.t_us, host_utc=stable.host_utc, host_monotonic_s=stable.host_monotonic_s,
            window_n=stable.window_n, window_spread_counts=stable.spread_counts,
            spread1_counts=stable.joint_spreads_counts[0], spread2_counts=stable.joint_spreads_counts[1],
            spread3_counts=stable.joint_spreads_counts[2], sd1_counts=stable.joint_sd_counts[0],
            sd2_counts=stable.joint_sd_counts[1], sd3_counts=stable.joint_sd_counts[2],
            forced=bool(forced), note=req.note, purpose=req.purpose,
        )

    def seat(self, req: SeatRequest, caller: Caller = SERVICE) -> CaptureJob:
        """A seating in a bar's end runs on a thread of its own, as a capture does (:meth:`seat_now`)."""
        return CaptureJob(lambda cancel: self.seat_now(req, cancel, caller))

    def seat_now(self, req: SeatRequest, cancel: threading.Event | None = None,
                 caller: Caller = SERVICE) -> CaptureReply:
        """Wait for a stable reading with the tip in the named end of a configured bar, check it is
        near where the position puts that end (:data:`capture.SEAT_TOLERANCE_MM`), store it as a
        verification pose (a repeat is a repeated seating: the repeatability)."""
        from daq.settings import artefact_named

        target = capture.seat_target(self.station, artefact_named(self.settings, req.artefact), req.position, req.end)
        s = self.settings
        timeout_s = s.settle_timeout_s if req.settle_timeout_s is None else req.settle_timeout_s
        if timeout_s > s.max_request_timeout_s:
            raise InputError(f"settle_timeout_s {timeout_s:g} is more than this daemon's maximum of "
                             f"{s.max_request_timeout_s:g} s (max_request_timeout_s)")
        if not self.capture_lock.acquire(timeout=timeout_s):
            raise CaptureRefused(f"another capture was still under way after {timeout_s:g} s: nothing stored; "
                                 "try again", {"reason": Refusal.BUSY})
        with _held(self.capture_lock):
            self._refuse_if_stopped()
            store = self._db()
            self._check_board()
            stable = self.wait_stable(timeout_s, cancel, timeout_s)
            served = self.current_model(refresh=True)
            params, model, encoder = served.params15, served.name, served.encoder
            seen: Literal["up", "down"] = ("up" if elbow_of(self._angles_deg(params, stable.counts, encoder)) == "up"
                                           else "down")
            tip, dist, why = capture.seat_problem(self.station, params, stable.counts, target,
                                                  capture.SEAT_TOLERANCE_MM / 1000.0, encoder)
            if req.elbow is not None and req.elbow != seen:
                why = why or f"the arm is elbow {seen}, not elbow {req.elbow} as tagged"
            if why and not req.force:
                raise CaptureRefused(why, {"reason": Refusal.POSITION, "distance_mm": round(dist * 1e3, 2)},
                                     remedy=Remedy.FORCE)
            if cancel is not None and cancel.is_set():
                raise _cancelled()
            if (self.session_id is None or (req.operator is not None and req.operator != self.session_operator)
                    or (req.temperature_c is not None and req.temperature_c != self.session_temperature_c)):
                self.new_session(req.operator or self.session_operator, req.temperature_c, caller)
            x, y, z = target.end_m
            rec = PoseRecord(session_id=self.session_id, x_m=x, y_m=y, z_m=z, elbow=req.elbow or seen,
                             count1=stable.counts[0], count2=stable.counts[1], count3=stable.counts[2],
                             word1=stable.words[0], word2=stable.words[1], word3=stable.words[2],
                             status=f"forced: {why}" if why else "ok", t_us=stable.t_us, host_utc=stable.host_utc,
                             host_monotonic_s=stable.host_monotonic_s, window_n=stable.window_n,
                             window_spread_counts=stable.spread_counts, forced=bool(why), note=req.note,
                             purpose="verification", artefact=target.artefact, artefact_position=target.position,
                             artefact_end=target.end)
            pose = store.poses.get(store.poses.add(rec))
            self._db_changes += 1
        near = capture.nearest_holes(self.station.plate, tip)[0]
        total = store.poses.count()
        return CaptureReply(
            pose=pose, predicted_tip_m=tip, distance_mm=round(dist * 1e3, 3), model=model,
            likely=LikelyHole(hole=near.hole.label, height_mm=near.hole.height_mm,
                              distance_mm=round(near.distance_m * 1e3, 2)),
            session_id=self.session_id, session_poses=len(self._taken(purpose=None)), pose_count=total,
            **readiness_fields(total, store.poses.location_count()), purpose="verification",
            verification_count=store.poses.count(purpose="verification"), **self._temperature_fields(),
        )

    def _temperature_fields(self) -> TemperatureFields:
        """The session's temperature and, when it is outside the station's allowed range, why."""
        t = self.session_temperature_c
        return {"temperature_c": t,
                "temperature_warning": None if t is None else self.station.environment.outside(t)}

    def cancel(self, req: CancelRequest) -> CancelPending:
        """Cancel this connection's pending capture: the connection holds it, so it acts."""
        return CancelPending()

    def subscribe(self, req: SubscribeRequest) -> Stream:
        """Follow the reading stream at the asked rate, brought within the daemon's bounds."""
        return Stream(min(max(req.rate_hz, MIN_SUBSCRIBE_HZ), MAX_SUBSCRIBE_HZ))

    def undo(self, req: UndoRequest, caller: Caller = SERVICE) -> UndoReply:
        """Exclude the last pose of this session that is not already excluded (soft delete).

        Only in the caller's own session (unless the caller is the daemon's
        user or root); every undo is a line in the journal.
        """
        with self.capture_lock:
            self._refuse_if_stopped()
            store = self._db()
            sid = self._session_of(req)
            self._check_own(sid, caller, "undo")
            poses = store.poses.rows(session_id=sid, purpose=None)
            if not poses:
                raise CaptureRefused("nothing to undo: no pose stored in this session",
                                     {"reason": Refusal.NOTHING_TO_UNDO})
            last = poses[-1]
            store.poses.exclude(last.id, req.reason or "undone by the operator",
                               actor=self.session_operator or "capture session")
            self._db_changes += 1
            pose = store.poses.get(last.id)
            log.info("pose %s undone session=%s by=%s reason=%s", last.id, sid, caller.login,
                     req.reason or "undone by the operator")
        return UndoReply(pose=pose, session_poses=len(poses) - 1, pose_count=store.poses.count())

    def list_poses(self, req: ListRequest) -> ListReply:
        """The poses of this session (undone ones marked), counts and suggestions."""
        store = self._db()
        sid = self._session_of(req)
        poses = store.poses.rows(include_excluded=True, session_id=sid, purpose=None)
        rows = tuple(
            PoseSummary(id=p.id, hole=p.hole, height_mm=p.height_mm, elbow=p.elbow, counts=p.counts,
                        forced=p.forced, excluded=p.excluded, created_utc=p.created_utc, purpose=p.purpose)
            for p in poses
        )
        total = store.poses.count()
        return ListReply(session_id=sid, operator=store.sessions.get(sid).operator, poses=rows,
                         session_poses=sum(not p.excluded for p in poses), pose_count=total,
                         **readiness_fields(total, store.poses.location_count()))

    def next_poses(self, req: NextRequest) -> NextReply:
        """The poses to take next, planned from every pose of the station and its model."""
        store = self._db()
        with self._plan_lock:
            params, model = model_of(store, self.station)
            state = taken_state(store, self.station, params, self._taken_state)
            self._taken_state = state
            key = (state.marks, state.params15, req.n)
            if self._last_plan is not None and self._last_plan[0] == key:
                return self._last_plan[1]
            if self._candidates is None or self._candidates[0] != state.params15:  # the plate as this arm reaches it
                self._candidates = (state.params15, candidate_poses(self.station, params))
            plan = plan_from_taken(self.station, params, state.taken, PlanChoice(req.n, self._candidates[1]))
            reply = NextReply.model_validate(json_safe(plan_dict(plan, model)))
            self._last_plan = (key, reply)
            return reply

    def warm_plan(self) -> None:
        """Plan once at start (a thread of its own) on a station of :data:`WARM_PLAN_POSES` or more,
        so that the first page to ask has it at once: the sum of every stored pose is the slow part."""
        try:
            if marks(self._db()).planned_poses < WARM_PLAN_POSES:
                return
            self.next_poses(NextRequest(n=WARM_PLAN_N))
        except Exception as err:  # noqa: BLE001 - a plan that fails here is made (or refused) when asked
            log.info("no plan made at start: %s", err)

    def _weak_locations(self) -> list[tuple[str, float]]:
        """Where the active calibration predicts its length error largest (none without one)."""
        from calibrate.worst_case import weak_locations

        cal = self._db().calibrations.active_head()
        cov = None if cal is None else cal.record.fit.covariance_matrix
        if cal is None or cov is None:
            return []
        return weak_locations(np.asarray(cal.values, float), cov, self.station)

    def plan(self, req: PlanRequest) -> PlanReply:
        """The verification plan, and which of its poses this session has not taken yet."""
        plan = capture.verification_plan(self.station, self._weak_locations())
        left = capture.plan_remaining(plan, self._taken(self._session_of(req), purpose="verification"))

        def step(s: capture.Suggestion) -> PlanStep:
            return PlanStep.model_validate({"hole": s.hole, "height_mm": s.height_mm, "elbow": s.elbow, "why": s.why})

        return PlanReply(plan=tuple(step(s) for s in plan), remaining=tuple(step(s) for s in left))

    def session(self, req: SessionRequest, caller: Caller = SERVICE) -> SessionReply:
        """Start a new capture session (for an operator, as the caller's login)."""
        with self.capture_lock:
            self._refuse_if_stopped()
            sid = self.new_session(req.operator, req.temperature_c, caller)
        return SessionReply(session_id=sid, operator=self.session_operator, **self._temperature_fields())

    def end(self, req: EndRequest, caller: Caller = SERVICE) -> EndReply:
        """End a capture session (the operator quit); the next capture starts a new one."""
        with self.capture_lock:
            sid = self._session_of(req)
            self._check_own(sid, caller, "end a session")
            self._db().sessions.end(sid)
            self._db_changes += 1
            log.info("session %s ended by %s", sid, caller.login)
            if sid == self.session_id:
                self.session_id = None
                self.session_operator = None
                self.session_login = None
                self.session_temperature_c = None
        return EndReply(session_id=sid, ended=True)

    def latest(self, req: LatestRequest) -> LatestReply:
        """The last reading received from the board."""
        last = self.last_reading()
        if last is None:
            raise InputError("no reading from the board yet")
        return LatestReply(reading=self.reading_reply(last))

    def _status_database(self) -> StatusFromDatabase:
        """What ``status`` reads from the database: at most :data:`STATUS_DB_S` old.

        Many viewers poll ``status``; reading the poses and the calibration for
        each of them made every answer wait on the database and on the capture's
        commit.  A capture, undo or session change through this service drops
        the copy, so its own changes show at once; another process's (an
        import, the nightly job) within :data:`STATUS_DB_S`.
        """
        now, changes = time.monotonic(), self._db_changes
        cached = self._status_db
        if cached is not None and cached[1] == changes and now - cached[0] < STATUS_DB_S:
            return cached[2]
        store = self._db()
        cal = store.calibrations.active_head()
        total = store.poses.count()
        part = StatusFromDatabase(
            poses=PoseStatus(stored=total, session=session_pose_count(store, self.session_id),
                             **readiness_fields(total, store.poses.location_count())),
            calibration=None if cal is None else CalibrationStatus(
                id=cal.id, created_utc=cal.created_utc, method=cal.method, param_set=cal.param_set,
                n_poses=cal.n_poses, holdout_sum_rms_m=cal.holdout_sum_rms_m, activated_utc=cal.activated_utc,
            ),
        )
        self._status_db = (now, changes, part)  # a write meanwhile has counted on: never reused
        return part

    def status(self, req: StatusRequest) -> StatusReply:
        """Daemon, board and database health."""
        drv = self.driver
        last = self.last_reading()
        age_s = round(time.monotonic() - last.host_monotonic_s, 3) if last else None
        stored = self._status_database()
        figures = self._client_figures()
        return StatusReply.model_validate(json_safe({
            "daemon": {
                "pid": os.getpid(), "socket": str(Path(self.settings.socket)), "db": str(self.settings.db),
                "uptime_s": round(time.monotonic() - self.started_monotonic, 1), "clients": figures.clients,
                "subscribers": figures.subscribers, "dropped_events": figures.dropped_events,
                "session_id": self.session_id, "operator": self.session_operator,
                "capture_stopped": self.capture_stopped,
            },
            "board": {
                "port": self.settings.port, "connected": bool(getattr(drv, "connected", False)),
                "info": self.board_info(), "stats": json_safe(getattr(drv, "stats", None)) or {},
                "events": dict(self.board_events),
                "last_reading_age_s": age_s,
                "last_reading_stale": is_stale(age_s, self.settings.reading_fresh_s),
                "reading_fresh_s": self.settings.reading_fresh_s,
            },
            "poses": stored.poses,
            "calibration": stored.calibration,
        }))


@contextlib.contextmanager
def _held(lock: threading.Lock) -> Iterator[None]:
    """Release ``lock`` (already acquired) when the block ends."""
    try:
        yield
    finally:
        lock.release()


def _log_capture(pose: StoredPose, check: capture.PositionCheck) -> None:
    log.info(
        "pose %s stored session=%s hole=%s height_mm=%g elbow=%s counts=%s window_n=%s "
        "distance_mm=%.2f forced=%d",
        pose.id, pose.session_id, pose.hole, pose.height_mm, pose.elbow, list(pose.counts),
        pose.window_n, check.distance_m * 1e3, pose.forced,
    )


COMMANDS: dict[type[Request], Callable[..., Outcome]] = {
    CaptureRequest: StationService.capture,
    SeatRequest: StationService.seat,
    CancelRequest: StationService.cancel,
    UndoRequest: StationService.undo,
    ListRequest: StationService.list_poses,
    NextRequest: StationService.next_poses,
    PlanRequest: StationService.plan,
    SessionRequest: StationService.session,
    EndRequest: StationService.end,
    LatestRequest: StationService.latest,
    StatusRequest: StationService.status,
    SubscribeRequest: StationService.subscribe,
}
"""Each request model and the one :class:`StationService` method that answers it."""

CALLER_COMMANDS: frozenset[type[Request]] = frozenset({CaptureRequest, SeatRequest, UndoRequest, SessionRequest,
                                                       EndRequest})
"""The requests whose handler also takes the :class:`Caller` (who records, who may undo or end)."""
