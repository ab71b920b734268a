"""The project's exception tree, as :mod:`armcal.errors` defines it.

The tree lives in the dependency-free package at the root (``armcal``), which
every layer may import; this module names the same classes for the code that
imports them from here.
"""

from armcal.errors import (
    ERRORS_BY_CODE,
    REMEDY_WORDS,
    ArmcalError,
    BoardProtocolError,
    BoardTimeout,
    CalibrationError,
    CaptureRefused,
    ConfigError,
    DaemonNotRunning,
    DaemonProtocolError,
    DatabaseGone,
    InputError,
    NotFound,
    ProtocolError,
    Refusal,
    Remedy,
    StorageError,
    TransportError,
)

__all__ = [
    "ERRORS_BY_CODE", "REMEDY_WORDS", "ArmcalError", "BoardProtocolError", "BoardTimeout", "CalibrationError",
    "CaptureRefused", "ConfigError", "DaemonNotRunning", "DaemonProtocolError", "DatabaseGone", "InputError",
    "NotFound", "ProtocolError", "Refusal", "Remedy", "StorageError", "TransportError",
]
