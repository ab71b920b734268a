"""Calibration history and use: ``calibrations``, ``activate``, ``release``, ``export``,
``report``, ``compare`` and ``measure``.

``calibrations`` lists what the nightly job stored, why each was or was not
promoted and who released it; ``activate`` rolls back or forward; ``release``
is a person putting a calibration in service (or, ``--revoke``, withdrawing
it); ``export`` writes a
calibration's parameters for other tools; ``report`` renders the HTML page
with its plots; ``compare`` runs the five methods on the same poses;
``measure`` shows the live tip position through the daemon with the active
calibration and the uncertainty it implies.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from calibrate.errors import CalibrationError, InputError, TransportError
from calibrate.names import PARAM_SETS
from daq.cli.options import DB_HELP, add_model_options, person_arg
from daq.display import shown
from daq.numbers import id_arg, seed_arg
from daq.store.names import EXPORT_FORMATS

if TYPE_CHECKING:
    import numpy as np

    from calibrate.encoder_model import EncoderTerms
    from daq.nightly.measure import Measurement
    from daq.service.ipc import DaemonClient
    from daq.service.replies import Reading
    from daq.settings import Settings
    from daq.store.record import FitRecord
    from daq.store.storage import Store, StoredCalibration

MEASURE_WAIT_S = 5.0
CALIBRATIONS_FORMAT = 1
"""The ``format`` of ``armcal calibrations --json`` (docs/cli.md lists the keys of each document)."""
COMPARE_FORMAT = 1
"""The ``format`` of ``armcal compare --json``."""
MEASURE_FORMAT = 1
"""The ``format`` of each line of ``armcal measure --json``."""
RELEASE_FORMAT = 1
"""The ``format`` of ``armcal release --json`` (a release or a revoke)."""


def _settings(args: argparse.Namespace) -> Settings:
    from daq.settings import load_settings

    return load_settings(
        getattr(args, "config", None), db=getattr(args, "db", None), socket=getattr(args, "socket", None)
    )


def _mm(v: float | None, width: int = 0) -> str:
    return ("-" if v is None else f"{v * 1e3:.3f}").rjust(width)


def _pick(store: Store, cid: int | None) -> StoredCalibration:
    """The calibration asked for, else the active one, else a clear error."""
    if cid is not None:
        return store.calibrations.get(cid)
    cal = store.calibrations.active()
    if cal is None:
        raise InputError(f"no active calibration in {store.path}; give a calibration ID (see armcal calibrations)")
    return cal


# ------------------------------------------------------------ calibrations


def _verification_cell(v: Any) -> str:
    if v is None:
        return "-"
    e = "-" if v.e_max_mm is None else f"{v.e_max_mm:.2f}"
    lm = "-" if v.l_max_mm is None else f"{v.l_max_mm:.2f}"
    return f"E {e} L {lm} {'pass' if v.passed else 'FAIL'}"


def _release_cell(c: StoredCalibration) -> str:
    if c.revoked:
        return f"revoked by {c.revoked_by} {c.revoked_utc[:10] if c.revoked_utc else ''}"
    if c.released_utc:
        return f"{c.released_by} {c.released_utc[:16]}"
    return "-"


def cmd_calibrations(args: argparse.Namespace) -> int:
    """List the stored calibrations, oldest first, the active one marked."""
    from daq.store.export import calibration_summary
    from daq.store.storage import open_store

    settings = _settings(args)
    with open_store(settings.db, create=False) as store:
        cals = store.calibrations.rows()
        last = store.verifications.last_of_each()
        trail = store.audit.rows() if args.json else []
    if args.json:
        print(json.dumps({"format": CALIBRATIONS_FORMAT,
                          "calibrations": [calibration_summary(c, last.get(c.id), trail) for c in cals]},
                         allow_nan=False))
        return 0
    if not cals:
        print(f"no calibrations in {settings.db} (run armcal calibrate)")
        return 0
    print(f"{'':2}{'id':>4}  {'created (UTC)':<20} {'method':<6} {'params':<8}{'poses':>6}"
          f"{'ΣRMS mm':>9}{'held-out':>9}  {'last verification (mm)':<23} {'released (UTC)':<30} reason")
    for c in cals:
        print(f"{'*' if c.active else ' ':2}{c.id:>4}  {c.created_utc[:19]:<20} {c.method:<6} {c.param_set:<8}"
              f"{c.n_poses:>6}{_mm(c.sum_rms_estimated_m, 9)}{_mm(c.holdout_sum_rms_m, 9)}  "
              f"{_verification_cell(last.get(c.id)):<23} {shown(_release_cell(c), 30):<30} {c.reason or ''}")
    print("* active" + (f"; nominal arm, last verification: {_verification_cell(last[None])}" if None in last else ""))
    return 0


def cmd_activate(args: argparse.Namespace) -> int:
    """Make a stored calibration the active one (rollback or roll forward).

    With ``promote = "release"`` only a calibration a person released (and
    nobody revoked) may be made active again: a new one goes through ``release``.
    """
    from daq.settings import default_operator
    from daq.store.storage import open_store

    settings = _settings(args)
    with open_store(settings.db, create=False) as store:
        before = store.calibrations.active()
        cal = store.calibrations.get(args.id)
        if settings.nightly.promote == "release" and not cal.released:
            state = (f"its release was revoked by {cal.revoked_by}" if cal.revoked else "nobody released it")
            raise InputError(f"calibration {cal.id} cannot be activated: {state}, and this station puts a "
                             f"calibration in service only by a release ([nightly] promote = \"release\"): "
                             f"armcal release {cal.id} --by NAME")
        reason = args.reason or (
            f"activated by hand (was {'calibration ' + str(before.id) if before else 'none'})"
        )
        store.calibrations.set_active(cal.id, reason=reason, actor=default_operator())
    print(f"calibration {cal.id} ({cal.method}, {cal.param_set}, {cal.created_utc[:19]}) is now active; "
          f"before: {'calibration ' + str(before.id) if before else 'none'}")
    return 0


def cmd_release(args: argparse.Namespace) -> int:
    """A person releases a calibration (it becomes the active one), or withdraws one (``--revoke``).

    A release is refused for a calibration that did not converge, whose latest
    verification failed, or that is already released and active; a revoke
    needs a reason.  Both are audit rows (who, when, why, from which
    calibration to which).
    """
    from daq.nightly.releasing import check_releasable
    from daq.store.storage import open_store

    settings = _settings(args)
    by = args.by.strip()
    with open_store(settings.db, create=False) as store:
        before = store.calibrations.active()
        if args.revoke:
            if not args.reason:
                raise InputError("a revoke needs --reason TEXT: why the calibration is withdrawn")
            cal = store.calibrations.get(args.id) if args.id is not None else before
            if cal is None:
                raise InputError(f"no active calibration in {store.path} to revoke; give a calibration ID")
            now_active = store.calibrations.revoke(by=by, reason=args.reason, calibration_id=cal.id)
            cal = store.calibrations.get(cal.id)
            out = {"format": RELEASE_FORMAT, "revoked": cal.id, "revoked_by": cal.revoked_by, "revoked_utc": cal.revoked_utc,
                   "active": now_active, "reason": args.reason}
            text = (f"calibration {cal.id} revoked by {shown(by)} at {cal.revoked_utc}; active now: "
                    + (f"calibration {now_active}" if now_active is not None else "none (the nominal arm)"))
        else:
            if args.id is None:
                raise InputError("give the calibration ID to release (see armcal calibrations)")
            cal = store.calibrations.get(args.id)
            check_releasable(store, cal)
            store.calibrations.release(cal.id, by=by, reason=args.reason, override_revocation=args.override_revocation)
            cal = store.calibrations.get(cal.id)
            out = {"format": RELEASE_FORMAT, "released": cal.id, "released_by": cal.released_by, "released_utc": cal.released_utc,
                   "active": cal.id, "before": None if before is None else before.id, "reason": args.reason}
            text = (f"calibration {cal.id} released by {shown(by)} at {cal.released_utc}; it is the active one "
                    f"(before: {'calibration ' + str(before.id) if before else 'none'})")
    print(json.dumps(out) if args.json else text)
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    """Write a calibration's parameters with units and standard errors."""
    from daq.store.export import EXPORT_OUTPUTS, export_calibration
    from daq.store.files import write_atomic
    from daq.store.storage import open_store

    settings = _settings(args)
    with open_store(settings.db, create=False) as store:
        cal = _pick(store, args.id)
    text = export_calibration(cal, args.format)
    if args.out:
        write_atomic(Path(args.out), text, protect=[settings.db], output=EXPORT_OUTPUTS[args.format])
        print(f"wrote calibration {cal.id} as {args.format} to {args.out}", file=sys.stderr)
    else:
        sys.stdout.write(text)
        sys.stdout.flush()
    return 0


