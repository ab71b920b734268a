"""The station's database: capture sessions, tagged poses and calibrations.

One SQLite file, opened through :func:`open_store`.  The schema is created and
upgraded by sqlite-utils :class:`~sqlite_utils.migrations.Migrations` (set
``"armcal"`` in :mod:`daq.store.migrations`; a new version of the schema is a new
migration function there, never an edit of an applied one).  The file is in WAL mode,
so a reader (the nightly calibration) reads while a writer (a capture session)
writes; every connection waits up to :data:`BUSY_TIMEOUT_S` for a lock instead
of failing at once, and runs with ``synchronous=FULL`` so that a commit is on
disk before the call that made it returns.

Every write is one ``BEGIN IMMEDIATE`` transaction: it either happens whole or
not at all, and a kill -9 at any moment leaves no half-written row.  Around
each commit the files must still be the ones opened (:meth:`Store.check_file`,
:mod:`daq.store.guard`): a database deleted, moved away or replaced, or whose
``-wal`` or ``-shm`` was deleted, replaced or cut short under a running
process, refuses every write from then on (``store.gone`` says why) instead of
committing into a file nobody can open again.  Each commit is checkpointed
into the database file at once, so a confirmed pose does not depend on the log.
Opening runs SQLite's quick check and refuses a damaged file.

API (rows are frozen pydantic models)::

    store = open_store(path, create=True)          # -> Store; StorageError if unusable
    sid = store.sessions.start(NewSession(operator=None, board_serial=None, firmware=None,
                               station_json=None, source="capture", temperature_c=None,
                               probe_id=None, probe_length_m=None))
    store.sessions.end(sid)
    store.sessions.get(sid) -> StoredSession;  store.sessions.rows() -> list[StoredSession]
    store.board.get() -> (serial, first UTC) | None;  store.board.claim(serial)

    pid = store.add_pose(PoseRecord(...))          # committed before it returns
    pids = store.add_poses([PoseRecord(...), ...]) # all or none, one transaction
    sid, pids = store.import_poses(records, operator=None, station_json=None,
                                   source_file=None, source_sha256=None, progress=None)
                                                   # session + poses, all or none
    store.sessions.imports_of(sha256) -> list[StoredSession]  # earlier imports of a file
    store.exclude_pose(pid, "wrong hole", actor="ana")  # soft delete, row kept; an audit row
    store.include_pose(pid, actor="ana")           # undo the exclusion; an audit row
    store.pose(pid) -> StoredPose
    store.poses(include_excluded=False, session_id=None, purpose="calibration", only_excluded=False)
                                                   # -> list[StoredPose]; purpose None: all
    store.iter_poses(...)                          # the same, read a page at a time
    store.pose_columns(include_excluded=False, purpose="calibration", ids=None, extras=True)
                                                   # -> PoseColumns (arrays, for fits and reports)
    store.pose_sessions(ids) -> list[dict]         # the sessions of these poses, with counts
    store.pose_count(include_excluded=False, purpose="calibration") -> int

    cid = store.calibrations.add(record, FittedValues(values15, pose_ids, method="lm",
                                 param_set="full", seed=0, station_json=None),
                                 activate=True, reason="...")
                                                   # record: daq.store.record.CalibrationRecord
    store.calibrations.rows() -> list[StoredCalibration]   # oldest first
    store.calibrations.get(cid) -> StoredCalibration
    store.calibrations.active() -> StoredCalibration | None
    store.calibrations.set_active(cid, reason="rollback", actor="ana")
                                                   # exactly one row is active; an audit row
    store.calibrations.activations() -> list[StoredActivation]  # history of set_active
    store.calibrations.release(cid, by="ana", reason="...", override_revocation=False)
                                                   # a person releases it: active, audit rows; a reason
                                                   # needed for poses excluded since its fit, an override
                                                   # (with a reason) for a revoked one
    store.excluded_since_fit(cal) -> list[(pose id, reason)]   # its poses excluded now
    store.calibrations.revoke(by="ana", reason="...", calibration_id=None)
                                                   # withdraw (default the active one); the one
                                                   # active before it comes back; -> now active id
    cert = store.certificates.number_for(cid, verification_sha256, simulated=False)
                                                   # -> StoredCertificate: issued once, then reused;
                                                   # None for a calibration nobody released (a draft)
    store.certificates.issued(cid, verification_sha256, simulated=False)
                                                   # -> StoredCertificate | None (a read, no write)
    store.certificates.last_number() -> int         # 0 when none was issued
    aid = store.audit.add("note", actor="ana", pose_id=12, reason="seen on the plate map",
                          calibration_from=None, calibration_to=None, detail={...})
    store.audit.rows(action=None, calibration_id=None, pose_id=None) -> list[StoredAudit]
                                                   # oldest first; the trail is never changed
    vid = store.verifications.add(result_dict, calibration_id=None, source="verify")
    store.verifications.rows(calibration_id=...) -> list[StoredVerification]  # oldest first
    store.verifications.last_of_each() -> dict[calibration id or None, StoredVerification]

    with store.transaction():                      # several calls, all or nothing
        ...

A pose's ``purpose`` is ``"calibration"`` (the default) or ``"verification"``:
:meth:`Store.poses` returns calibration poses unless asked otherwise, so a
fit never sees a verification pose.

Poses are never deleted (a trigger refuses ``DELETE``); at most one calibration
is active (a partial unique index refuses a second).  A :class:`Store` may be
shared between threads; its calls are serialised by a lock.
"""

from __future__ import annotations

import gc
import hashlib
import json
import logging
import os
import sqlite3
import stat
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import AbstractContextManager, contextmanager
from dataclasses import dataclass
from itertools import chain
from operator import itemgetter
from pathlib import Path
from typing import Any

from sqlite_utils import Database

