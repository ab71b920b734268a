"""The daemon's local socket protocol (JSON lines) and a client for it.

A client connects to the daemon's Unix socket and first reads one greeting
line::

    {"armcal": "daemon", "protocol": 1, "pid": 1234, "version": "0.1.0", ...}

then sends requests, one JSON object a line, each with an ``id`` (echoed in
the reply) and a ``cmd``::

    {"id": 1, "cmd": "status"}
    {"id": 2, "cmd": "latest"}
    {"id": 3, "cmd": "capture", "hole": "C7", "height_mm": 40, "elbow": "up",
     "operator": "ana", "force": false, "note": null}
    {"id": 4, "cmd": "undo"}                     # optional "session_id": that session's last pose
    {"id": 5, "cmd": "list"}                     # optional "session_id", also for "next"
    {"id": 6, "cmd": "subscribe", "rate_hz": 5}
    {"id": 7, "cmd": "cancel"}                   # cancels this connection's pending capture

A capture is answered when the arm has settled (or not); meanwhile the
connection still takes ``cancel``, and a client that disconnects cancels its
pending capture too.  A cancelled capture is never stored: its reply is a
refusal with ``"reason": "cancelled"``.

Every request gets exactly one reply::

    {"id": 3, "ok": true, "result": {...}}
    {"id": 3, "ok": false, "error": {"code": "capture_refused", "type": "CaptureRefused",
                                     "message": "...", "fact": "...", "refused": true, "reason": ...}}

A failed reply's ``code`` names its class in the one exception tree
(:data:`armcal.errors.ERRORS_BY_CODE`); the client raises that class again
with the same words.

After ``subscribe`` the connection carries ``{"event": "reading", "data":
{...}}`` lines (and ``{"event": "board", "kind": ..., "detail": {...}}`` on
resets, unplugs and reconnects) until it is closed, the last one
``{"event": "closing", "reason": ...}`` when the daemon closes it; events a
slow client cannot take are dropped and counted by the daemon, never queued
without bound.  Both sides speak models: :meth:`DaemonClient.send` takes a
request model and returns its reply model, and :meth:`DaemonClient.subscribe`
yields each event as its model (:mod:`daq.service.replies`).
"""

from __future__ import annotations

import json
import os
import select
import socket
import struct
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, BinaryIO, TypeVar, overload

from pydantic import ValidationError

from armcal import errors
from armcal.errors import (
    ArmcalError,
    CaptureRefused,
    DaemonNotRunning,
    DaemonProtocolError,
    InputError,
    TransportError,
)
from daq.service.replies import (
    REPLIES,
    CaptureReply,
    EndReply,
    Event,
    Greeting,
    LatestReply,
    ListReply,
    NextReply,
    PlanReply,
    Reply,
    SessionReply,
    StatusReply,
    StreamEvent,
    SubscribeReply,
    UndoReply,
    parse_event,
)
from daq.service.requests import (
    MODELS,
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
    checked,
)

PROTOCOL_VERSION = 1
MAX_LINE_BYTES = 1 << 20


def encode_message(obj: dict[str, Any]) -> bytes:
    """One JSON line (UTF-8, no NaN) for the socket."""
    return json.dumps(obj, allow_nan=False, separators=(",", ":")).encode() + b"\n"


def encode_event(event: Event) -> bytes:
    """One stream event as its JSON line (``event`` first: :meth:`DaemonClient._closed_by_daemon` peeks at it)."""
    return encode_message(event.model_dump(mode="json"))


MAX_NESTING = 32
"""How deep arrays and objects may nest in one message (the protocol uses 3)."""


def _nesting_depth(line: bytes) -> int:
    """The deepest nesting of ``[``/``{`` outside strings (a scan, before any parser recurses)."""
    depth = deepest = 0
    in_string = escaped = False
    for b in line:
        if in_string:
            if escaped:
                escaped = False
            elif b == 0x5C:  # backslash
                escaped = True
            elif b == 0x22:
                in_string = False
        elif b == 0x22:
            in_string = True
        elif b in (0x5B, 0x7B):
            depth += 1
            deepest = max(deepest, depth)
            if deepest > MAX_NESTING:
                return deepest
        elif b in (0x5D, 0x7D):
            depth -= 1
    return deepest


