"""The poses (table ``poses``, with the trigger-kept counts ``pose_counts``, ``location_counts`` and the
bulk marker ``bulk_rows``): store, import, exclude and read the tagged readings.

Poses are never deleted (a trigger refuses ``DELETE``): an exclusion is a soft delete with an audit row.
"""

from __future__ import annotations

import hashlib
import json
import sqlite3
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from math import copysign
from operator import itemgetter
from typing import Any

from calibrate.errors import NotFound, StorageError
from calibrate.progress import ProgressCallback, report_step
from daq.store.migrations import count_rows, recount_locations
from daq.store.names import PURPOSES
from daq.store.pages import (
    DEFAULT_PAGE,
    GROUP_COLUMNS,
    PLANNED,
    Page,
    PoseFilter,
    ReadingGroups,
    SlotState,
    check_page,
    keyset,
    read_groups,
)
from daq.store.schema import POSE_COLUMNS, PoseRecord, StoredCalibration, StoredPose
from daq.store.tables.audit import AuditTable
from daq.store.tables.base import StoreCore, Table, damage_words, rowid
from daq.store.tables.pose_columns import PoseColumns, collector_paused, read_columns
from daq.store.tables.sessions import NewSession, SessionsTable
from daq.timestamps import utc_now

PROGRESS_ROWS = 5_000
"""Rows between two progress steps of an import."""
IMPORT_CACHE_KIB = 65_536
"""SQLite's page cache, KiB, while an import inserts (SQLite's default: 2,000 KiB).  The location
index (hole, height, elbow) takes each new pose at the end of its slot's range: a plate's 900
slots keep 900 leaf pages busy, more than the default cache holds, so every insert re-read a page
the one before had pushed out.  64 MiB holds them with room to spare (docs/storage.md, the figure
in benchmarks/README.md); the cache is SQLite's own memory, given back when the import ends."""

_POSE_INSERT_COLUMNS = (*POSE_COLUMNS, "created_utc")
_INSERT_POSE = (
    f"INSERT INTO poses ({', '.join(_POSE_INSERT_COLUMNS)}) VALUES ({', '.join('?' * len(_POSE_INSERT_COLUMNS))})"
)
_LAST_ID = "SELECT coalesce(max(id), 0) FROM poses"


class RowsDigest:
    """A hash of a set of poses by their content, whatever file they came in.

    Each pose is reduced to what it says (its hole tag, height, elbow, target to the nanometre
    and its three counts) and hashed; the digest is the sum of those hashes modulo 2**256, so
    the same poses in another order, under another file name, with other line endings or
    spacing give the same digest, and any changed reading another one.
    """

    def __init__(self) -> None:
        self._sum = 0
        self.rows = 0
        self._places: dict[tuple[object, ...], str] = {}  # a file repeats a few hundred tagged places

    @staticmethod
    def _place(hole: str | None, height_mm: float | None, elbow: str | None, xyz_m: tuple[float, ...]) -> str:
        """The key's part that says where the pose was taken (all but its counts)."""
        tag = "" if hole is None else hole.strip().upper()
        height = "" if height_mm is None else f"{height_mm:.6f}"
        xyz = ",".join(str(round(v * 1e9)) for v in xyz_m)
        return f"{tag}|{height}|{elbow or ''}|{xyz}|"

    @classmethod
    def key(cls, rec: PoseRecord) -> bytes:
        place = cls._place(rec.hole, rec.height_mm, rec.elbow, (rec.x_m, rec.y_m, rec.z_m))
        return f"{place}{rec.count1},{rec.count2},{rec.count3}".encode()

    def add(self, rec: PoseRecord) -> None:
        xyz_m = (rec.x_m, rec.y_m, rec.z_m)
        # -0.0 == 0.0 as a key, but the height is written with its sign
        where = (rec.hole, rec.height_mm, rec.height_mm is not None and copysign(1.0, rec.height_mm) < 0,
                 rec.elbow, *xyz_m)
        place = self._places.get(where)
        if place is None:
            place = self._places[where] = self._place(rec.hole, rec.height_mm, rec.elbow, xyz_m)
        key = f"{place}{rec.count1},{rec.count2},{rec.count3}".encode()  # = key(rec)
        self._sum += int.from_bytes(hashlib.sha256(key).digest(), "big")  # reduced modulo 2**256 when read
        self.rows += 1

    def hexdigest(self) -> str:
        return f"{self._sum % (1 << 256):064x}"


