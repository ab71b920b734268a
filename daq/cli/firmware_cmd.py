"""``armcal firmware install``: the ENC3 firmware onto an RP2040 board running MicroPython."""

from __future__ import annotations

import argparse

from daq.numbers import float_arg


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser(
        "firmware",
        parents=[common],
        help="the ENC3 firmware for an RP2040 board (docs/firmware.md)",
        description="The ENC3 firmware (firmware/ of this checkout) for a Raspberry Pi Pico or any "
                    "RP2040 board with three AS5040 encoders (docs/firmware.md).",
    )
    act = p.add_subparsers(dest="action", metavar="ACTION")
    act.required = True
    inst = act.add_parser(
        "install",
        parents=[common],
        help="copy the firmware onto a board running MicroPython, reset it, check IDENT/INFO",
        description="Copy the ENC3 firmware onto a board that runs MicroPython (through mpremote, "
                    "in the firmware extra), main.py last; reset the board and check that it "
                    "answers IDENT with a conforming INFO. A board without MicroPython gets told "
                    "how to put it on first. Exit 0 when the board answers.",
    )
    inst.add_argument("--port", required=True, metavar="PORT",
                      help="the board's serial port, e.g. /dev/ttyACM0 (armcal ports lists them)")
    inst.add_argument("--repl-timeout", type=float_arg, default=5.0, metavar="S",
                      help="how long to wait for MicroPython's raw REPL, seconds (default 5)")
    inst.add_argument("--reboot-timeout", type=float_arg, default=15.0, metavar="S",
                      help="how long to wait for the port after the reset, seconds (default 15)")
    inst.set_defaults(func=run_install)


def run_install(args: argparse.Namespace) -> int:
    from calibrate.errors import InputError
    from daq.board.firmware_install import InstallOptions, install_firmware
    from firmware_sim.firmware_core import BOARD_FILES, firmware_dir

    if args.repl_timeout <= 0 or args.reboot_timeout <= 0:
        raise InputError("--repl-timeout and --reboot-timeout must be positive")
    options = InstallOptions(repl_timeout_s=args.repl_timeout, reboot_timeout_s=args.reboot_timeout)
    result = install_firmware(args.port, firmware_dir(), BOARD_FILES, options)
    info = result.info
    print(f"armcal firmware install: {len(result.files)} files on the board at {result.port}")
    print(f"board {info.serial}: firmware {info.firmware}, {info.n_enc} encoders of {info.bits} bits, "
          f"max {info.max_rate_hz} Hz")
    return 0
