"""The records of the reads that cost the same at any size (pages by a keyset cursor, a filter of
poses, a slot's counts, grouped readings, a trend's points) and the helpers the table objects
build those reads with; no SQL naming a table (that is each table's, :mod:`daq.store.tables`).

Imported by the table modules and re-exported by :mod:`daq.store.queries`, where callers find them.
"""

from __future__ import annotations

import sqlite3
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

from calibrate.errors import InputError, StorageError
from daq.store.names import PURPOSES

if TYPE_CHECKING:
    import numpy as np

    from daq.store.tables.base import StoreCore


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


PLANNED = ("{p}excluded = 0 AND {p}purpose = 'calibration' AND {p}hole IS NOT NULL AND {p}hole != ''"
           " AND {p}height_mm IS NOT NULL AND {p}elbow IS NOT NULL")
"""The poses a plan sums: non-excluded calibration poses tagged with a hole, a height and an elbow
(``{p}``: the table's prefix); the rows of ``reading_counts``."""
GROUP_COLUMNS = "count1, count2, count3, hole, height_mm, elbow"


@dataclass(frozen=True)
class ReadingGroups:
    """Poses grouped by identical counts and tag: ``counts`` (G, 3), ``n`` (G,) how many poses
    each group holds (negative: that many taken away), ``tags`` (G,) their (hole, height_mm, elbow)."""

    counts: np.ndarray
    n: np.ndarray
    tags: tuple[tuple[str, float, str], ...]

    def __len__(self) -> int:
        return len(self.n)


def read_groups(store: StoreCore, sql: str, params: Sequence[Any]) -> ReadingGroups:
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