@dataclass(frozen=True)
class ImportSource:
    """Where an import's poses come from, stored with its session (every field optional).

    ``source_sha256`` is the SHA-256 of the file's bytes (see
    :meth:`~daq.store.tables.sessions.SessionsTable.imports_of`), or a function giving it,
    called once every pose is stored (the hash of a stream is known only once it is read);
    ``probe_id``, ``probe_length_m``: the probe the poses were taken with.
    """

    operator: str | None = None
    station_json: str | None = None
    source_file: str | None = None
    source_sha256: str | Callable[[], str] | None = None
    temperature_c: float | None = None
    probe_id: str | None = None
    probe_length_m: float | None = None


@dataclass(frozen=True)
class PoseSessionSpan:
    """The poses of a selection that one session holds: how many, and when the first and the last were taken."""

    session_id: int | None
    n_poses: int
    first_utc: str | None
    last_utc: str | None


_FIELDS = itemgetter(*POSE_COLUMNS)
_SESSION_AT = POSE_COLUMNS.index("session_id")


def _pose_values(rec: PoseRecord, created_utc: str, session_id: int | None = None) -> list[Any]:
    values = list(_FIELDS(rec.__dict__))  # a pydantic model's field values: no model_dump, no getattr, per row
    if session_id is not None:
        values[_SESSION_AT] = session_id
    values.append(created_utc)
    return values


def _purpose_filter(purpose: str | None, where: list[str], params: list[Any]) -> None:
    if purpose is None:
        return
    if purpose not in PURPOSES:
        raise ValueError(f"purpose must be one of {PURPOSES} or None, not {purpose!r}")
    where.append("poses.purpose = ?")
    params.append(purpose)


def _pose_filter(include_excluded: bool, purpose: str | None, session_id: int | None = None,
                 ids: Sequence[int] | None = None) -> tuple[list[str], list[Any]]:
    """The WHERE terms and parameters of a selection of poses (``ids``: only these)."""
    where: list[str] = [] if include_excluded else ["poses.excluded = 0"]
    params: list[Any] = []
    if session_id is not None:
        where.append("poses.session_id = ?")
        params.append(session_id)
    if ids is not None:  # one parameter however many ids (SQLite limits the number of parameters)
        where.append("poses.id IN (SELECT value FROM json_each(?))")
        params.append(json.dumps([int(i) for i in ids]))
    _purpose_filter(purpose, where, params)
    return where, params


@contextmanager
def _page_cache(conn: sqlite3.Connection, kib: int | None) -> Iterator[None]:
    """SQLite's page cache at ``kib`` KiB for the block (None: as it is), then as it was."""
    if kib is None:
        yield
        return
    before = int(conn.execute("PRAGMA cache_size").fetchone()[0])
    conn.execute(f"PRAGMA cache_size = {-int(kib)}")
    try:
        yield
    finally:
        conn.execute(f"PRAGMA cache_size = {before}")


def _insert_many(conn: sqlite3.Connection, rows: list[list[Any]]) -> range:
    """Insert ``rows`` with one ``executemany``; their ids (the write lock is held, so nobody else
    inserts meanwhile and the ids follow the last one: checked)."""
    before = int(conn.execute(_LAST_ID).fetchone()[0])
    conn.executemany(_INSERT_POSE, rows)
    after = int(conn.execute(_LAST_ID).fetchone()[0])
    if after - before != len(rows):
        raise StorageError(f"{len(rows)} poses stored, but the ids went from {before} to {after}")
    return range(before + 1, after + 1)


