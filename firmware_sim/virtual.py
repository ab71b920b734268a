"""The simulated board on a fake clock: its engine, a clock the caller moves, no pty.

:class:`VirtualBoard` is the board of :class:`firmware_sim.board.SimulatedBoard`
with the pty and the thread taken away: the host's side of the link is a
buffer (at most :data:`~firmware_sim.board.PTY_WINDOW_BYTES` unread bytes, as
the pty board lets in), and time passes only when the caller says so
(:meth:`VirtualBoard.advance`).  Faults, pacing, back-pressure, stalls and
unplugs then play out in exactly the same way on every machine, in
microseconds of real time::

    board = VirtualBoard(seed=11).start()
    board.write(Start(200).encode())   # what the host sends
    board.advance(0.5)                 # half a second of the board's time
    data = board.read()                # what arrived on the host's side

A host that does not call :meth:`read` fills its side and makes the board
overrun, as a host that stops reading a pty does.
"""

from __future__ import annotations

from collections.abc import Callable

from armcal.errors import TransportError
from firmware_sim.api import BoardApi, BoardSpec
from firmware_sim.board import PTY_WINDOW_BYTES

_STEP_S = 1e-6  # the clock always moves on by at least this much between two turns


class VirtualBoard(BoardApi):
    """A simulated ENC3 board driven by a fake clock (see ``docs/simulator.md``).

    ``spec`` says which board (:class:`~firmware_sim.api.BoardSpec`), and

    start_s : float
        The clock's value at construction, seconds.
    window_bytes : int
        Most unread bytes the host's side holds (the pty board's window).
    """

    def __init__(self, spec: BoardSpec | None = None, start_s: float = 0.0,
                 window_bytes: int = PTY_WINDOW_BYTES) -> None:
        super().__init__(spec, now=float(start_s))
        self.now = float(start_s)
        self._window = int(window_bytes)
        self._to_host = bytearray()   # on the host's side, unread
        self._to_board = bytearray()  # written by the host, not read by the board yet (a stall)
        self._started = False
        self._plugged = True
        self.generation = 0
        """How many times the link came back after an unplug (a new pty each time, on the pty board)."""

    # ------------------------------------------------------------- lifecycle

    def start(self) -> VirtualBoard:
        """Power the board on at the current time (BOOT first when ``boot`` was asked)."""
        if self._started:
            raise RuntimeError("board already started")
        self._engine.power_on(self.now, boot=self._boot_at_start)
        self._started = True
        self._turn()
        return self

    def stop(self) -> None:
        """Stop the board (idempotent); nothing is left behind."""
        self._started = False

    def __enter__(self) -> VirtualBoard:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _running(self) -> bool:
        return self._started

    @property
    def plugged(self) -> bool:
        return self._plugged

    # ---------------------------------------------------------------- the link

    def write(self, data: bytes) -> None:
        """Bytes the host writes to the board at the current time.

        Raises
        ------
        TransportError
            While the board is unplugged (the host's port is gone).
        """
        if not self._plugged:
            raise TransportError("the simulated board is unplugged")
        self._to_board += data
        self._turn()

    def read(self, max_bytes: int | None = None) -> bytes:
        """What has arrived on the host's side and not been read yet (up to ``max_bytes``).

        Raises
        ------
        TransportError
            While the board is unplugged.
        """
        if not self._plugged:
            raise TransportError("the simulated board is unplugged")
        n = len(self._to_host) if max_bytes is None else min(int(max_bytes), len(self._to_host))
        data = bytes(self._to_host[:n])
        del self._to_host[:n]
        self._turn()  # room on the host's side: the board may write at once
        return data

    def discard_input(self) -> None:
        """The host throws away what it has not read (pyserial does at every open).

        The SAMPLEs among those bytes are marked lost in :attr:`sent`
        (``fault == "flushed"``), so the ground truth stays exact.
        """
        with self._lock:
            self._engine.lost_unread(len(self._to_host), "flushed")
            self._to_host.clear()

    @property
    def unread_bytes(self) -> int:
        """Bytes on the host's side not read yet."""
        return len(self._to_host)

    # ---------------------------------------------------------------- the clock

    def advance(self, seconds: float) -> None:
        """Let ``seconds`` of the board's time pass, doing everything due on the way."""
        end = self.now + max(0.0, float(seconds))
        while True:
            self._turn()
            deadline = self._engine.next_deadline(self.now)
            if deadline is None or deadline > end:
                break
            self.now = max(deadline, self.now + _STEP_S)
        self.now = end
        self._turn()

    def _in_board(self, fn: Callable[[float], None]) -> None:
        with self._lock:
            fn(self.now)
        self._turn()

    def _turn(self) -> None:
        """What the pty board's thread does in one turn, at the current time."""
        with self._lock:
            engine, now = self._engine, self.now
            if not self._started:
                return
            if engine.unplug_requested is not None:
                engine.unplugged(len(self._to_host), now)
                self._to_host.clear()
                self._to_board.clear()
                self._plugged = False
            if engine.replug_due(now):
                self._plugged = True
                self.generation += 1
                engine.replugged(now)
            if self._to_board and engine.listening:
                data, self._to_board = bytes(self._to_board), bytearray()
                engine.feed(data, now)
            room = self._window - len(self._to_host) if self._plugged else 0
            self._to_host += engine.tick(now, room)
