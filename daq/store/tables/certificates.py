"""The certificate numbers (table ``certificates``): the station's sequence, one number per released
calibration and verification, issued once and reused."""

from __future__ import annotations

from collections.abc import Sequence

from daq.store.schema import StoredCertificate
from daq.store.tables.base import StoreCore, Table
from daq.store.tables.calibrations import CalibrationsTable
from daq.timestamps import utc_now

_CERTIFICATE_OF = ("SELECT number, issued_utc, calibration_id, verification_sha256, simulated FROM certificates"
                   " WHERE calibration_id IS ? AND verification_sha256 IS ? AND simulated = ? ORDER BY number LIMIT 1")


def _certificate(row: Sequence[object]) -> StoredCertificate:
    number, issued, cid, sha, sim = row
    return StoredCertificate.model_validate({"number": number, "issued_utc": issued, "calibration_id": cid,
                                             "verification_sha256": sha, "simulated": bool(sim)})


class CertificatesTable(Table):
    """``store.certificates``: :meth:`number_for` issues (or finds), :meth:`issued` only finds."""

    OWNS = ("certificates",)

    def __init__(self, store: StoreCore, calibrations: CalibrationsTable) -> None:
        super().__init__(store)
        self._calibrations = calibrations  # whether, and when, a calibration was released

    def number_for(self, calibration_id: int | None, verification_sha256: str | None,
                   simulated: bool) -> StoredCertificate | None:
        """The certificate number of this calibration and verification: issued from the
        station's sequence the first time, the same number every time after.

        A number exists only for a released calibration: for one nobody released
        (or whose release was revoked) none is issued and this returns the one
        issued before, if any, else None (its certificate is a draft).  A number
        is never issued before the release it certifies: its time is the release's
        or later, whatever the clock says.
        """
        key = (calibration_id, verification_sha256, int(bool(simulated)))
        with self._write() as conn:
            row = conn.execute(_CERTIFICATE_OF, key).fetchone()
            cal = None if calibration_id is None else self._calibrations.get(calibration_id)
            if row is None and cal is not None and cal.released:
                conn.execute(
                    "INSERT INTO certificates (issued_utc, calibration_id, verification_sha256, simulated)"
                    " VALUES (?, ?, ?, ?)", (max(utc_now(), cal.released_utc or ""), *key),
                )
                row = conn.execute(_CERTIFICATE_OF, key).fetchone()
            return None if row is None else _certificate(row)

    def issued(self, calibration_id: int | None, verification_sha256: str | None,
               simulated: bool) -> StoredCertificate | None:
        """The number :meth:`number_for` issued for this calibration and verification,
        or None when none was issued yet (a read: nothing is written)."""
        rows = self._read(_CERTIFICATE_OF, (calibration_id, verification_sha256, int(bool(simulated))))
        return None if not rows else _certificate(tuple(rows[0]))

    def last_number(self) -> int:
        """The station's last issued certificate number (0 when none was issued)."""
        return int(self._read("SELECT coalesce(max(number), 0) AS n FROM certificates")[0]["n"])
