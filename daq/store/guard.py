"""The store's guard: it writes only through files it has just checked.

One place for every check of the files under a :class:`~daq.store.storage.Store`,
made where the store opens the database and again around every write:

**Placement** (:func:`check_placement`, at open, by every command).  The
database is a regular file with one name (a hard link would give SQLite a
second ``-wal`` and ``-shm`` beside the other name: two logs for one file,
the station split in two), owned by the daemon's user (``serving``: the daemon
itself) or, for the other commands, by a user they trust (themselves, root,
the station's service user), in a folder only such a user may change: owned
by one, and writable by no group or other users unless it has the sticky bit
(``/tmp``: then only a file's owner may move it, and the database's own files
must be the trusted user's).  A command's folder may also be writable by the
owner's private group (a group of that user alone, as many systems make).

**Identity** (:meth:`FileGuard.problem`, before every commit).  The path still
names the file opened (device and inode) and it has one name; the ``-wal``
and ``-shm`` files are still the ones the connection uses (SQLite keeps
writing into an unlinked log, and a second process would build a fresh index
beside a deleted ``-shm``: two writers that do not see each other, each
overwriting the other's frames); the main file was not overwritten in place
(its header no longer carries this file's nonce or application id, or it
shrank: SQLite never shrinks a file without a VACUUM, which armcal does not
run).

**The log** (:meth:`FileGuard.log_problem`, right after ``BEGIN IMMEDIATE``,
when the store holds the write lock and the log and its index agree).  The
``-wal`` holds every frame its index lists (its size is at least
``32 + frames × (24 + page size)``) and starts with the index's salt.  A log
cut short (``truncate -s 0 DB-wal``) or rewritten under the store fails it.
``Problem.lost`` tells whether frames not yet checkpointed into the main
file were in what was cut.

An older copy of the *same* database of the same size, copied over it in
place, carries the same header and is not told apart: the check is one of
identity, not of content.

**The quick check's verdict** (:func:`quick_check_verdict`, at open, by every
command).  SQLite's ``PRAGMA quick_check`` reads the whole file (3.7 s at a
million poses at load 8, 0.7 s of CPU); its verdict depends on nothing but the bytes it reads and the
SQLite that reads them.  So a pass is remembered by content: the SHA-256 of
the database file and of its ``-wal`` (a missing log as an empty one), with
SQLite's version, in ``NAME-verdict`` beside the database (the last
:data:`VERDICTS_KEPT`).  A command whose files hash to a remembered pass does
not run the check again (the hash costs 0.17 s of CPU at a million poses,
``benchmarks/bench_verdict.py``); any other bytes (a flipped byte, whatever its times say; a
copy; a log written since) are checked in full.  A pass is remembered only
when the bytes hashed before the check are still the bytes after it, and a
verdict file is believed only when it could be the database's own: a regular
file with one name, of a trusted owner, that no group or other user may
write (not a link); else it is neither believed nor replaced.
"""

from __future__ import annotations

import os
import sqlite3
import stat
import sys
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from calibrate.errors import StorageError
from daq.store.identity import (
    ARMCAL_APPLICATION_ID,
    SQLITE_MAGIC,
    header_fields,
    read_header,
    shm_path,
    wal_path,
)

SERVICE_USER_ENV = "ARMCAL_SERVICE_USER"
DEFAULT_SERVICE_USER = "armcal"

_WAL_HEADER_BYTES = 32
_WAL_FRAME_HEADER_BYTES = 24
_SHM_HEADER_BYTES = 136  # two copies of the 48-byte index header, then the checkpoint info

ProblemKind = Literal["gone", "overwritten", "index", "cut", "links"]


@dataclass(frozen=True)
class Problem:
    """What is wrong with the files under a store.

    ``kind``: ``gone`` (the path names another file or none), ``overwritten``
    (the path's bytes are another database's now), ``index`` (the ``-shm`` was
    deleted or replaced), ``cut`` (the ``-wal`` lacks frames its index lists,
    or its header is not the index's), ``links`` (the file has another name).
    ``lost``: for ``cut``, frames that were not yet in the main file are gone.
    """

    why: str
    kind: ProblemKind
    lost: bool = False


