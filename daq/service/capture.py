"""The pure logic of a capture: is the arm still, is the tag right, what next.

Nothing here touches a port, a socket or a database: the daemon hands in the
readings it holds and the poses already taken, and gets back a stable reading
(or why there is none, :class:`Unsettled` with its code), a checked plate hole
(or a :class:`CaptureRefused` that says what is wrong with the tag), the
capture's decision (:func:`decide_capture`: one :class:`CaptureDecision` with
its code), and suggestions for the next poses.

A reading is anything with the attributes of :class:`daq.enc3.link_stats.Reading`
that are used here: ``counts``, ``words``, ``valid``, ``reasons``,
``warnings``, ``t_us``, ``host_utc`` and ``host_monotonic_s``.
"""

from __future__ import annotations

import itertools
import math
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, Literal, Protocol

import numpy as np

from armcal.errors import CaptureRefused, InputError, Refusal, Remedy
from calibrate.arm import ArmModel
from calibrate.encoder_model import EncoderTerms
from calibrate.ik import ELBOWS
from calibrate.kinematics import float3, int3
from calibrate.readiness import calibration_readiness
from calibrate.station import Plate, PlateHole, StationConfig, all_holes, plate_hole

MIN_WINDOW_READINGS = 3

Tag = tuple[str, float, str]  # (hole label, height_mm, elbow)
TakenTag = tuple[str, float, str, int]  # (hole label, height_mm, elbow, pose id)


# ------------------------------------------------------------ stable reading


@dataclass(frozen=True)
class StableReading:
    """The median of a settled window of readings.

    ``counts`` are the per-joint (low) medians, so each is a count the
    encoder really read; ``words`` are, per joint, the raw word of a reading
    in the window whose count is that median.  ``t_us``, ``host_utc`` and
    ``host_monotonic_s`` are those of the window's last reading.
    """

    counts: tuple[int, int, int]
    words: tuple[int, int, int]
    window_n: int
    spread_counts: int
    t_us: int
    host_utc: str
    host_monotonic_s: float
    joint_spreads_counts: tuple[int, int, int] = (0, 0, 0)  # per joint: max - min in the window
    joint_sd_counts: tuple[float, float, float] = (0.0, 0.0, 0.0)  # per joint: standard deviation in the window


def _circular_offsets(values: np.ndarray, counts_per_turn: int) -> np.ndarray:
    """Counts of one joint as offsets from its first value, across the 1023 -> 0 wrap."""
    half = counts_per_turn // 2
    return (values - values[0] + half) % counts_per_turn - half


class WindowReading(Protocol):
    """What :func:`stable_reading` reads of a reading (a :class:`daq.enc3.link_stats.Reading` has it)."""

    @property
    def counts(self) -> tuple[int, int, int]: ...
    @property
    def words(self) -> tuple[int, int, int]: ...
    @property
    def valid(self) -> tuple[bool, bool, bool]: ...
    @property
    def reasons(self) -> tuple[str | None, str | None, str | None]: ...
    @property
    def warnings(self) -> tuple[bool, bool, bool]: ...
    @property
    def t_us(self) -> int: ...
    @property
    def host_utc(self) -> str: ...
    @property
    def host_monotonic_s(self) -> float: ...


class UnsettledCode(StrEnum):
    """Why there is no stable reading, as a code a program branches on."""

    NO_READINGS = "no_readings"  # nothing from the board yet
    STALE = "stale"  # no reading lately (or none since the link was restored)
    SHORT = "short"  # the readings do not cover the settle window yet
    INTERRUPTED = "interrupted"  # a gap in the stream inside the window
    FEW = "few"  # too few readings in the window
    INVALID = "invalid"  # an encoder's status said a reading is invalid
    MAGNET = "magnet"  # an encoder reports its magnet moving
    MOVED = "moved"  # a joint's counts spread past the tolerance


@dataclass(frozen=True)
class Unsettled:
    """Why there is no stable reading: its ``code`` and the sentence a person reads (``str()``)."""

    code: UnsettledCode
    message: str

    def __str__(self) -> str:
        return self.message


