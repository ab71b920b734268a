"""``armcal board check``: what a live board's readings say about each encoder, and the verdict.

Pure: :class:`CheckTally` counts the readings of a check (the driver's
:class:`~daq.enc3.link_stats.Reading`, the arm held still), :meth:`CheckTally.stats`
gives the counted statistics as frozen records, and :func:`judge` turns them
into findings in a station builder's words, with a level each.  Nothing here
opens a port or reads a clock; the command (``daq/cli/board_check_cmd.py``)
does the I/O and prints.

The rules (``docs/hardware.md``, "Reading the check"): the capture's settle
check refuses a window holding one invalid reading or one MagINC/MagDEC
warning (:func:`daq.service.capture.stable_reading`), so a status bit on a
fraction ``f`` of the samples refuses ``1 - (1 - f) ** n`` of the windows,
``n`` the readings a window judges (``settle_s * rate_hz + 1``: 31 at 0.3 s
and 100 Hz).  A bit that would refuse :data:`FAULT_WINDOW_SHARE` of the
windows or more is a fault (at 31 readings: on 0.92 % of the samples or
more), any less a warning.  A count that spreads over more than the settle
tolerance at rest is a fault (the settle check refuses it as moving).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass
from enum import IntEnum, StrEnum

from daq.enc3.codec import EncoderWord
from daq.enc3.link_stats import Reading

CHECK_FORMAT = 1
"""The ``format`` of ``armcal board check --json``."""
FAULT_WINDOW_SHARE = 0.25
"""A status bit that would refuse this share of the capture's settle windows or more is a fault."""
STEADY_SHARE = 0.5
"""A status bit on at least this share of the samples at rest describes how the encoder is built."""
RATE_FAULT_RATIO = 0.5
"""A board that delivers less than this share of the rate asked is a fault: the daemon refuses a
settle window holding fewer than half the readings its rate promises."""
RATE_WARN_RATIO = 0.9
"""... and less than this share, a warning."""
DO_PINS = ("GP4", "GP5", "GP6")
"""The board's pin each encoder's DO line goes to (``docs/hardware.md``)."""
COUNTS_PER_TURN = 1024


class Level(IntEnum):
    """How bad a finding is; a verdict is its worst finding's level."""

    OK = 0
    WARN = 1
    FAULT = 2

    @property
    def word(self) -> str:
        return self.name.lower()


EXIT_CODES = {Level.OK: 0, Level.WARN: 0, Level.FAULT: 1}
"""``armcal board check``'s exit code by verdict: 0 ready (warnings said, not blocking), 1 a fault to fix."""


class Code(StrEnum):
    """What a finding is about (a program branches on these; the words are for people)."""

    GOOD = "good"
    NO_SAMPLES = "no_samples"
    NOT_CONNECTED = "not_connected"
    STUCK_HIGH = "stuck_high"
    PARITY = "parity"
    NOT_READY = "not_ready"
    CORDIC_OVERFLOW = "cordic_overflow"
    OFF_CENTRE = "off_centre"
    FIELD_OUT_OF_RANGE = "field_out_of_range"
    TOO_FAR = "too_far"
    TOO_CLOSE = "too_close"
    NOT_STEADY = "not_steady"
    FLICKER = "flicker"
    LOST_FRAMES = "lost_frames"
    SLOW = "slow"
    RESETS = "resets"
    CRC_ERRORS = "crc_errors"


@dataclass(frozen=True)
class CheckRules:
    """What the rules depend on: the capture's settle window and tolerance, the rate asked."""

    rate_hz: int = 100
    settle_s: float = 0.3
    settle_tolerance_counts: int = 1

    @property
    def window_readings(self) -> int:
        """Readings one settle window judges (the one at its start included)."""
        return int(self.settle_s * self.rate_hz) + 1

    def refused_share(self, fraction: float) -> float:
        """Share of the settle windows a bit on ``fraction`` of the samples refuses."""
        return 1.0 - (1.0 - fraction) ** self.window_readings


