"""Reads that cost the same at a million poses as at a thousand: their records, and what is
composed of the table objects' reads.

The table objects' list methods (``store.poses.rows()``, ...) read every row they
select; a station's history grows without end, so what a page, a status or a
capture asks goes through these instead (the SQL is each table's own, in
:mod:`daq.store.tables`; this module holds none):

* ``store.poses.page`` / ``store.sessions.page`` / ``store.calibrations.heads``:
  one :class:`Page` of rows by a keyset cursor (:func:`keyset`: the id a page
  ended at; ``ORDER BY id`` with ``id < cursor`` or ``id > cursor``, never
  ``OFFSET``), so a page costs one index range however deep it is, and rows
  stored meanwhile never shift a page (newest first, they land before the
  first page; oldest first, after the last); :func:`iter_pose_pages`,
  :func:`iter_heads` walk them;
* ``store.poses.total``: how many poses a :class:`PoseFilter` selects, from the
  trigger-kept ``pose_counts`` where it can; :func:`session_pose_count`;
* ``store.poses.slot_states``: what each (hole, height, elbow) of the plate
  holds (:class:`SlotState`, one a slot, at most 900), from ``slot_counts``;
* ``store.poses.planned_readings``: the poses a plan sums, grouped by identical
  counts and slot (:class:`ReadingGroups`, from ``reading_counts``), read a
  chunk at a time (:func:`read_groups`); ``store.poses.readings_added`` and
  ``store.audit.exclusion_changes``: what changed since a mark
  (:func:`marks`), so a plan is kept up to date, not read again;
* ``store.calibrations.heads`` / ``active_head``: calibrations without the list
  of every pose id they were fitted to; :func:`trend`: the newest
  calibrations and verifications, a few columns each;
* :class:`RepeatFinder`: which earlier pose a pose repeats.

Every function takes an open store and returns frozen records or arrays.
"""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

from calibrate.errors import InputError, StorageError
from daq.store.names import PURPOSES
from daq.store.schema import CalibrationHead, StoredPose

if TYPE_CHECKING:
    import numpy as np

    from daq.store.storage import Store

MAX_PAGE = 1000
"""The most rows one page holds (a page of 1,000 poses is about 0.5 MB of JSON)."""
DEFAULT_PAGE = 200
GROUP_CHUNK = 50_000
"""Rows fetched at a time by :func:`planned_readings` and the like."""
MAX_CURSOR = 2**63 - 1
DEFAULT_TREND = 500
"""Points of each series the trend gives by default (the newest)."""

Excluded = Literal["yes", "no", "only"]


@dataclass(frozen=True)
class PoseFilter:
    """Which poses: of one session (or all), of one purpose (or all), excluded ones shown, hidden or alone."""

    session_id: int | None = None
    purpose: str | None = None
    excluded: Excluded = "yes"

    def __post_init__(self) -> None:
        if self.session_id is not None and not 0 <= self.session_id <= MAX_CURSOR:
            raise InputError(f"session must be 0..{MAX_CURSOR}, not {self.session_id}")
        if self.purpose is not None and self.purpose not in PURPOSES:
            raise InputError(f"purpose must be one of {', '.join(PURPOSES)}, not {self.purpose!r}")
        if self.excluded not in ("yes", "no", "only"):
            raise InputError(f"excluded must be yes, no or only, not {self.excluded!r}")

    def where(self) -> tuple[list[str], list[Any]]:
        """The WHERE terms and their parameters."""
        terms: list[str] = []
        params: list[Any] = []
        if self.session_id is not None:
            terms.append("session_id = ?")
            params.append(self.session_id)
        if self.purpose is not None:
            terms.append("purpose = ?")
            params.append(self.purpose)
        if self.excluded != "yes":
            terms.append("excluded = " + ("1" if self.excluded == "only" else "0"))
        return terms, params


