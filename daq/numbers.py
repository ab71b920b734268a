"""Numbers typed by people: ASCII digits only.

Python's ``int()`` and ``float()`` accept far more than a person means by a
number: ``5_12``, Arabic-Indic ``٥١٢`` and full-width ``５１２`` all read as
512, and ``float()`` takes ``nan`` and ``infinity``.  Counts, hole rows,
heights, ids and command-line values go through these parsers instead, which
take an optional sign, ASCII digits, a decimal point and an exponent, and
nothing else.
"""

from __future__ import annotations

import argparse
import re

SQLITE_MAX_ROWID = 2**63 - 1
"""The largest row id SQLite holds (a signed 64-bit integer)."""

_INT_RE = re.compile(r"[+-]?[0-9]+", re.ASCII)
_FLOAT_RE = re.compile(r"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?", re.ASCII)


MAX_DIGITS = 40
"""The most characters a number may have (a 64-bit integer has 20): longer text is refused unread."""


def _bounded(text: str) -> str:
    s = str(text).strip()
    if len(s) > MAX_DIGITS:
        raise ValueError(f"{s[:12]!r}... is {len(s)} characters long: not a number this program takes")
    return s


def parse_int(text: str) -> int:
    """An integer written with ASCII digits (and an optional sign); ValueError otherwise."""
    s = _bounded(text)
    if not _INT_RE.fullmatch(s):
        raise ValueError(f"{text!r} is not a whole number (ASCII digits 0-9 only)")
    return int(s)


def parse_float(text: str) -> float:
    """A finite decimal number written with ASCII digits; ValueError otherwise."""
    s = _bounded(text)
    if not _FLOAT_RE.fullmatch(s):
        raise ValueError(f"{text!r} is not a number (ASCII digits 0-9, like 40 or 0.25)")
    value = float(s)
    if value in (float("inf"), float("-inf")):
        raise ValueError(f"{text!r} is too large")
    return value


def int_arg(text: str) -> int:
    """``type=`` of an integer command-line option."""
    try:
        return parse_int(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def id_arg(text: str) -> int:
    """``type=`` of a stored row's id: ASCII digits, 1 .. :data:`SQLITE_MAX_ROWID`."""
    n = int_arg(text)
    if not 1 <= n <= SQLITE_MAX_ROWID:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not a stored id (a whole number from 1 to {SQLITE_MAX_ROWID})")
    return n


def temperature_arg(text: str) -> float:
    """``type=`` of a temperature option (°C): a decimal number a room can have (-50 to 80)."""
    from calibrate.station import temperature_problem

    try:
        return temperature_problem(parse_float(text))
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def float_arg(text: str) -> float:
    """``type=`` of a decimal command-line option."""
    try:
        return parse_float(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


SEED_MAX = 2**63 - 1
"""The largest random seed taken (numpy takes any non-negative integer; a seed is stored as int64)."""


def seed_arg(text: str) -> int:
    """``type=`` of a random seed: ASCII digits, 0 .. :data:`SEED_MAX`."""
    n = int_arg(text)
    if not 0 <= n <= SEED_MAX:
        raise argparse.ArgumentTypeError(f"{text!r} is not a seed (a whole number from 0 to {SEED_MAX})")
    return n
