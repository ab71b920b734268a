"""The report of a stored calibration: written to a folder (the HTML certificate and its plots), or as one page."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from calibrate.progress import ProgressCallback, report_step
from daq.nightly.compare import report_histories
from daq.settings import Settings
from daq.store.storage import Store, StoredCalibration


def build_report(store: Store, cal: StoredCalibration, settings: Settings, out_dir: Path,
                 fitted: dict[str, list[float]] | None = None, fit_missing: bool = True,
                 limits: Any = None, progress: ProgressCallback | None = None) -> list[Path]:
    """Write the report of ``cal`` (poses from the store) into ``out_dir``.

    ``fitted`` and ``fit_missing`` are those of :func:`report_histories`,
    ``limits`` (:class:`daq.nightly.report.ReportLimits`) where the page stops
    showing every pose; ``progress`` is told each step (reading the poses,
    the other methods' fits, the certificate, each plot, each file).
    """
    from daq.nightly.report import DEFAULT_LIMITS, write_report  # matplotlib: only here

    data = _report_data(store, cal, settings, fitted, fit_missing, progress)
    return write_report(data, settings.station, out_dir, protect=[settings.db], limits=limits or DEFAULT_LIMITS,
                        progress=progress)


def report_page(store: Store, cal: StoredCalibration, settings: Settings) -> str:
    """The report of ``cal`` as one HTML page, its plots embedded (the web console's certificate).

    The convergence plot shows the methods stored on the same poses; nothing is fitted.
    """
    from daq.nightly.report import render_html, report_images

    data = _report_data(store, cal, settings, None, False)
    return render_html(data, report_images(data, settings.station))


def _report_data(store: Store, cal: StoredCalibration, settings: Settings,
                 fitted: dict[str, list[float]] | None, fit_missing: bool,
                 progress: ProgressCallback | None = None):
    from daq.nightly.certificate import gather_certificate, used_poses  # matplotlib: only here
    from daq.nightly.report import report_data

    report_step(progress, "reading poses", 0)
    poses = used_poses(store, cal)
    histories = report_histories(store, cal, poses, settings.station, fitted, fit_missing, progress=progress)
    report_step(progress, "certificate", 0)
    cert = gather_certificate(store, cal, settings.station, settings.verification)
    report_step(progress, "errors per pose", 0)
    return report_data(cal, poses, settings.station, histories, certificate=cert)
