"""The simulated board's behaviour on the wire, run by one thread.

The thread reads the host's commands from the pty master, latches SAMPLE
frames on schedule, and writes frames out paced to what the configured baud
rate carries (``baud / 10`` bytes a second; a pty itself ignores the baud
rate).  Frames wait in a transmit buffer of :data:`TX_BUFFER_BYTES`; a
streamed sample that does not fit is dropped by the board itself and the next
one carries the OVERRUN flag, as the spec says.  The pty applies back-pressure
like USB-CDC: a host that stops reading fills the buffer and the board
overruns.

Everything that changes the board's state runs on this thread (other threads
hand work to it with :meth:`BoardEngine._in_board`), so a fault injected
"now" hits exactly the next frames.
"""

from __future__ import annotations

import os
import select
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from calibrate.errors import ArmcalError
from calibrate.kinematics import float3
from daq.enc3.codec import (
    FLAG_OVERRUN,
    FLAG_STREAMED,
    Ack,
    AckStatus,
    Boot,
    BootReason,
    Frame,
    FrameParser,
    FrameType,
    Ident,
    Info,
    RawFrame,
    Read,
    Sample,
    Start,
    Stop,
    encode_word,
)
from firmware_sim import corrupt
from firmware_sim.arm import SimulatedArm
from firmware_sim.faults import ENCODER_FLAGS, Fault
from firmware_sim.wire import PtyLink

TX_BUFFER_BYTES = 512
SAMPLE_FRAME_BYTES = 18
LOOKAHEAD_S = 0.004   # samples are latched up to this much early, to batch wake-ups
WRITE_AHEAD_S = 0.008  # frames are written up to this much before their last bit leaves the wire
MIN_SLEEP_S = 0.002
RESYNC_S = 0.25       # a board thread delayed longer than this re-bases its schedule
COMMAND_TIMEOUT_S = 0.05  # inter-byte timeout: a partial command older than this is dropped
PTY_WINDOW_BYTES = 4000   # most unread bytes let into the pty (what FIONREAD can see), see _flush
THROTTLE_POLL_S = 0.005
_CALL_TIMEOUT_S = 10.0
_COMMANDS = (FrameType.IDENT, FrameType.START, FrameType.STOP, FrameType.READ)
_SAMPLE_FAULTS = (
    Fault.RESET, Fault.OVERRUN, Fault.ENCODER_STATUS, Fault.BIT_FLIP, Fault.DROP_BYTES, Fault.GARBAGE,
)


@dataclass(slots=True)
class SentSample:
    """One SAMPLE the board put on the wire.

    ``intact`` is False when a fault corrupted it (``fault`` says which) or
    when it was still unread in the pty when the board was unplugged
    (``fault == "unplug"``).
    """

    seq: int
    words: tuple[int, int, int]
    intact: bool
    t_us: int
    flags: int = 0
    fault: str | None = None
    monotonic_s: float = 0.0


@dataclass
class _Out:
    data: bytes
    due: float
    sample: SentSample | None


