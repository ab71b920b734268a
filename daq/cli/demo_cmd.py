"""``armcal demo``: the whole station job on this machine, with nothing configured.

It starts the simulated ENC3 board on a pty (an arm with manufacturing
errors the software does not know), runs the daemon (``armcal serve`` in a
subprocess) on a temporary database and socket, moves the simulated arm
through a capture plan as an operator would (both elbows, three plate
heights) through the simulator's control socket, captures each pose through
the daemon's socket as ``armcal capture --hole`` does, runs the nightly
calibration (:func:`daq.nightly.run.calibrate_and_promote`, the code path of
``armcal calibrate``), prints nominal against calibrated error, captures the
capture session's verification plan (as ``armcal capture --verify``), runs
``armcal verify`` on the nominal and the calibrated arm and prints both side
by side (E max, L max, passed), runs the five
methods on the captured poses and prints them side by side (``armcal
compare``), writes the report (its convergence plot shows every method's best
cost per iteration), and shuts everything down.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

from calibrate.errors import ArmcalError, InputError, TransportError
from daq.numbers import seed_arg

if TYPE_CHECKING:
    import numpy as np

    from calibrate.station import StationConfig
    from daq.nightly.run import NightlyResult
    from daq.settings import Settings
    from daq.store.record import FitRecord

DEFAULT_OUT = "armcal-demo-report"
DEMO_TEMPERATURE_C = 20.0
"""The simulated room's temperature, stored with the demo's sessions."""
POSES = 36
QUICK_POSES = 24
VALIDATION_POSES = 60
DAEMON_START_TIMEOUT_S = 30.0


def _say(stream: TextIO, text: str = "") -> None:
    stream.write(text + "\n")
    stream.flush()


# Run before ``armcal serve`` replaces it: the daemon gets SIGTERM when the
# demo dies, even by SIGKILL (Linux's PR_SET_PDEATHSIG, kept across exec), so
# it never outlives the board it reads and reopens a link nobody serves.
_DIE_WITH_PARENT = (
    "import ctypes, os, signal, sys\n"
    "prctl = getattr(ctypes.CDLL(None), 'prctl', None)\n"
    "if prctl is not None:\n"
    "    prctl(1, signal.SIGTERM)\n"
    "if os.getppid() != int(sys.argv[1]):\n"
    "    sys.exit(1)\n"
    "os.execv(sys.executable, [sys.executable, *sys.argv[2:]])\n"
)


def _start_daemon(tmp: Path, link: str, db: Path, sock: Path, settle_s: float) -> tuple[subprocess.Popen, Path]:
    """``armcal serve`` in a subprocess; returns it once its socket answers."""
    from daq.service.ipc import DaemonClient
    from daq.service.requests import StatusRequest

    cfg = tmp / "armcal.toml"
    cfg.write_text(f"[armcal]\nsettle_s = {settle_s}\nsettle_timeout_s = 10.0\n")
    log_path = tmp / "daemon.log"
    env = {k: v for k, v in os.environ.items() if not k.startswith("ARMCAL_")}
    env["PYTHONUNBUFFERED"] = "1"
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(
            [sys.executable, "-c", _DIE_WITH_PARENT, str(os.getpid()), "-m", "daq", "serve", "--config", str(cfg), "--port", link, "--db", str(db),
             "--socket", str(sock), "--operator", "demo"],
            stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True,
        )
    deadline = time.monotonic() + DAEMON_START_TIMEOUT_S
    while True:
        if proc.poll() is not None:
            tail = log_path.read_text(errors="replace").strip().splitlines()[-3:]
            raise TransportError("the demo daemon exited at start: " + " | ".join(tail))
        try:
            with DaemonClient(sock, timeout_s=2.0) as client:
                client.send(StatusRequest())
            return proc, log_path
        except ArmcalError:
            if time.monotonic() > deadline:
                _stop_daemon(proc)
                raise TransportError(f"the demo daemon did not answer within {DAEMON_START_TIMEOUT_S:g} s") from None
            time.sleep(0.1)


def _stop_daemon(proc: subprocess.Popen) -> int | None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5.0)
    return proc.returncode


def _capture_all(client, ctl: Path, plan, stream: TextIO, live: bool,
                 purpose: str | None = None) -> tuple[int, list[str]]:
    """Move the simulated arm to each planned hole and capture it; (stored, refusals)."""
    from calibrate.errors import CaptureRefused
    from daq.service.requests import CaptureRequest, checked
    from firmware_sim.control import send

    stored, refused = 0, []
    for k, (hole, height, elbow) in enumerate(plan, start=1):
        reply = send(ctl, {"cmd": "pose", "hole": hole, "height_mm": height, "elbow": elbow})
        if not reply.get("ok"):
            refused.append(f"{hole} @ {height:g} mm {elbow}: simulator: {reply.get('error')}")
            continue
        try:
            res = client.send(checked(CaptureRequest, hole=hole, height_mm=float(height), elbow=elbow,
                                      operator="demo", purpose=purpose, temperature_c=DEMO_TEMPERATURE_C),
                              timeout_s=30.0)
        except CaptureRefused as err:
            refused.append(f"{hole} @ {height:g} mm {elbow}: {err}")
            if not live:
                _say(stream, f"  pose {k:2}/{len(plan)} {hole:>3} @ {height:2g} mm, elbow {elbow:<4}: refused: {err}")
            continue
        stored += 1
        pose = res.pose
        kind = "verification pose" if purpose == "verification" else "pose"
        text = (f"  {kind} {k:2}/{len(plan)} {hole:>3} @ {height:2g} mm, elbow {elbow:<4}: stored as pose "
                f"{pose.id}, counts {pose.count1:4} {pose.count2:4} {pose.count3:4}, "
                f"{res.distance_mm:.1f} mm from the hole ({res.model} model)")
        if live:
            stream.write("\r" + text + "\x1b[K")
            stream.flush()
        else:
            _say(stream, text)
    if live:
        stream.write("\r\x1b[K")
    return stored, refused


def _validation(true_params, cal_values, station, seed: int) -> dict[str, np.ndarray]:
    """Error on fresh simulated poses (never captured) with nominal and calibrated parameters."""
    import numpy as np

    from calibrate.metrics import evaluate_params
    from calibrate.params import nominal_vector
    from calibrate.simulate import capture_plan, simulate_poses

    rng = np.random.default_rng([seed, 99])
    plan = capture_plan(station, VALIDATION_POSES, rng)
    counts, targets = simulate_poses(true_params, station, plan, rng)
    out = {}
    for name, p in (("nominal", nominal_vector(station)), ("calibrated", np.asarray(cal_values))):
        out[name] = evaluate_params(p, counts, targets, station)["rms_m"]
    return out


def format_comparison(fit: FitRecord, validation: dict[str, np.ndarray] | None) -> str:
    """Nominal against calibrated error per axis, in mm, in-sample, held out and on fresh poses."""
    import numpy as np

    rn = np.array(fit.rms_nominal_m, dtype=float) * 1e3
    re_ = np.array(fit.rms_estimated_m, dtype=float) * 1e3
    lines = [f"{'error (mm)':34}{'x':>8}{'y':>8}{'z':>8}{'ΣRMS':>9}"]

    def row(label, v):
        lines.append(f"{label:34}" + "".join(f"{x:8.3f}" for x in v) + f"{np.linalg.norm(v):9.3f}")

    row("nominal arm, captured poses", rn)
    row("calibrated, captured poses", re_)
    ho = fit.holdout_sum_rms_m
    lines.append(f"{'calibrated, held out (cross-val.)':34}{'':24}"
                 + (f"{ho * 1e3:9.3f}" if ho is not None else "      n/a"))
    if validation is not None:
        row(f"nominal arm, {VALIDATION_POSES} fresh poses", validation["nominal"] * 1e3)
        row(f"calibrated, {VALIDATION_POSES} fresh poses", validation["calibrated"] * 1e3)
    imp = fit.sum_improvement_pct
    if imp is not None and not fit.implausible:
        lines.append(f"ΣRMS improvement on the captured poses: {imp:.1f} %")
    vol = fit.volume_uncertainty_mm
    if vol is not None and vol.max is not None and vol.mean is not None:
        lines.append(f"predicted tip uncertainty over the working volume (1 sigma, every hole, height and "
                     f"elbow): max {vol.max:.3f} mm, mean {vol.mean:.3f} mm")
    return "\n".join(lines)


def format_verification_table(nominal: dict, calibrated: dict) -> str:
    """``armcal verify`` of the nominal and the calibrated arm side by side."""
    mpe = nominal["mpe"]
    lines = [f"verification on {nominal['n_points']} verification points (armcal verify; MPE_E = "
             f"{mpe['length_a_mm']:g} mm + L/{mpe['length_k']:g}, MPE_L = {mpe['articulation_mm']:g} mm):",
             f"{'':26}{'nominal':>12}{'calibrated':>12}"]

    def fig(r: dict, part: str, key: str) -> str:
        v = r[part][key]
        return "-" if v is None else f"{v:.3f}"

    lines.append(f"{'E max (mm)':26}{fig(nominal, 'length', 'e_max_mm'):>12}{fig(calibrated, 'length', 'e_max_mm'):>12}")
    lines.append(f"{'E RMS (mm)':26}{fig(nominal, 'length', 'e_rms_mm'):>12}{fig(calibrated, 'length', 'e_rms_mm'):>12}")
    lines.append(f"{'L max (mm)':26}{fig(nominal, 'articulation', 'l_max_mm'):>12}"
                 f"{fig(calibrated, 'articulation', 'l_max_mm'):>12}")
    lines.append(f"{'passed':26}{'yes' if nominal['passed'] else 'no':>12}{'yes' if calibrated['passed'] else 'no':>12}")
    lines.append(f"({nominal['length']['n_pairs']} lengths, {nominal['articulation']['n_locations']} locations "
                 "each in both elbows)")
    return "\n".join(lines)


def _open_console(tmp: Path, db: Path, sock: Path, ctl: Path, stream: TextIO) -> None:
    """``armcal web`` on the demo's station until Ctrl-C (or SIGTERM); prints its URL."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("ARMCAL_")}
    env["PYTHONUNBUFFERED"] = "1"
    proc = subprocess.Popen(
        [sys.executable, "-c", _DIE_WITH_PARENT, str(os.getpid()), "-m", "daq", "web", "--config",
         str(tmp / "armcal.toml"), "--socket", str(sock), "--db", str(db), "--port", "0"],
        stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=None, env=env, text=True)
    try:
        assert proc.stdout is not None
        url = proc.stdout.readline().strip()
        if not url.startswith("http"):
            raise TransportError(f"the web console did not start (exit {proc.wait(timeout=10)})")
        _say(stream)
        _say(stream, f"console: {url}")
        _say(stream, f"  the station stays open: move the simulated arm with "
                     f"'armcal sim-ctl --control {ctl} pose C7 40 up'; Ctrl-C stops everything")
        try:
            proc.wait()
        except KeyboardInterrupt:
            _say(stream)
    finally:
        _stop_daemon(proc)
        if proc.stdout is not None:
            proc.stdout.close()


