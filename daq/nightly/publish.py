"""The report of a stored calibration: written to a folder (the HTML certificate and its plots), or as one page."""

from __future__ import annotations

from pathlib import Path

from daq.nightly.compare import report_histories
from daq.settings import Settings
from daq.store.storage import Store, StoredCalibration


def build_report(store: Store, cal: StoredCalibration, settings: Settings, out_dir: Path,
                 fitted: dict[str, list[float]] | None = None, fit_missing: bool = True) -> list[Path]:
    """Write the report of ``cal`` (poses from the store) into ``out_dir``.

    ``fitted`` and ``fit_missing`` are those of :func:`report_histories`.
    """
    from daq.nightly.report import write_report  # matplotlib: only here

    data = _report_data(store, cal, settings, fitted, fit_missing)
    return write_report(data, settings.station, out_dir, protect=[settings.db])


def report_page(store: Store, cal: StoredCalibration, settings: Settings) -> str:
    """The report of ``cal`` as one HTML page, its plots embedded (the web console's certificate).

    The convergence plot shows the methods stored on the same poses; nothing is fitted.
    """
    from daq.nightly.report import render_html, report_images

    data = _report_data(store, cal, settings, None, False)
    return render_html(data, report_images(data, settings.station))


def _report_data(store: Store, cal: StoredCalibration, settings: Settings,
                 fitted: dict[str, list[float]] | None, fit_missing: bool):
    from daq.nightly.certificate import gather_certificate, used_poses  # matplotlib: only here
    from daq.nightly.report import report_data

    poses = used_poses(store, cal)
    histories = report_histories(store, cal, poses, settings.station, fitted, fit_missing)
    cert = gather_certificate(store, cal, settings.station, settings.verification)
    return report_data(cal, poses, settings.station, histories, certificate=cert)
