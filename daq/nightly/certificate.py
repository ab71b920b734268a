"""The report as a calibration certificate, in the order an auditor reads it.

:func:`gather_certificate` reads what a certificate states from the store
(its number from the station's sequence, the identities of the lab, the arm,
the board, the plate and the gauge blocks, the temperature of every session,
the sessions and boards behind the poses, the excluded poses, the
verification points, the calibration it replaced, who released it) and
computes the verification, its test uncertainty and the predicted
uncertainty over the plate; :func:`certificate_images` draws its plots and
:func:`render_certificate` its HTML sections, which :mod:`daq.nightly.report`
puts on the page::

    banner         SIMULATED (every page, in print too) when the data are simulated
    summary        number, identities, environment, MPEs and their source, the result
                   (verdict and verification table), the test uncertainty U (k = 2),
                   the decision rule, the deviations from ISO 10360-12, the approval
                   and the next due date
    model_heading  then the calibration model and the fit's details
    uncertainty, fit, comparison, traceability
    css            the page's print rules: page numbers, the certificate number and
                   the SIMULATED mark in the margins of every page

A certificate is SIMULATED when any session behind its poses was taken from a
board whose serial starts with :data:`SIMULATED_SERIAL_PREFIX` (the simulated
board's), or when the caller says so (the demo).
"""

from __future__ import annotations

import hashlib
import html
import json
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime, timedelta
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from calibrate.errors import ConfigError, InputError
from calibrate.json_safe import json_safe
from calibrate.names import PARAM_NAMES, PARAM_UNITS
from calibrate.report import cost_in_words
from calibrate.station import StationConfig
from calibrate.verification import (
    PlateUncertainty,
    VerificationConfig,
    correlation_matrix,
    plate_uncertainty,
)
from daq.nightly.conformity_pages import (
    BAR_CHECKS_PLOT,
    CHECKS_PLOT,
    checks_html,
    conformity_html,
    decision_sentence,
    plot_checks,
)
from daq.nightly.figures import colorbar_axes, fixed_figure
from daq.nightly.verification_model import PointRef, VerificationRecord
from daq.nightly.verify import describe_point, verification_poses, verify_calibration
from daq.store.names import SIMULATED_SERIAL_PREFIX
from daq.store.record import PlacementRecord
from daq.store.storage import PoseColumns, Store, StoredCalibration

DRAFT_HEADING = "DRAFT calibration certificate: not released, no number"
"""The heading (and the margin of every printed page) of a certificate of a calibration nobody released."""
EXCLUDED_ROWS = 200
"""Excluded poses listed on a certificate; past it, how many more."""
CERTIFICATE_PLOTS = ("verification_length.png", "verification_articulation.png", "uncertainty_map.png",
                     "correlation.png", CHECKS_PLOT, BAR_CHECKS_PLOT)

@dataclass(frozen=True)
class Approval:
    """Whether a person released the calibration, and until when it holds."""

    state: str  # "released", "automatic" (activated by the promotion rules), "not released", "revoked"
    released_by: str | None
    released_utc: str | None
    revoked_by: str | None
    revoked_utc: str | None
    activated_utc: str | None
    active: bool
    promoted_reason: str | None
    interval_days: int
    next_due: str | None  # YYYY-MM-DD, or None when not in service

    @classmethod
    def of(cls, cal: StoredCalibration, interval_days: int) -> Approval:
        if cal.revoked:
            state = "revoked"
        elif cal.released:
            state = "released"
        elif cal.active:
            state = "automatic"
        else:
            state = "not released"
        start = cal.released_utc if state == "released" else cal.activated_utc if state == "automatic" else None
        due = None
        if start:
            due = (datetime.fromisoformat(start) + timedelta(days=interval_days)).date().isoformat()
        return cls(state, cal.released_by, cal.released_utc, cal.revoked_by, cal.revoked_utc, cal.activated_utc,
                   bool(cal.active), cal.reason, interval_days, due)


@dataclass(frozen=True)
class CertificateSession:
    """A session behind the certificate's poses, as its traceability table lists it."""

    id: int
    source: str
    operator: str | None
    started_utc: str
    ended_utc: str | None
    board_serial: str | None
    firmware: str | None
    source_file: str | None
    n_poses: int  # calibration poses of the session the calibration used
    n_verification: int  # verification poses of the session
    temperature_c: float | None
    duration_s: float | None  # by the monotonic clock, when the store that started it ended it
    wall_clock_stepped_back: bool
    purposes: tuple[str, ...]  # "calibration", "verification": what its poses were used for


@dataclass(frozen=True)
class SessionTemperature:
    """A session's temperature at capture, and what is wrong with it ("" or None: nothing)."""

    session: int
    purposes: tuple[str, ...]
    temperature_c: float | None
    warning: str | None


@dataclass(frozen=True)
class ExcludedPose:
    """A calibration pose excluded before the fit, with the reason given."""

    id: int
    hole: str | None
    height_mm: float | None
    elbow: str | None
    reason: str | None
    excluded_utc: str | None


@dataclass(frozen=True)
class Replaced:
    """The calibration a certificate's calibration was to replace: the one active when it was
    fitted, or the nominal arm (``id`` None)."""

    id: int | None
    label: str  # "calibration 4", "nominal arm", "calibration 4 (no longer stored)"
    recorded: bool  # the fit kept a baseline record
    promoted: bool  # the certificate's calibration was promoted over it
    sum_rms_on_these_poses_m: float | None
    holdout_sum_rms_m: float | None
    values: tuple[float, ...] | None
    created_utc: str | None
    verification: VerificationRecord | None = None  # its verification, on the same points


@dataclass(frozen=True)
class FitFigures:
    """The certificate's calibration's own figures, as the comparison table shows them."""

    values: tuple[float, ...]
    holdout_txt: str = "—"
    sum_rms_txt: str = "—"


