"""The calibrations (table ``calibrations``) and the history of which one was active (table ``activations``):
store a fit, make one active, release and revoke it."""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any

from calibrate.errors import InputError, NotFound, Remedy
from calibrate.json_safe import json_safe
from calibrate.names import PARAM_NAMES
from daq.store.pages import DEFAULT_PAGE, Page, TrendPoint, check_page, keyset
from daq.store.record import CalibrationRecord
from daq.store.schema import CalibrationHead, StoredActivation, StoredCalibration
from daq.store.tables.audit import AuditTable
from daq.store.tables.base import StoreCore, Table, rowid
from daq.store.tables.poses import PosesTable
from daq.timestamps import utc_now


def strictly_after(now: str, earlier: str | None) -> str:
    """``now``, or a microsecond after ``earlier`` when the clock reads ``earlier`` or before (stepped back):
    a release and a revoke are ordered by their times."""
    if earlier is None or now > earlier:
        return now
    later = datetime.fromisoformat(earlier.replace("Z", "+00:00")) + timedelta(microseconds=1)
    return later.strftime("%Y-%m-%dT%H:%M:%S.%fZ")


_HEAD_COLUMNS = ("id, created_utc, method, param_set, seed, values_json, report_json, n_poses, holdout_sum_rms_m,"
                 " sum_rms_estimated_m, active, promoted, promoted_reason, activated_utc, released_by, released_utc,"
                 " revoked_by, revoked_utc")


def _head(r: sqlite3.Row) -> CalibrationHead:
    return CalibrationHead(**CalibrationHead.fields_of(dict(zip(r.keys(), r))))


@dataclass(frozen=True)
class FittedValues:
    """What a fit found and how: the 15 parameters in ``PARAM_NAMES`` order (deg and m), the poses it
    used, its method and parameter set, the seed, and the station configuration it was fitted under."""

    values: Iterable[float]
    pose_ids: Sequence[int]
    method: str
    param_set: str
    seed: int | None = None
    station_json: str | None = None


def calibration_of(r: sqlite3.Row) -> StoredCalibration:
    """A ``calibrations`` row as its record."""
    return StoredCalibration(**StoredCalibration.fields_of(dict(zip(r.keys(), r))), pose_ids=tuple(json.loads(r["pose_ids_json"])),
                             station_json=r["station_json"])


