"""``armcal serve``, ``armcal capture`` and ``armcal status``.

``serve`` runs the acquisition daemon in the foreground (systemd runs it as
``Type=notify``); ``capture`` and ``status`` talk to it over its socket.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import TYPE_CHECKING

from calibrate.errors import CaptureRefused, InputError, Refusal
from calibrate.readiness import calibration_readiness
from daq.cli.options import DB_HELP
from daq.cli.remedies import worded
from daq.display import shown
from daq.numbers import float_arg, int_arg, temperature_arg

if TYPE_CHECKING:
    from daq.service.replies import BoardStatus, StatusReply
    from daq.service.requests import CaptureRequest, SeatRequest
    from daq.settings import Settings


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("serve", parents=[common], help="run the acquisition daemon (owns the board)",
                       description="Open the board, stream, and serve capture clients on a local socket.")
    p.add_argument("--port", help="the board: device path, /dev/serial/by-id/... or a pyserial URL ($ARMCAL_PORT)")
    p.add_argument("--db", metavar="DB", help=DB_HELP)
    p.add_argument("--socket", metavar="PATH", help="the daemon's Unix socket ($ARMCAL_SOCKET)")
    p.add_argument("--rate", type=int_arg, metavar="HZ", help="streaming rate ($ARMCAL_RATE_HZ, default 100)")
    p.add_argument("--operator", help="operator of the first capture session")
    p.add_argument("--settle-window", type=float_arg, metavar="S", dest="settle_s",
                   help="seconds the arm must be still for a capture ('settle_s', default 0.3)")
    p.add_argument("--settle-tolerance", type=int_arg, metavar="COUNTS", dest="settle_tolerance_counts",
                   help="largest spread of a joint's counts inside the settle window "
                        "('settle_tolerance_counts', default 1)")
    p.add_argument("--settle-timeout", type=float_arg, metavar="S", dest="settle_timeout_s",
                   help="how long a capture waits for the arm to settle ('settle_timeout_s', default 10)")
    p.add_argument("--verbose", action="store_true", help="log debug lines too")
    p.set_defaults(func=cmd_serve)

    c = sub.add_parser("capture", parents=[common], help="capture tagged poses through the daemon",
                       description="Without --hole: an interactive session at the arm. With --hole and "
                                   "--height: one capture for scripts (exit 0 when stored).")
    c.add_argument("--socket", metavar="PATH", help="the daemon's socket ($ARMCAL_SOCKET)")
    c.add_argument("--operator", help="who is capturing (recorded with the session)")
    c.add_argument("--hole", help="plate hole, like C7")
    c.add_argument("--height", type=float_arg, metavar="MM", help="plate height in mm (0, 40 or 80)")
    c.add_argument("--elbow", choices=("up", "down"), help="elbow configuration (default: read from the arm)")
    c.add_argument("--force", action="store_true",
                   help="store the pose even though it does not match the named hole (recorded as forced)")
    c.add_argument("--note", help="free text stored with the pose")
    c.add_argument("--verify", action="store_true",
                   help="store verification poses (checked by armcal verify, never used by a fit); "
                        "interactive: the session starts in verify mode")
    c.add_argument("--temperature-c", type=temperature_arg, metavar="C", dest="temperature_c",
                   help="the temperature at the arm, °C, stored with the session (default: temperature_c of "
                        "[station.environment]); another than the session's starts a new session, and one "
                        "outside allowed_temperature_c is stored with a warning (and on the certificate)")
    c.add_argument("--artefact", metavar="NAME",
                   help="with --verify: a seating in one end of this bar of [[artefacts]] (with --position and "
                        "--end; instead of --hole): the bar's length test (docs/verification.md)")
    c.add_argument("--position", metavar="P", help="the bar's position, P1 .. P7 (with --artefact)")
    c.add_argument("--end", choices=("A", "B"), help="which end of the bar the tip is in (with --artefact)")
    c.add_argument("--json", action="store_true", help="print the stored pose as JSON")
    c.set_defaults(func=cmd_capture)

    s = sub.add_parser("status", parents=[common], help="daemon and board health, poses, active calibration")
    s.add_argument("--socket", metavar="PATH", help="the daemon's socket ($ARMCAL_SOCKET)")
    s.add_argument("--json", action="store_true", help="print the status as JSON")
    s.set_defaults(func=cmd_status)


def cmd_serve(args: argparse.Namespace) -> int:
    import logging

    from daq.service.daemon import Daemon, configure_logging
    from daq.settings import load_settings

    settings = load_settings(args.config, db=args.db, socket=args.socket, port=args.port, rate_hz=args.rate,
                             settle_s=args.settle_s, settle_tolerance_counts=args.settle_tolerance_counts,
                             settle_timeout_s=args.settle_timeout_s)
    configure_logging(level=logging.DEBUG if args.verbose else logging.INFO)
    missing = port_missing(settings.port)
    if missing:
        # one journal line, and an exit status the unit does not restart on (RestartPreventExitStatus=78)
        print(f"armcal serve: error: {missing} (exit {PORT_MISSING_EXIT}: the unit is not restarted for it)",
              file=sys.stderr)
        return PORT_MISSING_EXIT
    return Daemon(settings, operator=args.operator).run()


PORT_MISSING_EXIT = 78  # EX_CONFIG: the unit's RestartPreventExitStatus=
"""Exit status of ``armcal serve`` when the board's port is not configured or not there."""


