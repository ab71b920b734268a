"""The calibration report a person looks at: one HTML page and its PNG plots.

:func:`report_data` gathers what a page needs from a stored calibration and
the poses it used (the per-pose errors are recomputed from the stored
parameters and the poses' counts, so any stored calibration can be shown);
:func:`write_report` renders it into a directory::

    DIR/index.html            self-contained (the plots are also embedded)
    DIR/errors_per_axis.png   per-pose error per axis, nominal vs estimated
    DIR/convergence.png       best cost per iteration (and other runs)
    DIR/plate_map.png         captured holes and their residuals, per height

With a :class:`daq.nightly.certificate.Certificate` the page is a calibration
certificate: traceability, the verification (and its plots
``verification_length.png``, ``verification_articulation.png``), the
predicted uncertainty over the plate (``uncertainty_map.png``), the
comparison with the calibration it replaced and the correlation matrix
(``correlation.png``); it prints cleanly (print CSS) for an auditor.

Plots use matplotlib's Agg canvas directly (no global backend, no display),
each with a fixed layout (:mod:`daq.nightly.figures`).
"""

from __future__ import annotations

import base64
import html
import itertools
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from calibrate.arm import ArmModel
from calibrate.errors import InputError
from calibrate.gof import location_groups
from calibrate.metrics import rms_per_axis_m as rms_m  # Eq. 5 per axis
from calibrate.params import PARAM_NAMES, PARAM_UNITS, nominal_vector
from calibrate.progress import ProgressCallback, report_step
from calibrate.repeats import distinct_readings
from calibrate.report import cost_in_words, cost_unit_label
from calibrate.station import StationConfig, all_holes
from daq.nightly.certificate import CERTIFICATE_PLOTS
from daq.nightly.figures import colorbar_axes, fixed_figure
from daq.nightly.figures import png as _png
from daq.store.files import Output, check_writable, write_atomic
from daq.store.storage import PoseColumns

PLOT_FILES = ("errors_per_axis.png", "convergence.png", "plate_map.png")
POSES_CSV = "poses.csv"
REPORT_FILES = ("index.html", *PLOT_FILES, POSES_CSV)
CERTIFICATE_FILES = CERTIFICATE_PLOTS  # with a certificate, also these (each only when it has data)
REPORT_PAGE = Output("a report page", rb'<!DOCTYPE html>\s*<html lang="en"><head><meta charset="utf-8"><title>')
REPORT_PLOT = Output("a report plot", rb"\x89PNG\r\n\x1a\n.{0,64}tEXtSoftware\x00Matplotlib")
REPORT_POSES = Output("a report's table of poses", rb"pose_id,hole,height_mm,")


def report_output(name: str) -> Output:
    """What the report writes under ``name``: the only file there it replaces is its own earlier one."""
    return REPORT_PAGE if name == "index.html" else REPORT_POSES if name == POSES_CSV else REPORT_PLOT
AXES = ("x", "y", "z")


SummaryValue = float | int | bool | str | None
"""A summary fact's value on the report page: a figure, a yes or no, words, or not known."""


@dataclass(frozen=True)
class ReportLimits:
    """Where a report stops showing every pose (it always writes every pose to ``poses.csv``).

    ``table_rows``: above it the page's pose table lists the worst poses only
    (``worst_rows`` of them) beside figures of all; ``plot_poses``: above it
    the error plot draws the poses' median and 5–95 % band per bin of
    consecutive poses and the plate map the mean residual per location.
    """

    table_rows: int = 500
    worst_rows: int = 50
    plot_poses: int = 5_000
    plot_bins: int = 400


DEFAULT_LIMITS = ReportLimits()


@dataclass(frozen=True)
class ReportData:
    """Everything a report page shows, in SI units (m, deg)."""

    title: str
    method: str
    param_set: str
    nominal: np.ndarray  # (15,)
    estimated: np.ndarray  # (15,)
    std: np.ndarray  # (15,), nan where unknown
    identified: np.ndarray  # (15,) bool
    free: np.ndarray  # (15,) bool
    pose_ids: tuple[int | None, ...]
    holes: tuple[str | None, ...]
    heights_mm: tuple[float | None, ...]
    elbows: tuple[str | None, ...]
    targets_m: np.ndarray  # (N, 3)
    errors_nominal_m: np.ndarray  # (N, 3) predicted - target
    errors_estimated_m: np.ndarray  # (N, 3)
    history: tuple[float, ...] = ()
    other_histories: dict[str, tuple[float, ...]] = field(default_factory=dict)
    holdout_sum_rms_m: float | None = None
    summary: dict[str, SummaryValue] = field(default_factory=dict)
    status: str = ""
    certificate: Any = None  # daq.nightly.certificate.Certificate, or None for the plain report
    n_distinct: int | None = None  # poses with a reading of their own (identical repeats counted once)
    n_locations: int | None = None  # distinct locations (target and elbow), as the fit counts them
    location_of: np.ndarray | None = None  # (N,) each pose's location, numbered in order of first appearance


