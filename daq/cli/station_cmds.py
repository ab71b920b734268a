"""``armcal plan`` (which poses to capture next) and ``armcal ports`` (which serial port is the board)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING

from calibrate.errors import InputError
from calibrate.readiness import calibration_readiness
from daq.board.ports import SerialPort, find_port, list_ports, port_names, udev_rule
from daq.cli.options import DB_HELP
from daq.numbers import int_arg

if TYPE_CHECKING:
    from calibrate.plan import Plan


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser(
        "plan", parents=[common], help="which holes, heights and elbows to capture next",
        description="Plan the next poses from every non-excluded pose of the station and its active "
                    "calibration (the nominal arm when none): each is the one that most lowers the "
                    "predicted tip uncertainty over the working volume. A new, empty database is a "
                    "valid start.")
    p.add_argument("--db", metavar="DB", help=DB_HELP)
    p.add_argument("--n", type=int_arg, default=8, metavar="N", help="how many poses to plan (default 8)")
    p.add_argument("--json", action="store_true",
                   help='print {"plan": [{"hole", "height_mm", "elbow", "predicted_max_u_mm", ...}], '
                        '"current_max_u_mm": ...}')
    p.set_defaults(func=cmd_plan)

    q = sub.add_parser(
        "ports", parents=[common], help="list serial ports (by-id path, VID:PID, serial number)",
        description="List the serial ports with their stable /dev/serial/by-id/ path, USB VID:PID and "
                    "serial number; with --udev PORT, print the udev rule line that names that one "
                    "/dev/armcal-enc3.")
    q.add_argument("--udev", metavar="PORT", help="a port of the list (device, by-id path or serial number)")
    q.add_argument("--json", action="store_true", help="print the list as JSON")
    q.set_defaults(func=cmd_ports)


# ------------------------------------------------------------------ plan


def format_plan(plan: Plan, model: str) -> str:
    """``armcal plan``'s words: the poses to take next, each's predicted worst tip uncertainty
    (rounded as the JSON document has it), the advice."""
    from calibrate.plan import STOP_GAIN_PCT

    lines = [f"{plan.n_taken} pose(s) at this station, {model} model; worst predicted tip "
             f"uncertainty now {round(plan.current_max_u_mm, 4):.3f} mm"]
    for i, p in enumerate(plan.poses, 1):
        mark = "" if p.pays else f"  (under {STOP_GAIN_PCT:g} % gain)"
        lines.append(f"  {i:>2}. {p.hole:<4} {p.height_mm:>3g} mm  elbow {p.elbow:<5} "
                     f"-> {round(p.predicted_max_u_mm, 4):.3f} mm{mark}")
    lines.append(plan.advice())
    r = calibration_readiness(plan.n_taken)
    if not r.ok:
        lines.append(r.reason)
    return "\n".join(lines)


PLAN_FORMAT = 1
"""The ``format`` of ``armcal plan --json`` (docs/cli.md lists the keys of each document)."""
PORTS_FORMAT = 1
"""The ``format`` of ``armcal ports --json``."""


def cmd_plan(args: argparse.Namespace) -> int:
    from daq.service.planning import plan_dict, plan_for_store
    from daq.settings import load_settings
    from daq.store.storage import open_store

    if args.n < 1 or args.n > 100:
        raise InputError(f"--n {args.n}: plan between 1 and 100 poses")
    settings = load_settings(args.config, db=args.db)
    if not Path(settings.db).exists():
        plan, model = plan_for_store(None, settings.station, n=args.n)
    else:
        with open_store(settings.db, create=False) as store:
            plan, model = plan_for_store(store, settings.station, n=args.n)
    d = plan_dict(plan, model)
    print(json.dumps({"format": PLAN_FORMAT, **d}) if args.json else format_plan(plan, model))
    return 0


# ------------------------------------------------------------------ ports


def format_port(p: SerialPort) -> str:
    """One line of ``armcal ports``."""
    return (f"{p.device}  {p.by_id or '(no by-id link)'}  VID:PID {p.vid_pid or '-'}  "
            f"serial {p.serial_number or '-'}  {p.description or ''}").rstrip()


def cmd_ports(args: argparse.Namespace) -> int:
    ports = list_ports()
    if args.udev:
        port = find_port(ports, args.udev)
        if port is None:
            raise InputError(f"no serial port {args.udev!r} (ports: {port_names(ports)})")
        print(udev_rule(port))
        return 0
    if args.json:
        print(json.dumps({"format": PORTS_FORMAT, "ports": [p.to_dict() for p in ports]}, indent=2))
        return 0
    if not ports:
        print("no serial port found (is the board plugged in? see 'dmesg | tail')")
        return 0
    for p in ports:
        print(format_port(p))
    print("use the by-id path as the port ('port' in the [armcal] table); "
          "'armcal ports --udev PORT' prints a udev rule for it")
    return 0
