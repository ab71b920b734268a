"""The live feed: the daemon's reading stream followed on a thread, handed to every open page.

One connection to the daemon follows the stream (``subscribe`` at
:data:`STREAM_HZ`); another asks for ``status`` every :data:`STATUS_EVERY_S`.
Each event is turned into what the page draws (the tip in millimetres, its
± at k = 1, the nearest hole and height, how long the arm has been still) and
encoded once as a Server-Sent Event; every open page has its own small queue,
and a page that falls behind loses its oldest events, never holds up the
others.

The board's state the page shows is decided here, in one place
(:func:`board_state`): gone when the daemon says the board is disconnected
or its last reading is older than the daemon's freshness limit
(``reading_fresh_s``, as the daemon reports it; the console's own settings
only until it does); back as soon as readings come again.  Each reading
event carries its age (``age_s``, counted from when the daemon read it), the
limit (``fresh_s``) and the verdict (``stale``); a page that opens is sent
the last reading with its age then, never as if it were current.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

from calibrate.errors import ArmcalError
from daq.display import shown
from daq.service.capture import nearest_holes
from daq.service.ipc import DaemonClient
from daq.service.replies import BoardEvent, Reading, ReadingEvent, StatusReply, is_stale
from daq.service.requests import StatusRequest
from daq.settings import Settings

log = logging.getLogger("armcal.web")

STREAM_HZ = 30.0
"""Readings a second asked of the daemon (its most; it sends what its broadcast tick allows)."""
STATUS_EVERY_S = 0.5
"""How often the daemon's status (board health, pose counts) is asked."""
STREAM_TIMEOUT_S = 1.0
"""No event on the stream for this long: the subscription is made again (the board's state is the age's)."""
RECONNECT_S = 0.5
"""Wait before connecting again to a daemon that is not there."""
LINK_COUNTERS = ("samples", "crc_errors", "bad_frames", "lost_samples", "overruns", "invalid_readings",
                 "disconnects", "reconnects", "board_resets", "stalls")
"""The board's link counters the page shows (``status`` has them all)."""
PAGE_QUEUE = 16
"""Events kept for a page that is behind (the oldest go first)."""


def sse(event: str, data: dict[str, Any]) -> bytes:
    """One Server-Sent Event, its data one JSON line."""
    return f"event: {event}\ndata: {json.dumps(data, allow_nan=False, separators=(',', ':'))}\n\n".encode()


class Stillness:
    """How long the counts have stayed within ``tolerance_counts`` of where they settled.

    The daemon decides whether a capture's window is stable; this only shows
    the operator how far the arm is on its way there.
    """

    def __init__(self, tolerance_counts: int, counts_per_turn: int):
        self.tolerance = int(tolerance_counts)
        self.turn = int(counts_per_turn)
        self._anchor: tuple[int, ...] | None = None
        self._since_s = 0.0

    def update(self, counts: Sequence[int], t_s: float) -> float:
        """Feed one reading's counts at time ``t_s``; returns seconds still."""
        c = tuple(int(v) for v in counts)
        half = self.turn // 2
        if self._anchor is None or any(
                abs((a - b + half) % self.turn - half) > self.tolerance for a, b in zip(c, self._anchor)):
            self._anchor, self._since_s = c, t_s
        return max(0.0, t_s - self._since_s)

    def reset(self) -> None:
        self._anchor = None


def board_state(status: StatusReply | None, last_event: str | None, reading_age_s: float | None,
                daemon_error: str | None, fresh_s: float) -> dict[str, Any]:
    """What the page's board indicator says: ``state`` (ok, gone, waiting, no-daemon) and ``text``.

    Parameters
    ----------
    status : StatusReply or None
        The daemon's last ``status`` reply (its ``board`` used).
    last_event : str or None
        The last board event on the stream since the last reading (``disconnected``, ...).
    reading_age_s : float or None
        Seconds since the last reading reached this process (None: none yet).
    daemon_error : str or None
        Why the daemon cannot be reached, when it cannot.
    fresh_s : float
        The freshness limit: a last reading older than this, the board is gone.
    """
    if daemon_error is not None:
        return {"state": "no-daemon", "text": f"daemon not reachable: {daemon_error}"}
    board = None if status is None else status.board
    out: dict[str, Any] = {"connected": None, "port": None, "last_reading_age_s": None, "link": {}}
    age = None
    if board is not None:
        age = board.last_reading_age_s
        out.update(connected=board.connected, port=board.port, last_reading_age_s=age,
                   link={k: board.stats[k] for k in LINK_COUNTERS if k in board.stats})
    if reading_age_s is not None:
        age = reading_age_s if age is None else min(age, reading_age_s)
    if last_event in ("disconnected", "stall") or (board is not None and not board.connected):
        out.update(state="gone", text="board gone: unplugged or not answering (it is reopened by itself)")
    elif age is None:
        out.update(state="waiting", text="waiting for the first reading")
    elif is_stale(age, fresh_s):
        out.update(state="gone", text=f"board gone: no reading for {age:.1f} s")
    else:
        out.update(state="ok", text="board ok")
    return out