@dataclass(frozen=True)
class _DemoRun:
    """What every step of the demo shares: where it speaks, its seed and size, its station."""

    stream: TextIO
    live: bool  # the stream is a terminal: progress is drawn
    seed: int
    quick: bool
    station: StationConfig
    settings: Settings
    control: Path  # the simulated board's control socket


def run_demo(out_dir: str | Path = DEFAULT_OUT, seed: int = 0, quick: bool = False,
             stream: TextIO | None = None, web: bool = False) -> int:
    """Run the demo; returns the exit code (that of the nightly calibration).

    ``web``: once the report is written, keep the station (board, daemon,
    database) open with the web console in front of it until interrupted.
    """
    from daq.settings import Settings
    from firmware_sim.api import BoardSpec
    from firmware_sim.board import SimulatedBoard

    stream = stream or sys.stdout
    t0 = time.monotonic()
    out = Path(out_dir)
    try:  # refuse an unwritable report directory before doing the work
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".armcal-demo-"):
            pass
    except OSError as err:
        raise InputError(f"cannot write the report into {out}: {err.strerror or err}") from err
    tmp = Path(tempfile.mkdtemp(prefix="armcal-demo-"))
    db, sock, ctl = tmp / "armcal.sqlite", tmp / "armcal.sock", tmp / "sim.sock"
    # the built-in station, whatever $ARMCAL_CONFIG says: the daemon below runs without it too
    settings = Settings(db=db, socket=sock)
    run = _DemoRun(stream, stream.isatty(), seed, quick, _demo_station(settings, seed), settings, ctl)
    board = SimulatedBoard(BoardSpec(station=run.station, seed=seed), link=tmp / "enc3", control=ctl)
    proc = None
    try:
        board.start()
        _say(stream, f"simulated ENC3 board on {board.device} (link {board.link}), an arm with unknown "
                     f"manufacturing errors (seed {seed})")
        proc, _log_path = _start_daemon(tmp, str(board.link), db, sock, settle_s=0.25 if quick else 0.3)
        _say(stream, f"daemon (armcal serve, pid {proc.pid}) on {sock}, database {db}")
        _capture_demo(run, sock)
        res = _calibrate_and_report(run, board.true_params, out)
        if web:
            _open_console(tmp, db, sock, ctl, stream)
    finally:
        code = _stop_daemon(proc) if proc is not None else None
        board.stop()
        shutil.rmtree(tmp, ignore_errors=True)
    if code not in (0, None):
        _say(stream, f"warning: the daemon exited with code {code}")
    _say(stream, f"done in {time.monotonic() - t0:.1f} s; board and daemon stopped, temporary files removed")
    return res.exit_code


