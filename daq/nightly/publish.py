"""The report of a stored calibration, written to a folder: the HTML certificate and its plots."""

from __future__ import annotations

from pathlib import Path

from daq.nightly.compare import report_histories
from daq.settings import Settings
from daq.store.storage import Store, StoredCalibration


def build_report(store: Store, cal: StoredCalibration, settings: Settings, out_dir: Path,
                 fitted: dict[str, list[float]] | None = None, fit_missing: bool = True,
                 simulated: bool = False) -> list[Path]:
    """Write the report of ``cal`` (poses from the store) into ``out_dir``.

    ``fitted`` and ``fit_missing`` are those of :func:`report_histories`;
    ``simulated`` marks the certificate SIMULATED whatever the boards (the demo).
    """
    from daq.nightly.certificate import gather_certificate, used_poses  # matplotlib: only here
    from daq.nightly.report import report_data, write_report

    poses = used_poses(store, cal)
    histories = report_histories(store, cal, poses, settings.station, fitted, fit_missing)
    cert = gather_certificate(store, cal, settings.station, settings.verification, simulated=simulated)
    data = report_data(cal, poses, settings.station, histories, certificate=cert)
    return write_report(data, settings.station, out_dir, protect=[settings.db])
