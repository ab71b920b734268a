"""The acquisition daemon: owns the board, keeps recent readings, serves clients.

``armcal serve`` runs one :class:`Daemon`: the socket in front of one
:class:`daq.service.commands.StationService`, which opens the board through
:class:`daq.board.driver.BoardDriver` (which reopens the port by itself after an
unplug and restarts streaming after a board reset), keeps the last few
seconds of readings, holds the database and the capture session, and answers
each request.  The daemon serves clients on a local Unix socket with the
JSON-lines protocol of :mod:`daq.service.ipc`, hands each validated request
to the service (one lookup in its command table) and acts on the markers it
returns: follow the stream, cancel this connection's capture, run a capture
on a thread of its own.

Threads: the driver's reading thread only appends to the service's window; one thread
accepts clients; each client has a reader thread (requests and replies) and a
writer thread draining a bounded queue of stream events, so a slow or dead
client loses its own events (counted) and never holds up acquisition or the
other clients.  A client that sends nothing for ``client_idle_timeout_s`` is
closed, and at :data:`MAX_CLIENTS` the longest idle one makes room for a new
one.  Every request is validated by its model (:mod:`daq.service.requests`) first.
Captures are serialised by a lock, held at most ``max_request_timeout_s``
waiting for the arm; each tagged pose is committed to the database before its
reply is sent.

The socket's folder is created 0700 and refused when another user owns it or
others may write in it; only a stale socket is ever removed, and the lock is
opened without following symbolic links.

Logging goes to stderr, one line per event with a ``<N>`` syslog priority
prefix that journald reads; readiness is told to systemd through
``$NOTIFY_SOCKET`` when it is set.
"""

from __future__ import annotations

import errno
import fcntl
import logging
import os
import queue
import select
import signal
import socket
import stat
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from armcal.errors import (
    ArmcalError,
    ConfigError,
    InputError,
    Remedy,
    StorageError,
    TransportError,
)
from daq import armcal_version
from daq.board.events import LinkEvent
from daq.display import shown
from daq.service.commands import (
    SERVICE,
    Caller,
    CancelPending,
    CaptureJob,
    ClientFigures,
    StationService,
    Stream,
)
from daq.service.ipc import (
    MAX_LINE_BYTES,
    PROTOCOL_VERSION,
    decode_message,
    encode_event,
    encode_message,
    error_payload,
    peer_uid,
)
from daq.service.replies import (
    BoardEvent,
    CancelReply,
    ClosingEvent,
    Greeting,
    ReadingEvent,
    Reply,
    SubscribeReply,
)
from daq.service.requests import MAX_SUBSCRIBE_HZ, Request, parse_request, request_id
from daq.settings import Settings

if TYPE_CHECKING:
    from daq.board.driver import BoardDriver
    from daq.store.storage import Store

log = logging.getLogger("armcal.daemon")

SUBSCRIBER_QUEUE = 64
SEND_TIMEOUT_S = 10.0  # a client that takes nothing for this long is dropped
SEND_BUFFER_BYTES = 32768  # per client: a stalled subscriber fills it quickly, then loses events
MAX_CLIENTS = 64
"""Request clients (captures, status, ...) served at once; subscribers are counted apart."""
MAX_SUBSCRIBERS = 64
"""Clients following the reading stream at once."""
SUBSCRIBER_STALL_S = 5.0
"""A subscriber whose queue stays full this long (it reads nothing) is dropped."""
LISTEN_BACKLOG = 256  # connections waiting to be accepted: a burst of clients queues, not refused
JOURNAL_LINE_CHARS = 4000
STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP, signal.SIGQUIT)
"""Each ends the daemon the same way: session ended, socket removed, board and database closed."""
DB_CHECK_S = 1.0  # how often the database file is checked between captures

_SYSLOG_PRIORITY = {logging.DEBUG: 7, logging.INFO: 6, logging.WARNING: 4, logging.ERROR: 3, logging.CRITICAL: 2}


class JournalFormatter(logging.Formatter):
    """``<N>message``: one line, a syslog priority prefix, control characters shown escaped."""

    def format(self, record: logging.LogRecord) -> str:
        prio = _SYSLOG_PRIORITY.get(record.levelno, 6)
        return f"<{prio}>{shown(record.getMessage(), JOURNAL_LINE_CHARS)}"