@dataclass(frozen=True)
class SettleRule:
    """How :func:`stable_reading` judges a window (see its parameters)."""

    settle_s: float
    tolerance_counts: int = 1
    max_gap_s: float = 0.25
    counts_per_turn: int = 1024
    fresh_after_s: float | None = None
    min_readings: int = MIN_WINDOW_READINGS


def stable_reading(
    readings: Sequence[WindowReading],
    now_s: float,
    settle_s: float,
    *,
    tolerance_counts: int = 1,
    max_gap_s: float = 0.25,
    counts_per_turn: int = 1024,
    fresh_after_s: float | None = None,
    min_readings: int = MIN_WINDOW_READINGS,
) -> StableReading | Unsettled:
    """The stable reading over the last ``settle_s`` seconds, or why there is none.

    The window is enforced in time and in count: fresh readings must cover
    the whole ``settle_s`` before the last reading (one at or before its
    start, none further apart than ``max_gap_s``), the last within
    ``max_gap_s`` of ``now_s``, and at least ``min_readings`` of them must
    fall inside it.  The reading at or before the start is judged with them
    (valid, within the spread): a gap the board dropped samples into never
    shortens the span judged to less than ``settle_s``.  The window ends at
    the last reading, not at ``now_s``: a host that is late with its readings
    still judges a whole ``settle_s`` of them, never only the part of the
    window its readings have reached.
    Readings received at or before ``fresh_after_s`` (the moment the link
    was lost, restored or the board reset) never count.

    Parameters
    ----------
    readings : sequence of WindowReading
        Recent readings in arrival order (host monotonic clock).
    now_s : float
        The host monotonic time of the judgement, seconds (the last reading
        must be within ``max_gap_s`` of it).
    settle_s : float
        Length of the settle window, seconds.
    tolerance_counts : int
        Largest spread (max - min) of a joint's counts inside the window.
    max_gap_s : float
        Largest time without a reading, inside the window or before
        ``now_s``, that still counts as a continuous stream.
    counts_per_turn : int
        Encoder resolution (wrap of the counts).
    fresh_after_s : float, optional
        Host monotonic time of the last break in the stream (disconnect,
        stall, reconnect, board reset); only readings received after it count.
    min_readings : int
        Fewest readings the window must hold (the daemon asks for half of
        what its rate promises).

    Returns
    -------
    StableReading or Unsettled
        The median of the window when every reading in it has three valid
        words, no magnet-movement warning and counts within
        ``tolerance_counts``; otherwise why not, with its code.
    """
    rule = SettleRule(settle_s, tolerance_counts, max_gap_s, counts_per_turn, fresh_after_s, min_readings)
    found = _settle_window(readings, now_s, rule)
    if isinstance(found, Unsettled):
        return found
    judged, window = found
    return _judge_encoders(judged) or _median_of(judged, window, rule)