class BoardEngine:
    """The board's state machine and its thread; :class:`SimulatedBoard` is the API.

    The subclass sets the configuration attributes annotated below, then
    calls :meth:`_init_engine`.
    """

    info: Info
    max_rate_hz: int
    seed: int
    _arm: SimulatedArm
    _byte_s: float
    _clock_start_us: int
    _first_seq: int
    last_error: str | None = None

    def _init_engine(self, sent_limit: int | None) -> None:
        self._rng = np.random.default_rng([self.seed, 0x5EED])
        self._answer_rng = np.random.default_rng([self.seed, 0xACC])
        self._latch_index = 0
        self._answer_index = 0
        self._motion: Callable[[float], tuple[float, float, float]] | None = None
        self._lock = threading.RLock()
        self._calls: deque[Callable[[float], None]] = deque()
        self._wake_r, self._wake_w = -1, -1
        self._thread: threading.Thread | None = None
        self._stopping = False
        self._pty: PtyLink | None = None
        self._scanner = FrameParser(lenient=True)  # the host's commands
        self._last_rx = 0.0
        self._sent: deque[SentSample] = deque(maxlen=sent_limit)
        self._sent_total = 0
        self._recent: deque[tuple[int, SentSample]] = deque(maxlen=8192)
        self._bytes_written = 0
        self._stats: dict[str, int] = {}
        self._reset_faults()
        self._power_on_state(time.monotonic(), seq=self._first_seq)

    # ------------------------------------------------------------------ state

    def _reset_faults(self) -> None:
        self._pending: dict[Fault, int] = dict.fromkeys((Fault.BIT_FLIP, Fault.DROP_BYTES, Fault.GARBAGE, Fault.LOSE_ACK), 0)
        self._status_faults: list[list[Any]] = []  # [joint, flag, remaining]
        self._skip = 0
        self._jitter = 0
        self._rates: dict[Fault, float] = {}
        self._stall_until: float | None = None
        self._unplug_until: float | None = None
        self._throttled = False

    def _power_on_state(self, now: float, seq: int = 0) -> None:
        self._seq = seq
        self._boot_mono = now
        self._streaming = False
        self._rate_hz = 0
        self._period_s = 0.0
        self._next_latch = 0.0
        self._overrun_flag = False
        self._txq: deque[_Out] = deque()
        self._queued_bytes = 0
        self._blocked = False
        self._wire_free = now
        self._scanner.reset()

    def _count(self, key: str, n: int = 1) -> None:
        self._stats[key] = self._stats.get(key, 0) + n

    def _wake(self) -> None:
        try:
            os.write(self._wake_w, b"\0")
        except (BlockingIOError, OSError):
            pass

    # ------------------------------------------------------- board behaviour

    def _arm_fault(self, kind: Fault, p: dict[str, Any], now: float) -> None:
        """Arm an injected fault (parameters checked by :func:`fault_params`)."""
        self._count(kind.value)
        if kind in self._pending:
            self._pending[kind] += p["count"]
        elif kind is Fault.OVERRUN:
            self._skip += p["count"]
        elif kind is Fault.ENCODER_STATUS:
            self._status_faults.append([p["joint"], p["flag"], p["count"]])
        elif kind is Fault.JITTER:
            self._jitter = p["counts"]
        elif kind is Fault.RESET:
            self._reset(p["reason"], now)
        elif kind is Fault.UNPLUG:
            self._unplug(p["seconds"], now)
        elif kind is Fault.STALL:
            self._stall(p["seconds"], now)

    def _reset(self, reason: BootReason, now: float) -> None:
        self._power_on_state(now)
        self._answer(Boot(reason).encode(), now, losable=False)

    def _stall(self, seconds: float, now: float) -> None:
        self._stall_until = now + seconds

    def _unplug(self, seconds: float, now: float) -> None:
        if self._pty is None or not self._pty.plugged:
            return
        time.sleep(0.005)  # let the pty move what was just written to where FIONREAD counts it
        unread = self._pty.unplug()
        threshold = self._bytes_written - unread
        for end, sample in reversed(self._recent):
            if end <= threshold:
                break
            if sample.intact:
                sample.intact = False
                sample.fault = "unplug"
                self._count("lost_in_unplug")
        self._power_on_state(now)
        self._stall_until = None
        self._unplug_until = now + seconds

    def _replug(self, now: float) -> None:
        assert self._pty is not None
        try:
            self._pty.plug()
        except ArmcalError as err:  # e.g. the link's directory vanished: try again soon
            self._count("replug_failures")
            self.last_error = str(err)
            self._unplug_until = now + 1.0
            return
        self._unplug_until = None
        self._count("replugs")
        self._reset(BootReason.POWER_ON, now)

    def _t_us(self, t: float) -> int:
        return (self._clock_start_us + round((t - self._boot_mono) * 1e6)) & 0xFFFFFFFF

    # Randomness.  Whether each per-frame fault hits a frame is decided by one
    # fixed-size draw per latched sample (from ``_rng``) or per answer (from
    # ``_answer_rng``), whatever then happens to the frame; the details (which
    # bit, which byte, the garbage, the joint) come from a generator keyed by
    # the frame's index.  So a run's faults depend only on the seed and the
    # sequence of latches and answers, not on when the host reads or sends.

    def _draws(self, rng: np.random.Generator, faults: tuple[Fault, ...]) -> dict[Fault, bool]:
        active = [f for f in faults if self._rates.get(f)]
        if not active:
            return {}
        u = rng.random(len(active))
        return {f: bool(x < self._rates[f]) for f, x in zip(active, u)}

    def _detail_rng(self, stream: int, index: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, stream, index])

    def _consume(self, fault: Fault, hit: dict[Fault, bool]) -> bool:
        """Whether ``fault`` applies to this frame: a pending one first, else its random draw."""
        if self._pending[fault] > 0:
            self._pending[fault] -= 1
            return True
        if hit.get(fault):
            self._count(f"{fault.value}_random")
            return True
        return False

    def _words(
        self, offsets: np.ndarray | None, status_hit: bool, detail: np.random.Generator | None
    ) -> tuple[int, int, int]:
        counts = list(self._arm.pose.counts)
        if offsets is not None:
            counts = [(c + int(o)) % 1024 for c, o in zip(counts, offsets)]
        flags: list[set[str]] = [set(), set(), set()]
        for entry in self._status_faults:
            flags[entry[0]].add(entry[1])
            entry[2] -= 1
        self._status_faults = [e for e in self._status_faults if e[2] > 0]
        if status_hit and detail is not None:
            self._count("encoder_status_random")
            flags[int(detail.integers(0, 3))].add(ENCODER_FLAGS[int(detail.integers(0, len(ENCODER_FLAGS)))])
        words = []
        for c, f in zip(counts, flags):
            out_of_range = "magnet_range" in f
            words.append(encode_word(
                c % 1024,
                ocf="ocf" not in f,
                cof="cof" in f,
                lin="lin" in f,
                mag_inc=out_of_range or "mag_inc" in f,
                mag_dec=out_of_range or "mag_dec" in f,
                parity_error="parity" in f,
            ))
        return (words[0], words[1], words[2])

    def _latch(self, t: float, streamed: bool) -> None:
        """Latch the encoders at time ``t`` and queue the SAMPLE."""
        if self._motion is not None:  # the arm where it is at t, however late this thread runs
            self._arm.set_joint_angles_deg(float3(self._motion(t)))
        index = self._latch_index
        self._latch_index += 1
        hit = self._draws(self._rng, _SAMPLE_FAULTS)
        offsets = self._rng.integers(-self._jitter, self._jitter + 1, 3) if self._jitter else None
        if streamed and hit.get(Fault.RESET):
            self._count("reset_random")
            self._reset(BootReason.WATCHDOG, t)
            return
        if streamed and hit.get(Fault.OVERRUN):
            self._count("overrun_random")
            self._skip += 1
        if streamed and self._queued_bytes + SAMPLE_FRAME_BYTES > TX_BUFFER_BYTES:
            self._seq = (self._seq + 1) & 0xFFFF
            self._overrun_flag = True
            self._count("internal_drops")
            return
        if self._skip:
            self._seq = (self._seq + self._skip) & 0xFFFF
            self._count("skipped_samples", self._skip)
            self._skip = 0
            self._overrun_flag = True
        status_hit = bool(hit.get(Fault.ENCODER_STATUS))
        flip = self._consume(Fault.BIT_FLIP, hit)
        drop = not flip and self._consume(Fault.DROP_BYTES, hit)
        garbage = self._consume(Fault.GARBAGE, hit)
        detail = self._detail_rng(1, index) if (status_hit or flip or drop or garbage) else None
        flags = (FLAG_STREAMED if streamed else 0) | (FLAG_OVERRUN if self._overrun_flag else 0)
        self._overrun_flag = False
        words = self._words(offsets, status_hit, detail)
        t_us = self._t_us(t)
        sample = Sample(self._seq, t_us, flags, words)
        self._seq = (self._seq + 1) & 0xFFFF
        frame = sample.encode()
        meta = SentSample(sample.seq, words, True, t_us, flags)
        if detail is None:  # no fault drawn
            pass
        elif flip:
            frame, meta.intact, meta.fault = corrupt.flip_bit(frame, detail), False, "bit_flip"
        elif drop:
            frame, meta.intact, meta.fault = corrupt.drop_byte(frame, detail), False, "drop_bytes"
        self._enqueue(frame, t, meta, detail if garbage else None)

    def _enqueue(
        self, frame: bytes, t: float, sample: SentSample | None = None,
        garbage_rng: np.random.Generator | None = None,
    ) -> None:
        if garbage_rng is not None:
            frame = corrupt.garbage_before(frame, garbage_rng) + frame
        due = max(t, self._wire_free) + len(frame) * self._byte_s
        self._wire_free = due
        self._txq.append(_Out(frame, due, sample))
        self._queued_bytes += len(frame)

    def _answer(self, frame: bytes, now: float, losable: bool = True) -> None:
        """Queue an ACK, INFO or BOOT; a LOSE_ACK fault swallows an ACK or INFO."""
        index = self._answer_index
        self._answer_index += 1
        hit = self._draws(self._answer_rng, (Fault.LOSE_ACK, Fault.GARBAGE))
        if losable and self._consume(Fault.LOSE_ACK, hit):
            self._count("answers_lost")
            return
        garbage = self._consume(Fault.GARBAGE, hit)
        self._enqueue(frame, now, None, self._detail_rng(2, index) if garbage else None)

    def _command(self, frame: Frame | RawFrame, now: float) -> None:
        self._count("commands")
        if isinstance(frame, RawFrame):
            if frame.ftype in _COMMANDS:  # a command with a payload length it does not have
                self._answer(Ack(frame.ftype, AckStatus.BAD_ARGUMENT).encode(), now)
            else:
                self._count("unknown_commands")
                self._answer(Ack(frame.ftype, AckStatus.UNKNOWN_COMMAND).encode(), now)
            return
        if isinstance(frame, Ident):
            self._answer(self.info.encode(), now)
        elif isinstance(frame, Start):
            if not 1 <= frame.rate_hz <= self.max_rate_hz:
                self._answer(Ack(FrameType.START, AckStatus.BAD_ARGUMENT).encode(), now)
                return
            self._answer(Ack(FrameType.START, AckStatus.OK).encode(), now)
            if not self._streaming:
                self._next_latch = now
            self._streaming, self._rate_hz, self._period_s = True, frame.rate_hz, 1.0 / frame.rate_hz
        elif isinstance(frame, Stop):
            self._streaming = False
            self._answer(Ack(FrameType.STOP, AckStatus.OK).encode(), now)
        elif isinstance(frame, Read):
            self._latch(now, streamed=False)
        else:  # a board-to-host frame sent to the board: not a command it knows
            self._count("unknown_commands")
            ftype = frame.encode()[1]
            self._answer(Ack(ftype, AckStatus.UNKNOWN_COMMAND).encode(), now)

    # ------------------------------------------------------------ the thread

    def _run(self) -> None:
        while not self._stopping:
            try:
                self._step()
            except Exception as err:  # noqa: BLE001 - the board stays alive; stats report the error
                self._count("errors")
                self.last_error = f"{type(err).__name__}: {err}"
                time.sleep(0.05)

    def _step(self) -> None:
        """One turn of the board: due work, then wait for a command, a wake-up or a timer."""
        with self._lock:
            now = time.monotonic()
            while self._calls:
                self._calls.popleft()(now)
            self._tick(now)
            timeout = self._timeout(now)
            master = self._pty.master if self._pty is not None else None
            rfds = [self._wake_r]
            wfds: list[int] = []
            if master is not None and self._stall_until is None:
                rfds.append(master)
                if self._blocked:
                    wfds.append(master)
        readable, writable, _ = select.select(rfds, wfds, [], timeout)
        if self._wake_r in readable:
            try:
                os.read(self._wake_r, 512)
            except BlockingIOError:
                pass
        with self._lock:
            if writable:
                self._blocked = False
            if master is not None and master in readable and self._pty is not None and self._pty.master == master:
                try:
                    data = os.read(master, 4096)
                except BlockingIOError:
                    data = b""
                now = time.monotonic()
                self._last_rx = now
                for frame in self._scanner.feed(data):
                    self._command(frame, now)
            now = time.monotonic()
            if self._scanner.pending and now - self._last_rx >= COMMAND_TIMEOUT_S:
                for frame in self._scanner.flush():  # the host went quiet mid-frame
                    self._command(frame, now)

    def _tick(self, now: float) -> None:
        if self._unplug_until is not None:
            if now < self._unplug_until:
                return
            self._replug(now)
        if self._stall_until is not None:
            if now < self._stall_until:
                return
            self._stall_until = None
            self._wire_free = max(self._wire_free, now)
            if self._streaming:
                self._next_latch = now
        if self._streaming:
            if self._next_latch < now - RESYNC_S:
                self._count("schedule_resyncs")
                self._next_latch = now
            horizon = now + LOOKAHEAD_S
            while self._streaming and self._next_latch <= horizon:
                t = self._next_latch
                self._next_latch += self._period_s
                if self._queued_bytes + SAMPLE_FRAME_BYTES > TX_BUFFER_BYTES:
                    # catching up after this thread was held up: what was due has
                    # gone out on the wire by now; only a host that does not read
                    # (pty full) leaves it queued and makes the board overrun
                    self._flush(now)
                self._latch(t, streamed=True)
        self._flush(now)

    def _flush(self, now: float) -> None:
        """Write the frames that are due.

        At most :data:`PTY_WINDOW_BYTES` unread bytes are let into the pty:
        beyond the line discipline's buffer the kernel holds bytes where
        FIONREAD cannot count them, and the ground truth at an unplug (which
        unread frames die with the pty) must be exact.  A host that does not
        read therefore back-pressures the board, as USB-CDC does.
        """
        pty = self._pty
        self._throttled = False
        if pty is None or pty.master is None or self._blocked or not self._txq:
            return
        horizon = now + WRITE_AHEAD_S
        room = None
        while self._txq and self._txq[0].due <= horizon:
            if room is None:
                room = PTY_WINDOW_BYTES - pty.unread_bytes()
            if room <= 0:
                self._throttled = True
                return
            item = self._txq[0]
            chunk = item.data[:room]
            try:
                n = os.write(pty.master, chunk)
            except (BlockingIOError, OSError):
                self._blocked = True
                return
            room -= n
            self._bytes_written += n
            self._queued_bytes -= n
            self._count("bytes_sent", n)
            if n < len(item.data):
                item.data = item.data[n:]
                if n < len(chunk):
                    self._blocked = True
                    return
                continue
            self._txq.popleft()
            self._count("frames_sent")
            if item.sample is not None:
                item.sample.monotonic_s = now
                self._sent.append(item.sample)
                self._sent_total += 1
                self._recent.append((self._bytes_written, item.sample))

    def _timeout(self, now: float) -> float | None:
        times: list[float] = []
        if self._unplug_until is not None:
            times.append(self._unplug_until)
        elif self._stall_until is not None:
            times.append(self._stall_until)
        else:
            if self._streaming:
                times.append(self._next_latch - LOOKAHEAD_S)
            if self._txq and not self._blocked:
                times.append(self._txq[0].due - WRITE_AHEAD_S)
            if self._blocked:
                times.append(now + 0.05)
            if self._throttled:
                times.append(now + THROTTLE_POLL_S)
            if self._scanner.pending:
                times.append(self._last_rx + COMMAND_TIMEOUT_S)
        if self._calls:
            return 0.0
        if not times:
            return None
        wait = min(times) - now
        if wait <= 0:
            return 0.0
        return max(wait, MIN_SLEEP_S)