def service_uid() -> int | None:
    """The station's service user (``$ARMCAL_SERVICE_USER``, else ``armcal``), when that account exists."""
    import pwd

    name = os.environ.get(SERVICE_USER_ENV) or DEFAULT_SERVICE_USER
    try:
        return pwd.getpwnam(name).pw_uid
    except KeyError:
        return None


def trusted_uids(serving: bool = False) -> frozenset[int]:
    """The owners a database (and its folder) may have: the daemon's user when ``serving``;
    else this user, root and the station's service user."""
    if serving:
        return frozenset({os.geteuid()})
    found = service_uid()
    return frozenset({os.geteuid(), 0} | ({found} if found is not None else set()))


def _who(uid: int) -> str:
    import pwd

    try:
        return f"uid {uid} ({pwd.getpwuid(uid).pw_name})"
    except KeyError:
        return f"uid {uid}"


def _private_group(gid: int, uid: int) -> bool:
    """Whether group ``gid`` is user ``uid``'s alone (named as the user, no other members)."""
    import grp
    import pwd

    try:
        group, user = grp.getgrgid(gid), pwd.getpwuid(uid)
    except KeyError:
        return False
    return group.gr_name == user.pw_name and not [m for m in group.gr_mem if m != user.pw_name]


def folder_problem(folder: Path, serving: bool = False) -> str | None:
    """Why users other than the trusted ones may change ``folder``, or None (see the module docstring)."""
    try:
        st = os.stat(folder)
    except FileNotFoundError:
        return None  # made by the store, with this process's umask, owned by this user
    except OSError as err:
        raise StorageError(f"cannot use the database folder {folder}: {err.strerror}") from err
    mode = stat.S_IMODE(st.st_mode)
    if st.st_uid not in trusted_uids(serving) | {0}:
        return (f"the database folder {folder} belongs to {_who(st.st_uid)}, not to "
                + ("the daemon's user" if serving else "this user, root or the station's service user")
                + f" (uid {os.geteuid()}): refused")
    if st.st_mode & stat.S_ISVTX:
        return None  # sticky (/tmp): only a file's owner may move it; the files' owners are checked
    group_ok = not serving and _private_group(st.st_gid, st.st_uid)
    if mode & 0o002 or (mode & 0o020 and not group_ok):
        who = "every user" if mode & 0o002 else "its group"
        return (f"the database folder {folder} may be written by {who} (mode {mode:04o}): refused, "
                "anyone who may write there may move or delete the station's database; make it "
                "writable by the daemon's user only (mode 0750 or 0700)")
    return None