@dataclass(frozen=True)
class Certificate:
    """What the certificate states beyond the calibration report."""

    version: str
    calibration_id: int
    fit_utc: str
    station_json: str
    station_sha256: str
    mpe: VerificationConfig
    boards: tuple[tuple[str | None, str | None], ...]
    operators: tuple[str, ...]
    sessions: tuple[CertificateSession, ...]
    capture_first_utc: str | None
    capture_last_utc: str | None
    used_pose_ids: tuple[int, ...]
    excluded: tuple[ExcludedPose, ...]
    verification: VerificationRecord | None  # the verification (its JSON form is what the number's hash covers)
    verification_note: str | None
    uncertainty: tuple[PlateUncertainty, ...] | None
    replaced: Replaced | None
    correlation: np.ndarray | None
    correlation_names: tuple[str, ...]
    identified_combinations: tuple[str, ...]
    converged: bool | None
    final_cost: float | None
    final_cost_unit: str
    number: int | None = 0  # the certificate number (the station's sequence); None: not issued yet
    issued_utc: str = ""  # when that number was issued
    simulated: bool = False
    fitted_station: StationConfig = field(default_factory=StationConfig)  # identities, as when fitted
    temperatures: tuple[SessionTemperature, ...] = ()
    environment_warnings: tuple[str, ...] = ()
    approval: Approval | None = None
    figures: FitFigures = field(default_factory=lambda: FitFigures(()))
    checks: tuple[tuple[str, Any], ...] = ()  # (date, calibrate.control.ControlVerdict): the interim checks
    replaced_out_of_control: tuple[str, ...] = ()  # the checks of the calibration it replaced that were out of control
    plate_setups: tuple[PlacementRecord, ...] = ()  # the extra plate setups' placements the fit carried
    bar_checks: tuple[tuple[str, Any], ...] = ()  # the bar's interim checks, a chart of their own

    @property
    def number_text(self) -> str:
        return "not issued" if self.number is None else f"{self.number:06d}"

    @property
    def heading(self) -> str:
        """``Calibration certificate No. 000012``, or that this is a draft (a number exists only for
        a released calibration)."""
        if self.number is None:
            return DRAFT_HEADING
        return f"Calibration certificate No. {self.number_text}"


def used_poses(store: Store, cal: StoredCalibration) -> PoseColumns:
    """The stored poses a calibration used, as columns in id order (any no longer stored left out;
    what a report shows: no sessions, settle spreads or probes)."""
    return store.poses.columns(include_excluded=True, purpose=None, ids=cal.pose_ids, extras=False)


def _fitted_station(station_json: str, station: StationConfig) -> StationConfig:
    """The station configuration a calibration was fitted with (identities as they were), else ``station``."""
    from calibrate.station import station_from_mapping

    try:
        return station_from_mapping(json.loads(station_json))
    except (ConfigError, ValueError, TypeError):
        return station


def _temperatures(sessions: list[CertificateSession], station: StationConfig
                  ) -> tuple[tuple[SessionTemperature, ...], tuple[str, ...]]:
    """Each session's temperature at capture and what is wrong with it (outside the range, not recorded)."""
    env = station.environment
    rows, warnings = [], []
    for s in sessions:
        t = s.temperature_c
        why = ("not recorded" if t is None else env.outside(float(t)))
        rows.append(SessionTemperature(s.id, s.purposes, t, why))
        if why:
            warnings.append(f"session {s.id}: temperature {why}")
    return tuple(rows), tuple(warnings)


def gather_certificate(store: Store, cal: StoredCalibration, station: StationConfig, mpe: VerificationConfig,
                       simulated: bool = False, issue: bool = True, artefacts: tuple[Any, ...] = ()) -> Certificate:
    """Everything the certificate of ``cal`` states, from the store.

    With ``issue`` the certificate number is issued here (the station's sequence,
    once for each calibration and verification result; the same number when the
    same report is written again): the report's write path.  Without, nothing is
    written: the number is the one already issued, or None (a page only shown).
    ``simulated`` marks it SIMULATED whatever the boards were (the demo); ``artefacts``: the bars.
    """
    from daq import armcal_version

    station_json = cal.station_json or station.model_dump_json()
    pretty = json.dumps(json.loads(station_json), indent=2, sort_keys=True)
    fitted = _fitted_station(station_json, station)
    per_session = {r.session_id: r for r in store.poses.sessions_of(cal.pose_ids)}  # counted in the database
    vpts = verification_poses(store)
    sessions = []
    for sid in sorted({*(k for k in per_session if k is not None),
                       *(p.session_id for p in vpts if p.session_id is not None)}):
        try:
            s = store.sessions.get(sid)
        except InputError:
            continue
        n_cal = per_session[sid].n_poses if sid in per_session else 0
        n_ver = sum(p.session_id == s.id for p in vpts)
        sessions.append(CertificateSession(
            id=s.id, source=s.source, operator=s.operator, started_utc=s.started_utc, ended_utc=s.ended_utc,
            board_serial=s.board_serial, firmware=s.firmware, source_file=s.source_file, n_poses=n_cal,
            n_verification=n_ver, temperature_c=s.temperature_c, duration_s=s.duration_s,
            wall_clock_stepped_back=s.wall_clock_stepped_back,
            purposes=tuple(k for k, n in (("calibration", n_cal), ("verification", n_ver)) if n)))
    simulated = simulated or any((s.board_serial or "").startswith(SIMULATED_SERIAL_PREFIX) for s in sessions)
    temperatures, env_warnings = _temperatures(sessions, fitted)
    boards = tuple(sorted({(s.board_serial, s.firmware) for s in sessions if s.board_serial or s.firmware}, key=str))
    operators = tuple(sorted({s.operator for s in sessions if s.operator}))
    times = sorted(t for r in per_session.values() for t in (r.first_utc, r.last_utc) if t is not None)
    used = set(cal.pose_ids)
    excluded = tuple(
        ExcludedPose(p.id, p.hole, p.height_mm, p.elbow, p.excluded_reason, p.excluded_utc)
        for p in store.poses.rows(purpose="calibration", only_excluded=True)
        if p.id not in used and p.created_utc <= cal.created_utc
    )
    document, note = None, None
    try:
        document = verify_calibration(store, station, mpe, cal, vpts, record=False, artefacts=artefacts).to_dict()
    except InputError as err:
        note = str(err)
    verification = None if document is None else VerificationRecord.parse(document)
    cov = cal.record.fit.covariance_matrix
    uncertainty = tuple(plate_uncertainty(np.asarray(cal.values), cov, station)) if cov is not None else None
    ident = np.array(cal.record.fit.identified or (False,) * len(PARAM_NAMES), dtype=bool)
    corr = correlation_matrix(cov, ident) if cov is not None and ident.any() else None
    replaced = _replaced(store, cal, station, mpe, vpts)
    checks, bar_checks, replaced_out = _interim_checks(store, cal.id, replaced.id)
    v_sha = None if document is None else hashlib.sha256(
        json.dumps(json_safe(document), sort_keys=True, allow_nan=False).encode("utf-8")).hexdigest()
    numbered = (store.certificates.number_for(cal.id, v_sha, simulated) if issue
                else store.certificates.issued(cal.id, v_sha, simulated))
    return Certificate(
        version=armcal_version(), calibration_id=cal.id, fit_utc=cal.created_utc, station_json=pretty,
        station_sha256=hashlib.sha256(station_json.encode("utf-8")).hexdigest(), mpe=mpe, boards=boards,
        operators=operators, sessions=tuple(sessions), capture_first_utc=times[0] if times else None,
        capture_last_utc=times[-1] if times else None, used_pose_ids=tuple(cal.pose_ids), excluded=excluded,
        verification=verification, verification_note=note, uncertainty=uncertainty, replaced=replaced,
        correlation=corr, correlation_names=tuple(n for n, i in zip(PARAM_NAMES, ident) if i),
        identified_combinations=cal.record.fit.identified_combinations,
        converged=cal.record.fit.converged, final_cost=cal.record.fit.final_cost,
        final_cost_unit=cal.record.fit.final_cost_unit,
        number=None if numbered is None else numbered.number,
        issued_utc="" if numbered is None else numbered.issued_utc, simulated=simulated, fitted_station=fitted,
        temperatures=temperatures, environment_warnings=env_warnings, checks=checks, replaced_out_of_control=replaced_out,
        plate_setups=cal.record.fit.plate_setups,
        approval=Approval.of(cal, fitted.identity.calibration_interval_days), bar_checks=bar_checks,
        figures=FitFigures(
            values=tuple(cal.values),
            holdout_txt="—" if cal.holdout_sum_rms_m is None else f"{cal.holdout_sum_rms_m * 1e3:.3f} mm",
            sum_rms_txt="—" if cal.sum_rms_estimated_m is None else f"{cal.sum_rms_estimated_m * 1e3:.3f} mm",
        ),
    )