def _settle_window(readings: Sequence[WindowReading], now_s: float,
                   rule: SettleRule) -> tuple[list[WindowReading], list[WindowReading]] | Unsettled:
    """The readings judged (the window's, and the one at or before its start) and the window's own;
    or why the stream does not cover the window."""
    settle_s, max_gap_s = rule.settle_s, rule.max_gap_s
    if not readings:
        return Unsettled(UnsettledCode.NO_READINGS, "no readings from the board yet")
    since = ""
    if rule.fresh_after_s is not None:
        since = " since the link was restored"
        fresh_after_s = rule.fresh_after_s
        readings = [r for r in readings if r.host_monotonic_s > fresh_after_s]
        if not readings:
            quiet = now_s - fresh_after_s
            return Unsettled(UnsettledCode.STALE, f"no reading from the board{since} ({quiet:.1f} s ago)")
    last = readings[-1]
    if now_s - last.host_monotonic_s > max_gap_s:
        return Unsettled(UnsettledCode.STALE, f"no reading from the board for {now_s - last.host_monotonic_s:.1f} s")
    start = last.host_monotonic_s - settle_s
    if readings[0].host_monotonic_s > start:
        have = last.host_monotonic_s - readings[0].host_monotonic_s  # the span the window measures
        return Unsettled(UnsettledCode.SHORT,
                         f"only {have:.2f} s of readings{since} so far (settle window {settle_s:g} s)")
    # the reading the window starts from: the last one at or before its start; it is judged with
    # the window (valid, no magnet warning, within the spread), so that a gap the board dropped
    # samples into never shortens the span judged to less than settle_s
    first = max(i for i, r in enumerate(readings) if r.host_monotonic_s <= start)
    judged = list(readings[first:])
    window = [r for r in judged if r.host_monotonic_s >= start]
    times = [r.host_monotonic_s for r in judged] + [now_s]
    gap = max(b - a for a, b in itertools.pairwise(times))
    if gap > max_gap_s:
        return Unsettled(UnsettledCode.INTERRUPTED,
                         f"the stream was interrupted for {gap:.2f} s inside the settle window")
    need = max(MIN_WINDOW_READINGS, int(rule.min_readings))
    if len(window) < need:
        return Unsettled(UnsettledCode.FEW,
                         f"only {len(window)} readings in the {settle_s:g} s settle window (need {need})")
    return judged, window


def _judge_encoders(judged: Sequence[WindowReading]) -> Unsettled | None:
    """Why the encoders' own status refuses the window (an invalid word, a magnet moving), or None."""
    for j in range(3):
        bad = [r.reasons[j] or "invalid" for r in judged if not r.valid[j]]
        if bad:
            return Unsettled(UnsettledCode.INVALID, f"joint {j + 1} encoder reading invalid ({bad[-1]}) in "
                                                    f"{len(bad)} of {len(judged)} readings")
    for j in range(3):
        if any(r.warnings[j] for r in judged):
            return Unsettled(UnsettledCode.MAGNET,
                             f"joint {j + 1} encoder reports the magnet moving (MagINC/MagDEC)")
    return None