def report_data(
    calibration: Any,
    poses: Sequence[Any] | PoseColumns,
    station: StationConfig,
    other_histories: Mapping[str, Sequence[float]] | None = None,
    certificate: Any = None,
    locations: tuple[np.ndarray, int] | None = None,
) -> ReportData:
    """Gather a report from a stored calibration and the poses it used.

    Parameters
    ----------
    calibration : daq.store.storage.StoredCalibration
        Reads ``values``, ``report`` (``CalibrationReport.to_dict()``), ``method``,
        ``param_set``, ``id``, ``created_utc``, ``active``, ``reason``.
    poses : sequence of daq.store.storage.StoredPose, or PoseColumns
        The poses to show (normally those of ``calibration.pose_ids``; as
        columns for a large calibration, :meth:`PosesTable.columns <daq.store.tables.poses.PosesTable.columns>`).
    station : StationConfig
        Nominal arm and encoder mounting.
    other_histories : mapping of label to best-cost history, optional
        Other runs to draw in the convergence plot.
    certificate : daq.nightly.certificate.Certificate, optional
        Makes the page a calibration certificate.
    locations : (groups (N,), number of locations), optional
        :func:`calibrate.gof.location_groups` of the poses, when already known.
    """
    nominal = np.asarray(calibration.record.fit.nominal or nominal_vector(station), dtype=float)
    estimated = np.asarray(calibration.values, dtype=float)
    std = np.asarray(calibration.record.fit.std, dtype=float)
    ident = calibration.record.fit.identified or (False,) * len(PARAM_NAMES)
    free_arr = calibration.record.fit.free or ident
    if not isinstance(poses, PoseColumns):
        poses = PoseColumns.of(poses)
    counts = np.asarray(poses.counts, dtype=float).reshape(-1, 3)
    targets = np.asarray(poses.targets_m, dtype=float).reshape(-1, 3)
    if len(poses):
        pred_nom = ArmModel.of(nominal, station).tip_m(counts)
        pred_est = ArmModel.of(estimated, station).tip_m(counts)
    else:
        pred_nom = pred_est = np.zeros((0, 3))
    location_of, n_locations = locations or location_groups(targets, poses.elbows)
    history = calibration.record.finite_history
    status = "active" if calibration.active else "not active"
    if calibration.reason:
        status += f" — {calibration.reason}"
    return ReportData(
        title=f"Calibration {calibration.id} ({calibration.method}, {calibration.param_set}), "
        f"{calibration.created_utc}",
        method=calibration.method,
        param_set=calibration.param_set,
        nominal=np.asarray(nominal, dtype=float),
        estimated=estimated,
        std=std,
        identified=np.asarray(ident, dtype=bool),
        free=np.asarray(free_arr, dtype=bool),
        pose_ids=tuple(int(i) for i in poses.ids),
        holes=tuple(poses.holes),
        heights_mm=tuple(poses.heights_mm),
        elbows=tuple(poses.elbows),
        targets_m=targets,
        errors_nominal_m=pred_nom - targets,
        errors_estimated_m=pred_est - targets,
        history=history,
        other_histories={k: tuple(float(c) for c in v) for k, v in (other_histories or {}).items()},
        holdout_sum_rms_m=calibration.holdout_sum_rms_m,
        summary=_summary(calibration),
        status=status,
        certificate=certificate,
        n_distinct=distinct_readings(counts, targets)[0],
        n_locations=n_locations,
        location_of=location_of,
    )


def _finite(v: Any) -> Any:
    return None if v is None or (isinstance(v, float) and not np.isfinite(v)) else v


def _cost_unit(data: ReportData) -> str:
    """The fit's cost unit (``mm^2`` or ``chi^2``; a stored record always has one, ``mm^2`` by default)."""
    return str(data.summary.get("final_cost_unit", "mm^2"))


