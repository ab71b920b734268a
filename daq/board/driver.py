"""The ENC3 board driver: the thread that owns the port, around a pure session.

:class:`BoardDriver` opens a board by path or pyserial URL
(``serial.serial_for_url``, exclusive where the transport supports it) and
runs one reading thread that owns every read of the port, as pyserial's
``threaded.ReaderThread`` does.  Every protocol decision (command and ACK
matching, retries, the BOOT re-START, the stall rule, the checks after a
reopen) is taken by :class:`daq.board.session.Session`, which the thread
feeds with bytes and the time; the driver writes what the session asks,
closes and reopens the port with backoff when it says so (or when a read
fails), and delivers readings, events and command results::

    caller threads ── submit ──┐          ┌── on_sample / queue (readings)
                               ▼          │
    port ── read ──▶ reading thread ──▶ Session.feed / tick ──▶ Output
      ▲                                   │   write · items · close
      └──────────── write ────────────────┘

Errors: :class:`TransportError` (port missing, busy, no permission),
:class:`BoardTimeout` (no answer after every retry), :class:`ProtocolError`
(a board that is not an ENC3 v1 with three 10-bit encoders, or a refused
command).
"""

from __future__ import annotations

import collections
import errno
import functools
import os
import queue
import stat
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import serial

from armcal.errors import BoardTimeout, InputError, ProtocolError, TransportError
from daq.board.events import LinkEvent, PortRefused, Reconnected, WrongBoard
from daq.board.session import Command, Output, Session
from daq.enc3.codec import Info
from daq.enc3.link_stats import LinkStats, Reading
from daq.timestamps import utc_now

__all__ = ["BoardDriver", "LinkStats", "Reading", "describe_open_error", "link_identity"]

READ_TIMEOUT_S = 0.05
"""Longest a read blocks: how often the thread checks deadlines and stalls."""
BACKOFF_S = (0.05, 0.1, 0.2, 0.5, 1.0)
"""Delays between attempts to reopen a vanished port (the last one repeats)."""
REFUSALS = frozenset({PortRefused.kind, WrongBoard.kind})
"""Events that repeat at every reopen attempt while nothing changes: passed on once, then only recorded."""
EVENT_HISTORY = 1000
"""Most recent events kept in ``BoardDriver.events``."""
WAIT_MARGIN_S = 2.0
"""A caller waits this much longer than every retry takes before giving up itself."""

_PORT_ERRORS = (serial.SerialException, OSError, TypeError, AttributeError)
_PTY_SLAVE_MAJORS = range(136, 144)  # Linux Unix98 pty slaves, /dev/pts/N


def pty_identity(path: str) -> tuple[int, int] | None:
    """``(device number, node creation time in ns)`` of the pty slave ``path`` names.

    ``None`` for a URL, a missing path or anything but a pty slave.  A pty's
    number is free again once its last descriptor closes, and the next pty
    opened on the machine may take it: the same number with a newer node is
    another program's terminal.
    """
    if "://" in path:
        return None
    try:
        st = os.stat(path)
    except OSError:
        return None
    if not stat.S_ISCHR(st.st_mode) or os.major(st.st_rdev) not in _PTY_SLAVE_MAJORS:
        return None
    return st.st_rdev, st.st_ctime_ns


def link_identity(path: str) -> tuple[tuple[int, int, int, str], ...] | None:
    """The symbolic links ``path`` goes through, each as ``(device, inode, ctime in ns, target)``.

    ``None`` for a URL or a path that is no link.  A link its owner removed and
    made again (a bridge restarted, an emulator's board plugged back) is a new
    inode with a newer change time, even when it points at the same name.
    """
    if "://" in path:
        return None
    chain = []
    current = path
    for _ in range(40):  # the kernel's own limit on links followed
        try:
            st = os.lstat(current)
            if not stat.S_ISLNK(st.st_mode):
                break
            target = os.readlink(current)
        except OSError:
            break
        chain.append((st.st_dev, st.st_ino, st.st_ctime_ns, target))
        current = os.path.join(os.path.dirname(current), target)
    return tuple(chain) or None


def describe_open_error(url: str, err: BaseException) -> str:
    """One line saying why ``url`` could not be opened, and what to do."""
    code = getattr(err, "errno", None)
    text = str(err)
    if code == errno.ENOENT or "No such file" in text:
        return f"no such port {url} (is the board plugged in? see ls /dev/serial/by-id/)"
    if code == errno.EACCES or "Permission denied" in text:
        return (
            f"permission denied on {url}: add your user to the 'dialout' group "
            "(sudo usermod -aG dialout $USER) and log in again"
        )
    if code in (errno.EBUSY, errno.EAGAIN) or "exclusively lock" in text:
        return (f"port {url} is in use by another program (a running armcal serve holds its "
                "board's port: stop it first, e.g. sudo systemctl stop armcal)")
    return f"cannot open {url}: {text}"


