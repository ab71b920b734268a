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

    pid = store.poses.add(PoseRecord(...))         # committed before it returns
    pids = store.poses.add_many([PoseRecord(...), ...])  # all or none, one transaction
    sid, pids = store.poses.import_records(records, ImportSource(operator=None, station_json=None,
                                           source_file=None, source_sha256=None), progress=None)
                                                   # session + poses, all or none
    store.sessions.imports_of(sha256) -> list[StoredSession]  # earlier imports of a file
    store.poses.exclude(pid, "wrong hole", actor="ana")  # soft delete, row kept; an audit row
    store.poses.include(pid, actor="ana")          # undo the exclusion; an audit row
    store.poses.get(pid) -> StoredPose
    store.poses.rows(include_excluded=False, session_id=None, purpose="calibration", only_excluded=False)
                                                   # -> list[StoredPose]; purpose None: all
    store.poses.iter(...)                          # the same, read a page at a time
    store.poses.columns(include_excluded=False, purpose="calibration", ids=None, extras=True)
                                                   # -> PoseColumns (arrays, for fits and reports)
    store.poses.sessions_of(ids) -> list[PoseSessionSpan]  # the sessions of these poses, with counts
    store.poses.count(include_excluded=False, purpose="calibration") -> int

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
    store.poses.excluded_since_fit(cal) -> list[(pose id, reason)]   # its poses excluded now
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
:meth:`store.poses.rows <daq.store.tables.poses.PosesTable.rows>` returns calibration poses unless asked otherwise, so a
fit never sees a verification pose.

Poses are never deleted (a trigger refuses ``DELETE``); at most one calibration
is active (a partial unique index refuses a second).  A :class:`Store` may be
shared between threads; its calls are serialised by a lock.
"""

from __future__ import annotations

import logging
import os
import sqlite3
import stat
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import AbstractContextManager, contextmanager
from pathlib import Path
from typing import Any

from sqlite_utils import Database

from calibrate.errors import DatabaseGone, StorageError
from daq.store import guard, identity
from daq.store.migrations import migrations
from daq.store.names import PURPOSES
from daq.store.schema import (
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
from daq.store.tables.base import damage_words
from daq.store.tables.calibrations import CalibrationsTable
from daq.store.tables.pose_columns import PoseColumns
from daq.store.tables.poses import PosesTable
from daq.store.tables.sessions import SessionsTable, StationBoardTable
from daq.timestamps import utc_now

__all__ = [
    "BUSY_TIMEOUT_S", "PURPOSES", "PoseColumns", "PoseRecord", "Store", "StoredAudit", "StoredCalibration", "StoredCertificate", "StoredCheck", "StoredPose", "StoredSession",
    "StoredVerification", "migrations", "open_store",
]

BUSY_TIMEOUT_S = 10.0
log = logging.getLogger("armcal.store")

_WRITE_HINTS = {
    "SQLITE_FULL": "the disk is full",
    "SQLITE_IOERR_WRITE": "a write failed: the disk is full, the file size limit (ulimit -f) is reached "
                          "or the device failed",
    "SQLITE_READONLY": "the database is read-only",
    "SQLITE_READONLY_DBMOVED": "the database file was moved or deleted while in use",
    "SQLITE_CANTOPEN": "a file beside the database (-wal, -shm) cannot be created: is its folder writable?",
}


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
    """See :func:`_open_store`: the checks read the files through descriptors the store then shares
    (:class:`daq.store.guard.HeldFiles`)."""
    with guard.holding() as held:
        return _open_store(path, create, serving, held)


def _open_store(path: str | Path, create: bool, serving: bool, held: guard.HeldFiles) -> Store:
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
    st = _reach(p, create, serving)
    conn = None
    try:
        conn = sqlite3.connect(
            str(p), timeout=BUSY_TIMEOUT_S, isolation_level=None, check_same_thread=False
        )
        db = _prepare(p, conn, st is not None, held, serving)
    except StorageError:
        if conn is not None:
            conn.close()
        raise
    except (sqlite3.DatabaseError, UnicodeDecodeError) as err:  # a damaged file: text that is no text
        if conn is not None:
            conn.close()
        raise StorageError(f"cannot open database {p}: {damage_words(err)}") from err
    try:
        opened = guard.FileGuard.capture(p, conn, serving)  # holds the files open until Store.close
    except StorageError:
        conn.close()
        raise
    except (OSError, sqlite3.Error) as err:
        conn.close()
        raise StorageError(f"cannot open database {p}: {getattr(err, 'strerror', None) or err}") from err
    return Store(p, db, opened)


def _reach(p: Path, create: bool, serving: bool) -> os.stat_result | None:
    """The database file's status (None: not there yet), once the path is one a store may open:
    not a directory, there unless ``create``, placed where only its owner may change it; its folder made."""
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
    return st


def _prepare(p: Path, conn: sqlite3.Connection, existed: bool, held: guard.HeldFiles, serving: bool) -> Database:
    """On a fresh connection: refuse a damaged file or another program's, enter WAL mode, and claim
    and migrate the file in one transaction."""
    conn.execute(f"PRAGMA busy_timeout = {int(BUSY_TIMEOUT_S * 1000)}")
    checked = None
    if existed and held.starts_as_sqlite(p):
        checked = _refuse_damaged(p, conn, held, serving)  # before anything is read from it or written to it
    kind, tables = identity.classify(conn)
    if kind == "foreign":
        shown_tables = ", ".join(tables[:6]) + (", ..." if len(tables) > 6 else "")
        raise StorageError(
            f"{p} is not an armcal database: it holds another program's tables ({shown_tables}); "
            "nothing was changed in it (give a new file or armcal's own database)")
    if checked is not None:  # armcal's own: its pass is remembered beside it (never beside another program's)
        checked.remember()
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
    return db


QUICK_CHECK_EXIT = StorageError.exit_code
"""The exit code of every command given a file that fails SQLite's quick check."""


