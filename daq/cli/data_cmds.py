"""``armcal import``, ``armcal calibrate`` and ``armcal predict``: poses in, a calibrated arm out.

``import`` loads tagged poses from CSV into the database (all rows or none);
``calibrate`` fits the stored, non-excluded poses, stores the result and
promotes it to active only when it is better (:mod:`daq.nightly.run`);
``predict`` turns encoder counts into tip positions with the active (or a
chosen, or the nominal) arm model.
"""

from __future__ import annotations

import argparse
import io
import itertools
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from calibrate.errors import InputError
from calibrate.names import METHODS, PARAM_NAMES, PARAM_SETS
from daq.cli.options import DB_HELP, add_model_options
from daq.display import shown
from daq.numbers import id_arg, seed_arg, temperature_arg

if TYPE_CHECKING:
    from daq.settings import Settings
    from daq.store.record import FitRecord

U_COLUMNS = ("ux_m", "uy_m", "uz_m")
"""Standard uncertainty (k = 1) of each predicted coordinate, metres."""



def _settings(args: argparse.Namespace) -> Settings:
    from daq.settings import load_settings

    return load_settings(getattr(args, "config", None), db=getattr(args, "db", None))


# ------------------------------------------------------------------ import


def cmd_import(args: argparse.Namespace) -> int:
    """Import tagged poses from a CSV file (``-``: standard input): every row, or none.

    The file is read once, as a stream: its poses are stored in chunks inside
    one transaction, which is rolled back on the first bad row (or when the
    file's SHA-256, known only once it is read, shows it was imported before).
    With ``--verify`` they are stored as verification poses.
    """
    from daq.cli.progress import terminal_progress
    from daq.store.csvio import STDIN, PoseCsv, source_name
    from daq.store.storage import open_store
    from daq.store.tables import ImportSource

    settings = _settings(args)
    station = settings.station
    name = shown(source_name(args.file), 1000)  # a file's name may hold escapes and bidi overrides
    kind = "verification pose" if args.verify else "pose"
    purpose = "verification" if args.verify else "calibration"
    if args.check:
        with PoseCsv(args.file, station) as poses:
            for _chunk in poses.chunks():
                pass
        print(f"{name}: {poses.rows} {kind}{'s' if poses.rows != 1 else ''} would be imported; "
              "nothing was written (--check)")
        return 0
    source_file = "(standard input)" if args.file == STDIN else str(args.file)
    with PoseCsv(args.file, station) as poses:
        chunks = poses.chunks()
        first = next(chunks)  # the header and the first rows are checked before the database is opened
        records = (r for chunk in itertools.chain([first], chunks) for r in chunk)
        if args.verify:
            records = (r.model_copy(update={"purpose": "verification"}) for r in records)
        with open_store(settings.db) as store, store.transaction(), terminal_progress() as bar:
            source = ImportSource(
                operator=args.operator, station_json=station.model_dump_json(), source_file=source_file,
                source_sha256=lambda: poses.sha256, probe_id=station.probe.id,
                probe_length_m=station.probe.nominal_length_m(station.arm),
                temperature_c=args.temperature_c if args.temperature_c is not None
                else station.environment.temperature_c,
            )
            session_id, ids = store.poses.import_records(records, source, progress=bar)
            earlier = store.sessions.repeated_imports(session_id)
            if earlier and not args.again:
                before = earlier[0]
                what = (f"{name} was already imported" if before.source_sha256 == poses.sha256 else
                        f"the poses of {name} were already imported from {shown(before.source_file or '?', 1000)} "
                        "(the same rows, another file name, line ending or order)")
                raise InputError(
                    f"{what} into {settings.db} (session {before.id}, {before.started_utc}); give --again to "
                    "import its poses a second time; nothing was imported"
                )
            total = store.poses.count(include_excluded=True, purpose=purpose)
            kept = store.poses.count(purpose=purpose)
    excluded = f", {total - kept} of them excluded" if total != kept else ""
    print(
        f"imported {len(ids)} {kind}{'s' if len(ids) != 1 else ''} from {name} "
        f"(session {session_id}); {total} {kind}{'s' if total != 1 else ''} stored in {settings.db}{excluded}"
    )
    return 0


