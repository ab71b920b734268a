"""A stored calibration's parameters, written for other tools (JSON or CSV) and read back.

JSON::

    {"format": "armcal-calibration", "version": 1, "calibration_id": 3, "method": "lm",
     "param_set": "full", "created_utc": "...", "active": true,
     "parameters": {"alpha0": {"value": 0.12, "unit": "deg", "std": 0.01,
                               "nominal": 0.0, "identified": true}, ...}}

CSV: ``name,unit,value,std,nominal,identified``, one row per parameter in
:data:`calibrate.params.PARAM_NAMES` order.  Values keep every digit
(``repr`` of the float), so a file read back gives the same parameters.
Units are those of the parameter (``deg`` or ``m``); ``std`` is empty where
no standard error is known (a parameter held fixed or not identifiable).

:func:`calibration_summary` is one row of the calibration history as JSON
(``armcal calibrations --json`` and the web console's ``/api/calibrations``).
"""

from __future__ import annotations

import csv
import io
import json
import re
from collections.abc import Iterable
from typing import Any

from calibrate.errors import InputError
from calibrate.json_safe import json_safe
from calibrate.names import PARAM_NAMES, PARAM_UNITS
from daq.store.csvio import spreadsheet_safe
from daq.store.files import Output
from daq.store.names import EXPORT_FORMATS

EXPORT_FORMAT = "armcal-calibration"
CSV_COLUMNS = ("name", "unit", "value", "std", "nominal", "identified")
EXPORT_OUTPUTS = {
    "json": Output("a calibration export (JSON)", rb'\{\s*"format": "' + EXPORT_FORMAT.encode() + b'"'),
    "csv": Output("a calibration export (CSV)", re.escape(",".join(CSV_COLUMNS).encode()) + rb"\r?\n"),
}
"""How ``export --out`` tells an earlier export of its format (the only file it replaces)."""


def export_rows(calibration: Any) -> list[dict[str, Any]]:
    """One dict per parameter: name, unit, value, std, nominal, identified."""
    std, nominal = calibration.record.fit.std, calibration.record.fit.nominal
    identified = calibration.record.fit.identified or (False,) * len(PARAM_NAMES)
    rows = []
    for i, (name, unit, value) in enumerate(zip(PARAM_NAMES, PARAM_UNITS, calibration.values)):
        rows.append({
            "name": name, "unit": unit, "value": float(value), "std": json_safe(std[i]),
            "nominal": None if nominal is None else json_safe(nominal[i]), "identified": bool(identified[i]),
        })
    return rows


def export_calibration(calibration: Any, fmt: str = "json") -> str:
    """The text of an export of ``calibration`` (a StoredCalibration) in ``fmt``."""
    if fmt not in EXPORT_FORMATS:
        raise InputError(f"unknown export format {fmt!r} (choose json or csv)")
    rows = export_rows(calibration)
    if fmt == "json":
        doc = {
            "format": EXPORT_FORMAT, "version": 1, "calibration_id": calibration.id,
            "method": calibration.method, "param_set": calibration.param_set,
            "created_utc": calibration.created_utc, "active": calibration.active,
            "n_poses": calibration.n_poses,
            "parameters": {r["name"]: {k: r[k] for k in CSV_COLUMNS[1:]} for r in rows},
        }
        return json.dumps(doc, indent=2, allow_nan=False) + "\n"
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for r in rows:
        w.writerow([spreadsheet_safe(cell) for cell in (
            r["name"], r["unit"], repr(r["value"]), "" if r["std"] is None else repr(r["std"]),
            "" if r["nominal"] is None else repr(r["nominal"]), "yes" if r["identified"] else "no",
        )])
    return buf.getvalue()


def read_export(text: str) -> dict[str, float]:
    """Parameter values (name -> value, deg and m) from an export in either format.

    Raises
    ------
    InputError
        When the text is neither format or a parameter is missing.
    """
    stripped = text.lstrip()
    values: dict[str, float] = {}
    if stripped.startswith("{"):
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as err:
            raise InputError(f"calibration export is not valid JSON: {err}") from err
        if doc.get("format") != EXPORT_FORMAT:
            raise InputError("not an armcal calibration export (missing \"format\": \"armcal-calibration\")")
        for name, info in (doc.get("parameters") or {}).items():
            values[name] = float(info["value"])
    else:
        reader = csv.DictReader(io.StringIO(text))
        if reader.fieldnames is None or "name" not in reader.fieldnames or "value" not in reader.fieldnames:
            raise InputError("not an armcal calibration export (CSV needs name and value columns)")
        for line, row in enumerate(reader, start=2):
            try:
                values[row["name"]] = float(row["value"])
            except (TypeError, ValueError) as err:
                raise InputError(f"line {line}: value {row.get('value')!r} is not a number") from err
    missing = [n for n in PARAM_NAMES if n not in values]
    if missing:
        raise InputError(f"calibration export lacks parameters {', '.join(missing)}")
    return {n: values[n] for n in PARAM_NAMES}


HISTORY_ACTIONS = ("activate", "release", "revoke")
"""The audit rows that make a calibration's history in ``armcal calibrations --json``."""


def calibration_summary(cal: Any, last_verification: Any = None, trail: Iterable[Any] = ()) -> dict[str, Any]:
    """One history row as a JSON-able dict (with its last verification, if any).

    ``trail``: the audit trail (or part of it); its activations, releases and
    revokes of ``cal`` are its ``history``, oldest first, so a release a revoke
    was overridden by still shows the revoke.
    """
    v = last_verification
    history = [{"action": a.action, "utc": a.utc, "by": a.actor, "reason": a.reason,
                "calibration_from": a.calibration_from, "calibration_to": a.calibration_to,
                "overrides_revocation": a.detail.get("overrides_revocation"),
                "excluded_after_fit": a.detail.get("excluded_after_fit")}
               for a in trail if a.action in HISTORY_ACTIONS and cal.id in (a.calibration_from, a.calibration_to)]
    return {
        "id": cal.id, "created_utc": cal.created_utc, "method": cal.method, "params": cal.param_set,
        "n_poses": cal.n_poses, "sum_rms_estimated_m": cal.sum_rms_estimated_m,
        "holdout_sum_rms_m": cal.holdout_sum_rms_m, "active": cal.active, "promoted": cal.promoted,
        "promotion_code": None if cal.record.decision is None else str(cal.record.decision.code),
        "promotion_reason": cal.reason, "activated_utc": cal.activated_utc,
        "released_by": cal.released_by, "released_utc": cal.released_utc,
        "revoked_by": cal.revoked_by, "revoked_utc": cal.revoked_utc,
        "state": "revoked" if cal.revoked else "released" if cal.released else "active" if cal.active else "stored",
        "history": history,
        "last_verification": None if v is None else {
            "id": v.id, "created_utc": v.created_utc, "source": v.source, "n_points": v.n_points,
            "e_max_mm": v.e_max_mm, "l_max_mm": v.l_max_mm, "passed": v.passed,
            "decision": v.decision, "U_mm": v.U_mm,
        },
    }
