"""Reads that cost the same at a million poses as at a thousand: pages, aggregates, heads.

The :class:`~daq.store.storage.Store`'s list methods read every row they
select; a station's history grows without end, so what a page, a status or a
capture asks goes through these instead:

* :func:`pose_page` / :func:`session_page`: one page of rows by a keyset
  cursor (the id a page ended at; ``ORDER BY id`` with ``id < cursor`` or
  ``id > cursor``, never ``OFFSET``), so a page costs one index range however
  deep it is, and rows stored meanwhile never shift a page (newest first, they
  land before the first page; oldest first, after the last);
* :func:`pose_total`: how many poses a filter selects, from the trigger-kept
  ``pose_counts`` where it can;
* :func:`slot_states`: what each (hole, height, elbow) of the plate holds, one
  row a slot (at most 900), from the trigger-kept ``slot_counts``;
* :func:`planned_readings`: the poses a plan sums, grouped by identical
  counts and slot (the trigger-kept ``reading_counts``), as compact arrays
  read a chunk at a time; :func:`readings_added` and
  :func:`exclusion_changes`: what changed since a mark (a plan kept up to
  date by the rows added and changed since, not read again);
* :func:`calibration_heads` / :func:`active_head`: calibrations without the
  list of every pose id they were fitted to (a million ids for a nightly fit at
  that size);
* :func:`session_pose_count`: a session's poses, counted in the database.

Every function takes an open store and returns frozen records or arrays.
"""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

from calibrate.errors import InputError, StorageError
from daq.store.names import PURPOSES
from daq.store.schema import CalibrationHead, StoredPose, StoredSession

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


def check_page(cursor: int | None, limit: int) -> None:
    """Refuse a cursor or a limit out of range (InputError naming it)."""
    if cursor is not None and not 0 <= cursor <= MAX_CURSOR:
        raise InputError(f"cursor must be 0..{MAX_CURSOR}, not {cursor}")
    if not 1 <= limit <= MAX_PAGE:
        raise InputError(f"limit must be 1..{MAX_PAGE}, not {limit}")


def _keyset(terms: list[str], params: list[Any], cursor: int | None, newest_first: bool) -> str:
    if cursor is not None:
        terms.append("id < ?" if newest_first else "id > ?")
        params.append(cursor)
    return (" WHERE " + " AND ".join(terms) if terms else "") + f" ORDER BY id {'DESC' if newest_first else 'ASC'}"


def _page(store: Store, sql: str, params: list[Any], limit: int, make: Any) -> Page:
    rows = store._query(f"{sql} LIMIT {int(limit) + 1}", params)
    more = len(rows) > limit
    rows = rows[:limit]
    return Page(tuple(make(r) for r in rows), int(rows[-1]["id"]) if more else None)


def pose_page(store: Store, which: PoseFilter, cursor: int | None = None, limit: int = DEFAULT_PAGE,
              newest_first: bool = False) -> Page:
    """One page of :class:`StoredPose` (``limit`` of them) after ``cursor`` in id order.

    ``cursor`` is the ``next_cursor`` of the page before (None: the first
    page); ``newest_first`` pages from the newest pose down.
    """
    check_page(cursor, limit)
    terms, params = which.where()
    sql = "SELECT * FROM poses" + _keyset(terms, params, cursor, newest_first)
    return _page(store, sql, params, limit, lambda r: StoredPose(**r))


def session_page(store: Store, cursor: int | None = None, limit: int = DEFAULT_PAGE,
                 newest_first: bool = False) -> Page:
    """One page of :class:`StoredSession` after ``cursor`` in id order."""
    check_page(cursor, limit)
    terms: list[str] = []
    params: list[Any] = []
    sql = "SELECT * FROM sessions" + _keyset(terms, params, cursor, newest_first)
    return _page(store, sql, params, limit, lambda r: StoredSession(**r))


def sessions_by_id(store: Store, ids: Iterable[int]) -> dict[int, StoredSession]:
    """The sessions with these ids (the ones a page of poses names), by id."""
    wanted = sorted({int(i) for i in ids})
    if not wanted:
        return {}
    rows = store._query("SELECT * FROM sessions WHERE id IN (SELECT value FROM json_each(?))", (json.dumps(wanted),))
    return {int(r["id"]): StoredSession(**r) for r in rows}


