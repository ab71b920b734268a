"""Which file is the station's database.

armcal opens only its own databases.  A database it made carries armcal's
SQLite *application id* (``PRAGMA application_id``, bytes 68–71 of the file's
header) and a random 32-bit *file nonce* in the header's user version (bytes
60–63), written once when the file is first claimed.  :func:`classify` tells
an empty or new file (fine: it becomes armcal's), one of armcal's (also one made
before the application id existed: it holds armcal's migration set), and a
foreign database (tables of another program: refused, nothing added to it).

Whether the file is still the one a store opened, and whether its log and
index are the ones SQLite uses, is :mod:`daq.store.guard`'s.
"""

from __future__ import annotations

import os
import secrets
import sqlite3
from pathlib import Path
from typing import Literal

ARMCAL_APPLICATION_ID = 0x41524D43
"""``PRAGMA application_id`` of an armcal database (ASCII "ARMC")."""

MIGRATION_SET = "armcal"
_HEADER_BYTES = 100
SQLITE_MAGIC = b"SQLite format 3\x00"  # every SQLite database file starts with it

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
    if len(header) < _HEADER_BYTES or not header.startswith(SQLITE_MAGIC):
        return None
    return int.from_bytes(header[68:72], "big"), int.from_bytes(header[60:64], "big")


def wal_path(path: Path) -> Path:
    """The write-ahead log SQLite keeps beside ``path``."""
    return path.with_name(path.name + "-wal")


def shm_path(path: Path) -> Path:
    """The shared-memory index SQLite keeps beside ``path`` (the log's index of frames)."""
    return path.with_name(path.name + "-shm")
