"""The station service's command table: one handler a request model, one lookup to dispatch.

The table is checked against :data:`daq.service.requests.MODELS` (no model
without its handler, no handler without its model), each handler is called
through :meth:`StationService.handle` on a service with a database and no
board, and a running daemon still answers an unknown command with the one
line it always gave.
"""

from __future__ import annotations

import ast
import json
import socket
import time
import typing
from pathlib import Path

import pytest
from daemon_support import running_daemon, settings_for, sim_board
from support import FakeClock

from calibrate.errors import InputError
from daq.enc3.link_stats import Reading
from daq.service import commands, daemon
from daq.service.commands import (
    COMMANDS,
    CancelPending,
    CaptureJob,
    ClientFigures,
    StationService,
    Stream,
)
from daq.service.replies import REPLIES, EndReply, StatusReply
from daq.service.requests import (
    MAX_SUBSCRIBE_HZ,
    MIN_SUBSCRIBE_HZ,
    MODELS,
    CancelRequest,
    CaptureRequest,
    SeatRequest,
    SubscribeRequest,
    parse_request,
)
from daq.settings import Settings
from daq.store.storage import PoseRecord, open_store

UNKNOWN = ("unknown command 'bogus' (known: cancel, capture, end, latest, list, next, plan, seat, session, "
           "status, subscribe, undo)")


def test_every_request_model_has_exactly_one_handler_and_every_handler_a_model():
    assert set(COMMANDS) == set(MODELS.values())
    assert len(set(COMMANDS.values())) == len(COMMANDS)  # no handler answers two models
    for model, handler in COMMANDS.items():
        assert getattr(StationService, handler.__name__) is handler  # a method of the service
        assert typing.get_type_hints(handler)["req"] is model, handler.__name__


@pytest.fixture
def service(tmp_path):
    figures = ClientFigures(clients=3, subscribers=1, dropped_events=7)
    svc = StationService(Settings(db=tmp_path / "armcal.sqlite", socket=tmp_path / "run" / "armcal.sock",
                                  port="/dev/null", reading_fresh_s=60.0), client_figures=lambda: figures)
    svc.open_database()
    svc.new_session("ana")
    yield svc
    svc.close()


def ask(svc: StationService, **raw):
    return svc.handle(parse_request(raw))


def test_the_connection_markers_come_from_the_table(service):
    assert ask(service, cmd="subscribe", rate_hz=1000.0) == Stream(MAX_SUBSCRIBE_HZ)
    assert ask(service, cmd="subscribe", rate_hz=1e-9) == Stream(MIN_SUBSCRIBE_HZ)
    assert ask(service, cmd="subscribe", rate_hz=4.0) == Stream(4.0)
    assert ask(service, cmd="cancel") == CancelPending()
    job = ask(service, cmd="capture", hole="C7", height_mm=40.0)
    assert isinstance(job, CaptureJob)
    assert not service.capture_lock.locked()  # nothing runs until the connection runs the job


def test_the_other_handlers_answer_through_one_lookup(service):
    sid = service.session_id
    status = ask(service, cmd="status")
    assert isinstance(status, StatusReply)
    assert status.daemon.clients == 3 and status.daemon.subscribers == 1
    assert status.daemon.dropped_events == 7 and status.daemon.operator == "ana"
    assert status.board.connected is False and status.poses.stored == 0
    assert ask(service, cmd="list").session_id == sid and ask(service, cmd="list").poses == ()
    with pytest.raises(InputError, match="no reading from the board yet"):
        ask(service, cmd="latest")
    def received(seq: int, age_s: float) -> None:
        service.on_reading(Reading(seq=seq, t_us=90, flags=0, words=(0, 0, 0), counts=(512, 256, 700),
                                   valid=(True, True, True), reasons=(None, None, None),
                                   warnings=(False, False, False),
                                   host_monotonic_s=time.monotonic() - age_s, host_utc="2026-01-01T00:00:00Z"))

    received(8, 120.0)  # two minutes old: past any freshness limit (at most 60 s)
    reading = ask(service, cmd="latest").reading
    assert reading.stale is True and reading.age_s >= 120.0 and reading.counts == (512, 256, 700)
    assert reading.tip_m is None and reading.angles_deg is None and reading.elbow is None
    assert ask(service, cmd="status").board.last_reading_stale is True
    received(9, 0.0)
    reading = ask(service, cmd="latest").reading  # fresh: this service's limit is 60 s
    assert reading.seq == 9 and reading.counts == (512, 256, 700) and reading.model == "nominal"
    assert reading.stale is False and len(reading.tip_m or ()) == 3
    assert ask(service, cmd="status").board.last_reading_stale is False
    assert ask(service, cmd="plan").remaining == ask(service, cmd="plan").plan
    assert len(ask(service, cmd="next", n=2).plan) == 2
    new = ask(service, cmd="session", operator="bo")
    assert new.operator == "bo" and new.session_id != sid
    assert ask(service, cmd="end") == EndReply(session_id=new.session_id, ended=True)
    assert service.session_id is None
    with open_store(service.settings.db) as store:
        assert all(s.ended_utc for s in store.sessions.rows())


