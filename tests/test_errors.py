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


@pytest.mark.parametrize("code", list(errors.Refusal))
def test_a_refusal_comes_back_with_its_code(code):
    """A front end decides by the refusal's code, never by its message (the wire carries
    ``reason``); a code this version does not know is no code at all."""
    back = error_from_payload(error_payload(CaptureRefused("refused", {"reason": code, "pose_id": 3})))
    assert isinstance(back, CaptureRefused) and back.refusal is code and back.detail["pose_id"] == 3
    assert error_from_payload(error_payload(CaptureRefused("new", {"reason": "from_a_newer_daemon"}))).refusal is None
    assert CaptureRefused("bare").refusal is None


def test_every_refusal_the_daemon_raises_has_a_code():
    """The daemon's refusals name their reason with a Refusal, never a bare string."""
    import ast
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    for path in (root / "daq/service/commands.py", root / "daq/service/capture.py"):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Dict):
                for key, value in zip(node.keys, node.values):
                    if isinstance(key, ast.Constant) and key.value == "reason":
                        assert isinstance(value, ast.Attribute) and isinstance(value.value, ast.Name) \
                            and value.value.id == "Refusal", f"{path.name}:{node.lineno}"


def test_daemon_not_running_is_a_transport_error_naming_the_socket():
    err = DaemonNotRunning("/run/x.sock", "nothing answers")
    assert isinstance(err, TransportError) and err.exit_code == 6
    assert "/run/x.sock" in str(err) and "armcal serve" in str(err)