@dataclass(frozen=True)
class EncoderStats:
    """One encoder's counted statistics over a check (``encoder`` 1..3, from the base).

    Each field but ``samples`` counts samples: the status bits among the words
    whose parity holds (a corrupted word's bits say nothing of the chip), the
    noise among the valid ones.
    """

    encoder: int
    samples: int
    valid: int
    parity_errors: int
    ocf_0: int
    cof: int
    lin: int
    mag_inc: int
    mag_dec: int
    magnet_range: int
    zero_words: int
    ones_words: int
    noise_counts_rms: float | None
    spread_counts: int | None

    def share(self, n: int) -> float:
        """``n`` as a fraction of this encoder's samples (0 with none)."""
        return n / self.samples if self.samples else 0.0


@dataclass(frozen=True)
class LinkCounters:
    """What the driver counted on the link over a check."""

    lost_frames: int = 0
    crc_errors: int = 0
    board_resets: int = 0
    disconnects: int = 0


@dataclass(frozen=True)
class CheckStats:
    """A whole check's counted statistics."""

    samples: int
    achieved_rate_hz: float | None
    link: LinkCounters
    encoders: tuple[EncoderStats, ...]


@dataclass(frozen=True)
class Finding:
    """One thing the check found: about what (``encoder`` 1..3, or None for the link), how bad, and words."""

    encoder: int | None
    level: Level
    code: Code
    words: str


@dataclass(frozen=True)
class Verdict:
    """Every finding, and the worst level among them."""

    findings: tuple[Finding, ...]

    @property
    def level(self) -> Level:
        return max((f.level for f in self.findings), default=Level.OK)

    @property
    def exit_code(self) -> int:
        return EXIT_CODES[self.level]

    def about(self, encoder: int | None) -> tuple[Finding, ...]:
        """The findings about one encoder (1..3), or about the board and its link (None)."""
        return tuple(f for f in self.findings if f.encoder == encoder)

    def level_of(self, encoder: int | None) -> Level:
        """The worst level of the findings about ``encoder``."""
        return max((f.level for f in self.about(encoder)), default=Level.OK)


class CheckTally:
    """Counts the readings of one check; :meth:`stats` says what they showed."""

    def __init__(self) -> None:
        self._words: tuple[Counter[int], ...] = (Counter(), Counter(), Counter())  # each raw word, how often
        self._first_s: float | None = None
        self._last_s: float | None = None
        self.samples = 0

    def add(self, reading: Reading) -> None:
        """Count one reading."""
        self.samples += 1
        if self._first_s is None:
            self._first_s = reading.host_monotonic_s
        self._last_s = reading.host_monotonic_s
        for seen, raw in zip(self._words, reading.words):
            seen[raw] += 1

    def add_all(self, readings: Iterable[Reading]) -> CheckTally:
        for r in readings:
            self.add(r)
        return self

    def stats(self, link: LinkCounters) -> CheckStats:
        """The statistics counted so far, with the link's counters."""
        rate = None
        if self.samples >= 2 and self._first_s is not None and self._last_s is not None \
                and self._last_s > self._first_s:
            rate = (self.samples - 1) / (self._last_s - self._first_s)
        encoders = tuple(_encoder_stats(i + 1, seen) for i, seen in enumerate(self._words))
        return CheckStats(self.samples, rate, link, encoders)


