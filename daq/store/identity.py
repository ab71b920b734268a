"""Which file is the station's database, and whether it still is.

armcal opens only its own databases.  A database it made carries armcal's
SQLite *application id* (``PRAGMA application_id``, bytes 68–71 of the file's
header) and a random 32-bit *file nonce* in the header's user version (bytes
60–63), written once when the file is first claimed.  :func:`classify` tells
an empty or new file (fine: it becomes armcal's), one of armcal's (also one made
before the application id existed: it holds armcal's migration set), and a
foreign database (tables of another program: refused, nothing added to it).

:class:`FileIdentity` remembers, when a store opens the file, the main file's
and its write-ahead log's device and inode, the nonce and the main file's size.
:meth:`FileIdentity.problem` says, before a commit, whether the file is still
that one:

- the path names another file, or none (deleted, moved, replaced by rename);
- the ``-wal`` file was deleted or replaced (SQLite keeps writing into the
  unlinked log, and a crash would lose every pose confirmed since);
- the main file was overwritten in place (``cp backup.sqlite DB``): its header
  no longer carries this file's nonce or application id, or it shrank (SQLite
  never shrinks a file without a VACUUM, which armcal does not run).

An older copy of the *same* database of the same size, copied over it in
place, carries the same header and is not told apart: the check is one of
identity, not of content.
"""

from __future__ import annotations

import os
import secrets
import sqlite3
import stat
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

ARMCAL_APPLICATION_ID = 0x41524D43
"""``PRAGMA application_id`` of an armcal database (ASCII "ARMC")."""

MIGRATION_SET = "armcal"
_HEADER_BYTES = 100
_MAGIC = b"SQLite format 3\x00"

Kind = Literal["empty", "armcal", "foreign"]


def _tables(conn: sqlite3.Connection) -> list[str]:
    return [r[0] for r in conn.execute(
        "SELECT name FROM sqlite_master WHERE type = 'table' AND name NOT LIKE 'sqlite_%' ORDER BY name")]


def classify(conn: sqlite3.Connection) -> tuple[Kind, list[str]]:
    """What kind of database ``conn`` holds, and its tables.

    Returns
    -------
    ("empty" | "armcal" | "foreign", table names)
    """
    app_id = int(conn.execute("PRAGMA application_id").fetchone()[0])
    tables = _tables(conn)
    if app_id == ARMCAL_APPLICATION_ID:
        return "armcal", tables
    if app_id != 0:
        return "foreign", tables
    if not tables:
        return "empty", tables
    if "_sqlite_migrations" in tables:
        try:
            ours = conn.execute(
                "SELECT count(*) FROM _sqlite_migrations WHERE migration_set = ?", (MIGRATION_SET,)
            ).fetchone()[0]
        except sqlite3.Error:
            ours = 0
        if ours and "poses" in tables:
            return "armcal", tables  # made before the application id existed
    return "foreign", tables


def claim(conn: sqlite3.Connection) -> None:
    """Mark the database as armcal's (inside the caller's write transaction).

    Sets the application id and, once, a random file nonce; a database that
    already has a nonce keeps it.
    """
    if int(conn.execute("PRAGMA application_id").fetchone()[0]) != ARMCAL_APPLICATION_ID:
        conn.execute(f"PRAGMA application_id = {ARMCAL_APPLICATION_ID}")
    if int(conn.execute("PRAGMA user_version").fetchone()[0]) == 0:
        conn.execute(f"PRAGMA user_version = {secrets.randbelow(2**31 - 1) + 1}")


def _stat(path: Path) -> os.stat_result | None:
    try:
        return os.stat(path)
    except FileNotFoundError:
        return None


def _same(a: os.stat_result, b: os.stat_result) -> bool:
    return (a.st_dev, a.st_ino) == (b.st_dev, b.st_ino)


def read_header(fd: int) -> bytes | None:
    """The first 100 bytes of the open file ``fd`` as they are on disk (None if unreadable).

    Read through a descriptor kept open for the store's life: opening and
    closing the database file again in this process would release the POSIX
    locks SQLite holds on it (closing any descriptor of a file drops them all).
    """
    try:
        return os.pread(fd, _HEADER_BYTES, 0)
    except OSError:
        return None


def header_fields(header: bytes) -> tuple[int, int] | None:
    """(application id, user version) from a raw header, or None when it is no SQLite header."""
    if len(header) < _HEADER_BYTES or not header.startswith(_MAGIC):
        return None
    return int.from_bytes(header[68:72], "big"), int.from_bytes(header[60:64], "big")


@dataclass
class FileIdentity:
    """The database file a store opened (see the module docstring)."""

    path: Path
    main: os.stat_result
    wal: os.stat_result | None
    nonce: int
    max_size: int
    header_seen: bool  # the nonce has been seen in the main file on disk (it may sit in the log at first)
    fd: int  # the main file, open read-only until :meth:`release` (after SQLite closed it)
    _flock_fd: int | None = None  # held by :meth:`lock_exclusive`

    @classmethod
    def capture(cls, path: Path, conn: sqlite3.Connection) -> FileIdentity:
        """Remember the file ``conn`` has open at ``path`` (call once it is open and claimed)."""
        fd = _shared_fd(path)
        try:
            main = os.fstat(fd)
            if not stat.S_ISREG(main.st_mode) or not _same(main, os.stat(path)):
                raise OSError(f"{path} is not the regular file SQLite opened")
            nonce = int(conn.execute("PRAGMA user_version").fetchone()[0])
        except BaseException:
            _release_fd(fd)
            raise
        ident = cls(path, main, _stat(wal_path(path)), nonce, main.st_size, False, fd)
        ident._look_at_header()
        return ident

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
        if self.fd >= 0:
            _release_fd(self.fd)
            self.fd = -1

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

    def problem(self) -> tuple[str, bool] | None:
        """Why the path is no longer the file opened, or None.

        Returns
        -------
        (why, overwritten_in_place) or None
            ``overwritten_in_place`` is True when the bytes at the path are
            another database's now (the file opened must not be written back
            over them).
        """
        now = _stat(self.path)
        if now is None:
            return f"database {self.path} was deleted (or moved away) while in use", False
        if not _same(now, self.main):
            return f"database {self.path} was replaced by another file while in use", False
        wal_now = _stat(wal_path(self.path))
        if self.wal is None:
            self.wal = wal_now  # SQLite makes the log on the first access
        elif wal_now is None:
            return (f"the write-ahead log {wal_path(self.path)} of database {self.path} was deleted while "
                    "in use"), False
        elif not _same(wal_now, self.wal):
            return (f"the write-ahead log {wal_path(self.path)} of database {self.path} was replaced while "
                    "in use"), False
        if now.st_size < self.max_size:
            return (f"database {self.path} shrank from {self.max_size} to {now.st_size} bytes while in use: "
                    "it was overwritten in place (a copy over it?)"), True
        self.max_size = now.st_size
        why = self._look_at_header()
        if why:
            return f"database {self.path}: {why}", True
        return None


# One descriptor per database file and process, shared by every store of that file and
# closed with the last of them: closing a descriptor of a file drops every POSIX lock the
# process holds on it, SQLite's included (SQLite defers its own closes the same way).
_FDS: dict[tuple[int, int], list] = {}  # (dev, ino) -> [fd, users, further fds to close with it]
_FDS_LOCK = threading.Lock()


def _shared_fd(path: Path) -> int:
    with _FDS_LOCK:
        try:
            st = os.stat(path)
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


def wal_path(path: Path) -> Path:
    """The write-ahead log SQLite keeps beside ``path``."""
    return path.with_name(path.name + "-wal")
