"""The project's one exception tree.

It lives in the pure core so that every layer (codec, driver, storage, CLI)
can import it without pulling in any I/O::

    ArmcalError                 root: anything a user or the station can cause
    ├── ConfigError             a configuration file or field is invalid
    ├── InputError              bad user input: CSV row, hole tag, height, ...
    ├── CalibrationError        too few poses, a fit that cannot be made
    ├── StorageError            the database cannot be opened or written
    ├── ProtocolError           the board speaks something the spec forbids
    └── TransportError          the port is missing, busy or vanished
        └── BoardTimeout        the board did not answer in time

Library errors are wrapped at the boundary with ``raise ... from err``;
``ValueError`` stays for bad arguments from code.  The CLI turns each of
these into one line on stderr and the class's ``exit_code``.
"""

from __future__ import annotations


class ArmcalError(Exception):
    """Root of every error a user or the station can cause."""

    exit_code = 1


class ConfigError(ArmcalError):
    """A configuration file or field is invalid."""

    exit_code = 2


class InputError(ArmcalError):
    """Bad user input: a CSV row, a hole tag, a height, an argument value."""

    exit_code = 2


class CalibrationError(ArmcalError):
    """A calibration cannot be made from the data given."""

    exit_code = 3


class StorageError(ArmcalError):
    """The database cannot be opened, upgraded or written."""

    exit_code = 4


class ProtocolError(ArmcalError):
    """The board sent something the ENC3 protocol does not allow."""

    exit_code = 5


class TransportError(ArmcalError):
    """The serial port is missing, busy, or went away."""

    exit_code = 6


class BoardTimeout(TransportError):
    """The board did not answer within the timeout."""

    exit_code = 7
