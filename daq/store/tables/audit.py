"""The audit trail (table ``audit``): who changed what, when and why; rows are only ever added."""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

from calibrate.json_safe import json_safe
from daq.store.pages import GROUP_COLUMNS, PLANNED, ReadingGroups, read_groups
from daq.store.schema import StoredAudit
from daq.store.tables.base import Table, rowid
from daq.timestamps import utc_now


class AuditTable(Table):
    """``store.audit``: append a row (:meth:`add`), read the trail (:meth:`rows`)."""

    OWNS = ("audit",)
    READS = ("poses",)  # the poses an exclusion changed, in what a plan sums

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

    def last_id(self) -> int:
        """The id of the last audit row (0: none)."""
        return int(self._read("SELECT coalesce(max(id), 0) AS n FROM audit")[0]["n"])

    def excluded_by(self, pose_ids: Sequence[int]) -> dict[int, str | None]:
        """Who made the latest exclusion of each of these poses (from the audit trail, on its pose index)."""
        if not pose_ids:
            return {}
        rows = self._read(
            "SELECT pose_id, actor FROM audit WHERE id IN (SELECT max(id) FROM audit WHERE action = 'exclude'"
            " AND pose_id IN (SELECT value FROM json_each(?)) GROUP BY pose_id)",
            (json.dumps([int(i) for i in pose_ids]),))
        return {int(r["pose_id"]): r["actor"] for r in rows}

    def exclusion_changes(self, after_audit_id: int, through_audit_id: int, through_pose_id: int) -> ReadingGroups:
        """The tagged calibration poses with ``id <= through_pose_id`` excluded (n = -1) or included
        again (n = +1) by the audit rows ``after_audit_id < id <= through_audit_id``, one group an
        audit row, in order (read from the audit rows' id range: CROSS JOIN keeps it the outer loop)."""
        tagged = PLANNED.format(p="p.").replace("p.excluded = 0 AND ", "")
        return read_groups(
            self._store,
            f"SELECT {', '.join('p.' + c for c in GROUP_COLUMNS.split(', '))},"
            " CASE a.action WHEN 'exclude' THEN -1 ELSE 1 END FROM audit a CROSS JOIN poses p ON p.id = a.pose_id"
            f" WHERE a.id > ? AND a.id <= ? AND a.action IN ('exclude', 'include') AND p.id <= ? AND {tagged}"
            " ORDER BY a.id", (after_audit_id, through_audit_id, through_pose_id))
