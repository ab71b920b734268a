"""``armcal verify``: length and articulation tests on the verification points, against the MPEs."""

from __future__ import annotations

import argparse
import json

from daq.cli.options import DB_HELP
from daq.numbers import id_arg


def cmd_verify(args: argparse.Namespace) -> int:
    """Verify a calibration (default: the active one) or the nominal arm; the exit status is the
    ISO 14253-1 decision's: 0 conforms, 1 does not conform, 8 not proven."""
    from calibrate.conformity import EXIT_CODES, Conformity
    from calibrate.errors import InputError
    from daq.nightly.verify import format_verification, verify_calibration
    from daq.settings import load_settings
    from daq.store.storage import open_store

    settings = load_settings(args.config, db=args.db)
    mpe = settings.verification
    if args.guard_band:
        mpe = mpe.model_copy(update={"guard_band": True})
    with open_store(settings.db, create=False) as store:
        if args.nominal:
            cal = None
        elif args.calibration is not None:
            cal = store.calibrations.get(args.calibration)
        else:
            cal = store.calibrations.active()
            if cal is None:
                raise InputError(f"no active calibration in {settings.db}; give --calibration ID or --nominal")
        result = verify_calibration(store, settings.station, mpe, cal, source="verify", artefacts=settings.artefacts)
    out = result.to_dict()
    if args.json:
        print(json.dumps({"format": VERIFY_FORMAT, **out}, allow_nan=False))
    else:
        from daq.nightly.verification_model import VerificationRecord

        print(format_verification(VerificationRecord.parse(out)))
    return EXIT_CODES[result.conformity.outcome if result.conformity is not None else Conformity.NOT_PROVEN]


VERIFY_FORMAT = 1
"""The ``format`` of ``armcal verify --json`` (docs/cli.md lists its keys)."""


def register(subparsers: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Add ``verify`` to the ``armcal`` parser."""
    p = subparsers.add_parser(
        "verify", parents=[common], help="check a calibration against the plate's lengths (exit 0 conforms, 1 does not conform, "
        "8 not proven)",
        description="Measure the verification poses with a calibration (default: the active one) or the "
        "nominal arm. Length test: every pair of points at two different locations, E = measured minus "
        "plate distance. Articulation test: the spread of the points of each location (both elbows, "
        "repeats). Passed when every |E| <= MPE_E(length) = A + length/K and L <= MPE_L (the "
        "[verification] table of the config). The decision (ISO 14253-1, three outcomes): conforms when "
        "every test value is within MPE - U, does not conform when one is beyond MPE + U, not proven "
        "otherwise; U (k = 2) from the plate's tolerances and the arm's repeatability from repeated "
        "seatings. The result is stored. Exit 0 conforms, 1 does not conform, 8 not proven.",
    )
    p.add_argument("--db", metavar="DB", help=DB_HELP)
    which = p.add_mutually_exclusive_group()
    which.add_argument("--calibration", type=id_arg, metavar="ID", help="verify this stored calibration")
    which.add_argument("--nominal", action="store_true", help="verify the nominal arm model")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--guard-band", action="store_true",
                   help="subtract the test's expanded uncertainty (k = 2, from the plate's hole tolerance) "
                   "from every MPE (ISO 14253-1 conformance zone; also 'guard_band = true' in [verification])")
    p.set_defaults(func=cmd_verify)
