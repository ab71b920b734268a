"""What every table object shares: the store it belongs to, and the tables its SQL text names.

A table object (sqlite-utils' ``Table`` is the model) is the one place for the SQL
text of its table; the :class:`~daq.store.storage.Store` keeps the connection, the
transactions, the migrations and the file guard, and each table reads and writes
through it (:meth:`Table._read`, :meth:`Table._write`), so that every write is one
``BEGIN IMMEDIATE`` transaction checked by :mod:`daq.store.guard`.
"""

from __future__ import annotations

import sqlite3
from collections.abc import Sequence
from contextlib import AbstractContextManager
from typing import TYPE_CHECKING, Any, ClassVar

from calibrate.errors import StorageError

if TYPE_CHECKING:
    from daq.store.storage import Store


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

    def __init__(self, store: Store) -> None:
        self._store = store

    def _read(self, sql: str, params: Sequence[Any] = ()) -> list[sqlite3.Row]:
        return self._store.read_rows(sql, params)

    def _write(self) -> AbstractContextManager[sqlite3.Connection]:
        return self._store.transaction()
