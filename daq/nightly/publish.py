"""The report of a stored calibration: written to a folder (the HTML certificate and its plots),
or as one page.

:func:`build_report` writes one calibration's report where it is asked;
:func:`report_page` renders it as one page; :func:`publish_nightly` writes what
the nightly job leaves for a person: the candidate's verification
(``verification.json``) and certificate, in a folder of their own named by date
and calibration under the certificates folder.
"""

from __future__ import annotations

import json
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, NamedTuple

from calibrate.gof import location_groups
from calibrate.json_safe import json_safe
from calibrate.progress import ProgressCallback, report_step
from daq.nightly.compare import OtherMethods, report_histories
from daq.nightly.run import NightlyVerification, one_blas_thread
from daq.settings import Settings
from daq.store.files import Output, write_atomic
from daq.store.storage import Store, StoredCalibration

NIGHTLY_VERIFICATION = Output("a nightly run's verification", rb'\{\s*"calibration_id"')
"""How the nightly job tells its own ``verification.json`` (the only file there it replaces)."""


class PublishedReport(NamedTuple):
    """The files written (``index.html`` first) and the certificate's number (None: a draft, the
    calibration is not released)."""

    files: list[Path]
    certificate_number: int | None

    @property
    def certificate_words(self) -> str:
        """``certificate No. 000012``, or that it is a draft."""
        if self.certificate_number is None:
            return "a DRAFT certificate: not released, no number"
        return f"certificate No. {self.certificate_number:06d}"


def build_report(store: Store, cal: StoredCalibration, settings: Settings, out_dir: Path,
                 others: OtherMethods | None = None, simulated: bool = False, limits: Any = None,
                 progress: ProgressCallback | None = None) -> PublishedReport:
    """Write the report of ``cal`` (poses from the store) into ``out_dir``.

    ``others`` says which other methods the convergence plot shows (:class:`OtherMethods`);
    ``simulated`` marks the certificate SIMULATED whatever the boards (the demo);
    ``limits`` (:class:`daq.nightly.report.ReportLimits`) says where the page
    stops showing every pose; ``progress`` is told each step (reading the
    poses, the other methods' fits, the certificate, each plot, each file).
    """
    from daq.nightly.report import DEFAULT_LIMITS, write_report  # matplotlib: only here

    with one_blas_thread():
        data = _report_data(store, cal, settings, others or OtherMethods(), simulated, progress)
        return PublishedReport(write_report(data, settings.station, out_dir, protect=[settings.db],
                                            limits=limits or DEFAULT_LIMITS, progress=progress),
                               data.certificate.number)


def report_page(store: Store, cal: StoredCalibration, settings: Settings) -> str:
    """The report of ``cal`` as one HTML page, its plots embedded (the web console's certificate).

    Nothing is written: the page shows the certificate number already issued
    for it (by :func:`build_report`), or says none was issued yet; the
    convergence plot shows the methods stored on the same poses, nothing is fitted.
    """
    from daq.nightly.report import render_html, report_images

    with one_blas_thread():
        data = _report_data(store, cal, settings, OtherMethods(fit_missing=False), issue=False)
        return render_html(data, report_images(data, settings.station))


def _report_data(store: Store, cal: StoredCalibration, settings: Settings, others: OtherMethods,
                 simulated: bool = False, progress: ProgressCallback | None = None, issue: bool = True):
    from daq.nightly.certificate import gather_certificate, used_poses  # matplotlib: only here
    from daq.nightly.report import report_data

    report_step(progress, "reading poses", 0)
    poses = used_poses(store, cal)
    locations = location_groups(poses.targets_m, poses.elbows)  # once, for the fits and the page
    histories = report_histories(store, cal, poses, settings.station, others, progress=progress,
                                 locations=locations)
    report_step(progress, "certificate", 0)
    cert = gather_certificate(store, cal, settings.station, settings.verification, simulated=simulated, issue=issue,
                              artefacts=settings.artefacts)
    report_step(progress, "errors per pose", 0)
    return report_data(cal, poses, settings.station, histories, certificate=cert, locations=locations)


def nightly_folder(root: Path, calibration_id: int, now: datetime | None = None) -> Path:
    """``ROOT/2026-12-21T023012Z-calibration-7``: one folder a run, sorted by date."""
    now = (now or datetime.now(UTC)).astimezone(UTC)
    return Path(root) / f"{now:%Y-%m-%dT%H%M%SZ}-calibration-{calibration_id}"


def publish_nightly(store: Store, cal: StoredCalibration, settings: Settings, root: Path,
                    verification: NightlyVerification | None, now: datetime | None = None) -> PublishedReport:
    """Write the nightly run's verification (``verification.json``: the candidate's and the
    baseline's, or why it was skipped) and the candidate's certificate into a dated folder."""
    out = nightly_folder(root, cal.id, now)
    published = build_report(store, cal, settings, out, OtherMethods(fit_missing=False))
    body = json.dumps(json_safe({"calibration_id": cal.id,
                                "verification": None if verification is None else verification.document(cal.id)}), indent=2,
                      allow_nan=False) + "\n"
    path = write_atomic(out / "verification.json", body, protect=[settings.db], output=NIGHTLY_VERIFICATION)
    return PublishedReport([*published.files, path], published.certificate_number)