# ------------------------------------------------------------------ report


def cmd_report(args: argparse.Namespace) -> int:
    """Write the HTML report with its PNG plots."""
    from daq.cli.progress import terminal_progress
    from daq.nightly.compare import OtherMethods
    from daq.nightly.publish import build_report
    from daq.store.storage import open_store

    settings = _settings(args)
    with open_store(settings.db, create=False) as store:
        cal = _pick(store, args.id)
        with terminal_progress() as bar:
            published = build_report(store, cal, settings, Path(args.out), OtherMethods(fit_missing=not args.no_compare),
                                     progress=bar)
    print(f"report of calibration {cal.id} ({published.certificate_words}) written to "
          f"{published.files[0]}")
    return 0


# ----------------------------------------------------------------- compare


def _percent(values: Iterable[float | None]) -> list[str]:
    return ["-" if v is None else f"{v:.1f} %" for v in values]


def format_comparison(rows: Sequence[FitRecord]) -> str:
    """The paper's comparison (Tables 2-9 shape) of method reports side by side (each report
    ``CalibrationReport.to_dict()`` as a :class:`daq.store.record.FitRecord`)."""
    names = [r.method for r in rows]
    w = 11
    out = [f"{'':22}" + "".join(n.rjust(w) for n in names)]

    def line(label: str, vals: list[str]) -> None:
        out.append(label.ljust(22) + "".join(v.rjust(w) for v in vals))

    def each(spec: str, value: Callable[[FitRecord], float | int | None]) -> list[str]:
        return ["-" if (v := value(r)) is None else format(v, spec) for r in rows]

    first = rows[0]
    for k, ax in enumerate("xyz"):
        line(f"RMS {ax} nominal (mm)", [_mm(first.rms_nominal_m[k])] * len(rows))
        line(f"RMS {ax} estimated (mm)", [_mm(r.rms_estimated_m[k]) for r in rows])
        line(f"improvement {ax}", _percent(r.improvement_pct[k] for r in rows))
    line("ΣRMS nominal (mm)", [_mm(first.sum_rms_nominal_m)] * len(rows))
    line("ΣRMS estimated (mm)", [_mm(r.sum_rms_estimated_m) for r in rows])
    line("ΣRMS improvement", _percent(r.sum_improvement_pct for r in rows))
    line("held-out ΣRMS (mm)", [_mm(r.holdout_sum_rms_m) for r in rows])
    line("iterations", [str(r.iterations) for r in rows])
    line("converged", ["yes" if r.converged else "no" for r in rows])
    line("optimality gap", each(".1e", lambda r: r.optimality_gap))
    line("volume σ max (mm)", each(".3f", lambda r: None if r.volume_uncertainty_mm is None
                                   else r.volume_uncertainty_mm.max))
    line("evaluations", [str(r.evaluations) for r in rows])
    unit = "mm²" if first.final_cost_unit == "mm^2" else "χ²"
    line(f"final cost ({unit})", each(".5g", lambda r: r.final_cost))
    line("time (ms)", each(".1f", lambda r: None if r.elapsed_s is None else r.elapsed_s * 1e3))
    best = min(rows, key=lambda r: (r.holdout_sum_rms_m is None, r.holdout_sum_rms_m or 0.0,
                                    r.sum_rms_estimated_m or 0.0))
    out.append(f"\n{first.n_poses} poses, parameter set {first.params}; lowest held-out error: {best.method}")
    if first.holdout_sum_rms_m is None:
        out.append("held-out error not available: too few poses for cross-validation")
    return "\n".join(out)