def shown_error(err: BaseException) -> str:
    """An exception's message, bounded (a parser's message may quote the input)."""
    text = str(err)
    return text if len(text) <= 200 else text[:200] + "..."


def decode_message(line: bytes) -> dict[str, Any]:
    """Parse one JSON line into an object.

    Raises
    ------
    DaemonProtocolError
        When the line is not a JSON object.
    """
    if len(line) > MAX_LINE_BYTES:
        raise DaemonProtocolError(f"a message is at most {MAX_LINE_BYTES} bytes; this one has {len(line)}")
    depth = _nesting_depth(line)
    if depth > MAX_NESTING:
        raise DaemonProtocolError(f"a message nests at most {MAX_NESTING} arrays or objects deep; this one "
                                  f"nests {depth}")
    try:
        obj = json.loads(line)
    except (UnicodeDecodeError, ValueError, RecursionError) as err:  # ValueError: JSON, or 4300+ digit numbers
        raise DaemonProtocolError(f"not a JSON line: {shown_error(err)}") from err
    if not isinstance(obj, dict):
        raise DaemonProtocolError("a message must be a JSON object")
    return obj


_ERROR_KEYS = frozenset({"type", "code", "message", "fact", "remedy", "refused"})
"""A failed reply's own members; the rest is its error's :meth:`~ArmcalError.wire_detail`."""


def error_payload(err: BaseException) -> dict[str, Any]:
    """The ``error`` member of a failed reply, from an exception: its class's ``code`` and name, the
    message, the fact and remedy it is rebuilt from, and its detail (a refusal's ``reason``, ...)."""
    if not isinstance(err, ArmcalError):
        return {"type": type(err).__name__, "code": ArmcalError.code, "message": str(err), "fact": str(err),
                "refused": False}
    cls = errors.ERRORS_BY_CODE[err.code]
    out: dict[str, Any] = {key: value for key, value in err.wire_detail().items() if key not in _ERROR_KEYS}
    # refused: the request was refused as not valid (an InputError), rather than failed
    out.update(type=cls.__name__, code=err.code, message=str(err), fact=err.fact,
               refused=isinstance(err, InputError))
    if err.remedy is not None:  # the client words the remedy its own way
        out["remedy"] = str(err.remedy)
    return out


def error_from_payload(payload: dict[str, Any]) -> ArmcalError:
    """The project error a failed reply stands for: the class its ``code`` names, with the same words.

    A reply without a code (an older daemon) is read by its class name, a refusal as
    :class:`CaptureRefused`; a code this version does not know is an :class:`ArmcalError`.
    """
    message = str(payload.get("message", "the daemon refused the request"))
    fact = payload["fact"] if isinstance(payload.get("fact"), str) else message
    remedy = errors.Remedy(payload["remedy"]) if payload.get("remedy") in set(errors.Remedy) else None
    if remedy is None and "fact" in payload and fact != message:
        fact = message  # a remedy this version does not know: the words the daemon said
    detail = {k: v for k, v in payload.items() if k not in _ERROR_KEYS}
    code = payload.get("code")
    if isinstance(code, str):
        cls = errors.ERRORS_BY_CODE.get(code, ArmcalError)
    elif payload.get("refused"):
        cls = CaptureRefused
    else:
        named = getattr(errors, str(payload.get("type", "ArmcalError")), None)
        cls = named if isinstance(named, type) and issubclass(named, ArmcalError) else ArmcalError
    return cls.rebuilt(fact, remedy, detail)


SERVICE_USER_ENV = "ARMCAL_SERVICE_USER"
DEFAULT_SERVICE_USER = "armcal"


def trusted_uids() -> set[int]:
    """Who may serve the daemon's socket to this client: itself, root and the station's service user.

    The service user is ``$ARMCAL_SERVICE_USER``, else ``armcal`` (the account
    the station's install creates), when that account exists.
    """
    import pwd

    uids = {os.geteuid(), 0}
    name = os.environ.get(SERVICE_USER_ENV) or DEFAULT_SERVICE_USER
    try:
        uids.add(pwd.getpwnam(name).pw_uid)
    except KeyError:
        pass
    return uids


