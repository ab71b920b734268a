"""The simulated ENC3 board: the spec's protocol on a real pty, with faults on demand.

The board's behaviour is a state machine (:mod:`firmware_sim.engine`), fed
bytes and a clock; this module is the thin I/O loop around it: one thread
reads the host's commands from the pty master, hands them to the engine with
``time.monotonic()``, writes what the engine says is due, and sleeps in
``select`` until the engine's next deadline.  The API (pose, faults, ground
truth) is :class:`firmware_sim.api.BoardApi`'s.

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
from pathlib import Path
from typing import Any

from armcal.errors import ArmcalError, TransportError
from firmware_sim.api import BoardApi, BoardSpec
from firmware_sim.control import ControlServer
from firmware_sim.engine import TX_BUFFER_BYTES, SentSample
from firmware_sim.faults import Fault
from firmware_sim.wire import PtyLink

__all__ = ["TX_BUFFER_BYTES", "Fault", "SentSample", "SimulatedBoard"]

MIN_SLEEP_S = 0.002     # the thread sleeps at least this long between turns, to batch wake-ups
PTY_WINDOW_BYTES = 4000  # most unread bytes let into the pty (what FIONREAD can see), see _room
BLOCKED_POLL_S = 0.05   # a write the pty refused: look again this much later at the latest
UNPLUG_SETTLE_S = 0.005  # let the pty move what was just written to where FIONREAD counts it
_CALL_TIMEOUT_S = 10.0


class SimulatedBoard(BoardApi):
    """A simulated ENC3 board on a pseudo-terminal (see ``docs/simulator.md``).

    ``spec`` says which board (:class:`~firmware_sim.api.BoardSpec`), and

    link : str or Path, optional
        The stable symlink to publish; default a fresh temporary path.
    control : str or Path, optional
        Unix socket path for the JSON-lines control server.
    """

    def __init__(self, spec: BoardSpec | None = None, link: str | Path | None = None,
                 control: str | Path | None = None) -> None:
        super().__init__(spec, now=time.monotonic())
        self._link_arg = Path(link) if link is not None else None
        self._tmpdir: str | None = None
        self._control_path = Path(control) if control is not None else None
        self._control: ControlServer | None = None
        self._calls: deque[Callable[[float], None]] = deque()
        self._wake_r, self._wake_w = -1, -1
        self._thread: threading.Thread | None = None
        self._stopping = False
        self._pty: PtyLink | None = None
        self._carry = b""       # bytes the engine handed out that the pty has not taken yet
        self._blocked = False   # the pty refused a write: wait until it is writable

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
        with self._lock:
            self._engine.power_on(time.monotonic(), boot=self._boot_at_start)
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name="sim-board", daemon=True)
        self._thread.start()
        if self._control_path is not None:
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

    def _link_status(self) -> dict[str, Any]:
        return {"link": self.link if self._link_arg else None,
                "device": self._pty.device if self._pty else None,
                "plugged": bool(self._pty and self._pty.plugged)}

    # ------------------------------------------------------------ the thread

    def _running(self) -> bool:
        return self._thread is not None

    def _in_board(self, fn: Callable[[float], None]) -> None:
        """Run ``fn(now)`` on the board thread (or here when it is not running) and wait."""
        thread = self._thread
        if thread is None or not thread.is_alive() or threading.current_thread() is thread:
            with self._lock:
                fn(time.monotonic())
                self._link_requests(time.monotonic())
            return
        done = threading.Event()
        box: dict[str, BaseException] = {}

        def job(now: float) -> None:
            try:
                fn(now)
                self._link_requests(now)  # an UNPLUG is done when inject returns
            except BaseException as err:  # noqa: BLE001  (handed back to the caller below)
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

    def _run(self) -> None:
        while not self._stopping:
            try:
                self._step()
            except Exception as err:  # noqa: BLE001  (keep the board alive; the error is in stats)
                with self._lock:
                    self._engine.count("errors")
                    self._engine.last_error = f"{type(err).__name__}: {err}"
                time.sleep(0.05)

    def _link_requests(self, now: float) -> None:
        """Unplug or plug the pty when the engine asks."""
        engine, pty = self._engine, self._pty
        if pty is None:
            return
        if engine.unplug_requested is not None:
            if not pty.plugged:
                engine.unplug_requested = None
                return
            time.sleep(UNPLUG_SETTLE_S)
            unread = pty.unplug() + len(self._carry)
            self._carry, self._blocked = b"", False
            engine.unplugged(unread, now)
        if engine.replug_due(now):
            try:
                pty.plug()
            except ArmcalError as err:  # e.g. the link's directory vanished: try again soon
                engine.replug_failed(str(err), now)
                return
            self._carry, self._blocked = b"", False
            engine.replugged(now)

    def _room(self) -> int:
        """Bytes the pty may take now.

        At most :data:`PTY_WINDOW_BYTES` unread bytes are let into the pty:
        beyond the line discipline's buffer the kernel holds bytes where
        FIONREAD cannot count them, and the ground truth at an unplug (which
        unread frames die with the pty) must be exact.  A host that does not
        read therefore back-pressures the board, as USB-CDC does.
        """
        pty = self._pty
        if pty is None or pty.master is None or self._blocked:
            return 0
        return max(0, PTY_WINDOW_BYTES - pty.unread_bytes() - len(self._carry))

    def _write(self) -> None:
        pty = self._pty
        if not self._carry or pty is None or pty.master is None:
            return
        try:
            n = os.write(pty.master, self._carry)
        except (BlockingIOError, OSError):
            self._blocked = True
            return
        self._carry = self._carry[n:]
        self._blocked = bool(self._carry)

    def _turn(self, now: float) -> None:
        """Due calls, link requests, then the engine's output written."""
        while self._calls:
            self._calls.popleft()(now)
        self._link_requests(now)
        self._carry += self._engine.tick(now, self._room())
        self._write()

    def _timeout(self, now: float) -> float | None:
        if self._calls:
            return 0.0
        times = [t for t in (self._engine.next_deadline(now),) if t is not None]
        if self._blocked:
            times.append(now + BLOCKED_POLL_S)
        if not times:
            return None
        wait = min(times) - now
        return 0.0 if wait <= 0 else max(wait, MIN_SLEEP_S)

    def _step(self) -> None:
        """One turn of the board: due work, then wait for a command, a wake-up or a timer."""
        with self._lock:
            self._turn(time.monotonic())
            timeout = self._timeout(time.monotonic())
            master = self._pty.master if self._pty is not None else None
            rfds = [self._wake_r]
            wfds: list[int] = []
            if master is not None:
                if self._engine.listening:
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
                self._write()
            if master is not None and master in readable and self._pty is not None and self._pty.master == master:
                try:
                    data = os.read(master, 4096)
                except BlockingIOError:
                    data = b""
                self._engine.feed(data, time.monotonic())