def _checks_html(cert: Certificate, images: dict[str, bytes], uri: Any) -> str:
    """The certificate's interim checks: the plate's chart and notes, then the bar's when there are any."""
    plate = checks_html(cert.checks, _fig(CHECKS_PLOT, images, "The interim checks against their control limits.", uri)
                        if cert.checks else "", cert.replaced_out_of_control,
                        cert.replaced.label if cert.replaced else None)
    if not cert.bar_checks:
        return plate
    return plate + checks_html(cert.bar_checks, _fig(BAR_CHECKS_PLOT, images, "The bar's interim checks against "
                                                     "their control limits.", uri), title="Interim checks with the bar")


def _interim_checks(store: Store, calibration_id: int, replaced_id: int | None
                    ) -> tuple[tuple[tuple[str, Any], ...], tuple[tuple[str, Any], ...], tuple[str, ...]]:
    """The charts of a calibration's interim checks (the plate's, the bar's), and the checks out of
    control of the one it replaced."""
    from daq.nightly.check import chart_of, out_of_control_since

    out = () if replaced_id is None else tuple(out_of_control_since(store, replaced_id))
    return tuple(chart_of(store, calibration_id)), tuple(chart_of(store, calibration_id, "bar")), out


def _replaced(store: Store, cal: StoredCalibration, station: StationConfig, mpe: VerificationConfig,
              vpts: list) -> Replaced:
    """The calibration ``cal`` was to replace: the one active when it was fitted (or the nominal arm)."""
    base = cal.record.baseline
    recorded = base is not None
    prev_id = None if base is None else base.calibration_id
    prev = None
    if prev_id is not None:
        try:
            prev = store.calibrations.get(int(prev_id))
        except InputError:
            prev = None
    verification = None
    if vpts and (prev is not None or prev_id is None):
        try:
            verification = VerificationRecord.parse(verify_calibration(
                store, station, mpe, prev, poses=vpts, record=False).to_dict(include_pairs=False))
        except InputError:
            pass
    return Replaced(
        id=None if prev is None else prev.id,
        label=f"calibration {prev.id}" if prev is not None else ("nominal arm" if prev_id is None else
                                                                   f"calibration {prev_id} (no longer stored)"),
        recorded=recorded, promoted=bool(cal.promoted),
        sum_rms_on_these_poses_m=None if base is None else base.sum_rms_m,
        holdout_sum_rms_m=None if prev is None else prev.holdout_sum_rms_m,
        values=None if prev is None else tuple(prev.values), created_utc=None if prev is None else prev.created_utc,
        verification=verification)


# ------------------------------------------------------------------- plots


def plot_length_errors(v: VerificationRecord, mpe: VerificationConfig) -> Figure:
    """E against nominal length with the ±MPE_E lines (the standard's chart)."""
    fig = fixed_figure(8, 4.5, left_in=0.85, right_in=0.2, top_in=0.4, bottom_in=0.6)
    ax = fig.subplots()
    pairs = v.length.pairs or ()
    ln = np.array([p.nominal_length_mm for p in pairs])
    e = np.array([p.e_mm for p in pairs])
    limit = mpe.mpe_e_mm(ln) if ln.size else np.zeros(0)
    ok = np.abs(e) <= limit + 1e-9
    ax.scatter(ln[ok], e[ok], s=10, color="tab:blue", label="within MPE_E")
    if (~ok).any():
        ax.scatter(ln[~ok], e[~ok], s=14, color="tab:red", marker="x", label="over MPE_E")
    top = float(ln.max()) * 1.05 if ln.size else 1.0
    xs = np.linspace(0.0, top, 50)
    ax.plot(xs, mpe.mpe_e_mm(xs), "k--", lw=1,
            label=f"±MPE_E = ±({mpe.length_a_mm:g} mm + L/{mpe.length_k:g})")
    ax.plot(xs, -mpe.mpe_e_mm(xs), "k--", lw=1)
    ax.axhline(0.0, color="0.5", lw=0.6)
    ax.set_xlabel("nominal length L (mm)")
    ax.set_ylabel("length error E (mm)")
    ax.set_xlim(0.0, top)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="lower left")
    ax.set_title(f"Length test: {v.length.n_pairs} lengths between verification points")
    return fig