# --------------------------------------------------------------- calibrate


FLAG_REMEDIES = {
    "promote_never": "--promote never",
    "promote_always": "--promote always",
    "polish": "--polish finishes a search method with lm",
    "outliers": "--robust or --exclude-outliers",
}
"""The promotion reasons' remedies as this command's flags (the library says them in its own words)."""

def cmd_calibrate(args: argparse.Namespace) -> int:
    """Fit the stored poses, store the calibration, promote it only when better, report it.

    The fit, the outlier guard and the promotion decision are the nightly
    job's (:func:`daq.nightly.run.calibrate_and_promote`); this prints the report
    and one summary line on stderr for the journal, and returns the run's
    exit code (0 promoted or kept on purpose, non-zero when a person should
    look).
    """
    from calibrate.options import FitOptions
    from daq.cli.progress import terminal_progress
    from daq.nightly.promotion import OutlierGuard, PromotionPolicy
    from daq.nightly.run import NightlyOptions, calibrate_and_promote  # scipy: only this fits
    from daq.store.storage import open_store

    if args.robust and args.method != "lm":
        raise InputError(
            f"--robust needs --method lm (the robust loss is an lm option; {args.method} minimises the plain "
            "sum of squares); use --exclude-outliers with the search methods"
        )
    if args.robust and args.exclude_outliers:
        raise InputError("choose one of --robust and --exclude-outliers")
    fit = FitOptions(method=args.method, param_set=args.params, seed=args.seed, polish=args.polish,
                     loss="soft_l1" if args.robust else "linear", weighting=args.weighting, prior=args.prior)
    settings = _settings(args)
    promote = args.promote or settings.nightly.promote
    certificates = Path(args.certificates) if args.certificates else settings.nightly.certificates_dir
    published = None
    with open_store(settings.db, create=False) as store:
        with terminal_progress(args.json) as bar:
            run = calibrate_and_promote(
                store, settings.station, fit,
                PromotionPolicy(mode="auto" if promote == "release" else promote, remedies=FLAG_REMEDIES),
                OutlierGuard(exclude=args.exclude_outliers),
                NightlyOptions(release=promote == "release", verification_mpe=settings.verification), progress=bar,
            )
        if certificates is not None:
            from daq.nightly.publish import publish_nightly

            published = publish_nightly(store, store.calibrations.get(run.calibration_id), settings, certificates,
                                        run.verification)
    result = calibration_document(run)
    result["drift"] = None if run.drift is None else run.drift.to_dict()  # docs/nightly.md: drift
    if published is not None:
        result["certificate"] = {"number": published.certificate_number, "draft": published.certificate_number is None,
                                 "folder": str(published.files[0].parent),
                                 "files": [str(f) for f in published.files]}
    if args.json:
        print(json.dumps(result, allow_nan=False))
    else:
        print(format_report(run.record.fit, RunHeadline(run.calibration_id, run.promoted, run.decision.reason)))
    line = run.log_line()
    if published is not None:
        line += f"; verification and {published.certificate_words} written to {published.files[0].parent}"
    if promote == "release":
        line += f"; to put it in service: armcal release {run.calibration_id} --by NAME"
    print(f"armcal calibrate: {line}", file=sys.stderr)
    return run.exit_code


CALIBRATE_FORMAT = 1
"""The ``format`` of ``armcal calibrate --json`` (docs/cli.md lists its keys)."""


def calibration_document(run: Any) -> dict[str, Any]:
    """The ``armcal calibrate --json`` object of a nightly run: the fit's fields, the
    nightly run's and the decision, flat (``history`` left out)."""
    rec = run.record
    doc: dict[str, Any] = {"format": CALIBRATE_FORMAT, "calibration_id": run.calibration_id,
                           "promoted": run.promoted, "promotion_code": str(run.decision.code),
                           "promotion_reason": run.decision.reason}
    doc.update(rec.fit.model_dump(mode="json"))
    doc.update(rec.model_dump(mode="json", include={"outliers", "excluded_outliers", "baseline", "verification",
                                                    "verification_skipped", "recommended", "probe",
                                                    "left_out_outliers", "outlier_shift_sigma"}))
    return doc


