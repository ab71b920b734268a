"""The audit trail (table ``audit``): who changed what, when and why; rows are only ever added."""

from __future__ import annotations

import json
from typing import Any

from calibrate.json_safe import json_safe
from daq.store.schema import StoredAudit
from daq.store.tables.base import Table, rowid
from daq.timestamps import utc_now


class AuditTable(Table):
    """``store.audit``: append a row (:meth:`add`), read the trail (:meth:`rows`)."""

    OWNS = ("audit",)

    def add(
        self,
        action: str,
        *,
        actor: str | None = None,
        calibration_from: int | None = None,
        calibration_to: int | None = None,
        pose_id: int | None = None,
        reason: str | None = None,
        detail: dict[str, Any] | None = None,
        utc: str | None = None,
    ) -> int:
        """Append a row to the audit trail; returns its id.

        Inside :meth:`Store.transaction` it is part of the change it records (both
        are stored, or neither).

        Parameters
        ----------
        action : str
            A short lowercase word: ``activate``, ``release``, ``revoke``,
            ``exclude``, ``include``, ...
        actor : str, optional
            Who did it (a person's name, or the job that did it).
        calibration_from, calibration_to : int, optional
            The calibration active before and after (or the one concerned).
        pose_id : int, optional
            The pose concerned.
        reason : str, optional
            Why, in the actor's words.
        detail : dict, optional
            Anything else worth keeping (JSON; non-finite floats as null).
        utc : str, optional
            When (default: now).
        """
        if not action or not action.replace("_", "").isalpha() or not action.islower() or not action.isascii():
            raise ValueError(f"audit action must be a short lowercase word, not {action!r}")
        try:
            detail_json = json.dumps(json_safe(detail or {}), allow_nan=False)
        except (TypeError, ValueError) as err:
            raise ValueError(f"audit detail is not JSON-able: {err}") from err
        with self._write() as conn:
            cur = conn.execute(
                "INSERT INTO audit (utc, actor, action, calibration_from, calibration_to, pose_id, reason,"
                " detail_json) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (utc or utc_now(), actor, action, calibration_from, calibration_to, pose_id, reason, detail_json),
            )
            return rowid(cur)

    def rows(
        self, action: str | None = None, calibration_id: int | None = None, pose_id: int | None = None
    ) -> list[StoredAudit]:
        """The audit trail, oldest first: all of it, or the rows of one action, of one
        calibration (as ``calibration_from`` or ``calibration_to``) or of one pose."""
        where: list[str] = []
        params: list[object] = []
        if action is not None:
            where.append("action = ?")
            params.append(action)
        if calibration_id is not None:
            where.append("(calibration_from = ? OR calibration_to = ?)")
            params += [calibration_id, calibration_id]
        if pose_id is not None:
            where.append("pose_id = ?")
            params.append(pose_id)
        sql = "SELECT * FROM audit" + (" WHERE " + " AND ".join(where) if where else "") + " ORDER BY id"
        return [
            StoredAudit(id=r["id"], utc=r["utc"], actor=r["actor"], action=r["action"],
                        calibration_from=r["calibration_from"], calibration_to=r["calibration_to"],
                        pose_id=r["pose_id"], reason=r["reason"], detail=json.loads(r["detail_json"] or "{}"))
            for r in self._read(sql, params)
        ]
