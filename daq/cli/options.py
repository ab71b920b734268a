"""Options and help texts that several commands' parsers share (light: argparse only)."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import Any

DB_HELP = (
    "SQLite database (default: $ARMCAL_DB, then 'db' in the [armcal] table of the "
    "config file, then armcal.sqlite in the user's data directory)"
)
"""Help text of every command's ``--db`` option: the order in which it is resolved."""


def add_model_options(p: argparse.ArgumentParser) -> None:
    """--weighting and --prior, shared by calibrate and compare."""
    p.add_argument("--weighting", default="joint", choices=("joint", "none"),
                   help="joint (default): residuals weighted by each pose's covariance from the joints' "
                   "quantisation; none: the paper's unweighted Eq. 3 (needs --prior none)")
    p.add_argument("--prior", default="tolerances", choices=("tolerances", "none"),
                   help="tolerances (default): Gaussian priors from the station's tolerances (maximum a "
                   "posteriori); none: the data alone ('--weighting none --prior none' reproduces the paper)")


MAX_PERSON_CHARS = 64


def person_arg(text: str) -> str:
    """``type=`` of every ``--by``: a person's name, printable, not empty, at most
    :data:`MAX_PERSON_CHARS` characters (it is stored and shown on certificates and pages)."""
    name = text.strip()
    if not name or len(name) > MAX_PERSON_CHARS or not name.isprintable():
        raise argparse.ArgumentTypeError(f"{text!r} is not a person's name (1 to {MAX_PERSON_CHARS} printable "
                                         "characters)")
    return name


def positive_arg(kind: Callable[[str], Any]) -> Callable[[str], Any]:
    """An argparse ``type=``: ``kind(text)`` (``daq.numbers.parse_int``, ``parse_float``), refused unless above 0."""

    def parse(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError as err:
            raise argparse.ArgumentTypeError(str(err)) from None
        if value <= 0:
            raise argparse.ArgumentTypeError(f"must be positive, not {text}")
        return value

    return parse
