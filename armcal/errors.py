"""The project's one exception tree, by cause.

It lives at the root (``armcal``, a package that imports nothing but the
standard library) so that every layer (the computation, codec, board session,
storage, daemon, simulated board, CLI) raises and catches the same classes
without importing any other layer.  Each class says what went wrong, not
where; where a standard exception means the same thing it is a second base,
so ``except TimeoutError`` or ``except ValueError`` also work::

    ArmcalError                           root: anything a user or the station can cause  exit 1
    ├── ConfigError (ValueError)          a configuration file or field is invalid      exit 2
    ├── InputError (ValueError)           bad user input: CSV row, hole tag, height, ... exit 2
    │   ├── CaptureRefused                the daemon refused a capture (``detail``)     exit 2
    │   └── NotFound                      what a request names by its id does not exist  exit 2
    ├── CalibrationError                  too few poses, a fit that cannot be made       exit 3
    ├── StorageError                      the database cannot be opened or written       exit 4
    │   └── DatabaseGone (FileNotFoundError)  the file was deleted or replaced in use
    ├── ProtocolError                     a peer sent what its protocol forbids          exit 5
    │   ├── BoardProtocolError            ... the board, on the ENC3 serial link
    │   └── DaemonProtocolError           ... the daemon or a client, on the Unix socket
    └── TransportError                    a link is missing, busy or went away           exit 6
        ├── BoardTimeout (TimeoutError)   the board did not answer in time               exit 7
        └── DaemonNotRunning              no daemon answers at the socket                exit 6

An error a person can act on may carry a :class:`Remedy`: a code, said in
the library's words (:data:`REMEDY_WORDS`) by ``str(err)``, which a front end
says in its own (:meth:`ArmcalError.worded`: the CLI names its flags), so
that the library never names a command-line flag.

Library errors are wrapped at the boundary with ``raise ... from err``;
plain ``ValueError`` stays for bad arguments from code.  The CLI turns each of
these into one line on stderr and the class's ``exit_code``.  Each class has a
``code`` (:data:`ERRORS_BY_CODE`): the daemon sends it in a failed reply with
the error's fact, remedy and :meth:`~ArmcalError.wire_detail`, and the client
raises the same class again with the same words
(:meth:`ArmcalError.rebuilt`, one constructor for every class).
"""

from __future__ import annotations

from collections.abc import Mapping
from enum import StrEnum
from pathlib import Path
from typing import Any, ClassVar, Self


class Remedy(StrEnum):
    """What a person can do about an error, as a code a front end words in its own terms."""

    FORCE = "force"
    """Store the capture anyway (recorded as forced)."""
    SOCKET = "socket"
    """Use another socket path for the daemon."""
    PORT = "port"
    """Name the board's port."""
    CONFIG = "config"
    """Name another station configuration file."""
    SETTLE_TOLERANCE = "settle_tolerance"
    """Allow a larger spread of a still joint's counts."""
    VERIFICATION_POSES = "verification_poses"
    """Capture or import verification poses."""
    RELEASE_REASON = "release_reason"
    """State why a calibration is released all the same."""
    OVERRIDE_REVOCATION = "override_revocation"
    """Release a revoked calibration again by an explicit override."""


REMEDY_WORDS: dict[Remedy, str] = {
    Remedy.FORCE: "a forced capture stores it anyway (recorded as forced)",
    Remedy.SOCKET: "or choose another socket path (ARMCAL_SOCKET, or 'socket' in the [armcal] table)",
    Remedy.PORT: "set ARMCAL_PORT or 'port' in the [armcal] table",
    Remedy.CONFIG: "or name another station config (ARMCAL_CONFIG)",
    Remedy.SETTLE_TOLERANCE: "if the arm was still and a reading flickers by more than the settle tolerance, "
                             "raise settle_tolerance_counts in the [armcal] table of the station config",
    Remedy.VERIFICATION_POSES: "capture or import verification poses first",
    Remedy.RELEASE_REASON: "or release it with a stated reason (kept in the audit trail)",
    Remedy.OVERRIDE_REVOCATION: "or override its revocation explicitly, with a stated reason (kept in the audit "
                                "trail)",
}
"""Each remedy in the library's own words."""


class ArmcalError(Exception):
    """Root of every error a user or the station can cause.

    Parameters
    ----------
    message : str
        What went wrong.
    remedy : Remedy, optional
        What a person can do about it; ``str(err)`` adds it in the library's
        words, :meth:`worded` in a front end's.
    """

    exit_code = 1
    code: ClassVar[str] = "armcal"
    """The class on the wire (a failed reply's ``code``), one a class."""

    def __init__(self, message: str = "", *args: object, remedy: Remedy | None = None):
        super().__init__(message, *args)
        self.fact = str(message)
        self.remedy = remedy

    def __str__(self) -> str:
        return self.worded(REMEDY_WORDS)

    def worded(self, words: Mapping[Remedy, str]) -> str:
        """The message with its remedy in ``words`` (a front end's), or in the library's where
        ``words`` has none."""
        base = super().__str__()
        if self.remedy is None:
            return base
        return f"{base}; {words.get(self.remedy) or REMEDY_WORDS[self.remedy]}"

    def wire_detail(self) -> dict[str, Any]:
        """The facts beside the message that a peer needs to rebuild this error (JSON values)."""
        return {}

    @classmethod
    def rebuilt(cls, fact: str, remedy: Remedy | None = None, detail: Mapping[str, Any] | None = None) -> Self:
        """The error a peer sent, as this class: its fact, remedy and detail, the same words.

        One constructor for every class (a class whose own constructor composes its
        message, as :class:`DaemonNotRunning`'s does, is not composed a second time).
        """
        err = cls.__new__(cls)
        ArmcalError.__init__(err, fact, remedy=remedy)
        err._restore(detail or {})
        return err

    def _restore(self, detail: Mapping[str, Any]) -> None:
        """Set what :meth:`wire_detail` sent (nothing, for most classes)."""


