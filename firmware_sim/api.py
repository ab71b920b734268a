"""What every simulated board offers, whatever drives its engine.

:class:`BoardApi` holds the board's configuration and its
:class:`~firmware_sim.engine.BoardEngine`, and is the API tests, the
control server and the demo use: the pose of the true arm, faults, and the
ground truth read back.  Its subclasses say how work reaches the engine
(:meth:`BoardApi._in_board`) and what the link is: a real pty and a thread
(:class:`firmware_sim.board.SimulatedBoard`), or a fake clock and a host
buffer (:class:`firmware_sim.virtual.VirtualBoard`).
"""

from __future__ import annotations

import itertools
import threading
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from armcal.errors import InputError
from calibrate.kinematics import float3
from calibrate.station import StationConfig
from daq.enc3.codec import Info
from firmware_sim.arm import DEFAULT_POSE, SimulatedArm
from firmware_sim.encoders import EncoderImperfections
from firmware_sim.engine import SAMPLE_FRAME_BYTES, BoardEngine, SentSample
from firmware_sim.faults import RATE_FAULTS, Fault, fault_from_name, fault_params


def _default_max_rate(baud: int) -> int:
    return max(1, min(0xFFFF, baud // 10 // SAMPLE_FRAME_BYTES))


@dataclass(frozen=True, eq=False)
class BoardSpec:
    """Which simulated board: its arm, identity, link speed and state at power-on.

    Fields
    ------
    station : StationConfig, optional
        Plate, joint limits and encoder mounting; default ``StationConfig()``.
    true_params : array_like, shape (15,), optional
        The simulated true arm; default
        ``perturbed_arm(station, numpy.random.default_rng(seed))``.
    seed : int
        Seeds the true arm (when not given) and every random fault.
    baud : int
        The baud rate the board paces itself to (``baud / 10`` bytes/s).
    serial : str
        Serial number reported in INFO (ASCII, at most 8 characters).
    firmware : (int, int)
        Firmware version reported in INFO.
    max_rate_hz : int, optional
        Highest START rate accepted; default what the baud rate carries.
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

    station: StationConfig | None = None
    true_params: np.ndarray | None = None
    seed: int = 0
    baud: int = 115200
    serial: str = "SIM00001"
    firmware: tuple[int, int] = (1, 4)
    max_rate_hz: int | None = None
    boot: bool = False
    first_seq: int = 0
    clock_start_us: int = 0
    pose: tuple[str, float, str] = DEFAULT_POSE
    sent_limit: int | None = None

    def checked(self) -> None:
        """Refuse a spec no board could have, with one line naming the field."""
        if int(self.baud) <= 0:
            raise InputError(f"baud rate must be positive, not {self.baud}")
        if not self.serial.isascii() or len(self.serial) > 8:
            raise InputError(f"serial {self.serial!r} must be at most 8 ASCII characters")
        if not 0 <= int(self.first_seq) <= 0xFFFF:
            raise InputError(f"first_seq must be 0..65535, not {self.first_seq}")
        if not 0 <= int(self.clock_start_us) <= 0xFFFFFFFF:
            raise InputError(f"clock_start_us must be 0..2**32-1, not {self.clock_start_us}")
        if self.sent_limit is not None and int(self.sent_limit) < 1:
            raise InputError(f"sent_limit must be at least 1, not {self.sent_limit}")


class BoardApi:
    """A simulated ENC3 board's configuration, engine and API (see ``docs/simulator.md``).

    ``spec`` (a :class:`BoardSpec`, default ``BoardSpec()``) says which board; ``now`` is
    the time of its construction on the clock that drives it.
    """

    def __init__(self, spec: BoardSpec | None = None, now: float = 0.0) -> None:
        from calibrate.simulate import perturbed_arm

        spec = spec or BoardSpec()
        spec.checked()
        self.spec = spec
        self.station = spec.station or StationConfig()
        self.seed = int(spec.seed)
        self.baud = int(spec.baud)
        self.max_rate_hz = int(spec.max_rate_hz) if spec.max_rate_hz is not None else _default_max_rate(self.baud)
        if not 1 <= self.max_rate_hz <= 0xFFFF:
            raise InputError(f"max_rate_hz must be 1..65535, not {spec.max_rate_hz}")
        self.info = Info(1, int(spec.firmware[0]), int(spec.firmware[1]), 3, 10, spec.serial, self.max_rate_hz)
        true_params = spec.true_params
        if true_params is None:
            true_params = perturbed_arm(self.station, np.random.default_rng(self.seed))
        arm = SimulatedArm(self.station, true_params)
        arm.set_pose(*spec.pose)
        self._boot_at_start = spec.boot
        self._lock = threading.RLock()
        self._engine = BoardEngine(self.info, arm, self.seed, self.baud, now, first_seq=int(spec.first_seq),
                                   clock_start_us=int(spec.clock_start_us), sent_limit=spec.sent_limit)

    # ----------------------------------------------- how work reaches the engine

    def _in_board(self, fn: Callable[[float], None]) -> None:
        """Run ``fn(now)`` where the engine runs, at the board's ``now``, and wait for it."""
        raise NotImplementedError

    def _running(self) -> bool:
        """Whether the board is started (a RESET, UNPLUG or STALL needs it)."""
        raise NotImplementedError

    # ------------------------------------------------------------ properties

    @property
    def last_error(self) -> str | None:
        return self._engine.last_error

    @property
    def plugged(self) -> bool:
        raise NotImplementedError

    @property
    def streaming(self) -> bool:
        with self._lock:
            return self._engine.streaming

    @property
    def rate_hz(self) -> int:
        with self._lock:
            return self._engine.rate_hz if self._engine.streaming else 0

    @property
    def true_params(self) -> np.ndarray:
        return self._engine.arm.true_params.copy()

    @property
    def angles_deg(self) -> tuple[float, float, float]:
        with self._lock:
            return self._engine.arm.pose.angles_deg

    @property
    def counts(self) -> tuple[int, int, int]:
        """The encoder counts now (before jitter and status faults)."""
        with self._lock:
            return self._engine.arm.pose.counts

    @property
    def true_tip_m(self) -> np.ndarray:
        """The true tip position now, frame 0, metres."""
        with self._lock:
            return np.array(self._engine.arm.pose.tip_m)

    @property
    def sent(self) -> list[SentSample]:
        """Every SAMPLE put on the wire so far, in order (a new list; newest
        ``sent_limit`` only, when one is set)."""
        with self._lock:
            return list(self._engine.sent)

    @property
    def sent_count(self) -> int:
        """How many SAMPLE frames the board has put on the wire in all."""
        with self._lock:
            return self._engine.sent_total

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
            sent = self._engine.sent
            base = self._engine.sent_total - len(sent)
            first = max(int(index), base)
            stop = None if limit is None else first - base + max(0, int(limit))
            entries = list(itertools.islice(sent, first - base, stop))
            return first, entries

    @property
    def stats(self) -> dict[str, int]:
        """Counters: faults injected (by kind) and what the board did."""
        with self._lock:
            return dict(self._engine.stats)

    def _link_status(self) -> dict[str, Any]:
        return {"link": None, "device": None, "plugged": self.plugged}

    def status(self) -> dict[str, Any]:
        """A JSON-ready summary of the board's state."""
        with self._lock:
            engine = self._engine
            pose = engine.arm.pose
            return {
                **self._link_status(),
                "stalled": engine.stalled,
                "streaming": engine.streaming,
                "rate_hz": engine.rate_hz if engine.streaming else 0,
                "max_rate_hz": self.max_rate_hz,
                "baud": self.baud,
                "next_seq": engine.seq,
                "angles_deg": list(pose.angles_deg),
                "counts": list(pose.counts),
                "true_tip_m": list(pose.tip_m),
                "pose": {"hole": pose.hole, "height_mm": pose.height_mm, "elbow": pose.elbow},
                "jitter_counts": engine.jitter,
                "encoders": [e.model_dump(mode="json") for e in engine.arm.encoders],
                "rates": {f.value: r for f, r in engine.rates.items()},
                "samples_sent": engine.sent_total,
                "stats": dict(engine.stats),
                "last_error": engine.last_error,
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
            return np.array(self._engine.arm.set_pose(hole, height_mm, elbow).angles_deg)

    def set_seat(self, position: str, end: str, elbow: str, length_mm: float) -> np.ndarray:
        """Rest the true arm's tip in one end of a bar placed in a position; returns the joint angles (deg)."""
        if elbow not in ("up", "down"):
            raise InputError(f"elbow must be 'up' or 'down', not {elbow!r}")
        with self._lock:
            return np.array(self._engine.arm.set_seat(position, end, elbow, length_mm).angles_deg)

    def set_joint_angles_deg(self, angles_deg: tuple[float, float, float]) -> np.ndarray:
        """Put the true arm's joints at ``angles_deg``; returns the wrapped angles (deg)."""
        try:
            with self._lock:
                return np.array(self._engine.arm.set_joint_angles_deg(float3(angles_deg)).angles_deg)
        except (ValueError, TypeError) as err:
            raise InputError(str(err)) from err

    def set_encoders(self, encoders: Sequence[EncoderImperfections]) -> None:
        """Give the three encoders these imperfections (see :mod:`firmware_sim.encoders`).

        The static errors change the counts read at once; flicker and the
        status bits act from the next sample on.  ``PERFECT_ENCODERS`` turns
        them all off.
        """
        chosen = tuple(encoders)
        if len(chosen) != 3 or not all(isinstance(e, EncoderImperfections) for e in chosen):
            raise InputError("give the imperfections of three encoders (EncoderImperfections)")

        def apply(now: float) -> None:
            self._engine.arm.set_encoders(chosen)

        self._in_board(apply)

    @property
    def encoders(self) -> tuple[EncoderImperfections, ...]:
        """The three encoders' imperfections now."""
        with self._lock:
            return self._engine.arm.encoders

    def set_motion(self, angles_at: Callable[[float], tuple[float, float, float]] | None) -> None:
        """Move the true arm as a function of time, or hold it still (``None``).

        ``angles_at(t)`` gives the joint angles (deg) at ``t``, seconds of the
        clock the board runs on (``time.monotonic()`` for the pty board).
        Each SAMPLE is latched at the pose of its own latch time, as a real
        board latches a moving arm, however late the board or the caller runs.
        """
        with self._lock:
            self._engine.motion = angles_at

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
            self._engine.rates = {f: r for f, r in parsed.items() if r > 0}
            if jitter_counts is not None:
                self._engine.jitter = int(jitter_counts)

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
        if kind in (Fault.RESET, Fault.UNPLUG, Fault.STALL) and not self._running():
            raise InputError(f"{kind.value}: the board is not running")
        self._in_board(lambda now: self._engine.arm_fault(kind, checked, now))
