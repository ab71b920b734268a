"""Whether a person may put a calibration in service: the one rule ``armcal release`` and the page share."""

from __future__ import annotations

from typing import TYPE_CHECKING

from calibrate.errors import CalibrationError, InputError

if TYPE_CHECKING:
    from daq.store.storage import Store, StoredCalibration


def check_releasable(store: Store, cal: StoredCalibration) -> None:
    """Refuse to release a calibration a person should not put in service.

    Raises
    ------
    InputError
        When it is already released and active.
    CalibrationError
        When its fit did not converge or its latest verification failed.
    """
    if cal.active and cal.released_utc and not cal.revoked_utc:
        raise InputError(f"calibration {cal.id} is already released (by {cal.released_by}, {cal.released_utc}) "
                         "and active")
    if cal.record.fit.converged is False:
        raise CalibrationError(f"calibration {cal.id} did not converge: it cannot be released")
    verifications = store.verifications.rows(calibration_id=cal.id)
    if verifications and not verifications[-1].passed:
        v = verifications[-1]
        raise CalibrationError(
            f"calibration {cal.id} failed its latest verification ({v.created_utc}, E max {v.e_max_mm:.3f} mm"
            + ("" if v.l_max_mm is None else f", L max {v.l_max_mm:.3f} mm") + "): it cannot be released")