class ConfigError(ArmcalError, ValueError):
    """A configuration file or field is invalid."""

    exit_code = 2
    code = "config"


class InputError(ArmcalError, ValueError):
    """Bad user input: a CSV row, a hole tag, a height, an argument value."""

    exit_code = 2
    code = "input"


class Refusal(StrEnum):
    """Why the daemon refused a capture: the code a front end decides by (``detail["reason"]``
    on the wire), beside the message it shows."""

    CANCELLED = "cancelled"  # the client cancelled it
    WRONG_BOARD = "wrong_board"  # the link leads to another board than the station's
    NOT_YOUR_SESSION = "not_your_session"  # another operator's session is open
    NOT_SETTLED = "not_settled"  # the arm did not hold still within the settle timeout
    BUSY = "busy"  # another capture is under way
    ELBOW = "elbow"  # the readings show the other elbow than the tag's
    POSITION = "position"  # the tip is not at the tagged hole (``likely``: the hole it is)
    NOTHING_TO_UNDO = "nothing_to_undo"  # undo with no pose stored in the session
    DUPLICATE = "duplicate"  # the location is already captured (``pose_id``)
    UNIDENTIFIED_BOARD = "unidentified_board"  # the board's serial is empty or not printable: no board it names


class CaptureRefused(InputError):
    """The daemon refused a capture; ``detail`` holds its reasons (``reason``: a :class:`Refusal`;
    the hole it most likely is, ...)."""

    code = "capture_refused"

    def __init__(self, message: str, detail: Mapping[str, object] | None = None, *, remedy: Remedy | None = None):
        super().__init__(message, remedy=remedy)
        self.detail: dict[str, object] = dict(detail or {})

    def wire_detail(self) -> dict[str, Any]:
        return dict(self.detail)

    def _restore(self, detail: Mapping[str, Any]) -> None:
        self.detail = dict(detail)

    @property
    def refusal(self) -> Refusal | None:
        """The refusal's code, or None when there is none this version knows."""
        code = self.detail.get("reason")
        return Refusal(code) if isinstance(code, str) and code in set(Refusal) else None


class NotFound(InputError):
    """What a request names by its id (a pose, a session, a calibration) does not exist."""

    code = "not_found"


class CalibrationError(ArmcalError):
    """A calibration cannot be made from the data given."""

    exit_code = 3
    code = "calibration"


class StorageError(ArmcalError):
    """The database cannot be opened, upgraded or written."""

    exit_code = 4
    code = "storage"


class DatabaseGone(StorageError, FileNotFoundError):
    """The database file was deleted, moved away or replaced while in use."""

    exit_code = 4
    code = "database_gone"


class ProtocolError(ArmcalError):
    """A peer sent something its protocol does not allow."""

    exit_code = 5
    code = "protocol"


class BoardProtocolError(ProtocolError):
    """The board sent something the ENC3 protocol does not allow (or refused a command)."""

    code = "board_protocol"


class DaemonProtocolError(ProtocolError):
    """A message on the daemon's socket is not what the socket protocol allows."""

    code = "daemon_protocol"


class TransportError(ArmcalError):
    """A link (the serial port, the daemon's socket) is missing, busy, or went away."""

    exit_code = 6
    code = "transport"


class BoardTimeout(TransportError, TimeoutError):
    """The board did not answer within the timeout."""

    exit_code = 7
    code = "board_timeout"


class DaemonNotRunning(TransportError):
    """No daemon answers at the socket."""

    code = "daemon_not_running"

    def __init__(self, socket_path: str | Path, detail: str = ""):
        self.socket_path = str(socket_path)
        extra = f" ({detail})" if detail else ""
        super().__init__(f"no daemon at {socket_path}{extra}: start it with armcal serve")

    def wire_detail(self) -> dict[str, Any]:
        return {"socket_path": self.socket_path}

    def _restore(self, detail: Mapping[str, Any]) -> None:
        self.socket_path = str(detail.get("socket_path", ""))


def _codes(root: type[ArmcalError]) -> dict[str, type[ArmcalError]]:
    out = {root.code: root}
    for sub in root.__subclasses__():
        if sub.__module__ == __name__:
            out.update(_codes(sub))
    return out


ERRORS_BY_CODE: dict[str, type[ArmcalError]] = _codes(ArmcalError)
"""Every class of the tree by its ``code``: what a failed reply's ``code`` is rebuilt as."""
