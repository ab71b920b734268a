"""The ENC3 protocol session: every decision of the host side, with no port and no clock.

Sans-I/O, as ``h11`` or pyserial's ``threaded.Protocol``: the owner of the
port feeds received bytes with :meth:`Session.feed`, calls :meth:`Session.tick`
when time passes, and submits commands (:meth:`Session.ident`,
:meth:`Session.start`, :meth:`Session.stop`, :meth:`Session.read`).  Each
call takes the time ``now`` (seconds, any monotonic clock) and returns an
:class:`Output`: the bytes to write to the port, what happened in order
(streamed :class:`~daq.enc3.link_stats.Reading` objects, :class:`~daq.board.events.LinkEvent` records,
finished :class:`Command` objects), and whether the port must be closed and
reopened.  Nothing here reads a clock, sleeps, locks or touches a port, so
every rule is tested on a fake clock (``tests/daq/board/test_board_session.py``).

The rules::

    command        sent up to 1 + retries times, ack_timeout_s apart, until its
                   answer (INFO, the ACK naming it, the READ's SAMPLE); ACK
                   status BUSY: retried; any other refusal: BoardProtocolError
    BOOT           count a reset, restart the seq baseline, START again if
                   streaming (one re-START pending at most)
    stall          streaming and no frame for stall_timeout_s: close and reopen
    reopened port  IDENT, check the board (the same serial as before), START if
                   streaming, 'reconnected'; another board: 'wrong_board', close
    quiet link     no byte for QUIET_FLUSH_S: give up a partial frame
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TypeVar

from armcal.errors import BoardProtocolError, BoardTimeout
from daq.board.events import BoardBooted, Disconnected, LinkEvent, Reconnected, Stalled, WrongBoard
from daq.enc3.codec import (
    ENCODER_BITS,
    FLAG_STREAMED,
    N_ENCODERS,
    PROTOCOL_VERSION,
    Ack,
    AckStatus,
    Boot,
    BootReason,
    FrameParser,
    FrameType,
    Ident,
    Info,
    Read,
    Sample,
    Start,
    Stop,
)
from daq.enc3.link_stats import LinkStats, LinkTracker, Reading

__all__ = ["QUIET_FLUSH_S", "Command", "Output", "Session"]

QUIET_FLUSH_S = 0.2
"""No byte for this long: a partial frame held by the parser will never complete."""

BOOT_REASON_NAMES: dict[int, str] = {
    BootReason.POWER_ON: "power-on",
    BootReason.WATCHDOG: "watchdog",
    BootReason.BROWN_OUT: "brown-out",
}


Answer = Info | Ack | Reading
"""What answers a command: INFO (IDENT), the ACK naming it (START, STOP), a SAMPLE (READ)."""

_A = TypeVar("_A", Info, Ack, Reading)


class Command:
    """One command waiting for its answer.

    ``result`` (the answering frame or :class:`Reading`) or ``error`` is set
    when it is ``done``; :meth:`answer` gives the result as the type expected.
    ``internal`` commands are the session's own (the
    re-START after a BOOT, the IDENT after a reopen); they never appear in
    an :class:`Output`.
    """

    __slots__ = (
        "attempts",
        "deadline",
        "done",
        "error",
        "frame",
        "ftype",
        "internal",
        "matches",
        "name",
        "result",
        "then",
    )

    def __init__(self, ftype: FrameType, frame: bytes, matches: Callable[[object], bool],
                 internal: bool = False, then: Callable[..., None] | None = None) -> None:
        self.name = ftype.name
        self.ftype = ftype
        self.frame = frame
        self.matches = matches
        self.deadline = 0.0
        self.attempts = 0
        self.internal = internal
        self.then = then
        self.done = False
        self.result: Answer | None = None
        self.error: Exception | None = None

    def answer(self, kind: type[_A]) -> _A:
        """The result, checked to be a ``kind`` (the frame this command's rule matches)."""
        if not isinstance(self.result, kind):
            raise BoardProtocolError(
                f"{self.name} was answered by {type(self.result).__name__}, not {kind.__name__}")
        return self.result

    def __repr__(self) -> str:
        state = "done" if self.done else f"attempt {self.attempts}"
        return f"<Command {self.name} {state}>"


@dataclass(slots=True)
class Output:
    """What one session call asks of the port's owner.

    ``write``: bytes for the port, in order (dropped if the port is closed:
    the command is then retried or fails on its own).  ``items``: streamed
    readings, events and finished commands, in the order they happened.
    ``close``: the port must be closed and reopened (the reason), the
    session has already counted and reported it.
    """

    write: bytearray = field(default_factory=bytearray)
    items: list[Reading | LinkEvent | Command] = field(default_factory=list)
    close: str | None = None

    @property
    def readings(self) -> list[Reading]:
        return [i for i in self.items if type(i) is Reading]

    @property
    def events(self) -> list[LinkEvent]:
        return [i for i in self.items if isinstance(i, LinkEvent)]

    @property
    def finished(self) -> list[Command]:
        return [i for i in self.items if type(i) is Command]


def _acks(ftype: FrameType) -> Callable[[object], bool]:
    return lambda f: isinstance(f, Ack) and f.cmd == ftype


def _is_info(f: object) -> bool:
    return isinstance(f, Info)


def _is_read_answer(f: object) -> bool:
    return isinstance(f, Reading) and not f.flags & FLAG_STREAMED


def _status_text(status: int) -> str:
    try:
        return AckStatus(status).name.lower().replace("_", " ")
    except ValueError:
        return f"status {status}"


class Session:
    """The host side of one ENC3 link.

    Parameters
    ----------
    port : str
        The port's name, for messages and event details.
    rate_hz : int
        Stream rate of :meth:`start` (and of the re-START after a reset).
    ack_timeout_s, retries : float, int
        Each command is sent up to ``1 + retries`` times, ``ack_timeout_s`` apart.
    stall_timeout_s : float
        Streaming and no frame for this long: the link is treated as lost.
    now : float
        The clock's reading at creation.
    """

    def __init__(self, port: str = "board", *, rate_hz: int = 100, ack_timeout_s: float = 0.5,
                 retries: int = 3, stall_timeout_s: float = 2.0, now: float = 0.0) -> None:
        self.port = port
        self.rate_hz = rate_hz
        self.ack_timeout_s = ack_timeout_s
        self.retries = retries
        self.stall_timeout_s = stall_timeout_s
        self.info: Info | None = None
        self.connected = False
        self.want_stream = False
        self.pending: list[Command] = []
        self.parser = FrameParser()
        self.tracker = LinkTracker()
        self.last_frame_t = now
        self.last_byte_t = now
        self._reopened_t = now

    @property
    def stats(self) -> LinkStats:
        return self.tracker.stats

    # ---------------------------------------------------------------- commands

    def ident(self, now: float) -> tuple[Command, Output]:
        """Ask the board who it is (answered by INFO)."""
        return self._submit(Command(FrameType.IDENT, Ident().encode(), _is_info), now)

    def start(self, now: float, rate_hz: int | None = None) -> tuple[Command, Output]:
        """Ask for SAMPLE frames; the session wants the stream from now on (resets included)."""
        if rate_hz is not None:
            self.rate_hz = rate_hz
        self.want_stream = True
        self.last_frame_t = now  # the stall clock starts now, not at IDENT
        return self._submit(Command(FrameType.START, Start(self.rate_hz).encode(),
                                    _acks(FrameType.START)), now)

    def stop(self, now: float) -> tuple[Command, Output]:
        """Stop the stream.  SAMPLE frames before the ACK are still delivered."""
        self.want_stream = False
        return self._submit(Command(FrameType.STOP, Stop().encode(), _acks(FrameType.STOP)), now)

    def read(self, now: float) -> tuple[Command, Output]:
        """One READ: answered by a SAMPLE with the streamed flag clear."""
        return self._submit(Command(FrameType.READ, Read().encode(), _is_read_answer), now)

    def accept_info(self, info: Info) -> None:
        """Take ``info`` as the board's identity, or raise BoardProtocolError for a board
        this host cannot read; the link is then connected."""
        self.check_info(info)
        self.info = info
        self.connected = True

    def check_info(self, info: Info) -> None:
        if info.proto != PROTOCOL_VERSION or info.n_enc != N_ENCODERS or info.bits != ENCODER_BITS:
            raise BoardProtocolError(
                f"board at {self.port} speaks protocol {info.proto} with {info.n_enc} "
                f"{info.bits}-bit encoders; this driver needs protocol {PROTOCOL_VERSION} "
                f"with {N_ENCODERS} {ENCODER_BITS}-bit encoders"
            )

    def cancel(self, cmd: Command) -> None:
        """Forget ``cmd`` (its caller gave up waiting)."""
        if cmd in self.pending:
            self.pending.remove(cmd)
        if cmd.ftype == FrameType.START and not cmd.internal and not cmd.done:
            self.want_stream = False

    def fail_all(self, error: Exception) -> Output:
        """Fail every pending command with ``error`` (the port's owner is closing)."""
        out = Output()
        for cmd in list(self.pending):
            self._finish(cmd, out, 0.0, error=error, run_then=False)
        self.connected = False
        return out

    def _submit(self, cmd: Command, now: float, out: Output | None = None) -> tuple[Command, Output]:
        out = Output() if out is None else out
        self.pending.append(cmd)
        self._send(cmd, now, out)
        return cmd, out

    def _send(self, cmd: Command, now: float, out: Output) -> None:
        cmd.attempts += 1
        cmd.deadline = now + self.ack_timeout_s
        out.write += cmd.frame

    def _finish(self, cmd: Command, out: Output, now: float, result: Answer | None = None,
                error: Exception | None = None, run_then: bool = True) -> None:
        if cmd in self.pending:
            self.pending.remove(cmd)
        cmd.result, cmd.error, cmd.done = result, error, True
        if not cmd.internal:
            if cmd.ftype == FrameType.START:
                if error is None:
                    self.last_frame_t = now
                else:
                    self.want_stream = False
            out.items.append(cmd)
        if run_then and cmd.then is not None:
            cmd.then(cmd, now, out)

    def _answer(self, frame: Answer, now: float, out: Output) -> bool:
        """Give ``frame`` to the oldest command waiting for it.

        An ACK whose status is not OK answers whichever command it names
        (READ and IDENT included): BUSY leaves the command to be retried at
        its deadline, any other status fails it with BoardProtocolError.
        """
        if not isinstance(frame, Ack) or frame.status == AckStatus.OK:
            cmd = next((c for c in self.pending if c.matches(frame)), None)
            if cmd is None:
                return False
            self._finish(cmd, out, now, result=frame)
            return True
        cmd = next((c for c in self.pending if c.ftype == frame.cmd), None)
        if cmd is None:
            return False
        if frame.status == AckStatus.BUSY:
            self.stats.busy_answers += 1
        else:
            self._finish(cmd, out, now, error=BoardProtocolError(
                f"board refused {cmd.name}: {_status_text(frame.status)}"))
        return True

    # ------------------------------------------------------------------ input

    def feed(self, data: bytes, now: float, utc: str = "") -> Output:
        """Bytes received at ``now`` (``utc``: the same instant as ISO 8601, for readings)."""
        out = Output()
        if data:
            self.last_byte_t = now
            frames = self.parser.feed(data)
            self.stats.absorb_parser(self.parser)
            if frames:
                self._handle(frames, now, utc, out)
        return out

    def tick(self, now: float, utc: str = "") -> Output:
        """Time has passed: quiet-link flush, command deadlines, the stall rule."""
        out = Output()
        if self.parser.pending and now - self.last_byte_t > QUIET_FLUSH_S:
            frames = self.parser.flush()
            self.stats.absorb_parser(self.parser)
            if frames:
                self._handle(frames, now, utc, out)
        self._check_pending(now, out)
        if self.want_stream and self.connected and now - self.last_frame_t > self.stall_timeout_s:
            self.stats.stalls += 1
            out.items.append(Stalled(port=self.port, seconds=round(now - self.last_frame_t, 3)))
            self._lose("no frame while streaming", out)
        return out

    def _handle(self, frames: list, now: float, utc: str, out: Output) -> None:
        self.last_frame_t = now
        batch: list[Sample] = []
        for f in frames:
            if type(f) is Sample:
                batch.append(f)
                continue
            if batch:
                self._deliver(self.tracker.readings(batch, now, utc), now, out)
                batch = []
            if isinstance(f, Boot):
                self._on_boot(f, now, out)
            elif isinstance(f, (Info, Ack)):
                self._answer(f, now, out)
            # host-to-board frames (an echoing transport) are ignored
        if batch:
            self._deliver(self.tracker.readings(batch, now, utc), now, out)

    def _deliver(self, readings: list[Reading], now: float, out: Output) -> None:
        for r in readings:
            if not r.flags & FLAG_STREAMED and self._answer(r, now, out):
                continue
            out.items.append(r)

    def _check_pending(self, now: float, out: Output) -> None:
        for cmd in list(self.pending):
            if now < cmd.deadline:
                continue
            if cmd.attempts <= self.retries:
                self.stats.retries += 1
                self._send(cmd, now, out)
            else:
                waited = cmd.attempts * self.ack_timeout_s
                self._finish(cmd, out, now, error=BoardTimeout(
                    f"board at {self.port} did not answer {cmd.name} "
                    f"({cmd.attempts} tries, {waited:.1f} s)"))

    # -------------------------------------------------------- resets and links

    def _on_boot(self, boot: Boot, now: float, out: Output) -> None:
        self.tracker.on_boot()
        reason = BOOT_REASON_NAMES.get(boot.reason, f"reason {boot.reason}")
        out.items.append(BoardBooted(port=self.port, reason=reason))
        if not (self.want_stream and self.connected):
            return
        again = next((c for c in self.pending if c.internal and c.ftype == FrameType.START), None)
        if again is not None:  # reset again before the re-START was answered: one is enough
            again.attempts = 0
            self._send(again, now, out)
            return
        self._submit(Command(FrameType.START, Start(self.rate_hz).encode(), _acks(FrameType.START),
                             internal=True, then=self._after_boot_start), now, out)

    def _after_boot_start(self, cmd: Command, now: float, out: Output) -> None:
        if cmd.error is not None:
            self._lose(f"START after a board reset failed: {cmd.error}", out)

    def port_lost(self, why: str) -> Output:
        """The port's owner lost the port (read error, EOF, the node vanished)."""
        out = Output()
        self._lose(why, out, close=False)
        return out

    def _lose(self, why: str, out: Output, close: bool = True) -> None:
        self.parser.reset()
        self.tracker.restart_sequence()
        self.pending = [c for c in self.pending if not c.internal]
        was = self.connected
        self.connected = False
        if close:
            out.close = why
        if was:
            self.stats.disconnects += 1
            out.items.append(Disconnected(port=self.port, reason=why))

    def port_opened(self, now: float) -> Output:
        """The port is open again: check the board (IDENT), then START if streaming."""
        out = Output()
        self.last_byte_t = self.last_frame_t = self._reopened_t = now
        self._reident(now, out)
        return out

    def _reident(self, now: float, out: Output) -> None:
        self._submit(Command(FrameType.IDENT, Ident().encode(), _is_info, internal=True,
                             then=self._after_ident), now, out)

    def _after_ident(self, cmd: Command, now: float, out: Output) -> None:
        if cmd.error is not None:
            if self.last_frame_t > self._reopened_t:
                # Frames are arriving: the port is good and the board alive
                # (answers held up by a stall); closing would throw bytes away.
                self._reident(now, out)
            else:
                self._lose("no answer to IDENT after reopening", out)
            return
        try:
            info = cmd.answer(Info)
            self.check_info(info)
        except BoardProtocolError as err:
            self._lose(str(err), out)
            return
        if self.info is not None and info.serial != self.info.serial:
            # another board (or another program) at the path: never read it as this one
            why = (f"a different board answered at {self.port}: serial {info.serial!r}, "
                   f"expected {self.info.serial!r}; not reading it")
            out.items.append(WrongBoard(port=self.port, serial=info.serial, expected=self.info.serial))
            self._lose(why, out)
            return
        self.info = info
        if self.want_stream:
            self._submit(Command(FrameType.START, Start(self.rate_hz).encode(),
                                 _acks(FrameType.START), internal=True,
                                 then=self._after_restart), now, out)
        else:
            self._reconnected(now, out)

    def _after_restart(self, cmd: Command, now: float, out: Output) -> None:
        if cmd.error is not None:
            self._lose(f"START after reconnecting failed: {cmd.error}", out)
        else:
            self._reconnected(now, out)

    def _reconnected(self, now: float, out: Output) -> None:
        self.connected = True
        self.stats.reconnects += 1
        self.last_frame_t = now
        out.items.append(Reconnected(port=self.port, serial=self.info.serial if self.info else None))