@dataclass(frozen=True)
class Page:
    """One page: its rows, and the cursor of the next page (None: this is the last)."""

    rows: tuple[Any, ...]
    next_cursor: int | None

    @classmethod
    def of(cls, rows: Sequence[Any], limit: int, make: Callable[[Any], Any]) -> Page:
        """The page of ``rows`` read with ``LIMIT limit + 1`` (one more than a page: is there a next?)."""
        more = len(rows) > limit
        rows = rows[:limit]
        return cls(tuple(make(r) for r in rows), int(rows[-1]["id"]) if more else None)


def check_page(cursor: int | None, limit: int) -> None:
    """Refuse a cursor or a limit out of range (InputError naming it)."""
    if cursor is not None and not 0 <= cursor <= MAX_CURSOR:
        raise InputError(f"cursor must be 0..{MAX_CURSOR}, not {cursor}")
    if not 1 <= limit <= MAX_PAGE:
        raise InputError(f"limit must be 1..{MAX_PAGE}, not {limit}")


def keyset(terms: list[str], params: list[Any], cursor: int | None, newest_first: bool) -> str:
    """The ``WHERE`` (``terms`` and the cursor's) and ``ORDER BY id`` of one page by a keyset cursor."""
    if cursor is not None:
        terms.append("id < ?" if newest_first else "id > ?")
        params.append(cursor)
    return (" WHERE " + " AND ".join(terms) if terms else "") + f" ORDER BY id {'DESC' if newest_first else 'ASC'}"


def session_pose_count(store: Store, session_id: int | None, purpose: str | None = "calibration") -> int:
    """The non-excluded poses of one session (0 for no session), counted on its index."""
    if session_id is None:
        return 0
    return store.poses.total(PoseFilter(session_id=session_id, purpose=purpose, excluded="no"))


# -------------------------------------------------------------- the plate's slots


@dataclass(frozen=True)
class SlotState:
    """What the station holds at one (hole, height, elbow): non-excluded calibration and
    verification poses, and excluded ones."""

    hole: str
    height_mm: float
    elbow: str
    calibration: int
    verification: int
    excluded: int


# -------------------------------------------------------------- what a plan sums


@dataclass(frozen=True)
class ReadingGroups:
    """Poses grouped by identical counts and tag: ``counts`` (G, 3), ``n`` (G,) how many poses
    each group holds (negative: that many taken away), ``tags`` (G,) their (hole, height_mm, elbow)."""

    counts: np.ndarray
    n: np.ndarray
    tags: tuple[tuple[str, float, str], ...]

    def __len__(self) -> int:
        return len(self.n)


def read_groups(store: Store, sql: str, params: Sequence[Any]) -> ReadingGroups:
    """The rows of a table module's grouping query, rows ``(count1, count2, count3, hole, height_mm, elbow, n)`` fetched a chunk at a time."""
    import numpy as np

    counts: list[np.ndarray] = []
    ns: list[np.ndarray] = []
    tags: list[tuple[str, float, str]] = []
    with store._lock:
        try:
            cur = store.db.conn.execute(sql, params)
            while chunk := cur.fetchmany(GROUP_CHUNK):
                counts.append(np.array([r[:3] for r in chunk], dtype=np.int32).reshape(-1, 3))
                ns.append(np.fromiter((r[6] for r in chunk), dtype=np.int64, count=len(chunk)))
                tags.extend((str(r[3]), float(r[4]), str(r[5])) for r in chunk)
        except (sqlite3.Error, UnicodeDecodeError) as err:
            raise StorageError(f"cannot read database {store.path}: {err}") from err
    if not ns:
        return ReadingGroups(np.zeros((0, 3), dtype=np.int32), np.zeros(0, dtype=np.int64), ())
    return ReadingGroups(np.concatenate(counts), np.concatenate(ns), tuple(tags))


@dataclass(frozen=True)
class Marks:
    """Where the store stands: its last pose id, its last audit row, and how many poses a plan
    sums (from ``reading_counts``)."""

    last_pose_id: int
    last_audit_id: int
    planned_poses: int


def marks(store: Store) -> Marks:
    """The store's :class:`Marks`, read in one snapshot."""
    with store.snapshot():
        return Marks(store.poses.last_id(), store.audit.last_id(), store.poses.planned_total())