def file_problem(path: Path, serving: bool = False) -> str | None:
    """Why the file at ``path`` (a database or one of its companions) is not to be trusted, or None."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return None
    except OSError as err:
        raise StorageError(f"cannot reach database {path}: {err.strerror}") from err
    if stat.S_ISLNK(st.st_mode):
        try:
            st = os.stat(path)  # a link to the database is followed (SQLite opens the target)
        except FileNotFoundError:
            raise StorageError(f"database {path} is a symbolic link to {os.readlink(path)}, which does not "
                               "exist: give the database itself, or make the link point at it") from None
        except OSError as err:
            raise StorageError(f"cannot reach database {path} through its link: {err.strerror}") from err
    if not stat.S_ISREG(st.st_mode):
        return None  # a folder, a device: open_store and SQLite say what is wrong with it
    if st.st_nlink != 1:
        return (f"database file {path} has {st.st_nlink} names (a hard link to it exists): refused, a second "
                "name would give it a second write-ahead log; remove the other name")
    if st.st_uid not in trusted_uids(serving):
        whose = "the daemon's user" if serving else "this user, root or the station's service user"
        return f"database file {path} belongs to {_who(st.st_uid)}, not to {whose}: refused"
    return None


def check_placement(path: Path, serving: bool = False) -> None:
    """Refuse a database whose file or folder others may change (see the module docstring).

    Raises
    ------
    StorageError
    """
    problem = folder_problem(path.parent, serving) or next(
        (p for p in (file_problem(f, serving) for f in (path, wal_path(path), shm_path(path))) if p), None)
    if problem:
        raise StorageError(problem)


def _stat(path: Path) -> os.stat_result | None:
    try:
        return os.stat(path)
    except FileNotFoundError:
        return None


def same_file(a: os.stat_result, b: os.stat_result) -> bool:
    """Whether two stats are of one file (device and inode)."""
    return (a.st_dev, a.st_ino) == (b.st_dev, b.st_ino)


@dataclass(frozen=True)
class LogState:
    """The write-ahead log as its index (``-shm``) describes it."""

    frames: int
    backfilled: int
    page_size: int
    salt: bytes

    @classmethod
    def parse(cls, shm: bytes) -> LogState | None:
        """From the index's first bytes; None when it holds no settled header (new, or being written)."""
        if len(shm) < _SHM_HEADER_BYTES or shm[0:48] != shm[48:96] or shm[12] != 1:
            return None
        size = int.from_bytes(shm[14:16], sys.byteorder)  # the index is in the machine's byte order
        return cls(int.from_bytes(shm[16:20], sys.byteorder), int.from_bytes(shm[96:100], sys.byteorder),
                   65536 if size == 1 else size, shm[32:40])

    def needed_bytes(self) -> int:
        """The least size of a log that holds every frame listed."""
        return _WAL_HEADER_BYTES + self.frames * (_WAL_FRAME_HEADER_BYTES + self.page_size)