def port_missing(port: str | None) -> str | None:
    """Why the daemon cannot start on ``port`` before it tries, or None.

    A device path that does not exist (the board unplugged, a wrong by-id
    link) is told at once; a pyserial URL (``socket://``, ``rfc2217://``) is
    left to the driver.
    """
    from daq.settings import config_path_in_use

    if not port:
        where = config_path_in_use() or "/etc/armcal/armcal.toml"
        return f"no board port: give --port, ARMCAL_PORT or 'port' in the [armcal] table of {where} ('armcal ports' lists the boards)"
    if "://" in port or port.startswith("loop:"):
        return None
    if not os.path.exists(port):
        return (f"the board's port {port} does not exist: plug the board in (or fix 'port'; 'armcal ports' "
                f"lists the boards), then start the daemon again")
    return None


def cmd_capture(args: argparse.Namespace) -> int:
    from daq.service.requests import CaptureRequest, checked
    from daq.settings import load_settings

    settings = load_settings(args.config, socket=args.socket)
    if args.artefact is not None or args.position is not None or args.end is not None:
        return _send_capture(args, settings, _seat_request(args, settings))
    if args.hole is None:
        if args.height is not None or args.elbow or args.force:
            raise InputError("--height, --elbow and --force need --hole")
        from daq.cli.capture_session import run_session

        return run_session(settings, operator=args.operator, verify=args.verify, temperature_c=args.temperature_c)
    if args.height is None:
        raise InputError("--hole needs --height (plate height in mm, like 40)")
    req = checked(CaptureRequest, hole=args.hole, height_mm=args.height, elbow=args.elbow, operator=args.operator,
                  force=args.force, note=args.note, purpose="verification" if args.verify else None,
                  temperature_c=args.temperature_c)
    return _send_capture(args, settings, req)


def _seat_request(args: argparse.Namespace, settings: Settings) -> SeatRequest:
    """The daemon's ``seat`` request of ``--artefact NAME --position P --end A|B`` (checked here first:
    the artefact configured, the position one the bar fits)."""
    from daq.service.capture import seat_target
    from daq.service.requests import SeatRequest, checked
    from daq.settings import artefact_named

    if args.artefact is None or args.position is None or args.end is None:
        raise InputError("a bar seating needs --artefact NAME, --position P and --end A|B")
    if not args.verify:
        raise InputError("a bar seating is a verification pose: give --verify with --artefact")
    if args.hole is not None or args.height is not None:
        raise InputError("--artefact takes the place of --hole and --height: give one or the other")
    seat_target(settings.station, artefact_named(settings, args.artefact), args.position, args.end)
    return checked(SeatRequest, artefact=args.artefact, position=args.position.strip().upper(), end=args.end,
                   elbow=args.elbow, operator=args.operator, force=args.force, note=args.note,
                   temperature_c=args.temperature_c)