from calibrate.errors import DatabaseGone, NotFound, StorageError
from calibrate.progress import ProgressCallback, report_step
from daq.store import guard, identity
from daq.store.migrations import count_rows, migrations, recount_locations
from daq.store.names import PURPOSES
from daq.store.schema import (
    POSE_COLUMNS,
    PoseRecord,
    StoredAudit,
    StoredCalibration,
    StoredCertificate,
    StoredCheck,
    StoredPose,
    StoredSession,
    StoredVerification,
)
from daq.store.tables import AuditTable, CertificatesTable, ChecksTable, VerificationsTable
from daq.store.tables.base import rowid
from daq.store.tables.calibrations import CalibrationsTable
from daq.store.tables.sessions import NewSession, SessionsTable, StationBoardTable
from daq.timestamps import utc_now

__all__ = [
    "BUSY_TIMEOUT_S", "PURPOSES", "PoseRecord", "Store", "StoredAudit", "StoredCalibration", "StoredCertificate", "StoredCheck", "StoredPose", "StoredSession",
    "StoredVerification", "migrations", "open_store",
]

BUSY_TIMEOUT_S = 10.0
log = logging.getLogger("armcal.store")
PROGRESS_ROWS = 5_000
"""Rows between two progress steps of an import."""

_POSE_INSERT_COLUMNS = (*POSE_COLUMNS, "created_utc")
_INSERT_POSE = (
    f"INSERT INTO poses ({', '.join(_POSE_INSERT_COLUMNS)}) VALUES ({', '.join('?' * len(_POSE_INSERT_COLUMNS))})"
)


_WRITE_HINTS = {
    "SQLITE_FULL": "the disk is full",
    "SQLITE_IOERR_WRITE": "a write failed: the disk is full, the file size limit (ulimit -f) is reached "
                          "or the device failed",
    "SQLITE_READONLY": "the database is read-only",
    "SQLITE_READONLY_DBMOVED": "the database file was moved or deleted while in use",
    "SQLITE_CANTOPEN": "a file beside the database (-wal, -shm) cannot be created: is its folder writable?",
}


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

    @staticmethod
    def key(rec: PoseRecord) -> bytes:
        hole = "" if rec.hole is None else rec.hole.strip().upper()
        height = "" if rec.height_mm is None else f"{rec.height_mm:.6f}"
        xyz = ",".join(str(round(v * 1e9)) for v in (rec.x_m, rec.y_m, rec.z_m))
        return f"{hole}|{height}|{rec.elbow or ''}|{xyz}|{rec.count1},{rec.count2},{rec.count3}".encode()

    def add(self, rec: PoseRecord) -> None:
        self._sum = (self._sum + int.from_bytes(hashlib.sha256(self.key(rec)).digest(), "big")) % (1 << 256)
        self.rows += 1

    def hexdigest(self) -> str:
        return f"{self._sum:064x}"


def _damage_words(err: Exception) -> str:
    if isinstance(err, UnicodeDecodeError):
        return "a text field is not valid UTF-8: the file is damaged (restore it from a backup)"
    name = getattr(err, "sqlite_errorname", None) or ""
    if name.startswith(("SQLITE_CORRUPT", "SQLITE_NOTADB")):
        return f"{err} (the file is damaged: restore it from a backup)"
    return str(err)


def describe_write_error(err: sqlite3.Error) -> str:
    """SQLite's message for a failed write, with what it most likely means for the station."""
    name = getattr(err, "sqlite_errorname", None) or ""
    hint = _WRITE_HINTS.get(name) or next(
        (h for k, h in _WRITE_HINTS.items() if name.startswith(k + "_")), None)
    return f"{err} ({name}: {hint})" if hint else f"{err}" + (f" ({name})" if name else "")


# -------------------------------------------------------------------- store

_SQLITE_DBCONFIG_NO_CKPT_ON_CLOSE = 1006


def _keep_log_on_close(conn: sqlite3.Connection) -> None:
    """Tell SQLite not to checkpoint this connection's log into the file when it closes.

    Used once the database's path holds another database's bytes (overwritten
    in place): a checkpoint at close would write this store's pages over them.
    """
    setconfig = getattr(conn, "setconfig", None)  # Python 3.12+
    if setconfig is not None:
        setconfig(_SQLITE_DBCONFIG_NO_CKPT_ON_CLOSE, True)
        return
    import _sqlite3
    import ctypes

    try:  # Python 3.11: the connection's sqlite3* follows the object header
        lib = ctypes.CDLL(_sqlite3.__file__)
        handle = ctypes.c_void_p.from_address(id(conn) + object.__basicsize__).value
        lib.sqlite3_db_filename.restype = ctypes.c_char_p
        lib.sqlite3_db_filename.argtypes = [ctypes.c_void_p, ctypes.c_char_p]
        name = lib.sqlite3_db_filename(handle, b"main")
        if name is None or os.path.realpath(name.decode()) != os.path.realpath(
                conn.execute("PRAGMA database_list").fetchone()[2]):
            return  # not the handle expected: leave SQLite's default
        out = ctypes.c_int(0)
        lib.sqlite3_db_config(ctypes.c_void_p(handle), _SQLITE_DBCONFIG_NO_CKPT_ON_CLOSE,
                              ctypes.c_int(1), ctypes.byref(out))
    except (OSError, AttributeError, ValueError):
        pass


def _enter_wal(conn: sqlite3.Connection) -> str:
    """Put the database in WAL mode; return the journal mode it is in.

    Switching a new file to WAL takes an exclusive lock, and SQLite answers
    "database is locked" at once (the busy timeout is not applied) when
    another process or thread is opening the same new file at that moment:
    retry until the busy timeout has passed.
    """
    deadline = time.monotonic() + BUSY_TIMEOUT_S
    while True:
        try:
            return str(conn.execute("PRAGMA journal_mode = WAL").fetchone()[0])
        except sqlite3.OperationalError as err:
            busy = (getattr(err, "sqlite_errorcode", 0) & 0xFF) in (sqlite3.SQLITE_BUSY, sqlite3.SQLITE_LOCKED)
            if not busy or time.monotonic() > deadline:
                raise
            time.sleep(0.01)