def _demo_station(settings: Settings, seed: int) -> StationConfig:
    """What the certificate names: the demo's own, simulated station (the arm model is the built-in one)."""
    from calibrate.station import GaugeBlocks, StationIdentity

    return settings.station.model_copy(update={
        "identity": StationIdentity(lab="armcal demo (simulated station)", arm_model="simulated three-joint arm",
                                    arm_serial=f"SIM-ARM-seed-{seed}"),
        "plate": settings.station.plate.model_copy(update={"id": "simulated plate", "certificate": "none (simulated)"}),
        "gauge_blocks": GaugeBlocks(id="simulated gauge blocks", certificate="none (simulated)"),
    })


def _capture_demo(run: _DemoRun, sock: Path) -> None:
    """Capture the calibration poses, then the verification plan, through the daemon."""
    import numpy as np

    from calibrate.simulate import capture_plan
    from daq.service.capture import verification_plan
    from daq.service.ipc import DaemonClient

    stream, station = run.stream, run.station
    n = QUICK_POSES if run.quick else POSES
    plan = capture_plan(station, n, np.random.default_rng([run.seed, 7]))
    _say(stream, f"capturing {n} poses: both elbows, plate heights "
                 f"{', '.join(f'{h:g}' for h in station.plate.heights_mm)} mm")
    t_cap = time.monotonic()
    vplan = [(s.hole, s.height_mm, s.elbow) for s in verification_plan(station)]
    with DaemonClient(sock, timeout_s=10.0) as client:
        stored, refused = _capture_all(client, run.control, plan, stream, run.live)
        _say(stream, f"captured {stored} poses in {time.monotonic() - t_cap:.1f} s"
                     + (f"; {len(refused)} refused: " + "; ".join(refused) if refused else ""))
        _say(stream, f"capturing the verification plan: {len(vplan)} verification poses (corners at the "
                     "lowest and highest plate, long diagonals, centre and edges; both elbows)")
        t_cap = time.monotonic()
        vstored, vrefused = _capture_all(client, run.control, vplan, stream, run.live, purpose="verification")
    _say(stream, f"captured {vstored} verification poses in {time.monotonic() - t_cap:.1f} s"
                 + (f"; {len(vrefused)} refused: " + "; ".join(vrefused) if vrefused else ""))


