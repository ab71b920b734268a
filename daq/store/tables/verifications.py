"""The verifications (table ``verifications``): E and L of a calibration (or the nominal arm), and the result."""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Sequence
from typing import Any

from calibrate.json_safe import json_safe
from daq.store.pages import TrendPoint
from daq.store.schema import StoredVerification
from daq.store.tables.base import Table, rowid
from daq.timestamps import utc_now


def verification_of(r: sqlite3.Row) -> StoredVerification:
    """A ``verifications`` row as its record."""
    return StoredVerification(
        id=r["id"], created_utc=r["created_utc"], calibration_id=r["calibration_id"], source=r["source"],
        n_points=r["n_points"], e_max_mm=r["e_max_mm"], l_max_mm=r["l_max_mm"], passed=bool(r["passed"]),
        result=json.loads(r["result_json"]),
    )


class VerificationsTable(Table):
    """``store.verifications``: store a result (:meth:`add`), read them (:meth:`rows`, :meth:`last_of_each`)."""

    OWNS = ("verifications",)

    def add(self, result: dict[str, Any], calibration_id: int | None, source: str = "verify") -> int:
        """Store a verification result (``VerificationResult.to_dict()``, its JSON); returns its id."""
        safe = json_safe(result)  # non-finite floats as null
        try:
            result_json = json.dumps(safe, allow_nan=False)
        except (TypeError, ValueError) as err:
            raise ValueError(f"verification result is not JSON-able: {err}") from err
        length, art = safe.get("length") or {}, safe.get("articulation") or {}
        with self._write() as conn:
            cur = conn.execute(
                "INSERT INTO verifications (created_utc, calibration_id, source, n_points, e_max_mm, l_max_mm,"
                " passed, result_json) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (utc_now(), calibration_id, source, int(safe.get("n_points") or 0),
                 length.get("e_max_mm"), art.get("l_max_mm"), int(bool(safe.get("passed"))), result_json),
            )
            return rowid(cur)

    def rows(self, calibration_id: int | None = None, nominal: bool = False) -> list[StoredVerification]:
        """Stored verifications, oldest first: all, those of one calibration, or (``nominal``) of the nominal arm."""
        if nominal:
            rows = self._read("SELECT * FROM verifications WHERE calibration_id IS NULL ORDER BY id")
        elif calibration_id is not None:
            rows = self._read("SELECT * FROM verifications WHERE calibration_id = ? ORDER BY id", (calibration_id,))
        else:
            rows = self._read("SELECT * FROM verifications ORDER BY id")
        return [verification_of(r) for r in rows]

    def last_of_each(self) -> dict[int | None, StoredVerification]:
        """The latest verification of each calibration (key None: the nominal arm)."""
        return {v.calibration_id: v for v in self.rows()}

    def last_of(self, calibration_ids: Sequence[int], nominal: bool = False) -> dict[int | None, StoredVerification]:
        """The latest verification of each of these calibrations (and, with ``nominal``, of the
        nominal arm, key None), on the verifications' calibration index."""
        ids = json.dumps(sorted({int(i) for i in calibration_ids}))
        rows = self._read(
            "SELECT * FROM verifications WHERE id IN (SELECT max(id) FROM verifications WHERE calibration_id IN"
            " (SELECT value FROM json_each(?)) GROUP BY calibration_id)"
            + (" OR id = (SELECT max(id) FROM verifications WHERE calibration_id IS NULL)" if nominal else ""),
            (ids,))
        return {r["calibration_id"]: verification_of(r) for r in rows}

    def newest_points(self, limit: int) -> list[TrendPoint]:
        """The newest ``limit`` verifications as trend points (E and L max), newest first."""
        rows = self._read("SELECT id, created_utc, calibration_id, e_max_mm, l_max_mm, passed FROM verifications"
                          f" ORDER BY id DESC LIMIT {int(limit)}")
        return [TrendPoint(id=r["id"], created_utc=r["created_utc"], calibration_id=r["calibration_id"],
                           e_max_mm=r["e_max_mm"], l_max_mm=r["l_max_mm"], passed=bool(r["passed"])) for r in rows]
