"""The console's server kept within bounds: connections, time-outs, bodies, errors, hosts.

What any client on the network (with or without the token) can make the
console spend is bounded here, before a request reaches the token gate:

- **connections**: at most :attr:`Limits.max_connections` at once, always
  below the process's descriptor limit (:func:`connection_cap`), so an
  ``accept`` never fails for want of a descriptor.  When the table is full a
  new connection closes the one that has been idle (no request in progress)
  the longest; with none idle, the new one is closed at once.  A thousand
  sockets that send nothing (slowloris) therefore never lock out a request;
- **the request head**: a connection that has not sent a whole request head
  :attr:`Limits.header_timeout_s` after it opened (or after its last
  response) is closed, however slowly it trickles bytes;
- **the body**: at most :attr:`Limits.max_body_bytes` (413), read within
  :attr:`Limits.body_timeout_s` (408);
- **errors**: every error is one JSON line (``{"error": {"type", "message"}}``)
  and at most one line in the log, never a traceback;
- **the Host header**: only the names the console was bound to (421 for any
  other: a page of another site reached through a rebound DNS name is not
  served).

:class:`ConnectionTable` is the pure part (what to close, fed the time);
:func:`guarded_protocol` wraps uvicorn's HTTP protocol around it, and
:class:`Bounded` and :class:`HostCheck` are ASGI middleware.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import resource
import time
from collections import OrderedDict
from collections.abc import Hashable, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from daq.display import shown

log = logging.getLogger("armcal.web")

MAX_CONNECTIONS = 256
"""Connections at once: 20 pages take about 60 (an event stream and two fetches each)."""
FD_RESERVE = 64
"""Descriptors kept for everything else the process opens (the database, the daemon's sockets, files)."""
HEADER_TIMEOUT_S = 10.0
"""A whole request head within this of the connection opening (or of its last response)."""
BODY_TIMEOUT_S = 10.0
"""A whole request body within this of its head."""
MAX_BODY_BYTES = 64 * 1024
"""The largest body taken: the largest valid one (a capture with a 1,000-character note) is under 4 KiB."""
KEEP_ALIVE_S = 5
"""An idle keep-alive connection is closed after this (uvicorn's default)."""


@dataclass(frozen=True)
class Limits:
    """The server's bounds (see the module's docstring and docs/web.md)."""

    max_connections: int = MAX_CONNECTIONS
    header_timeout_s: float = HEADER_TIMEOUT_S
    body_timeout_s: float = BODY_TIMEOUT_S
    max_body_bytes: int = MAX_BODY_BYTES
    keep_alive_s: int = KEEP_ALIVE_S


def connection_cap(wanted: int, nofile_soft: int | None = None, reserve: int = FD_RESERVE) -> int:
    """The connections allowed at once: ``wanted``, but always ``reserve`` below the descriptor limit."""
    if nofile_soft is None:
        nofile_soft = resource.getrlimit(resource.RLIMIT_NOFILE)[0]
    if nofile_soft == resource.RLIM_INFINITY:
        return max(1, wanted)
    return max(1, min(wanted, nofile_soft - reserve))


def accept_batch(limits: Limits) -> int:
    """The listen backlog, which is also how many connections the event loop accepts at one go.

    Closing a connection for room takes effect on the loop's next turn, so a
    batch as large as uvicorn's default (2,048) would open that many
    descriptors first: half the table's cap keeps a full batch plus the table
    below the descriptor limit.  Connections beyond it wait in the kernel.
    """
    return max(1, connection_cap(limits.max_connections) // 2)


class ConnectionTable:
    """Which connections are open, which are idle and since when; whom to close when full.

    Pure: the caller says when (``now_s``, never going back) and closes what
    it is told to.  A connection is *busy* from its request head to its
    response's end, and *idle* otherwise (just opened, or between keep-alive
    requests).  Idle connections are kept in the order they became idle, so
    the longest idle is the first: each step is O(1), however large the crowd.
    """

    def __init__(self, cap: int):
        self.cap = cap
        self._idle: OrderedDict[Hashable, float] = OrderedDict()  # oldest first
        self._busy: set[Hashable] = set()

    def __len__(self) -> int:
        return len(self._idle) + len(self._busy)

    def opened(self, conn: Hashable, now_s: float) -> list[Hashable]:
        """A new connection, idle; returns those to close (the longest idle, or ``conn`` itself).

        What is returned has left the table already: it is never chosen or counted again.
        """
        self._idle[conn] = now_s
        victims: list[Hashable] = []
        while len(self) > self.cap:
            oldest = next(iter(self._idle))
            if oldest is conn:  # nothing idle but the newcomer: it goes
                del self._idle[conn]
                victims.append(conn)
                break
            del self._idle[oldest]
            victims.append(oldest)
        return victims

    def busy(self, conn: Hashable) -> None:
        if self._idle.pop(conn, None) is not None:
            self._busy.add(conn)

    def idle(self, conn: Hashable, now_s: float) -> None:
        if conn in self._busy:
            self._busy.discard(conn)
            self._idle[conn] = now_s
        elif conn in self._idle:
            self._idle[conn] = now_s
            self._idle.move_to_end(conn)

    def closed(self, conn: Hashable) -> None:
        self._idle.pop(conn, None)
        self._busy.discard(conn)

    def overdue(self, conn: Hashable, now_s: float, timeout_s: float) -> bool:
        """Whether ``conn`` has been idle (waiting for a request head) longer than ``timeout_s``."""
        t = self._idle.get(conn)
        return t is not None and now_s - t >= timeout_s


def error_body(status: int, kind: str, message: str) -> bytes:
    """The API's error as one JSON line."""
    return json.dumps({"error": {"type": kind, "message": message}}, separators=(",", ":")).encode() + b"\n"


async def send_error(send: Send, status: int, kind: str, message: str) -> None:
    body = error_body(status, kind, message)
    await send({"type": "http.response.start", "status": status, "headers": [
        (b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
        (b"cache-control", b"no-store"), (b"connection", b"close")]})
    await send({"type": "http.response.body", "body": body})


def guarded_protocol(limits: Limits) -> type:
    """uvicorn's HTTP/1.1 protocol with a connection table, a request-head time-out and JSON 400s."""
    from uvicorn.protocols.http.h11_impl import H11Protocol

    table = ConnectionTable(connection_cap(limits.max_connections))

    class GuardedH11Protocol(H11Protocol):
        """One connection of the console (see :func:`guarded_protocol`)."""

        connections_table: ClassVar[ConnectionTable] = table
        _head_timer: asyncio.TimerHandle | None = None

        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            for victim in table.opened(self, time.monotonic()):
                assert isinstance(victim, GuardedH11Protocol)
                victim.transport.close()
            self._arm_head_timer()

        def connection_lost(self, exc: Exception | None) -> None:
            table.closed(self)
            self._cancel_head_timer()
            super().connection_lost(exc)

        def handle_events(self) -> None:
            super().handle_events()
            if self.cycle is not None and not self.cycle.response_complete:
                table.busy(self)
                self._cancel_head_timer()

        def on_response_complete(self) -> None:
            table.idle(self, time.monotonic())
            self._arm_head_timer()
            super().on_response_complete()

        def send_400_response(self, msg: str) -> None:
            import h11

            body = error_body(400, "InputError", "not an HTTP/1.1 request this console reads")
            headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                       (b"connection", b"close")]
            for event in (h11.Response(status_code=400, headers=headers, reason=b"Bad Request"),
                          h11.Data(data=body), h11.EndOfMessage()):
                try:
                    self.transport.write(self.conn.send(event))
                except h11.LocalProtocolError:  # the peer's state allows no answer: just close
                    break
            self.transport.close()

        def _arm_head_timer(self) -> None:
            self._cancel_head_timer()
            self._head_timer = self.loop.call_later(limits.header_timeout_s, self._head_timeout)

        def _cancel_head_timer(self) -> None:
            if self._head_timer is not None:
                self._head_timer.cancel()
                self._head_timer = None

        def _head_timeout(self) -> None:
            self._head_timer = None
            if table.overdue(self, time.monotonic(), limits.header_timeout_s) and not self.transport.is_closing():
                self.transport.close()

    return GuardedH11Protocol


class _Refused(Exception):
    def __init__(self, status: int, kind: str, message: str):
        super().__init__(message)
        self.status, self.kind, self.message = status, kind, message


async def _read_body(receive: Receive, scope: Scope, limits: Limits) -> tuple[bytes, list[Message]]:
    """The whole body (bounded in size and time), and the messages that carried it."""
    for k, v in scope.get("headers", ()):
        if k == b"content-length":
            text = v.decode("latin-1").strip()
            if not text.isascii() or not text.isdigit():
                raise _Refused(400, "InputError", "the Content-Length header is not a whole number")
            if int(text) > limits.max_body_bytes:
                raise _Refused(413, "InputError", f"the body is larger than {limits.max_body_bytes} bytes")
    chunks: list[bytes] = []
    messages: list[Message] = []
    size = 0
    deadline = asyncio.get_running_loop().time() + limits.body_timeout_s
    while True:
        left = deadline - asyncio.get_running_loop().time()
        try:
            message = await asyncio.wait_for(receive(), timeout=max(left, 0.0))
        except TimeoutError:
            raise _Refused(408, "InputError", f"the body did not arrive within {limits.body_timeout_s:g} s") from None
        messages.append(message)
        if message["type"] != "http.request":
            return b"".join(chunks), messages
        size += len(message.get("body", b""))
        if size > limits.max_body_bytes:
            raise _Refused(413, "InputError", f"the body is larger than {limits.max_body_bytes} bytes")
        chunks.append(message.get("body", b""))
        if not message.get("more_body", False):
            return b"".join(chunks), messages


class Bounded:
    """ASGI middleware: the body bounded, every error one JSON line and one log line, never a traceback."""

    def __init__(self, app: ASGIApp, limits: Limits):
        self.app = app
        self.limits = limits

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        try:
            body, messages = await _read_body(receive, scope, self.limits)
        except _Refused as r:
            await send_error(send, r.status, r.kind, r.message)
            return
        replay: list[Message] = [{"type": "http.request", "body": body, "more_body": False}]
        replay += [m for m in messages if m["type"] != "http.request"]

        async def replayed() -> Message:
            return replay.pop(0) if replay else await receive()

        started = False

        async def tracked(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, replayed, tracked)
        except Exception as err:  # noqa: BLE001 - whatever a request raises is one log line and one JSON 500
            log.error("armcal web: %s %s: %s: %s", shown(str(scope.get("method")), 10),
                      shown(str(scope.get("path")), 200), type(err).__name__, shown(err, 300))
            if not started:
                await send_error(send, 500, "InternalError", "the console failed on this request (see its log)")


def host_of(value: str) -> tuple[str, int | None] | None:
    """A Host header's name (lower case) and port; None when it is not a host[:port]."""
    value = value.strip().lower()
    if value.startswith("["):
        name, sep, rest = value.partition("]")
        name += "]"
        if not sep or (rest and not rest.startswith(":")):
            return None
        port_text = rest[1:] if rest else None
    else:
        name, _, port_text = value.partition(":") if value.count(":") <= 1 else (value, "", "")
        port_text = port_text or None
    if not name or name == "[]":
        return None
    if port_text is None:
        return name, None
    if not port_text.isascii() or not port_text.isdigit() or len(port_text) > 5:
        return None
    return name, int(port_text)


class HostCheck:
    """ASGI middleware: only requests to one of the console's own names and its port (421 otherwise)."""

    def __init__(self, app: ASGIApp, names: frozenset[str], port: int):
        self.app = app
        self.names = frozenset(n.lower() for n in names)
        self.port = port

    def allowed(self, headers: Any) -> bool:
        given = [v.decode("latin-1") for k, v in headers if k == b"host"]
        if len(given) != 1:
            return False
        parsed = host_of(given[0])
        return parsed is not None and parsed[0] in self.names and (parsed[1] or 80) == self.port

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and not self.allowed(scope.get("headers", ())):
            await send_error(send, 421, "InputError", "the Host header does not name this console")
            return
        await self.app(scope, receive, send)


LOOP_ERROR_EVERY_S = 10.0
"""The same event-loop error is logged at most once in this long (with how many were not)."""
_loop_errors: dict[str, tuple[float, int]] = {}


def loop_errors_one_line(loop: asyncio.AbstractEventLoop, context: Mapping[str, object]) -> None:
    """The event loop's handler of errors no request owns: one line, never a traceback, never a flood."""
    err = context.get("exception")
    words = shown(context.get("message", "event loop error"), 200)
    line = words + (f": {type(err).__name__}: {shown(err, 200)}" if err else "")
    now = loop.time()
    last, unsaid = _loop_errors.get(words, (-math.inf, 0))
    if now - last < LOOP_ERROR_EVERY_S:
        _loop_errors[words] = (last, unsaid + 1)
        return
    _loop_errors[words] = (now, 0)
    log.error("armcal web: %s%s", line, f" ({unsaid} more like it not logged)" if unsaid else "")