def configure_logging(stream=None, level: int = logging.INFO) -> None:
    """Send the daemon's log to stderr in the journald-friendly form."""
    handler = logging.StreamHandler(stream or sys.stderr)
    handler.setFormatter(JournalFormatter())
    root = logging.getLogger("armcal")
    root.handlers[:] = [handler]
    root.setLevel(level)
    root.propagate = False


def sd_notify(message: str) -> bool:
    """Send ``message`` (e.g. ``"READY=1"``) to systemd, if ``$NOTIFY_SOCKET`` is set."""
    addr = os.environ.get("NOTIFY_SOCKET")
    if not addr:
        return False
    if addr.startswith("@"):
        addr = "\0" + addr[1:]
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
            s.sendto(message.encode(), addr)
        return True
    except OSError as err:
        log.warning("cannot notify systemd at %s: %s", os.environ.get("NOTIFY_SOCKET"), err)
        return False


def watchdog_interval_s() -> float | None:
    """Half of systemd's ``$WATCHDOG_USEC`` (seconds), when the watchdog is on for this process."""
    usec = os.environ.get("WATCHDOG_USEC")
    pid = os.environ.get("WATCHDOG_PID")
    if not usec or (pid and pid != str(os.getpid())):
        return None
    try:
        return max(0.05, int(usec) / 2e6)
    except ValueError:
        return None