class CalibrationsTable(Table):
    """``store.calibrations``: store a fit (:meth:`add`), read them, make one active, release, revoke."""

    OWNS = ("calibrations", "activations")

    def __init__(self, store: StoreCore, audit: AuditTable, poses: PosesTable) -> None:
        super().__init__(store)
        self._audit = audit  # a switch's, a release's and a revoke's audit rows
        self._poses = poses  # the poses excluded since a fit

    def add(self, record: CalibrationRecord, fitted: FittedValues, *, activate: bool = False,
            reason: str | None = None, actor: str | None = None) -> int:
        """Store a calibration and, when ``activate``, make it the active one (an audit row by ``actor``).

        Parameters
        ----------
        record : CalibrationRecord
            The fit, the nightly run's fields, the verification and the
            decision; its fit's ``holdout_sum_rms_m`` and
            ``sum_rms_estimated_m`` are copied into their own columns.
            Non-finite floats are stored as null (JSON has no NaN).
        fitted : FittedValues
            The estimated parameters, the poses the fit used, the method.
        activate : bool
            Promote it: it becomes the only active calibration.
        reason : str, optional
            Why it was (or was not) promoted (default: the record's decision's reason).

        Returns
        -------
        int
            The calibration's id.
        """
        vals = [float(v) for v in fitted.values]
        if len(vals) != len(PARAM_NAMES):
            raise ValueError(f"expected {len(PARAM_NAMES)} parameter values, got {len(vals)}")
        if not isinstance(record, CalibrationRecord):
            raise TypeError(f"a calibration is stored as a CalibrationRecord, not {type(record).__name__}")
        if reason is None and record.decision is not None:
            reason = record.decision.reason
        ids = [int(i) for i in fitted.pose_ids]
        with self._write() as conn:
            cur = conn.execute(
                "INSERT INTO calibrations (created_utc, method, param_set, seed, values_json, report_json,"
                " pose_ids_json, n_poses, holdout_sum_rms_m, sum_rms_estimated_m, promoted,"
                " promoted_reason, station_json) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (
                    utc_now(), fitted.method, fitted.param_set, fitted.seed, json.dumps(dict(zip(PARAM_NAMES, vals))),
                    record.model_dump_json(), json.dumps(ids), len(ids), json_safe(record.fit.holdout_sum_rms_m),
                    json_safe(record.fit.sum_rms_estimated_m), int(bool(activate)), reason, fitted.station_json,
                ),
            )
            cid = rowid(cur)
            if activate:
                self.set_active(cid, reason=reason, actor=actor)
            return cid

    def set_active(self, calibration_id: int, reason: str | None = None, actor: str | None = None) -> None:
        """Make this calibration the only active one (promotion, rollback or release),
        and write the switch to the audit trail (``activate``, from the calibration
        active before to this one, by ``actor``)."""
        with self._write() as conn:
            if not conn.execute("SELECT 1 FROM calibrations WHERE id = ?", (calibration_id,)).fetchone():
                raise NotFound(f"no calibration with id {calibration_id}")
            before = conn.execute("SELECT id FROM calibrations WHERE active = 1").fetchone()
            now = utc_now()
            self._audit.add("activate", actor=actor, calibration_from=None if before is None else int(before[0]),
                                  calibration_to=calibration_id, reason=reason, utc=now)
            conn.execute("UPDATE calibrations SET active = 0 WHERE active = 1")
            conn.execute(
                "UPDATE calibrations SET active = 1, activated_utc = ? WHERE id = ?", (now, calibration_id)
            )
            conn.execute(
                "INSERT INTO activations (calibration_id, activated_utc, reason) VALUES (?, ?, ?)",
                (calibration_id, now, reason),
            )

    def rows(self) -> list[StoredCalibration]:
        """Every stored calibration, oldest first."""
        return [calibration_of(r) for r in self._read("SELECT * FROM calibrations ORDER BY id")]

    def get(self, calibration_id: int) -> StoredCalibration:
        """The calibration with this id (:class:`NotFound` if there is none)."""
        rows = self._read("SELECT * FROM calibrations WHERE id = ?", (calibration_id,))
        if not rows:
            raise NotFound(f"no calibration with id {calibration_id}")
        return calibration_of(rows[0])

    def active(self) -> StoredCalibration | None:
        """The active calibration, or None when none has been promoted."""
        rows = self._read("SELECT * FROM calibrations WHERE active = 1")
        return calibration_of(rows[0]) if rows else None

    def activations(self) -> list[StoredActivation]:
        """The history of :meth:`set_active`, oldest first."""
        return [StoredActivation(**r) for r in self._read("SELECT * FROM activations ORDER BY id")]

    def release(self, calibration_id: int, by: str, reason: str | None = None,
                override_revocation: bool = False) -> None:
        """A person releases this calibration: it is marked released (by whom, when) and
        becomes the active one; the release and the activation are two audit rows.

        Refused (:class:`InputError`) for a calibration fitted with poses that
        were excluded after its fit, unless ``reason`` says why it is released
        all the same (the poses and the reason are in the release's audit row),
        and for a revoked one, unless ``override_revocation`` with a ``reason``
        (audited with the revocation it overrides; its revocation stays on
        record): a revoked calibration goes back into service by a new fit.
        """
        if not by or not by.strip():
            raise ValueError("a release needs the name of the person who releases it")
        with self._write() as conn:
            cal = self.get(calibration_id)
            detail = self._release_detail(cal, (reason or "").strip(), override_revocation)
            before = self.active()
            now = strictly_after(utc_now(), cal.revoked_utc)
            conn.execute("UPDATE calibrations SET released_by = ?, released_utc = ? WHERE id = ?", (by, now, cal.id))
            self._audit.add("release", actor=by, calibration_from=None if before is None else before.id,
                                  calibration_to=cal.id, reason=reason, utc=now, detail=detail)
            self.set_active(cal.id, reason=f"released by {by}" + (f": {reason}" if reason else ""), actor=by)

    def _release_detail(self, cal: StoredCalibration, stated: str, override_revocation: bool) -> dict[str, Any]:
        """The release's audit detail (JSON), or the refusal of a revoked calibration or of poses excluded
        since its fit without a stated reason."""
        detail: dict[str, Any] = {"promotion_reason": None if cal.record.decision is None
                                  else cal.record.decision.reason}
        if cal.revoked:
            if not (override_revocation and stated):
                raise InputError(
                    f"calibration {cal.id} was revoked by {cal.revoked_by} at {cal.revoked_utc}: a revoked "
                    "calibration goes back into service by a new fit", remedy=Remedy.OVERRIDE_REVOCATION)
            detail["overrides_revocation"] = {"by": cal.revoked_by, "utc": cal.revoked_utc}
        excluded = self._poses.excluded_since_fit(cal)
        if excluded and not stated:
            listed = "; ".join(f"{pid} ({why or 'no reason given'})" for pid, why in excluded[:10])
            more = f" and {len(excluded) - 10} more" if len(excluded) > 10 else ""
            raise InputError(
                f"calibration {cal.id} was fitted with {len(excluded)} pose(s) excluded after its fit: "
                f"{listed}{more}; fit again without them", remedy=Remedy.RELEASE_REASON)
        if excluded:
            detail["excluded_after_fit"] = [pid for pid, _ in excluded]
        return detail

    def revoke(self, by: str, reason: str, calibration_id: int | None = None) -> int | None:
        """A person withdraws a calibration from service (default: the active one).

        It is marked revoked (by whom, when).  When it was the active one, the
        calibration active before it (the latest one activated before it that is
        not revoked) becomes active again, or none (the nominal arm) when there
        is no such one.  The revoke, and the activation it causes, are audit rows.

        Returns
        -------
        int or None
            The calibration active now.
        """
        if not by or not by.strip():
            raise ValueError("a revoke needs the name of the person who revokes")
        with self._write() as conn:
            if calibration_id is None:
                active = self.active()
                if active is None:
                    raise InputError("no active calibration to revoke")
                calibration_id = active.id
            cal = self.get(calibration_id)
            if cal.revoked:
                raise InputError(f"calibration {cal.id} was already revoked by {cal.revoked_by} at {cal.revoked_utc}")
            now = strictly_after(utc_now(), cal.released_utc)
            conn.execute("UPDATE calibrations SET revoked_by = ?, revoked_utc = ? WHERE id = ?", (by, now, cal.id))
            back = self._back_after_revoke(conn, cal)
            self._audit.add("revoke", actor=by, calibration_from=cal.id, calibration_to=back, reason=reason,
                                  utc=now, detail={"was_active": cal.active})
            if cal.active:
                if back is None:
                    conn.execute("UPDATE calibrations SET active = 0 WHERE id = ?", (cal.id,))
                    self._audit.add("activate", actor=by, calibration_from=cal.id, calibration_to=None,
                                          reason=f"calibration {cal.id} revoked: the nominal arm is in use", utc=now)
                else:
                    self.set_active(back, reason=f"calibration {cal.id} revoked by {by}: {reason}", actor=by)
            return back

    def _back_after_revoke(self, conn: sqlite3.Connection, cal: StoredCalibration) -> int | None:
        """The calibration active once ``cal`` is revoked: for the active one, the latest other one
        activated that is not revoked (or released again since); else the active one."""
        if not cal.active:
            active = self.active()
            return None if active is None else active.id
        row = conn.execute(
            "SELECT a.calibration_id FROM activations a JOIN calibrations c ON c.id = a.calibration_id"
            " WHERE a.calibration_id != ? AND (c.revoked_utc IS NULL OR c.released_utc > c.revoked_utc)"
            " ORDER BY a.id DESC LIMIT 1",
            (cal.id,),
        ).fetchone()
        return None if row is None else int(row[0])

    # -- heads: a calibration without the list of every pose id it was fitted to

    def active_head(self) -> CalibrationHead | None:
        """The active calibration without its pose ids, or None (the nominal arm)."""
        rows = self._read(f"SELECT {_HEAD_COLUMNS} FROM calibrations WHERE active = 1")
        return _head(rows[0]) if rows else None

    def heads(self, cursor: int | None = None, limit: int = DEFAULT_PAGE, newest_first: bool = False) -> Page:
        """One page of :class:`CalibrationHead` after ``cursor`` in id order."""
        check_page(cursor, limit)
        terms: list[str] = []
        params: list[object] = []
        sql = f"SELECT {_HEAD_COLUMNS} FROM calibrations" + keyset(terms, params, cursor, newest_first)
        return Page.of(self._read(f"{sql} LIMIT {int(limit) + 1}", params), limit, _head)

    def newest_points(self, limit: int) -> list[TrendPoint]:
        """The newest ``limit`` calibrations as trend points (held-out ΣRMS), newest first."""
        rows = self._read("SELECT id, created_utc, active, holdout_sum_rms_m FROM calibrations ORDER BY id DESC"
                          f" LIMIT {int(limit)}")
        return [TrendPoint(id=r["id"], created_utc=r["created_utc"], calibration_id=r["id"], active=bool(r["active"]),
                           holdout_sum_rms_m=r["holdout_sum_rms_m"]) for r in rows]