def _encoder_stats(encoder: int, seen: Counter[int]) -> EncoderStats:
    bits = dict.fromkeys(("valid", "parity_errors", "ocf_0", "cof", "lin", "mag_inc", "mag_dec", "magnet_range"), 0)
    counts: Counter[int] = Counter()
    for raw, n in seen.items():
        w = EncoderWord.decode(raw)
        if not w.parity_ok:  # a corrupted word's other bits say nothing of the chip
            bits["parity_errors"] += n
            continue
        for name, on in (("ocf_0", not w.ocf), ("cof", w.cof), ("lin", w.lin), ("mag_inc", w.mag_inc),
                         ("mag_dec", w.mag_dec), ("magnet_range", w.mag_inc and w.mag_dec), ("valid", w.valid)):
            bits[name] += n * on
        if w.valid:
            counts[w.count] += n
    rms: float | None = None
    spread: int | None = None
    if counts:
        # offsets from the commonest count, across the 1023 -> 0 wrap
        ref, half = counts.most_common(1)[0][0], COUNTS_PER_TURN // 2
        offsets = {(c - ref + half) % COUNTS_PER_TURN - half: n for c, n in counts.items()}
        total = sum(offsets.values())
        mean = sum(o * n for o, n in offsets.items()) / total
        rms = math.sqrt(sum(n * (o - mean) ** 2 for o, n in offsets.items()) / total)
        spread = max(offsets) - min(offsets)
    return EncoderStats(encoder=encoder, samples=sum(seen.values()), zero_words=seen[0], ones_words=seen[0xFFFF],
                        noise_counts_rms=rms, spread_counts=spread, **bits)


def _percent(share: float) -> str:
    pct = share * 100
    return f"{pct:.0f} %" if pct >= 10 or pct == 0 else f"{pct:.2g} %"


# (count field, code, what it means, what to do): in the order a builder fixes them
_STATUS_RULES: tuple[tuple[str, Code, str, str], ...] = (
    ("parity_errors", Code.PARITY, "bits corrupted on the way to the board (parity errors {p})",
     "shorten the cable or lower the SSI clock, keep CLK away from motor and mains wires, check the DO pull-up"),
    ("ocf_0", Code.NOT_READY, "the chip is not ready (OCF 0 in {p})",
     "check its 3.3 V supply and ground; it must be powered before the board reads it"),
    ("cof", Code.CORDIC_OVERFLOW, "the chip's angle computation overflowed (COF {p}): the field is out of range",
     "check the magnet is there, diametric, and at its distance over the chip"),
    ("lin", Code.OFF_CENTRE, "magnet off-centre (LIN {p})",
     "centre the magnet on the shaft's axis, over the middle of the chip"),
    ("magnet_range", Code.FIELD_OUT_OF_RANGE, "magnetic field out of range (MagINC and MagDEC {p})",
     "fit the magnet, or bring it to its distance over the chip"),
)


def _status_findings(e: EncoderStats, rules: CheckRules) -> list[Finding]:
    out = []
    for name, code, what, todo in _STATUS_RULES:
        share = e.share(getattr(e, name))
        if share > 0:
            level = Level.FAULT if rules.refused_share(share) >= FAULT_WINDOW_SHARE else Level.WARN
            out.append(Finding(e.encoder, level, code, f"{what.format(p=_percent(share))}: {todo}"))
    # MagINC or MagDEC alone: the position is valid, but the capture takes it for a magnet moving
    for name, code, what, todo in (
        ("mag_dec", Code.TOO_FAR, "magnet too far from the chip (MagDEC {p})", "move it closer"),
        ("mag_inc", Code.TOO_CLOSE, "magnet too close to the chip (MagINC {p})", "move it away"),
    ):
        share = e.share(getattr(e, name) - e.magnet_range)
        if share > 0:
            fault = share >= STEADY_SHARE or rules.refused_share(share) >= FAULT_WINDOW_SHARE
            words = what.format(p=_percent(share)) + (f": {todo}" if fault else f": {todo} a little")
            out.append(Finding(e.encoder, Level.FAULT if fault else Level.WARN, code, words))
    return out