def peer_uid(sock: socket.socket) -> int:
    """The user id of the process at the other end of a Unix socket (``SO_PEERCRED``)."""
    creds = sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
    _pid, uid, _gid = struct.unpack("3i", creds)
    return int(uid)


def check_served_by_trusted_user(sock: socket.socket, socket_path: Path) -> int:
    """Refuse a socket served by anyone but this user, root or the service user; returns the peer's uid.

    Checked before anything is sent: a socket planted by another user (in a
    shared temporary folder, say) never receives a capture or a name.
    """
    uid = peer_uid(sock)
    if uid not in trusted_uids():
        raise TransportError(
            f"the socket {socket_path} is served by uid {uid} ({_user_name(uid)}), not by this user, root or "
            f"the station's service user: refused, nothing was sent (set {SERVICE_USER_ENV} when the daemon "
            "runs as another account)")
    return uid


def _user_name(uid: int) -> str:
    import pwd

    try:
        return pwd.getpwuid(uid).pw_name
    except KeyError:
        return "no such user"


class DaemonClient:
    """A connection to the daemon.

    Parameters
    ----------
    socket_path : str or Path
        The daemon's Unix socket.
    timeout_s : float
        How long to wait for a reply (captures wait for the arm to settle:
        pass a longer ``timeout_s`` to :meth:`request` for them).

    Raises
    ------
    DaemonNotRunning
        From :meth:`connect` when nothing answers at the socket.
    """

    def __init__(self, socket_path: str | Path, timeout_s: float = 5.0):
        self.socket_path = Path(socket_path)
        self.timeout_s = timeout_s
        self.peer_uid: int | None = None  # who serves the socket (SO_PEERCRED), once connected
        self.greeting: Greeting | None = None  # the daemon's, once connected
        self._sock: socket.socket | None = None
        self._file: BinaryIO | None = None
        self._next_id = 1
        self._send_lock = threading.Lock()
        self._ignore: set[int] = set()  # ids of cancels whose replies the pending request skips

    def connect(self) -> Greeting:
        """Connect and read the greeting; returns it."""
        deadline = time.monotonic() + self.timeout_s
        while True:
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            sock.settimeout(self.timeout_s)
            try:
                sock.connect(str(self.socket_path))
                break
            except BlockingIOError as err:  # the daemon's queue of new connections is full (a burst of clients)
                sock.close()
                if time.monotonic() >= deadline:
                    raise TransportError(
                        f"the daemon at {self.socket_path} is busy: its queue of new connections stayed full "
                        f"for {self.timeout_s:g} s") from err
                time.sleep(0.01)  # it accepts again in a moment: wait for room, within this client's timeout
            except FileNotFoundError as err:
                sock.close()
                raise DaemonNotRunning(self.socket_path) from err
            except (TimeoutError, ConnectionRefusedError) as err:
                sock.close()
                if self.socket_path.is_dir():
                    raise DaemonNotRunning(self.socket_path, "it is a folder, not a socket") from err
                raise DaemonNotRunning(self.socket_path, "nothing answers") from err
            except OSError as err:
                sock.close()
                raise DaemonNotRunning(self.socket_path, err.strerror or str(err)) from err
        try:
            self.peer_uid = check_served_by_trusted_user(sock, self.socket_path)
        except BaseException:
            sock.close()
            raise
        self._sock = sock
        self._file = sock.makefile("rb")
        greeting = self._read()
        if greeting.get("armcal") != "daemon":
            self.close()
            raise DaemonProtocolError(f"{self.socket_path} is not an armcal daemon socket")
        if greeting.get("error"):
            self.close()
            raise TransportError(f"the daemon at {self.socket_path} refused the connection: {greeting['error']}")
        if greeting.get("protocol") != PROTOCOL_VERSION:
            self.close()
            raise DaemonProtocolError(
                f"the daemon at {self.socket_path} speaks protocol {greeting.get('protocol')}, "
                f"this client {PROTOCOL_VERSION}"
            )
        try:
            self.greeting = _typed(Greeting.model_validate, greeting, "greeting (Greeting)")
        except DaemonProtocolError:
            self.close()
            raise
        return self.greeting

    def __enter__(self) -> DaemonClient:
        if self._sock is None:
            self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the connection."""
        if self._file is not None:
            self._file.close()
            self._file = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def _read(self) -> dict[str, Any]:
        assert self._file is not None
        try:
            line = self._file.readline(MAX_LINE_BYTES)
        except TimeoutError as err:
            raise TransportError(f"the daemon at {self.socket_path} did not answer in time") from err
        except OSError as err:
            raise TransportError(f"lost the daemon at {self.socket_path}: {err}") from err
        if not line:
            raise TransportError(f"the daemon at {self.socket_path} closed the connection")
        if len(line) >= MAX_LINE_BYTES and not line.endswith(b"\n"):
            raise DaemonProtocolError(f"the daemon at {self.socket_path} sent a line over {MAX_LINE_BYTES} bytes")
        return decode_message(line)

    def _closed_by_daemon(self) -> bool:
        """Whether the daemon closed this connection since the last reply because it was idle.

        The daemon then says ``{"event": "closing", ...}`` and closes, while
        it goes on serving; nothing else arrives unasked on a connection that
        does not follow the stream.  A daemon that stopped says nothing: the
        next request fails (the caller decides what a restart means).
        """
        assert self._sock is not None
        try:
            readable, _, _ = select.select([self._sock], [], [], 0)
            if not readable:
                return False
            data = self._sock.recv(256, socket.MSG_PEEK)  # does not wait: something is there
        except OSError:
            return False
        return data.startswith(b'{"event":"closing"')

    def request(self, cmd: str, timeout_s: float | None = None, **args: Any) -> dict[str, Any]:
        """Send one request and return its ``result``.

        A connection the daemon closed while it was idle is opened again first.

        Raises
        ------
        CaptureRefused
            When the daemon refused a capture or an undo (bad tag, not settled,...).
        ArmcalError
            The daemon's other errors, as the same class.
        TransportError
            When the connection is lost or the reply does not come in time.
        """
        if self._sock is not None and self._closed_by_daemon():
            self.close()
        if self._sock is None:
            self.connect()
        assert self._sock is not None
        with self._send_lock:
            rid = self._next_id
            self._next_id += 1
            msg = {"id": rid, "cmd": cmd, **{k: v for k, v in args.items() if v is not None}}
            self._sock.settimeout(timeout_s if timeout_s is not None else self.timeout_s)
            try:
                self._sock.sendall(encode_message(msg))
            except OSError as err:
                raise TransportError(f"lost the daemon at {self.socket_path}: {err}") from err
        while True:
            reply = self._read()
            if "event" in reply:
                continue
            if reply.get("id") in self._ignore:
                self._ignore.discard(reply.get("id"))
                continue
            if reply.get("id") != rid:
                raise DaemonProtocolError(f"reply to request {reply.get('id')!r}, expected {rid}")
            break
        self._sock.settimeout(self.timeout_s)
        result, error = reply.get("result"), reply.get("error")
        if reply.get("ok"):
            if result is not None and not isinstance(result, dict):
                raise DaemonProtocolError(f"the daemon's reply to {cmd} is malformed (its result is no object)")
            return dict(result or {})
        if error is not None and not isinstance(error, dict):
            raise DaemonProtocolError(f"the daemon's reply to {cmd} is malformed (its error is no object)")
        raise error_from_payload(dict(error or {}))

    @overload
    def send(self, req: CaptureRequest, timeout_s: float | None = None) -> CaptureReply: ...
    @overload
    def send(self, req: CaptureRequest | SeatRequest, timeout_s: float | None = None) -> CaptureReply: ...
    @overload
    def send(self, req: UndoRequest, timeout_s: float | None = None) -> UndoReply: ...
    @overload
    def send(self, req: ListRequest, timeout_s: float | None = None) -> ListReply: ...
    @overload
    def send(self, req: NextRequest, timeout_s: float | None = None) -> NextReply: ...
    @overload
    def send(self, req: PlanRequest, timeout_s: float | None = None) -> PlanReply: ...
    @overload
    def send(self, req: SessionRequest, timeout_s: float | None = None) -> SessionReply: ...
    @overload
    def send(self, req: EndRequest, timeout_s: float | None = None) -> EndReply: ...
    @overload
    def send(self, req: LatestRequest, timeout_s: float | None = None) -> LatestReply: ...
    @overload
    def send(self, req: StatusRequest, timeout_s: float | None = None) -> StatusReply: ...
    @overload
    def send(self, req: Request, timeout_s: float | None = None) -> Reply: ...

    def send(self, req: Request, timeout_s: float | None = None) -> Reply:
        """Send one request model and return its reply model (:data:`daq.service.replies.REPLIES`).

        ``client.send(CaptureRequest(hole="C7", height_mm=40.0))`` returns a
        :class:`~daq.service.replies.CaptureReply`.  Raises as :meth:`request`
        does, and :class:`DaemonProtocolError` when the reply lacks what its
        model needs.  (``subscribe`` and ``cancel`` change the connection:
        use :meth:`subscribe` and :meth:`send_cancel`.)
        """
        model = REPLIES.get(type(req))
        if model is None or isinstance(req, (SubscribeRequest, CancelRequest)):
            raise ValueError(f"send() answers the request models of {', '.join(sorted(MODELS))} but subscribe "
                             f"and cancel, not {type(req).__name__}")
        result = self.request(req.cmd, timeout_s=timeout_s, **req.model_dump(exclude={"id", "cmd"}, exclude_none=True))
        return _typed(model.model_validate, result, f"{req.cmd} reply ({model.__name__})")

    def send_cancel(self) -> bool:
        """Ask the daemon to cancel this connection's pending capture (from another thread).

        The pending :meth:`request` then ends with a :class:`CaptureRefused`
        whose ``detail["reason"]`` is ``"cancelled"`` (or with the stored
        pose, when the cancel came too late).  Returns False when not connected.
        """
        with self._send_lock:
            if self._sock is None:
                return False
            cid = self._next_id
            self._next_id += 1
            self._ignore.add(cid)
            try:
                self._sock.sendall(encode_message({"id": cid, "cmd": "cancel"}))
            except OSError:
                return False
        return True

    def subscribe(self, rate_hz: float = 5.0) -> Iterator[StreamEvent]:
        """Ask for the reading stream; yields every event, typed, until the connection closes.

        A :class:`~daq.service.replies.ReadingEvent` (its ``data`` a
        :class:`~daq.service.replies.Reading`), a
        :class:`~daq.service.replies.BoardEvent`, a
        :class:`~daq.service.replies.ClosingEvent` before the daemon closes
        the connection, or an :class:`~daq.service.replies.UnknownEvent` for
        an event this client does not know.  The connection serves nothing
        else afterwards: use another client for requests.

        Raises
        ------
        DaemonProtocolError
            When a known event lacks what its model needs.
        """
        req = checked(SubscribeRequest, rate_hz=rate_hz)
        granted = self.request(req.cmd, rate_hz=req.rate_hz)
        _typed(SubscribeReply.model_validate, granted, "subscribe reply (SubscribeReply)")
        assert self._sock is not None
        while True:
            try:
                line = self._read()
            except TransportError:
                return
            yield _typed(parse_event, line, f"{line.get('event')} event")  # only known events can fail


T = TypeVar("T")


def _typed(parse: Callable[[dict[str, Any]], T], message: dict[str, Any], what: str) -> T:
    """``parse(message)``: a message of the daemon read into its model (``what``: which, as what).

    Raises
    ------
    DaemonProtocolError
        When the message lacks what its model needs (naming the first field that does not read).
    """
    try:
        return parse(message)
    except ValidationError as err:
        first = err.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "result"
        raise DaemonProtocolError(f"the daemon's {what} does not read: {where}: {first['msg']}") from None