class _Client:
    """One connected client: its socket, send lock and bounded event queue."""

    def __init__(self, daemon: Daemon, sock: socket.socket, number: int):
        self.daemon = daemon
        self.sock = sock
        self.number = number
        self.send_lock = threading.Lock()
        self.events: queue.Queue[bytes | None] = queue.Queue(SUBSCRIBER_QUEUE)
        self.subscribed = False
        self.period_s = 0.2
        self.next_due = 0.0
        self.dropped = 0
        self.closed = threading.Event()
        self.last_active = time.monotonic()  # connected, or last reply sent
        self.busy = False  # a request is being answered (a capture may wait for the arm)
        self.cancel = threading.Event()  # set: this client's pending capture is cancelled
        self.capturing: threading.Thread | None = None
        self.capture_busy = False  # a capture of this client is pending (cleared before its reply is sent)
        self.captured = False  # this connection has asked for a capture: an operator's, evicted last
        self.caller = SERVICE  # who is at the other end (set from the peer credentials on accept)
        self.full_since: float | None = None  # when its event queue became full (None: it is not)

    def idle_s(self, now: float) -> float | None:
        """Seconds this client has been idle, or None when it is not idle (busy or following the stream)."""
        if self.busy or self.capture_busy or self.subscribed or self.closed.is_set():
            return None
        return now - self.last_active

    def drop(self, why: str) -> None:
        """Close the connection, telling the client why when its socket takes one more line."""
        log.info("client %d dropped: %s", self.number, why)
        try:
            self.sock.send(encode_event(ClosingEvent(reason=why)), socket.MSG_DONTWAIT)
        except OSError:
            pass
        self.close()

    def send(self, obj: dict[str, Any]) -> None:
        data = encode_message(obj)
        with self.send_lock:
            self.sock.sendall(data)

    def offer(self, data: bytes, now: float | None = None) -> None:
        """Queue a stream event; drop it (and count) when the client is behind.

        A subscriber whose queue stays full for :data:`SUBSCRIBER_STALL_S`
        reads nothing: it is dropped, so it holds no place any longer.
        """
        try:
            self.events.put_nowait(data)
            self.full_since = None
        except queue.Full:
            self.dropped += 1
            self.daemon.dropped_events += 1
            now = time.monotonic() if now is None else now
            if self.full_since is None:
                self.full_since = now
            elif now - self.full_since >= SUBSCRIBER_STALL_S:
                self.drop(f"read none of the stream for {SUBSCRIBER_STALL_S:g} s")

    def close(self) -> None:
        if self.closed.is_set():
            return
        self.closed.set()
        try:
            self.events.put_nowait(None)
        except queue.Full:
            pass
        try:
            self.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self.sock.close()

    def run_reader(self) -> None:
        try:
            self.send(self.daemon.greeting())
            with self.sock.makefile("rb") as fh:
                while not self.closed.is_set():
                    line = fh.readline(MAX_LINE_BYTES + 1)
                    if not line:
                        break
                    if len(line) > MAX_LINE_BYTES:
                        # refused whole: its tail must never be read as further requests
                        log.warning("client %d sent a line over %d bytes: refused, connection closed",
                                    self.number, MAX_LINE_BYTES)
                        self.reply({"id": None, "ok": False, "error": {**error_payload(InputError(
                            f"a request line is at most {MAX_LINE_BYTES} bytes: refused whole, "
                            "and the connection is closed")), "reason": "line_too_long"}})
                        break
                    if not line.strip():
                        continue
                    self.busy = True
                    try:
                        reply = self.daemon.handle_line(line, self)
                    finally:
                        self.busy = False
                        self.last_active = time.monotonic()
                    if reply is not None:  # None: a capture answers from its own thread
                        self.reply(reply)
        except OSError:
            pass
        finally:
            self.cancel.set()  # a client that goes away cancels its pending capture
            self.close()
            self.daemon.forget(self)

    def reply(self, reply: dict[str, Any]) -> None:
        try:
            self.send(reply)
        except (TypeError, ValueError) as err:  # a reply JSON cannot carry: a bug, said as such
            log.error("reply to client %d cannot be sent: %s", self.number, err)
            self.send({"id": reply.get("id"), "ok": False,
                       "error": error_payload(ArmcalError(f"internal error: {err}"))})

    def follow(self, rate_hz: float) -> SubscribeReply:
        """Follow the reading stream at ``rate_hz`` from now on (``subscribe``).

        Subscribers have places of their own (:data:`MAX_SUBSCRIBERS`): at the
        limit, a subscriber that is behind (its queue full) makes room, else the
        subscription is refused.
        """
        self.daemon.make_room_for_subscriber(self)
        self.period_s = 1.0 / rate_hz
        self.subscribed = True
        return SubscribeReply(rate_hz=1.0 / self.period_s)

    def cancel_pending(self) -> CancelReply:
        """Cancel this connection's pending capture (``cancel``); says whether one was pending."""
        pending = self.capture_busy
        self.cancel.set()
        return CancelReply(pending=pending)

    def start_capture(self, rid: int | str | None, req: Request, job: CaptureJob) -> None:
        """Run a capture on its own thread, so this client's ``cancel`` (or its going away) is read meanwhile."""
        if self.capture_busy:
            raise InputError("a capture is already in progress on this connection: wait for it or cancel it")
        self.cancel.clear()
        self.capture_busy = True
        self.captured = True

        def work() -> None:
            try:
                reply = self.daemon.answer(rid, req, self, lambda: job.run(self.cancel))
            finally:
                self.capture_busy = False  # before the reply: the client may send its next capture at once
                self.last_active = time.monotonic()
            if reply.get("error", {}).get("reason") == "cancelled":
                log.info("capture cancelled by client %d: nothing stored", self.number)
            try:
                self.reply(reply)
            except OSError:
                pass

        self.capturing = threading.Thread(target=work, name=f"armcal-capture-{self.number}", daemon=True)
        self.capturing.start()

    def run_writer(self) -> None:
        while not self.closed.is_set():
            data = self.events.get()
            if data is None:
                break
            try:
                with self.send_lock:
                    self.sock.sendall(data)
            except OSError:
                self.close()
                break


