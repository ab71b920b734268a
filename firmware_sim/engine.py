"""The simulated board's behaviour on the wire: a state machine fed bytes and a clock.

Sans-I/O, like :mod:`daq.board.session` on the host's side: nothing here
reads a clock, sleeps, locks or touches a descriptor.  The owner of the link
(the pty thread of :class:`firmware_sim.board.SimulatedBoard`, or the fake
clock of :class:`firmware_sim.virtual.VirtualBoard`) drives it::

    feed(data, now)        bytes the host wrote: commands, answered at the next tick
    tick(now, room)        time passed: latch the samples due, and return the bytes
                           due on the wire by now (at most ``room``: what the
                           host's side can take), which the owner then writes
    next_deadline(now)     when the board next has something to do (None: nothing
                           until it is fed or called)
    listening              False while stalled or unplugged: leave the host's bytes unread
    unplug_requested       an UNPLUG fault asks the owner to unplug the link, then
                           call unplugged(unread, now); replug_due(now) says when to
                           plug a new one in, then replugged(now) or replug_failed(...)

Samples are latched on schedule and paced to what the configured baud rate
carries (``baud / 10`` bytes a second; a pty itself ignores the baud rate).
Frames wait in a transmit buffer of :data:`TX_BUFFER_BYTES`; a streamed
sample that does not fit is dropped by the board itself and the next one
carries the OVERRUN flag, as the spec says.  A host that stops reading leaves
no room on its side, so the buffer fills and the board overruns (USB-CDC
back-pressure).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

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
from firmware_sim.encoders import N_DRAWS, read_encoders
from firmware_sim.faults import ENCODER_FLAGS, Fault, FaultParams

TX_BUFFER_BYTES = 512
SAMPLE_FRAME_BYTES = 18
LOOKAHEAD_S = 0.004   # samples are latched up to this much early, to batch wake-ups
WRITE_AHEAD_S = 0.008  # frames are written up to this much before their last bit leaves the wire
RESYNC_S = 0.25       # a board delayed longer than this re-bases its schedule
COMMAND_TIMEOUT_S = 0.05  # inter-byte timeout: a partial command older than this is dropped
THROTTLE_POLL_S = 0.005   # the host's side was full: look again this much later
_COMMANDS = (FrameType.IDENT, FrameType.START, FrameType.STOP, FrameType.READ)
_SAMPLE_FAULTS = (
    Fault.RESET, Fault.OVERRUN, Fault.ENCODER_STATUS, Fault.BIT_FLIP, Fault.DROP_BYTES, Fault.GARBAGE,
)


@dataclass(slots=True)
class SentSample:
    """One SAMPLE the board put on the wire.

    ``intact`` is False when a fault corrupted it (``fault`` says which) or
    when it was still unread in the pty when the board was unplugged
    (``fault == "unplug"``).  ``monotonic_s`` is when it went out, on the
    clock the board is driven by.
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
    """The board's whole behaviour: commands in, frames out, faults, on any clock.

    Parameters
    ----------
    info : Info
        What IDENT answers.
    arm : SimulatedArm
        The true arm behind the encoders (its pose is the board's counts).
    seed : int
        Seeds every random fault.
    baud : int
        The baud rate the board paces itself to (``baud / 10`` bytes/s).
    now : float
        The clock at power-on, seconds.
    first_seq, clock_start_us : int
        ``seq`` of the first sample and the board clock at power-on.
    sent_limit : int, optional
        Keep only the newest ``sent_limit`` entries of :attr:`sent`.
    """

    def __init__(self, info: Info, arm: SimulatedArm, seed: int, baud: int, now: float,
                 first_seq: int = 0, clock_start_us: int = 0, sent_limit: int | None = None) -> None:
        self.info = info
        self.max_rate_hz = info.max_rate_hz
        self.seed = int(seed)
        self.baud = int(baud)
        self.arm = arm
        self._byte_s = 10.0 / int(baud)
        self._clock_start_us = int(clock_start_us)
        self._first_seq = int(first_seq)
        self._rng = np.random.default_rng([self.seed, 0x5EED])
        self._answer_rng = np.random.default_rng([self.seed, 0xACC])
        self._latch_index = 0
        self._answer_index = 0
        self.motion: Callable[[float], tuple[float, float, float]] | None = None
        self._scanner = FrameParser(lenient=True)  # the host's commands
        self._last_rx = 0.0
        self.sent: deque[SentSample] = deque(maxlen=sent_limit)
        self.sent_total = 0
        self._recent: deque[tuple[int, SentSample]] = deque(maxlen=8192)
        self._bytes_written = 0
        self.stats: dict[str, int] = {}
        self.last_error: str | None = None
        self._plugged = True
        self.unplug_requested: float | None = None
        self.rates: dict[Fault, float] = {}
        self.jitter = 0
        self._reset_faults()
        self._power_on_state(now, seq=self._first_seq)

    # ------------------------------------------------------------------ state

    def _reset_faults(self) -> None:
        self._pending: dict[Fault, int] = dict.fromkeys((Fault.BIT_FLIP, Fault.DROP_BYTES, Fault.GARBAGE, Fault.LOSE_ACK), 0)
        self._status_faults: list[list[Any]] = []  # [joint, flag, remaining]
        self._skip = 0
        self._stall_until: float | None = None
        self._unplug_until: float | None = None
        self._throttled = False

    def _power_on_state(self, now: float, seq: int = 0) -> None:
        self.seq = seq
        self._boot_mono = now
        self.streaming = False
        self.rate_hz = 0
        self._period_s = 0.0
        self._next_latch = 0.0
        self._overrun_flag = False
        self._txq: deque[_Out] = deque()
        self._queued_bytes = 0
        self._wire_free = now
        self._scanner.reset()

    def power_on(self, now: float, boot: bool = False) -> None:
        """Start afresh at ``now`` (``first_seq``, clock at ``clock_start_us``); BOOT first if ``boot``."""
        self._power_on_state(now, seq=self._first_seq)
        if boot:
            self._enqueue(Boot(BootReason.POWER_ON).encode(), now)

    def count(self, key: str, n: int = 1) -> None:
        """Add ``n`` to the counter ``key`` of :attr:`stats`."""
        self.stats[key] = self.stats.get(key, 0) + n

    @property
    def stalled(self) -> bool:
        return self._stall_until is not None

    @property
    def listening(self) -> bool:
        """Whether the board reads the host's bytes now (not while stalled or unplugged)."""
        return self._stall_until is None and self._unplug_until is None

    # ------------------------------------------------------- board behaviour

    def arm_fault(self, kind: Fault, p: FaultParams, now: float) -> None:
        """Arm an injected fault (parameters checked by :func:`fault_params`)."""
        self.count(kind.value)
        if kind in self._pending:
            self._pending[kind] += p.count
        elif kind is Fault.OVERRUN:
            self._skip += p.count
        elif kind is Fault.ENCODER_STATUS:
            self._status_faults.append([p.joint, p.flag, p.count])
        elif kind is Fault.JITTER:
            self.jitter = p.counts
        elif kind is Fault.RESET:
            self._reset(p.reason, now)
        elif kind is Fault.UNPLUG:
            if self._plugged:  # the owner unplugs the link, then calls unplugged()
                self.unplug_requested = p.seconds
        elif kind is Fault.STALL:
            self._stall(p.seconds, now)

    def _reset(self, reason: BootReason, now: float) -> None:
        self._power_on_state(now)
        self._answer(Boot(reason).encode(), now, losable=False)

    def _stall(self, seconds: float, now: float) -> None:
        self._stall_until = now + seconds

    def unplugged(self, unread: int, now: float) -> None:
        """The link was unplugged with ``unread`` bytes still unread by the host: they die with it.

        Every intact SAMPLE among those last bytes is marked lost
        (``fault == "unplug"``); the board is then powered off until the
        requested time, when :attr:`replug_due` says to plug a new link in.
        """
        seconds, self.unplug_requested = self.unplug_requested or 0.0, None
        self.lost_unread(unread, "unplug")
        self._plugged = False
        self._power_on_state(now)
        self._stall_until = None
        self._unplug_until = now + seconds

    def lost_unread(self, unread: int, why: str) -> None:
        """The last ``unread`` bytes written never reach the host: mark their SAMPLEs lost (``fault = why``)."""
        threshold = self._bytes_written - max(0, int(unread))
        for end, sample in reversed(self._recent):
            if end <= threshold:
                break
            if sample.intact:
                sample.intact = False
                sample.fault = why
                self.count(f"lost_in_{why}")

    def replug_due(self, now: float) -> bool:
        """Whether the owner should plug a new link in now (then :meth:`replugged`)."""
        return self._unplug_until is not None and now >= self._unplug_until

    def replugged(self, now: float) -> None:
        """A new link is plugged in: the board powers on and says BOOT."""
        self._unplug_until = None
        self._plugged = True
        self.count("replugs")
        self._reset(BootReason.POWER_ON, now)

    def replug_failed(self, why: str, now: float) -> None:
        """The new link could not be plugged in (its directory vanished, ...): try again in a second."""
        self.count("replug_failures")
        self.last_error = why
        self._unplug_until = now + 1.0

    def _t_us(self, t: float) -> int:
        return (self._clock_start_us + round((t - self._boot_mono) * 1e6)) & 0xFFFFFFFF

    # Randomness.  Whether each per-frame fault hits a frame is decided by one
    # fixed-size draw per latched sample (from ``_rng``) or per answer (from
    # ``_answer_rng``), whatever then happens to the frame; the details (which
    # bit, which byte, the garbage, the joint) come from a generator keyed by
    # the frame's index.  So a run's faults depend only on the seed and the
    # sequence of latches and answers, not on when the host reads or sends.

    def _draws(self, rng: np.random.Generator, faults: tuple[Fault, ...]) -> dict[Fault, bool]:
        active = [f for f in faults if self.rates.get(f)]
        if not active:
            return {}
        u = rng.random(len(active))
        return {f: bool(x < self.rates[f]) for f, x in zip(active, u)}

    def _detail_rng(self, stream: int, index: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, stream, index])

    def _consume(self, fault: Fault, hit: dict[Fault, bool]) -> bool:
        """Whether ``fault`` applies to this frame: a pending one first, else its random draw."""
        if self._pending[fault] > 0:
            self._pending[fault] -= 1
            return True
        if hit.get(fault):
            self.count(f"{fault.value}_random")
            return True
        return False

    def _encoder_reads(self, index: int) -> tuple[list[int], list[set[str]]]:
        """Each encoder's count and status faults of its own (:mod:`firmware_sim.encoders`) at latch ``index``."""
        pose, encoders = self.arm.pose, self.arm.encoders
        if self.arm.encoders_perfect:
            return list(pose.counts), [set(), set(), set()]
        # drawn from a generator of their own, keyed by the latch: the faults' draws stay as they were
        draws = (self._detail_rng(3, index).random((3, N_DRAWS)).tolist()
                 if any(e.draws_per_sample for e in encoders) else None)
        return read_encoders(encoders, pose.counts, pose.positions_counts, draws)

    def _words(
        self, offsets: np.ndarray | None, status_hit: bool, detail: np.random.Generator | None, index: int = 0
    ) -> tuple[int, int, int]:
        counts, flags = self._encoder_reads(index)
        if offsets is not None:
            counts = [(c + int(o)) % 1024 for c, o in zip(counts, offsets)]
        for entry in self._status_faults:
            flags[entry[0]].add(entry[1])
            entry[2] -= 1
        self._status_faults = [e for e in self._status_faults if e[2] > 0]
        if status_hit and detail is not None:
            self.count("encoder_status_random")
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
        if self.motion is not None:  # the arm where it is at t, however late this thread runs
            self.arm.set_joint_angles_deg(float3(self.motion(t)))
        index = self._latch_index
        self._latch_index += 1
        hit = self._draws(self._rng, _SAMPLE_FAULTS)
        offsets = self._rng.integers(-self.jitter, self.jitter + 1, 3) if self.jitter else None
        if streamed and hit.get(Fault.RESET):
            self.count("reset_random")
            self._reset(BootReason.WATCHDOG, t)
            return
        if streamed and hit.get(Fault.OVERRUN):
            self.count("overrun_random")
            self._skip += 1
        if streamed and self._queued_bytes + SAMPLE_FRAME_BYTES > TX_BUFFER_BYTES:
            self.seq = (self.seq + 1) & 0xFFFF
            self._overrun_flag = True
            self.count("internal_drops")
            return
        if self._skip:
            self.seq = (self.seq + self._skip) & 0xFFFF
            self.count("skipped_samples", self._skip)
            self._skip = 0
            self._overrun_flag = True
        status_hit = bool(hit.get(Fault.ENCODER_STATUS))
        flip = self._consume(Fault.BIT_FLIP, hit)
        drop = not flip and self._consume(Fault.DROP_BYTES, hit)
        garbage = self._consume(Fault.GARBAGE, hit)
        detail = self._detail_rng(1, index) if (status_hit or flip or drop or garbage) else None
        flags = (FLAG_STREAMED if streamed else 0) | (FLAG_OVERRUN if self._overrun_flag else 0)
        self._overrun_flag = False
        words = self._words(offsets, status_hit, detail, index)
        t_us = self._t_us(t)
        sample = Sample(self.seq, t_us, flags, words)
        self.seq = (self.seq + 1) & 0xFFFF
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
            self.count("answers_lost")
            return
        garbage = self._consume(Fault.GARBAGE, hit)
        self._enqueue(frame, now, None, self._detail_rng(2, index) if garbage else None)

    def _command(self, frame: Frame | RawFrame, now: float) -> None:
        self.count("commands")
        if isinstance(frame, RawFrame):
            if frame.ftype in _COMMANDS:  # a command with a payload length it does not have
                self._answer(Ack(frame.ftype, AckStatus.BAD_ARGUMENT).encode(), now)
            else:
                self.count("unknown_commands")
                self._answer(Ack(frame.ftype, AckStatus.UNKNOWN_COMMAND).encode(), now)
            return
        if isinstance(frame, Ident):
            self._answer(self.info.encode(), now)
        elif isinstance(frame, Start):
            if not 1 <= frame.rate_hz <= self.max_rate_hz:
                self._answer(Ack(FrameType.START, AckStatus.BAD_ARGUMENT).encode(), now)
                return
            self._answer(Ack(FrameType.START, AckStatus.OK).encode(), now)
            if not self.streaming:
                self._next_latch = now
            self.streaming, self.rate_hz, self._period_s = True, frame.rate_hz, 1.0 / frame.rate_hz
        elif isinstance(frame, Stop):
            self.streaming = False
            self._answer(Ack(FrameType.STOP, AckStatus.OK).encode(), now)
        elif isinstance(frame, Read):
            self._latch(now, streamed=False)
        else:  # a board-to-host frame sent to the board: not a command it knows
            self.count("unknown_commands")
            ftype = frame.encode()[1]
            self._answer(Ack(ftype, AckStatus.UNKNOWN_COMMAND).encode(), now)

    # ----------------------------------------------------------- the owner's calls

    def feed(self, data: bytes, now: float) -> None:
        """Bytes the host wrote, received at ``now``: every complete command is carried out."""
        if data:
            self._last_rx = now
        for frame in self._scanner.feed(data):
            self._command(frame, now)

    def tick(self, now: float, room: int) -> bytes:
        """Time has passed: do what is due by ``now``; return the bytes to write (at most ``room``).

        The bytes returned count as on the wire from now: the owner writes
        them all, and what is still unread on the host's side at an unplug
        is said with :meth:`unplugged`.
        """
        out = bytearray()
        if self._scanner.pending and now - self._last_rx >= COMMAND_TIMEOUT_S:
            for frame in self._scanner.flush():  # the host went quiet mid-frame
                self._command(frame, now)
        if self._unplug_until is not None:
            return bytes(out)
        if self._stall_until is not None:
            if now < self._stall_until:
                return bytes(out)
            self._stall_until = None
            self._wire_free = max(self._wire_free, now)
            if self.streaming:
                self._next_latch = now
        room = max(0, int(room))
        if self.streaming:
            if self._next_latch < now - RESYNC_S:
                self.count("schedule_resyncs")
                self._next_latch = now
            horizon = now + LOOKAHEAD_S
            while self.streaming and self._next_latch <= horizon:
                t = self._next_latch
                self._next_latch += self._period_s
                if self._queued_bytes + SAMPLE_FRAME_BYTES > TX_BUFFER_BYTES:
                    # catching up after the board was held up: what was due has
                    # gone out on the wire by now; only a host that does not read
                    # (no room on its side) leaves it queued and makes the board overrun
                    room -= self._flush(now, room, out)
                self._latch(t, streamed=True)
        self._flush(now, room, out)
        return bytes(out)

    def _flush(self, now: float, room: int, out: bytearray) -> int:
        """Move the frames due by ``now`` (at most ``room`` bytes) to ``out``; return how many bytes."""
        self._throttled = False
        horizon = now + WRITE_AHEAD_S
        moved = 0
        while self._txq and self._txq[0].due <= horizon:
            if moved >= room:
                self._throttled = True
                break
            item = self._txq[0]
            chunk = item.data[: room - moved]
            out += chunk
            n = len(chunk)
            moved += n
            self._bytes_written += n
            self._queued_bytes -= n
            self.count("bytes_sent", n)
            if n < len(item.data):
                item.data = item.data[n:]
                continue
            self._txq.popleft()
            self.count("frames_sent")
            if item.sample is not None:
                item.sample.monotonic_s = now
                self.sent.append(item.sample)
                self.sent_total += 1
                self._recent.append((self._bytes_written, item.sample))
        return moved

    def next_deadline(self, now: float) -> float | None:
        """When :meth:`tick` next has something to do (``None``: not until fed or called)."""
        times: list[float] = []
        if self._unplug_until is not None:
            times.append(self._unplug_until)
        elif self._stall_until is not None:
            times.append(self._stall_until)
        else:
            if self.streaming:
                times.append(self._next_latch - LOOKAHEAD_S)
            if self._txq:
                times.append(now + THROTTLE_POLL_S if self._throttled else self._txq[0].due - WRITE_AHEAD_S)
        if self._scanner.pending:
            times.append(self._last_rx + COMMAND_TIMEOUT_S)
        return min(times) if times else None
