"""The interim checks (table ``checks``, ``armcal check``): a value, in control or not, and the whole result."""

from __future__ import annotations

import json
from typing import Any

from calibrate.json_safe import json_safe
from daq.store.schema import StoredCheck
from daq.store.tables.base import Table, rowid
from daq.timestamps import utc_now


class ChecksTable(Table):
    """``store.checks``: store a check (:meth:`add`), read them (:meth:`rows`)."""

    OWNS = ("checks",)

    def add(self, result: dict[str, Any], calibration_id: int | None, session_id: int | None, kind: str,
            value_mm: float, in_control: bool) -> int:
        """Store an interim check (``armcal check``; ``result``: its JSON); returns its id."""
        result_json = json.dumps(json_safe(result), allow_nan=False)
        with self._write() as conn:
            cur = conn.execute(
                "INSERT INTO checks (created_utc, calibration_id, session_id, kind, value_mm, in_control,"
                " result_json) VALUES (?, ?, ?, ?, ?, ?, ?)",
                (utc_now(), calibration_id, session_id, kind, float(value_mm), int(bool(in_control)), result_json),
            )
            return rowid(cur)

    def rows(self, calibration_id: int | None = None) -> list[StoredCheck]:
        """Stored interim checks, oldest first: all, or those made with one calibration."""
        if calibration_id is None:
            rows = self._read("SELECT * FROM checks ORDER BY id")
        else:
            rows = self._read("SELECT * FROM checks WHERE calibration_id = ? ORDER BY id", (calibration_id,))
        return [StoredCheck(id=r["id"], created_utc=r["created_utc"], calibration_id=r["calibration_id"],
                            session_id=r["session_id"], kind=r["kind"], value_mm=r["value_mm"],
                            in_control=bool(r["in_control"]), result=json.loads(r["result_json"])) for r in rows]
