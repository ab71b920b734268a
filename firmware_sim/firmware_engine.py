"""The simulated board with the real firmware's core inside: ``armcal sim --firmware``.

:class:`FirmwareEngine` keeps :class:`~firmware_sim.engine.BoardEngine`'s
shape (fed bytes and a clock, ``tick`` answering the bytes due), so the pty
thread, the control socket and the ground truth work unchanged; but what
the board answers is decided by the firmware's own ``enc3core``, driven
through ``corehost``'s line protocol, either in this process (CPython) or
in MicroPython under Node (:class:`NodeCore`: one process, its stdin and
stdout the request and answer lines).  The simulated arm supplies the
encoders: each latch turns the arm's words (with any status fault injected
through sim-ctl) into the PIO program's two FIFO words of bit triples.
A RESET fault powers the core on afresh with that BOOT reason, as the
watchdog does; the ground truth ``sent`` is read back from the firmware's
own bytes.
"""

from __future__ import annotations

import subprocess
from dataclasses import replace
from pathlib import Path
from typing import Protocol

from calibrate.errors import TransportError
from daq.enc3.codec import SOF, BootReason, FrameParser, Info, Sample
from firmware_sim import firmware_core
from firmware_sim.api import BoardSpec
from firmware_sim.board import SimulatedBoard
from firmware_sim.engine import COMMAND_TIMEOUT_S, LOOKAHEAD_S, BoardEngine, SentSample

TICKS_PERIOD = 1 << 30  # MicroPython's ticks_us wraps here
MAX_ANSWER_BYTES = 4096


def whole_frames(buf: bytes | bytearray, room: int) -> int:
    """How many leading bytes of ``buf`` (frames, the first starting at its first byte) are whole
    frames that fit in ``room``.

    The pty is handed whole frames only: the core may hand out part of a frame
    (as much as its link takes), and the rest waits here; a reset drops it
    with the frames behind it, so the host never holds half a frame in front
    of the BOOT (a receiver that waits for the rest of it would wait for the
    BOOT too, on a board that sends nothing more until asked).
    """
    n = 0
    while n + 3 <= len(buf) and buf[n] == SOF:
        end = n + buf[n + 2] + 5  # SOF, TYPE, LEN, payload, CRC
        if end > min(room, len(buf)):
            break
        n = end
    if n == 0 and buf[:1] != bytes((SOF,)):  # not a frame's start (never from the core): as it is
        return max(0, min(room, len(buf)))
    return n


class CoreLink(Protocol):
    """Where the firmware's core runs: one request line in, one answer line out."""

    def call(self, line: str) -> str: ...

    def close(self) -> None: ...


class InProcessCore:
    """The core on CPython, in this process."""

    def __init__(self) -> None:
        self._host = firmware_core.load("corehost")

    def call(self, line: str) -> str:
        return str(self._host.handle(line))

    def close(self) -> None:
        pass