@dataclass
class FileGuard:
    """The database file a store opened, with its log and index (see the module docstring)."""

    path: Path
    main: os.stat_result
    wal: os.stat_result | None
    shm: os.stat_result | None
    nonce: int
    max_size: int
    header_seen: bool  # the nonce has been seen in the main file on disk (it may sit in the log at first)
    fd: int  # the main file, open read-only until :meth:`release` (after SQLite closed it)
    wal_fd: int = -1
    shm_fd: int = -1
    _flock_fd: int | None = None  # held by :meth:`lock_exclusive`

    @classmethod
    def capture(cls, path: Path, conn: sqlite3.Connection, serving: bool = False) -> FileGuard:
        """Remember the files ``conn`` has open at ``path`` (call once it is open and claimed)."""
        fd = _shared_fd(path)
        try:
            main = os.fstat(fd)
            if not stat.S_ISREG(main.st_mode) or not same_file(main, os.stat(path)):
                raise OSError(f"{path} is not the regular file SQLite opened")
            nonce = int(conn.execute("PRAGMA user_version").fetchone()[0])
        except BaseException:
            _release_fd(fd)
            raise
        guard = cls(path, main, None, None, nonce, main.st_size, False, fd)
        try:
            guard._adopt_companions()
            for companion in (wal_path(path), shm_path(path)):
                problem = file_problem(companion, serving)
                if problem:
                    raise StorageError(problem)
        except BaseException:
            guard.release()
            raise
        guard._look_at_header()
        return guard

    def _adopt_companions(self) -> None:
        """Hold the ``-wal`` and ``-shm`` files SQLite made (once they exist), to read them in place.

        Kept open for the store's life, never opened and closed again: closing
        a descriptor of a file drops every POSIX lock the process holds on it,
        and SQLite keeps its log's locks on the ``-shm``.
        """
        if self.wal is None:
            self.wal_fd, self.wal = _hold(wal_path(self.path))
        if self.shm is None:
            self.shm_fd, self.shm = _hold(shm_path(self.path))

    def lock_exclusive(self) -> bool:
        """Take an exclusive ``flock`` on the database file (one daemon a station); False if another holds it.

        ``flock`` locks are separate from the POSIX locks SQLite uses, and are
        held until :meth:`release`.
        """
        import fcntl

        own = _own_fd(self.fd)  # flock belongs to an open file description: this store's own
        try:
            fcntl.flock(own, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            _close_later(self.fd, own)
            return False
        self._flock_fd = own
        return True

    def release(self) -> None:
        """Let go of the descriptors (call after the SQLite connection is closed)."""
        if self._flock_fd is not None:
            import fcntl

            fcntl.flock(self._flock_fd, fcntl.LOCK_UN)
            _close_later(self.fd, self._flock_fd)
            self._flock_fd = None
        for name in ("wal_fd", "shm_fd", "fd"):
            held = getattr(self, name)
            if held >= 0:
                _release_fd(held)
                setattr(self, name, -1)

    def _look_at_header(self) -> str | None:
        fields = header_fields(read_header(self.fd) or b"")
        if fields is None:
            return "its header is no longer a SQLite header" if self.header_seen else None
        app_id, nonce = fields
        if (app_id, nonce) == (ARMCAL_APPLICATION_ID, self.nonce):
            self.header_seen = True
            return None
        if self.header_seen:
            return "it was overwritten in place by another database file (its header changed)"
        return None

    def _companion_problem(self, name: str, held: os.stat_result | None, now: os.stat_result | None,
                           what: str) -> Problem | None:
        if held is None:
            return None
        kind: ProblemKind = "gone" if name == "wal" else "index"
        path = wal_path(self.path) if name == "wal" else shm_path(self.path)
        if now is None:
            return Problem(f"the {what} {path} of database {self.path} was deleted while in use", kind)
        if not same_file(now, held):
            return Problem(f"the {what} {path} of database {self.path} was replaced while in use", kind)
        return None

    def problem(self) -> Problem | None:
        """Why the path is no longer the file opened, or its log or index no longer the ones in use, or None."""
        now = _stat(self.path)
        if now is None:
            return Problem(f"database {self.path} was deleted (or moved away) while in use", "gone")
        if not same_file(now, self.main):
            return Problem(f"database {self.path} was replaced by another file while in use", "gone")
        wal_now, shm_now = _stat(wal_path(self.path)), _stat(shm_path(self.path))
        found = (self._companion_problem("wal", self.wal, wal_now, "write-ahead log")
                 or self._companion_problem("shm", self.shm, shm_now, "write-ahead log's index"))
        if found is not None:
            return found
        self._adopt_companions()  # SQLite makes them on the first access
        if now.st_nlink != 1:
            return Problem(f"database {self.path} has {now.st_nlink} names now (a hard link to it was made): "
                           "refused until the other name is removed", "links")
        if now.st_size < self.max_size:
            return Problem(f"database {self.path} shrank from {self.max_size} to {now.st_size} bytes while in "
                           "use: it was overwritten in place (a copy over it?)", "overwritten")
        self.max_size = now.st_size
        why = self._look_at_header()
        if why:
            return Problem(f"database {self.path}: {why}", "overwritten")
        return None

    def log_state(self) -> LogState | None:
        """The log as its index describes it now, or None (no index held, or none settled)."""
        if self.shm_fd < 0:
            return None
        try:
            return LogState.parse(os.pread(self.shm_fd, _SHM_HEADER_BYTES, 0))
        except OSError:
            return None

    def log_problem(self) -> Problem | None:
        """Whether the log lacks frames its index lists, or starts with another salt (call holding the write lock).

        Only then do the log and its index agree: a writer that restarts the
        log writes its new header before it writes the index.
        """
        state = self.log_state()
        if state is None or state.frames == 0 or self.wal_fd < 0:
            return None
        try:
            size = os.fstat(self.wal_fd).st_size
            header = os.pread(self.wal_fd, _WAL_HEADER_BYTES, 0)
        except OSError as err:
            return Problem(f"the write-ahead log {wal_path(self.path)} cannot be read: {err.strerror}", "cut",
                           lost=True)
        if size >= state.needed_bytes() and header[16:24] == state.salt:
            return None
        lost = state.backfilled < state.frames
        why = (f"the write-ahead log {wal_path(self.path)} of database {self.path} was cut short or rewritten "
               f"while in use ({size} bytes, its index lists {state.frames} frames, "
               f"{state.needed_bytes()} bytes)")
        return Problem(why, "cut", lost=lost)


# One descriptor per file and process, shared by every store of that file and closed with
# the last of them: closing a descriptor of a file drops every POSIX lock the process holds
# on it, SQLite's included (SQLite defers its own closes the same way).
_FDS: dict[tuple[int, int], list] = {}  # (dev, ino) -> [fd, users, further fds to close with it]
_FDS_LOCK = threading.Lock()


def _hold(path: Path) -> tuple[int, os.stat_result | None]:
    """A kept descriptor of ``path`` and its stat, or ``(-1, None)`` when there is none yet."""
    try:
        fd = _shared_fd(path)
    except FileNotFoundError:
        return -1, None
    return fd, os.fstat(fd)


def _shared_fd(path: Path) -> int:
    with _FDS_LOCK:
        try:
            st = os.stat(path)
        except FileNotFoundError:
            raise
        except OSError:
            st = None
        entry = _FDS.get((st.st_dev, st.st_ino)) if st is not None else None
        if entry is not None:
            entry[1] += 1
            return int(entry[0])
        fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC | os.O_NOFOLLOW)
        st = os.fstat(fd)
        _FDS[(st.st_dev, st.st_ino)] = [fd, 1, []]
        return fd