def cmd_compare(args: argparse.Namespace) -> int:
    """Run all five methods on the stored poses and print them side by side."""
    if args.params not in PARAM_SETS:
        raise InputError(f"unknown parameter set {args.params!r} (choose one of {', '.join(PARAM_SETS)})")
    from calibrate.options import FitOptions
    from calibrate.thermal import reference_targets_m
    from daq.cli.progress import terminal_progress
    from daq.nightly.compare import compare_methods
    from daq.nightly.run import MIN_POSES, pose_arrays, session_temperatures_c
    from daq.store.storage import open_store

    settings = _settings(args)
    with open_store(settings.db, create=False) as store:
        poses = store.poses.rows()
        temperatures = session_temperatures_c(store, poses)
    if len(poses) < MIN_POSES:
        raise CalibrationError(f"{len(poses)} poses usable in {settings.db}; comparing methods needs at least {MIN_POSES}")
    counts, targets = pose_arrays(poses, settings.station)
    # the lengths at the reference temperature, as the nightly fit has them
    targets = reference_targets_m(counts, targets, temperatures, settings.station)
    options = FitOptions(param_set=args.params, seed=args.seed, polish=args.polish, weighting=args.weighting,
                         prior=args.prior)
    with terminal_progress(args.json) as bar:
        rows = compare_methods(counts, targets, settings.station, options, progress=bar)
    if args.json:
        print(json.dumps({"format": COMPARE_FORMAT, "n_poses": len(poses), "params": args.params, "seed": args.seed,
                          "methods": rows},
                         allow_nan=False))
    else:
        from daq.store.record import FitRecord

        print(format_comparison([FitRecord.model_validate(r) for r in rows]))
    return 0


