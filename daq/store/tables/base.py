"""What every table object shares: the store it belongs to, and the tables its SQL text names.

A table object (sqlite-utils' ``Table`` is the model) is the one place for the SQL
text of its table; the :class:`~daq.store.storage.Store` keeps the connection, the
transactions, the migrations and the file guard, and each table reads and writes
through it (:meth:`Table._read`, :meth:`Table._write`), so that every write is one
``BEGIN IMMEDIATE`` transaction checked by :mod:`daq.store.guard`.
"""

from __future__ import annotations

import sqlite3
from collections.abc import Callable, Sequence
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Any, ClassVar, Protocol

from sqlite_utils import Database

from calibrate.errors import StorageError


class StoreCore(Protocol):
    """What a table object uses of its :class:`~daq.store.storage.Store` (which it is, structurally):
    the connection and its lock, the reads and the write transactions, and the session clock.
    A protocol, so that the tables need not import the store that holds them."""

    path: Path
    db: Database
    _lock: Any  # threading.RLock (its type is private to threading)
    _session_clock: dict[int, float]
    monotonic: Callable[[], float]

    def read_rows(self, sql: str, params: Sequence[Any] = ()) -> list[sqlite3.Row]: ...

    def transaction(self) -> AbstractContextManager[sqlite3.Connection]: ...

    def _note_unsettled(self, pose_ids: Sequence[int]) -> None: ...


def rowid(cur: sqlite3.Cursor) -> int:
    """The id of the row an INSERT just added (sqlite3 types it as optional)."""
    found = cur.lastrowid
    if found is None:
        raise StorageError("the database did not report the id of the row just stored")
    return found


def damage_words(err: Exception) -> str:
    """What a failed read says, with what it means when the file is damaged."""
    if isinstance(err, UnicodeDecodeError):
        return "a text field is not valid UTF-8: the file is damaged (restore it from a backup)"
    name = getattr(err, "sqlite_errorname", None) or ""
    if name.startswith(("SQLITE_CORRUPT", "SQLITE_NOTADB")):
        return f"{err} (the file is damaged: restore it from a backup)"
    return str(err)


class Table:
    """One table of the station's database, reached as ``store.NAME``.

    ``OWNS`` lists the tables this module's SQL text writes or reads as its own (the
    table and the trigger-kept tables that count it); ``READS`` the other tables it
    only reads, in a join.  ``tests/daq/store/test_store_tables.py`` holds both.
    """

    OWNS: ClassVar[tuple[str, ...]] = ()
    READS: ClassVar[tuple[str, ...]] = ()

    def __init__(self, store: StoreCore) -> None:
        self._store = store

    def _read(self, sql: str, params: Sequence[Any] = ()) -> list[sqlite3.Row]:
        return self._store.read_rows(sql, params)

    def _write(self) -> AbstractContextManager[sqlite3.Connection]:
        return self._store.transaction()