def _own_fd(shared: int) -> int:
    """A descriptor of its own (its own open file description, for ``flock``) of the file ``shared`` is."""
    return os.open(f"/proc/self/fd/{shared}", os.O_RDONLY | os.O_CLOEXEC)


def _close_later(shared: int, fd: int) -> None:
    """Close ``fd`` (of the same file as ``shared``) only with the last store of that file."""
    with _FDS_LOCK:
        for entry in _FDS.values():
            if entry[0] == shared:
                entry[2].append(fd)
                return
    os.close(fd)


def _release_fd(fd: int) -> None:
    with _FDS_LOCK:
        for key, entry in list(_FDS.items()):
            if entry[0] == fd:
                entry[1] -= 1
                if entry[1] == 0:
                    del _FDS[key]
                    for extra in entry[2]:
                        os.close(extra)
                    os.close(fd)
                return


# ------------------------------------------------------- the quick check's verdict

VERDICT_SUFFIX = "-verdict"
VERDICT_FORMAT = "armcal quick_check verdicts 1"
VERDICTS_KEPT = 4
"""Passed contents remembered a database (the newest first): the file with and without a log."""
_VERDICT_MAX_BYTES = 64 * 1024

Verdict = Literal["remembered", "passed", "failed"]


@dataclass(frozen=True)
class ContentDigest:
    """The bytes SQLite's quick check reads: the database file's and its write-ahead log's (SHA-256).

    A missing log counts as an empty one (SQLite reads both alike).  The
    ``-shm`` index is not part of it: SQLite rebuilds it from the log when no
    process has the file open, and while one has, the guard holds it by identity.
    """

    db_bytes: int
    db_sha256: str
    wal_bytes: int
    wal_sha256: str

    @classmethod
    def of(cls, path: Path, held: HeldFiles) -> ContentDigest:
        """The digest of the database at ``path`` and of its log as they are now, read through ``held``."""
        db_bytes, db = _sha256(held.fd(path))
        wal_fd = held.fd_if_any(wal_path(path))
        wal_bytes, wal = (0, _EMPTY_SHA256) if wal_fd is None else _sha256(wal_fd)
        return cls(db_bytes, db, wal_bytes, wal)

    def to_json(self, checked_utc: str) -> dict[str, object]:
        return {"db_bytes": self.db_bytes, "db_sha256": self.db_sha256, "wal_bytes": self.wal_bytes,
                "wal_sha256": self.wal_sha256, "checked_utc": checked_utc}