def test_every_request_model_has_one_reply_model_and_its_handler_returns_it():
    assert set(REPLIES) == set(MODELS.values())
    for model, handler in COMMANDS.items():
        returns = typing.get_type_hints(handler)["return"]
        if model in (CaptureRequest, SeatRequest, SubscribeRequest, CancelRequest):  # markers the connection acts on
            continue
        assert returns is REPLIES[model], handler.__name__


def _private_reaches(path: Path) -> list[str]:
    """``x._name`` where ``x`` is not ``self``: one object reading another's private attribute."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    return [
        f"{path.name}:{node.lineno} {ast.unparse(node)}"
        for node in ast.walk(tree)
        if isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__")
        and not (isinstance(node.value, ast.Name) and node.value.id == "self")
    ]


def _any_parameters(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    return [
        f"{path.name}:{fn.lineno} {fn.name}({arg.arg})"
        for fn in ast.walk(tree) if isinstance(fn, (ast.FunctionDef, ast.Lambda))
        for arg in [*fn.args.posonlyargs, *fn.args.args, *fn.args.kwonlyargs]
        if isinstance(fn, ast.FunctionDef) and arg.annotation is not None and ast.unparse(arg.annotation) == "Any"
    ]


def test_the_daemon_and_the_service_use_each_other_only_through_public_names():
    paths = [Path(daemon.__file__), Path(commands.__file__)]
    assert [r for p in paths for r in _private_reaches(p)] == []
    assert [a for p in paths for a in _any_parameters(p)] == []


@pytest.mark.timeout(60)
def test_an_unknown_command_gets_the_one_line_error_it_always_got(tmp_path):
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board)
        with running_daemon(settings, operator="ana") as served:
            sid = served.session_id
            with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
                sock.settimeout(10.0)
                sock.connect(str(settings.socket))
                fh = sock.makefile("rb")
                json.loads(fh.readline())  # the greeting
                sock.sendall(b'{"id": 5, "cmd": "bogus"}\n{"id": 6, "cmd": "status"}\n')
                reply = json.loads(fh.readline())
                after = json.loads(fh.readline())
                fh.close()
            assert reply == {"id": 5, "ok": False,
                             "error": {"type": "InputError", "code": "input", "message": UNKNOWN, "fact": UNKNOWN,
                                       "refused": True}}
            assert after["id"] == 6 and after["ok"] is True  # the connection goes on
            assert served.session_id == sid


def test_status_reads_the_database_at_most_once_a_second_and_at_once_after_this_service_wrote(service, monkeypatch):
    import types

    clock = FakeClock(1000.0)
    monkeypatch.setattr(commands, "time", types.SimpleNamespace(monotonic=clock, sleep=time.sleep))
    reads = []
    real = service.store.poses.count
    monkeypatch.setattr(service.store.poses, "count", lambda *a, **k: reads.append(1) or real(*a, **k))
    first = ask(service, cmd="status")
    for _ in range(5):  # many viewers within the second: one read
        assert ask(service, cmd="status").poses == first.poses
    assert len(reads) == 1
    clock.advance(commands.STATUS_DB_S + 0.001)
    ask(service, cmd="status")
    assert len(reads) == 2
    ask(service, cmd="session", operator="bo")  # this service wrote: the next status reads again
    assert ask(service, cmd="status").daemon.operator == "bo" and len(reads) == 3
    before = ask(service, cmd="status").poses.stored
    service.store.poses.import_records([PoseRecord(hole="C7", height_mm=40.0, x_m=-0.26, y_m=-0.02, z_m=0.04, elbow="up",
                                           count1=1, count2=2, count3=3)])  # as another process would
    assert ask(service, cmd="status").poses.stored == before and len(reads) == 3
    clock.advance(commands.STATUS_DB_S + 0.001)  # within the second, then seen
    assert ask(service, cmd="status").poses.stored == before + 1 and len(reads) == 4


def test_a_session_takes_the_temperature_given_else_the_configured_one(tmp_path):
    from calibrate.station import StationConfig

    station = StationConfig.model_validate({"environment": {"temperature_c": 19.5}})
    svc = StationService(Settings(db=tmp_path / "armcal.sqlite", socket=tmp_path / "run" / "armcal.sock",
                                  port="/dev/null", station=station))
    svc.open_database()
    try:
        default = ask(svc, cmd="session", operator="ana")
        assert (default.temperature_c, default.temperature_warning) == (19.5, None)
        hot = ask(svc, cmd="session", operator="ana", temperature_c=30)
        assert hot.temperature_warning == "30 °C is outside the station's allowed range 18 to 22 °C"
        with pytest.raises(InputError, match="temperature_c"):
            ask(svc, cmd="session", operator="ana", temperature_c=float("nan"))
        with open_store(svc.settings.db) as store:
            assert [s.temperature_c for s in store.sessions.rows()] == [19.5, 30.0]
    finally:
        svc.close()