def _calibrate_and_report(run: _DemoRun, true_params: np.ndarray, out: Path) -> NightlyResult:
    """The nightly calibration, the verification of both arms, the five methods and the certificate."""
    from calibrate.options import FitOptions
    from daq.cli.nightly_cmds import format_comparison as format_method_comparison
    from daq.cli.progress import TerminalProgress
    from daq.nightly.compare import OtherMethods, compare_methods
    from daq.nightly.publish import build_report
    from daq.nightly.run import NightlyOptions, calibrate_and_promote, pose_arrays
    from daq.nightly.verify import verify_calibration
    from daq.store.record import FitRecord
    from daq.store.storage import open_store

    stream, station, settings, seed = run.stream, run.station, run.settings, run.seed
    _say(stream, "nightly calibration (lm, full parameter set, promotion auto):")
    with open_store(settings.db) as store:
        res = calibrate_and_promote(store, station, FitOptions(seed=seed),
                                    options=NightlyOptions(verification_mpe=settings.verification))
        cal = store.calibrations.get(res.calibration_id)
        _say(stream, "  " + res.log_line())
        _say(stream)
        _say(stream, format_comparison(res.record.fit, _validation(true_params, cal.values, station, seed)))
        for note in res.record.fit.notes:
            _say(stream, f"note: {note}")
        _say(stream)
        mpe = settings.verification
        v_nom = verify_calibration(store, station, mpe, None).to_dict(include_pairs=False)
        v_cal = verify_calibration(store, station, mpe, cal).to_dict(include_pairs=False)
        _say(stream, format_verification_table(v_nom, v_cal))
        _say(stream)
        _say(stream, "the five methods on the same poses (armcal compare; the paper's Tables 2-9):")
        counts, targets = pose_arrays([store.poses.get(pid) for pid in cal.pose_ids])
        with TerminalProgress(enabled=run.live) as bar:  # on stderr, while the demo speaks on a terminal
            rows = compare_methods(counts, targets, station, FitOptions(param_set=cal.param_set, seed=seed),
                                   progress=bar)
        _say(stream, format_method_comparison([FitRecord.model_validate(r) for r in rows]))
        published = build_report(store, cal, settings, out,
                                 OtherMethods(fitted={r["method"]: r["history"] for r in rows}), simulated=True)
    _say(stream)
    _say(stream, f"report: {published.files[0]} ({published.certificate_words}, marked SIMULATED)")
    return res