@dataclass(frozen=True)
class LinkSettings:
    """What the driver asks of the link: the stream's rate and the session's timing rules.

    ``rate_hz`` is the rate :meth:`BoardDriver.start` asks for; each command is sent up to
    ``1 + retries`` times, waiting ``ack_timeout_s`` for its answer each time; while
    streaming, no frame for ``stall_timeout_s`` is treated as a lost port.
    """

    rate_hz: int = 100
    ack_timeout_s: float = 0.5
    retries: int = 3
    stall_timeout_s: float = 2.0


class BoardDriver:
    """Driver of one ENC3 board.

    Parameters
    ----------
    url_or_path : str
        Device path (``/dev/ttyACM0``, ``/dev/serial/by-id/...``) or a pyserial
        URL (``socket://host:port``, ``rfc2217://...``, ``loop://``).
    baud : int
        Link baud rate (the board runs 115200, 230400, 460800, 1000000).
    link : LinkSettings
        The stream's rate and the timing rules (default ``LinkSettings()``: 100 Hz,
        0.5 s ACK timeout, 3 retries, 2 s stall timeout).
    on_sample : callable, optional
        Called on the reading thread with each streamed :class:`Reading`
        instead of queueing it for :meth:`readings`.
    on_event : callable, optional
        ``on_event(event)`` on the reading thread with each board event's record
        (:mod:`daq.board.events`): :class:`BoardBooted`, :class:`Disconnected`,
        :class:`Stalled`, :class:`Reconnected`, :class:`WrongBoard` (a board
        with another serial answered after a reopen) and :class:`PortRefused`
        (the port could not or may not be reopened; its ``reason`` says why).  A refusal is passed on once, not at every
        attempt, until the reason changes or the board is back.
    max_events : int
        :attr:`events` keeps the last ``max_events`` ``(monotonic_s, kind,
        detail)`` entries; older ones are dropped and counted in
        :attr:`events_dropped`, so a reset storm cannot grow it without bound.
    """

    def __init__(
        self,
        url_or_path: str,
        baud: int = 115200,
        link: LinkSettings | None = None,
        on_sample: Callable[[Reading], None] | None = None,
        on_event: Callable[[LinkEvent], None] | None = None,
        max_queue: int = 1_000_000,
        max_events: int = EVENT_HISTORY,
    ) -> None:
        link = link or LinkSettings()
        if link.rate_hz < 1 or link.rate_hz > 0xFFFF:
            raise InputError(f"rate {link.rate_hz} Hz is outside 1..65535")
        self.url = str(url_or_path)
        self.baud = baud
        self.ack_timeout_s = link.ack_timeout_s
        self.retries = link.retries
        self.stall_timeout_s = link.stall_timeout_s
        self.on_sample = on_sample
        self.on_event = on_event
        self.events: collections.deque[tuple[float, str, dict]] = collections.deque(
            maxlen=max(1, max_events))
        self.events_dropped = 0
        self.queue_overflows = 0
        self._queue: queue.Queue[Reading] = queue.Queue(maxsize=max_queue)
        self._session = Session(
            self.url, rate_hz=link.rate_hz, ack_timeout_s=link.ack_timeout_s, retries=link.retries,
            stall_timeout_s=link.stall_timeout_s, now=time.monotonic(),
        )
        self._lock = threading.RLock()  # the session and the port's write side
        self._waiters: dict[Command, threading.Event] = {}
        self._ser = None
        self._thread: threading.Thread | None = None
        self._closing = threading.Event()
        self._reopen_attempt = 0
        self._pty: tuple[int, int] | None = None  # the pty slave last opened (pty_identity)
        self._link: tuple | None = None  # the links the path went through when it was last opened
        self._said: tuple[str, str] | None = None  # the refusal last reported (said once, not per retry)

    # ------------------------------------------------------------------ public

    @property
    def stats(self) -> LinkStats:
        """Cumulative link counters (see :class:`daq.enc3.link_stats.LinkStats`)."""
        return self._session.stats

    @property
    def info(self) -> Info | None:
        """The board's identity from its last INFO (``None`` before :meth:`open`)."""
        return self._session.info

    @info.setter
    def info(self, value: Info | None) -> None:
        self._session.info = value

    @property
    def connected(self) -> bool:
        """Whether the board answered on an open port (false while reopening)."""
        return self._session.connected

    @connected.setter
    def connected(self, value: bool) -> None:
        self._session.connected = value

    @property
    def rate_hz(self) -> int:
        """The stream rate :meth:`start` asks for (and a re-START after a reset)."""
        return self._session.rate_hz

    @rate_hz.setter
    def rate_hz(self, value: int) -> None:
        self._session.rate_hz = int(value)

    @property
    def streaming(self) -> bool:
        """Whether the host wants the board streaming (survives resets and unplugs)."""
        return self._session.want_stream

    def open(self) -> Info:
        """Open the port, start the reading thread, and check the board's IDENT.

        Returns
        -------
        Info
            The board's identity (also kept as ``self.info``).

        Raises
        ------
        TransportError
            The port does not exist, is busy, or may not be opened.
        BoardTimeout
            Nothing answered IDENT after every retry.
        ProtocolError
            The board is not ENC3 protocol 1 with three 10-bit encoders.
        """
        if self._thread is not None:
            raise RuntimeError("driver already open")
        self._ser = self._open_port()
        self._closing.clear()
        self._thread = threading.Thread(target=self._run, name=f"enc3:{self.url}", daemon=True)
        self._thread.start()
        try:
            info = self._call("IDENT", self._session.ident).answer(Info)
            with self._lock:
                self._session.accept_info(info)
        except BaseException:
            self.close()
            raise
        return info

    def start(self, rate_hz: int | None = None) -> None:
        """Ask for SAMPLE frames at ``rate_hz`` (default: the constructor's).

        Raises
        ------
        InputError
            The rate is above what the board promises at this baud.
        BoardTimeout, ProtocolError
            No ACK after every retry, or the board refused.
        """
        rate = self.rate_hz if rate_hz is None else int(rate_hz)
        info = self.info
        if info is not None and not 1 <= rate <= info.max_rate_hz:
            raise InputError(
                f"rate {rate} Hz is outside 1..{info.max_rate_hz} Hz, what board "
                f"{info.serial} promises at {self.baud} baud"
            )
        try:
            self._call("START", lambda now: self._session.start(now, rate))
        except BaseException:
            self._session.want_stream = False
            raise

    def stop(self) -> None:
        """Stop the stream.  SAMPLE frames sent before the ACK are still delivered."""
        if self._thread is None:
            self._session.want_stream = False
            return
        self._call("STOP", self._session.stop)

    def read_one(self) -> Reading:
        """One READ: the board latches its encoders now and answers one SAMPLE."""
        return self._call("READ", self._session.read).answer(Reading)

    def get(self, timeout_s: float | None = None) -> Reading | None:
        """The next streamed reading, or ``None`` after ``timeout_s``."""
        try:
            return self._queue.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def readings(self, timeout_s: float | None = None) -> Iterator[Reading]:
        """Streamed readings in arrival order; ends after ``timeout_s`` without one."""
        while True:
            r = self.get(timeout_s)
            if r is None:
                return
            yield r

    def close(self) -> None:
        """Stop the reading thread and close the port (does not send STOP)."""
        self._closing.set()
        thread, self._thread = self._thread, None
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=5.0)
        self._close_port()
        with self._lock:
            out = self._session.fail_all(TransportError(f"driver for {self.url} closed"))
        self._dispatch(out)

    def __enter__(self) -> BoardDriver:
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        try:
            if self.streaming and self.connected:
                self.stop()
        except (TransportError, ProtocolError):
            pass
        finally:
            self.close()

    # ---------------------------------------------------------------- commands

    def _call(self, name: str, submit: Callable[[float], tuple[Command, Output]]) -> Command:
        """Submit a command to the session and wait for its answer (or its failure):
        the finished command, whose :meth:`~Command.answer` is the answer."""
        if self._thread is None:
            raise TransportError(f"driver for {self.url} is not open")
        done = threading.Event()
        with self._lock:
            cmd, out = submit(time.monotonic())
            self._waiters[cmd] = done
            self._write(out.write)
        limit = (self.retries + 1) * self.ack_timeout_s + WAIT_MARGIN_S
        if not done.wait(limit):
            with self._lock:
                self._session.cancel(cmd)
                self._waiters.pop(cmd, None)
            raise BoardTimeout(f"board at {self.url} did not answer {name}")
        if cmd.error is not None:
            raise cmd.error
        return cmd

    def _step(self, call: Callable[[], Output]) -> None:
        """Run one session call under the lock, write what it asks, then deliver."""
        with self._lock:
            out = call()
            self._write(out.write)
        if out.close is not None:
            self._close_port()
        self._dispatch(out)

    def _write(self, data: bytes | bytearray) -> None:
        ser = self._ser
        if not data or ser is None:
            return  # no port: the session retries at the deadline, or fails the command
        try:
            ser.write(data)
        except _PORT_ERRORS:
            pass  # the reading side sees the port go and reconnects

    def _dispatch(self, out: Output) -> None:
        for item in out.items:
            if type(item) is Reading:
                self._deliver(item)
            elif isinstance(item, LinkEvent):
                self._emit(item)
            elif type(item) is Command:
                with self._lock:
                    done = self._waiters.pop(item, None)
                if done is not None:
                    done.set()

    def _deliver(self, r: Reading) -> None:
        if self.on_sample is not None:
            try:
                self.on_sample(r)
            except Exception as err:  # noqa: BLE001 - a caller's bug must not stop the reading thread
                self._record("callback_error", {"error": repr(err)})
            return
        try:
            self._queue.put_nowait(r)
        except queue.Full:
            self.queue_overflows += 1

    def _record(self, kind: str, detail: dict) -> None:
        if len(self.events) == self.events.maxlen:
            self.events_dropped += 1
        self.events.append((time.monotonic(), kind, detail))

    def _emit(self, event: LinkEvent) -> None:
        if isinstance(event, Reconnected):  # the next loss starts the backoff again from its shortest delay
            self._reopen_attempt = 0
            self._said = None  # the next refusal is news again
        kind, detail = event.kind, event.detail()
        self._record(kind, detail)
        if kind in REFUSALS:  # said once, not once per retry: the same refusal is only recorded
            key = (kind, str(detail.get("reason") or detail.get("serial")))
            if key == self._said:
                return
            self._said = key
        if self.on_event is not None:
            try:
                self.on_event(event)
            except Exception as err:  # noqa: BLE001 - a caller's bug must not stop the reading thread
                self._record("callback_error", {"error": repr(err)})

    # ------------------------------------------------------------------- port

    def _open_port(self):
        link = link_identity(self.url)
        ser = self._open_url()
        self._pty = pty_identity(self.url) or self._pty
        self._link = link
        return ser

    def _reused_pty(self) -> str | None:
        """Why the path must not be reopened: its pty was closed and the number reused.

        A link made again since the port was opened (another inode, a newer
        change time) names a new port, whatever its number: its owner (a bridge,
        an emulator) recreated it, and the board behind it is checked once open
        (IDENT, the same serial).  Only a link left as it was, pointing at a
        number another program's terminal took, is refused.
        """
        pty = pty_identity(self.url)
        if pty is None or self._pty is None or pty[0] != self._pty[0] or pty[1] == self._pty[1]:
            return None
        link = link_identity(self.url)
        if link is not None and link != self._link:
            return None
        return (f"{self.url} now names another program's terminal (pty {os.minor(pty[0])} "
                "was closed and its number reused, and the link was not made again); not opening it")

    def _open_url(self):
        try:
            try:
                return serial.serial_for_url(
                    self.url, baudrate=self.baud, timeout=READ_TIMEOUT_S,
                    write_timeout=1.0, exclusive=True,
                )
            except (TypeError, NotImplementedError):  # a transport without locking
                return serial.serial_for_url(
                    self.url, baudrate=self.baud, timeout=READ_TIMEOUT_S, write_timeout=1.0
                )
        except (serial.SerialException, OSError, ValueError) as err:
            raise TransportError(describe_open_error(self.url, err)) from err

    def _close_port(self) -> None:
        with self._lock:
            ser, self._ser = self._ser, None
        if ser is not None:
            try:
                ser.close()
            except _PORT_ERRORS:
                pass

    def _lose_port(self, why: str) -> None:
        """A read failed (EOF, error, the node vanished): close and start reopening."""
        self._close_port()
        self._reopen_attempt = 0
        self._step(lambda: self._session.port_lost(why))

    def _try_reopen(self) -> None:
        delay = BACKOFF_S[min(self._reopen_attempt, len(BACKOFF_S) - 1)]
        self._reopen_attempt += 1
        if self._closing.wait(delay):
            return
        reused = self._reused_pty()
        if reused is not None:  # opening it would configure and write to that terminal
            self._emit(PortRefused(port=self.url, reason=reused))
            return
        try:
            ser = self._open_port()
        except TransportError as err:  # missing, busy, no permission: say why (once), keep trying
            self._emit(PortRefused(port=self.url, reason=str(err)))
            return

        def reopened() -> Output:
            self._ser = ser
            return self._session.port_opened(time.monotonic())

        self._step(reopened)

    # --------------------------------------------------------- reading thread

    def _run(self) -> None:
        session = self._session
        while not self._closing.is_set():
            ser = self._ser
            if ser is None:
                self._try_reopen()
                self._step(lambda: session.tick(time.monotonic()))
                continue
            try:
                waiting = ser.in_waiting
                data = ser.read(waiting if waiting > 0 else 1)
            except _PORT_ERRORS as err:
                if not self._closing.is_set():
                    self._lose_port(f"read failed: {err}")
                continue
            now = time.monotonic()
            utc = utc_now()
            if data:
                self._step(functools.partial(session.feed, data, now, utc))
            self._step(functools.partial(session.tick, now, utc))