def _send_capture(args: argparse.Namespace, settings: Settings, req: CaptureRequest | SeatRequest) -> int:
    """Send one capture (a hole's or a bar's seating) and print what was stored."""
    from daq.cli.pose_text import describe_pose, duplicate_refusal
    from daq.service.ipc import DaemonClient

    with DaemonClient(settings.socket) as client:
        try:
            reply = client.send(req, timeout_s=settings.settle_timeout_s + 15.0)
        except CaptureRefused as err:
            duplicate = err.refusal is Refusal.DUPLICATE
            message = duplicate_refusal(err, "give --force") if duplicate else worded(err)
            if args.json:
                # one key a fact: the code a program decides by, and the sentence a person reads
                facts = {k: v for k, v in err.detail.items() if k != "reason"}
                print(json.dumps({"format": CAPTURE_FORMAT, "stored": False, "refusal": err.detail.get("reason"),
                                  "reason": message, "remedy": err.remedy, **facts}))
            if duplicate:
                raise CaptureRefused(message, err.detail) from None
            raise
    if args.json:
        print(json.dumps({"format": CAPTURE_FORMAT, "stored": True, **reply.model_dump(mode="json")}))
    else:
        print(describe_pose(reply))
    if reply.temperature_warning:
        print(f"armcal capture: warning: {reply.temperature_warning}: the certificate will say so",
              file=sys.stderr)
    return 0


CAPTURE_FORMAT = 2
"""The ``format`` of ``armcal capture --hole ... --json`` (docs/cli.md lists its keys)."""
STATUS_FORMAT = 1
"""The ``format`` of ``armcal status --json``."""


def _reading_age_text(board: BoardStatus) -> str:
    """The last reading's age, and STALE when it is older than the station's freshness limit."""
    from daq.service.replies import stale_words

    age = board.last_reading_age_s
    if age is None:
        return ", no reading yet"
    if board.last_reading_stale:
        return f", last reading {stale_words(float(age))}"
    return f", last reading {float(age):.2f} s ago"


def format_status(st: StatusReply) -> str:
    """The status as a few human lines (every name and label shown with control characters escaped)."""
    d, b, p, c = st.daemon, st.board, st.poses, st.calibration
    info = {k: shown(v) for k, v in b.info.items()}
    counters = shown(", ".join(f"{k} {v}" for k, v in b.stats.items() if not isinstance(v, dict)), 2000)
    lines = [
        f"daemon: pid {d.pid}, up {d.uptime_s:.0f} s, socket {shown(d.socket, 1000)}, "
        f"{d.clients} client(s), {d.dropped_events} stream event(s) dropped",
        f"board: {'connected' if b.connected else 'NOT CONNECTED'} on {shown(b.port)}, serial "
        f"{info.get('serial')}, firmware {info.get('firmware')}"
        + _reading_age_text(b),
        f"link: {counters or 'no counters'}",
        f"poses: {p.stored} stored ({p.session} this session, operator "
        f"{None if d.operator is None else shown(d.operator, 1000)}); " + calibration_readiness(p.stored).summary(),
        f"db: {shown(d.db, 1000)}"
        + (f"; CAPTURING STOPPED: {shown(d.capture_stopped, 1000)}" if d.capture_stopped else ""),
        "calibration: none active (nominal model)" if c is None else
        f"calibration: {c.id} active since {c.activated_utc} ({shown(c.method)}, {shown(c.param_set)}, "
        f"{c.n_poses} poses)",
    ]
    return "\n".join(lines)


def cmd_status(args: argparse.Namespace) -> int:
    from daq.service.ipc import DaemonClient
    from daq.service.requests import StatusRequest
    from daq.settings import load_settings

    settings = load_settings(args.config, socket=args.socket)
    with DaemonClient(settings.socket) as client:
        st = client.send(StatusRequest())
    if args.json:
        print(json.dumps({"format": STATUS_FORMAT, **st.model_dump(mode="json")}, indent=2))
    else:
        print(format_status(st))
    return 0
