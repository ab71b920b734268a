"""``armcal check``: the interim check between calibrations, against the station's control limits."""

from __future__ import annotations

import argparse
import json
import sys

from daq.cli.options import DB_HELP, person_arg
from daq.numbers import id_arg

CHECK_FORMAT = 1
"""The ``format`` of ``armcal check --json`` (docs/cli.md lists its keys)."""
OUT_OF_CONTROL_EXIT = 9
"""The exit status of a check out of control (docs/verification.md)."""


def cmd_check(args: argparse.Namespace) -> int:
    """Run the interim check; exit 0 in control (or no limits yet), 9 out of control."""
    from daq.cli.pose_cmds import actor_of
    from daq.nightly.check import run_bar_check, run_check
    from daq.settings import artefact_named, load_settings
    from daq.store.storage import open_store

    settings = load_settings(args.config, db=args.db)
    bar = None if args.bar is None else artefact_named(settings, args.bar)
    with open_store(settings.db, create=False) as store:
        if bar is None:
            result = run_check(store, settings.station, args.session, actor_of(args))
        else:
            result = run_bar_check(store, settings.station, bar, args.session, actor_of(args))
    if args.json:
        print(json.dumps({"format": CHECK_FORMAT, **result.to_dict()}, allow_nan=False))
    else:
        print(result.journal_line())
    if not result.verdict.in_control:
        print(f"armcal check: OUT OF CONTROL: {result.journal_line()}", file=sys.stderr)
        return OUT_OF_CONTROL_EXIT
    return 0


def register(subparsers: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Add ``check`` to the ``armcal`` parser."""
    p = subparsers.add_parser(
        "check", parents=[common], help="the interim check: five plate holes, or a bar in three positions, against "
        "the station's control limits (exit 0 in control, 9 out of control)",
        description="Measure the five check locations (the plate's four corners, two at the lowest and two at "
        "the highest height, and the centre at the middle height, taken as verification poses in one session: "
        "armcal capture --verify) with the calibration in service. The check's value is the RMS of the "
        "points' distances from their holes' centres. The first five checks of a calibration set its control limits "
        "(Shewhart individuals chart from the moving range, and an EWMA with lambda 0.2); every later "
        "check is judged against them and stored. Exit 0 in control (or no limits yet), 9 out of control "
        "(and a line on stderr for the journal). With --bar NAME, the check is the bar's two ends probed in "
        "three positions (P1, P2, P4: armcal capture --verify --artefact NAME --position P --end A|B) instead; "
        "its value is the RMS of the positions' length errors, and its checks are a chart of their own.",
    )
    p.add_argument("--db", metavar="DB", help=DB_HELP)
    p.add_argument("--session", type=id_arg, metavar="ID",
                   help="the session holding the check poses (default: the latest one that holds them)")
    p.add_argument("--bar", metavar="NAME",
                   help="check with the configured bar NAME ([[artefacts]]) in three positions instead of the plate")
    p.add_argument("--by", metavar="NAME", type=person_arg, help="who runs the check, stored with it (default: your login name)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_check)