# ----------------------------------------------------------------- measure


def _measure_model(args: argparse.Namespace, settings: Settings,
                   client: DaemonClient) -> tuple[np.ndarray, Any, str, EncoderTerms | None]:
    """The active calibration (its parameters, covariance, name and encoder terms), or the nominal arm."""
    import numpy as np

    from calibrate.params import nominal_vector
    from daq.service.requests import StatusRequest
    from daq.store.storage import open_store

    db = args.db
    if db is None:
        db = client.send(StatusRequest()).daemon.db or str(settings.db)
    with open_store(db, create=False) as store:
        cal = store.calibrations.active()
    if cal is None:
        return nominal_vector(settings.station), None, "nominal (no active calibration)", None

    return (np.array(cal.values, dtype=float), cal.record.fit.covariance_matrix, f"calibration {cal.id}",
            cal.record.fit.encoder)


def _reading_counts(reading: Reading | None) -> list[int] | None:
    """The reading's counts, or None when there is none or an encoder reports a bad status."""
    if reading is None or not all(reading.valid):
        return None
    return list(reading.counts)


def _latest_reading(client: DaemonClient) -> Reading | None:
    """The daemon's last reading (with its ``age_s`` and ``stale``), or None before the first."""
    from daq.service.requests import LatestRequest

    try:
        return client.send(LatestRequest()).reading
    except InputError:  # no reading from the board yet
        return None


def stale_measurement(reading: Reading, label: str) -> Measurement:
    """What ``measure`` says of a stale reading: its age and counts, no position (``tip_m`` null)."""
    from daq.nightly.measure import Measurement

    return Measurement(counts=tuple(reading.counts), calibration=label, age_s=reading.age_s, stale=True,
                       fresh_limit_s=reading.fresh_limit_s)


def measure_text(m: Measurement, label: str) -> str:
    """One line of ``armcal measure``: the tip and its ±, or STALE and the reading's age instead."""
    from daq.service.replies import stale_words

    c = m.counts
    if m.stale or m.tip_m is None or m.sigma_m is None:
        return (f"{stale_words(m.age_s)} no position (last counts {' '.join(str(v) for v in c)}; "
                f"{label})")
    t, s = [v * 1e3 for v in m.tip_m], [v * 1e3 for v in m.sigma_m]
    return (f"x {t[0]:9.3f} ± {s[0]:.3f}  y {t[1]:9.3f} ± {s[1]:.3f}  z {t[2]:9.3f} ± {s[2]:.3f} mm"
            f"  (counts {c[0]} {c[1]} {c[2]}; {label}; reading {m.age_s:.2f} s old)")


