"""The sessions (table ``sessions``): a capture at the arm, or an import of a file, and what it was taken with;
and the station's board (table ``station_board``): the one board this station's poses come from."""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Literal

from calibrate.errors import NotFound
from daq.store.pages import DEFAULT_PAGE, Page, check_page, keyset
from daq.store.schema import StoredSession
from daq.store.tables.base import Table, rowid
from daq.timestamps import utc_now

SOURCES = ("capture", "import")


def plate_setup_of(station_json: str | None) -> int | None:
    """The plate setup a session's station configuration names (``plate.setup``), or None when the
    session records no configuration (or one from before the setting: it counts as unrecorded)."""
    if not station_json:
        return None
    try:
        setup = json.loads(station_json).get("plate", {}).get("setup")
    except (ValueError, AttributeError):
        return None
    return setup if isinstance(setup, int) and not isinstance(setup, bool) and setup >= 1 else None


@dataclass(frozen=True)
class NewSession:
    """What a session is started with (every field optional).

    ``temperature_c``: at capture, °C; ``probe_id``, ``probe_length_m``: the probe
    its poses are taken with; the plate setup is the one ``station_json`` names
    (:func:`plate_setup_of`); ``login``: the account that started it
    (``operator`` is the name it gave, shown beside it); ``started_utc``:
    default now.
    """

    operator: str | None = None
    board_serial: str | None = None
    firmware: str | None = None
    station_json: str | None = None
    source: Literal["capture", "import"] = "capture"
    started_utc: str | None = None
    temperature_c: float | None = None
    probe_id: str | None = None
    probe_length_m: float | None = None
    login: str | None = None

    def __post_init__(self) -> None:
        if self.source not in SOURCES:
            raise ValueError(f"source must be 'capture' or 'import', not {self.source!r}")


class SessionsTable(Table):
    """``store.sessions``: start and end a session, read one or all, find earlier imports."""

    OWNS = ("sessions",)

    def start(self, new: NewSession | None = None) -> int:
        """Record the start of a session (default: all its fields unset) and return its id."""
        new = new or NewSession()
        with self._write() as conn:
            cur = conn.execute(
                "INSERT INTO sessions (operator, started_utc, board_serial, firmware, station_json, source,"
                " temperature_c, probe_id, probe_length_m, login, plate_setup)"
                " VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (new.operator, new.started_utc or utc_now(), new.board_serial, new.firmware, new.station_json,
                 new.source, new.temperature_c, new.probe_id, new.probe_length_m, new.login,
                 plate_setup_of(new.station_json)),
            )
            sid = rowid(cur)
        self._store._session_clock[sid] = self._store.monotonic()
        return sid

    def end(self, session_id: int, ended_utc: str | None = None) -> None:
        """Record the end of a session, and its duration by the monotonic clock when this store started it.

        The duration does not follow steps of the wall clock, which the UTC start and end do: a clock
        set back during the session makes the end read before the start (see
        :attr:`StoredSession.wall_clock_stepped_back`).
        """
        started = self._store._session_clock.pop(session_id, None)
        duration_s = None if started is None else round(self._store.monotonic() - started, 3)
        with self._write() as conn:
            cur = conn.execute(
                "UPDATE sessions SET ended_utc = ?, duration_s = ? WHERE id = ?",
                (ended_utc or utc_now(), duration_s, session_id),
            )
            if cur.rowcount == 0:
                raise NotFound(f"no session with id {session_id}")

    def record_source(self, session_id: int, source_file: str | None, source_sha256: str | None,
                      rows_sha256: str) -> None:
        """Record what an import session was read from: the file's name, its bytes' SHA-256 and its poses'
        content digest (:class:`daq.store.tables.poses.RowsDigest`)."""
        with self._write() as conn:
            conn.execute(
                "UPDATE sessions SET source_file = ?, source_sha256 = ?, rows_sha256 = ? WHERE id = ?",
                (source_file, source_sha256, rows_sha256, session_id),
            )

    def get(self, session_id: int) -> StoredSession:
        """The session with this id (:class:`NotFound` if there is none)."""
        rows = self._read("SELECT * FROM sessions WHERE id = ?", (session_id,))
        if not rows:
            raise NotFound(f"no session with id {session_id}")
        return StoredSession(**rows[0])

    def rows(self) -> list[StoredSession]:
        """Every session, oldest first."""
        return [StoredSession(**r) for r in self._read("SELECT * FROM sessions ORDER BY id")]

    def repeated_imports(self, session_id: int) -> list[StoredSession]:
        """The earlier import sessions that hold what import session ``session_id`` holds: the same
        file's bytes, or the same poses (:class:`~daq.store.tables.poses.RowsDigest`) under another
        name, line ending, spacing or row order; oldest first."""
        this = self.get(session_id)
        rows = self._read(
            "SELECT * FROM sessions WHERE id != ? AND source = 'import' AND "
            "((source_sha256 IS NOT NULL AND source_sha256 = ?) OR (rows_sha256 IS NOT NULL AND rows_sha256 = ?)) "
            "ORDER BY id", (session_id, this.source_sha256, this.rows_sha256))
        return [StoredSession(**r) for r in rows]

    def imports_of(self, source_sha256: str) -> list[StoredSession]:
        """The import sessions of a file with this SHA-256, oldest first."""
        rows = self._read("SELECT * FROM sessions WHERE source_sha256 = ? ORDER BY id", (source_sha256,))
        return [StoredSession(**r) for r in rows]

    def page(self, cursor: int | None = None, limit: int = DEFAULT_PAGE, newest_first: bool = False) -> Page:
        """One page of :class:`StoredSession` after ``cursor`` in id order."""
        check_page(cursor, limit)
        terms: list[str] = []
        params: list[object] = []
        sql = "SELECT * FROM sessions" + keyset(terms, params, cursor, newest_first)
        return Page.of(self._read(f"{sql} LIMIT {int(limit) + 1}", params), limit, lambda r: StoredSession(**r))

    def by_id(self, ids: Iterable[int]) -> dict[int, StoredSession]:
        """The sessions with these ids (the ones a page of poses names), by id."""
        wanted = sorted({int(i) for i in ids})
        if not wanted:
            return {}
        rows = self._read("SELECT * FROM sessions WHERE id IN (SELECT value FROM json_each(?))", (json.dumps(wanted),))
        return {int(r["id"]): StoredSession(**r) for r in rows}


class StationBoardTable(Table):
    """``store.board``: the board this station's poses come from (one row, the first board seen)."""

    OWNS = ("station_board",)

    def get(self) -> tuple[str, str] | None:
        """``(board serial, first seen UTC)`` of the board this station's poses come from, or None yet."""
        rows = self._read("SELECT board_serial, first_utc FROM station_board WHERE id = 1")
        return (str(rows[0]["board_serial"]), str(rows[0]["first_utc"])) if rows else None

    def claim(self, board_serial: str) -> tuple[str, str]:
        """Record ``board_serial`` as the station's board if none is yet; returns the station's board."""
        with self._write() as conn:
            conn.execute("INSERT OR IGNORE INTO station_board (id, board_serial, first_utc) VALUES (1, ?, ?)",
                         (board_serial, utc_now()))
        found = self.get()
        assert found is not None
        return found