def plot_articulation(v: VerificationRecord, mpe: VerificationConfig) -> Figure:
    """The spread of every location against MPE_L."""
    locs = v.articulation.locations
    fig = fixed_figure(8, 4, left_in=0.85, right_in=0.2, top_in=0.4, bottom_in=1.15)
    ax = fig.subplots()
    names = [f"{s.hole}@{s.height_mm:g}" for s in locs]
    spreads = [s.spread_mm for s in locs]
    colors = ["tab:red" if s > mpe.articulation_mm + 1e-9 else "tab:blue" for s in spreads]
    ax.bar(np.arange(len(locs)), spreads, color=colors)
    ax.axhline(mpe.articulation_mm, color="k", ls="--", lw=1, label=f"MPE_L = {mpe.articulation_mm:g} mm")
    ax.set_xticks(np.arange(len(locs)), names, rotation=45, ha="right", fontsize=8)
    ax.set_xlabel("location (hole @ plate height in mm)")
    ax.set_ylabel("spread (mm)")
    ax.legend(fontsize=8, loc="upper right")
    ax.grid(True, axis="y", alpha=0.3)
    ax.set_title("Articulation test: largest distance between the points of each location")
    return fig


def plot_uncertainty_map(maps: tuple[PlateUncertainty, ...], station: StationConfig) -> Figure:
    """Predicted U (k = 2) at every hole, the worse elbow, one panel per plate height."""
    plate = station.plate
    fig = fixed_figure(3.6 * len(maps) + 1.2, 5.2, left_in=0.8, right_in=1.3, top_in=0.75, bottom_in=0.55,
                       wspace=0.12)
    axes = np.atleast_1d(fig.subplots(1, len(maps), sharey=True))
    vmax = max(float(np.nanmax(m.worst_mm)) for m in maps)
    vmin = min(float(np.nanmin(m.worst_mm)) for m in maps)
    x0, y0, pitch = plate.origin_x_m * 1e3, plate.origin_y_m * 1e3, plate.pitch_m * 1e3
    extent = (x0 - pitch / 2, x0 + pitch * (len(plate.columns) - 0.5), y0 - pitch / 2, y0 + pitch * (plate.rows - 0.5))
    im = None
    for ax, m in zip(axes, maps):
        im = ax.imshow(m.worst_mm, origin="lower", extent=extent, cmap="viridis", vmin=vmin, vmax=vmax)
        ax.set_title(f"plate at {m.height_mm:g} mm")
        ax.set_xlabel("x (mm)")
    axes[0].set_ylabel("y (mm)")
    if im is not None:
        fig.colorbar(im, cax=colorbar_axes(fig), label="expanded uncertainty U, k = 2 (mm)")
    fig.suptitle("Predicted uncertainty of a measured point (calibration's covariance, worse elbow)",
                 y=1.0 - 0.06 / 5.2, va="top")
    return fig


def plot_correlation(corr: np.ndarray, names: tuple[str, ...]) -> Figure:
    """Correlation matrix of the identified parameters."""
    fig = fixed_figure(6.5, 5.5, left_in=1.2, right_in=1.45, top_in=0.4, bottom_in=1.2)
    ax = fig.subplots()
    im = ax.imshow(corr, cmap="RdBu_r", vmin=-1.0, vmax=1.0)
    ax.set_xticks(np.arange(len(names)), names, rotation=90, fontsize=8)
    ax.set_yticks(np.arange(len(names)), names, fontsize=8)
    for i in range(len(names)):
        for j in range(len(names)):
            if np.isfinite(corr[i, j]) and abs(corr[i, j]) >= 0.5 and i != j:
                ax.text(j, i, f"{corr[i, j]:.2f}", ha="center", va="center", fontsize=6,
                        color="white" if abs(corr[i, j]) > 0.7 else "black")
    fig.colorbar(im, cax=colorbar_axes(fig), label="correlation coefficient (dimensionless)")
    ax.set_xlabel("identified parameter")
    ax.set_ylabel("identified parameter")
    ax.set_title("Correlation of the identified parameters")
    return fig


def certificate_plots(cert: Certificate, station: StationConfig, png) -> dict[str, Callable[[], bytes]]:
    """The certificate's PNG plots, each a function drawing it (``png`` renders a Figure);
    only those it has data for."""
    out: dict[str, Callable[[], bytes]] = {}
    v = cert.verification
    if v is not None:
        out["verification_length.png"] = lambda: png(plot_length_errors(v, cert.mpe))
        if v.articulation.locations:
            out["verification_articulation.png"] = lambda: png(plot_articulation(v, cert.mpe))
    maps, corr = cert.uncertainty, cert.correlation
    if maps:
        out["uncertainty_map.png"] = lambda: png(plot_uncertainty_map(maps, station))
    if corr is not None and corr.size:
        out["correlation.png"] = lambda: png(plot_correlation(corr, cert.correlation_names))
    if cert.checks:
        out[CHECKS_PLOT] = lambda: png(plot_checks(cert.checks))
    if cert.bar_checks:
        out[BAR_CHECKS_PLOT] = lambda: png(plot_checks(cert.bar_checks, "bar check value (RMS of the length errors)",
                                                       "Interim checks with the bar"))
    return out


def certificate_images(cert: Certificate, station: StationConfig, png) -> dict[str, bytes]:
    """The certificate's PNG plots (``png`` renders a Figure); only those it has data for."""
    return {name: draw() for name, draw in certificate_plots(cert, station, png).items()}


# -------------------------------------------------------------------- html


def _esc(v: Any) -> str:
    return html.escape("" if v is None else str(v))


def _session_span(s: CertificateSession) -> str:
    """A session's duration by the monotonic clock, and a note when its wall-clock end reads before its start."""
    text = "—" if s.duration_s is None else f"{s.duration_s:.0f} s"
    if s.wall_clock_stepped_back:
        text += " (wall clock stepped back during the session: its end reads before its start)"
    return text


def _mm3(v: float | None) -> str:
    return "—" if v is None else f"{v:.3f} mm"


def _where(p: PointRef) -> str:
    return describe_point(p, words=True)


def _fig(name: str, images: dict[str, bytes], caption: str, uri) -> str:
    if name not in images:
        return ""
    return (f'<figure><img src="{uri(images[name])}" alt="{_esc(name)}"><figcaption>{_esc(caption)} '
            f'(<a href="{_esc(name)}">{_esc(name)}</a>)</figcaption></figure>')


def _css_string(text: str) -> str:
    """``text`` as a CSS string literal (quotes, backslashes and ``<`` escaped: it sits in a <style>)."""
    return '"' + "".join(f"\\{ord(ch):x} " if ch in '"\\<>' else ch for ch in text) + '"'