def cmd_measure(args: argparse.Namespace) -> int:
    """Show the live tip position with the active calibration and its uncertainty.

    Ctrl-C ends the live display (exit 0).
    """
    try:
        return _measure(args)
    except KeyboardInterrupt:
        if not args.once:
            print(flush=True)
            return 0
        raise


def _measure(args: argparse.Namespace) -> int:
    from daq.nightly.measure import measurement
    from daq.service.ipc import DaemonClient
    from daq.service.replies import is_stale, stale_words

    settings = _settings(args)
    with DaemonClient(settings.socket) as client:
        params, cov, label, encoder = _measure_model(args, settings, client)
        live = sys.stdout.isatty() and not args.once and not args.json
        waiting_since = time.monotonic()
        while True:
            reading = _latest_reading(client)
            counts = _reading_counts(reading)
            if counts is None or reading is None:
                if args.once and time.monotonic() - waiting_since > MEASURE_WAIT_S:
                    raise InputError(
                        f"the daemon has had no valid reading for {MEASURE_WAIT_S:g} s "
                        "(board not streaming, or an encoder reports a bad status)"
                    )
                time.sleep(0.1)
                continue
            age_s = reading.age_s
            if reading.stale if reading.stale is not None else is_stale(age_s, settings.reading_fresh_s):
                if args.once and time.monotonic() - waiting_since <= MEASURE_WAIT_S:
                    time.sleep(0.1)  # a fresh reading may follow (a board reset): wait for it a while
                    continue
                m = stale_measurement(reading, label)
            else:
                waiting_since = time.monotonic()
                m = replace(measurement(counts, params, cov, settings.station, label, encoder), age_s=age_s,
                            stale=False, fresh_limit_s=settings.reading_fresh_s if reading.fresh_limit_s is None
                            else reading.fresh_limit_s)
            if args.json:
                print(json.dumps({"format": MEASURE_FORMAT, **m.to_dict()}, allow_nan=False), flush=True)
            else:
                text = measure_text(m, label)
                print(("\r" + text + "\x1b[K") if live else text, end="" if live else "\n", flush=True)
            if args.once:
                if m.stale:
                    limit = m.fresh_limit_s or settings.reading_fresh_s
                    raise TransportError(
                        f"no position measured: {stale_words(age_s)} (the daemon's last reading is older "
                        f"than the freshness limit of {float(limit):g} s, reading_fresh_s; see armcal status)")
                return 0
            time.sleep(0.2 if live else 1.0)


# ---------------------------------------------------------------- register


