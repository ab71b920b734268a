"""The simulated ENC3 board: the spec's protocol on a real pty, with faults on demand.

One thread runs the board (:mod:`firmware_sim.engine`): it answers the
host's commands, latches SAMPLE frames on schedule and paces them to what
the configured baud rate carries.  This module is the API: construction,
lifecycle, pose, faults and what tests read back.

Ground truth for tests: :attr:`SimulatedBoard.sent` lists every SAMPLE the
board put on the wire, in order, with whether it went out intact.
"""

from __future__ import annotations

import itertools
import os
import tempfile
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from calibrate.errors import InputError, TransportError
from calibrate.kinematics import float3
from calibrate.station import StationConfig
from daq.enc3.codec import Boot, BootReason, Info
from firmware_sim.arm import DEFAULT_POSE, SimulatedArm
from firmware_sim.engine import (
    _CALL_TIMEOUT_S,
    SAMPLE_FRAME_BYTES,
    TX_BUFFER_BYTES,
    BoardEngine,
    SentSample,
)
from firmware_sim.faults import RATE_FAULTS, Fault, fault_from_name, fault_params
from firmware_sim.wire import PtyLink

if TYPE_CHECKING:  # pragma: no cover
    from firmware_sim.control import ControlServer

__all__ = ["TX_BUFFER_BYTES", "Fault", "SentSample", "SimulatedBoard"]


def _default_max_rate(baud: int) -> int:
    return max(1, min(0xFFFF, baud // 10 // SAMPLE_FRAME_BYTES))


class SimulatedBoard(BoardEngine):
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
    sent_limit : int, optional
        Keep only the newest ``sent_limit`` entries of :attr:`sent` (for long
        runs); default keep all.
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
        sent_limit: int | None = None,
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
        self._link_arg = Path(link) if link is not None else None
        self._tmpdir: str | None = None
        self._control_path = Path(control) if control is not None else None
        self._control: ControlServer | None = None
        self._boot_at_start = boot
        if not 0 <= int(first_seq) <= 0xFFFF:
            raise InputError(f"first_seq must be 0..65535, not {first_seq}")
        if not 0 <= int(clock_start_us) <= 0xFFFFFFFF:
            raise InputError(f"clock_start_us must be 0..2**32-1, not {clock_start_us}")
        if sent_limit is not None and int(sent_limit) < 1:
            raise InputError(f"sent_limit must be at least 1, not {sent_limit}")
        self._first_seq = int(first_seq)
        self._clock_start_us = int(clock_start_us)
        self._byte_s = 10.0 / self.baud

        self._init_engine(sent_limit)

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
        """Every SAMPLE put on the wire so far, in order (a new list; newest
        ``sent_limit`` only, when one is set)."""
        with self._lock:
            return list(self._sent)

    @property
    def sent_count(self) -> int:
        """How many SAMPLE frames the board has put on the wire in all."""
        with self._lock:
            return self._sent_total

    def sent_since(self, index: int, limit: int | None = None) -> tuple[int, list[SentSample]]:
        """Entries of the ground-truth log from absolute index ``index`` on.

        Returns
        -------
        first : int
            The absolute index of the first entry returned (later than
            ``index`` when older entries were dropped by ``sent_limit``).
        entries : list of SentSample
        """
        with self._lock:
            base = self._sent_total - len(self._sent)
            first = max(int(index), base)
            stop = None if limit is None else first - base + max(0, int(limit))
            entries = list(itertools.islice(self._sent, first - base, stop))
            return first, entries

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
                "samples_sent": self._sent_total,
                "stats": dict(self._stats),
                "last_error": self.last_error,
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
                return np.array(self._arm.set_joint_angles_deg(float3(angles_deg)).angles_deg)
        except (ValueError, TypeError) as err:
            raise InputError(str(err)) from err

    def set_motion(self, angles_at: Callable[[float], tuple[float, float, float]] | None) -> None:
        """Move the true arm as a function of time, or hold it still (``None``).

        ``angles_at(t)`` gives the joint angles (deg) at ``t``, seconds of
        ``time.monotonic()``.  Each SAMPLE is latched at the pose of its own
        latch time, as a real board latches a moving arm, however late this
        board's thread or the caller's threads run.
        """
        with self._lock:
            self._motion = angles_at

    # ---------------------------------------------------------------- faults

    def set_fault_rates(self, rates: Mapping[Fault, float] | Mapping[str, float],
                        jitter_counts: int | None = None) -> None:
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
        checked = fault_params(kind, params)
        if kind in (Fault.RESET, Fault.UNPLUG, Fault.STALL) and self._thread is None:
            raise InputError(f"{kind.value}: the board is not running")
        self._in_board(lambda now: self._arm_fault(kind, checked, now))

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
            except BaseException as err:  # noqa: BLE001 - handed back to the caller below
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
