"""What the host learns from the frames of one board: readings and link counters.

Pure (no port, no thread): :class:`LinkTracker` takes the frames a
:class:`daq.enc3.codec.FrameParser` produced and turns every SAMPLE into a
:class:`Reading` (raw words, counts, validity) while keeping
the :class:`LinkStats` counters exact: sequence gaps (wrap 65535 -> 0),
overruns, invalid encoder words by reason, board resets.  The board session
(:mod:`daq.board.session`) runs it; the golden-trace tests replay recorded
bytes through it.

A reading carries counts and words, never angles: angles belong to the arm
model (:class:`calibrate.arm.ArmModel`, with the active calibration's
encoder zeros), which the daemon applies to ``counts``; ``armcal monitor``
shows the nominal mounting's angles through the same model.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

from daq.enc3.codec import (
    FLAG_OVERRUN,
    INVALID_REASONS,
    EncoderWord,
    FrameParser,
    Sample,
    SampleFlags,
)

SEQ_MODULO = 1 << 16
T_US_MODULO = 1 << 32
#: the furthest back a reading is dated from its batch's arrival by the board's clock; a
#: larger difference is not a batch held up in transit but a clock that cannot be trusted
MAX_BACKDATE_S = 2.0

_WORDS: dict[int, tuple[int, str | None, bool]] = {}


def word_summary(word: int) -> tuple[int, str | None, bool]:
    """``(count, invalid_reason, magnet_warning)`` of a raw word (memoised: 2**16 at most)."""
    got = _WORDS.get(word)
    if got is None:
        w = EncoderWord.decode(word)
        got = _WORDS[word] = (w.count, w.invalid_reason, w.magnet_warning)
    return got


@dataclass(frozen=True, slots=True)
class Reading(SampleFlags):
    """One intact SAMPLE frame, decoded.

    ``valid[i]`` is false where the encoder word says the count cannot be
    trusted; ``reasons[i]`` then says why (``parity``, ``ocf``, ``cof``, ``lin``, ``magnet_range``).
    ``warnings[i]`` is true when MagINC or MagDEC alone is set (magnet moving).
    ``host_monotonic_s`` is when the board latched it, on the host's monotonic
    clock: the arrival of the bytes that completed its batch, less the board-clock
    time (``t_us``) from it to the batch's last frame (see
    :meth:`LinkTracker.readings`); ``host_utc`` is when that batch arrived.
    """

    seq: int
    t_us: int
    flags: int
    words: tuple[int, int, int]
    counts: tuple[int, int, int]
    valid: tuple[bool, bool, bool]
    reasons: tuple[str | None, str | None, str | None]
    warnings: tuple[bool, bool, bool]
    host_monotonic_s: float
    host_utc: str

    def as_record(self) -> dict:
        """The JSON-ready record ``armcal monitor --jsonl`` prints."""
        return {
            "seq": self.seq,
            "t_us": self.t_us,
            "counts": list(self.counts),
            "valid": list(self.valid),
            "flags": self.flags,
            "words": list(self.words),
            "host_utc": self.host_utc,
        }


@dataclass
class LinkStats:
    """Cumulative counters of one driver (or one replayed trace).

    ``lost_samples`` counts the SAMPLE frames missing from the sequence
    (gaps between consecutive ``seq``, wrapping 65535 -> 0), whether lost
    on the link or dropped by the board (``overruns`` counts the SAMPLE
    frames that carried the OVERRUN flag).  ``seq`` restarts after a BOOT
    and after a reconnect: neither is a gap.  A ``seq`` that goes backwards
    without a BOOT is counted in ``seq_discontinuities``, not as a loss.
    ``retries`` counts commands sent again for want of an answer,
    ``busy_answers`` the ACKs with status BUSY (the command is retried).
    """

    samples: int = 0
    crc_errors: int = 0
    bad_frames: int = 0
    truncated_frames: int = 0
    dropped_bytes: int = 0
    lost_samples: int = 0
    overruns: int = 0
    invalid_readings: int = 0
    invalid_by_reason: dict[str, int] = field(
        default_factory=lambda: dict.fromkeys(INVALID_REASONS, 0)
    )
    magnet_warnings: int = 0
    board_resets: int = 0
    seq_discontinuities: int = 0
    reconnects: int = 0
    disconnects: int = 0
    stalls: int = 0
    retries: int = 0
    busy_answers: int = 0

    def snapshot(self) -> dict:
        """A plain dict copy (for JSON and for comparing before and after)."""
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        out["invalid_by_reason"] = dict(self.invalid_by_reason)
        return out

    def absorb_parser(self, parser: FrameParser) -> None:
        """Copy the counters of the (one, long-lived) frame parser."""
        self.crc_errors = parser.crc_errors
        self.bad_frames = parser.bad_length + parser.unknown_type
        self.truncated_frames = parser.truncated
        self.dropped_bytes = parser.dropped_bytes


class LinkTracker:
    """Turns SAMPLE frames into :class:`Reading` objects and counts what they show."""

    def __init__(self) -> None:
        self.stats = LinkStats()
        self._last_seq: int | None = None
        self._last_stamp_s = float("-inf")

    def restart_sequence(self) -> None:
        """The next SAMPLE starts a new sequence (after BOOT or a reconnect)."""
        self._last_seq = None

    def on_boot(self) -> None:
        """The board reset: count it; its ``seq`` restarts at 0."""
        self.stats.board_resets += 1
        self.restart_sequence()

    def _stamps(self, samples: list[Sample], arrived_s: float) -> list[float]:
        """Each sample's latch time on the host clock (see :meth:`readings`)."""
        t_last = samples[-1].t_us
        stamp = min(self._last_stamp_s, arrived_s)  # dates only ever move forward
        stamps = []
        for s in samples:
            back_s = ((t_last - s.t_us) % T_US_MODULO) / 1e6
            stamp = max(stamp, arrived_s - back_s if back_s <= MAX_BACKDATE_S else arrived_s)
            stamps.append(stamp)
        self._last_stamp_s = stamps[-1]
        return stamps

    def _track_seq(self, seq: int) -> None:
        last = self._last_seq
        self._last_seq = seq
        if last is None:
            return
        gap = (seq - last - 1) % SEQ_MODULO
        if gap >= SEQ_MODULO // 2:  # went backwards (or repeated): not a loss
            self.stats.seq_discontinuities += 1
        else:
            self.stats.lost_samples += gap

    def readings(
        self, samples: list[Sample], host_monotonic_s: float, host_utc: str
    ) -> list[Reading]:
        """Readings for consecutive SAMPLE frames received together.

        Parameters
        ----------
        samples : list of Sample
            Intact SAMPLE frames in arrival order.
        host_monotonic_s, host_utc : float, str
            When the host received the bytes that completed them.

        Frames that arrive together were latched over time: a host that read
        late (a busy machine, a full buffer) gets many at once.  Each reading
        is dated by the board's clock back from the batch's arrival, so that a
        settle window measured on the host clock spans the time the arm
        really held still, not the time the host took to read: the last frame
        of the batch at ``host_monotonic_s``, an earlier one ``(t_last -
        t_us) / 1e6`` s before it (modulo the 32-bit clock), never before the
        previous reading's date, and not dated back at all when the board's
        clock says more than :data:`MAX_BACKDATE_S` or runs backwards.
        """
        if not samples:
            return []
        stamps = self._stamps(samples, host_monotonic_s)
        stats = self.stats
        summary = _WORDS.get
        decoded = [[summary(w) or word_summary(w) for w in s.words] for s in samples]
        out = []
        for s, ws, stamp in zip(samples, decoded, stamps):
            self._track_seq(s.seq)
            stats.samples += 1
            if s.flags & FLAG_OVERRUN:
                stats.overruns += 1
            reasons = (ws[0][1], ws[1][1], ws[2][1])
            valid = (reasons[0] is None, reasons[1] is None, reasons[2] is None)
            for r in reasons:
                if r is not None:
                    stats.invalid_readings += 1
                    stats.invalid_by_reason[r] = stats.invalid_by_reason.get(r, 0) + 1
            warnings = (ws[0][2], ws[1][2], ws[2][2])
            stats.magnet_warnings += sum(warnings)
            out.append(
                Reading(
                    seq=s.seq,
                    t_us=s.t_us,
                    flags=s.flags,
                    words=s.words,
                    counts=(ws[0][0], ws[1][0], ws[2][0]),
                    valid=valid,
                    reasons=reasons,
                    warnings=warnings,
                    host_monotonic_s=stamp,
                    host_utc=host_utc,
                )
            )
        return out