def _certificate_css(cert: Certificate) -> str:
    """Print rules of a certificate: the number, the lab, the page numbers and (when simulated)
    the SIMULATED mark in the margins of every page."""
    lab = cert.fitted_station.identity.lab or ""
    sim = _css_string("SIMULATED: not a calibration of a real arm") if cert.simulated else '""'
    return f"""
@page {{
  @top-left {{ content: {_css_string(cert.heading)}; font: 8pt sans-serif; color: #333; }}
  @top-right {{ content: {sim}; font: bold 9pt sans-serif; color: #b00; }}
  @bottom-left {{ content: {_css_string(lab)}; font: 8pt sans-serif; color: #333; }}
  @bottom-right {{ content: "page " counter(page) " of " counter(pages); font: 8pt sans-serif; color: #333; }}
}}
.simulated {{ color: #b00; font-weight: bold; font-size: 1.2em; border: 3px solid #b00; padding: 0.4em 0.8em; }}
.warning {{ color: #b00; font-weight: bold; }}
.approval.not-released, .approval.revoked {{ color: #b00; font-weight: bold; }}
"""


def _or(v: Any, missing: str = "not stated") -> str:
    return _esc(missing if v is None or v == "" else v)


def _um(v_m: float) -> str:
    return f"{v_m * 1e6:g} µm"


def _number_html(cert: Certificate) -> str:
    if cert.number is None:
        return ("<span class=warning>DRAFT: no certificate issued yet</span>: a certificate number exists only "
                "for a calibration a person released; it is issued when the report is written after the release")
    return f"{cert.number_text} (issued {_esc(cert.issued_utc)} UTC)"


def _identity_html(cert: Certificate) -> str:
    st = cert.fitted_station
    ident, plate, blocks = st.identity, st.plate, st.gauge_blocks
    boards = ", ".join(f"serial {_esc(s or 'not recorded')}, firmware {_esc(f or 'not recorded')}"
                       for s, f in cert.boards) or "not recorded (poses imported from files)"
    return f"""
<table class=facts id=identity>
<tr><td>certificate number</td><td>{_number_html(cert)}</td></tr>
<tr><td>laboratory</td><td>{_or(ident.lab)}</td></tr>
<tr><td>instrument</td><td>articulated-arm CMM, model {_or(ident.arm_model)}, serial {_or(ident.arm_serial)}</td></tr>
<tr><td>encoder board</td><td>{boards}</td></tr>
<tr><td>calibration</td><td>{cert.calibration_id}, fitted {_esc(cert.fit_utc)} (UTC)</td></tr>
<tr><td>reference plate</td><td>{_or(plate.id)}, certificate {_or(plate.certificate)}; hole positions
 ±{_um(plate.hole_tolerance_m)} (taken as uniform)</td></tr>
{_setups_html(cert)}<tr><td>gauge blocks</td><td>{_or(blocks.id)}, certificate {_or(blocks.certificate)}; lengths
 ±{_um(blocks.tolerance_m)} (taken as uniform)</td></tr>
<tr><td>software</td><td>armcal {_esc(cert.version)}</td></tr>
</table>"""


def _setups_html(cert: Certificate) -> str:
    """The identity table's row of the plate's setups whose placement the fit carried (none: no row)."""
    if not cert.plate_setups:
        return ""
    items = "; ".join(
        f"setup {p.setup} ({p.n_poses} poses) against setup {p.reference}: x {_pm(p.x_mm, p.x_mm_std)} mm, "
        f"y {_pm(p.y_mm, p.y_mm_std)} mm, height {_pm(p.z_mm, p.z_mm_std)} mm, turned "
        f"{_pm(p.rotation_deg, p.rotation_deg_std, 3)}° about its normal" for p in cert.plate_setups)
    return (f"<tr><td>plate setups</td><td id=plate-setups>re-clamped between sessions; each placement fitted beside "
            f"the arm (1 σ), never used to measure: {_esc(items)}</td></tr>\n")


def _pm(value: float | None, std: float | None, digits: int = 2) -> str:
    if value is None:
        return "not recorded"
    return f"{value:+.{digits}f}" + ("" if std is None else f" ± {std:.{digits}f}")


def _environment_html(cert: Certificate) -> str:
    lo, hi = cert.fitted_station.environment.allowed_temperature_c
    rows = []
    for t in cert.temperatures:
        temp = "not recorded" if t.temperature_c is None else f"{t.temperature_c:g} °C"
        check = f"<span class=warning>{_esc(t.warning)}</span>" if t.warning else "within range"
        rows.append(f"<tr><td>{t.session}</td><td>{_esc(', '.join(t.purposes))}</td><td>{temp}</td>"
                    f"<td>{check}</td></tr>")
    warn = "".join(f"<p class=warning>Warning: {_esc(w)}.</p>" for w in cert.environment_warnings)
    return f"""<section class=keep>
<h2>Environment</h2>
<p>Temperature at capture, as entered for each session; allowed range of the station {lo:g} °C to {hi:g} °C.
No temperature compensation is applied.</p>
<table id=environment><tr><th>session</th><th>poses</th><th>temperature</th><th>check</th></tr>{"".join(rows)}</table>
{warn}</section>"""


def _mpe_html(cert: Certificate) -> str:
    mpe = cert.mpe
    return f"""<section class=keep>
<h2>Maximum permissible errors</h2>
<table class=facts id=mpe>
<tr><td>length error</td><td>MPE_E = {mpe.length_a_mm:g} mm + L/{mpe.length_k:g} (L the nominal length in mm)</td></tr>
<tr><td>articulated location error</td><td>MPE_L = {mpe.articulation_mm:g} mm</td></tr>
<tr><td>source</td><td>{_esc(mpe.mpe_source_words())}</td></tr>
</table></section>"""


