"""The interim check between calibrations (``armcal check``): five named plate holes, or a
calibrated bar in three positions, judged against control limits from the station's own history
(:mod:`calibrate.control`).

The operator takes the five check locations (:func:`check_locations`: the
four corners, two at the lowest and two at the highest height, and the
centre at the middle height; one elbow is enough) as verification poses in
one session, ``armcal capture --verify`` (a few minutes); the check measures
them with the calibration in service, and its value is the RMS of their
distances from their holes' centres (mm): a zero that moves shows in the
positions in full, where lengths between the points, which a rotation keeps,
may hide it.  The checks made with the calibration in
service are its chart: the first five set the limits, every later one is
judged (Shewhart and EWMA).  Each check is stored (table ``checks``) with its
verdict; one out of control is a line for the journal, a banner on the web
console and a note on the next certificate.

The bar check (:func:`run_bar_check`): a configured bar's two ends probed in
three positions of :data:`calibrate.artefact.POSITIONS` (:data:`BAR_CHECK_POSITIONS`:
along x, along y, and a space diagonal) in one session, ``armcal capture
--verify --artefact NAME --position P --end A|B``; its value is the RMS of the
positions' length errors E (mm).  Its checks are a chart of their own (kind
``bar``), under the same rules.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from calibrate.artefact import ArtefactConfig
from calibrate.control import ControlVerdict, chart_series
from calibrate.errors import InputError, Remedy
from calibrate.mpe import VerificationConfig
from calibrate.station import StationConfig
from calibrate.verification import make_points
from daq.store.storage import Store, StoredPose

#: a check needs this many of its five locations (three give three lengths in two directions)
MIN_LOCATIONS = 3
#: the bar check's positions: three directions, x, y and rising through the volume
BAR_CHECK_POSITIONS = ("P1", "P2", "P4")
#: a bar check needs this many positions with both ends probed
MIN_BAR_POSITIONS = 3


def check_locations(station: StationConfig) -> list[tuple[str, float]]:
    """The five check locations (hole, height_mm): opposite corners at opposite heights (the long
    space diagonals) and the centre at the middle height."""
    p = station.plate
    heights = sorted(float(h) for h in p.heights_mm)
    low, high, mid = heights[0], heights[-1], heights[len(heights) // 2]
    first, last = p.columns[0], p.columns[-1]
    centre = f"{p.columns[(len(p.columns) - 1) // 2]}{(p.rows + 1) // 2}"
    return [(f"{first}1", low), (f"{last}{p.rows}", high), (f"{last}1", high), (f"{first}{p.rows}", low),
            (centre, mid)]


@dataclass(frozen=True)
class CheckResult:
    """One interim check and its verdict."""

    check_id: int
    calibration_id: int
    session_id: int
    n_points: int
    locations: tuple[str, ...]
    value_mm: float  # the RMS of the check points' distances from their holes' centres
    worst: str  # the point farthest from its hole
    verdict: ControlVerdict
    kind: Literal["plate", "bar"] = "plate"  # five plate holes, or a bar in three positions (value: RMS of E)
    by: str | None = None  # who ran it: the CLI's --by or login, the web console's token's login

    def to_dict(self) -> dict[str, object]:
        return {"check_id": self.check_id, "calibration_id": self.calibration_id, "session_id": self.session_id,
                "kind": self.kind, "n_points": self.n_points, "locations": list(self.locations),
                "value_mm": self.value_mm, "worst": self.worst, "verdict": self.verdict.to_dict(), "by": self.by}

    def journal_line(self) -> str:
        what = "" if self.kind == "plate" else " (the bar)"
        return (f"interim check {self.check_id}{what} of calibration {self.calibration_id} (session "
                f"{self.session_id}): {self.verdict.words()}; worst {self.worst}")


def _check_poses(store: Store, station: StationConfig, session_id: int | None) -> tuple[int, list[StoredPose]]:
    wanted = {(h, z) for h, z in check_locations(station)}
    by_session: dict[int, list[StoredPose]] = {}
    for p in store.poses.rows(purpose="verification"):
        if p.session_id is not None and p.hole is not None and (p.hole, p.height_mm) in wanted:
            by_session.setdefault(p.session_id, []).append(p)
    names = ", ".join(f"{h} @ {z:g} mm" for h, z in sorted(wanted))
    if session_id is None:
        usable = [s for s, ps in by_session.items() if len({(p.hole, p.height_mm) for p in ps}) >= MIN_LOCATIONS]
        if not usable:
            raise InputError(f"no session holds verification poses at {MIN_LOCATIONS} of the check locations "
                             f"({names})", remedy=Remedy.VERIFICATION_POSES)
        session_id = max(usable)
    poses = by_session.get(session_id, [])
    if len({(p.hole, p.height_mm) for p in poses}) < MIN_LOCATIONS:
        raise InputError(f"session {session_id} holds verification poses at {len({(p.hole, p.height_mm) for p in poses})} "
                         f"of the check locations; a check needs {MIN_LOCATIONS} of {names}")
    return session_id, poses


def run_check(store: Store, station: StationConfig, session_id: int | None = None,
              by: str | None = None) -> CheckResult:
    """Measure the check locations of a session (default: the latest one holding them) with the
    calibration in service, judge the value against the chart of its earlier checks, store it
    (``by``: who ran it, stored with it).

    Raises
    ------
    InputError
        No calibration in service, or no session with enough check locations.
    """
    from daq.nightly.verify import arm_of

    active = store.calibrations.active()
    if active is None:
        raise InputError("no calibration in service: an interim check watches the calibration in service")
    sid, poses = _check_poses(store, station, session_id)
    counts = np.array([p.counts for p in poses], float)
    nominal = np.array([p.position_m for p in poses], float)
    pts = make_points(counts, nominal, arm_of(active, station), [p.id for p in poses],
                      [p.hole for p in poses], [p.height_mm for p in poses], [p.elbow for p in poses])
    dev = np.linalg.norm(np.array([q.measured_m for q in pts]) - nominal, axis=1) * 1e3
    value = float(np.sqrt(np.mean(dev**2)))
    k = int(np.argmax(dev))
    worst = f"{pts[k].describe_short()} {dev[k]:.3f} mm from its hole"
    history = [c.value_mm for c in store.checks.rows(calibration_id=active.id) if c.kind == "plate"]
    verdict = chart_series([*history, value])[-1]
    locations = tuple(sorted({p.describe_short() for p in pts}))
    result = CheckResult(0, active.id, sid, len(pts), locations, value, worst, verdict, by=by)
    cid = store.checks.add(result.to_dict(), active.id, sid, "plate", value, verdict.in_control)
    return dataclasses.replace(result, check_id=cid)


def chart_of(store: Store, calibration_id: int, kind: str = "plate") -> list[tuple[str, ControlVerdict]]:
    """(date, verdict) of every check of one kind made with a calibration: what the report and the web
    page draw."""
    checks = [c for c in store.checks.rows(calibration_id=calibration_id) if c.kind == kind]
    verdicts = chart_series([c.value_mm for c in checks])
    return [(c.created_utc, v) for c, v in zip(checks, verdicts)]


def out_of_control_since(store: Store, calibration_id: int) -> list[str]:
    """The journal lines of the checks of a calibration that were out of control (for a banner, a
    certificate's note)."""
    return [f"check {c.id} on {c.created_utc[:10]}: {c.result.get('verdict', {}).get('words', '')}"
            for c in store.checks.rows(calibration_id=calibration_id) if not c.in_control]


def _bar_check_poses(store: Store, station: StationConfig, artefact: ArtefactConfig,
                     session_id: int | None) -> tuple[int, list[StoredPose]]:
    """(session, its seatings of ``artefact`` in the check's positions, :data:`BAR_CHECK_POSITIONS`):
    the given session, or the latest one whose seatings hold :data:`MIN_BAR_POSITIONS` of them with
    both ends.  Seatings in other positions (a whole bar test's) are not the check's."""
    from daq.nightly.verify import verification_poses

    by_session: dict[int, list[StoredPose]] = {}
    for p in verification_poses(store, station, seatings=True):
        if p.artefact == artefact.name and p.session_id is not None and p.artefact_position in BAR_CHECK_POSITIONS:
            by_session.setdefault(p.session_id, []).append(p)

    def complete(poses: Sequence[StoredPose]) -> int:
        ends: dict[str, set[str]] = {}
        for p in poses:
            ends.setdefault(str(p.artefact_position), set()).add(str(p.artefact_end))
        return sum(1 for e in ends.values() if e == {"A", "B"})

    where = ", ".join(BAR_CHECK_POSITIONS)
    if session_id is None:
        usable = [s for s, ps in by_session.items() if complete(ps) >= MIN_BAR_POSITIONS]
        if not usable:
            raise InputError(f"no session holds both ends of {artefact.name} in {MIN_BAR_POSITIONS} positions "
                             f"(the check's are {where})", remedy=Remedy.VERIFICATION_POSES)
        session_id = max(usable)
    poses = by_session.get(session_id, [])
    if complete(poses) < MIN_BAR_POSITIONS:
        raise InputError(f"session {session_id} holds both ends of {artefact.name} in {complete(poses)} positions; "
                         f"a bar check needs {MIN_BAR_POSITIONS} (the check's are {where})")
    return session_id, poses


def run_bar_check(store: Store, station: StationConfig, artefact: ArtefactConfig,
                  session_id: int | None = None, by: str | None = None) -> CheckResult:
    """The bar check: ``artefact``'s seatings of a session (default: the latest one holding three
    positions) measured with the calibration in service; its value the RMS of the positions' length
    errors, judged against the chart of the calibration's earlier bar checks, stored.

    Raises
    ------
    InputError
        No calibration in service, or no session with the bar in enough positions.
    """
    from calibrate.bar_test import bar_repeatability, bar_test
    from daq.nightly.verify import arm_of, bar_of

    active = store.calibrations.active()
    if active is None:
        raise InputError("no calibration in service: an interim check watches the calibration in service")
    sid, poses = _bar_check_poses(store, station, artefact, session_id)
    bar = bar_of(store, station, arm_of(active, station), artefact, poses)
    # the check's value is E itself: the MPE the bar test states beside it does not enter it
    tested = bar_test(artefact, bar.seatings, VerificationConfig(), bar.temperature, bar_repeatability(bar.seatings))
    e = np.array([x.e_mm for x in tested.lengths])
    value = float(np.sqrt(np.mean(e**2)))
    w = tested.lengths[int(np.argmax(np.abs(e)))]
    worst = f"{artefact.name} in {w.position}, E {w.e_mm:+.3f} mm"
    history = [c.value_mm for c in store.checks.rows(calibration_id=active.id) if c.kind == "bar"]
    verdict = chart_series([*history, value])[-1]
    where = tuple(f"{artefact.name} in {x.position}" for x in tested.lengths)
    result = CheckResult(0, active.id, sid, len(poses), where, value, worst, verdict, "bar", by)
    cid = store.checks.add(result.to_dict(), active.id, sid, "bar", value, verdict.in_control)
    return dataclasses.replace(result, check_id=cid)