def _noise_finding(e: EncoderStats, rules: CheckRules) -> Finding | None:
    if e.spread_counts is None or e.noise_counts_rms is None:
        return None
    rms = f"{e.noise_counts_rms:.2f} counts RMS"
    if e.spread_counts > rules.settle_tolerance_counts:
        return Finding(e.encoder, Level.FAULT, Code.NOT_STEADY,
                       f"count not steady at rest (spread {e.spread_counts} counts, {rms}; a capture allows "
                       f"{rules.settle_tolerance_counts}): hold the arm still; if it was, fix the magnet firmly "
                       "to the shaft and check the supply")
    if e.spread_counts > 0:
        return Finding(e.encoder, Level.OK, Code.FLICKER,
                       f"count flickers between neighbours at rest ({rms}): normal at the edge of a count")
    return None


def _encoder_findings(e: EncoderStats, rules: CheckRules) -> list[Finding]:
    pin = DO_PINS[e.encoder - 1]
    if e.samples and e.share(e.zero_words) >= STEADY_SHARE:
        return [Finding(e.encoder, Level.FAULT, Code.NOT_CONNECTED,
                        f"its DO line ({pin}) reads only zeros ({_percent(e.share(e.zero_words))} of the words): "
                        "shorted to ground or not pulled up; check the DO wire, its pull-up and the chip's 3.3 V")]
    if e.samples and e.share(e.ones_words) >= STEADY_SHARE:
        return [Finding(e.encoder, Level.FAULT, Code.STUCK_HIGH,
                        f"its DO line ({pin}) reads only ones ({_percent(e.share(e.ones_words))} of the words): "
                        "nothing drives it but the pull-up; check the DO wire, CSn (GP2), CLK (GP3) and the "
                        "chip's 3.3 V")]
    found = _status_findings(e, rules)
    noise = _noise_finding(e, rules)
    if noise is not None:
        found.append(noise)
    if not found:
        found.append(Finding(e.encoder, Level.OK, Code.GOOD,
                                f"good: {_percent(e.share(e.valid))} valid, {e.noise_counts_rms or 0:.2f} counts RMS "
                                "at rest"))
    return found


def _link_findings(stats: CheckStats, rules: CheckRules) -> list[Finding]:
    link = stats.link
    if stats.samples == 0:
        return [Finding(None, Level.FAULT, Code.NO_SAMPLES,
                        "the board answered but sent no samples: check its firmware (armcal firmware install)")]
    out = []
    if link.lost_frames:
        lost_share = link.lost_frames / (stats.samples + link.lost_frames)
        out.append(Finding(None, Level.WARN, Code.LOST_FRAMES,
                           f"{link.lost_frames} frames lost ({_percent(lost_share)}): use a shorter USB cable "
                           "or another port, or ask a lower rate"))
    rate = stats.achieved_rate_hz
    if rate is not None and rate < RATE_WARN_RATIO * rules.rate_hz:
        level = Level.FAULT if rate < RATE_FAULT_RATIO * rules.rate_hz else Level.WARN
        out.append(Finding(None, level, Code.SLOW,
                           f"the board delivered {rate:.0f} Hz of the {rules.rate_hz} Hz asked: it cannot keep "
                           "up; ask a lower rate"))
    if link.board_resets or link.disconnects:
        out.append(Finding(None, Level.FAULT, Code.RESETS,
                           f"the board reset {link.board_resets} times and left the port {link.disconnects} times "
                           "during the check: check its USB cable and power"))
    if link.crc_errors:
        out.append(Finding(None, Level.WARN, Code.CRC_ERRORS,
                           f"{link.crc_errors} frames with a bad CRC on the USB link: try another cable or port"))
    return out


def judge(stats: CheckStats, rules: CheckRules) -> Verdict:
    """Every finding of a check: the link's first, then each encoder's, worst first within each."""
    findings = _link_findings(stats, rules)
    if stats.samples:
        for e in stats.encoders:
            findings += sorted(_encoder_findings(e, rules), key=lambda f: -f.level)
    return Verdict(tuple(findings))
