"""The host's protocol session and the simulated board on one fake clock (not a test module).

:class:`SimLink` does what :class:`daq.board.driver.BoardDriver`'s thread does
(write what the session asks, feed it what arrives, tick it, close and
reopen the port with the driver's backoff when it says so or when the port
goes) with no thread, no pty and no sleep: the link's behaviour under every
fault, in the board's seconds, the same on every machine.  The driver's own
thread and the real pty are tested in ``tests/daq/board/test_driver_*.py``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from calibrate.errors import TransportError
from daq.board.driver import BACKOFF_S
from daq.board.events import LinkEvent, Reconnected
from daq.board.session import Command, Output, Session
from daq.enc3.link_stats import LinkStats, Reading
from firmware_sim.api import BoardSpec
from firmware_sim.virtual import VirtualBoard

READ_EVERY_S = 0.01
"""How often the host reads (the driver's reads block for at most 50 ms)."""


class SimLink:
    """A session on a virtual board, both on the board's clock.

    Parameters
    ----------
    board_kw : dict, optional
        Fields of the board's :class:`BoardSpec` (default seed 7).
    **session_kw
        Keyword arguments of the :class:`Session` (defaults: 200 Hz, 0.3 s
        ACK timeout, 3 retries, 1 s stall timeout).
    """

    def __init__(self, board_kw: dict[str, Any] | None = None, **session_kw: Any) -> None:
        self.board = VirtualBoard(BoardSpec(**{"seed": 7, **(board_kw or {})})).start()
        kw: dict[str, Any] = {"rate_hz": 200, "ack_timeout_s": 0.3, "retries": 3, "stall_timeout_s": 1.0}
        kw.update(session_kw)
        self.session = Session("sim", now=self.board.now, **kw)
        self.readings: list[Reading] = []
        self.events: list[str] = []
        self.is_open = True
        self._reopen_attempt = 0
        self._reopen_at: float | None = None
        info = self.command(self.session.ident)
        self.session.accept_info(info)

    @property
    def now(self) -> float:
        return self.board.now

    @property
    def stats(self) -> LinkStats:
        return self.session.stats

    # ------------------------------------------------------------ the driver's loop

    def _dispatch(self, out: Output) -> None:
        if out.write and self.is_open:
            try:
                self.board.write(bytes(out.write))
            except TransportError:
                pass  # the reading side sees the port go
        if out.close is not None:
            self._close()
        for item in out.items:
            if type(item) is Reading:
                self.readings.append(item)
            elif isinstance(item, LinkEvent):
                if isinstance(item, Reconnected):
                    self._reopen_attempt = 0
                self.events.append(item.kind)

    def _close(self) -> None:
        self.is_open = False
        self._reopen_at = None

    def _lose(self, why: str) -> None:
        self._close()
        self._reopen_attempt = 0
        self._dispatch(self.session.port_lost(why))

    def _reopen(self) -> None:
        now = self.now
        if self._reopen_at is None:
            self._reopen_at = now + BACKOFF_S[min(self._reopen_attempt, len(BACKOFF_S) - 1)]
            self._reopen_attempt += 1
        if now < self._reopen_at:
            return
        self._reopen_at = None
        if not self.board.plugged:
            return  # no such port yet: the next attempt after the next delay
        self.is_open = True
        self.board.discard_input()  # pyserial flushes the input at every open
        self._dispatch(self.session.port_opened(now))

    def _turn(self) -> None:
        if not self.is_open:
            self._reopen()
        if self.is_open:
            try:
                data = self.board.read()
            except TransportError:
                self._lose("read failed: the port is gone")
            else:
                if data:
                    self._dispatch(self.session.feed(data, self.now))
        self._dispatch(self.session.tick(self.now))

    def run(self, seconds: float) -> None:
        """Let ``seconds`` pass, the host reading every :data:`READ_EVERY_S`."""
        end = self.now + seconds
        while self.now < end:
            self.board.advance(min(READ_EVERY_S, end - self.now))
            self._turn()

    def run_until(self, done: Callable[[], object], timeout_s: float = 30.0, what: str = "condition") -> None:
        """Run until ``done()`` holds; fail the test after ``timeout_s`` of board time."""
        end = self.now + timeout_s
        while not done():
            if self.now >= end:
                raise AssertionError(f"{what} did not happen within {timeout_s} s of board time")
            self.run(READ_EVERY_S)

    def command(self, submit: Callable[[float], tuple[Command, Output]]) -> object:
        """Submit a session command and run until it is answered; its result (or its error raised)."""
        cmd, out = submit(self.now)
        self._dispatch(out)
        self.run_until(lambda: cmd.done, what=f"an answer to {cmd.name}")
        if cmd.error is not None:
            raise cmd.error
        return cmd.result

    # --------------------------------------------------------------- as the tests read it

    def start(self) -> None:
        self.command(self.session.start)

    def stop(self) -> None:
        self.command(self.session.stop)

    def read_one(self) -> Reading:
        result = self.command(self.session.read)
        assert isinstance(result, Reading)
        return result

    def wait_sent(self, n: int, timeout_s: float = 30.0) -> None:
        """Until the board has sent ``n`` more samples than now."""
        target = self.board.sent_count + n
        self.run_until(lambda: self.board.sent_count >= target, timeout_s, f"{target} samples sent")

    def finish(self) -> None:
        """STOP, then let every frame on the wire arrive."""
        self.stop()
        n_sent = self.board.sent_count
        self.run(0.3)
        assert self.board.sent_count == n_sent, "board still streaming after STOP"

    def expected(self) -> list[tuple[int, tuple[int, int, int]]]:
        """What a correct host delivers: every intact streamed SAMPLE, in order."""
        return [(s.seq, s.words) for s in self.board.sent if s.intact and s.flags & 1]

    def delivered(self) -> list[tuple[int, tuple[int, int, int]]]:
        return [(r.seq, r.words) for r in self.readings]

    def corrupted(self, fault: str) -> int:
        return sum(1 for s in self.board.sent if not s.intact and s.fault == fault)