def pose_total(store: Store, which: PoseFilter) -> int:
    """How many poses ``which`` selects: from ``pose_counts`` (kept by triggers) without a session,
    counted on the session's index with one."""
    if which.session_id is None:
        terms, params = which.where()
        sql = "SELECT coalesce(sum(n), 0) AS n FROM pose_counts" + (" WHERE " + " AND ".join(terms) if terms else "")
    else:
        terms, params = which.where()
        sql = "SELECT count(*) AS n FROM poses WHERE " + " AND ".join(terms)
    return int(store._query(sql, params)[0]["n"])


def session_pose_count(store: Store, session_id: int | None, purpose: str | None = "calibration") -> int:
    """The non-excluded poses of one session (0 for no session), counted on its index."""
    if session_id is None:
        return 0
    return pose_total(store, PoseFilter(session_id=session_id, purpose=purpose, excluded="no"))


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


def slot_states(store: Store) -> list[SlotState]:
    """Every tagged slot that holds a pose, with its counts (from ``slot_counts``, kept by triggers:
    at most a few rows a slot, however many poses)."""
    rows = store._query(
        "SELECT hole, height_mm, elbow, sum(CASE WHEN excluded = 0 AND purpose = 'calibration' THEN n ELSE 0 END)"
        " AS cal, sum(CASE WHEN excluded = 0 AND purpose = 'verification' THEN n ELSE 0 END) AS ver,"
        " sum(CASE WHEN excluded = 1 THEN n ELSE 0 END) AS exc FROM slot_counts GROUP BY hole, height_mm, elbow"
        " HAVING sum(n) > 0 ORDER BY hole, height_mm, elbow")
    return [SlotState(str(r["hole"]), float(r["height_mm"]), str(r["elbow"]), int(r["cal"]), int(r["ver"]),
                      int(r["exc"])) for r in rows]


# -------------------------------------------------------------- what a plan sums


PLANNED = ("{p}excluded = 0 AND {p}purpose = 'calibration' AND {p}hole IS NOT NULL AND {p}hole != ''"
           " AND {p}height_mm IS NOT NULL AND {p}elbow IS NOT NULL")
"""The poses a plan sums: non-excluded calibration poses tagged with a hole, a height and an elbow
(``{p}``: the table's prefix); the rows of ``reading_counts``."""


@dataclass(frozen=True)
class ReadingGroups:
    """Poses grouped by identical counts and tag: ``counts`` (G, 3), ``n`` (G,) how many poses
    each group holds (negative: that many taken away), ``tags`` (G,) their (hole, height_mm, elbow)."""

    counts: np.ndarray
    n: np.ndarray
    tags: tuple[tuple[str, float, str], ...]

    def __len__(self) -> int:
        return len(self.n)


def _groups(store: Store, sql: str, params: Sequence[Any]) -> ReadingGroups:
    """Rows ``(count1, count2, count3, hole, height_mm, elbow, n)`` fetched a chunk at a time."""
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


_GROUP_COLUMNS = "count1, count2, count3, hole, height_mm, elbow"


def planned_readings(store: Store) -> ReadingGroups:
    """Every pose a plan sums, grouped by identical counts and slot (``reading_counts``, kept by
    triggers: a row a distinct reading, read without grouping a million poses)."""
    return _groups(store, f"SELECT {_GROUP_COLUMNS}, n FROM reading_counts WHERE n > 0", ())


def readings_added(store: Store, after_id: int, through_id: int) -> ReadingGroups:
    """The poses a plan sums with ``after_id < id <= through_id``, grouped (a range of the poses' ids)."""
    return _groups(
        store,
        f"SELECT {_GROUP_COLUMNS}, count(*) FROM poses WHERE {PLANNED.format(p='')}"
        f" AND id > ? AND id <= ? GROUP BY {_GROUP_COLUMNS}", (after_id, through_id))


def exclusion_changes(store: Store, after_audit_id: int, through_audit_id: int,
                      through_pose_id: int) -> ReadingGroups:
    """The tagged calibration poses with ``id <= through_pose_id`` excluded (n = -1) or included
    again (n = +1) by the audit rows ``after_audit_id < id <= through_audit_id``, one group an
    audit row, in order (read from the audit rows' id range: CROSS JOIN keeps it the outer loop)."""
    tagged = PLANNED.format(p="p.").replace("p.excluded = 0 AND ", "")
    return _groups(
        store,
        f"SELECT {', '.join('p.' + c for c in _GROUP_COLUMNS.split(', '))},"
        " CASE a.action WHEN 'exclude' THEN -1 ELSE 1 END FROM audit a CROSS JOIN poses p ON p.id = a.pose_id"
        f" WHERE a.id > ? AND a.id <= ? AND a.action IN ('exclude', 'include') AND p.id <= ? AND {tagged}"
        " ORDER BY a.id", (after_audit_id, through_audit_id, through_pose_id))


