"""Plain clients of the simulated board (deliberately not the driver).

:class:`Client` opens a pty board's link with pyserial; :class:`VirtualClient`
talks to a :class:`~firmware_sim.virtual.VirtualBoard` on its fake clock.
Both parse what arrives and have the same methods, so a test reads the same
on either; timeouts and waits are in the board's seconds.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import serial

from daq.board.session import QUIET_FLUSH_S
from daq.enc3.codec import FrameParser, Sample
from firmware_sim.virtual import VirtualBoard

POLL_S = 0.01
"""How much board time a virtual client lets pass between two reads."""


class _Frames:
    parser: FrameParser
    frames: list
    last_byte_t: float

    def _now(self) -> float:
        raise NotImplementedError

    def _read(self) -> bytes:
        raise NotImplementedError

    def poll(self) -> list:
        data = self._read()
        now = self._now()
        new = self.parser.feed(data)
        if data:
            self.last_byte_t = now
        elif self.parser.pending and now - self.last_byte_t > QUIET_FLUSH_S:
            new += self.parser.flush()  # the link went quiet, as the driver's session decides
        self.frames += new
        return new

    def collect(self, until: Callable[[list], bool], timeout_s: float = 10.0) -> list:
        """Read until ``until(self.frames)`` holds or the timeout passes; return the frames."""
        deadline = self._now() + timeout_s
        while not until(self.frames) and self._now() < deadline:
            self.poll()
        return self.frames

    def quiet(self, seconds: float) -> list:
        """Read for ``seconds`` and return what arrived in that time."""
        start = len(self.frames)
        deadline = self._now() + seconds
        while self._now() < deadline:
            self.poll()
        return self.frames[start:]

    def expect(self, kind: type, timeout_s: float = 10.0):
        """The first frame of ``kind`` after those already seen."""
        start = len(self.frames)
        got = self.collect(lambda fr: any(isinstance(f, kind) for f in fr[start:]), timeout_s)
        matches = [f for f in got[start:] if isinstance(f, kind)]
        assert matches, f"no {kind.__name__} within {timeout_s} s (got {got[start:][:5]})"
        return matches[0]

    def samples(self) -> list[Sample]:
        return [f for f in self.frames if isinstance(f, Sample)]


class Client(_Frames):
    """Opens the board's link with pyserial and parses what arrives."""

    def __init__(self, path: str, baud: int = 115200) -> None:
        self.port = serial.Serial(path, baud, timeout=0.05)
        self.parser = FrameParser()
        self.frames: list = []
        self.last_byte_t = time.monotonic()

    def _now(self) -> float:
        return time.monotonic()

    def _read(self) -> bytes:
        return self.port.read(8192)

    def send(self, *frames) -> None:
        for f in frames:
            self.port.write(f if isinstance(f, bytes) else f.encode())

    def close(self) -> None:
        self.port.close()


class VirtualClient(_Frames):
    """A host of a :class:`VirtualBoard`: each read lets :data:`POLL_S` of board time pass."""

    def __init__(self, board: VirtualBoard) -> None:
        self.board = board
        self.parser = FrameParser()
        self.frames: list = []
        self.last_byte_t = board.now

    def _now(self) -> float:
        return self.board.now

    def _read(self) -> bytes:
        self.board.advance(POLL_S)
        return self.board.read()

    def send(self, *frames) -> None:
        for f in frames:
            self.board.write(f if isinstance(f, bytes) else f.encode())

    def away(self, seconds: float) -> None:
        """Read nothing for ``seconds`` of board time (a host that stops reading)."""
        self.board.advance(seconds)

    def close(self) -> None:
        pass
