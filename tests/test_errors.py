"""The one exception tree: classes by cause, standard bases where they mean the same."""

from __future__ import annotations

import pytest

from armcal import errors
from armcal.errors import (
    ArmcalError,
    BoardProtocolError,
    BoardTimeout,
    CaptureRefused,
    ConfigError,
    DaemonNotRunning,
    DaemonProtocolError,
    DatabaseGone,
    InputError,
    NotFound,
    ProtocolError,
    StorageError,
    TransportError,
)
from daq.enc3.codec import decode_frame
from daq.service.ipc import decode_message, error_from_payload, error_payload


def test_every_error_of_the_project_lives_in_one_module():
    import calibrate.errors
    import daq.service.ipc

    for name in ("CaptureRefused", "DaemonNotRunning"):
        assert getattr(daq.service.ipc, name).__module__ == errors.__name__
    # the computation package names the same classes, for the code that imports them from there
    assert all(getattr(calibrate.errors, name) is getattr(errors, name) for name in calibrate.errors.__all__)
    assert set(calibrate.errors.__all__) >= {cls.__name__ for cls in errors.ERRORS_BY_CODE.values()}


def test_the_tree_imports_nothing_but_the_standard_library():
    """Every layer imports the tree, so the tree imports no layer and no third-party package."""
    import ast
    import sys
    from pathlib import Path

    tree = ast.parse(Path(errors.__file__).read_text(encoding="utf-8"))
    named = {a.name for node in ast.walk(tree) if isinstance(node, ast.Import) for a in node.names}
    named |= {node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom) and node.module}
    assert {n.split(".")[0] for n in named} <= set(sys.stdlib_module_names) | {"__future__"}


def test_each_class_has_a_code_of_its_own():
    classes = list(errors.ERRORS_BY_CODE.values())
    assert len({cls.code for cls in classes}) == len(classes) == len(set(classes))
    assert all(errors.ERRORS_BY_CODE[cls.code] is cls for cls in classes)
    assert {CaptureRefused, NotFound, DaemonNotRunning, BoardTimeout} <= set(classes)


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


@pytest.mark.parametrize("err", [
    DatabaseGone("gone"), StorageError("full"), DaemonProtocolError("bad line"),
    CaptureRefused("moving", {"reason": "unstable"}), InputError("no reading from the board yet"),
    NotFound("no pose with id 9"), DaemonNotRunning("/run/x.sock", "nothing answers"), BoardTimeout("late"),
    CaptureRefused("moving", {"reason": "not_settled"}, remedy=errors.Remedy.SETTLE_TOLERANCE),
    ConfigError("bad field", remedy=errors.Remedy.CONFIG)], ids=lambda err: type(err).__name__)
def test_a_failed_reply_comes_back_as_the_class_it_was_with_the_same_words(err):
    """A plain InputError stays an InputError (never a refusal); a refusal is sent as what it is;
    a DaemonNotRunning is not worded twice ("no daemon at no daemon at ...")."""
    sent = error_payload(err)
    assert sent["code"] == err.code and sent["type"] == type(err).__name__
    back = error_from_payload(sent)
    assert type(back) is type(err) and str(back) == str(err) and back.exit_code == err.exit_code
    assert back.fact == err.fact and back.remedy is err.remedy and back.wire_detail() == err.wire_detail()
    assert sent["refused"] is isinstance(err, InputError)  # refused as not valid, rather than failed


def test_a_reply_of_an_older_daemon_or_a_newer_one_still_reads():
    """Without a code (an older daemon): by its class name, a refusal as CaptureRefused; a code
    this version does not know: the tree's root, with the daemon's words."""
    old = error_from_payload({"type": "StorageError", "message": "full"})
    assert type(old) is StorageError and str(old) == "full"
    refused = error_from_payload({"type": "InputError", "refused": True, "reason": "busy", "message": "busy"})
    assert type(refused) is CaptureRefused and refused.refusal is errors.Refusal.BUSY
    new = error_from_payload({"code": "from_a_newer_daemon", "type": "Novel", "message": "m; words",
                              "fact": "m", "remedy": "a_newer_remedy"})
    assert type(new) is ArmcalError and str(new) == "m; words"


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