def _mm(v: float | None) -> str:
    return "-" if v is None else f"{v * 1000.0:.4f}"


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{v:.1f} %"


@dataclass(frozen=True)
class RunHeadline:
    """What the text report states of a nightly run beyond its fit: which calibration, and the decision."""

    calibration_id: int
    promoted: bool
    promotion_reason: str


def format_report(fit: FitRecord, run: RunHeadline) -> str:
    """A calibration report as text, laid out like the source paper's tables: the fit's figures
    (``fit``, as the calibration record holds them) and the run's decision."""
    lines = [f"calibration {run.calibration_id}: method {fit.method}, parameter set {fit.params}, {fit.n_poses} poses",
             ""]
    gain_head = "improvement" if not fit.implausible else "change"
    lines.append(f"{'':16}{'nominal':>12}{'estimated':>12}{gain_head:>14}")
    nom, est, imp = fit.rms_nominal_m, fit.rms_estimated_m, fit.improvement_pct
    for i, axis in enumerate("xyz"):
        lines.append(f"RMS {axis} (mm)".ljust(16) + f"{_mm(nom[i]):>12}{_mm(est[i]):>12}{_pct(imp[i]):>14}")
    lines.append(
        "ΣRMS (mm)".ljust(16)
        + f"{_mm(fit.sum_rms_nominal_m):>12}{_mm(fit.sum_rms_estimated_m):>12}{_pct(fit.sum_improvement_pct):>14}"
    )
    if fit.max_error_nominal_m is not None and fit.max_error_estimated_m is not None:
        lines.append(
            "max error (mm)".ljust(16) + f"{_mm(fit.max_error_nominal_m):>12}{_mm(fit.max_error_estimated_m):>12}"
        )
    how = fit.holdout_note or "cross-validated: each pose predicted by a fit without it"
    if fit.holdout_sum_rms_m is None:
        lines.append(f"held-out ΣRMS: not available: {fit.holdout_note or 'too few poses'}")
    else:
        lines.append(f"held-out ΣRMS (mm): {_mm(fit.holdout_sum_rms_m)}  ({how})")
    lines += ["", *_run_lines(fit), "", *_parameter_lines(fit)]
    lines += [f"note: {note}" for note in fit.notes]
    state = "active" if run.promoted else "stored, not active"
    lines += ["", f"calibration {run.calibration_id} {state}: {run.promotion_reason}"]
    return "\n".join(lines)


def _run_lines(fit: FitRecord) -> list[str]:
    """The run (iterations, cost, time, gap), the volume's tip σ and the warnings, for :func:`format_report`."""
    lines: list[str] = []
    cost, unit = fit.final_cost, fit.final_cost_unit
    lines.append(
        f"iterations {fit.iterations}, evaluations {fit.evaluations}, final cost "
        f"{'-' if cost is None else f'{cost:.6g}'}{' ' + unit if unit else ''}, "
        f"time {'-' if fit.elapsed_s is None else f'{fit.elapsed_s * 1000.0:.1f}'} ms"
        + (f", condition number {fit.condition_number:.3g}" if fit.condition_number is not None else "")
    )
    if fit.optimality_gap is not None:
        lines.append(f"optimality gap {fit.optimality_gap:.2e} "
                     f"({'converged: below' if fit.converged else 'not converged: above'} 1e-3)")
    vol = fit.volume_uncertainty_mm
    if vol is not None and vol.max is not None:
        limit = fit.volume_limit_mm
        lines.append(f"working volume tip σ: max {vol.max:.3f} mm, mean {_figure(vol.mean, '.3f')} mm"
                     + (f" (limit {limit:g} mm)" if limit is not None else ""))
        if fit.coverage_advice:
            lines.append(f"coverage: {fit.coverage_advice}")
    if fit.converged is False:
        lines.append("warning: the fit did not converge")
    if fit.implausible:
        lines.append(f"warning: implausible estimates ({', '.join(fit.implausible)}): not an improvement")
    return lines