class PosesTable(Table):
    """``store.poses``: add, import, exclude and include poses; read them as rows, pages or columns; count."""

    OWNS = ("poses", "pose_counts", "location_counts", "slot_counts", "reading_counts", "bulk_rows")
    READS = ("sessions",)  # a pose's session's probe, in the columns a fit reads

    def __init__(self, store: StoreCore, audit: AuditTable, sessions: SessionsTable) -> None:
        super().__init__(store)
        self._audit = audit  # an exclusion's audit row
        self._sessions = sessions  # an import's session

    # -- writes

    def add(self, rec: PoseRecord) -> int:
        """Store one pose in its own transaction; it is on disk when this returns.

        Returns
        -------
        int
            The new pose's id.
        """
        with self._write() as conn:
            pid = rowid(conn.execute(_INSERT_POSE, _pose_values(rec, utc_now())))
        self._store._note_unsettled([pid])
        return pid

    def add_many(self, recs: Iterable[PoseRecord]) -> list[int]:
        """Store several poses in one transaction: all of them, or none.

        ``recs`` may be a generator: an exception it raises rolls back the
        poses stored before it.
        """
        now = utc_now()
        with self._write() as conn:
            ids = [rowid(conn.execute(_INSERT_POSE, _pose_values(r, now))) for r in recs]
        self._store._note_unsettled(ids)
        return ids

    def import_records(self, recs: Iterable[PoseRecord], source: ImportSource | None = None,
                       progress: ProgressCallback | None = None) -> tuple[int, list[int]]:
        """Create an ``import`` session holding ``recs``, all in one transaction.

        Parameters
        ----------
        recs : iterable of PoseRecord
            The poses; their ``session_id`` is set to the new session.  A
            generator is consumed as it goes (a file streamed in chunks); an
            exception it raises rolls the whole import back.
        source : ImportSource, optional
            The operator, station configuration, file, its hash and the probe,
            stored with the session.
        progress : callable(Step), optional
            Told the rows stored so far (stage ``import``, unit ``rows``)
            every :data:`PROGRESS_ROWS` rows and at the end.

        Returns
        -------
        (session_id, pose_ids)
        """
        src = source or ImportSource()
        with self._write() as conn:
            sid = self._sessions.start(NewSession(
                operator=src.operator, station_json=src.station_json, source="import",
                temperature_c=src.temperature_c, probe_id=src.probe_id, probe_length_m=src.probe_length_m))
            ids, content = self._insert_chunks(conn, recs, sid, progress)
            digest = src.source_sha256() if callable(src.source_sha256) else src.source_sha256
            self._sessions.record_source(sid, src.source_file, digest, content.hexdigest())
            self._sessions.end(sid)
        return sid, ids

    def _insert_chunks(self, conn: sqlite3.Connection, recs: Iterable[PoseRecord], sid: int,
                       progress: ProgressCallback | None) -> tuple[list[int], RowsDigest]:
        """Insert ``recs`` into session ``sid``, :data:`PROGRESS_ROWS` rows a statement, counted a chunk at a
        time; their ids and their content's digest."""
        now = utc_now()
        ids: list[int] = []
        content = RowsDigest()
        chunk: list[list[Any]] = []
        with _page_cache(conn, IMPORT_CACHE_KIB), self.counting_in_bulk() as counted:
            for r in recs:
                chunk.append(_pose_values(r, now, session_id=sid))
                content.add(r)
                if len(chunk) == PROGRESS_ROWS:
                    ids.extend(_insert_many(conn, chunk))
                    chunk.clear()
                    counted(ids[-1])
                    if progress is not None:
                        report_step(progress, "import", len(ids), unit="rows")
            if chunk:
                ids.extend(_insert_many(conn, chunk))
            counted(ids[-1] if ids else None)
        report_step(progress, "import", len(ids), unit="rows")
        return ids, content

    @contextmanager
    def counting_in_bulk(self) -> Iterator[Callable[[int | None], None]]:
        """Inside a write: poses inserted meanwhile are counted into the trigger-kept tables
        (``pose_counts``, ``slot_counts``, ...) a chunk at a time, not by a trigger a row.

        Call the function it gives with the id of the last pose stored (None: none
        since) every few thousand rows; the rows since the last call are counted then
        (:func:`daq.store.migrations.count_rows`), and those left when the block ends,
        however it ends (an exception caught inside a transaction that then commits
        leaves no row uncounted and no trigger switched off).
        """
        with self._write() as conn:
            last = int(conn.execute(_LAST_ID).fetchone()[0])
            conn.execute("INSERT INTO bulk_rows (id) VALUES (1)")
            done = [last]

            def counted(through_id: int | None) -> None:
                if through_id is not None and through_id > done[0]:
                    count_rows(conn, done[0], through_id)
                    done[0] = through_id

            try:
                yield counted
            finally:  # whatever happened, the rows stored are counted and the triggers count again
                counted(int(conn.execute(_LAST_ID).fetchone()[0]))
                recount_locations(conn)
                conn.execute("DELETE FROM bulk_rows")

    def exclude(self, pose_id: int, reason: str, actor: str | None = None) -> None:
        """Exclude a pose from calibration (soft delete: the row stays), with its audit row.

        ``actor`` is who excluded it (a person, or the job that did).  A pose
        already excluded keeps its first reason and gets no second audit row.
        """
        with self._write() as conn:
            row = conn.execute("SELECT excluded FROM poses WHERE id = ?", (pose_id,)).fetchone()
            if row is None:
                raise NotFound(f"no pose with id {pose_id}")
            if row[0]:
                return
            conn.execute(
                "UPDATE poses SET excluded = 1, excluded_reason = ?, excluded_utc = ? WHERE id = ?",
                (reason, utc_now(), pose_id),
            )
            self._audit.add("exclude", actor=actor, pose_id=pose_id, reason=reason)

    def include(self, pose_id: int, actor: str | None = None, reason: str | None = None) -> None:
        """Undo :meth:`exclude` (with its audit row; a pose not excluded is left as it is)."""
        with self._write() as conn:
            row = conn.execute("SELECT excluded, excluded_reason FROM poses WHERE id = ?", (pose_id,)).fetchone()
            if row is None:
                raise NotFound(f"no pose with id {pose_id}")
            if not row[0]:
                return
            conn.execute(
                "UPDATE poses SET excluded = 0, excluded_reason = NULL, excluded_utc = NULL WHERE id = ?",
                (pose_id,),
            )
            self._audit.add("include", actor=actor, pose_id=pose_id, reason=reason,
                                  detail={"excluded_reason": row[1]})

    # -- reads

    def get(self, pose_id: int) -> StoredPose:
        """The pose with this id, excluded or not (:class:`NotFound` if there is none)."""
        rows = self._read("SELECT * FROM poses WHERE id = ?", (pose_id,))
        if not rows:
            raise NotFound(f"no pose with id {pose_id}")
        return StoredPose(**rows[0])

    def tags_at(self, hole: str, height_mm: float,
                purpose: str = "calibration") -> list[tuple[str, float, str, int]]:
        """``(hole, height_mm, elbow, pose id)`` for each elbow with a non-excluded pose at one hole and height.

        What a capture's duplicate check needs (the id names the earlier pose), in
        two indexed look-ups: the cost does not grow with the number of poses the
        station holds.
        """
        found = []
        for elbow in ("up", "down"):
            rows = self._read(
                "SELECT id FROM poses WHERE hole = ? AND height_mm = ? AND elbow = ? AND excluded = 0"
                " AND purpose = ? ORDER BY id LIMIT 1", (hole, float(height_mm), elbow, purpose))
            if rows:
                found.append((hole, float(height_mm), elbow, int(rows[0]["id"])))
        return found

    def rows(
        self, include_excluded: bool = False, session_id: int | None = None, purpose: str | None = "calibration",
        only_excluded: bool = False,
    ) -> list[StoredPose]:
        """Stored poses in id order; by default only calibration poses that are not excluded.

        ``purpose`` is ``"calibration"`` (default: what a fit may use),
        ``"verification"``, or None for every pose; ``only_excluded`` gives
        the excluded poses alone.
        """
        return list(self.iter(include_excluded, session_id, purpose, only_excluded))

    def iter(
        self, include_excluded: bool = False, session_id: int | None = None, purpose: str | None = "calibration",
        only_excluded: bool = False, page: int = 5_000,
    ) -> Iterator[StoredPose]:
        """The poses of :meth:`rows`, read ``page`` at a time (a million poses in bounded memory)."""
        where, params = _pose_filter(include_excluded or only_excluded, purpose, session_id=session_id)
        if only_excluded:
            where.append("poses.excluded = 1")
        sql = "SELECT * FROM poses WHERE " + " AND ".join([*where, "poses.id > ?"]) + f" ORDER BY id LIMIT {int(page)}"
        last = -1
        while True:
            rows = self._read(sql, [*params, last])
            yield from (StoredPose(**r) for r in rows)
            if len(rows) < page:
                return
            last = rows[-1]["id"]

    def columns(self, include_excluded: bool = False, purpose: str | None = "calibration",
                ids: Sequence[int] | None = None, extras: bool = True) -> PoseColumns:
        """The poses a fit needs, as columns (id order; the same selection as
        :meth:`rows`, or with ``ids`` only those of them): far lighter than
        :meth:`rows` for a large database (100,000 poses: tens of MB, not hundreds).
        With ``extras=False`` the sessions, the settle spreads and the probes are
        left out (a report needs none of them; a third less to read)."""
        where, params = _pose_filter(include_excluded, purpose, ids=ids)
        numbers = ["poses.id", "count1", "count2", "count3", "x_m", "y_m", "z_m"]
        tags = ["hole", "height_mm", "elbow"]
        if extras:  # a spread not stored reads as -1 (a spread is never negative), NaN in the columns
            numbers += [f"ifnull(sd{j}_counts, -1.0)" for j in (1, 2, 3)]
            tags += ["session_id", "sessions.probe_id"]
        sql = (f"SELECT {', '.join(numbers + tags)} FROM poses"
               + (" LEFT JOIN sessions ON sessions.id = poses.session_id" if extras else "")
               + (" WHERE " + " AND ".join(where) if where else "") + " ORDER BY poses.id")
        store = self._store
        with store._lock, collector_paused():  # a million rows: tuples without cycles, not worth a collector pass
            try:
                return read_columns(store.db.conn.execute(sql, params), len(numbers), len(tags))
            except (sqlite3.Error, UnicodeDecodeError) as err:
                raise StorageError(f"cannot read database {store.path}: {damage_words(err)}") from err
            except (TypeError, ValueError) as err:  # text where a count or coordinate belongs
                raise StorageError(f"cannot read database {store.path}: a pose holds a value that is not a "
                                   f"number ({err}); the file may be damaged: restore it from a backup") from err

    def sessions_of(self, ids: Sequence[int]) -> list[PoseSessionSpan]:
        """The sessions the poses ``ids`` belong to (how many of ``ids`` each holds, and when the first and
        the last were taken), in session order."""
        where, params = _pose_filter(True, None, ids=ids)
        rows = self._read(
            "SELECT session_id, count(*) AS n_poses, min(coalesce(host_utc, created_utc)) AS first_utc,"
            " max(coalesce(host_utc, created_utc)) AS last_utc FROM poses WHERE " + " AND ".join(where)
            + " GROUP BY session_id ORDER BY session_id", params)
        return [PoseSessionSpan(r["session_id"], int(r["n_poses"]), r["first_utc"], r["last_utc"]) for r in rows]

    def excluded_since_fit(self, cal: StoredCalibration) -> list[tuple[int, str | None]]:
        """``(pose id, reason)`` of each pose ``cal`` was fitted with that is excluded now."""
        rows = self._read("SELECT id, excluded_reason FROM poses WHERE excluded = 1 AND id IN"
                          " (SELECT value FROM json_each(?)) ORDER BY id", (json.dumps(list(cal.pose_ids)),))
        return [(int(r["id"]), r["excluded_reason"]) for r in rows]

    def count(self, include_excluded: bool = False, purpose: str | None = "calibration") -> int:
        """How many poses are stored (by default calibration poses, not counting excluded ones).

        Read from ``pose_counts``, which triggers keep: the same cost at any size.
        """
        _purpose_filter(purpose, [], [])  # a purpose armcal knows, or None
        where: list[str] = [] if include_excluded else ["excluded = 0"]
        params: list[Any] = []
        if purpose is not None:
            where.append("purpose = ?")
            params.append(purpose)
        sql = "SELECT coalesce(sum(n), 0) AS n FROM pose_counts" + (" WHERE " + " AND ".join(where) if where else "")
        return int(self._read(sql, params)[0]["n"])

    def location_count(self, purpose: str | None = "calibration") -> int:
        """How many distinct locations (target and elbow) the non-excluded poses are at: copies of a
        pose count once (an untagged elbow counts as one, so this never over-counts).

        For one purpose, read from ``location_counts``, which triggers keep (the same cost at any
        size); over every purpose, counted.
        """
        if purpose is not None:
            _purpose_filter(purpose, [], [])
            rows = self._read("SELECT n FROM location_counts WHERE purpose = ?", (purpose,))
            return int(rows[0]["n"]) if rows else 0
        sql = ("SELECT count(DISTINCT CAST(round(x_m * 1e6) AS INTEGER) || ',' || CAST(round(y_m * 1e6) AS INTEGER)"
               " || ',' || CAST(round(z_m * 1e6) AS INTEGER) || ',' || coalesce(elbow, '')) AS n FROM poses WHERE "
               "excluded = 0")
        return int(self._read(sql)[0]["n"])

    # -- pages, totals and what a plan sums (any size, the same cost)

    def page(self, which: PoseFilter, cursor: int | None = None, limit: int = DEFAULT_PAGE,
             newest_first: bool = False) -> Page:
        """One page of :class:`StoredPose` (``limit`` of them) after ``cursor`` in id order.

        ``cursor`` is the ``next_cursor`` of the page before (None: the first
        page); ``newest_first`` pages from the newest pose down.
        """
        check_page(cursor, limit)
        terms, params = which.where()
        sql = "SELECT * FROM poses" + keyset(terms, params, cursor, newest_first)
        return Page.of(self._read(f"{sql} LIMIT {int(limit) + 1}", params), limit, lambda r: StoredPose(**r))

    def total(self, which: PoseFilter) -> int:
        """How many poses ``which`` selects: from ``pose_counts`` (kept by triggers) without a session,
        counted on the session's index with one."""
        terms, params = which.where()
        if which.session_id is None:
            sql = "SELECT coalesce(sum(n), 0) AS n FROM pose_counts" + (" WHERE " + " AND ".join(terms) if terms else "")
        else:
            sql = "SELECT count(*) AS n FROM poses WHERE " + " AND ".join(terms)
        return int(self._read(sql, params)[0]["n"])

    def slot_states(self) -> list[SlotState]:
        """Every tagged slot that holds a pose, with its counts (from ``slot_counts``, kept by triggers:
        at most a few rows a slot, however many poses)."""
        rows = self._read(
            "SELECT hole, height_mm, elbow, sum(CASE WHEN excluded = 0 AND purpose = 'calibration' THEN n ELSE 0 END)"
            " AS cal, sum(CASE WHEN excluded = 0 AND purpose = 'verification' THEN n ELSE 0 END) AS ver,"
            " sum(CASE WHEN excluded = 1 THEN n ELSE 0 END) AS exc FROM slot_counts GROUP BY hole, height_mm, elbow"
            " HAVING sum(n) > 0 ORDER BY hole, height_mm, elbow")
        return [SlotState(str(r["hole"]), float(r["height_mm"]), str(r["elbow"]), int(r["cal"]), int(r["ver"]),
                          int(r["exc"])) for r in rows]

    def planned_readings(self) -> ReadingGroups:
        """Every pose a plan sums, grouped by identical counts and slot (``reading_counts``, kept by
        triggers: a row a distinct reading, read without grouping a million poses)."""
        return read_groups(self._store, f"SELECT {GROUP_COLUMNS}, n FROM reading_counts WHERE n > 0", ())

    def readings_added(self, after_id: int, through_id: int) -> ReadingGroups:
        """The poses a plan sums with ``after_id < id <= through_id``, grouped (a range of the poses' ids)."""
        return read_groups(
            self._store,
            f"SELECT {GROUP_COLUMNS}, count(*) FROM poses WHERE {PLANNED.format(p='')}"
            f" AND id > ? AND id <= ? GROUP BY {GROUP_COLUMNS}", (after_id, through_id))

    def last_id(self) -> int:
        """The id of the last pose stored (0: none)."""
        return int(self._read("SELECT coalesce(max(id), 0) AS n FROM poses")[0]["n"])

    def planned_total(self) -> int:
        """How many poses a plan sums (from ``reading_counts``, kept by triggers)."""
        return int(self._read("SELECT coalesce(sum(n), 0) AS n FROM reading_counts")[0]["n"])
