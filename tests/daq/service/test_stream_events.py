"""The reading stream (and the greeting) come to a client typed: one model an event, and an unknown event
still comes through.

``DaemonClient.subscribe`` reads each line of the stream into its model
(:func:`daq.service.replies.parse_event`): a reading is a ``ReadingEvent``
whose ``data`` is a ``Reading``, a board event a ``BoardEvent``, the daemon's
last word a ``ClosingEvent``; an event this client does not know (a newer
daemon's) is an ``UnknownEvent`` with its name and members, never an error;
a known event that lacks what its model needs is a protocol error.  A scripted
daemon on a real Unix socket says exactly what the client reads; the real
daemon over the simulated board shows its events read the same way.
"""

from __future__ import annotations

import json
import socket
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from daemon_support import move_to, running_daemon, settings_for, sim_board

from calibrate.errors import DaemonProtocolError
from daq.service.ipc import PROTOCOL_VERSION, DaemonClient, encode_message
from daq.service.replies import (
    BoardEvent,
    CaptureReply,
    ClosingEvent,
    LatestReply,
    NextReply,
    Reading,
    ReadingEvent,
    StatusReply,
    UnknownEvent,
    parse_event,
)

READING = {
    "seq": 41, "t_us": 410_000, "flags": 0, "words": [512, 256, 700], "counts": [512, 256, 700],
    "valid": [True, True, True], "reasons": [None, None, None], "warnings": [False, False, False],
    "host_utc": "2026-12-21T14:00:00.000000Z", "host_monotonic_s": 1234.5, "age_s": 0.004, "stale": False,
    "fresh_limit_s": 0.5, "model": "nominal", "angles_deg": [10.0, -20.0, 90.0], "tip_m": [-0.3, 0.02, 0.04],
    "elbow": "up", "tip_u_mm": 0.41,
}


@contextmanager
def scripted_daemon(path: Path, lines: list[dict[str, Any]]) -> Iterator[list[dict[str, Any]]]:
    """A socket that greets, grants one ``subscribe`` and sends ``lines``, then closes; yields the requests read."""
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(str(path))
    listener.listen(1)
    listener.settimeout(10.0)
    requests: list[dict[str, Any]] = []

    def serve() -> None:
        conn, _ = listener.accept()
        with conn, conn.makefile("rb") as fh:
            conn.sendall(encode_message({"armcal": "daemon", "protocol": PROTOCOL_VERSION, "pid": 1}))
            req = json.loads(fh.readline())
            requests.append(req)
            conn.sendall(encode_message({"id": req["id"], "ok": True, "result": {"rate_hz": req["rate_hz"]}}))
            for line in lines:
                conn.sendall(encode_message(line))

    server = threading.Thread(target=serve, daemon=True)
    server.start()
    try:
        yield requests
    finally:
        server.join(timeout=10.0)
        listener.close()


@pytest.mark.timeout(30)
def test_the_stream_yields_typed_events_and_an_unknown_one_comes_through(tmp_path):
    sock = tmp_path / "armcal.sock"
    lines = [
        {"event": "reading", "data": READING},
        {"event": "board", "kind": "disconnected", "detail": {"error": "EOF"}},
        {"event": "calibration_promoted", "id": 7, "sum_rms_mm": 0.8},  # not (yet) known to this client
        {"event": "reading", "data": {**READING, "seq": 42, "angles_deg": None, "tip_m": None, "elbow": None,
                                      "tip_u_mm": None, "valid": [True, False, True],
                                      "reasons": [None, "magnet_low", None]}},
        {"event": "closing", "reason": "sent nothing for 30 s"},
    ]
    with scripted_daemon(sock, lines) as requests, DaemonClient(sock, timeout_s=5.0) as client:
        greeting = client.greeting  # read typed as well, a field a daemon leaves out as None
        assert greeting is not None and greeting.pid == 1 and greeting.session_id is None and greeting.board == {}
        events = list(client.subscribe(rate_hz=5))
    assert requests == [{"id": 1, "cmd": "subscribe", "rate_hz": 5.0}]
    assert [type(e) for e in events] == [ReadingEvent, BoardEvent, UnknownEvent, ReadingEvent, ClosingEvent]

    reading, board, unknown, invalid, closing = events
    assert isinstance(reading, ReadingEvent) and isinstance(reading.data, Reading)
    assert reading.data.tip_m == (-0.3, 0.02, 0.04) and reading.data.angles_deg == (10.0, -20.0, 90.0)
    assert reading.data.counts == (512, 256, 700) and reading.data.tip_u_mm == 0.41
    assert isinstance(board, BoardEvent) and board.kind == "disconnected" and board.detail == {"error": "EOF"}
    assert isinstance(unknown, UnknownEvent)
    assert unknown.event == "calibration_promoted" and unknown.data == {"id": 7, "sum_rms_mm": 0.8}
    assert isinstance(invalid, ReadingEvent) and invalid.data.tip_m is None and invalid.data.valid[1] is False
    assert isinstance(closing, ClosingEvent) and closing.reason == "sent nothing for 30 s"


@pytest.mark.timeout(30)
def test_a_known_event_without_what_its_model_needs_is_a_protocol_error(tmp_path):
    sock = tmp_path / "armcal.sock"
    broken = {k: v for k, v in READING.items() if k != "counts"}
    with (scripted_daemon(sock, [{"event": "reading", "data": broken}]), DaemonClient(sock, timeout_s=5.0) as client,
          pytest.raises(DaemonProtocolError, match=r"reading event does not read: data\.counts")):
        next(client.subscribe(rate_hz=5))


def test_an_event_dumps_back_to_the_line_it_was_read_from():
    """What a model of the stream dumps (mode="json") is the daemon's line again: the page gets the same JSON."""
    for line in ({"event": "reading", "data": READING}, {"event": "board", "kind": "stall", "detail": {}},
                 {"event": "closing", "reason": "the most behind"}):
        assert parse_event(line).model_dump(mode="json") == line


@pytest.mark.timeout(60)
def test_the_daemon_streams_readings_that_read_as_models_and_its_replies_dump_back_whole(tmp_path):
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board)
        with running_daemon(settings), DaemonClient(settings.socket) as client:
            with DaemonClient(settings.socket) as stream:
                event = next(e for e in stream.subscribe(rate_hz=10) if isinstance(e, ReadingEvent))
            # what the web console hands the page is the model dumped: it must be the daemon's JSON, whole
            move_to(board, client, "C7", 40, "up")
            answers = [(CaptureReply, client.request("capture", timeout_s=30, hole="C7", height_mm=40)),
                       (StatusReply, client.request("status")), (LatestReply, client.request("latest")),
                       (NextReply, client.request("next", timeout_s=60, n=3))]
            for model, raw in answers:
                assert model.model_validate(raw).model_dump(mode="json") == raw, model.__name__
    r = event.data
    assert isinstance(r, Reading) and all(r.valid) and r.stale is False
    assert r.tip_m is not None and len(r.tip_m) == 3 and r.angles_deg is not None and len(r.angles_deg) == 3
    assert r.elbow in ("up", "down") and r.tip_u_mm is not None and r.tip_u_mm > 0