def _results_html(cert: Certificate, images: dict[str, bytes], uri) -> str:
    v = cert.verification
    if v is None:
        return f"<h2>Results</h2><p>Verification not done: {_esc(cert.verification_note)}.</p>"
    wp, wl = v.length.worst, v.articulation.worst
    wl_txt = ("no location has two points" if wl is None else
              f"{_esc(wl.hole)} at {wl.height_mm:g} mm: {wl.spread_mm:.3f} mm over {wl.n_points} "
              f"points (elbows {_esc(', '.join(e or '?' for e in wl.elbows))}; MPE_L {wl.mpe_mm:g} mm)")
    wp_txt = ("no pair of locations" if wp is None else
              f"{_esc(_where(wp.a))} — {_esc(_where(wp.b))}: nominal {wp.nominal_length_mm:.3f} mm,\n"
              f" measured {wp.measured_length_mm:.3f} mm, E {wp.e_mm:+.3f} mm (MPE_E {wp.mpe_mm:.3f} mm)")
    return f"""
<h2>Results: verification on the plate (ISO 10360-12 style)</h2>
<table class=facts id=results>
<tr><td>result</td><td>{'PASSED' if v.passed else 'FAILED: ' + _esc('; '.join(v.failures))}</td></tr>
<tr><td>verification points</td><td>{v.n_points}</td></tr>
<tr><td>length test</td><td>{v.length.n_pairs} lengths; E max {_mm3(v.length.e_max_mm)},
 E RMS {_mm3(v.length.e_rms_mm)}</td></tr>
<tr><td>worst pair</td><td>{wp_txt}</td></tr>
<tr><td>articulation test</td><td>{v.articulation.n_locations} locations; L max {_mm3(v.articulation.l_max_mm)}</td></tr>
<tr><td>worst location</td><td>{wl_txt}</td></tr>
</table>
{_fig("verification_length.png", images, "Length error E against nominal length, with the ±MPE_E lines.", uri)}
{_fig("verification_articulation.png", images, "Spread of each location's points (both elbows, repeats), against MPE_L.", uri)}
"""


def _test_uncertainty_html(cert: Certificate) -> str:
    v = cert.verification
    if v is None or v.test_uncertainty is None:
        return "<h2>Test uncertainty</h2><p>Not available: no verification.</p>"
    tu = v.test_uncertainty
    st = cert.fitted_station
    u_p = tu.u_probe_mm
    probe = ("not known: no location has two points" if u_p is None else
             f"{u_p:.4f} mm (pooled scatter of the articulation test, {tu.probe_dof} degrees of freedom)")
    ul = "—" if tu.U_l_mm is None else f"{tu.U_l_mm:.3f} mm"
    model = ""
    if v.length.u_e_max_mm is not None:
        ule = v.articulation.u_l_max_mm
        model = (f"<p>The calibration's own share, from its parameter covariance, is given with the model below: "
                 f"σ (k = 1) of the worst E {v.length.u_e_max_mm:.3f} mm"
                 + ("" if ule is None else f", of the worst spread {ule:.3f} mm") + ".</p>")
    return f"""<section class=keep>
<h2>Test uncertainty</h2>
<p>Expanded uncertainty U (k = {tu.k:g}) of the test, from the reference plate, the gauge blocks and the probing
repeatability; each figure is the standard uncertainty σ (k = 1) of one probed point. The probing repeatability is
the scatter of the articulation test, which holds what the model gets wrong between elbows as well as the seating
of the tip: an upper bound.</p>
<table id=test-uncertainty><tr><th>contribution</th><th>σ (k = 1), one point</th><th>in U_E</th><th>in U_L</th></tr>
<tr><td>plate hole position (±{_um(st.plate.hole_tolerance_m)}, uniform)</td><td>{tu.u_hole_mm:.4f} mm</td>
<td>both points</td><td>cancels (one hole)</td></tr>
<tr><td>gauge blocks (±{_um(st.gauge_blocks.tolerance_m)}, uniform)</td><td>{tu.u_gauge_mm:.4f} mm</td>
<td>both points</td><td>cancels (one height)</td></tr>
<tr><td>probing repeatability</td><td>{_esc(probe)}</td><td>both points</td><td>both points</td></tr>
<tr><th>expanded uncertainty U (k = {tu.k:g})</th><th></th><th>U_E = {tu.U_e_mm:.3f} mm</th><th>U_L = {ul}</th></tr>
</table>
{model}</section>"""


def _decision_html(cert: Certificate) -> str:
    v = cert.verification
    if v is None:
        return ""
    if cert.mpe.guard_band:
        gl = v.guard_band_of_l_mm
        text = (f"ISO 14253-1 conformance zone: the test uncertainty U is taken into account. A length passes when "
                f"|E| ≤ MPE_E(L) − U_E ({v.guard_band_mm:.3f} mm) and the articulation test when "
                f"L ≤ MPE_L − U_L ({gl:.3f} mm).")
    else:
        text = ("ISO 14253-1 simple acceptance: the test uncertainty U is not taken into account. A length passes "
                "when |E| ≤ MPE_E(L) and the articulation test when L ≤ MPE_L; U is stated above so a reader can "
                "judge how close a result is to its limit.")
    return f"<section class=keep><h2>Decision rule</h2><p id=decision-rule>{_esc(text)}</p></section>"


def _deviations_html(cert: Certificate) -> str:
    st = cert.fitted_station
    v = cert.verification
    pairs = () if v is None else v.length.pairs or ()
    longest = max((p.nominal_length_mm for p in pairs), default=None)
    locs = () if v is None else v.articulation.locations
    most = max((loc.n_points for loc in locs), default=0)
    heights = ", ".join(f"{h:g}" for h in st.plate.heights_mm)
    items = [
        "Test lengths are hole-to-hole distances of the reference plate (known to its hole tolerance), not "
        "calibrated test lengths such as a ball bar"
        + ("" if longest is None else f"; the longest is {longest:.1f} mm, not the arm's full reach") + ".",
        f"Orientations are those the plate offers: any horizontal direction, rising by the plate heights "
        f"({heights} mm) only.",
        "Lengths are point-to-point between seated tip positions: no surface is probed, so the probing errors "
        "P_Size and P_Form are not tested.",
        "A point takes part in many lengths, so the lengths are not independent measurements.",
        "The articulated location test uses the one articulation choice of a three-joint arm (elbow up or down, "
        f"and repeats; at most {most} points a location), not five or more articulations; L is the largest "
        "distance between two points of a location.",
        "The temperature is recorded as entered, not measured by the software, and not compensated.",
    ]
    return ("<section class=keep><h2>Deviations from ISO 10360-12</h2><ul id=deviations>"
            + "".join(f"<li>{_esc(i)}</li>" for i in items) + "</ul></section>")