# -------------------------------------------------------------- calibrations


def iter_heads(store: Store) -> Iterator[CalibrationHead]:
    """Every calibration head, oldest first, a page at a time."""
    cursor: int | None = None
    while True:
        page = store.calibrations.heads(cursor, MAX_PAGE)
        yield from page.rows
        if page.next_cursor is None:
            return
        cursor = page.next_cursor


@dataclass(frozen=True)
class TrendPoint:
    """One point of the trend: a calibration's held-out ΣRMS, or a verification's E and L max."""

    id: int
    created_utc: str
    calibration_id: int | None = None
    active: bool = False
    holdout_sum_rms_m: float | None = None
    e_max_mm: float | None = None
    l_max_mm: float | None = None
    passed: bool | None = None


@dataclass(frozen=True)
class Trend:
    """The newest calibrations and verifications, oldest first; ``complete``: none older left out."""

    calibrations: tuple[TrendPoint, ...]
    verifications: tuple[TrendPoint, ...]
    complete: bool


def trend(store: Store, limit: int = DEFAULT_TREND) -> Trend:
    """The newest ``limit`` calibrations and verifications, a few columns each (no record read)."""
    check_page(None, limit)
    with store.snapshot():
        cals = store.calibrations.newest_points(limit + 1)
        vers = store.verifications.newest_points(limit + 1)
    complete = len(cals) <= limit and len(vers) <= limit
    return Trend(tuple(reversed(cals[:limit])), tuple(reversed(vers[:limit])), complete)


# -------------------------------------------------------------- poses streamed


class RepeatFinder:
    """Which earlier pose each pose repeats: the same counts at the same target (to the
    nanometre) for the same purpose, the earlier one not excluded.

    Poses are given a page at a time in id order (:meth:`page`); what was seen
    is kept in a private temporary database on disk (SQLite's cache of it is
    a few MB), not in memory, so a million distinct readings cost the same
    memory as a thousand.  Close it (or use it as a context manager) to remove
    the file.
    """

    def __init__(self) -> None:
        self._seen = sqlite3.connect("")  # "": a temporary file SQLite deletes when it is closed
        self._seen.execute("CREATE TABLE seen (reading TEXT PRIMARY KEY, first_id INTEGER NOT NULL) WITHOUT ROWID")

    @staticmethod
    def _reading(p: StoredPose) -> str:
        target = (round(v * 1e9) for v in p.position_m)
        return ",".join(map(str, (*p.counts, *target, PURPOSES.index(p.purpose))))

    def page(self, poses: Sequence[StoredPose]) -> list[int | None]:
        """For each pose (in id order, after the pages before): the id it repeats, or None."""
        keys = [None if p.excluded else self._reading(p) for p in poses]  # an excluded pose repeats nothing
        wanted = json.dumps(sorted({k for k in keys if k is not None}))
        first = dict(self._seen.execute(
            "SELECT reading, first_id FROM seen WHERE reading IN (SELECT value FROM json_each(?))", (wanted,)))
        out: list[int | None] = []
        new: list[tuple[str, int]] = []
        for p, key in zip(poses, keys):
            if key is None:
                out.append(None)
                continue
            earlier = first.setdefault(key, p.id)
            if earlier == p.id:
                new.append((key, p.id))
            out.append(None if earlier == p.id else earlier)
        with self._seen:
            self._seen.executemany("INSERT INTO seen (reading, first_id) VALUES (?, ?)", new)
        return out

    def close(self) -> None:
        self._seen.close()

    def __enter__(self) -> RepeatFinder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def iter_pose_pages(store: Store, which: PoseFilter, size: int = MAX_PAGE) -> Iterator[tuple[StoredPose, ...]]:
    """Every pose of ``which`` oldest first, one page of ``size`` at a time (one query a page)."""
    cursor: int | None = None
    while True:
        page = store.poses.page(which, cursor, size)
        if page.rows:
            yield page.rows
        if page.next_cursor is None:
            return
        cursor = page.next_cursor