_EMPTY_SHA256 = "e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855"
_READ_BYTES = 1 << 20


def _sha256(fd: int) -> tuple[int, str]:
    """(bytes, SHA-256) of the whole file open at ``fd``, read with ``pread`` (the shared offset untouched)."""
    import hashlib

    digest, offset = hashlib.sha256(), 0
    while chunk := os.pread(fd, _READ_BYTES, offset):
        digest.update(chunk)
        offset += len(chunk)
    return offset, digest.hexdigest()


@dataclass
class HeldFiles:
    """Descriptors of a database's files that the checks before an open read through (see :func:`holding`).

    Each comes from the process's one shared descriptor of that file (the
    table below), so reading never opens and closes a file SQLite holds POSIX
    locks on: closing any descriptor of a file drops every lock the process
    holds on it, and another process would then take the database as unused
    (and delete its log under a running daemon).
    """

    fds: dict[Path, int]

    def fd(self, path: Path) -> int:
        """The held descriptor of ``path`` (taken now if not yet).

        Raises
        ------
        OSError
            FileNotFoundError when it is missing.
        """
        if path not in self.fds:
            real = Path(os.path.realpath(path))  # a link to the database is followed, as SQLite follows it
            if not stat.S_ISREG(os.stat(real).st_mode):  # never open a FIFO or a device to read it
                raise OSError(f"{path} is not a regular file")
            self.fds[path] = _shared_fd(real)
        return self.fds[path]

    def fd_if_any(self, path: Path) -> int | None:
        """:meth:`fd`, or None when ``path`` is missing."""
        try:
            return self.fd(path)
        except FileNotFoundError:
            return None

    def starts_as_sqlite(self, path: Path) -> bool:
        """Whether ``path`` is a regular file that starts with the SQLite header."""
        try:
            return os.pread(self.fd(path), 16, 0) == SQLITE_MAGIC
        except OSError:
            return False

    def release(self) -> None:
        for fd in self.fds.values():
            _release_fd(fd)
        self.fds.clear()


@contextmanager
def holding() -> Iterator[HeldFiles]:
    """Held descriptors for the checks of one open, let go at the end of the block: once the store holds
    its own (:meth:`FileGuard.capture`), or once its SQLite connection is closed after a refusal."""
    held = HeldFiles({})
    try:
        yield held
    finally:
        held.release()


def verdict_path(path: Path) -> Path:
    """Where the passed verdicts of database ``path`` are kept: ``NAME-verdict`` beside it."""
    return path.with_name(path.name + VERDICT_SUFFIX)


def _sqlite_version() -> str:
    return sqlite3.sqlite_version


def _parse_verdicts(text: bytes) -> list[tuple[ContentDigest, str]] | None:
    """The passed contents a verdict file lists with when each passed, or None when it is not a verdict
    file (none when another SQLite judged them: its verdict is not this one's)."""
    import json

    try:
        doc = json.loads(text)
        if not isinstance(doc, dict) or doc.get("format") != VERDICT_FORMAT:
            return None
        if doc.get("sqlite") != _sqlite_version():
            return []
        return [(ContentDigest(int(e["db_bytes"]), str(e["db_sha256"]), int(e["wal_bytes"]), str(e["wal_sha256"])),
                 str(e["checked_utc"])) for e in doc["passed"]][:VERDICTS_KEPT]
    except (ValueError, TypeError, KeyError):
        return None