@dataclass(frozen=True)
class Marks:
    """Where the store stands: its last pose id, its last audit row, and how many poses a plan
    sums (from ``reading_counts``)."""

    last_pose_id: int
    last_audit_id: int
    planned_poses: int


def marks(store: Store) -> Marks:
    """The store's :class:`Marks`."""
    row = store._query(
        "SELECT (SELECT coalesce(max(id), 0) FROM poses) AS p, (SELECT coalesce(max(id), 0) FROM audit) AS a,"
        " (SELECT coalesce(sum(n), 0) FROM reading_counts) AS n")[0]
    return Marks(int(row["p"]), int(row["a"]), int(row["n"]))


# -------------------------------------------------------------- calibrations


_HEAD_COLUMNS = ("id, created_utc, method, param_set, seed, values_json, report_json, n_poses, holdout_sum_rms_m,"
                 " sum_rms_estimated_m, active, promoted, promoted_reason, activated_utc, released_by, released_utc,"
                 " revoked_by, revoked_utc")


def _head(r: dict[str, Any]) -> CalibrationHead:
    return CalibrationHead(**CalibrationHead.fields_of(r))


def active_head(store: Store) -> CalibrationHead | None:
    """The active calibration without its pose ids, or None (the nominal arm)."""
    rows = store._query(f"SELECT {_HEAD_COLUMNS} FROM calibrations WHERE active = 1")
    return _head(rows[0]) if rows else None


def calibration_heads(store: Store, cursor: int | None = None, limit: int = DEFAULT_PAGE,
                      newest_first: bool = False) -> Page:
    """One page of :class:`CalibrationHead` after ``cursor`` in id order."""
    check_page(cursor, limit)
    terms: list[str] = []
    params: list[Any] = []
    sql = f"SELECT {_HEAD_COLUMNS} FROM calibrations" + _keyset(terms, params, cursor, newest_first)
    return _page(store, sql, params, limit, _head)


def iter_heads(store: Store) -> Iterator[CalibrationHead]:
    """Every calibration head, oldest first, a page at a time."""
    cursor: int | None = None
    while True:
        page = calibration_heads(store, cursor, MAX_PAGE)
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
    cals = store._query("SELECT id, created_utc, active, holdout_sum_rms_m FROM calibrations ORDER BY id DESC"
                        f" LIMIT {int(limit) + 1}")
    vers = store._query("SELECT id, created_utc, calibration_id, e_max_mm, l_max_mm, passed FROM verifications"
                        f" ORDER BY id DESC LIMIT {int(limit) + 1}")
    complete = len(cals) <= limit and len(vers) <= limit
    return Trend(
        tuple(TrendPoint(id=r["id"], created_utc=r["created_utc"], calibration_id=r["id"], active=bool(r["active"]),
                         holdout_sum_rms_m=r["holdout_sum_rms_m"]) for r in reversed(cals[:limit])),
        tuple(TrendPoint(id=r["id"], created_utc=r["created_utc"], calibration_id=r["calibration_id"],
                         e_max_mm=r["e_max_mm"], l_max_mm=r["l_max_mm"], passed=bool(r["passed"]))
              for r in reversed(vers[:limit])),
        complete)


# -------------------------------------------------------------- poses streamed


def excluded_by(store: Store, pose_ids: Sequence[int]) -> dict[int, str | None]:
    """Who made the latest exclusion of each of these poses (from the audit trail, on its pose index)."""
    if not pose_ids:
        return {}
    rows = store._query(
        "SELECT pose_id, actor FROM audit WHERE id IN (SELECT max(id) FROM audit WHERE action = 'exclude'"
        " AND pose_id IN (SELECT value FROM json_each(?)) GROUP BY pose_id)", (json.dumps([int(i) for i in pose_ids]),))
    return {int(r["pose_id"]): r["actor"] for r in rows}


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
        page = pose_page(store, which, cursor, size)
        if page.rows:
            yield page.rows
        if page.next_cursor is None:
            return
        cursor = page.next_cursor