def cmd_demo(args: argparse.Namespace) -> int:
    """Run the whole job on a simulated board."""
    if getattr(args, "config", None):
        raise InputError("armcal demo runs on the built-in station with nothing configured; "
                         "--config is not used (drop it)")
    def stop(signum, frame):  # unwind, so that the daemon and the board are stopped
        raise SystemExit(128 + signum)

    in_main = threading.current_thread() is threading.main_thread()
    handled = (signal.SIGTERM, signal.SIGHUP) if in_main else ()
    previous = [signal.signal(sig, stop) for sig in handled]
    try:
        return run_demo(args.out, args.seed, args.quick, web=args.web)
    finally:
        for sig, handler in zip(handled, previous):
            signal.signal(sig, handler)


def register(subparsers: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Add ``demo`` to the ``armcal`` parser."""
    p = subparsers.add_parser(
        "demo", parents=[common], help="run the whole job on a simulated board (nothing to configure)",
        description="Start a simulated board and the daemon on a temporary database, capture a plan of "
        "poses and a verification plan through the daemon, run the nightly calibration, print nominal "
        "against calibrated error, verify both (E max, L max, passed) and print the five methods side by side, and write the HTML report. Everything is stopped and removed afterwards, except the report.",
    )
    p.add_argument("--out", default=DEFAULT_OUT, metavar="DIR", help=f"report directory (default ./{DEFAULT_OUT})")
    p.add_argument("--seed", type=seed_arg, default=0, metavar="N", help="seed of the simulated arm (default 0)")
    p.add_argument("--quick", action="store_true", help=f"{QUICK_POSES} poses instead of {POSES}")
    p.add_argument("--web", action="store_true",
                   help="afterwards keep the station open with the web console (armcal web) and print its "
                        "URL; Ctrl-C stops everything")
    p.set_defaults(func=cmd_demo)
