"""The simulated ENC3 board: the spec's protocol on a real pty, with faults on demand.

One thread runs the board: it reads the host's commands from the pty master,
latches SAMPLE frames on schedule, and writes frames out paced to what the
configured baud rate carries (``baud / 10`` bytes a second; a pty itself
ignores the baud rate).  Frames wait in a transmit buffer of
:data:`TX_BUFFER_BYTES`; a streamed sample that does not fit is dropped by
the board itself and the next one carries the OVERRUN flag, as the spec says.
The pty applies back-pressure like USB-CDC: a host that stops reading fills
the buffer and the board overruns.

Ground truth for tests: :attr:`SimulatedBoard.sent` lists every SAMPLE the
board put on the wire, in order, with whether it went out intact.
"""

from __future__ import annotations

import os
import select
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from calibrate.errors import InputError, TransportError
from calibrate.station import StationConfig
from daq.protocol import (
    FLAG_OVERRUN,
    FLAG_STREAMED,
    PAYLOAD_LENGTH,
    Ack,
    AckStatus,
    Boot,
    BootReason,
    FrameType,
    Info,
    Sample,
    encode_word,
)
from firmware_sim import corrupt
from firmware_sim.arm import DEFAULT_POSE, SimulatedArm
from firmware_sim.faults import ENCODER_FLAGS, RATE_FAULTS, Fault, fault_from_name
from firmware_sim.wire import CommandScanner, PtyLink

__all__ = ["SimulatedBoard", "Fault", "SentSample", "TX_BUFFER_BYTES"]

TX_BUFFER_BYTES = 512
SAMPLE_FRAME_BYTES = 18
LOOKAHEAD_S = 0.004   # frames are latched and written up to this much early, to batch wake-ups
MIN_SLEEP_S = 0.002
RESYNC_S = 0.25       # a board thread delayed longer than this re-bases its schedule
COMMAND_TIMEOUT_S = 0.05  # inter-byte timeout: a partial command older than this is dropped
_CALL_TIMEOUT_S = 10.0


@dataclass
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