def _median_of(judged: Sequence[WindowReading], window: Sequence[WindowReading],
               rule: SettleRule) -> StableReading | Unsettled:
    """The window's median reading, or the joint that moved past the tolerance."""
    before = len(judged) - len(window)  # 1 when the start's reading is before the window, else 0
    counts = np.array([r.counts for r in judged], dtype=int)
    medians: list[int] = []
    words: list[int] = []
    spreads: list[int] = []
    sds: list[float] = []
    for j in range(3):
        off = _circular_offsets(counts[:, j], rule.counts_per_turn)
        s = int(off.max() - off.min())
        spreads.append(s)
        mine = off[before:]  # the window's own readings: their scatter and median
        sds.append(float(np.std(mine, ddof=1)) if len(mine) > 1 else 0.0)
        if s > rule.tolerance_counts:
            deg = s * 360.0 / rule.counts_per_turn
            return Unsettled(UnsettledCode.MOVED,
                             f"joint {j + 1} moved {s} counts ({deg:.2f} deg) within {rule.settle_s:g} s")
        k = int(np.argsort(mine, kind="stable")[(len(mine) - 1) // 2])  # low median, a real reading
        medians.append(int(counts[before + k, j]))
        words.append(int(window[k].words[j]))
    last = judged[-1]
    return StableReading(
        counts=int3(medians), words=int3(words), window_n=len(window), spread_counts=max(spreads),
        t_us=int(last.t_us), host_utc=str(last.host_utc), host_monotonic_s=float(last.host_monotonic_s),
        joint_spreads_counts=int3(spreads), joint_sd_counts=float3(sds),
    )


# ------------------------------------------------------- a reading's age


# ---------------------------------------------------------------- the tag

_HEIGHT_RE = re.compile(r"^([+-]?[0-9]+(?:\.[0-9]*)?)(?:mm)?$", re.IGNORECASE | re.ASCII)


def parse_tag(text: str) -> tuple[str, float, str | None]:
    """Parse an operator's tag such as ``"C7 40"`` or ``"C7 40 down"``.

    Returns
    -------
    (hole_label, height_mm, elbow or None)

    Raises
    ------
    InputError
        When the text is not ``HOLE HEIGHT [up|down]``.
    """
    parts = text.split()
    if len(parts) not in (2, 3):
        raise InputError(f"{text.strip()!r} is not a tag: type a hole and a height, like 'C7 40' or 'C7 40 down'")
    m = _HEIGHT_RE.match(parts[1])
    if not m:
        raise InputError(f"height {parts[1]!r} is not a number of millimetres (like 0, 40 or 80)")
    elbow = None
    if len(parts) == 3:
        elbow = parts[2].lower()
        if elbow not in ELBOWS:
            raise InputError(f"elbow {parts[2]!r} is not 'up' or 'down'")
    return parts[0].upper(), float(m.group(1)), elbow


def check_tag(plate: Plate, hole: str, height_mm: float, elbow: str | None,
              taken: Iterable[Tag | TakenTag]) -> PlateHole:
    """Check a tag before anything is measured or stored.

    Parameters
    ----------
    plate : Plate
        The plate's geometry and heights.
    hole, height_mm : str, float
        What the operator named.
    elbow : {"up", "down"} or None
        The elbow configuration if already known (None: checked later).
    taken : iterable of (hole, height_mm, elbow) or (hole, height_mm, elbow, pose id)
        The poses of the station that are not excluded (every session).

    Returns
    -------
    PlateHole

    Raises
    ------
    CaptureRefused
        The hole is not on the plate, the height is not one the plate can
        have, or the same hole, height and elbow were already captured: a
        capture refused for its tag.
    """
    try:
        target = plate_hole(plate, hole, height_mm)
    except InputError as err:
        raise CaptureRefused(err.fact, remedy=err.remedy) from err
    if elbow is not None:
        if elbow not in ELBOWS:
            raise CaptureRefused(f"elbow {elbow!r} is not 'up' or 'down'")
        check_not_taken(target, elbow, taken)
    return target


def check_not_taken(target: PlateHole, elbow: str, taken: Iterable[Tag | TakenTag]) -> None:
    """Refuse a hole already captured at this height and elbow at this station.

    ``taken`` holds (hole, height_mm, elbow) tags, or (hole, height_mm, elbow,
    pose id) when the poses are known.

    Raises
    ------
    CaptureRefused
        With ``detail`` ``{"reason": Refusal.DUPLICATE, "pose_id": id or None,
        "hole", "height_mm", "elbow"}``: the caller words the remedy (exclude
        that pose, or repeat it on purpose) in its own terms.
    """
    for label, h, e, *rest in taken:
        if label == target.label and abs(float(h) - target.height_mm) < 1e-9 and e == elbow:
            pose_id = rest[0] if rest else None
            which = f" as pose {pose_id}" if pose_id is not None else ""
            raise CaptureRefused(
                f"{target.label} at {target.height_mm:g} mm with the elbow {elbow} is already captured "
                f"at this station{which}: take another hole, the other elbow or height, exclude the earlier "
                f"pose, or repeat it on purpose",
                {"reason": Refusal.DUPLICATE, "pose_id": pose_id, "hole": target.label,
                 "height_mm": target.height_mm, "elbow": elbow},
            )


@dataclass(frozen=True)
class HoleMatch:
    """A plate hole and the predicted tip's distance from it."""

    hole: PlateHole
    distance_m: float

    def describe(self) -> str:
        return f"{self.hole.label} at {self.hole.height_mm:g} mm ({self.distance_m * 1e3:.1f} mm away)"


def nearest_holes(plate: Plate, tip_m: Sequence[float]) -> list[HoleMatch]:
    """The hole nearest the tip at each plate height, nearest first."""
    x, y, z = (float(v) for v in tip_m)
    ci = int(np.clip(round((x - plate.origin_x_m) / plate.pitch_m), 0, len(plate.columns) - 1))
    ri = int(np.clip(round((y - plate.origin_y_m) / plate.pitch_m), 0, plate.rows - 1))
    label = f"{plate.columns[ci]}{ri + 1}"
    out = []
    for h in plate.heights_mm:
        hole = plate_hole(plate, label, h)
        out.append(HoleMatch(hole, math.dist((x, y, z), hole.position_m)))
    return sorted(out, key=lambda m: m.distance_m)


@dataclass(frozen=True)
class PositionCheck:
    """Where the tip is predicted to be, against the hole the operator named."""

    tip_m: tuple[float, float, float]
    named: PlateHole
    distance_m: float
    tolerance_m: float
    nearest: tuple[HoleMatch, ...]  # one per plate height, nearest first
    model: str  # "calibration N" or "nominal"
    margin_m: float = math.inf  # refuse when another hole is nearer than the named one by more

    @property
    def other_is_nearer(self) -> bool:
        """Another hole is nearer the tip than the named one, by more than ``margin_m``."""
        h = self.likely.hole
        other = (h.label, h.height_mm) != (self.named.label, self.named.height_mm)
        return other and self.distance_m - self.likely.distance_m > self.margin_m

    @property
    def ok(self) -> bool:
        return self.distance_m <= self.tolerance_m and not self.other_is_nearer

    @property
    def likely(self) -> HoleMatch:
        return self.nearest[0]

    def message(self) -> str:
        """Why the tag was refused, and what the arm's position suggests."""
        named = f"{self.named.label} at {self.named.height_mm:g} mm"
        if self.distance_m <= self.tolerance_m:  # refused only because another hole is clearly nearer
            why = (
                f"{self.model} model: more than {self.margin_m * 1e3:g} mm farther than from "
                f"{self.likely.hole.label} at {self.likely.hole.height_mm:g} mm"
            )
        else:
            why = f"tolerance {self.tolerance_m * 1e3:.1f} mm, {self.model} model"
        text = (
            f"the tip is {self.distance_m * 1e3:.1f} mm from {named} ({why}): it is most likely "
            f"{self.likely.describe()}"
        )
        lh = self.likely.hole.height_mm
        if lh < self.named.height_mm:
            text += f"; is a gauge block missing (plate at {lh:g} mm, not {self.named.height_mm:g} mm)?"
        elif lh > self.named.height_mm:
            text += f"; is an extra gauge block under the plate (at {lh:g} mm, not {self.named.height_mm:g} mm)?"
        return text


def check_position(
    station: StationConfig,
    params15: np.ndarray,
    counts: Sequence[int],
    named: PlateHole,
    tolerance_m: float,
    model: str = "nominal",
    margin_m: float = math.inf,
    encoder: EncoderTerms | None = None,
) -> PositionCheck:
    """Predict the tip from ``counts`` with ``params15`` (and the calibration's ``encoder`` terms)
    and compare it with ``named``.

    The tag is accepted (``ok``) when the predicted tip is within
    ``tolerance_m`` of the named hole and no other hole is nearer to it than
    the named one by more than ``margin_m``.  The second test catches a
    neighbouring hole (one pitch away) that the wide tolerance of the
    uncalibrated arm would let through.

    Parameters
    ----------
    station : StationConfig
        Plate geometry and encoder signs and resolution.
    params15 : ndarray, shape (15,)
        The active calibration's parameters, or the nominal ones.
    counts : sequence of 3 int
        The stable reading's counts.
    named : PlateHole
        The hole the operator named.
    tolerance_m : float
        Largest distance between prediction and hole accepted as a match.
    model : str
        Name of the model used, for the message.
    margin_m : float
        How much nearer another hole must be than the named one for the
        tag to be refused even inside the tolerance (default: never).
    """
    tip = ArmModel.of(params15, station, encoder).tip_m(np.asarray(counts, float).reshape(3))
    tip_t = (float(tip[0]), float(tip[1]), float(tip[2]))
    return PositionCheck(
        tip_m=tip_t,
        named=named,
        distance_m=math.dist(tip_t, named.position_m),
        tolerance_m=float(tolerance_m),
        nearest=tuple(nearest_holes(station.plate, tip_t)),
        model=model,
        margin_m=float(margin_m),
    )


# ------------------------------------------------------------ capture plan


class CaptureCode(StrEnum):
    """What :func:`decide_capture` decided: store it, store it as forced, or refuse it and why."""

    ACCEPTED = "accepted"  # every check passed
    FORCED = "forced"  # a check failed and the capture was forced: stored, with what failed
    ELBOW = Refusal.ELBOW.value  # the readings show the other elbow than the tag's
    DUPLICATE = Refusal.DUPLICATE.value  # the location is already captured at this station
    POSITION = Refusal.POSITION.value  # the tip is not at the tagged hole


@dataclass(frozen=True)
class CaptureFacts:
    """What a capture is decided from, all of it measured or looked up before the decision."""

    target: PlateHole  # the tagged hole (checked by check_tag)
    elbow_tagged: str | None  # the elbow the tag names, or None
    elbow_seen: Literal["up", "down"]  # the elbow the stable reading shows
    force: bool  # store it even when a check fails (recorded as forced)
    taken: Sequence[Tag | TakenTag]  # the station's poses this one must not repeat
    position: PositionCheck  # the predicted tip against the tagged hole


@dataclass(frozen=True)
class CaptureDecision:
    """One capture's decision: its ``code``, the elbow it is stored with, what failed and was
    forced, and for a refusal its words, detail and remedy (:meth:`refused`)."""

    code: CaptureCode
    elbow: Literal["up", "down"]
    forced: tuple[str, ...] = ()
    message: str = ""
    detail: dict[str, object] = field(default_factory=dict)
    remedy: Remedy | None = None

    @property
    def stored(self) -> bool:
        return self.code in (CaptureCode.ACCEPTED, CaptureCode.FORCED)

    def refused(self) -> CaptureRefused:
        """The refusal the daemon answers with (only for a decision that does not store)."""
        if self.stored:
            raise ValueError(f"a capture decided {self.code} is not refused")
        return CaptureRefused(self.message, dict(self.detail), remedy=self.remedy)


def likely_hole(check: PositionCheck) -> dict[str, object]:
    """The hole the tip most likely is at, as a refusal's and a reply's ``likely``."""
    return {"hole": check.likely.hole.label, "height_mm": check.likely.hole.height_mm,
            "distance_mm": round(check.likely.distance_m * 1e3, 2)}


def decide_capture(facts: CaptureFacts) -> CaptureDecision:
    """Store or refuse a capture, from its facts: the elbow, then a repeat, then the position.

    A failed check refuses the capture, unless it is forced: then the capture is
    stored and the decision lists every check that failed.  Pure: the daemon
    measures, looks up and stores; this only decides.
    """
    forced: list[str] = []
    seen, tagged = facts.elbow_seen, facts.elbow_tagged
    if tagged is not None and tagged != seen:
        msg = f"the arm is elbow {seen}, not elbow {tagged} as tagged"
        if not facts.force:
            return CaptureDecision(CaptureCode.ELBOW, seen, message=msg,
                                   detail={"reason": Refusal.ELBOW, "elbow_seen": seen}, remedy=Remedy.FORCE)
        forced.append(msg)
    elbow: Literal["up", "down"] = "up" if (tagged or seen) == "up" else "down"
    target = facts.target
    try:
        check_not_taken(target, elbow, facts.taken)
    except CaptureRefused as dup:
        if not facts.force:
            return CaptureDecision(CaptureCode.DUPLICATE, elbow, message=dup.fact, detail=dup.detail,
                                   remedy=dup.remedy)
        forced.append(f"repeats {target.label} at {target.height_mm:g} mm, elbow {elbow}, on purpose")
    check = facts.position
    if not check.ok:
        if not facts.force:
            return CaptureDecision(
                CaptureCode.POSITION, elbow, message=check.message(), remedy=Remedy.FORCE,
                detail={"reason": Refusal.POSITION, "likely": likely_hole(check),
                        "distance_mm": round(check.distance_m * 1e3, 2)})
        forced.append(check.message())
    return CaptureDecision(CaptureCode.FORCED if forced else CaptureCode.ACCEPTED, elbow, tuple(forced))


def calibration_possible(n_poses: int) -> bool:
    """Whether enough poses are stored for a calibration (:func:`calibrate.readiness.calibration_readiness`)."""
    return calibration_readiness(n_poses).ok


@dataclass(frozen=True)
class Suggestion:
    """A pose worth taking next, and why."""

    hole: str
    height_mm: float
    elbow: str
    why: str

    def tag(self) -> str:
        return f"{self.hole} {self.height_mm:g} {self.elbow}"


def suggest_next(station: StationConfig, taken: Sequence[Tag], n: int = 5) -> list[Suggestion]:
    """Which poses to take next for a well-determined fit.

    Greedy: each suggestion goes to the (height, elbow) combination with the
    fewest poses so far (so every height and both elbows fill up evenly),
    at the hole farthest from every hole already taken or suggested (so the
    poses spread over the whole plate, corners first).

    Parameters
    ----------
    station : StationConfig
        The plate.
    taken : sequence of (hole, height_mm, elbow)
        Poses of the session (not undone).
    n : int
        How many suggestions.

    Returns
    -------
    list of Suggestion
    """
    plate = station.plate
    holes = all_holes(plate, plate.heights_mm[0])
    xy = np.array([(h.x_m, h.y_m) for h in holes])
    index = {h.label: i for i, h in enumerate(holes)}
    cells = [(float(h), e) for h in plate.heights_mm for e in ELBOWS]
    count = dict.fromkeys(cells, 0)
    used: dict[tuple[float, str], set[str]] = {c: set() for c in cells}
    points: list[int] = []
    for label, h, e in taken:
        key = (float(h), e)
        if key in count:
            count[key] += 1
            used[key].add(label)
        if label in index:
            points.append(index[label])
    centre = xy.mean(axis=0)
    out: list[Suggestion] = []
    for _ in range(n):
        cell = min(cells, key=lambda c: count[c])  # first of the least filled, in plate order
        if points:
            d = np.min(np.linalg.norm(xy[:, None, :] - xy[None, points, :], axis=2), axis=1)
        else:
            d = np.linalg.norm(xy - centre, axis=1)
        d = np.where([h.label in used[cell] for h in holes], -1.0, d)
        k = int(np.argmax(d))
        why = (
            f"{count[cell]} pose(s) so far at {cell[0]:g} mm with the elbow {cell[1]}; "
            f"{d[k] * 1e3:.0f} mm from the nearest hole taken"
            if points
            else "no pose yet; a corner of the plate"
        )
        out.append(Suggestion(holes[k].label, cell[0], cell[1], why))
        count[cell] += 1
        used[cell].add(holes[k].label)
        points.append(k)
    return out


# ------------------------------------------------------- verification plan


def verification_plan(station: StationConfig, weak: Sequence[tuple[str, float]] = ()) -> list[Suggestion]:
    """The poses of a verification: locations spread over the plate and its heights, both elbows,
    and the locations ``weak`` (hole, height_mm) where the calibration predicts its length error
    largest (:func:`calibrate.worst_case.weak_locations`: the model knows where it is weak).

    The four plate corners are each taken at the lowest and the highest plate
    height, so that opposite corners at opposite heights give the four long
    space diagonals (the longest lengths the plate offers); the centre hole
    and the middle of each edge are taken at the middle height.  Every
    location is to be taken with the elbow up and with it down, which gives
    the articulation test its pairs.  Pure: the same plan for the same plate.

    Returns
    -------
    list of Suggestion
        Location by location, elbow up then down.
    """
    plate = station.plate
    heights = sorted(float(h) for h in plate.heights_mm)
    low, high, mid = heights[0], heights[-1], heights[len(heights) // 2]
    first, last = plate.columns[0], plate.columns[-1]
    centre_col = plate.columns[(len(plate.columns) - 1) // 2]
    centre_row = (plate.rows + 1) // 2
    corners = [f"{first}1", f"{last}{plate.rows}", f"{last}1", f"{first}{plate.rows}"]
    opposite = {corners[0]: corners[1], corners[1]: corners[0], corners[2]: corners[3], corners[3]: corners[2]}
    locations: list[tuple[str, float, str]] = []
    for corner in corners:
        for h in (low, high) if high != low else (low,):
            other_h = high if h == low else low
            locations.append((corner, h, f"corner; long diagonal to {opposite[corner]} at {other_h:g} mm"))
    middles = [(f"{centre_col}{centre_row}", "centre of the plate"),
               (f"{first}{centre_row}", "middle of an edge"), (f"{last}{centre_row}", "middle of an edge"),
               (f"{centre_col}1", "middle of an edge"), (f"{centre_col}{plate.rows}", "middle of an edge")]
    for label, why in middles:
        locations.append((label, mid, why))
    for label, h in weak:
        locations.append((label, float(h), "the calibration predicts its lengths worst here"))
    seen: set[tuple[str, float]] = set()
    plan: list[Suggestion] = []
    for label, h, why in locations:
        if (label, h) in seen:  # a very small plate: corners and middles coincide
            continue
        seen.add((label, h))
        for elbow in ELBOWS:
            plan.append(Suggestion(label, h, elbow, why))
    return plan


def plan_remaining(plan: Sequence[Suggestion], taken: Iterable[Tag]) -> list[Suggestion]:
    """The steps of ``plan`` not yet taken (hole, height and elbow all matching)."""
    done = {(label, round(float(h), 6), e) for label, h, e in taken}
    return [s for s in plan if (s.hole, round(s.height_mm, 6), s.elbow) not in done]


# ------------------------------------------------------------ a bar's seatings

#: how far (mm) the tip may be from where a bar position puts the end it names: the bar stands where
#: the operator put it, by hand, within this of the drawn position (docs/verification.md); its two ends
#: are 200 mm or more apart, so a seating in the other end, or another position, is refused
SEAT_TOLERANCE_MM = 25.0


@dataclass(frozen=True)
class SeatTarget:
    """Where a seating should be: one end of a configured bar in one of its positions."""

    artefact: str
    position: str
    end: Literal["A", "B"]
    end_m: tuple[float, float, float]


def seat_target(station: StationConfig, artefact: Any, position_name: str, end: Literal["A", "B"]) -> SeatTarget:
    """The end ``end`` of ``artefact`` (an :class:`calibrate.artefact.ArtefactConfig`) in the named
    position; InputError naming the positions or why the bar does not fit."""
    from calibrate.artefact import ENDS, end_points_m, position

    try:
        pos = position(position_name)
        ends = end_points_m(station, pos, artefact.length_mm)
    except ValueError as err:
        raise InputError(str(err)) from None
    return SeatTarget(artefact.name, pos.name, end, ends[ENDS.index(end)])


def seat_problem(station: StationConfig, params15: np.ndarray, counts: Sequence[int], target: SeatTarget,
                 tolerance_m: float, encoder: EncoderTerms | None = None
                 ) -> tuple[tuple[float, float, float], float, str | None]:
    """(predicted tip, its distance from the target's end, why it is refused or None); the tip with the
    calibration's ``encoder`` terms, if any."""
    tip = ArmModel.of(params15, station, encoder).tip_m(np.asarray(counts, float).reshape(3))
    tip_t = (float(tip[0]), float(tip[1]), float(tip[2]))
    d = math.dist(tip_t, target.end_m)
    if d <= tolerance_m:
        return tip_t, d, None
    return tip_t, d, (f"the tip is {d * 1e3:.1f} mm from where position {target.position} puts end {target.end} of "
                      f"{target.artefact} (tolerance {tolerance_m * 1e3:g} mm): another end, another position, "
                      "or the bar not where the position draws it")