def _quick_check(conn: sqlite3.Connection) -> str | None:
    """What ``PRAGMA quick_check`` finds wrong, or None when the file is sound."""
    try:
        rows = [r[0] for r in conn.execute("PRAGMA quick_check(5)").fetchall()]
    except (sqlite3.DatabaseError, UnicodeDecodeError) as err:
        return str(err)
    return None if rows == ["ok"] else "; ".join(str(r) for r in rows)


def _refuse_damaged(path: Path, conn: sqlite3.Connection, held: guard.HeldFiles,
                    serving: bool = False) -> guard.QuickCheck:
    """Refuse, before anything is read or written, a file failing SQLite's quick check (skipped for bytes
    that passed it before: :func:`daq.store.guard.quick_check_verdict`); what it found, otherwise."""
    checked = guard.quick_check_verdict(path, lambda: _quick_check(conn), held, serving)
    if checked.problem:
        raise StorageError(f"database {path} fails SQLite's integrity check ({checked.problem[:300]}): restore "
                           "it from a backup; nothing was read or changed")
    return checked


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
        self.audit = AuditTable(self)
        self.poses = PosesTable(self, self.audit, self.sessions)
        self.calibrations = CalibrationsTable(self, self.audit, self.poses)
        self.checks = ChecksTable(self)
        self.verifications = VerificationsTable(self)
        self.certificates = CertificatesTable(self, self.calibrations)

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
            return _quick_check(self.db.conn)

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
                store.poses.exclude(pid, "outlier")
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
                raise StorageError(f"cannot read database {self.path}: {damage_words(err)}") from err
            try:
                yield conn
            finally:
                if conn.in_transaction:
                    conn.execute("COMMIT")

    def read_rows(self, sql: str, params: Sequence[Any] = ()) -> list[sqlite3.Row]:
        """The rows of one read (a table object's; :class:`StorageError` for a damaged file)."""
        with self._lock:
            try:
                cur = self.db.conn.execute(sql, params)
                cur.row_factory = sqlite3.Row
                return cur.fetchall()
            except (sqlite3.Error, UnicodeDecodeError) as err:
                raise StorageError(f"cannot read database {self.path}: {damage_words(err)}") from err
