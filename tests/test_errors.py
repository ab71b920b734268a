"""The one exception tree: classes by cause, standard bases where they mean the same."""

from __future__ import annotations

import pytest

from calibrate import errors
from calibrate.errors import (
    ArmcalError,
    BoardProtocolError,
    BoardTimeout,
    CaptureRefused,
    ConfigError,
    DaemonNotRunning,
    DaemonProtocolError,
    DatabaseGone,
    InputError,
    ProtocolError,
    StorageError,
    TransportError,
)
from daq.enc3.codec import decode_frame
from daq.service.ipc import decode_message, error_from_payload, error_payload


def test_every_error_of_the_project_lives_in_one_module():
    import daq.service.ipc

    for name in ("CaptureRefused", "DaemonNotRunning"):
        assert getattr(daq.service.ipc, name).__module__ == errors.__name__


@pytest.mark.parametrize(
    "cls, standard, code",
    [
        (BoardTimeout, TimeoutError, 7),
        (InputError, ValueError, 2),
        (ConfigError, ValueError, 2),
        (DatabaseGone, FileNotFoundError, 4),
    ],
)
def test_standard_bases_where_they_fit(cls, standard, code):
    err = cls("what went wrong")
    assert isinstance(err, standard) and isinstance(err, ArmcalError)
    assert str(err) == "what went wrong" and err.exit_code == code


def test_the_board_and_the_socket_have_their_own_protocol_errors():
    with pytest.raises(BoardProtocolError):
        decode_frame(b"\x00\x01")
    with pytest.raises(DaemonProtocolError):
        decode_message(b"not json\n")
    assert not issubclass(BoardProtocolError, DaemonProtocolError)
    assert issubclass(BoardProtocolError, ProtocolError) and issubclass(DaemonProtocolError, ProtocolError)


@pytest.mark.parametrize("err", [DatabaseGone("gone"), StorageError("full"), DaemonProtocolError("bad line"),
                                 CaptureRefused("moving", {"reason": "unstable"})])
def test_a_failed_reply_comes_back_as_the_class_it_was(err):
    back = error_from_payload(error_payload(err))
    assert type(back) is type(err) and str(back) == str(err) and back.exit_code == err.exit_code


def test_daemon_not_running_is_a_transport_error_naming_the_socket():
    err = DaemonNotRunning("/run/x.sock", "nothing answers")
    assert isinstance(err, TransportError) and err.exit_code == 6
    assert "/run/x.sock" in str(err) and "armcal serve" in str(err)