def open_store(path: str | Path, create: bool = True, serving: bool = False) -> Store:
    """Open (creating if needed) the database at ``path`` and bring its schema up to date.

    Parameters
    ----------
    path : str or Path
        The SQLite file.  Its parent directory is created if missing.
    create : bool
        When False, a missing file is a :class:`StorageError` instead of
        a new, empty database (for commands that only read).
    serving : bool
        The daemon opens it: the file must be its own user's (see
        :mod:`daq.store.guard`).

    Returns
    -------
    Store

    Raises
    ------
    StorageError
        When the path is a directory, not a database, unreadable, fails
        SQLite's quick check, is placed where others may change it (see
        :mod:`daq.store.guard`), or the schema cannot be applied.
    """
    p = Path(path).expanduser()
    try:
        st: os.stat_result | None = p.stat()
    except FileNotFoundError:
        st = None
    except OSError as err:  # a folder on the way that may not be searched, a loop of links, ...
        raise StorageError(f"cannot reach database {p}: {err.strerror}") from err
    if st is not None and stat.S_ISDIR(st.st_mode):
        raise StorageError(f"database path {p} is a directory, not a file")
    if not create and st is None:
        raise StorageError(f"database {p} does not exist (import or capture poses first)")
    guard.check_placement(p, serving)
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise StorageError(f"cannot create the directory for database {p}: {err.strerror}") from err
    conn = None
    try:
        conn = sqlite3.connect(
            str(p), timeout=BUSY_TIMEOUT_S, isolation_level=None, check_same_thread=False
        )
        conn.execute(f"PRAGMA busy_timeout = {int(BUSY_TIMEOUT_S * 1000)}")
        if st is not None and _starts_as_sqlite(p):
            _refuse_damaged(p, conn)  # before anything is read from it or written to it
        kind, tables = identity.classify(conn)
        if kind == "foreign":
            shown_tables = ", ".join(tables[:6]) + (", ..." if len(tables) > 6 else "")
            raise StorageError(
                f"{p} is not an armcal database: it holds another program's tables ({shown_tables}); "
                "nothing was changed in it (give a new file or armcal's own database)")
        mode = _enter_wal(conn)
        if str(mode).lower() != "wal":
            raise StorageError(f"database {p} cannot be put in WAL mode (journal mode is {mode})")
        conn.execute("PRAGMA synchronous = FULL")
        conn.execute("PRAGMA foreign_keys = ON")
        db = Database(conn)
        conn.execute("BEGIN IMMEDIATE")
        try:
            claimed = kind == "empty" or int(conn.execute("PRAGMA user_version").fetchone()[0]) == 0
            identity.claim(conn)
            migrations.apply(db)
            conn.execute("COMMIT")
        except BaseException:
            if conn.in_transaction:
                conn.execute("ROLLBACK")
            raise
        if claimed:  # put the header (application id, nonce) into the main file now
            conn.execute("PRAGMA wal_checkpoint(PASSIVE)").fetchall()
    except StorageError:
        if conn is not None:
            conn.close()
        raise
    except (sqlite3.DatabaseError, UnicodeDecodeError) as err:  # a damaged file: text that is no text
        if conn is not None:
            conn.close()
        raise StorageError(f"cannot open database {p}: {_damage_words(err)}") from err
    try:
        opened = guard.FileGuard.capture(p, conn, serving)  # holds the files open until Store.close
    except StorageError:
        conn.close()
        raise
    except (OSError, sqlite3.Error) as err:
        conn.close()
        raise StorageError(f"cannot open database {p}: {getattr(err, 'strerror', None) or err}") from err
    return Store(p, db, opened)


QUICK_CHECK_EXIT = StorageError.exit_code
"""The exit code of every command given a file that fails SQLite's quick check."""


def _quick_check(conn: sqlite3.Connection) -> str | None:
    """What ``PRAGMA quick_check`` finds wrong, or None when the file is sound."""
    try:
        rows = [r[0] for r in conn.execute("PRAGMA quick_check(5)").fetchall()]
    except (sqlite3.DatabaseError, UnicodeDecodeError) as err:
        return str(err)
    return None if rows == ["ok"] else "; ".join(str(r) for r in rows)


def _starts_as_sqlite(path: Path) -> bool:
    from daq.store.files import is_sqlite_file

    return is_sqlite_file(path)


def _refuse_damaged(path: Path, conn: sqlite3.Connection) -> None:
    """Refuse, before anything is read or written, a file failing SQLite's quick check."""
    problem = _quick_check(conn)
    if problem:
        raise StorageError(f"database {path} fails SQLite's integrity check ({problem[:300]}): restore it "
                           "from a backup; nothing was read or changed")


