"""``armcal sim`` (run a simulated ENC3 board) and ``armcal sim-ctl`` (drive it).

``armcal sim`` serves the board on a pty behind a stable link and runs until
SIGINT or SIGTERM; ``armcal sim-ctl`` talks to its control socket, so a shell
script can move the arm and inject faults::

    armcal sim --link /tmp/enc3 --control /tmp/enc3.ctl --seed 7 &
    armcal sim-ctl --control /tmp/enc3.ctl pose C7 40 up
    armcal sim-ctl --control /tmp/enc3.ctl fault unplug --seconds 2
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import shutil
import signal
import sys
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from calibrate.errors import InputError
from daq.cli.sim_encoders import ENCODER_HELP
from daq.numbers import float_arg, int_arg, parse_float, seed_arg
from daq.store.names import SIMULATED_SERIAL_PREFIX
from firmware_sim.faults import ENCODER_FLAGS, Fault, parse_fault_rates

if TYPE_CHECKING:
    from firmware_sim.board import SimulatedBoard
    from firmware_sim.encoders import EncoderImperfections

CONTROL_ENV = "ARMCAL_SIM_CONTROL"


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    _register_sim(sub, common)
    _register_sim_ctl(sub, common)


def _register_sim(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """``armcal sim``: the board, its identity, its state at power-on, its faults."""
    p = sub.add_parser(
        "sim",
        parents=[common],
        help="run a simulated ENC3 encoder board on a pseudo-terminal",
        description=(
            "Serve a simulated ENC3 board (the spec's protocol) on a real pty, published "
            "under a stable symlink, with a JSON-lines control socket for armcal sim-ctl. "
            "Prints the device, the link and the control socket, then runs until SIGINT/SIGTERM."
        ),
    )
    p.add_argument("--link", metavar="PATH",
                   help="stable symlink to publish, like /dev/serial/by-id/... (default: a temporary path)")
    p.add_argument("--seed", type=seed_arg, default=0, metavar="N",
                   help="seeds the simulated true arm and every random fault (default 0)")
    p.add_argument("--baud", type=int_arg, metavar="B",
                   help="baud rate the board paces itself to (default: $ARMCAL_BAUD or 115200)")
    p.add_argument("--control", metavar="SOCK",
                   help=f"control socket path (default: ${CONTROL_ENV} or a temporary path)")
    p.add_argument("--faults", metavar="SPEC", default="",
                   help="random per-frame faults for soak runs, e.g. 'bitflip=0.01,garbage=0.01,"
                        "drop=0.005,lose_ack=0.01,status=0.001,overrun=0.001,reset=0.0001,jitter=1'")
    p.add_argument("--max-rate", type=int_arg, metavar="HZ",
                   help="highest START rate the board accepts (default: what the baud rate carries)")
    p.add_argument("--serial", default="SIM00001", metavar="S",
                   help="serial number in INFO, at most 8 ASCII characters starting with SIM, so that data "
                        "captured from it are marked SIMULATED on every certificate (default SIM00001)")
    p.add_argument("--pose", nargs=3, metavar=("HOLE", "HEIGHT_MM", "ELBOW"),
                   help="initial pose, e.g. --pose C7 40 up (default E8 0 up)")
    p.add_argument("--boot", action="store_true", help="send a BOOT (power-on) frame at start")
    p.add_argument("--sent-limit", type=int_arg, default=200_000, metavar="N",
                   help="keep the newest N entries of the ground-truth log that sim-ctl sent "
                        "returns (default 200000)")
    p.add_argument("--first-seq", type=int_arg, default=0, metavar="N",
                   help="seq of the first sample (e.g. 65500 to see the wrap soon; default 0)")
    p.add_argument("--clock-start-us", type=int_arg, default=0, metavar="US",
                   help="board clock at power-on, e.g. 4294000000 to see the 2^32 wrap soon (default 0)")
    p.add_argument("--encoder", action="append", default=[], metavar="JOINT:KEY=VALUE,...", help=ENCODER_HELP)
    p.add_argument("--firmware", action="store_true",
                   help="serve the ENC3 firmware's own core (firmware/enc3core.py) as the board, the "
                        "simulated arm supplying its encoder bits (docs/firmware.md); it claims its own "
                        "max rate and always sends BOOT after a reset")
    p.add_argument("--micropython", action="store_true",
                   help="with --firmware: run that core in real MicroPython (its WebAssembly port under "
                        "Node.js; npm ci in firmware/wasm first)")
    p.set_defaults(func=run_sim)


def _register_sim_ctl(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """``armcal sim-ctl ACTION``: one request to a running ``armcal sim``."""
    c = sub.add_parser(
        "sim-ctl",
        parents=[common],
        help="move the simulated arm or inject a fault through armcal sim's control socket",
        description="Send one request to a running armcal sim; prints its JSON reply.",
    )
    c.add_argument("--control", metavar="SOCK",
                   help=f"the simulator's control socket (default: ${CONTROL_ENV})")
    act = c.add_subparsers(dest="action", metavar="ACTION")
    act.required = True
    act.add_parser("status", help="the board's state, pose and counters")
    pose = act.add_parser("pose", help="rest the tip in a hole: pose C7 40 up")
    pose.add_argument("hole", help="plate hole label, e.g. C7")
    pose.add_argument("height_mm", type=float_arg, help="plate height in mm (0, 40 or 80)")
    pose.add_argument("elbow", nargs="?", default="up", choices=("up", "down"), help="elbow (default up)")
    seat = act.add_parser("seat", help="rest the tip in one end of a bar placed in a position: seat P4 A up",
                          description="The simulated bar lies where the position puts it (docs/verification.md: "
                          "P1 to P7), of the true length given.")
    seat.add_argument("position", help="bar position, P1 .. P7")
    seat.add_argument("end", choices=("A", "B"), help="which end")
    seat.add_argument("elbow", nargs="?", default="up", choices=("up", "down"), help="elbow (default up)")
    seat.add_argument("--length-mm", type=float_arg, default=200.0, metavar="MM",
                      help="the bar's true length in mm (default 200)")
    ang = act.add_parser("angles", help="set the joint angles in degrees: angles 10 -20 90")
    ang.add_argument("deg", type=float_arg, nargs=3, metavar="DEG", help="theta1 theta2 theta3 (degrees)")
    _register_sim_ctl_faults(act)
    sent = act.add_parser("sent", help="the ground-truth log of SAMPLE frames put on the wire")
    sent.add_argument("--start", type=int_arg, default=0, help="first entry (default 0)")
    sent.add_argument("--limit", type=int_arg, default=1000, help="most entries to return (default 1000)")
    c.set_defaults(func=run_sim_ctl)


def _register_sim_ctl_faults(act: argparse._SubParsersAction) -> None:
    """The actions of ``armcal sim-ctl`` that break the board: fault, rates, encoder."""
    flt = act.add_parser("fault", help="inject a fault: fault unplug --seconds 2",
                         description="Kinds: " + ", ".join(f.value for f in Fault))
    flt.add_argument("kind", help="fault kind: " + ", ".join(f.value for f in Fault))
    flt.add_argument("--count", type=int_arg, help="how many frames/answers/samples it affects (default 1)")
    flt.add_argument("--seconds", type=float_arg, help="unplug or stall duration (default 2 / 3 s)")
    flt.add_argument("--joint", type=int_arg, choices=(0, 1, 2), help="encoder_status: joint index 0..2")
    flt.add_argument("--flag", choices=ENCODER_FLAGS, help="encoder_status: which status fault")
    flt.add_argument("--reason", help="reset: power_on, watchdog or brown_out (default watchdog)")
    flt.add_argument("--counts", type=int_arg, help="jitter: +-counts (0 turns it off)")
    rates = act.add_parser("rates", help="replace the random per-frame fault rates: rates bitflip=0.01")
    rates.add_argument("spec", help="as armcal sim --faults; '' turns them off")
    enc = act.add_parser("encoder", help="give one encoder imperfections: encoder 2:field=weak",
                         description="The spec's fields go over those the encoder has (2:field=ok clears "
                                     "the field's bits again).")
    enc.add_argument("spec", metavar="JOINT:KEY=VALUE,...", help=ENCODER_HELP.split("; e.g.")[0])


def run_sim(args: argparse.Namespace) -> int:
    """``armcal sim``: run the board until SIGINT/SIGTERM, then clean up."""
    from daq.settings import load_settings

    settings = load_settings(args.config, baud=args.baud)
    rates, jitter = parse_fault_rates(args.faults)
    encoders = sim_encoders(args.config, args.encoder)
    pose: tuple[str, float, str] = ("E8", 0.0, "up")
    if args.pose:
        hole, height, elbow = args.pose
        try:
            pose = (hole, parse_float(height), elbow)
        except ValueError as err:
            raise InputError(f"--pose height: {err}") from err
        if elbow not in ("up", "down"):
            raise InputError(f"--pose elbow must be up or down, not {elbow!r}")
    if args.sent_limit < 1:
        raise InputError(f"--sent-limit must be at least 1, not {args.sent_limit}")
    if not args.serial.startswith(SIMULATED_SERIAL_PREFIX):
        raise InputError(f"--serial {args.serial!r} must start with {SIMULATED_SERIAL_PREFIX}: the simulated board "
                         "never passes for a real one (its data are marked SIMULATED on every certificate)")
    tmpdir = None
    control = args.control or os.environ.get(CONTROL_ENV)
    if not control:
        tmpdir = tempfile.mkdtemp(prefix="armcal-simctl-")
        control = str(Path(tmpdir) / "control.sock")
    try:  # a board its settings refuse leaves no folder behind
        board = _board_of(args, settings, control, pose)
    except BaseException:
        if tmpdir is not None:
            shutil.rmtree(tmpdir, ignore_errors=True)
        raise
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        board.set_fault_rates(rates, jitter_counts=jitter)
        board.set_encoders(encoders)
        board.start()
        print(f"armcal sim: board {board.info.serial} at {board.baud} baud "
              f"(max {board.max_rate_hz} Hz), seed {args.seed}")
        print(f"device: {board.device}")
        print(f"link: {board.link}")
        print(f"control: {board.control}", flush=True)
        while not stop.wait(0.5):
            pass
    finally:
        board.stop()
        for s, handler in previous.items():
            signal.signal(s, handler)
        if tmpdir is not None:
            try:
                os.rmdir(tmpdir)
            except OSError:
                pass
    print("armcal sim: stopped", file=sys.stderr)
    return 0


def sim_encoders(config: str | None, specs: list[str]) -> tuple[EncoderImperfections, ...]:
    """The encoders' imperfections: the config's ``[sim.encoderN]`` tables, each ``--encoder`` over them.

    Raises
    ------
    InputError, ConfigError
        A bad flag, table or field (one message naming it).
    """
    from calibrate.station import read_toml
    from daq.cli.sim_encoders import parse_encoder_spec
    from daq.settings import config_path_in_use
    from firmware_sim.encoders import encoder_set, encoders_from_config

    path = config_path_in_use(config)
    from_file = encoders_from_config(read_toml(path).get("sim", {}), str(path)) if path else {}
    flags: dict[int, dict[str, object]] = {}
    for spec in specs:
        joint, fields = parse_encoder_spec(spec)
        flags.setdefault(joint, {}).update(fields)
    return encoder_set(from_file, flags)


def _board_of(args: argparse.Namespace, settings: Any, control: str,
              pose: tuple[str, float, str]) -> SimulatedBoard:
    """The board ``armcal sim`` serves: the simulator's engine, or the firmware's core (--firmware)."""
    if args.micropython and not args.firmware:
        raise InputError("--micropython runs the firmware's core: give --firmware too")
    if args.firmware and args.max_rate is not None:
        raise InputError("--max-rate: the firmware claims its own max_rate_hz (docs/firmware.md)")
    from firmware_sim.api import BoardSpec
    from firmware_sim.board import SimulatedBoard

    make: Callable[..., SimulatedBoard] = SimulatedBoard
    if args.firmware:
        from firmware_sim.firmware_engine import FirmwareBoard

        make = functools.partial(FirmwareBoard, micropython=args.micropython)
    spec = BoardSpec(station=settings.station, seed=args.seed, baud=settings.baud, serial=args.serial,
                     max_rate_hz=args.max_rate, boot=args.boot, first_seq=args.first_seq,
                     clock_start_us=args.clock_start_us, pose=pose, sent_limit=args.sent_limit)
    return make(spec, link=args.link, control=control)


def _request_of(args: argparse.Namespace) -> dict[str, Any]:
    if args.action == "status":
        return {"cmd": "status"}
    if args.action == "pose":
        return {"cmd": "pose", "hole": args.hole, "height_mm": args.height_mm, "elbow": args.elbow}
    if args.action == "angles":
        return {"cmd": "angles", "deg": list(args.deg)}
    if args.action == "seat":
        return {"cmd": "seat", "position": args.position, "end": args.end, "elbow": args.elbow,
                "length_mm": args.length_mm}
    if args.action == "rates":
        return {"cmd": "rates", "spec": args.spec}
    if args.action == "sent":
        return {"cmd": "sent", "start": args.start, "limit": args.limit}
    if args.action == "encoder":
        from daq.cli.sim_encoders import parse_encoder_spec

        joint, fields = parse_encoder_spec(args.spec)
        return {"cmd": "encoder", "joint": joint, "fields": fields}
    req: dict[str, Any] = {"cmd": "fault", "kind": args.kind}
    for key in ("count", "seconds", "joint", "flag", "reason", "counts"):
        value = getattr(args, key)
        if value is not None:
            req[key] = value
    return req


def run_sim_ctl(args: argparse.Namespace) -> int:
    """``armcal sim-ctl``: one request to the simulator, its reply as JSON on stdout."""
    from firmware_sim.control import send

    control = args.control or os.environ.get(CONTROL_ENV)
    if not control:
        raise InputError(f"no control socket: give --control SOCK or set ${CONTROL_ENV}")
    reply = send(control, _request_of(args))
    if not reply.get("ok"):
        raise InputError(str(reply.get("error", "the simulator refused the request")))
    print(json.dumps(reply))
    return 0