class NodeCore:
    """The core in MicroPython (WebAssembly) under Node: ``firmware/wasm/runner.mjs serve``."""

    def __init__(self) -> None:
        why = firmware_core.node_ready()
        if why is not None:
            raise TransportError(f"cannot run the firmware in MicroPython: {why}")
        self._proc = subprocess.Popen(
            ["node", str(firmware_core.node_runner()), "serve"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1,
        )

    def call(self, line: str) -> str:
        proc = self._proc
        if proc.stdin is None or proc.stdout is None or proc.poll() is not None:
            raise TransportError("MicroPython under Node has stopped")
        proc.stdin.write(line + "\n")
        proc.stdin.flush()
        answer = proc.stdout.readline()
        if not answer:
            raise TransportError("MicroPython under Node has stopped")
        return answer.rstrip("\n")

    def close(self) -> None:
        if self._proc.poll() is None:
            self._proc.terminate()
            try:
                self._proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
        for stream in (self._proc.stdin, self._proc.stdout):
            if stream is not None:
                stream.close()


class FirmwareEngine(BoardEngine):
    """A :class:`BoardEngine` whose protocol is the firmware core's (see the module docstring)."""

    def __init__(self, info: Info, core: CoreLink, like: BoardEngine, now: float) -> None:
        """The engine of ``like`` (its arm, seed, baud, first seq, clock start, sent limit) with ``info``
        and the firmware's ``core`` inside."""
        self._core = core
        self._wire = FrameParser()
        self._core_pending = 0
        self._dropped = 0  # streamed samples the core says it dropped since its reset
        super().__init__(info, like.arm, like.seed, like.baud, now, first_seq=like._first_seq,
                         clock_start_us=like._clock_start_us, sent_limit=like.sent.maxlen)

    # ------------------------------------------------------------ the core's side

    def _ticks(self, t: float) -> int:
        return round((t - self._boot_mono) * 1e6) % TICKS_PERIOD

    def _raw(self, t: float) -> tuple[int, int]:
        as5040 = firmware_core.load("as5040")
        if self.motion is not None:
            from calibrate.kinematics import float3

            self.arm.set_joint_angles_deg(float3(self.motion(t)))
        index = self._latch_index
        self._latch_index += 1
        w0, w1, w2 = self._words(None, False, None, index)
        first, second = as5040.interleave(w0, w1, w2)
        return int(first), int(second)

    def _call(self, op: str, t: float, arg: str = "-", room: int = 0) -> bytes:
        raw = self._raw(t)
        answer = self._core.call(f"{op} {max(0, room)} {self._ticks(t)} {raw[0]} {raw[1]} {arg}")
        if answer.startswith("E "):
            raise TransportError(f"the firmware's core failed: {answer[2:]}")
        rate, pending, dropped, text = answer.split()
        if op != "P" and int(dropped) > self._dropped:
            self.count("internal_drops", int(dropped) - self._dropped)
        self._dropped = int(dropped)
        self.rate_hz = int(rate)
        self.streaming = self.rate_hz > 0
        self._core_pending = int(pending)
        return b"" if text == "-" else bytes.fromhex(text)

    def _power_on_state(self, now: float, seq: int = 0) -> None:
        super()._power_on_state(now, seq)
        self._pending_out = bytearray()
        self._dropped = 0

    def power_on(self, now: float, boot: bool = False) -> None:
        """Reset: the firmware always says BOOT (power-on) after one."""
        self._boot(BootReason.POWER_ON, now, self._first_seq)

    def _boot(self, reason: int, now: float, first_seq: int = 0) -> None:
        self._power_on_state(now, seq=first_seq)
        self._wire.reset()
        serial = self.info.serial.encode("ascii").hex()
        out = self._call("P", now, f"{int(reason)},{serial},{self._clock_start_us},{first_seq}",
                         room=MAX_ANSWER_BYTES)
        self._pending_out += out
        self._next_latch = now

    def _reset(self, reason: BootReason, now: float) -> None:
        self._boot(reason, now)

    # ------------------------------------------------------------ the owner's calls

    def feed(self, data: bytes, now: float) -> None:
        if not data:
            return
        self._last_rx = now
        self.count("commands_bytes", len(data))
        was_streaming = self.streaming
        self._pending_out += self._call("F", now, data.hex(), room=MAX_ANSWER_BYTES)
        if self.streaming and not was_streaming:
            self._next_latch = now + self._period()

    def _period(self) -> float:
        return 1.0 / self.rate_hz if self.rate_hz else 0.0

    def tick(self, now: float, room: int) -> bytes:
        if self._unplug_until is not None:
            return b""
        if self._stall_until is not None:
            if now < self._stall_until:
                return b""
            self._stall_until = None
            self._next_latch = now
        if now - self._last_rx >= COMMAND_TIMEOUT_S and self._last_rx > 0:
            self._pending_out += self._call("I", now, room=MAX_ANSWER_BYTES)
            self._last_rx = 0.0
        if self.streaming:
            # every timer period latches, however late this thread runs: a board whose loop was
            # held up latches what its timer counted meanwhile (board.py's due count) before it
            # sends, and overruns if that is more than its queue holds; one request for them all,
            # so that a core in another process catches up in one round trip (the arm as at the first)
            due: list[float] = []
            while self._next_latch <= now + LOOKAHEAD_S:
                due.append(self._next_latch)
                self._next_latch += self._period()
            if due:
                later = ",".join(str(self._ticks(t)) for t in due[1:]) or "-"
                self._pending_out += self._call("T", due[0], later, room=self._take_room(room))
        if len(self._pending_out) < room and self._core_pending:
            self._pending_out += self._call("N", now, room=room - len(self._pending_out))
        out = bytes(self._pending_out[:whole_frames(self._pending_out, room)])
        del self._pending_out[:len(out)]
        self._record(out, now)
        return out

    def _take_room(self, room: int) -> int:
        """What the core may hand out now: what the host's side can take beyond what waits here."""
        return max(0, room - len(self._pending_out))

    def _record(self, out: bytes, now: float) -> None:
        """The ground truth: every SAMPLE the firmware put on the wire."""
        self._bytes_written += len(out)
        self.count("bytes_sent", len(out))
        for frame in self._wire.feed(out):
            self.count("frames_sent")
            if isinstance(frame, Sample):
                entry = SentSample(frame.seq, frame.words, True, frame.t_us, frame.flags, None, now)
                self.sent.append(entry)
                self.sent_total += 1
                self._recent.append((self._bytes_written, entry))

    def next_deadline(self, now: float) -> float | None:
        times: list[float] = []
        if self._unplug_until is not None:
            return self._unplug_until
        if self._stall_until is not None:
            return self._stall_until
        if self.streaming:
            times.append(self._next_latch - LOOKAHEAD_S)
        if self._pending_out or self._core_pending:
            times.append(now + 0.005)
        if self._last_rx > 0:
            times.append(self._last_rx + COMMAND_TIMEOUT_S)
        return min(times) if times else None

    def close(self) -> None:
        self._core.close()


class FirmwareBoard(SimulatedBoard):
    """:class:`~firmware_sim.board.SimulatedBoard` on a pty, with the firmware's core as its engine.

    Takes SimulatedBoard's parameters (``max_rate_hz`` is the firmware's
    own, never set), and ``micropython``: run the core in MicroPython under
    Node rather than in this process.
    """

    def __init__(self, spec: BoardSpec | None = None, link: str | Path | None = None,
                 control: str | Path | None = None, micropython: bool = False) -> None:
        super().__init__(spec, link, control)
        enc3core = firmware_core.load("enc3core")
        self.max_rate_hz = int(enc3core.MAX_RATE_HZ)
        self.info = replace(self.info, fw_major=int(enc3core.FW_MAJOR), fw_minor=int(enc3core.FW_MINOR),
                            max_rate_hz=self.max_rate_hz)
        old = self._engine
        core: CoreLink = NodeCore() if micropython else InProcessCore()
        self._engine = FirmwareEngine(self.info, core, old, 0.0)

    def stop(self) -> None:
        super().stop()
        engine = self._engine
        if isinstance(engine, FirmwareEngine):
            engine.close()