def _summary(calibration: Any) -> dict[str, SummaryValue]:
    """The summary facts of a stored calibration (None where its record does not hold one)."""
    fit = calibration.record.fit.report()
    keys = ("iterations", "evaluations", "elapsed_s", "final_cost", "condition_number", "converged",
            "optimality_gap")
    volume = (fit.volume_uncertainty_mm if fit is not None else None) or {}
    return {
        **{k: None if fit is None else _finite(getattr(fit, k)) for k in keys},
        "final_cost_unit": calibration.record.fit.final_cost_unit,
        "working-volume tip uncertainty σ (k = 1) max (mm)": calibration.record.fit.volume_max_mm,
        "working-volume tip uncertainty σ (k = 1) mean (mm)": volume.get("mean"),
        "coverage advice": (fit.coverage_advice if fit is not None else "") or None,
        "implausible estimates": (", ".join(fit.implausible) if fit is not None else "") or None,
    }


# ------------------------------------------------------------------- plots


def _binned(errors_mm: np.ndarray, bins: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(centre pose number, median, 5th and 95th percentile) per bin of consecutive poses."""
    edges = np.linspace(0, len(errors_mm), bins + 1).round().astype(int)
    spans = [(a, b) for a, b in itertools.pairwise(edges) if b > a]
    parts = [errors_mm[a:b] for a, b in spans]
    centre = np.array([(a + b + 1) / 2.0 for a, b in spans])
    q = np.array([np.percentile(part, (50, 5, 95)) for part in parts])
    return centre, q[:, 0], q[:, 1], q[:, 2]


def plot_errors_per_axis(data: ReportData, limits: ReportLimits = DEFAULT_LIMITS) -> bytes:
    """Per-pose position error (mm) per axis, nominal vs estimated (paper Figs. 4-5, 12-15).

    Above ``limits.plot_poses`` poses: per bin of consecutive poses, the
    median and the 5–95 % band (every pose is in ``poses.csv``).
    """
    n = data.errors_nominal_m.shape[0]
    binned = n > limits.plot_poses
    fig = fixed_figure(9, 7, left_in=0.8, right_in=0.2, top_in=1.0, bottom_in=0.55, hspace=0.12)
    axes = fig.subplots(3, 1, sharex=True)
    idx = np.arange(1, n + 1)
    for k, ax in enumerate(axes):
        if binned:
            for errs, color, label in ((data.errors_nominal_m, "0.55", "nominal"),
                                       (data.errors_estimated_m, "tab:blue", f"estimated ({data.method})")):
                centre, med, lo, hi = _binned(errs[:, k] * 1e3, limits.plot_bins)
                ax.fill_between(centre, lo, hi, color=color, alpha=0.3, lw=0)
                ax.plot(centre, med, "-", color=color, lw=1, label=f"{label}: median, 5–95 %")
        else:
            ax.plot(idx, data.errors_nominal_m[:, k] * 1e3, "o-", color="0.55", ms=4, lw=1, label="nominal")
            ax.plot(idx, data.errors_estimated_m[:, k] * 1e3, "s-", color="tab:blue", ms=4, lw=1,
                    label=f"estimated ({data.method})")
        ax.axhline(0.0, color="k", lw=0.6)
        ax.set_ylabel(f"{AXES[k]} error (mm)")
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel("pose")
    title = "Position error per pose: predicted − plate hole"
    if binned:
        bins = min(limits.plot_bins, n)
        title += f"\naggregated: {n:,} poses in {bins} bins of about {n / bins:,.0f} consecutive poses"
    fig.suptitle(title, y=1.0 - 0.08 / 7, va="top", fontsize=11)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower right", bbox_to_anchor=(1.0 - 0.2 / 9, 1.0 - 0.98 / 7), ncol=2,
               fontsize=8, frameon=False)  # between the title and the data
    return _png(fig)


def plot_convergence(data: ReportData) -> bytes:
    """Best cost per iteration of this run, with other runs for comparison (Figs. 8, 11)."""
    n_runs = sum(1 for h in data.other_histories.values() if len(h)) + bool(data.history)
    legend_in = 0.2 * ((n_runs + 1) // 2)  # two columns under the axes, off the curves
    fig = fixed_figure(8, 4.5 + legend_in, left_in=0.9, right_in=0.2, top_in=0.4, bottom_in=0.6 + legend_in)
    ax = fig.subplots()
    drawn = False
    for label, hist in data.other_histories.items():
        if len(hist):
            ax.plot(np.arange(1, len(hist) + 1), hist, lw=1, alpha=0.7, label=label)
            drawn = True
    if data.history:
        ax.plot(np.arange(1, len(data.history) + 1), data.history, "-", color="k", lw=2,
                marker="o" if len(data.history) < 30 else None, ms=3, label=f"this run ({data.method})")
        drawn = True
    if drawn:
        runs = [h for h in (data.history, *data.other_histories.values()) if len(h)]
        positive = [c for h in runs for c in h if c > 0]
        if positive and max(positive) / min(positive) > 20:
            ax.set_yscale("log")
        if max(map(len, runs)) > 20 * min(map(len, runs)):  # lm's few steps next to a swarm's hundreds
            ax.set_xscale("log")
        fig.legend(loc="lower center", bbox_to_anchor=(0.5, 0.02), ncol=2, fontsize=7.5, frameon=False)
    else:
        ax.text(0.5, 0.5, "no iteration history stored", ha="center", va="center", transform=ax.transAxes)
    ax.set_xlabel("iteration")
    ax.set_ylabel(f"best cost, {cost_unit_label(_cost_unit(data))}")
    ax.grid(True, alpha=0.3)
    ax.set_title("Best cost per iteration")
    return _png(fig)


def _per_location(data: ReportData) -> tuple[np.ndarray, np.ndarray, list, list, np.ndarray]:
    """(targets (M, 3) m, mean estimated error (M, 3) m, heights, elbows, poses per location)
    of the poses grouped by location (target and elbow, as the fit groups them)."""
    if data.location_of is not None and data.n_locations is not None:
        groups, m = data.location_of, data.n_locations
    else:
        groups, m = location_groups(data.targets_m, data.elbows)
    count = np.bincount(groups, minlength=m)
    mean = np.stack([np.bincount(groups, weights=data.errors_estimated_m[:, k], minlength=m)
                     for k in range(3)], axis=1) / count[:, None]
    top = np.maximum.accumulate(groups)  # numbered in order of first appearance: a new one tops the rest
    first = np.flatnonzero(np.r_[True, top[1:] > top[:-1]])  # each location's first pose, in group order
    return (data.targets_m[first], mean, [data.heights_mm[i] for i in first], [data.elbows[i] for i in first],
            count)


def plot_plate_map(data: ReportData, station: StationConfig, limits: ReportLimits = DEFAULT_LIMITS) -> bytes:
    """Captured holes on the plate, coloured by residual, with x-y residual arrows, per height.

    Above ``limits.plot_poses`` poses: one marker a location (target and
    elbow), at the mean residual of its poses.
    """
    n = len(data.pose_ids)
    heights_mm: Sequence[float | None]
    elbows: Sequence[str | None]
    what: str | None = None
    if n > limits.plot_poses:
        targets, errors, heights_mm, elbows, _count = _per_location(data)
        what = f"aggregated: mean residual of {n:,} poses at {len(targets):,} locations"
    else:
        targets, errors, heights_mm, elbows = data.targets_m, data.errors_estimated_m, data.heights_mm, data.elbows
    heights: list[float | None] = [*sorted({h for h in heights_mm if h is not None})] or [None]
    fig = fixed_figure(4.2 * len(heights) + 1.2, 5.6, left_in=0.8, right_in=1.45,
                       top_in=0.95 if what else 0.75, bottom_in=1.05, wspace=0.15)
    axes = np.atleast_1d(fig.subplots(1, len(heights), sharey=True))
    res = np.linalg.norm(errors, axis=1) * 1e3
    vmax = float(res.max()) if res.size else 1.0
    grid = all_holes(station.plate, station.plate.heights_mm[0])
    gx = np.array([h.x_m for h in grid]) * 1e3
    gy = np.array([h.y_m for h in grid]) * 1e3
    span = max(np.ptp(gx), np.ptp(gy), 1.0)
    scale = 0.08 * span / max(vmax, 1e-6)  # longest arrow ~8% of the plate
    sc = None
    height_arr = np.array([np.nan if h is None else h for h in heights_mm], dtype=float)
    elbow_arr = np.array([e or "" for e in elbows], dtype=object)
    for ax, h in zip(axes, heights):
        ax.scatter(gx, gy, s=6, color="0.85", zorder=1)
        sel = np.isnan(height_arr) if h is None else height_arr == h
        for elbow, marker in (("up", "o"), ("down", "^"), (None, "s")):
            m = sel & (elbow_arr == (elbow or ""))
            if not m.any():
                continue
            x, y = targets[m, 0] * 1e3, targets[m, 1] * 1e3
            sc = ax.scatter(x, y, c=res[m], cmap="viridis", vmin=0.0, vmax=vmax, marker=marker, s=60,
                            edgecolors="k", linewidths=0.5, zorder=3, label=f"elbow {elbow or '?'}")
            ax.quiver(x, y, errors[m, 0] * 1e3 * scale, errors[m, 1] * 1e3 * scale, angles="xy",
                      scale_units="xy", scale=1.0, width=0.004, color="tab:red", zorder=4)
        ax.set_title(f"plate at {h:g} mm" if h is not None else "poses")
        ax.set_xlabel("x (mm)")
        ax.set_aspect("equal")
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=2)  # off the holes
    axes[0].set_ylabel("y (mm)")
    if sc is not None:
        fig.colorbar(sc, cax=colorbar_axes(fig), label=("|mean residual| of the location" if what else "|residual|")
                     + " with estimated parameters (mm)")
    fig.suptitle(f"Captured holes; arrows: x-y residual (×{scale:.0f})" + (f"\n{what}" if what else ""),
                 y=1.0 - 0.06 / 5.6, va="top")
    return _png(fig)


# -------------------------------------------------------------------- html


def _fmt_param(value: float, unit: str) -> str:
    if not np.isfinite(value):
        return "—"
    return f"{value:.4f} °" if unit == "deg" else f"{value * 1e3:.4f} mm"


def _summary_rows(data: ReportData) -> str:
    rn, re_ = rms_m(data.errors_nominal_m), rms_m(data.errors_estimated_m)
    rows = []
    for k, ax in enumerate(AXES):
        imp = 100.0 * (rn[k] - re_[k]) / rn[k] if rn[k] > 0 else float("nan")
        rows.append(f"<tr><td>RMS {ax}</td><td>{rn[k]*1e3:.3f}</td><td>{re_[k]*1e3:.3f}</td>"
                    f"<td>{imp:.1f} %</td></tr>")
    sn, se = float(np.linalg.norm(rn)), float(np.linalg.norm(re_))
    imp = 100.0 * (sn - se) / sn if sn > 0 else float("nan")
    rows.append(f"<tr><th>ΣRMS</th><th>{sn*1e3:.3f}</th><th>{se*1e3:.3f}</th><th>{imp:.1f} %</th></tr>")
    ho = data.holdout_sum_rms_m
    rows.append("<tr><td>held-out ΣRMS</td><td></td><td>"
                + (f"{ho*1e3:.3f}" if ho is not None else "too few poses") + "</td><td></td></tr>")
    return "\n".join(rows)


def _fact(key: str, val: Any, data: ReportData) -> str:
    """One summary fact in words, with its unit."""
    if key == "converged":
        return "converged: yes (the fit's convergence test passed)" if val else "converged: NO (its convergence test failed)"
    if key == "final_cost":
        return f"final cost: {cost_in_words(float(val), _cost_unit(data), len(data.pose_ids))}"
    if key == "elapsed_s":
        return f"fit time: {float(val) * 1e3:.1f} ms"
    if key == "condition_number":
        return f"condition number of the scaled Jacobian: {float(val):.4g} (dimensionless)"
    if key in ("iterations", "evaluations"):
        return f"{key}: {val} ({'solver iterations' if key == 'iterations' else 'cost evaluations'})"
    return f"{key.replace('_', ' ')}: {val:.4g}" if isinstance(val, float) else f"{key.replace('_', ' ')}: {val}"


def _data_uri(png: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(png).decode("ascii")


PRINT_CSS = """
.verdict { font-size: 1.15em; padding: 0.5em 0.8em; border: 2px solid #888; }
.verdict.pass { border-color: #2a7d2a; } .verdict.fail { border-color: #b22; }
table.facts td { text-align: left; }
table.facts td:first-child { font-weight: bold; white-space: nowrap; }
pre { font-size: 0.8em; background: #f6f6f6; padding: 0.5em; overflow-x: auto; }
pre.station { columns: 3; column-gap: 2em; }
table.sessions td, table.sessions th { font-size: 0.85em; }
@page { size: A4; margin: 14mm; }
@media print {
  body { margin: 0; max-width: none; font-size: 10pt; }
  a { color: inherit; text-decoration: none; }
  figure, table, .verdict { break-inside: avoid; page-break-inside: avoid; }
  pre { overflow: visible; white-space: pre-wrap; overflow-wrap: anywhere; }  /* no scrolling box on paper */
  h2, h3 { break-after: avoid; page-break-after: avoid; }
  h2 { break-before: auto; }
  img { max-width: 100%; max-height: 24cm; }
  pre.station { background: none; border: 1px solid #bbb; break-inside: auto; columns: 2; font-size: 7pt; }
  td, th { overflow-wrap: break-word; }
  section.keep { break-inside: avoid; page-break-inside: avoid; }
}
"""


def _pose_table(data: ReportData, limits: ReportLimits) -> str:
    """The page's poses: every one up to ``limits.table_rows``, else figures of all and the worst."""
    esc = html.escape
    en = np.linalg.norm(data.errors_nominal_m, axis=1) * 1e3
    ee = np.linalg.norm(data.errors_estimated_m, axis=1) * 1e3
    n = len(data.pose_ids)
    link = f'<a href="{POSES_CSV}">{POSES_CSV}</a>'
    head = ("<table><tr><th>#</th><th>pose id</th><th>hole</th><th>height (mm)</th><th>elbow</th>"
            "<th>|error| nominal (mm)</th><th>|error| estimated (mm)</th></tr>")
    rows: Sequence[int] = range(n)
    if n > limits.table_rows:
        rows = np.argsort(-ee, kind="stable")[: limits.worst_rows].tolist()
        q = np.percentile(ee, (50, 95)) if n else (np.nan, np.nan)
        qn = np.percentile(en, (50, 95)) if n else (np.nan, np.nan)
        summary = (f"<p class=poses-summary>{n:,} poses: every one, with its errors per axis, is in {link} "
                   f"(CSV). |error| with the estimated parameters: median {q[0]:.3f} mm, 95th percentile "
                   f"{q[1]:.3f} mm, largest {ee.max():.3f} mm (nominal: median {qn[0]:.3f} mm, 95th percentile "
                   f"{qn[1]:.3f} mm, largest {en.max():.3f} mm). The {len(rows)} poses with the largest error "
                   "are listed here.</p>")
    else:
        summary = f"<p>Every pose, with its errors per axis, is also in {link} (CSV).</p>"
    out = []
    for k in rows:
        h = data.heights_mm[k]
        pid = data.pose_ids[k]
        out.append(
            f"<tr><td>{k + 1}</td><td>{pid if pid is not None and pid >= 0 else ''}</td>"
            f"<td>{esc(data.holes[k] or '')}</td><td>{'' if h is None else f'{h:g}'}</td>"
            f"<td>{esc(data.elbows[k] or '')}</td><td>{en[k]:.3f}</td><td>{ee[k]:.3f}</td></tr>"
        )
    return summary + head + "\n" + "".join(out) + "\n</table>"


def _repeats_warning(data: ReportData) -> str:
    """A warning when some poses repeat an identical reading (they add no information)."""
    n = len(data.pose_ids)
    if data.n_distinct is None or data.n_distinct >= n:
        return ""
    return (f"<p class='verdict fail'>Warning: {n - data.n_distinct:,} of the {n:,} poses repeat an identical "
            f"reading (the same encoder counts at the same target): only {data.n_distinct:,} distinct readings "
            "hold information. Repeats make the in-sample and held-out figures and the uncertainties look "
            "better than the poses warrant; exclude the repeated poses or take new ones.</p>")


def _csv_text(hole: str | None) -> str:
    return "" if hole is None else (hole if hole.isalnum() else '"' + hole.replace('"', '""') + '"')


def poses_csv(data: ReportData) -> bytes:
    """Every pose of the report with its errors (mm) per axis, nominal and estimated, as CSV.

    Built a column at a time (each number formatted from a list, a repeated
    value once, the rows joined at the end): a million poses take seconds,
    not a minute.
    """
    en = np.linalg.norm(data.errors_nominal_m, axis=1) * 1e3
    ee = np.linalg.norm(data.errors_estimated_m, axis=1) * 1e3
    nom, est, t = data.errors_nominal_m * 1e3, data.errors_estimated_m * 1e3, data.targets_m

    def fixed(values: np.ndarray, digits: int) -> list[str]:
        """Each value as text; a value that repeats (a target, a height) formatted once."""
        v = np.ascontiguousarray(values, dtype=float)
        fmt = f"{{:.{digits}f}}".format
        bits, where = np.unique(v.view(np.int64), return_inverse=True)  # by bit pattern: -0.0 stays -0.0
        if 2 * len(bits) > len(v):
            return list(map(fmt, v.tolist()))
        return np.array(list(map(fmt, bits.view(np.float64).tolist())), dtype=object)[where.reshape(-1)].tolist()

    columns = [
        ["" if pid is None or pid < 0 else str(pid) for pid in data.pose_ids],
        list(map(_csv_text, data.holes)),
        ["" if h is None else f"{h:g}" for h in data.heights_mm],
        [e or "" for e in data.elbows],
        *(fixed(t[:, k], 9) for k in range(3)),
        fixed(en, 4), fixed(ee, 4),
        *(fixed(nom[:, k], 4) for k in range(3)),
        *(fixed(est[:, k], 4) for k in range(3)),
    ]
    header = ("pose_id,hole,height_mm,elbow,x_m,y_m,z_m,error_nominal_mm,error_estimated_mm,"
              "ex_nominal_mm,ey_nominal_mm,ez_nominal_mm,ex_estimated_mm,ey_estimated_mm,ez_estimated_mm")
    return "\n".join([header, *map(",".join, zip(*columns)), ""]).encode("utf-8")


def render_html(data: ReportData, images: Mapping[str, bytes], limits: ReportLimits = DEFAULT_LIMITS) -> str:
    """The report page; ``images`` maps file name to PNG bytes (embedded as data URIs).

    The pose table lists every pose up to ``limits.table_rows``; above, it
    gives figures of all and the worst, and links to ``poses.csv``.
    """
    esc = html.escape
    facts = _facts(data)
    prow = _parameter_rows(data)
    pose_table = _pose_table(data, limits)
    cert = data.certificate
    sections: dict[str, str] = {}
    if cert is not None:
        from daq.nightly.certificate import CERTIFICATE_PLOTS, render_certificate

        sections = render_certificate(cert, {k: v for k, v in images.items() if k in CERTIFICATE_PLOTS}, _data_uri)
        images = {k: v for k, v in images.items() if k not in CERTIFICATE_PLOTS}
    figs = _figures(data, images, limits)
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{esc(data.title)}</title>
<style>
body {{ font-family: sans-serif; margin: 2em; max-width: 1100px; }}
table {{ border-collapse: collapse; margin: 1em 0; }}
td, th {{ border: 1px solid #bbb; padding: 0.2em 0.6em; text-align: right; }}
td:first-child, th:first-child {{ text-align: left; }}
img {{ max-width: 100%; }}
figure {{ margin: 1.5em 0; }}
{PRINT_CSS}
{sections.get("css", "")}
</style></head>
<body>
{sections.get("banner", "")}
<h1>{esc((f"{cert.heading} — " if cert is not None else "") + data.title)}</h1>
{sections.get("summary", "")}
{sections.get("model_heading", "")}
{_repeats_warning(data)}
<ul>{''.join(facts)}</ul>
{sections.get("uncertainty", "")}
<h2>Error (mm)</h2>
<table><tr><th></th><th>nominal</th><th>estimated</th><th>improvement</th></tr>
{_summary_rows(data)}
</table>
<h2>Plots</h2>
{''.join(figs)}
<h2>Parameters ({esc(data.param_set)})</h2>
<table><tr><th>parameter</th><th>unit</th><th>nominal</th><th>estimated</th><th>std error σ (k = 1)</th><th></th></tr>
{''.join(prow)}
</table>
{sections.get("fit", "")}
{sections.get("comparison", "")}
{sections.get("traceability", "")}
<h2>Poses</h2>
{pose_table}
</body></html>
"""


def _facts(data: ReportData) -> list[str]:
    """The page's list of facts: status, poses (distinct readings, locations), the fit's summary."""
    esc = html.escape
    n_txt = f"{len(data.pose_ids)}"
    if data.n_distinct is not None and data.n_distinct < len(data.pose_ids):
        n_txt += f" ({data.n_distinct} distinct readings)"
    if data.n_locations is not None and data.n_locations < len(data.pose_ids):
        n_txt += (f" at {data.n_locations} locations (target and elbow; the fit and its uncertainty count "
                  "each location once)")
    facts = [f"<li>status: {esc(data.status)}</li>", f"<li>poses: {n_txt}</li>"]
    for key, val in data.summary.items():
        if val is not None and key != "final_cost_unit":
            facts.append(f"<li>{esc(_fact(key, val, data))}</li>")
    return facts


def _parameter_rows(data: ReportData) -> list[str]:
    """The parameter table's rows: nominal, estimated, σ, and whether the data identified each."""
    prow = []
    for i, name in enumerate(PARAM_NAMES):
        unit = PARAM_UNITS[i]
        if data.identified[i]:
            note = "identified"
        elif data.free[i]:
            note = "<b>not identifiable</b> (held at nominal or lumped)"
        else:
            note = "fixed"
        prow.append(
            f"<tr><td>{name}</td><td>{'deg' if unit == 'deg' else 'mm'}</td><td>{_fmt_param(data.nominal[i], unit)}</td>"
            f"<td>{_fmt_param(data.estimated[i], unit)}</td><td>{_fmt_param(data.std[i], unit)}</td>"
            f"<td>{note}</td></tr>"
        )
    return prow


def _figures(data: ReportData, images: Mapping[str, bytes], limits: ReportLimits) -> list[str]:
    """The report's own plots embedded, each with its caption (saying how a large one aggregates)."""
    esc = html.escape
    captions = {
        "errors_per_axis.png": "Position error of every pose per axis, nominal and estimated parameters.",
        "convergence.png": "Best cost per iteration of this fit and of the other methods on the same poses.",
        "plate_map.png": "Plate map of captured holes, coloured by residual; arrows show the x-y residual.",
    }
    n = len(data.pose_ids)
    if n > limits.plot_poses:  # the plots aggregate: the page says how
        bins = min(limits.plot_bins, n)
        captions["errors_per_axis.png"] = (
            f"Position error per axis, nominal and estimated parameters; aggregated: {n:,} poses in {bins} bins "
            f"of about {n / bins:,.0f} consecutive poses, the median and the 5–95 % band of each (every pose is "
            f"in {POSES_CSV}).")
        where = "" if data.n_locations is None else f" at each of their {data.n_locations:,} locations"
        captions["plate_map.png"] = (
            f"Plate map of captured holes; aggregated: the mean residual of {n:,} poses{where} (target and "
            "elbow), coloured by its size; arrows show its x-y part.")
    figs = []
    for name, png in images.items():
        uri = _data_uri(png)
        figs.append(f'<figure><img src="{uri}" alt="{esc(name)}"><figcaption>{esc(captions.get(name, name))}'
                    f' (<a href="{esc(name)}">{esc(name)}</a>)</figcaption></figure>')
    return figs


def report_images(data: ReportData, station: StationConfig, limits: ReportLimits = DEFAULT_LIMITS,
                  progress: ProgressCallback | None = None) -> dict[str, bytes]:
    """The report's plots (and the certificate's, when it has one), file name to PNG bytes
    (``progress`` told each plot drawn: stage ``plots``, k of K)."""
    plots = {
        "errors_per_axis.png": lambda: plot_errors_per_axis(data, limits),
        "convergence.png": lambda: plot_convergence(data),
        "plate_map.png": lambda: plot_plate_map(data, station, limits),
    }
    if data.certificate is not None:
        from daq.nightly.certificate import certificate_plots

        plots.update(certificate_plots(data.certificate, station, _png))
    images: dict[str, bytes] = {}
    for k, (name, draw) in enumerate(plots.items()):
        report_step(progress, "plots", k, len(plots), "plots", detail=name)
        images[name] = draw()
    report_step(progress, "plots", len(plots), len(plots), "plots")
    return images


def write_report(data: ReportData, station: StationConfig, out_dir: str | Path,
                 protect: Iterable[str | Path] = (), limits: ReportLimits = DEFAULT_LIMITS,
                 progress: ProgressCallback | None = None) -> list[Path]:
    """Render the plots, the page and ``poses.csv`` into ``out_dir`` (created if needed).

    Every file is written to a temporary name and renamed into place, so a
    failure leaves the previous report (if any) whole.  When any of the
    files would land on a SQLite database or on a ``protect`` file (the
    configured database), nothing is written.  ``limits`` says where the
    page stops showing every pose; ``progress`` is told each plot drawn
    (stage ``plots``, k of K) and each file written.

    Returns
    -------
    list of Path
        ``index.html`` first, then the PNG files and ``poses.csv``.
    """
    out = Path(out_dir)
    protect = list(protect)
    names = REPORT_FILES + (CERTIFICATE_FILES if data.certificate is not None else ())
    for name in names:
        check_writable(out / name, protect, report_output(name))
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise InputError(f"cannot create the report directory {out}: {err.strerror or err}") from err
    images = report_images(data, station, limits, progress)
    files: dict[str, bytes] = dict(images)
    files["index.html"] = render_html(data, images, limits).encode("utf-8")
    files[POSES_CSV] = poses_csv(data)
    written: list[Path] = []
    todo = [name for name in names if name in files]
    for k, name in enumerate(todo):
        report_step(progress, "writing", k, len(todo), "files", detail=name)
        written.append(write_atomic(out / name, files[name], protect=protect, output=report_output(name)))
    report_step(progress, "writing", len(todo), len(todo), "files")
    return written
