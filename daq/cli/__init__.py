"""The ``armcal`` command line.

Each command group lives in its own module with a ``register(subparsers,
common)`` function; :data:`COMMAND_MODULES` lists them.  :func:`main` turns
every :class:`calibrate.errors.ArmcalError` into one line on stderr and the
error's exit code: a user never sees a traceback for something they caused.

Every ``armcal`` process builds the whole parser, so a command module imports
at its top only what its parser needs: argparse, :mod:`daq.numbers` (the
``type=`` parsers), :mod:`daq.cli.options` (shared options and help texts)
and the light name modules its choices come from (:mod:`calibrate.names`,
:mod:`daq.store.names`, :mod:`firmware_sim.faults`).  Its handler imports the
rest (numpy, the settings' models, the store, the fits, the daemon's client)
inside the function, when the command runs; types needed only in annotations
are imported under ``TYPE_CHECKING``.  So ``armcal --version``, every
``--help`` and a mistyped flag load no numerics, and each command pays for
what it uses (tests/test_foundation.py holds the line).
"""

from __future__ import annotations

import argparse
import importlib
import sqlite3
import sys
import typing
from collections.abc import Sequence

from calibrate.errors import ArmcalError
from daq import armcal_version
from daq.cli.remedies import worded
from daq.display import shown

COMMAND_MODULES: tuple[str, ...] = (
    "daq.cli.data_cmds",
    "daq.cli.nightly_cmds",
    "daq.cli.verify_cmd",
    "daq.cli.demo_cmd",
    "daq.cli.daemon_cmds",
    "daq.cli.sim_cmds",
    "daq.cli.board_cmds",
    "daq.cli.station_cmds",
    "daq.cli.pose_cmds",
    "daq.cli.web_cmd",
    "daq.cli.board_check_cmd",
)


class OneLineErrorParser(argparse.ArgumentParser):
    """A usage error is one line on stderr (exit 2), pointing to ``--help``."""

    def error(self, message: str) -> typing.NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


class _Version(argparse.Action):
    """``--version``: the package's metadata is read only when the version is asked for."""

    def __init__(self, option_strings: Sequence[str], dest: str, **kwargs: typing.Any) -> None:
        super().__init__(option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, nargs=0, **kwargs)

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: typing.Any,
                 option_string: str | None = None) -> None:
        print(f"armcal {armcal_version()}")
        parser.exit()


def build_parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--config",
        metavar="FILE",
        help="TOML configuration file (default: $ARMCAL_CONFIG, else /etc/armcal/armcal.toml when it "
             "exists, else built-in station defaults)",
    )
    parser = OneLineErrorParser(
        prog="armcal",
        description="Acquisition, capture and calibration for the three-joint measuring arm.",
    )
    parser.add_argument("--version", action=_Version, help="print armcal's version and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineErrorParser)
    sub.required = True
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub, common)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ArmcalError as err:
        print(f"armcal {args.command}: error: {shown(worded(err), 2000)}", file=sys.stderr)
        return err.exit_code
    except (sqlite3.DatabaseError, UnicodeDecodeError) as err:  # a damaged database read past the store's checks
        why = shown(err, 300)
        print(f"armcal {args.command}: error: the database could not be read ({why}): the file may be damaged; "
              "restore it from a backup", file=sys.stderr)
        return 4
    except KeyboardInterrupt:
        print(f"armcal {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