class LiveFeed:
    """Follows the daemon and hands each event to every open page.

    Parameters
    ----------
    settings : Settings
        The daemon's socket, the station (plate) and the settle rule.
    stream_hz : float
        Readings a second asked of the daemon.

    Threads: :meth:`start` starts two (the stream, the status); they hand
    events to the event loop given to :meth:`start`, where :meth:`open_page`
    and :meth:`close_page` are called.
    """

    def __init__(self, settings: Settings, stream_hz: float = STREAM_HZ,
                 clock: Callable[[], float] = time.monotonic):
        self.settings = settings
        self.clock = clock
        self.plate = settings.station.plate
        self.stream_hz = stream_hz
        self.stop_event = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._pages: set[asyncio.Queue[bytes]] = set()
        self._threads: list[threading.Thread] = []
        self._lock = threading.Lock()
        self._still = Stillness(settings.settle_tolerance_counts, settings.station.encoders.counts_per_turn)
        self._status: StatusReply | None = None
        self._stream_error: str | None = None
        self._status_error: str | None = None
        self._last_board_event: str | None = None
        self._last_reading_s: float | None = None
        self._last: dict[str, bytes] = {}  # the last event of each kind, for a page that opens
        self._last_reading: tuple[dict[str, Any], float, float] | None = None  # payload, age then, when
        self._fresh_from_reading: float | None = None
        self.events_sent = 0

    # ------------------------------------------------------------ lifecycle

    def start(self, loop: asyncio.AbstractEventLoop) -> None:
        """Start following the daemon; events go to pages on ``loop``."""
        self._loop = loop
        for target, name in ((self._follow, "armcal-web-stream"), (self._poll, "armcal-web-status")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)

    def stop(self) -> None:
        """Stop following (the threads end within a reconnect or read timeout)."""
        self.stop_event.set()
        for t in self._threads:
            t.join(timeout=3.0)

    # ------------------------------------------------------------ pages (event loop)

    def fresh_s(self) -> float:
        """The freshness limit: the daemon's (on its readings, in its status), else the console's settings."""
        if self._fresh_from_reading is not None:
            return self._fresh_from_reading
        st = self._status
        if st is not None and st.board is not None and st.board.reading_fresh_s is not None:
            return st.board.reading_fresh_s
        return self.settings.reading_fresh_s

    def aged(self, payload: dict[str, Any], age_then_s: float, then_s: float) -> dict[str, Any]:
        """A reading's payload with its age now (``age_then_s`` old at ``then_s``) and the verdict."""
        age = round(max(0.0, age_then_s + self.clock() - then_s), 3)
        fresh = self.fresh_s()
        return {**payload, "age_s": age, "fresh_s": fresh, "stale": is_stale(age, fresh)}

    def open_page(self) -> asyncio.Queue[bytes]:
        """A queue of events for one page, primed with the last event of each kind (the reading aged)."""
        q: asyncio.Queue[bytes] = asyncio.Queue(PAGE_QUEUE)
        for kind, data in list(self._last.items()):
            last = self._last_reading
            q.put_nowait(sse("reading", self.aged(*last)) if kind == "reading" and last is not None else data)
        self._pages.add(q)
        return q

    def close_page(self, q: asyncio.Queue[bytes]) -> None:
        self._pages.discard(q)

    @property
    def pages(self) -> int:
        return len(self._pages)

    def _deliver(self, data: bytes) -> None:
        for q in self._pages:
            if q.full():
                try:
                    q.get_nowait()  # the oldest goes: a page that is behind wants the newest
                except asyncio.QueueEmpty:
                    pass
            q.put_nowait(data)
        self.events_sent += 1

    def _publish(self, kind: str, payload: dict[str, Any]) -> None:
        data = sse(kind, payload)
        self._last[kind] = data
        loop = self._loop
        if loop is not None and not loop.is_closed():
            try:
                loop.call_soon_threadsafe(self._deliver, data)
            except RuntimeError:  # the loop closed meanwhile: the server is stopping
                pass

    # ------------------------------------------------------------ the stream (thread)

    def reading_payload(self, r: Reading, received_s: float) -> dict[str, Any]:
        """A reading as the page draws it (``received_s``: when it reached this process)."""
        out: dict[str, Any] = {
            "seq": r.seq, "host_monotonic_s": r.host_monotonic_s, "model": r.model,
            "valid": r.valid, "reasons": r.reasons, "warnings": r.warnings, "angles_deg": r.angles_deg, "elbow": r.elbow,
            "u_mm": r.tip_u_mm, "tip_mm": None, "nearest": None, "still_s": 0.0, "settle_s": self.settings.settle_s,
        }
        if r.fresh_limit_s is not None:
            self._fresh_from_reading = r.fresh_limit_s
        tip = r.tip_m
        if tip is not None and all(math.isfinite(v) for v in tip):
            out["tip_mm"] = [round(v * 1000.0, 3) for v in tip]
            near = nearest_holes(self.plate, tip)[0]
            out["nearest"] = {"hole": near.hole.label, "height_mm": near.hole.height_mm,
                              "distance_mm": round(near.distance_m * 1000.0, 2)}
            out["still_s"] = round(self._still.update(r.counts, received_s), 3)
        else:
            self._still.reset()
        return out

    def publish_reading(self, r: Reading, received_s: float) -> None:
        """One reading to every page, with its age (the daemon's when it sent it) and the verdict."""
        payload = self.reading_payload(r, received_s)
        self._last_reading = (payload, max(0.0, r.age_s), received_s)
        self._publish("reading", self.aged(payload, max(0.0, r.age_s), received_s))

    def _board_now(self) -> None:
        age = None if self._last_reading_s is None else self.clock() - self._last_reading_s
        error = self._stream_error if self._status is None or self._status_error else None
        error = error or self._status_error
        self._publish("board", board_state(self._status, self._last_board_event, age, error, self.fresh_s()))

    def _follow(self) -> None:
        while not self.stop_event.is_set():
            client = DaemonClient(self.settings.socket, timeout_s=STREAM_TIMEOUT_S)
            try:
                for event in client.subscribe(rate_hz=self.stream_hz):
                    if self.stop_event.is_set():
                        break
                    self._stream_error = None
                    if isinstance(event, ReadingEvent):
                        now = self.clock()
                        was_gone = self._last_board_event is not None or self._last_reading_s is None or (
                            is_stale(now - self._last_reading_s, self.fresh_s()))
                        self._last_reading_s = now
                        self._last_board_event = None
                        self.publish_reading(event.data, now)
                        if was_gone:
                            self._board_now()
                    elif isinstance(event, BoardEvent):
                        k = event.kind
                        self._last_board_event = k if k in ("disconnected", "stall") else None
                        self._publish("board_event", {"kind": shown(k, 40), "detail": event.detail})
                        self._board_now()
                # the stream ended: no event for STREAM_TIMEOUT_S (the board is gone) or the daemon closed it
                if self._last_reading_s is not None:
                    self._board_now()
            except ArmcalError as err:
                self._stream_error = shown(err, 300)
                self._board_now()
                self.stop_event.wait(RECONNECT_S)
            finally:
                client.close()

    def _poll(self) -> None:
        client = DaemonClient(self.settings.socket, timeout_s=5.0)
        last_status: dict[str, Any] | None = None
        try:
            while not self.stop_event.is_set():
                try:
                    self._status, self._status_error = client.send(StatusRequest()), None
                except ArmcalError as err:
                    client.close()
                    self._status, self._status_error = None, shown(err, 300)
                self._board_now()
                summary = self._summary()
                if summary != last_status:
                    last_status = summary
                    self._publish("status", summary)
                self.stop_event.wait(STATUS_EVERY_S)
        finally:
            client.close()

    def _summary(self) -> dict[str, Any]:
        """What the page keeps beside the board: pose counts, session, calibration."""
        st = self._status
        if st is None:
            return {"reachable": False, "poses": None, "calibration": None, "session_id": None, "operator": None,
                    "capture_stopped": None}
        return {
            "reachable": True, "poses": st.poses.model_dump(mode="json"),
            "calibration": None if st.calibration is None else st.calibration.model_dump(mode="json"),
            "session_id": st.daemon.session_id, "operator": st.daemon.operator,
            "capture_stopped": st.daemon.capture_stopped,
        }