def _default_max_rate(baud: int) -> int:
    return max(1, min(0xFFFF, baud // 10 // SAMPLE_FRAME_BYTES))


class SimulatedBoard:
    """A simulated ENC3 board on a pseudo-terminal (see ``docs/simulator.md``).

    Parameters
    ----------
    station : StationConfig, optional
        Plate, joint limits and encoder mounting; default ``StationConfig()``.
    true_params : array_like, shape (15,), optional
        The simulated true arm; default
        ``perturbed_arm(station, numpy.random.default_rng(seed))``.
    seed : int
        Seeds the true arm (when not given) and every random fault.
    link : str or Path, optional
        The stable symlink to publish; default a fresh temporary path.
    baud : int
        The baud rate the board paces itself to (``baud / 10`` bytes/s).
    serial : str
        Serial number reported in INFO (ASCII, at most 8 characters).
    firmware : (int, int)
        Firmware version reported in INFO.
    max_rate_hz : int, optional
        Highest START rate accepted; default what the baud rate carries.
    control : str or Path, optional
        Unix socket path for the JSON-lines control server.
    boot : bool
        Send a BOOT (power-on) frame as soon as the board starts.
    first_seq : int
        ``seq`` of the first sample after start (to test the 65535 -> 0 wrap).
    clock_start_us : int
        The board clock's value at power-on (near 2**32 to test its wrap).
    pose : (str, float, str)
        Initial pose: hole, height (mm), elbow.
    """

    def __init__(
        self,
        station: StationConfig | None = None,
        true_params: np.ndarray | None = None,
        seed: int = 0,
        link: str | Path | None = None,
        baud: int = 115200,
        serial: str = "SIM00001",
        firmware: tuple[int, int] = (1, 4),
        max_rate_hz: int | None = None,
        control: str | Path | None = None,
        boot: bool = False,
        first_seq: int = 0,
        clock_start_us: int = 0,
        pose: tuple[str, float, str] = DEFAULT_POSE,
    ) -> None:
        from calibrate.simulate import perturbed_arm

        if int(baud) <= 0:
            raise InputError(f"baud rate must be positive, not {baud}")
        if not serial.isascii() or len(serial) > 8:
            raise InputError(f"serial {serial!r} must be at most 8 ASCII characters")
        self.station = station or StationConfig()
        self.seed = int(seed)
        self.baud = int(baud)
        self.max_rate_hz = int(max_rate_hz) if max_rate_hz is not None else _default_max_rate(self.baud)
        if not 1 <= self.max_rate_hz <= 0xFFFF:
            raise InputError(f"max_rate_hz must be 1..65535, not {max_rate_hz}")
        self.info = Info(1, int(firmware[0]), int(firmware[1]), 3, 10, serial, self.max_rate_hz)
        if true_params is None:
            true_params = perturbed_arm(self.station, np.random.default_rng(self.seed))
        self._arm = SimulatedArm(self.station, true_params)
        self._arm.set_pose(*pose)
        self._rng = np.random.default_rng([self.seed, 0x5EED])
        self._link_arg = Path(link) if link is not None else None
        self._tmpdir: str | None = None
        self._control_path = Path(control) if control is not None else None
        self._control = None
        self._boot_at_start = boot
        self._first_seq = int(first_seq) & 0xFFFF
        self._clock_start_us = int(clock_start_us) & 0xFFFFFFFF
        self._byte_s = 10.0 / self.baud

        self._lock = threading.RLock()
        self._calls: deque[Callable[[float], None]] = deque()
        self._wake_r, self._wake_w = -1, -1
        self._thread: threading.Thread | None = None
        self._stopping = False
        self._pty: PtyLink | None = None
        self._scanner = CommandScanner()
        self._last_rx = 0.0
        self._sent: list[SentSample] = []
        self._recent: deque[tuple[int, SentSample]] = deque(maxlen=8192)
        self._bytes_written = 0
        self._stats: dict[str, int] = {}
        self._reset_faults()
        self._power_on_state(time.monotonic(), seq=self._first_seq)

    # ------------------------------------------------------------------ state

    def _reset_faults(self) -> None:
        self._pending: dict[Fault, int] = {f: 0 for f in (Fault.BIT_FLIP, Fault.DROP_BYTES, Fault.GARBAGE, Fault.LOSE_ACK)}
        self._status_faults: list[list[Any]] = []  # [joint, flag, remaining]
        self._skip = 0
        self._jitter = 0
        self._rates: dict[Fault, float] = {}
        self._stall_until: float | None = None
        self._unplug_until: float | None = None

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

    # ------------------------------------------------------------- lifecycle

    def start(self) -> SimulatedBoard:
        """Open the pty, publish the link, start the board (and control server)."""
        if self._thread is not None:
            raise RuntimeError("board already started")
        if self._link_arg is None:
            self._tmpdir = tempfile.mkdtemp(prefix="armcal-sim-")
            self._link_arg = Path(self._tmpdir) / "ttyENC3"
        self._pty = PtyLink(self._link_arg)
        self._pty.plug()
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        now = time.monotonic()
        with self._lock:
            self._power_on_state(now, seq=self._first_seq)
            if self._boot_at_start:
                self._enqueue(Boot(BootReason.POWER_ON).encode(), now)
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name="sim-board", daemon=True)
        self._thread.start()
        if self._control_path is not None:
            from firmware_sim.control import ControlServer

            try:
                self._control = ControlServer(self, self._control_path)
                self._control.start()
            except BaseException:
                self.stop()
                raise
        return self

    def stop(self) -> None:
        """Stop the board: close the pty and control socket, remove the link (idempotent)."""
        if self._control is not None:
            self._control.stop()
            self._control = None
        thread, self._thread = self._thread, None
        if thread is not None:
            self._stopping = True
            self._wake()
            thread.join(timeout=_CALL_TIMEOUT_S)
        for fd in (self._wake_r, self._wake_w):
            if fd >= 0:
                os.close(fd)
        self._wake_r = self._wake_w = -1
        if self._pty is not None:
            self._pty.close()
        if self._tmpdir is not None:
            try:
                os.rmdir(self._tmpdir)
            except OSError:
                pass
            self._tmpdir = None

    def __enter__(self) -> SimulatedBoard:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------ properties

    @property
    def link(self) -> str:
        """The stable symlink path the host should open."""
        if self._link_arg is None:
            raise RuntimeError("board not started: the link is chosen at start()")
        return str(self._link_arg)

    @property
    def device(self) -> str | None:
        """The current ``/dev/pts/N`` (None while unplugged)."""
        with self._lock:
            return self._pty.device if self._pty is not None else None

    @property
    def control(self) -> str | None:
        """The control socket path, if a control server runs."""
        return str(self._control_path) if self._control_path is not None else None

    @property
    def plugged(self) -> bool:
        with self._lock:
            return self._pty is not None and self._pty.plugged

    @property
    def streaming(self) -> bool:
        with self._lock:
            return self._streaming

    @property
    def rate_hz(self) -> int:
        with self._lock:
            return self._rate_hz if self._streaming else 0

    @property
    def true_params(self) -> np.ndarray:
        return self._arm.true_params.copy()

    @property
    def angles_deg(self) -> tuple[float, float, float]:
        with self._lock:
            return self._arm.pose.angles_deg

    @property
    def counts(self) -> tuple[int, int, int]:
        """The encoder counts now (before jitter and status faults)."""
        with self._lock:
            return self._arm.pose.counts

    @property
    def true_tip_m(self) -> np.ndarray:
        """The true tip position now, frame 0, metres."""
        with self._lock:
            return np.array(self._arm.pose.tip_m)

    @property
    def sent(self) -> list[SentSample]:
        """Every SAMPLE put on the wire so far, in order (a copy)."""
        with self._lock:
            return [SentSample(**vars(s)) for s in self._sent]

    @property
    def stats(self) -> dict[str, int]:
        """Counters: faults injected (by kind) and what the board did."""
        with self._lock:
            return dict(self._stats)

    def status(self) -> dict[str, Any]:
        """A JSON-ready summary of the board's state."""
        with self._lock:
            pose = self._arm.pose
            return {
                "link": self.link if self._link_arg else None,
                "device": self._pty.device if self._pty else None,
                "plugged": bool(self._pty and self._pty.plugged),
                "stalled": self._stall_until is not None,
                "streaming": self._streaming,
                "rate_hz": self._rate_hz if self._streaming else 0,
                "max_rate_hz": self.max_rate_hz,
                "baud": self.baud,
                "next_seq": self._seq,
                "angles_deg": list(pose.angles_deg),
                "counts": list(pose.counts),
                "true_tip_m": list(pose.tip_m),
                "pose": {"hole": pose.hole, "height_mm": pose.height_mm, "elbow": pose.elbow},
                "jitter_counts": self._jitter,
                "rates": {f.value: r for f, r in self._rates.items()},
                "samples_sent": len(self._sent),
                "samples_intact": sum(1 for s in self._sent if s.intact),
                "stats": dict(self._stats),
            }

    # ------------------------------------------------------------------ pose

    def set_pose(self, hole: str, height_mm: float, elbow: str) -> np.ndarray:
        """Rest the true arm's tip in ``hole`` at ``height_mm``; returns the joint angles (deg).

        Raises
        ------
        InputError
            Unknown hole or height, or a pose the true arm cannot reach.
        """
        if elbow not in ("up", "down"):
            raise InputError(f"elbow must be 'up' or 'down', not {elbow!r}")
        with self._lock:
            return np.array(self._arm.set_pose(hole, height_mm, elbow).angles_deg)

    def set_joint_angles_deg(self, angles_deg: tuple[float, float, float]) -> np.ndarray:
        """Put the true arm's joints at ``angles_deg``; returns the wrapped angles (deg)."""
        try:
            with self._lock:
                return np.array(self._arm.set_joint_angles_deg(tuple(angles_deg)).angles_deg)
        except (ValueError, TypeError) as err:
            raise InputError(str(err)) from err

    # ---------------------------------------------------------------- faults

    def set_fault_rates(self, rates: dict[Fault | str, float], jitter_counts: int | None = None) -> None:
        """Draw per-frame faults at random with these probabilities, replacing any set before.

        Parameters
        ----------
        rates : dict
            Fault (or name) to probability per frame, for the faults in
            :data:`firmware_sim.faults.RATE_FAULTS`; an empty dict turns them off.
        jitter_counts : int, optional
            Also set the constant count jitter (+-counts); None leaves it.
        """
        parsed: dict[Fault, float] = {}
        for name, rate in rates.items():
            fault = fault_from_name(name)
            if fault not in RATE_FAULTS:
                raise InputError(f"fault {fault.value!r} cannot be drawn per frame")
            if not 0.0 <= float(rate) <= 1.0:
                raise InputError(f"rate of {fault.value} must be in [0, 1], not {rate}")
            parsed[fault] = float(rate)

        def apply(now: float) -> None:
            self._rates = {f: r for f, r in parsed.items() if r > 0}
            if jitter_counts is not None:
                self._jitter = int(jitter_counts)

        self._in_board(apply)

    def inject(self, fault: Fault | str, **params: Any) -> None:
        """Inject a fault; it takes effect from the next frame after this returns.

        Parameters by kind: ``count`` (BIT_FLIP, DROP_BYTES, GARBAGE, LOSE_ACK,
        OVERRUN, ENCODER_STATUS; default 1), ``joint`` (0..2) and ``flag``
        (one of :data:`firmware_sim.faults.ENCODER_FLAGS`) for ENCODER_STATUS,
        ``reason`` (BootReason) for RESET, ``seconds`` for UNPLUG and STALL,
        ``counts`` for JITTER.

        Raises
        ------
        InputError
            Unknown fault or a bad parameter.
        """
        kind = fault_from_name(fault)
        args = dict(params)

        def pop_num(key: str, default: float, lo: float, hi: float, whole: bool) -> float:
            value = args.pop(key, default)
            try:
                num = float(value)
            except (TypeError, ValueError) as err:
                raise InputError(f"{kind.value}: {key} must be a number, not {value!r}") from err
            if not lo <= num <= hi or (whole and num != int(num)):
                what = "a whole number" if whole else "a number"
                raise InputError(f"{kind.value}: {key} must be {what} in [{lo:g}, {hi:g}], not {value!r}")
            return int(num) if whole else num

        if kind in self._pending:
            n = pop_num("count", 1, 1, 1e6, True)
            job = lambda now: self._pending.__setitem__(kind, self._pending[kind] + n)  # noqa: E731
        elif kind is Fault.OVERRUN:
            n = pop_num("count", 1, 1, 65535, True)
            job = lambda now: setattr(self, "_skip", self._skip + n)  # noqa: E731
        elif kind is Fault.ENCODER_STATUS:
            joint = pop_num("joint", 0, 0, 2, True)
            n = pop_num("count", 1, 1, 1e6, True)
            flag = str(args.pop("flag", "ocf")).lower()
            if flag not in ENCODER_FLAGS:
                raise InputError(f"encoder_status: flag must be one of {', '.join(ENCODER_FLAGS)}, not {flag!r}")
            job = lambda now: self._status_faults.append([joint, flag, n])  # noqa: E731
        elif kind is Fault.JITTER:
            n = pop_num("counts", 1, 0, 512, True)
            job = lambda now: setattr(self, "_jitter", n)  # noqa: E731
        elif kind is Fault.RESET:
            value = args.pop("reason", BootReason.WATCHDOG)
            try:
                reason = BootReason[value.upper()] if isinstance(value, str) else BootReason(int(value))
            except (KeyError, ValueError) as err:
                names = ", ".join(r.name.lower() for r in BootReason)
                raise InputError(f"reset: reason must be one of {names} (or 0..2), not {value!r}") from err
            self._require_running(kind)
            job = lambda now: self._reset(reason, now)  # noqa: E731
        elif kind in (Fault.UNPLUG, Fault.STALL):
            seconds = pop_num("seconds", 2.0 if kind is Fault.UNPLUG else 3.0, 0.0, 3600.0, False)
            self._require_running(kind)
            job = (lambda now: self._unplug(seconds, now)) if kind is Fault.UNPLUG else (
                lambda now: self._stall(seconds, now))
        else:  # pragma: no cover - every Fault is handled above
            raise InputError(f"fault {kind.value} cannot be injected")
        if args:
            raise InputError(f"{kind.value}: unknown parameter(s) {', '.join(sorted(args))}")

        def counted(now: float) -> None:
            self._count(kind.value)
            job(now)

        self._in_board(counted)

    def _require_running(self, kind: Fault) -> None:
        if self._thread is None:
            raise InputError(f"{kind.value}: the board is not running")

    def _in_board(self, fn: Callable[[float], None]) -> None:
        """Run ``fn(now)`` on the board thread (or here when it is not running) and wait."""
        thread = self._thread
        if thread is None or not thread.is_alive() or threading.current_thread() is thread:
            with self._lock:
                fn(time.monotonic())
            return
        done = threading.Event()
        box: dict[str, BaseException] = {}

        def job(now: float) -> None:
            try:
                fn(now)
            except BaseException as err:  # handed back to the caller below
                box["err"] = err
            finally:
                done.set()

        with self._lock:
            self._calls.append(job)
        self._wake()
        if not done.wait(_CALL_TIMEOUT_S):
            raise TransportError("the simulated board did not respond")
        if "err" in box:
            raise box["err"]

    def _wake(self) -> None:
        try:
            os.write(self._wake_w, b"\0")
        except (BlockingIOError, OSError):
            pass

    # ------------------------------------------------------- board behaviour

    def _reset(self, reason: BootReason, now: float) -> None:
        self._power_on_state(now)
        self._enqueue(Boot(reason).encode(), now)

    def _stall(self, seconds: float, now: float) -> None:
        self._stall_until = now + seconds

    def _unplug(self, seconds: float, now: float) -> None:
        if self._pty is None or not self._pty.plugged:
            return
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
        self._unplug_until = now + seconds

    def _replug(self, now: float) -> None:
        self._unplug_until = None
        assert self._pty is not None
        self._pty.plug()
        self._count("replugs")
        self._reset(BootReason.POWER_ON, now)

    def _t_us(self, t: float) -> int:
        return (self._clock_start_us + int(round((t - self._boot_mono) * 1e6))) & 0xFFFFFFFF

    def _draw(self, fault: Fault) -> bool:
        rate = self._rates.get(fault)
        return bool(rate) and self._rng.random() < rate

    def _words(self) -> tuple[int, int, int]:
        counts = list(self._arm.pose.counts)
        if self._jitter:
            offsets = self._rng.integers(-self._jitter, self._jitter + 1, 3)
            counts = [(c + int(o)) % 1024 for c, o in zip(counts, offsets)]
        flags: list[set[str]] = [set(), set(), set()]
        for entry in self._status_faults:
            flags[entry[0]].add(entry[1])
            entry[2] -= 1
        self._status_faults = [e for e in self._status_faults if e[2] > 0]
        if self._draw(Fault.ENCODER_STATUS):
            self._count("encoder_status_random")
            flags[int(self._rng.integers(0, 3))].add(ENCODER_FLAGS[int(self._rng.integers(0, len(ENCODER_FLAGS)))])
        words = []
        for c, f in zip(counts, flags):
            rng_bad = "magnet_range" in f
            words.append(encode_word(
                c % 1024,
                ocf="ocf" not in f,
                cof="cof" in f,
                lin="lin" in f,
                mag_inc=rng_bad or "mag_inc" in f,
                mag_dec=rng_bad or "mag_dec" in f,
                parity_error="parity" in f,
            ))
        return (words[0], words[1], words[2])

    def _latch(self, t: float, streamed: bool) -> None:
        """Latch the encoders at time ``t`` and queue the SAMPLE."""
        if streamed and self._draw(Fault.RESET):
            self._count("reset_random")
            self._reset(BootReason.WATCHDOG, t)
            return
        if streamed and self._draw(Fault.OVERRUN):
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
        flags = (FLAG_STREAMED if streamed else 0) | (FLAG_OVERRUN if self._overrun_flag else 0)
        self._overrun_flag = False
        words = self._words()
        t_us = self._t_us(t)
        sample = Sample(self._seq, t_us, flags, words)
        self._seq = (self._seq + 1) & 0xFFFF
        frame = sample.encode()
        meta = SentSample(sample.seq, words, True, t_us, flags)
        if self._take(Fault.BIT_FLIP):
            frame, meta.intact, meta.fault = corrupt.flip_bit(frame, self._rng), False, "bit_flip"
        elif self._take(Fault.DROP_BYTES):
            frame, meta.intact, meta.fault = corrupt.drop_byte(frame, self._rng), False, "drop_bytes"
        self._enqueue(frame, t, meta)

    def _take(self, fault: Fault) -> bool:
        """Consume one pending ``fault`` (or draw it at its random rate)."""
        if self._pending[fault] > 0:
            self._pending[fault] -= 1
            return True
        if self._draw(fault):
            self._count(f"{fault.value}_random")
            return True
        return False

    def _enqueue(self, frame: bytes, t: float, sample: SentSample | None = None) -> None:
        if self._take(Fault.GARBAGE):
            frame = corrupt.garbage_before(frame, self._rng) + frame
        due = max(t, self._wire_free) + len(frame) * self._byte_s
        self._wire_free = due
        self._txq.append(_Out(frame, due, sample))
        self._queued_bytes += len(frame)

    def _answer(self, frame: bytes, now: float) -> None:
        """Queue an ACK or INFO, unless a LOSE_ACK fault swallows it."""
        if self._take(Fault.LOSE_ACK):
            self._count("answers_lost")
            return
        self._enqueue(frame, now)

    def _command(self, ftype: int, payload: bytes, now: float) -> None:
        self._count("commands")
        expected = PAYLOAD_LENGTH.get(ftype)
        if ftype not in (FrameType.IDENT, FrameType.START, FrameType.STOP, FrameType.READ):
            self._count("unknown_commands")
            self._answer(Ack(ftype, AckStatus.UNKNOWN_COMMAND).encode(), now)
            return
        if len(payload) != expected:
            self._answer(Ack(ftype, AckStatus.BAD_ARGUMENT).encode(), now)
            return
        if ftype == FrameType.IDENT:
            self._answer(self.info.encode(), now)
        elif ftype == FrameType.START:
            rate = payload[0] | (payload[1] << 8)
            if not 1 <= rate <= self.max_rate_hz:
                self._answer(Ack(ftype, AckStatus.BAD_ARGUMENT).encode(), now)
                return
            self._answer(Ack(ftype, AckStatus.OK).encode(), now)
            if not self._streaming:
                self._next_latch = now
            self._streaming, self._rate_hz, self._period_s = True, rate, 1.0 / rate
        elif ftype == FrameType.STOP:
            self._streaming = False
            self._answer(Ack(ftype, AckStatus.OK).encode(), now)
        else:
            self._latch(now, streamed=False)

    # ------------------------------------------------------------ the thread

    def _run(self) -> None:
        while not self._stopping:
            with self._lock:
                now = time.monotonic()
                while self._calls:
                    self._calls.popleft()(now)
                self._tick(now)
                timeout = self._timeout(now)
                master = self._pty.master if self._pty is not None else None
                active = master is not None and self._stall_until is None
                rfds = [self._wake_r] + ([master] if active else [])
                wfds = [master] if active and self._blocked else []
            try:
                readable, writable, _ = select.select(rfds, wfds, [], timeout)
            except (OSError, ValueError):
                continue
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
                    except (BlockingIOError, OSError):
                        data = b""
                    now = time.monotonic()
                    self._last_rx = now
                    for ftype, payload in self._scanner.feed(data):
                        self._command(ftype, payload, now)
                now = time.monotonic()
                while self._scanner.pending and now - self._last_rx >= COMMAND_TIMEOUT_S:
                    for ftype, payload in self._scanner.expire():
                        self._command(ftype, payload, now)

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
                self._latch(t, streamed=True)
        self._flush(now)

    def _flush(self, now: float) -> None:
        pty = self._pty
        if pty is None or pty.master is None or self._blocked:
            return
        horizon = now + LOOKAHEAD_S
        while self._txq and self._txq[0].due <= horizon:
            item = self._txq[0]
            try:
                n = os.write(pty.master, item.data)
            except (BlockingIOError, OSError):
                self._blocked = True
                return
            self._bytes_written += n
            self._queued_bytes -= n
            self._count("bytes_sent", n)
            if n < len(item.data):
                item.data = item.data[n:]
                self._blocked = True
                return
            self._txq.popleft()
            self._count("frames_sent")
            if item.sample is not None:
                item.sample.monotonic_s = now
                self._sent.append(item.sample)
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
                times.append(self._txq[0].due - LOOKAHEAD_S)
            if self._blocked:
                times.append(now + 0.05)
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