def _figure(v: float | None, spec: str) -> str:
    """``v`` formatted by ``spec``, or ``-`` when not recorded."""
    return "-" if v is None else format(v, spec)


def _parameter_lines(fit: FitRecord) -> list[str]:
    """The parameter table of :func:`format_report`: nominal, estimated, standard error, share from data."""
    lines: list[str] = []
    lines.append(f"{'parameter':<10}{'unit':<6}{'nominal':>14}{'estimated':>14}{'std error':>12}"
                 f"{'from data':>11}  identified")
    for name in PARAM_NAMES:
        p = fit.parameters.get(name)
        if p is None:
            continue
        scale, unit = (1000.0, "mm") if p.unit == "m" else (1.0, p.unit or "")
        std, frac = p.std, p.data_fraction
        nominal = "-" if p.nominal is None else f"{p.nominal * scale:.5f}"
        value = "-" if p.value is None else f"{p.value * scale:.5f}"
        lines.append(
            f"{name:<10}{unit:<6}{nominal:>14}{value:>14}"
            f"{'-' if std is None else f'{std * scale:.5f}':>12}{'-' if frac is None else f'{frac:.3f}':>11}"
            f"  {'yes' if p.identified else 'no'}"
        )
    return lines


# ----------------------------------------------------------------- predict


def cmd_predict(args: argparse.Namespace) -> int:
    """Write the CSV with the tip position of every row added."""
    import numpy as np

    from calibrate.arm import ArmModel, prior_covariance
    from calibrate.params import nominal_vector
    from daq.store.csvio import XYZ_COLUMNS, read_counts_csv, write_csv
    from daq.store.storage import open_store

    settings = _settings(args)
    station = settings.station
    enc = station.encoders
    table = read_counts_csv(args.csv, enc.counts_per_turn)
    encoder = None
    if args.nominal:
        params = nominal_vector(station)
        cov: np.ndarray | None = prior_covariance(station)
    else:
        with open_store(settings.db, create=False) as store:
            if args.calibration is not None:
                cal = store.calibrations.get(args.calibration)
            else:
                active = store.calibrations.active()
                if active is None:
                    raise InputError(
                        f"no active calibration in {settings.db}; run 'armcal calibrate' first "
                        "or pass --nominal for the nominal arm"
                    )
                cal = active
        params = np.array(cal.values, dtype=float)
        cov = cal.record.fit.covariance_matrix
        encoder = cal.record.fit.encoder  # the calibration's encoder terms, if it carries any
    arm = ArmModel.of(params, station, encoder)
    tips = arm.tip_m(table.counts)
    extra = list(XYZ_COLUMNS) + (list(U_COLUMNS) if args.uncertainty else [])
    renames = {h: f"given_{h}" for h in table.fieldnames if h.lower() in extra}
    fieldnames = [renames.get(h, h) for h in table.fieldnames] + extra
    unc = arm.tip_uncertainty_m(table.counts, cov) if args.uncertainty else np.zeros_like(tips)
    out_rows = []
    for row, tip, u in zip(table.rows, tips, unc):
        out = {renames.get(k, k): v for k, v in row.items()}
        out.update({c: f"{v:.9f}" for c, v in zip(XYZ_COLUMNS, tip)})
        if args.uncertainty:
            out.update({c: f"{v:.9f}" for c, v in zip(U_COLUMNS, u)})
        out_rows.append(out)
    buf = io.StringIO()
    write_csv(buf, fieldnames, out_rows)
    sys.stdout.write(buf.getvalue())
    sys.stdout.flush()
    return 0


# ---------------------------------------------------------------- register