def _read_trusted(path: Path, serving: bool) -> bytes | None:
    """``path``'s bytes when it is a regular file with one name, of a trusted owner, that no group or
    other user may write; else None (a missing file too)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError:
        return None
    try:
        st = os.fstat(fd)
        if (not stat.S_ISREG(st.st_mode) or st.st_nlink != 1 or st.st_uid not in trusted_uids(serving)
                or st.st_mode & 0o022):
            return None
        return os.read(fd, _VERDICT_MAX_BYTES)
    except OSError:
        return None
    finally:
        os.close(fd)


def remembered_verdicts(path: Path, serving: bool = False) -> list[ContentDigest]:
    """The contents of ``path`` that passed the quick check before (none from a file others may write)."""
    text = _read_trusted(verdict_path(path), serving)
    return [digest for digest, _ in (_parse_verdicts(text) or [])] if text is not None else []


def remember_passed(path: Path, digest: ContentDigest, serving: bool = False) -> bool:
    """Record that the content ``digest`` of ``path`` passed the quick check; False when it cannot be.

    Written through a temporary file (synced) and a rename, never over a file that is
    not a verdict file (nor through a link); a folder this user may not write
    in, or a verdict file of another owner, leaves it unrecorded (the next
    command checks in full, as without a verdict).
    """
    import json
    import tempfile

    from daq.timestamps import utc_now

    target = verdict_path(path)
    try:
        os.lstat(target)
        exists = True
    except FileNotFoundError:
        exists = False
    except OSError:
        return False
    text = _read_trusted(target, serving) if exists else None
    earlier = _parse_verdicts(text) if text is not None else []
    if earlier is None or (exists and text is None):
        return False  # another file, or one others may write: leave it as it is
    kept = [(digest, utc_now()), *((d, when) for d, when in earlier if d != digest)][:VERDICTS_KEPT]
    doc = {"format": VERDICT_FORMAT, "sqlite": _sqlite_version(), "passed": [d.to_json(when) for d, when in kept]}
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", dir=target.parent)
    except OSError:
        return False
    try:
        with os.fdopen(fd, "w", encoding="ascii") as fh:
            json.dump(doc, fh)
            fh.flush()
            os.fsync(fh.fileno())  # a crash leaves the old verdict file or the new one, never a torn one
        os.chmod(tmp, 0o644)
        os.replace(tmp, target)
    except OSError:
        Path(tmp).unlink(missing_ok=True)
        return False
    return True


@dataclass(frozen=True)
class QuickCheck:
    """What :func:`quick_check_verdict` found: the verdict, the problem (``failed``), the file SQLite
    opens (a link to the database followed) and, for a pass whose bytes stayed the same over the
    check, their digest, for :meth:`remember` once the file is known to be armcal's."""

    verdict: Verdict
    problem: str | None
    path: Path
    digest: ContentDigest | None = None
    serving: bool = False

    def remember(self) -> bool:
        """Remember the pass beside the database (:func:`remember_passed`); False when there is none
        to remember or it cannot be written."""
        return self.digest is not None and remember_passed(self.path, self.digest, self.serving)


def quick_check_verdict(path: Path, quick_check: Callable[[], str | None], held: HeldFiles,
                        serving: bool = False) -> QuickCheck:
    """Run ``quick_check`` on ``path`` unless these very bytes passed it before.

    ``remembered``: the database and its log hold bytes (by SHA-256) that
    passed before, under this SQLite: nothing is run.  Otherwise the check runs;
    ``passed`` carries the digest to remember when the bytes read before it are
    still the bytes after it (a writer meanwhile leaves it unremembered), ``failed``
    what the check found.  A link to the database is followed first, as SQLite
    follows it: its log and its verdict are the linked file's.
    """
    real = Path(os.path.realpath(path))
    before = _digest(real, held)
    if before is not None and before in remembered_verdicts(real, serving):
        return QuickCheck("remembered", None, real)
    problem = quick_check()
    if problem is not None:
        return QuickCheck("failed", problem, real)
    same = before is not None and _digest(real, held) == before
    return QuickCheck("passed", None, real, before if same else None, serving)


def _digest(path: Path, held: HeldFiles) -> ContentDigest | None:
    """:meth:`ContentDigest.of`, or None when the files cannot be read whole (the check then runs, and
    SQLite says what is wrong)."""
    try:
        return ContentDigest.of(path, held)
    except OSError:
        return None
