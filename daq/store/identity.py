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


def read_header(path: Path) -> bytes | None:
    """The first 100 bytes of the file at ``path`` as it is on disk (None if unreadable)."""
    try:
        st = os.stat(path)
        if not stat.S_ISREG(st.st_mode):
            return None
        with open(path, "rb") as fh:
            return fh.read(_HEADER_BYTES)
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

    @classmethod
    def capture(cls, path: Path, conn: sqlite3.Connection) -> FileIdentity:
        """Remember the file ``conn`` has open at ``path`` (call once it is open and claimed)."""
        main = os.stat(path)
        nonce = int(conn.execute("PRAGMA user_version").fetchone()[0])
        ident = cls(path, main, _stat(wal_path(path)), nonce, main.st_size, False)
        ident._look_at_header()
        return ident

    def _look_at_header(self) -> str | None:
        fields = header_fields(read_header(self.path) or b"")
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


def wal_path(path: Path) -> Path:
    """The write-ahead log SQLite keeps beside ``path``."""
    return path.with_name(path.name + "-wal")