def register(subparsers: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Add the history, export, report, compare and measure commands."""
    _register_history(subparsers, common)
    _register_outputs(subparsers, common)


def _register_history(subparsers: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """calibrations, activate, release: which calibration is in service, and who put it there."""
    p = subparsers.add_parser("calibrations", parents=[common], help="list the stored calibrations",
                              description="List every stored calibration, oldest first: when, method, "
                              "parameter set, poses, in-sample and held-out ΣRMS, which is active and why "
                              "each was or was not promoted.")
    p.add_argument("--db", metavar="DB", help=DB_HELP)
    p.add_argument("--json", action="store_true", help="print a JSON array")
    p.set_defaults(func=cmd_calibrations)

    p = subparsers.add_parser("activate", parents=[common], help="make a stored calibration the active one",
                              description="Roll back (or forward) to a stored calibration: it becomes the "
                              "one predict, measure and capture use.")
    p.add_argument("id", type=id_arg, metavar="ID", help="calibration id (see armcal calibrations)")
    p.add_argument("--db", metavar="DB", help=DB_HELP)
    p.add_argument("--reason", help="why (kept in the activation history)")
    p.set_defaults(func=cmd_activate)

    p = subparsers.add_parser("release", parents=[common], help="a person puts a calibration in service (or revokes it)",
                              description="Release a stored calibration: it becomes the active one, with who "
                              "released it and when (armcal calibrations shows both; the certificate says so). "
                              "With --revoke, withdraw a calibration (default: the active one): the one active "
                              "before it comes back, or the nominal arm. Each is a row of the audit trail. A "
                              "calibration that did not converge, or whose latest verification failed, is not "
                              "released; one fitted with poses excluded since needs --reason; a revoked one goes "
                              "back into service by a new fit, or by --override-revocation with --reason.")
    p.add_argument("id", type=id_arg, nargs="?", metavar="ID", help="calibration id (see armcal calibrations)")
    p.add_argument("--by", required=True, type=person_arg, metavar="NAME", help="who releases (or revokes)")
    p.add_argument("--reason", metavar="TEXT", help="why (kept in the audit trail; needed with --revoke)")
    p.add_argument("--revoke", action="store_true", help="withdraw the calibration instead of releasing it")
    p.add_argument("--override-revocation", action="store_true",
                   help="release a revoked calibration again (needs --reason; audited with the revocation it "
                        "overrides): otherwise a revoked calibration goes back into service by a new fit")
    p.add_argument("--db", metavar="DB", help=DB_HELP)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_release)


def _register_outputs(subparsers: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """export, report, compare, measure: what a calibration gives."""
    p = subparsers.add_parser("export", parents=[common], help="write a calibration's parameters (JSON or CSV)",
                              description="Write the parameters of a calibration (default: the active one) "
                              "with their units, nominal values, standard errors and identifiability.")
    p.add_argument("id", type=id_arg, nargs="?", metavar="ID", help="calibration id (default: the active one)")
    p.add_argument("--db", metavar="DB", help=DB_HELP)
    p.add_argument("--format", choices=EXPORT_FORMATS, default="json", help="json (default) or csv")
    p.add_argument("--out", metavar="FILE",
                   help="write to FILE instead of stdout (never over a database; a replaced file keeps its mode)")
    p.set_defaults(func=cmd_export)

    p = subparsers.add_parser("report", parents=[common], help="write the HTML report with plots",
                              description="Write DIR/index.html (self-contained, prints cleanly) and its PNG plots: a "
                              "calibration certificate with traceability (armcal version, station configuration "
                              "and its SHA-256, board, operators, capture dates, poses used and excluded, fit "
                              "date), the verification against the MPEs, the predicted uncertainty (k = 2) over "
                              "the plate, the comparison with the calibration it replaced, the parameter table "
                              "with correlations; and per-pose error per axis, best cost per iteration, plate map "
                              "of residuals.")
    p.add_argument("id", type=id_arg, nargs="?", metavar="ID", help="calibration id (default: the active one)")
    p.add_argument("--db", metavar="DB", help=DB_HELP)
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (created if missing)")
    p.add_argument("--no-compare", action="store_true",
                   help="draw only stored runs in the convergence plot (by default each method without a "
                   "stored run on the same poses is fitted for the plot, about a second, not stored)")
    p.set_defaults(func=cmd_report)

    p = subparsers.add_parser("compare", parents=[common], help="run all five methods on the stored poses",
                              description="Fit the stored poses with lm, pso, ga, qpso and sapso and print "
                              "the comparison: RMS per axis nominal vs estimated, ΣRMS, improvement, "
                              "held-out error, iterations, final cost and time. Nothing is stored.")
    p.add_argument("--db", metavar="DB", help=DB_HELP)
    p.add_argument("--params", default="full", metavar="|".join(PARAM_SETS), help="parameter set (default full)")
    p.add_argument("--seed", type=seed_arg, default=0, metavar="N", help="random seed (default 0)")
    p.add_argument("--polish", action="store_true", help="finish each swarm or genetic fit with lm")
    add_model_options(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_compare)

    p = subparsers.add_parser("measure", parents=[common], help="live tip position with the active calibration",
                              description="Read the latest encoder counts from the daemon and show the tip "
                              "position with the active calibration and its 1-sigma uncertainty per axis "
                              "(the calibration's covariance, or before any calibration the station's "
                              "tolerances, and ±half-count quantisation).")
    p.add_argument("--socket", metavar="PATH", help="daemon socket (default: $ARMCAL_SOCKET or the runtime dir)")
    p.add_argument("--db", metavar="DB", help="database with the active calibration (default: the daemon's)")
    p.add_argument("--once", action="store_true", help="one reading, then exit")
    p.add_argument("--json", action="store_true", help="JSON lines (one object with --once)")
    p.set_defaults(func=cmd_measure)
