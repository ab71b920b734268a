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
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from daq.store.names import PURPOSES
from daq.store.pages import (  # the records: re-exported, where the callers find them
    DEFAULT_PAGE,
    DEFAULT_TREND,
    GROUP_CHUNK,
    MAX_CURSOR,
    MAX_PAGE,
    Excluded,
    Page,
    PoseFilter,
    ReadingGroups,
    SlotState,
    TrendPoint,
    check_page,
    keyset,
    read_groups,
)
from daq.store.schema import CalibrationHead, StoredPose

if TYPE_CHECKING:

    from daq.store.storage import Store


def session_pose_count(store: Store, session_id: int | None, purpose: str | None = "calibration") -> int:
    """The non-excluded poses of one session (0 for no session), counted on its index."""
    if session_id is None:
        return 0
    return store.poses.total(PoseFilter(session_id=session_id, purpose=purpose, excluded="no"))


# -------------------------------------------------------------- the plate's slots


# -------------------------------------------------------------- what a plan sums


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
class Trend:
    """The newest calibrations and verifications, oldest first; ``complete``: none older left out."""

    calibrations: tuple[TrendPoint, ...]
    verifications: tuple[TrendPoint, ...]
    complete: bool


__all__ = [
    "DEFAULT_PAGE", "DEFAULT_TREND", "GROUP_CHUNK", "MAX_CURSOR", "MAX_PAGE", "Excluded", "Marks", "Page", "PoseFilter",
    "ReadingGroups", "RepeatFinder", "SlotState", "Trend", "TrendPoint", "check_page", "iter_heads", "iter_pose_pages",
    "keyset", "marks", "read_groups", "session_pose_count", "trend",
]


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