class Store:
    """A connection to the station's database; see the module docstring."""

    def __init__(self, path: Path, db: Database, opened: guard.FileGuard | None = None):
        self.path = path
        self.db = db
        self._lock = threading.RLock()
        self._guard = opened  # the files opened: every write checks them (daq.store.guard)
        self.gone: str | None = None  # why the file is no longer the database this store writes
        self._wal_released = False
        self._overwritten = False  # the path's bytes are another database's now: never write them back
        self._keep_log = False  # the log is not to be checkpointed through this connection's index
        self._unsettled: list[int] = []  # poses committed since the last complete checkpoint
        self.checkpoint_each_commit = True  # see _settle (benchmarks turn it off to measure its cost)
        self._session_clock: dict[int, float] = {}  # monotonic start of each session this store started
        self.monotonic: Callable[[], float] = time.monotonic  # the clock of session durations (tests: a fake)
        self.sessions = SessionsTable(self)
        self.board = StationBoardTable(self)
        self.calibrations = CalibrationsTable(self)
        self.audit = AuditTable(self)
        self.checks = ChecksTable(self)
        self.verifications = VerificationsTable(self)
        self.certificates = CertificatesTable(self)

    def check_file(self) -> None:
        """Refuse to write when the database file, its log or its index is no longer the one opened.

        SQLite keeps writing to the file it opened even after its name is
        removed, so a commit would "succeed" into a file nobody can open again.
        The path must still name the file opened (same device and inode, so
        linked: while the connection holds the file open its inode cannot be
        reused), with one name, and its ``-wal`` and ``-shm`` must be the ones
        in use (:meth:`daq.store.guard.FileGuard.problem`).

        Raises
        ------
        StorageError
            The file is gone or another one is in its place (:class:`DatabaseGone`;
            :attr:`gone` says why), or it has a second name (this write only).
        """
        if self._guard is None:
            return
        if self.gone is None:
            self._check_path()
            if self.gone is not None and not self.db.conn.in_transaction:
                self._release_wal()
        if self.gone is not None:
            raise DatabaseGone(f"{self.gone}: nothing stored")

    def _check_path(self) -> None:
        if self.gone is None and self._guard is not None:
            try:
                found = self._guard.problem()
            except OSError as err:  # not known to be gone: refuse this write only
                raise StorageError(f"database {self.path} cannot be checked: {err.strerror or err}: "
                                   "nothing stored") from err
            if found is not None:
                self._refuse(found)

    def _refuse(self, found: guard.Problem) -> None:
        """Stop writing for ``found``'s reason (a second name refuses this write only)."""
        if found.kind == "links":
            raise StorageError(f"{found.why}: nothing stored")
        self.gone = found.why
        if found.kind == "cut" and found.lost:
            lost = ", ".join(str(i) for i in self._unsettled[:20])
            more = f" and {len(self._unsettled) - 20} more" if len(self._unsettled) > 20 else ""
            self.gone += (": what was committed since the last checkpoint is lost"
                          + (f" (poses {lost}{more})" if lost else ""))
        self._overwritten = found.kind == "overwritten"
        if found.kind in ("overwritten", "index", "cut"):  # never checkpoint through a stale index or a cut log
            self._keep_log = True
            _keep_log_on_close(self.db.conn)
        log.error("database %s: %s", self.path, self.gone)

    def _check_log(self, conn: sqlite3.Connection) -> None:
        """Inside a fresh ``BEGIN IMMEDIATE``: the log holds what its index lists, or it is dealt with.

        A log cut short whose every frame was already checkpointed into the
        file has lost nothing: it is reset (the transaction begins again on an
        empty log) and the fact is logged.  One that lost frames refuses every
        write from now on, naming the poses that were in them.
        """
        if self._guard is None:
            return
        self.check_file()
        found = self._guard.log_problem()
        if found is None:
            return
        if found.lost:
            self._refuse(found)
            self.check_file()
        conn.execute("ROLLBACK")
        reset = conn.execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchone()
        conn.execute("BEGIN IMMEDIATE")
        if reset is None or reset[0] != 0 or self._guard.log_problem() is not None:
            self._refuse(guard.Problem(f"{found.why}; it could not be reset", "cut", lost=False))
            self.check_file()
        log.warning("database %s: %s; every change was already in the database file: nothing lost, the log was "
                    "reset", self.path, found.why)

    def _settle(self, conn: sqlite3.Connection) -> None:
        """Checkpoint what was just committed into the database file (no wait for readers).

        A pose is confirmed once its commit is in the log (``synchronous=FULL``);
        copied into the file at once it no longer depends on the log at all, so a
        log cut or lost under the store takes nothing confirmed with it.  A
        reader still at an older snapshot keeps the newest frames in the log
        until the next commit's checkpoint; the poses not yet in the file are
        remembered, and named if their log is lost.
        """
        if self._guard is None or self.gone is not None or not self.checkpoint_each_commit:
            return
        try:
            busy, frames, done = conn.execute("PRAGMA wal_checkpoint(PASSIVE)").fetchone()
        except sqlite3.Error:
            return
        if busy == 0 and frames >= 0 and done == frames:
            self._unsettled.clear()

    def _note_unsettled(self, pose_ids: Sequence[int]) -> None:
        state = None if self._guard is None else self._guard.log_state()
        if state is not None and state.backfilled < state.frames:
            self._unsettled.extend(pose_ids)

    def _release_wal(self) -> None:
        """Move what the WAL holds into the file this store opened, and empty the WAL.

        Once the file's name is gone, the ``-wal`` file beside that name would be
        replayed onto whatever database is created or put there next.  Flushed and
        emptied, it holds nothing to replay; the rows are in the file opened (still
        readable where it was moved to, if it was moved).
        """
        if self._wal_released or self._overwritten or self._keep_log:
            return  # in place: the log's pages belong to the file opened, not to what is there now
        self._wal_released = True
        try:
            with self._lock:
                self.db.conn.execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchall()
        except sqlite3.Error:
            pass  # the store refuses every write from now on all the same

    # -- plumbing

    def close(self) -> None:
        """Close the connection.

        When the file was overwritten in place by another database, the log
        this store wrote is moved aside (``NAME-wal.orphaned-UTC``) after the
        close, so that nothing replays it onto the other database's pages.
        """
        with self._lock:
            self.db.close()
            if self._guard is not None:
                self._guard.release()  # only now: closing it earlier would drop SQLite's locks
            if self._overwritten and self._guard is not None and self._guard.wal is not None:
                wal = identity.wal_path(self.path)
                try:
                    if guard.same_file(os.stat(wal), self._guard.wal):
                        stamp = utc_now().replace(":", "")
                        os.replace(wal, wal.with_name(f"{wal.name}.orphaned-{stamp}"))
                        identity.shm_path(self.path).unlink(missing_ok=True)
                except OSError:
                    pass  # nothing of ours is there to move

    def serve_exclusively(self) -> None:
        """Hold the database for one daemon: a second one on the same file is refused.

        One database belongs to one station (one arm, one board): two daemons
        on one file would mix two arms' poses.  The hold is an exclusive
        ``flock`` on the file, released when the store closes (or the process
        dies).

        Raises
        ------
        StorageError
            Another process serves this database.
        """
        if self._guard is None or not self._guard.lock_exclusive():
            raise StorageError(
                f"another armcal daemon already serves database {self.path}: one database belongs to one "
                "station; stop that daemon, or give this board its own database")

    def integrity_problem(self) -> str | None:
        """What ``PRAGMA quick_check`` finds wrong with the file, or None when it is sound."""
        with self._lock:
            try:
                rows = [r[0] for r in self.db.conn.execute("PRAGMA quick_check(5)").fetchall()]
            except sqlite3.DatabaseError as err:
                return str(err)
        return None if rows == ["ok"] else "; ".join(str(r) for r in rows)

    def check_integrity(self) -> None:
        """Refuse a database that fails SQLite's quick check (a fit must never read a damaged file).

        Raises
        ------
        StorageError
        """
        problem = self.integrity_problem()
        if problem:
            raise StorageError(f"database {self.path} fails SQLite's integrity check ({problem[:300]}): "
                               "restore it from a backup; nothing was fitted")

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @contextmanager
    def _write(self) -> Iterator[sqlite3.Connection]:
        """One ``BEGIN IMMEDIATE`` transaction: committed whole or rolled back."""
        with self._lock:
            conn = self.db.conn
            if conn.in_transaction:  # nested call: part of the outer transaction
                yield conn
                return
            try:
                conn.execute("BEGIN IMMEDIATE")
                try:
                    self._check_log(conn)  # the files are the ones opened, the log holds what its index lists
                    yield conn
                    self.check_file()  # never commit into a file that is no longer the database
                    conn.execute("COMMIT")
                except BaseException:
                    if conn.in_transaction:
                        conn.execute("ROLLBACK")
                    if self.gone is not None:
                        self._release_wal()
                    raise
                self._settle(conn)
            except sqlite3.Error as err:
                raise StorageError(f"cannot write to database {self.path}: {describe_write_error(err)}") from err

    def transaction(self) -> AbstractContextManager[sqlite3.Connection]:
        """Group several calls into one all-or-nothing ``BEGIN IMMEDIATE`` transaction.

        Calls made inside the block join it; an exception rolls all of them back::

            with store.transaction():
                store.exclude_pose(pid, "outlier")
                store.calibrations.add(...)
        """
        return self._write()

    @contextmanager
    def snapshot(self) -> Iterator[sqlite3.Connection]:
        """Several reads that see one state of the file (one read transaction; this store's
        other calls wait meanwhile).  Inside a write transaction, part of it."""
        with self._lock:
            conn = self.db.conn
            if conn.in_transaction:
                yield conn
                return
            try:
                conn.execute("BEGIN")
            except sqlite3.Error as err:
                raise StorageError(f"cannot read database {self.path}: {_damage_words(err)}") from err
            try:
                yield conn
            finally:
                if conn.in_transaction:
                    conn.execute("COMMIT")

    def _query(self, sql: str, params: Sequence[Any] = ()) -> list[dict[str, Any]]:
        with self._lock:
            try:
                cur = self.db.conn.execute(sql, params)
                names = [d[0] for d in cur.description]
                return [dict(zip(names, row)) for row in cur.fetchall()]
            except (sqlite3.Error, UnicodeDecodeError) as err:
                raise StorageError(f"cannot read database {self.path}: {_damage_words(err)}") from err

    def read_rows(self, sql: str, params: Sequence[Any] = ()) -> list[sqlite3.Row]:
        """The rows of one read (a table object's; :class:`StorageError` for a damaged file)."""
        with self._lock:
            try:
                cur = self.db.conn.execute(sql, params)
                cur.row_factory = sqlite3.Row
                return cur.fetchall()
            except (sqlite3.Error, UnicodeDecodeError) as err:
                raise StorageError(f"cannot read database {self.path}: {_damage_words(err)}") from err

    # -- poses

    def tags_at(self, hole: str, height_mm: float,
                purpose: str = "calibration") -> list[tuple[str, float, str, int]]:
        """``(hole, height_mm, elbow, pose id)`` for each elbow with a non-excluded pose at one hole and height.

        What a capture's duplicate check needs (the id names the earlier pose), in
        two indexed look-ups: the cost does not grow with the number of poses the
        station holds.
        """
        found = []
        for elbow in ("up", "down"):
            rows = self._query(
                "SELECT id FROM poses WHERE hole = ? AND height_mm = ? AND elbow = ? AND excluded = 0"
                " AND purpose = ? ORDER BY id LIMIT 1", (hole, float(height_mm), elbow, purpose))
            if rows:
                found.append((hole, float(height_mm), elbow, int(rows[0]["id"])))
        return found

    # -- poses

    @staticmethod
    def _pose_values(rec: PoseRecord, created_utc: str, session_id: int | None = None) -> list[Any]:
        fields = rec.__dict__  # a pydantic model's field values: no model_dump, no getattr, per row
        values = [fields[c] for c in POSE_COLUMNS]
        if session_id is not None:
            values[POSE_COLUMNS.index("session_id")] = session_id
        values.append(created_utc)
        return values

    def _insert_pose(self, conn: sqlite3.Connection, rec: PoseRecord, created_utc: str,
                     session_id: int | None = None) -> int:
        cur = conn.execute(_INSERT_POSE, self._pose_values(rec, created_utc, session_id))
        return rowid(cur)

    @staticmethod
    def _insert_many(conn: sqlite3.Connection, rows: list[list[Any]]) -> range:
        """Insert ``rows`` with one ``executemany``; their ids (the write lock is held, so nobody else
        inserts meanwhile and the ids follow the last one: checked)."""
        before = int(conn.execute("SELECT coalesce(max(id), 0) FROM poses").fetchone()[0])
        conn.executemany(_INSERT_POSE, rows)
        after = int(conn.execute("SELECT coalesce(max(id), 0) FROM poses").fetchone()[0])
        if after - before != len(rows):
            raise StorageError(f"{len(rows)} poses stored, but the ids went from {before} to {after}")
        return range(before + 1, after + 1)

    def add_pose(self, rec: PoseRecord) -> int:
        """Store one pose in its own transaction; it is on disk when this returns.

        Returns
        -------
        int
            The new pose's id.
        """
        with self._write() as conn:
            pid = self._insert_pose(conn, rec, utc_now())
        self._note_unsettled([pid])
        return pid

    def add_poses(self, recs: Iterable[PoseRecord]) -> list[int]:
        """Store several poses in one transaction: all of them, or none.

        ``recs`` may be a generator: an exception it raises rolls back the
        poses stored before it.
        """
        now = utc_now()
        with self._write() as conn:
            ids = [self._insert_pose(conn, r, now) for r in recs]
        self._note_unsettled(ids)
        return ids

    def import_poses(
        self,
        recs: Iterable[PoseRecord],
        operator: str | None = None,
        station_json: str | None = None,
        source_file: str | None = None,
        source_sha256: str | Callable[[], str] | None = None,
        temperature_c: float | None = None,
        probe_id: str | None = None,
        probe_length_m: float | None = None,
        progress: ProgressCallback | None = None,
    ) -> tuple[int, list[int]]:
        """Create an ``import`` session holding ``recs``, all in one transaction.

        Parameters
        ----------
        recs : iterable of PoseRecord
            The poses; their ``session_id`` is set to the new session.  A
            generator is consumed as it goes (a file streamed in chunks); an
            exception it raises rolls the whole import back.
        operator, station_json : str, optional
            Stored with the session.
        probe_id, probe_length_m : optional
            The probe the poses were taken with, stored with the session.
        source_file : str, optional
            The imported file's name.
        source_sha256 : str or callable, optional
            The SHA-256 of the file's bytes (see :meth:`imports_of`), or a
            function giving it, called once every pose is stored (the hash of
            a stream is known only once it is read).
        progress : callable(Step), optional
            Told the rows stored so far (stage ``import``, unit ``rows``)
            every :data:`PROGRESS_ROWS` rows and at the end.

        Returns
        -------
        (session_id, pose_ids)
        """
        with self._write() as conn:
            sid = self.sessions.start(NewSession(operator=operator, station_json=station_json, source="import",
                                                 temperature_c=temperature_c, probe_id=probe_id,
                                                 probe_length_m=probe_length_m))
            now = utc_now()
            ids: list[int] = []
            content = RowsDigest()
            chunk: list[list[Any]] = []
            with self.counting_in_bulk() as counted:
                for r in recs:  # a chunk of rows a statement, counted a chunk at a time
                    chunk.append(self._pose_values(r, now, session_id=sid))
                    content.add(r)
                    if len(chunk) == PROGRESS_ROWS:
                        ids.extend(self._insert_many(conn, chunk))
                        chunk.clear()
                        counted(ids[-1])
                        if progress is not None:
                            report_step(progress, "import", len(ids), unit="rows")
                if chunk:
                    ids.extend(self._insert_many(conn, chunk))
                counted(ids[-1] if ids else None)
            report_step(progress, "import", len(ids), unit="rows")
            digest = source_sha256() if callable(source_sha256) else source_sha256
            self.sessions.record_source(sid, source_file, digest, content.hexdigest())
            self.sessions.end(sid)
        return sid, ids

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
            last = int(conn.execute("SELECT coalesce(max(id), 0) FROM poses").fetchone()[0])
            conn.execute("INSERT INTO bulk_rows (id) VALUES (1)")
            done = [last]

            def counted(through_id: int | None) -> None:
                if through_id is not None and through_id > done[0]:
                    count_rows(conn, done[0], through_id)
                    done[0] = through_id

            try:
                yield counted
            finally:  # whatever happened, the rows stored are counted and the triggers count again
                counted(int(conn.execute("SELECT coalesce(max(id), 0) FROM poses").fetchone()[0]))
                recount_locations(conn)
                conn.execute("DELETE FROM bulk_rows")

    def exclude_pose(self, pose_id: int, reason: str, actor: str | None = None) -> None:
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
            self.audit.add("exclude", actor=actor, pose_id=pose_id, reason=reason)

    def include_pose(self, pose_id: int, actor: str | None = None, reason: str | None = None) -> None:
        """Undo :meth:`exclude_pose` (with its audit row; a pose not excluded is left as it is)."""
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
            self.audit.add("include", actor=actor, pose_id=pose_id, reason=reason,
                           detail={"excluded_reason": row[1]})

    def pose(self, pose_id: int) -> StoredPose:
        """The pose with this id, excluded or not (InputError if there is none)."""
        rows = self._query("SELECT * FROM poses WHERE id = ?", (pose_id,))
        if not rows:
            raise NotFound(f"no pose with id {pose_id}")
        return StoredPose(**rows[0])

    @staticmethod
    def _purpose_filter(purpose: str | None, where: list[str], params: list[Any]) -> None:
        if purpose is None:
            return
        if purpose not in PURPOSES:
            raise ValueError(f"purpose must be one of {PURPOSES} or None, not {purpose!r}")
        where.append("poses.purpose = ?")
        params.append(purpose)

    def poses(
        self, include_excluded: bool = False, session_id: int | None = None, purpose: str | None = "calibration",
        only_excluded: bool = False,
    ) -> list[StoredPose]:
        """Stored poses in id order; by default only calibration poses that are not excluded.

        ``purpose`` is ``"calibration"`` (default: what a fit may use),
        ``"verification"``, or None for every pose; ``only_excluded`` gives
        the excluded poses alone.
        """
        return list(self.iter_poses(include_excluded, session_id, purpose, only_excluded))

    def iter_poses(
        self, include_excluded: bool = False, session_id: int | None = None, purpose: str | None = "calibration",
        only_excluded: bool = False, page: int = 5_000,
    ) -> Iterator[StoredPose]:
        """The poses of :meth:`poses`, read ``page`` at a time (a million poses in bounded memory)."""
        where, params = self._pose_filter(include_excluded or only_excluded, purpose, session_id=session_id)
        if only_excluded:
            where.append("poses.excluded = 1")
        sql = "SELECT * FROM poses WHERE " + " AND ".join([*where, "poses.id > ?"]) + f" ORDER BY id LIMIT {int(page)}"
        last = -1
        while True:
            rows = self._query(sql, [*params, last])
            yield from (StoredPose(**r) for r in rows)
            if len(rows) < page:
                return
            last = rows[-1]["id"]

    def _pose_filter(self, include_excluded: bool, purpose: str | None, session_id: int | None = None,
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
        self._purpose_filter(purpose, where, params)
        return where, params

    def pose_columns(self, include_excluded: bool = False, purpose: str | None = "calibration",
                     ids: Sequence[int] | None = None, extras: bool = True) -> PoseColumns:
        """The poses a fit needs, as columns (id order; the same selection as
        :meth:`poses`, or with ``ids`` only those of them): far lighter than
        :meth:`poses` for a large database (100,000 poses: tens of MB, not hundreds).
        With ``extras=False`` the sessions, the settle spreads and the probes are
        left out (a report needs none of them; a third less to read)."""
        where, params = self._pose_filter(include_excluded, purpose, ids=ids)
        numbers = ["poses.id", "count1", "count2", "count3", "x_m", "y_m", "z_m"]
        tags = ["hole", "height_mm", "elbow"]
        if extras:  # a spread not stored reads as -1 (a spread is never negative), NaN in the columns
            numbers += [f"ifnull(sd{j}_counts, -1.0)" for j in (1, 2, 3)]
            tags += ["session_id", "sessions.probe_id"]
        sql = (f"SELECT {', '.join(numbers + tags)} FROM poses"
               + (" LEFT JOIN sessions ON sessions.id = poses.session_id" if extras else "")
               + (" WHERE " + " AND ".join(where) if where else "") + " ORDER BY poses.id")
        with self._lock, _collector_paused():  # a million rows: tuples without cycles, not worth a collector pass
            try:
                return _read_columns(self.db.conn.execute(sql, params), len(numbers), len(tags))
            except (sqlite3.Error, UnicodeDecodeError) as err:
                raise StorageError(f"cannot read database {self.path}: {_damage_words(err)}") from err
            except (TypeError, ValueError) as err:  # text where a count or coordinate belongs
                raise StorageError(f"cannot read database {self.path}: a pose holds a value that is not a "
                                   f"number ({err}); the file may be damaged: restore it from a backup") from err

    def pose_sessions(self, ids: Sequence[int]) -> list[dict[str, Any]]:
        """The sessions the poses ``ids`` belong to: ``session_id``, ``n_poses`` (of
        ``ids``), ``first_utc`` and ``last_utc`` (when taken), in session order."""
        where, params = self._pose_filter(True, None, ids=ids)
        return self._query(
            "SELECT session_id, count(*) AS n_poses, min(coalesce(host_utc, created_utc)) AS first_utc,"
            " max(coalesce(host_utc, created_utc)) AS last_utc FROM poses WHERE " + " AND ".join(where)
            + " GROUP BY session_id ORDER BY session_id", params)

    def pose_count(self, include_excluded: bool = False, purpose: str | None = "calibration") -> int:
        """How many poses are stored (by default calibration poses, not counting excluded ones).

        Read from ``pose_counts``, which triggers keep: the same cost at any size.
        """
        self._purpose_filter(purpose, [], [])  # a purpose armcal knows, or None
        where: list[str] = [] if include_excluded else ["excluded = 0"]
        params: list[Any] = []
        if purpose is not None:
            where.append("purpose = ?")
            params.append(purpose)
        sql = "SELECT coalesce(sum(n), 0) AS n FROM pose_counts" + (" WHERE " + " AND ".join(where) if where else "")
        return int(self._query(sql, params)[0]["n"])

    def location_count(self, purpose: str | None = "calibration") -> int:
        """How many distinct locations (target and elbow) the non-excluded poses are at: copies of a
        pose count once (an untagged elbow counts as one, so this never over-counts).

        For one purpose, read from ``location_counts``, which triggers keep (the same cost at any
        size); over every purpose, counted.
        """
        if purpose is not None:
            self._purpose_filter(purpose, [], [])
            rows = self._query("SELECT n FROM location_counts WHERE purpose = ?", (purpose,))
            return int(rows[0]["n"]) if rows else 0
        where: list[str] = ["excluded = 0"]
        params: list[Any] = []
        self._purpose_filter(purpose, where, params)
        sql = ("SELECT count(DISTINCT CAST(round(x_m * 1e6) AS INTEGER) || ',' || CAST(round(y_m * 1e6) AS INTEGER)"
               " || ',' || CAST(round(z_m * 1e6) AS INTEGER) || ',' || coalesce(elbow, '')) AS n FROM poses WHERE "
               + " AND ".join(where))
        return int(self._query(sql, params)[0]["n"])

    def excluded_since_fit(self, cal: StoredCalibration) -> list[tuple[int, str | None]]:
        """``(pose id, reason)`` of each pose ``cal`` was fitted with that is excluded now."""
        rows = self._query("SELECT id, excluded_reason FROM poses WHERE excluded = 1 AND id IN"
                           " (SELECT value FROM json_each(?)) ORDER BY id", (json.dumps(list(cal.pose_ids)),))
        return [(int(r["id"]), r["excluded_reason"]) for r in rows]

@contextmanager
def _collector_paused() -> Iterator[None]:
    """Python's cyclic garbage collector off for a bulk read (on again after, as it was)."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


_COLUMN_CHUNK = 50_000  # rows fetched at a time into the columns


def _read_columns(cursor: sqlite3.Cursor, n_numbers: int, n_tags: int) -> PoseColumns:
    """The rows of :meth:`Store.pose_columns`'s query (its numbers first, then its tags) as
    columns, ``_COLUMN_CHUNK`` rows at a time: the numbers straight into one float array, the
    tags as shared objects (a million poses hold a few hundred distinct holes, heights,
    elbows, sessions and probes), so that no row outlives its chunk."""
    import numpy as np

    numbers = itemgetter(slice(0, n_numbers))
    blocks: list[np.ndarray] = []
    tags: list[list] = [[] for _ in range(n_tags)]
    shared: dict[object, object] = {}
    while rows := cursor.fetchmany(_COLUMN_CHUNK):
        flat = np.fromiter(chain.from_iterable(map(numbers, rows)), dtype=np.float64, count=len(rows) * n_numbers)
        blocks.append(flat.reshape(len(rows), n_numbers))
        for j, column in enumerate(tags):
            values = list(map(itemgetter(n_numbers + j), rows))
            column.extend(map(shared.setdefault, values, values))
        del rows
    if not blocks:
        return PoseColumns(np.zeros(0, dtype=np.int64), np.zeros((0, 3), dtype=int), np.zeros((0, 3)), (), (), ())
    data = np.concatenate(blocks) if len(blocks) > 1 else blocks[0]
    del blocks
    base = (data[:, 0].astype(np.int64), data[:, 1:4].astype(np.int64), np.ascontiguousarray(data[:, 4:7]),
            tuple(tags[0]), tuple(tags[1]), tuple(tags[2]))
    if n_tags == 3:
        return PoseColumns(*base)
    spreads = np.ascontiguousarray(data[:, 7:10])
    spreads[spreads < 0] = np.nan
    return PoseColumns(*base, tuple(tags[3]), spreads, tuple(tags[4]))


@dataclass(frozen=True)
class PoseColumns:
    """Stored poses as columns, for fitting (:meth:`Store.pose_columns`).

    ``ids`` (N,), ``counts`` (N, 3) raw encoder counts, ``targets_m`` (N, 3)
    known tip positions (m), and per pose ``holes``, ``heights_mm`` and
    ``elbows`` (None where not tagged), ``sessions`` (session ids),
    ``sd_counts`` (N, 3) the joints' count standard deviations while the arm
    settled (NaN where not stored) and ``probes`` (the session's probe id).
    """

    ids: Any
    counts: Any
    targets_m: Any
    holes: tuple
    heights_mm: tuple
    elbows: tuple
    sessions: tuple = ()
    sd_counts: Any = None
    probes: tuple = ()

    def __len__(self) -> int:
        return len(self.ids)

    @classmethod
    def of(cls, poses: Sequence[Any]) -> PoseColumns:
        """The columns of a list of :class:`StoredPose` (or records; a missing id is -1)."""
        import numpy as np

        return cls(
            np.array([getattr(p, "id", -1) for p in poses], dtype=np.int64),
            np.array([p.counts for p in poses], dtype=int).reshape(-1, 3),
            np.array([p.position_m for p in poses], dtype=float).reshape(-1, 3),
            tuple(p.hole for p in poses), tuple(p.height_mm for p in poses), tuple(p.elbow for p in poses),
            tuple(getattr(p, "session_id", None) for p in poses),
            np.array([[np.nan if v is None else v for v in (getattr(p, f"sd{j}_counts", None) for j in (1, 2, 3))]
                      for p in poses], dtype=float).reshape(-1, 3),
        )

    def without(self, pose_ids) -> PoseColumns:
        """The same columns less the poses ``pose_ids``."""
        import numpy as np

        keep = ~np.isin(self.ids, np.asarray(list(pose_ids), dtype=np.int64))
        return self.subset(keep)

    def rows(self, index) -> PoseColumns:
        """The same columns for the poses at the increasing row indices ``index``."""
        import numpy as np

        keep = np.zeros(len(self), dtype=bool)
        keep[np.asarray(index, dtype=np.int64)] = True
        return self.subset(keep)

    def subset(self, keep) -> PoseColumns:
        """The same columns for the poses where the boolean mask ``keep`` (N,) is true."""
        import numpy as np

        keep = np.asarray(keep, dtype=bool)
        idx = np.flatnonzero(keep)

        def pick(col: tuple) -> tuple:
            return tuple(col[i] for i in idx) if col else ()

        return PoseColumns(self.ids[keep], self.counts[keep], self.targets_m[keep], pick(self.holes),
                           pick(self.heights_mm), pick(self.elbows), pick(self.sessions),
                           None if self.sd_counts is None else self.sd_counts[keep], pick(self.probes))