def _approval_html(cert: Certificate) -> str:
    a = cert.approval
    if a is None:
        return ""
    if a.state == "released":
        state = f"released by {_esc(a.released_by)} on {_esc(a.released_utc)} (UTC)"
    elif a.state == "revoked":
        state = (f"REVOKED by {_esc(a.revoked_by)} on {_esc(a.revoked_utc)} (UTC)"
                 + (f"; it had been released by {_esc(a.released_by)} on {_esc(a.released_utc)}" if a.released_by
                    else ""))
    elif a.state == "automatic":
        state = (f"NOT RELEASED by a person: made active by the promotion rules on {_esc(a.activated_utc)} (UTC) "
                 f"({_esc(a.promoted_reason or '')})")
    else:
        state = "NOT RELEASED: no person has released this calibration; it is not in service"
    due = (f"{a.next_due} ({a.interval_days} days after it was put in service)" if a.next_due else
           "none: not in service")
    cls = "approval " + a.state.replace(" ", "-")
    return f"""<section class=keep>
<h2>Approval</h2>
<table class=facts id=approval>
<tr><td>state</td><td class="{cls}">{state}</td></tr>
<tr><td>next calibration due</td><td>{_esc(due)}</td></tr>
</table></section>"""


def render_certificate(cert: Certificate, images: dict[str, bytes], uri) -> dict[str, str]:
    """The certificate's HTML sections by name (see the module docstring for their order on the
    page): ``css``, ``banner``, ``summary``, ``model_heading``, ``uncertainty``, ``fit``,
    ``comparison``, ``traceability`` (``uri`` turns PNG bytes into an img src)."""
    v = cert.verification
    sections = {"css": _certificate_css(cert)}
    sections["banner"] = ("<p class=simulated id=simulated>SIMULATED: these data come from a simulated board or the "
                          "demo; this is not a calibration of a real arm.</p>" if cert.simulated else "")
    sections["summary"] = "".join((
        _verdict_html(cert), _identity_html(cert), _environment_html(cert), _mpe_html(cert),
        _results_html(cert, images, uri), _test_uncertainty_html(cert), _decision_html(cert), conformity_html(v),
        _checks_html(cert, images, uri),
        _deviations_html(cert), _approval_html(cert),
    ))
    sections["model_heading"] = ("<h2>Calibration model and fit details</h2><p>How the calibration was made: the "
                                 "fit's figures, the predicted uncertainty of a measured point, the errors on the "
                                 "calibration poses, the parameters, and the records behind them.</p>")
    sections["traceability"] = _traceability_html(cert)
    sections["uncertainty"] = _plate_uncertainty_html(cert, images, uri)
    sections["comparison"] = _comparison_html(cert)
    sections["fit"] = _fit_html(cert, images, uri)
    return sections


def _verdict_html(cert: Certificate) -> str:
    """The verdict, first: passed or failed, the largest E and L against their MPEs, the decision."""
    v, mpe = cert.verification, cert.mpe
    if v is None:
        return f"<p class=verdict>Verification: not done — {_esc(cert.verification_note)}.</p>"
    word = "PASSED" if v.passed else "FAILED"
    why = "" if v.passed else " (" + _esc("; ".join(v.failures)) + ")"
    return (f"<p class='verdict {'pass' if v.passed else 'fail'}'>Verification {word}{why}: "
            f"the largest length error is {_mm3(v.length.e_max_mm)} over {v.length.n_pairs} "
            f"lengths (MPE_E = {mpe.length_a_mm:g} mm + L/{mpe.length_k:g}) and the largest articulation "
            f"spread is {_mm3(v.articulation.l_max_mm)} over {v.articulation.n_locations} "
            f"locations (MPE_L = {mpe.articulation_mm:g} mm), on {v.n_points} verification points. "
            f"{_esc(decision_sentence(v))}</p>")


def _traceability_html(cert: Certificate) -> str:
    """Software, calibration, station configuration, boards, operators, sessions, excluded poses."""
    srows = "".join(
        f"<tr><td>{s.id}</td><td>{_esc(s.source)}</td><td>{_esc(s.operator or '—')}</td>"
        f"<td>{_esc(s.started_utc)}</td><td>{_esc(s.ended_utc or '—')}</td><td>{_session_span(s)}</td>"
        f"<td>{_esc(s.board_serial or '—')}</td><td>{_esc(s.firmware or '—')}</td>"
        f"<td>{_esc(s.source_file or '')}</td><td>{s.n_poses}</td><td>{s.n_verification}</td></tr>"
        for s in cert.sessions
    )
    exrows = "".join(
        f"<tr><td>{e.id}</td><td>{_esc(e.hole or '')}</td>"
        f"<td>{_height(e.height_mm)}</td><td>{_esc(e.elbow or '')}</td>"
        f"<td>{_esc(e.reason)}</td></tr>"
        for e in cert.excluded[:EXCLUDED_ROWS]
    )
    if len(cert.excluded) > EXCLUDED_ROWS:
        exrows += (f"<tr><td colspan=5>… and {len(cert.excluded) - EXCLUDED_ROWS:,} more excluded poses "
                   f"(the first {EXCLUDED_ROWS} are listed)</td></tr>")
    ids = cert.used_pose_ids
    boards = ", ".join(f"serial {_esc(s or 'not recorded')}, firmware {_esc(f or 'not recorded')}"
                       for s, f in cert.boards) or "not recorded (poses imported from files)"
    return f"""
<h2>Traceability</h2>
<table class=facts>
<tr><td>software</td><td>armcal {_esc(cert.version)}</td></tr>
<tr><td>calibration</td><td>{cert.calibration_id}, fitted {_esc(cert.fit_utc)} (UTC)</td></tr>
<tr><td>station configuration</td><td>SHA-256 <code>{cert.station_sha256}</code> (below)</td></tr>
<tr><td>board</td><td>{boards}</td></tr>
<tr><td>operators</td><td>{_esc(', '.join(cert.operators) or 'not recorded')}</td></tr>
<tr><td>poses captured</td><td>{_esc(cert.capture_first_utc or '—')} to {_esc(cert.capture_last_utc or '—')} (UTC)</td></tr>
<tr><td>poses used</td><td>{len(ids)} (ids {_esc(_id_ranges(ids))})</td></tr>
<tr><td>poses excluded</td><td>{len(cert.excluded)}</td></tr>
</table>
<h3>Sessions</h3>
<table class=sessions><tr><th>session</th><th>source</th><th>operator</th><th>started (UTC)</th><th>ended (UTC)</th>
<th>duration</th><th>board serial</th><th>firmware</th><th>file</th><th>poses used</th><th>verification poses</th></tr>{srows}</table>
{"<h3>Excluded poses</h3><table><tr><th>pose</th><th>hole</th><th>height (mm)</th><th>elbow</th><th>reason</th></tr>"
 + exrows + "</table>" if exrows else "<p>No pose was excluded.</p>"}
<h3>Station configuration (JSON, SHA-256 {cert.station_sha256[:16]}…)</h3>
<pre class=station>{_esc(cert.station_json)}</pre>
"""