def register(subparsers: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Add ``import``, ``calibrate`` and ``predict`` to the ``armcal`` parser."""
    p = subparsers.add_parser(
        "import", parents=[common], help="import tagged poses from a CSV file (all rows or none)",
        description="Import tagged poses from CSV. Columns: count1,count2,count3 and either "
        "hole,height_mm (a plate tag such as C7,40) or x_m,y_m,z_m; optional elbow (up/down) and "
        "note. A bad row is reported with its line number and nothing is imported.",
    )
    p.add_argument("file", metavar="FILE.csv", help="CSV file with a header row ('-': standard input)")
    p.add_argument("--db", metavar="DB", help=DB_HELP)
    p.add_argument("--operator", metavar="NAME", help="who took the poses (stored with the import)")
    p.add_argument("--temperature-c", type=temperature_arg, metavar="C", dest="temperature_c",
                   help="the temperature at the arm when the poses were taken, °C, stored with the import "
                        "(default: temperature_c of [station.environment])")
    p.add_argument("--check", action="store_true", help="only check the file; import nothing")
    p.add_argument("--again", action="store_true",
                   help="import poses that were imported before: the same file, or the same rows under another "
                        "name, line ending or order (its poses are then stored twice)")
    p.add_argument("--verify", action="store_true",
                   help="import the rows as verification poses (checked by armcal verify, never used by a fit)")
    p.set_defaults(func=cmd_import)

    p = subparsers.add_parser(
        "calibrate", parents=[common], help="fit the stored poses and store the calibration",
        description="Fit the arm's kinematic parameters to the stored, non-excluded poses, "
        "store the calibration and print a report: RMS per axis with nominal and estimated "
        "parameters, improvement, held-out error, and each parameter with its standard error.",
    )
    p.add_argument("--db", metavar="DB", help=DB_HELP)
    p.add_argument(
        "--method", default="lm", metavar="|".join(METHODS),
        help="identification method: lm (Levenberg-Marquardt, default), pso, ga, qpso or sapso",
    )
    p.add_argument(
        "--params", default="full", metavar="|".join(PARAM_SETS),
        help="parameter set: full (12 link parameters and 3 encoder zeros, default) or paper12",
    )
    p.add_argument("--seed", type=seed_arg, default=0, metavar="N", help="random seed of the swarm methods (default 0)")
    p.add_argument("--polish", action="store_true", help="finish a swarm or genetic fit with lm")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the text report")
    p.add_argument(
        "--promote", default=None, choices=("auto", "release", "never", "always"),
        help="auto: make the new calibration active only when its held-out error beats the "
        "active one on the same poses and its parameters are identifiable; release: judge it as auto does "
        "but leave it for a person to release (armcal release ID --by NAME); never: store only; "
        "always: make it active anyway (not when it failed to converge or holds an outlier). "
        "Default: promote of the [nightly] table, else auto",
    )
    p.add_argument(
        "--certificates", metavar="DIR",
        help="write the new calibration's verification (verification.json) and certificate into a folder of "
        "their own under DIR, named by date and calibration (default: certificates_dir of the [nightly] table; "
        "none when not set)",
    )
    add_model_options(p)
    guard = p.add_mutually_exclusive_group()
    guard.add_argument("--robust", action="store_true",
                       help="fit with a robust loss (soft_l1, lm only): outlier poses are reported but weigh little")
    guard.add_argument("--exclude-outliers", action="store_true",
                       help="exclude outlier poses (soft delete, with the reason) and refit without them")
    p.set_defaults(func=cmd_calibrate)

    p = subparsers.add_parser(
        "predict", parents=[common], help="tip positions from encoder counts in a CSV file",
        description="Read count1,count2,count3 rows from CSV and write them to stdout with the tip "
        "position x_m,y_m,z_m added (frame 0, metres), using the active calibration unless told "
        "otherwise. Input columns named x_m, y_m or z_m are kept as given_x_m, ...",
    )
    p.add_argument("--db", metavar="DB", help=DB_HELP)
    p.add_argument("--csv", required=True, metavar="FILE", help="CSV file with count1,count2,count3 columns")
    which = p.add_mutually_exclusive_group()
    which.add_argument("--calibration", type=id_arg, metavar="ID", help="use this stored calibration")
    which.add_argument("--nominal", action="store_true", help="use the nominal arm model (no database needed)")
    p.add_argument("--uncertainty", action="store_true",
                   help="also write ux_m,uy_m,uz_m: the standard uncertainty (k=1) of each coordinate, from "
                   "the calibration's covariance (with --nominal: the station's tolerances) and the reading's "
                   "own quantisation")
    p.set_defaults(func=cmd_predict)