class Daemon:
    """The acquisition daemon: the socket and its clients in front of a :class:`StationService`.

    Parameters
    ----------
    settings : Settings
        Port, baud, rate, database, socket, settle and tag tolerances, station.
    operator : str, optional
        Operator of the first capture session.
    driver_factory : callable, optional
        ``driver_factory(port, baud=, link=, on_sample=, on_event=)``
        returning a :class:`daq.board.driver.BoardDriver`-like object (tests).
    """

    def __init__(self, settings: Settings, operator: str | None = None,
                 driver_factory: Callable[..., BoardDriver] | None = None):
        if operator is not None:  # the same bounds as an operator named over the socket
            parse_request({"cmd": "session", "operator": operator})
        self.settings = settings
        self.operator = operator
        self.service = StationService(settings, driver_factory=driver_factory,
                                      on_board_event=self._to_subscribers, client_figures=self.client_figures)
        self.socket_path = Path(settings.socket)
        self.lock_path = self.socket_path.with_name(self.socket_path.name + ".lock")
        self.stop_event = threading.Event()
        self.clients: set[_Client] = set()
        self._clients_lock = threading.Lock()
        self._client_number = 0
        self.dropped_events = 0
        self._lock_fd: int | None = None
        self._listener: socket.socket | None = None
        self._socket_inode: int | None = None
        self._threads: list[threading.Thread] = []  # they run as long as the daemon serves
        self._warm: threading.Thread | None = None

    # ------------------------------------------------------------ lifecycle

    def _prepare_folder(self) -> None:
        """Create the socket's folder 0700, or check the existing one is safe (as OpenSSH does).

        A folder owned by another user (root excepted), or writable by the
        group or by others, is refused: whoever can write there can replace
        the socket or the lock.  The socket path itself must be absent or a
        socket.
        """
        folder = self.socket_path.parent
        try:
            folder.parent.mkdir(parents=True, exist_ok=True)
            os.mkdir(folder, 0o700)
            os.chmod(folder, 0o700)  # whatever the umask
        except FileExistsError:
            pass
        except OSError as err:
            raise TransportError(f"cannot create the socket folder {folder}: {err.strerror}") from err
        try:
            st = os.stat(folder)
        except OSError as err:
            raise TransportError(f"cannot use the socket folder {folder}: {err.strerror}") from err
        if not stat.S_ISDIR(st.st_mode):
            raise TransportError(f"the socket folder {folder} is not a folder")
        mode = stat.S_IMODE(st.st_mode)
        if st.st_uid not in (os.geteuid(), 0):
            raise TransportError(
                f"the socket folder {folder} belongs to uid {st.st_uid}, not to this user (uid {os.geteuid()}): "
                "refused; remove it", remedy=Remedy.SOCKET,
            )
        if mode & 0o022:
            raise TransportError(
                f"the socket folder {folder} is writable by {'others' if mode & 0o002 else 'its group'} "
                f"(mode {mode:04o}): refused; make it 0700 or 0750 (chmod 700 {folder})", remedy=Remedy.SOCKET,
            )
        try:
            sst = os.lstat(self.socket_path)
        except FileNotFoundError:
            return
        except OSError as err:
            raise TransportError(f"cannot use the socket path {self.socket_path}: {err.strerror}") from err
        if not stat.S_ISSOCK(sst.st_mode):
            kind = ("a folder" if stat.S_ISDIR(sst.st_mode) else "a symbolic link" if stat.S_ISLNK(sst.st_mode)
                    else "a regular file" if stat.S_ISREG(sst.st_mode) else "not a socket")
            raise TransportError(
                f"{self.socket_path} is {kind}, not a socket: refused (nothing was changed); remove it",
                remedy=Remedy.SOCKET,
            )

    def _take_lock(self) -> None:
        self._prepare_folder()
        flags = os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC | os.O_NONBLOCK
        try:
            fd = os.open(self.lock_path, flags, 0o600)
        except OSError as err:
            if err.errno == errno.ELOOP:
                raise TransportError(f"the lock {self.lock_path} is a symbolic link: refused (its target "
                                     "is not touched); remove it") from err
            raise TransportError(f"cannot create the lock file {self.lock_path}: {err.strerror}") from err
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_uid != os.geteuid() or st.st_nlink != 1:
            os.close(fd)
            raise TransportError(f"the lock {self.lock_path} is not a plain file of this user: refused; remove it")
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = shown(os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown", 32)
            os.close(fd)
            raise TransportError(
                f"another armcal daemon (pid {holder}) already serves {self.socket_path} "
                f"(lock {self.lock_path})"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._lock_fd = fd

    def _bind(self) -> None:
        path = self.socket_path
        self._prepare_folder()  # again: the path may have changed while the board opened
        if path.exists() or path.is_symlink():
            probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            probe.settimeout(1.0)
            try:
                probe.connect(str(path))
            except (ConnectionRefusedError, FileNotFoundError):
                path.unlink(missing_ok=True)  # a stale socket left by a killed daemon
            except OSError as err:
                raise TransportError(f"the socket {path} is in use but does not answer ({err}): "
                                     "refused; stop what holds it first") from err
            else:
                raise TransportError(f"a daemon already answers at {path}; stop it first")
            finally:
                probe.close()
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        old = os.umask(0o117)
        try:
            sock.bind(str(path))
        except OSError as err:
            sock.close()
            raise TransportError(f"cannot create the socket {path}: {err.strerror}") from err
        finally:
            os.umask(old)
        os.chmod(path, 0o660)
        sock.listen(LISTEN_BACKLOG)
        sock.settimeout(0.5)
        self._socket_inode = os.stat(path).st_ino
        self._listener = sock

    def start(self) -> None:
        """Take the lock, open the database and the board, bind the socket, start serving.

        Raises
        ------
        TransportError
            Another daemon holds the socket or the board, or the board cannot be opened.
        StorageError, ConfigError
            The database cannot be used, or the settings are incomplete.
        """
        if not self.settings.port:
            raise ConfigError("no board port", remedy=Remedy.PORT)
        try:
            self._take_lock()
            self.service.open_board()  # before the database: a wrong port creates no database file
            self.service.open_database()
            self._bind()  # clients wait in the backlog until the session below exists
            self.service.new_session(self.operator)
        except BaseException:
            self.close()
            raise
        for target, name in ((self._accept_loop, "accept"), (self._broadcast_loop, "broadcast")):
            t = threading.Thread(target=target, name=f"armcal-{name}", daemon=True)
            t.start()
            self._threads.append(t)
        # the first plan of a large station: a thread that ends when done, so never among the
        # threads whose life the watchdog's health check requires
        self._warm = threading.Thread(target=self.service.warm_plan, name="armcal-plan", daemon=True)
        self._warm.start()
        info = self.service.board_info()
        log.info(
            "serving socket=%s db=%s port=%s board=%s firmware=%s rate_hz=%s session=%s",
            self.socket_path, self.settings.db, self.settings.port, info.get("serial"),
            info.get("firmware"), self.settings.rate_hz, self.service.session_id,
        )
        sd_notify(f"READY=1\nSTATUS=serving {self.socket_path}\nMAINPID={os.getpid()}")

    def run(self) -> int:
        """Start, serve until SIGTERM, SIGINT, SIGHUP or SIGQUIT, stop cleanly; returns the exit code.

        The signal handler only notes the signal (one attribute set: no lock,
        no logging, no I/O, so it cannot deadlock against the code it
        interrupts); ``signal.set_wakeup_fd`` wakes the loop, which does the
        stopping.  A signal during start-up is acted on as soon as start-up ends.
        """
        signalled: list[int] = []

        def _note(signum: int, _frame: object) -> None:
            signalled.append(signum)

        wake_r, wake_w = os.pipe2(os.O_NONBLOCK | os.O_CLOEXEC)
        old_wakeup = signal.set_wakeup_fd(wake_w, warn_on_full_buffer=False)
        old = {s: signal.signal(s, _note) for s in STOP_SIGNALS}
        try:
            self.start()
            interval = watchdog_interval_s()
            next_ping = time.monotonic()
            period = 0.5 if interval is None else min(0.5, interval)
            while not signalled and not self.stop_event.is_set():
                ready, _, _ = select.select([wake_r], [], [], period)
                if ready:
                    try:
                        while os.read(wake_r, 512):
                            pass
                    except BlockingIOError:
                        pass
                if interval is not None and time.monotonic() >= next_ping:
                    if self.healthy():
                        sd_notify("WATCHDOG=1")
                    next_ping = time.monotonic() + interval
            if signalled:
                log.info("stopping on %s", signal.Signals(signalled[0]).name)
        finally:
            self.close()
            for s, h in old.items():
                signal.signal(s, h)
            signal.set_wakeup_fd(old_wakeup)
            os.close(wake_r)
            os.close(wake_w)
        return 0

    def healthy(self) -> bool:
        """Whether the daemon still serves: its accept and broadcast threads run (the watchdog's test)."""
        return bool(self._threads) and all(t.is_alive() for t in self._threads) and self._listener is not None

    def close(self) -> None:
        """Stop serving: remove the socket, end the session, close board and database."""
        self.stop_event.set()
        self.service.stop()  # a capture waiting for the arm gives up now
        if self._listener is not None:
            sd_notify("STOPPING=1")
            self._listener.close()
            self._listener = None
            try:
                if os.stat(self.socket_path).st_ino == self._socket_inode:
                    self.socket_path.unlink()
            except FileNotFoundError:
                pass
        with self._clients_lock:
            clients = list(self.clients)
        for c in clients:
            c.close()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads.clear()
        if self._warm is not None:
            self._warm.join(timeout=2.0)
            self._warm = None
        self.service.close()
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None

    def __enter__(self) -> Daemon:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------ the station, as the service holds it

    @property
    def store(self) -> Store | None:
        """The station's database (None when not serving)."""
        return self.service.store

    @property
    def session_id(self) -> int | None:
        """The current capture session (None between an ``end`` and the next capture)."""
        return self.service.session_id

    @property
    def session_operator(self) -> str | None:
        """The operator of the current capture session."""
        return self.service.session_operator

    @property
    def capture_lock(self) -> threading.Lock:
        """Held while a capture, an undo or a session change is under way."""
        return self.service.capture_lock

    def _to_subscribers(self, event: LinkEvent) -> None:
        """A board event, to every client following the stream."""
        data = encode_event(BoardEvent.of(event))
        with self._clients_lock:
            subs = [c for c in self.clients if c.subscribed]
        for c in subs:
            c.offer(data)

    def client_figures(self) -> ClientFigures:
        """Clients, subscribers and stream events dropped so far (for ``status``)."""
        with self._clients_lock:  # those dropped count no longer, though their threads may not have ended yet
            clients = [c for c in self.clients if not c.closed.is_set()]
        return ClientFigures(clients=len(clients), subscribers=sum(c.subscribed for c in clients),
                             dropped_events=self.dropped_events)

    # ------------------------------------------------------------ clients

    def greeting(self) -> dict[str, Any]:
        """The first line every client reads (a :class:`~daq.service.replies.Greeting`)."""
        return Greeting(
            armcal="daemon", protocol=PROTOCOL_VERSION, pid=os.getpid(), version=armcal_version(),
            socket=str(self.socket_path), port=self.settings.port, board=self.service.board_info(),
            session_id=self.service.session_id,
        ).model_dump(mode="json")

    def _accept_loop(self) -> None:
        while not self.stop_event.is_set():
            listener = self._listener
            if listener is None:
                break
            try:
                conn, _ = listener.accept()
            except TimeoutError:
                continue
            except OSError:
                break
            conn.settimeout(None)
            conn.setsockopt(socket.SOL_SOCKET, socket.SO_SNDTIMEO, _timeval(SEND_TIMEOUT_S))
            conn.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER_BYTES)
            with self._clients_lock:
                requesters = [c for c in self.clients if not c.subscribed]
                full = len(requesters) >= MAX_CLIENTS
                evicted = self._oldest_idle() if full else None
                if evicted is not None:
                    self.clients.discard(evicted)
                    full = False
                if not full:
                    self._client_number += 1
                    client = _Client(self, conn, self._client_number)
                    client.caller = Caller.of_uid(peer_uid(conn))
                    self.clients.add(client)
            if evicted is not None:
                evicted.drop(f"the daemon serves {MAX_CLIENTS} clients and this one was the longest idle")
            if full:
                log.warning("client refused: already %d clients, none idle", MAX_CLIENTS)
                try:
                    conn.sendall(encode_message({**self.greeting(), "error": f"the daemon already serves {MAX_CLIENTS} clients"}))
                except OSError:
                    pass
                conn.close()
                continue
            for target in (client.run_reader, client.run_writer):
                threading.Thread(target=target, name=f"armcal-client-{client.number}", daemon=True).start()

    def _oldest_idle(self) -> _Client | None:
        """The client to make room (caller holds the clients lock), or None.

        The longest idle of the clients that never asked for a capture (viewers,
        scripts), and only when there is none of those, the longest idle
        operator's connection: captures are served before viewers.
        """
        now = time.monotonic()
        idle = [(not c.captured, c.idle_s(now), c.number, c) for c in self.clients]
        idle = [t for t in idle if t[1] is not None]
        return max(idle, key=lambda t: (t[0], t[1], -t[2]))[3] if idle else None

    def make_room_for_subscriber(self, newcomer: _Client) -> None:
        """Room for one more subscriber: at the limit the most stalled one goes, else the newcomer is refused."""
        with self._clients_lock:
            # a client already dropped holds no place, though its thread may not have forgotten it yet
            subs = [c for c in self.clients if c.subscribed and not c.closed.is_set() and c is not newcomer]
            if len(subs) < MAX_SUBSCRIBERS:
                return
            behind = sorted((c for c in subs if c.full_since is not None), key=lambda c: c.full_since or 0.0)
            victim = behind[0] if behind else None
        if victim is None:
            raise InputError(f"the daemon already streams to {MAX_SUBSCRIBERS} clients, all of them reading: "
                             "try again later")
        victim.drop(f"the daemon streams to {MAX_SUBSCRIBERS} clients and this one was the most behind")

    def _drop_idle_clients(self) -> None:
        now = time.monotonic()
        limit = self.settings.client_idle_timeout_s
        with self._clients_lock:
            stale = [c for c in self.clients if (c.idle_s(now) or 0.0) > limit]
        for c in stale:
            c.drop(f"sent nothing for {limit:g} s (client_idle_timeout_s)")

    def forget(self, client: _Client) -> None:
        with self._clients_lock:
            self.clients.discard(client)

    def _broadcast_loop(self) -> None:
        last_seq = None
        next_check = next_sweep = 0.0
        while not self.stop_event.wait(1.0 / MAX_SUBSCRIBE_HZ):
            if time.monotonic() >= next_check:
                next_check = time.monotonic() + DB_CHECK_S
                self.service.check_database()
            if time.monotonic() >= next_sweep:
                self._drop_idle_clients()
                next_sweep = time.monotonic() + 0.5
            with self._clients_lock:
                subs = [c for c in self.clients if c.subscribed]
            reading = self.service.last_reading() if subs else None
            if reading is None:
                continue
            now = time.monotonic()
            due = [c for c in subs if now >= c.next_due]
            if not due or (reading.seq, reading.host_monotonic_s) == last_seq:
                continue
            last_seq = (reading.seq, reading.host_monotonic_s)
            data = encode_event(ReadingEvent(data=self.service.reading_reply(reading)))
            for c in due:
                c.next_due = now + c.period_s
                c.offer(data, now)

    def handle_line(self, line: bytes, client: _Client) -> dict[str, Any] | None:
        """Answer one request line (never raises); None when a capture thread will answer.

        The request is validated by its model (:mod:`daq.service.requests`)
        before anything is done: a refused one changes nothing.  The service
        answers it (one handler a model); a marker it returns is acted on here:
        follow the stream, cancel this connection's capture, or run a capture on
        a thread of its own so that the connection still reads ``cancel``.
        """
        rid: int | str | None = None
        req: Request | None = None
        try:
            raw = decode_message(line)
            rid = request_id(raw)
            req = parse_request(raw)
            outcome = self.service.handle(req, client.caller)
            if isinstance(outcome, CaptureJob):
                client.start_capture(rid, req, outcome)
                return None
            if isinstance(outcome, Stream):
                outcome = client.follow(outcome.rate_hz)
            elif isinstance(outcome, CancelPending):
                outcome = client.cancel_pending()
        except Exception as err:  # noqa: BLE001 - every failure is a reply; failed() logs bugs as bugs
            return self.failed(rid, req, client, err)
        return {"id": rid, "ok": True, "result": _result(outcome)}

    def answer(self, rid: int | str | None, req: Request | None, client: _Client,
               run: Callable[[], Reply | dict[str, Any]]) -> dict[str, Any]:
        """The reply to one request: ``run()``'s result, or its error (never raises)."""
        try:
            result = _result(run())
        except Exception as err:  # noqa: BLE001 - every failure is a reply; failed() logs bugs as bugs
            return self.failed(rid, req, client, err)
        return {"id": rid, "ok": True, "result": result}

    def failed(self, rid: int | str | None, req: Request | None, client: _Client, err: Exception) -> dict[str, Any]:
        """The failed reply for ``err``, logged as what it is (a refusal, a store that failed, a bug)."""
        cmd = getattr(req, "cmd", None)
        if isinstance(err, ArmcalError):
            if isinstance(err, InputError):  # a capture refused, or a request that is not valid
                log.info("%s refused (client %d): %s", cmd or "request", client.number, err)
            elif isinstance(err, StorageError):
                self.service.store_failed(cmd, req, err)
            return {"id": rid, "ok": False, "error": error_payload(err)}
        # a bug must not kill the client thread silently
        log.exception("request failed: %s", err)
        return {"id": rid, "ok": False, "error": error_payload(ArmcalError(f"internal error: {err}"))}


def _result(outcome: Reply | dict[str, Any]) -> dict[str, Any]:
    """A reply's ``result`` as the JSON the daemon sends (a model dumped, a dict as it is)."""
    return outcome.model_dump(mode="json") if isinstance(outcome, Reply) else outcome


def _timeval(seconds: float) -> bytes:
    import struct

    sec = int(seconds)
    return struct.pack("ll", sec, int((seconds - sec) * 1e6))