def _plate_uncertainty_html(cert: Certificate, images: dict[str, bytes], uri) -> str:
    """The predicted U (k = 2) of a measured point over the plate, per height, with its map."""
    if not cert.uncertainty:
        return ("<h2>Predicted uncertainty over the plate</h2><p>Not available: the calibration "
                "stores no covariance.</p>")
    worst = max(float(np.nanmax(m.worst_mm)) for m in cert.uncertainty)
    best = min(float(np.nanmin(m.worst_mm)) for m in cert.uncertainty)
    rows = "".join(
        f"<tr><td>{m.height_mm:g} mm</td><td>{float(np.nanmin(m.worst_mm)):.3f} mm</td>"
        f"<td>{float(np.nanmedian(m.worst_mm)):.3f} mm</td><td>{float(np.nanmax(m.worst_mm)):.3f} mm</td></tr>"
        for m in cert.uncertainty
    )
    return f"""
<h2>Predicted uncertainty over the plate</h2>
<p>Expanded uncertainty U (k = 2) of a point measured with this calibration, from the parameter covariance
carried to the tip at every hole and height (inverse kinematics of the calibrated arm, the worse of the two
elbows): {best:.3f} mm to {worst:.3f} mm. The calibration's share only: the encoders' ±half-count
quantisation comes on top.</p>
<table><tr><th>plate height</th><th>smallest U (k = 2)</th><th>median U (k = 2)</th><th>largest U (k = 2)</th></tr>{rows}</table>
{_fig("uncertainty_map.png", images, "Expanded uncertainty U (k = 2) at every hole, per plate height.", uri)}
"""


def _fit_html(cert: Certificate, images: dict[str, bytes], uri) -> str:
    """The fit in words: converged or not, its final cost, the identified combinations, the correlations."""
    conv = cert.converged
    conv_txt = ("The fit converged" if conv else "The fit did NOT converge" if conv is False else
                "Convergence was not recorded")
    cost_txt = ("" if cert.final_cost is None else
                f"; its final cost is {cost_in_words(cert.final_cost, cert.final_cost_unit, len(cert.used_pose_ids))}")
    combos = "".join(f"<li><code>{_esc(c)}</code></li>" for c in cert.identified_combinations)
    return (f"<p class=fit>{conv_txt}{cost_txt}.</p>"
            + (f"<p>Identified combinations (a held parameter's effect lumped into a fitted one):</p>"
               f"<ul>{combos}</ul>" if combos else "<p>Every fitted parameter is identified on its own.</p>")
            + _fig("correlation.png", images, "Correlation matrix of the identified parameters.", uri))


def _comparison_html(cert: Certificate) -> str:
    r = cert.replaced
    if r is None:
        return ""
    what = "it replaced" if r.promoted else "it was judged against (it was not promoted)"
    head = f"<h2>Comparison with the calibration {what} ({_esc(r.label)})</h2>"
    if not r.recorded:
        return head + "<p>Not recorded: this calibration was stored before the replaced one was kept with it.</p>"
    lines = ["<table><tr><th></th><th>this calibration</th><th>" + _esc(r.label) + "</th></tr>"]
    ho = r.holdout_sum_rms_m
    this_v = cert.verification
    lines.append(f"<tr><td>held-out ΣRMS (own poses)</td><td>{cert.figures.holdout_txt}</td>"
                 f"<td>{'—' if ho is None else f'{ho * 1e3:.3f} mm'}</td></tr>")
    base = r.sum_rms_on_these_poses_m
    lines.append(f"<tr><td>ΣRMS on this calibration's poses</td><td>{cert.figures.sum_rms_txt}</td>"
                 f"<td>{'—' if base is None else f'{base * 1e3:.3f} mm'}</td></tr>")
    rv = r.verification
    for label, figure in (("E max", lambda r: r.length.e_max_mm), ("L max", lambda r: r.articulation.l_max_mm)):
        a = None if this_v is None else figure(this_v)
        b = None if rv is None else figure(rv)
        lines.append(f"<tr><td>{label} (verification points)</td><td>{_mm3(a)}</td><td>{_mm3(b)}</td></tr>")
    pa = "—" if this_v is None else ("passed" if this_v.passed else "failed")
    pb = "—" if rv is None else ("passed" if rv.passed else "failed")
    lines.append(f"<tr><td>verification</td><td>{pa}</td><td>{pb}</td></tr></table>")
    if r.values is not None:
        lines.append("<table><tr><th>parameter</th><th>this calibration</th><th>" + _esc(r.label)
                     + "</th><th>difference</th></tr>")
        for i, name in enumerate(PARAM_NAMES):
            unit = PARAM_UNITS[i]
            a, b = cert.figures.values[i], r.values[i]
            f = (lambda x: f"{x:.4f} °") if unit == "deg" else (lambda x: f"{x * 1e3:.4f} mm")
            lines.append(f"<tr><td>{name}</td><td>{f(a)}</td><td>{f(b)}</td><td>{f(a - b)}</td></tr>")
        lines.append("</table>")
    else:
        lines.append("<p>The nominal arm's parameters are those of the parameter table.</p>")
    return head + "".join(lines)


def _height(h: float | None) -> str:
    return "" if h is None else f"{h:g}"


def _id_ranges(ids: tuple[int, ...], most: int = 40) -> str:
    """``1-24, 30, 32-35`` (past ``most`` ranges, the first ones and how many more)."""
    s = sorted(ids)
    if not s:
        return "none"
    out, start, prev = [], s[0], s[0]
    for i in s[1:] + [None]:
        if i is not None and i == prev + 1:
            prev = i
            continue
        out.append(f"{start}" if start == prev else f"{start}-{prev}")
        if i is not None:
            start = prev = i
    if len(out) > most:
        return ", ".join(out[:most]) + f", … ({len(out) - most:,} more ranges)"
    return ", ".join(out)
