"""The daemon in this process, over the simulated board on a real pty.

Captures go through the socket exactly as a client sends them; the rows are
read back from SQLite through a second connection.
"""

from __future__ import annotations

import json
import math
import os
import socket
import stat
import subprocess
import threading
import time

import pytest
from daemon_support import ARMCAL, move_to, running_daemon, settings_for, sim_board
from support import wait_for

from calibrate.errors import CaptureRefused, InputError, Remedy, TransportError
from calibrate.station import plate_hole
from daq.cli.remedies import worded
from daq.enc3.codec import BootReason, EncoderWord
from daq.service.commands import MIN_WINDOW_FRACTION
from daq.service.daemon import Daemon
from daq.service.ipc import DaemonClient
from daq.service.replies import ReadingEvent
from daq.store.record import CalibrationRecord
from daq.store.storage import open_store
from daq.store.tables import FittedValues
from firmware_sim.board import Fault

PLAN = [("B3", 0.0, "up"), ("H12", 40.0, "down"), ("E7", 80.0, "up"), ("I2", 0.0, "down"),
        ("A14", 40.0, "up"), ("F9", 80.0, "down")]


def capture_at(board, client, hole, height, elbow, **kw):
    counts = move_to(board, client, hole, height, elbow)
    result = client.request("capture", timeout_s=30, hole=hole, height_mm=height, **kw)
    return counts, result


def assert_row_is_capture(row, counts, hole, height, elbow, station):
    target = plate_hole(station.plate, hole, height)
    assert (row.hole, row.height_mm, row.elbow) == (target.label, height, elbow)
    assert (row.x_m, row.y_m, row.z_m) == target.position_m
    assert row.counts == counts
    assert [EncoderWord.decode(w).count for w in (row.word1, row.word2, row.word3)] == list(counts)
    assert row.window_n >= 10 and row.window_spread_counts == 0
    assert not row.excluded and not row.forced and row.status == "ok"


@pytest.mark.timeout(90)
def test_captures_hole_to_hole_are_stored_exactly(tmp_path):
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board)
        with running_daemon(settings, operator="ana") as daemon, DaemonClient(settings.socket) as client:
            greeting = client.greeting
            assert greeting is not None and greeting.armcal == "daemon" and greeting.protocol == 1
            assert greeting.board["serial"] == "SIM00001" and greeting.pid == os.getpid()
            assert stat.S_IMODE(os.stat(settings.socket).st_mode) == 0o660
            taken = []
            for hole, height, elbow in PLAN[:4]:
                counts, r = capture_at(board, client, hole, height, elbow)
                assert r["pose"]["elbow"] == elbow  # inferred from the angles
                taken.append((counts, r))
            assert r["session_poses"] == 4 and r["calibration_possible"] is False
            assert "at least 8 are needed, 4 more" in r["calibration_reason"]
            sid = daemon.session_id
        with open_store(settings.db) as store:
            rows = store.poses.rows(include_excluded=True)
            assert [p.id for p in rows] == [r["pose"]["id"] for _, r in taken]
            for row, (counts, r), (hole, height, elbow) in zip(rows, taken, PLAN):
                assert row.model_dump() == r["pose"]  # the reply is the committed row
                assert_row_is_capture(row, counts, hole, height, elbow, settings.station)
                assert row.session_id == sid
            session = store.sessions.get(sid)
            assert session.operator == "ana" and session.board_serial == "SIM00001"
            assert session.firmware == "1.4" and session.ended_utc is not None
            assert json.loads(session.station_json)["plate"]["pitch_m"] == 0.02
    assert not settings.socket.exists()


@pytest.mark.timeout(90)
def test_the_temperature_at_capture_is_stored_with_its_session_and_checked_against_the_range(tmp_path):
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board)
        with running_daemon(settings, operator="ana"), DaemonClient(settings.socket) as client:
            _, first = capture_at(board, client, *PLAN[0], temperature_c=20.5)
            assert (first["temperature_c"], first["temperature_warning"]) == (20.5, None)
            _, same = capture_at(board, client, *PLAN[1], temperature_c=20.5)
            assert same["session_id"] == first["session_id"]  # the same room: the same session
            _, warm = capture_at(board, client, *PLAN[2], temperature_c=23.5)
            assert warm["session_id"] != first["session_id"]  # another temperature: a session of its own
            assert warm["temperature_warning"] == "23.5 °C is outside the station's allowed range 18 to 22 °C"
            with pytest.raises(InputError, match="temperature_c"):
                client.request("capture", timeout_s=30, hole="B3", height_mm=0.0, temperature_c=293.15)
        with open_store(settings.db) as store:
            sessions = {s.id: s for s in store.sessions.rows()}
            assert sessions[first["session_id"]].temperature_c == 20.5
            assert sessions[warm["session_id"]].temperature_c == 23.5 and sessions[warm["session_id"]].operator == "ana"
            assert [p.session_id for p in store.poses.rows()] == [first["session_id"]] * 2 + [warm["session_id"]]


@pytest.mark.timeout(90)
def test_wrong_hole_and_missing_gauge_block_are_refused_and_force_is_recorded(tmp_path):
    with sim_board(tmp_path, seed=4) as board:
        settings = settings_for(tmp_path, board)
        with open_store(settings.db) as store:  # a calibration as good as the true arm
            cal = store.calibrations.add(CalibrationRecord(), FittedValues(board.true_params, [], method="lm",
                param_set="full"), activate=True)
        with running_daemon(settings) as _, DaemonClient(settings.socket) as client:
            move_to(board, client, "D9", 40, "up")
            with pytest.raises(CaptureRefused, match=r"most likely D9 at 40 mm") as wrong:
                client.request("capture", timeout_s=30, hole="D10", height_mm=40)
            assert wrong.value.detail["likely"]["hole"] == "D9"
            assert f"calibration {cal}" in str(wrong.value)
            move_to(board, client, "G4", 0, "down")  # the operator forgot the 40 mm block
            with pytest.raises(CaptureRefused, match=r"gauge block missing") as gauge:
                client.request("capture", timeout_s=30, hole="G4", height_mm=40)
            assert gauge.value.detail["likely"] == {"hole": "G4", "height_mm": 0.0,
                                                    "distance_mm": gauge.value.detail["likely"]["distance_mm"]}
            with pytest.raises(CaptureRefused, match="not elbow up"):
                client.request("capture", timeout_s=30, hole="G4", height_mm=0, elbow="up")
            assert client.request("list")["poses"] == []
            forced = client.request("capture", timeout_s=30, hole="G4", height_mm=40, force=True, note="test")
            assert forced["pose"]["forced"] is True and forced["pose"]["status"].startswith("forced: ")
            assert forced["pose"]["note"] == "test"
        with open_store(settings.db) as store:
            rows = store.poses.rows()
            assert len(rows) == 1 and rows[0].forced and rows[0].hole == "G4" and rows[0].height_mm == 40.0


@pytest.mark.timeout(90)
def test_before_any_calibration_a_neighbouring_hole_is_refused(tmp_path):
    # on this simulated arm the nominal model puts E8 within the 15 mm tolerance of F8
    with sim_board(tmp_path, seed=3) as board:
        settings = settings_for(tmp_path, board)
        with running_daemon(settings) as _, DaemonClient(settings.socket) as client:
            move_to(board, client, "E8", 40, "up")
            with pytest.raises(CaptureRefused, match=r"most likely E8 at 40 mm") as wrong:
                client.request("capture", timeout_s=30, hole="F8", height_mm=40)
            assert "nominal model" in str(wrong.value) and wrong.value.detail["distance_mm"] < 15.0
            assert wrong.value.detail["likely"]["hole"] == "E8"
            stored = client.request("capture", timeout_s=30, hole="E8", height_mm=40)
            assert stored["pose"]["hole"] == "E8" and not stored["pose"]["forced"]
        with open_store(settings.db) as store:
            assert [p.hole for p in store.poses.rows()] == ["E8"]


@pytest.mark.timeout(90)
def test_bad_tags_duplicates_and_undo(tmp_path):
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board)
        with running_daemon(settings) as _, DaemonClient(settings.socket) as client:
            for hole, height, msg in (("K7", 0, "not on the plate"), ("C7", 20, "not a plate height"),
                                      ("7C", 0, "not a plate label")):
                with pytest.raises(CaptureRefused, match=msg):
                    client.request("capture", hole=hole, height_mm=height)
            with pytest.raises(CaptureRefused, match="nothing to undo"):
                client.request("undo")
            _, first = capture_at(board, client, "C7", 40, "up")
            with pytest.raises(CaptureRefused, match="already captured at this station as pose") as refused:
                client.request("capture", timeout_s=30, hole="C7", height_mm=40)
            # the refusal names the earlier pose; the remedy's command is the client's to word
            assert refused.value.detail["pose_id"] == first["pose"]["id"]
            assert refused.value.detail["reason"] == "duplicate" and "--" not in str(refused.value)
            undone = client.request("undo")
            assert undone["pose"]["id"] == first["pose"]["id"] and undone["pose"]["excluded"] is True
            again = client.request("capture", timeout_s=30, hole="C7", height_mm=40)
            listed = client.request("list")
            assert [(p["id"], p["excluded"]) for p in listed["poses"]] == [
                (first["pose"]["id"], True), (again["pose"]["id"], False)]
            assert listed["session_poses"] == 1 and listed["calibration_possible"] is False
            planned = client.request("next", n=5, timeout_s=60)
            nxt = planned["plan"]  # planned from every pose of the station, never one it already holds
            assert len(nxt) == 5 and ("C7", 40.0, "up") not in [(s["hole"], s["height_mm"], s["elbow"]) for s in nxt]
            assert planned["n_taken"] == 1 and planned["model"] == "nominal"
            assert all(s["predicted_max_u_mm"] < planned["current_max_u_mm"] for s in nxt)
        with open_store(settings.db) as store:
            assert store.poses.count() == 1 and store.poses.count(include_excluded=True) == 2


@pytest.mark.timeout(90)
def test_an_arm_that_does_not_settle_is_refused_with_the_reason(tmp_path):
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board)
        with running_daemon(settings) as _, DaemonClient(settings.socket) as client:
            move_to(board, client, "C7", 40, "up")
            board.inject(Fault.JITTER, counts=3)
            with pytest.raises(CaptureRefused, match=r"did not settle within 1 s: joint \d moved") as moved:
                client.request("capture", timeout_s=30, hole="C7", height_mm=40, settle_timeout_s=1.0)
            board.inject(Fault.JITTER, counts=0)
            board.inject(Fault.ENCODER_STATUS, joint=1, flag="ocf", count=300)  # 3 s at 100 Hz
            with pytest.raises(CaptureRefused, match=r"did not settle within 1 s: joint 2 encoder reading invalid \(ocf\)"):
                client.request("capture", timeout_s=30, hole="C7", height_mm=40, settle_timeout_s=1.0)
            assert moved.value.detail["reason"] == "not_settled"
            assert "settle tolerance 1 count(s) over 0.3 s" in str(moved.value)
            # the library says the remedy in its words, the command line with its flag
            assert moved.value.remedy is Remedy.SETTLE_TOLERANCE and "--" not in str(moved.value)
            assert "raise settle_tolerance_counts" in str(moved.value)
            assert "a larger --settle-tolerance" in worded(moved.value)
            assert client.request("list")["poses"] == []


@pytest.mark.timeout(90)
def test_a_wider_settle_tolerance_accepts_a_flickering_reading(tmp_path):
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board, settle_tolerance_counts=3)
        with running_daemon(settings) as _, DaemonClient(settings.socket) as client:
            move_to(board, client, "C7", 40, "up")
            board.inject(Fault.JITTER, counts=1)  # +-1 count: a spread of 2
            r = client.request("capture", timeout_s=30, hole="C7", height_mm=40, settle_timeout_s=5.0)
            assert r["pose"]["window_spread_counts"] <= 3


@pytest.mark.timeout(90)
def test_a_cancelled_capture_is_never_stored_nor_one_whose_client_left(tmp_path):
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board, settle_timeout_s=20.0)
        with running_daemon(settings) as daemon, DaemonClient(settings.socket) as client:
            move_to(board, client, "C7", 40, "up")
            board.inject(Fault.JITTER, counts=3)  # the arm never settles while this lasts
            outcome = {}

            def capture():
                try:
                    outcome["result"] = client.request("capture", timeout_s=30, hole="C7", height_mm=40)
                except CaptureRefused as err:
                    outcome["refused"] = err

            t = threading.Thread(target=capture)
            t.start()
            wait_for(lambda: any(c.capture_busy for c in list(daemon.clients)),
                     what="the capture to be pending")
            assert client.send_cancel()
            t.join(timeout=10)
            assert "result" not in outcome and outcome["refused"].detail["reason"] == "cancelled"
            assert "nothing stored" in str(outcome["refused"])
            board.inject(Fault.JITTER, counts=0)
            # the connection goes on serving after a cancel
            assert client.request("list")["poses"] == []

            # a client that disconnects during settling cancels its capture
            board.inject(Fault.JITTER, counts=3)
            raw = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            raw.connect(str(settings.socket))
            raw.sendall(b'{"id": 1, "cmd": "capture", "hole": "C7", "height_mm": 40}\n')
            wait_for(lambda: sum(c.capture_busy for c in list(daemon.clients)) == 1,
                     what="the second capture to be pending")
            raw.close()
            wait_for(lambda: not any(c.capture_busy for c in list(daemon.clients)),
                     what="the abandoned capture to end")
            board.inject(Fault.JITTER, counts=0)
            assert client.request("list")["poses"] == [] and daemon.store.poses.count() == 0


@pytest.mark.timeout(120)
def test_unplug_and_board_reset_mid_session_lose_nothing(tmp_path):
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board)
        with running_daemon(settings) as daemon, DaemonClient(settings.socket) as client:
            done = [capture_at(board, client, *PLAN[i]) for i in range(2)]
            board.inject(Fault.UNPLUG, seconds=1.5)
            wait_for(lambda: not client.request("status")["board"]["connected"], what="the unplug to be seen")
            with pytest.raises(CaptureRefused, match="no reading from the board"):
                client.request("capture", timeout_s=30, hole=PLAN[2][0], height_mm=PLAN[2][1], settle_timeout_s=0.5)
            wait_for(lambda: client.request("status")["board"]["connected"], what="the board to come back")
            done += [capture_at(board, client, *PLAN[i]) for i in (2, 3)]
            board.inject(Fault.RESET, reason=BootReason.BROWN_OUT)
            wait_for(lambda: client.request("status")["board"]["stats"]["board_resets"] == 1, what="the reset")
            done += [capture_at(board, client, *PLAN[i]) for i in (4, 5)]
            st = client.request("status")
            assert st["board"]["stats"]["reconnects"] >= 1 and st["board"]["stats"]["disconnects"] >= 1
            assert st["board"]["events"].get("boot") == 1 and st["poses"]["session"] == 6
            sid = daemon.session_id
        with open_store(settings.db) as store:
            rows = store.poses.rows(session_id=sid)
            assert len(rows) == 6
            for row, (counts, r), (hole, height, elbow) in zip(rows, done, PLAN):
                assert row.model_dump() == r["pose"]
                assert_row_is_capture(row, counts, hole, height, elbow, settings.station)


class SlowDrift:
    """The operator's hand still on the arm: joint 3 creeps 1 count per 100 ms (a sawtooth of 4 counts).

    Over the 0.3 s settle window that is 2-3 counts (more than the 1-count tolerance); over
    70 ms it is at most 1.  The board latches each SAMPLE at the pose of its own latch time
    (``set_motion``), so every reading shows the creep however busy the machine is: a thread
    moving the arm could be held up for a whole settle window under load, and the arm would
    then really stand still for that long.
    """

    def __init__(self, board, angles_deg, client=None):
        self.board, self.base = board, tuple(float(a) for a in angles_deg)
        self.client = client
        self.t0 = 0.0

    def angles_at(self, t: float) -> tuple[float, float, float]:
        counts = ((t - self.t0) / 0.1) % 4.0
        return (self.base[0], self.base[1], self.base[2] + counts * 360.0 / 1024)

    def __enter__(self):
        self.t0 = time.monotonic()
        self.board.set_motion(self.angles_at)
        if self.client is not None:
            # until the daemon holds readings latched a whole settle window into the drift, a
            # window may still be mostly the arm at rest before it (and rightly pass as settled)
            wait_for(lambda: self.client.request("latest")["reading"]["host_monotonic_s"] >= self.t0 + 0.35,
                     what="a settle window of the drift in the daemon's readings")
        return self

    def __exit__(self, *exc):
        self.board.set_motion(None)


def _break_link(board, client, fault):
    before = client.request("status")["board"]["stats"]["reconnects"]
    if fault == "stall":
        board.inject(Fault.STALL, seconds=3.0)
    else:
        board.inject(Fault.UNPLUG, seconds=1.5)
    wait_for(lambda: not client.request("status")["board"]["connected"], what=f"the {fault} to be seen")
    return before


@pytest.mark.slow
@pytest.mark.timeout(120)
@pytest.mark.parametrize("fault", ["stall", "unplug"])
def test_right_after_a_reconnect_the_settle_window_is_whole_and_a_moving_arm_is_refused(tmp_path, fault):
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board)
        with running_daemon(settings) as _, DaemonClient(settings.socket) as client:
            move_to(board, client, "C7", 40, "up")
            with SlowDrift(board, board.angles_deg, client):
                # in normal streaming the moving arm is refused ...
                with pytest.raises(CaptureRefused, match=r"did not settle within 1.5 s: joint 3 moved"):
                    client.request("capture", timeout_s=30, hole="C7", height_mm=40, force=True,
                                   settle_timeout_s=1.5)
                # ... and asked for while the link is down, it is refused just the same once it is back
                reconnects = _break_link(board, client, fault)
                with pytest.raises(CaptureRefused, match=r"did not settle within 8 s: joint 3 moved") as moved:
                    client.request("capture", timeout_s=30, hole="C7", height_mm=40, force=True,
                                   settle_timeout_s=8.0)
                assert moved.value.detail["reason"] == "not_settled"
                assert client.request("status")["board"]["stats"]["reconnects"] == reconnects + 1
            assert client.request("list")["poses"] == []
            # the arm at rest, asked for while the link is down: stored on a whole window of fresh readings
            counts = move_to(board, client, "C7", 40, "up")
            _break_link(board, client, fault)
            result = client.request("capture", timeout_s=30, hole="C7", height_mm=40, settle_timeout_s=10.0)
            pose = result["pose"]
            assert (pose["count1"], pose["count2"], pose["count3"]) == counts and not pose["forced"]
            # the daemon's own rule across the break: at least half the readings the rate promises, all
            # fresh (how many of the other half arrive is the machine's load: a host that reads late
            # makes the board overrun; which readings count after a break is tested in test_capture.py)
            need = math.ceil(settings.settle_s * settings.rate_hz * MIN_WINDOW_FRACTION)
            assert pose["window_n"] >= need, f"a settle window of {pose['window_n']} readings after a {fault}"


@pytest.mark.timeout(120)
def test_a_stalled_subscriber_loses_events_not_acquisition(tmp_path, monkeypatch):
    monkeypatch.setattr("daq.service.daemon.SUBSCRIBER_QUEUE", 4)
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board)
        with running_daemon(settings) as daemon:
            stalled = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            stalled.connect(str(settings.socket))
            stalled.sendall(b'{"id": 1, "cmd": "subscribe", "rate_hz": 30}\n')  # and never reads
            try:
                with DaemonClient(settings.socket) as client:
                    live = DaemonClient(settings.socket)
                    events = live.subscribe(rate_hz=10)
                    assert next(e for e in events if isinstance(e, ReadingEvent)).data.tip_m is not None
                    wait_for(lambda: client.request("status")["daemon"]["dropped_events"] > 0, timeout_s=60,
                             interval_s=0.5, what="events to be dropped for the stalled client")
                    before = client.request("status")["board"]["stats"]["samples"]
                    capture_at(board, client, "C7", 40, "up")
                    after = client.request("status")["board"]["stats"]["samples"]
                    assert after > before and client.request("status")["daemon"]["subscribers"] == 2
                    fresh = [e for _, e in zip(range(3), events)]
                    assert all(isinstance(e, ReadingEvent) and e.data.age_s < 1.0 for e in fresh)
                    live.close()
            finally:
                stalled.close()
            assert daemon.store.poses.count() == 1


@pytest.mark.timeout(60)
def test_a_second_daemon_on_the_same_socket_or_board_refuses(tmp_path):
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board)
        with running_daemon(settings):
            with pytest.raises(TransportError, match="another armcal daemon"):
                Daemon(settings).start()
            other = settings.model_copy(update={"socket": tmp_path / "other.sock", "db": tmp_path / "o.sqlite"})
            with pytest.raises(TransportError) as busy:
                Daemon(other).start()
            assert not other.socket.exists()
            assert "in use" in str(busy.value)
            with DaemonClient(settings.socket) as client:
                assert client.request("status")["board"]["connected"]


@pytest.mark.timeout(180)
def test_the_nightly_calibration_reads_while_a_session_captures(tmp_path):
    with sim_board(tmp_path, seed=2) as board:
        settings = settings_for(tmp_path, board)
        plan = [(h, z, e) for h, z, e in (("A1", 0.0, "up"), ("J15", 40.0, "down"), ("J1", 80.0, "up"),
                                          ("A15", 0.0, "down"), ("E8", 40.0, "up"), ("C12", 80.0, "down"),
                                          ("H4", 0.0, "up"), ("B6", 40.0, "down"))]
        plan += [(h, z, "down" if e == "up" else "up") for h, z, e in plan]
        results = []
        with running_daemon(settings) as _, DaemonClient(settings.socket) as client:
            for entry in plan[:10]:
                capture_at(board, client, *entry)
            stop = threading.Event()

            def capture_rest():
                for entry in plan[10:]:
                    capture_at(board, client, *entry)
                stop.set()

            writer = threading.Thread(target=capture_rest)
            writer.start()
            try:
                while not stop.is_set() or not results:
                    proc = subprocess.run([*ARMCAL, "calibrate", "--db", str(settings.db), "--json"],
                                          capture_output=True, text=True, timeout=120)
                    results.append(proc)
            finally:
                writer.join(timeout=60)
        assert all(p.returncode == 0 for p in results), [p.stderr for p in results]
        reports = [json.loads(p.stdout) for p in results]
        sizes = [r["n_poses"] for r in reports]
        assert all(10 <= n <= len(plan) for n in sizes) and sizes == sorted(sizes)
        assert all(r["converged"] and r["sum_rms_estimated_m"] < r["sum_rms_nominal_m"] for r in reports)
        with open_store(settings.db) as store:
            assert store.poses.count() == len(plan)
            assert len(store.calibrations.rows()) == len(results)


@pytest.mark.timeout(60)
def test_at_the_client_limit_the_oldest_idle_client_makes_room_else_the_new_one_is_told(tmp_path, monkeypatch):
    monkeypatch.setattr("daq.service.daemon.MAX_CLIENTS", 2)
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board)
        with running_daemon(settings), socket.socket(socket.AF_UNIX) as a, DaemonClient(settings.socket) as b:
            a.settimeout(10)
            a.connect(str(settings.socket))
            a_lines = a.makefile("rb")
            a_lines.readline()  # the greeting
            a.sendall(b'{"id": 1, "cmd": "status"}\n')
            assert json.loads(a_lines.readline())["result"]["daemon"]["clients"] == 2
            b.request("latest")  # a is now the longest idle
            with DaemonClient(settings.socket) as c:
                assert c.request("status")["daemon"]["clients"] == 2
                assert json.loads(a_lines.readline())["event"] == "closing" and a_lines.readline() == b""
                assert b.request("latest")["reading"]
            a_lines.close()
            wait_for(lambda: b.request("status")["daemon"]["clients"] == 1, what="the closed client to go")
            streams = [DaemonClient(settings.socket) for _ in range(2)]
            b.close()
            wait_for(lambda: streams[0].request("status")["daemon"]["clients"] == 1, what="b to go")
            try:
                for s in streams:  # both follow the stream: subscribers hold no request place
                    next(s.subscribe(rate_hz=5))
                with DaemonClient(settings.socket) as d, DaemonClient(settings.socket) as e:
                    assert d.request("status")["daemon"]["subscribers"] == 2
                    assert e.request("status")["daemon"]["clients"] == 4
                    # both request places busy (none idle): the next one is told, and nothing else changes
                    monkeypatch.setattr("daq.service.daemon._Client.idle_s", lambda self, now: None)
                    with pytest.raises(TransportError, match="already serves 2 clients"):
                        DaemonClient(settings.socket).connect()
                    assert d.request("latest")["reading"]
            finally:
                for s in streams:
                    s.close()


@pytest.mark.timeout(60)
def test_a_socket_someone_else_answers_is_not_taken_over(tmp_path):
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board)
        settings.socket.parent.mkdir(parents=True)
        squatter = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        squatter.bind(str(settings.socket))
        squatter.listen(1)
        try:
            with pytest.raises(TransportError, match="a daemon already answers at"):
                Daemon(settings).start()
            assert settings.socket.exists()
        finally:
            squatter.close()
        with open_store(settings.db) as store:
            assert store.sessions.rows() == []
        with running_daemon(settings), DaemonClient(settings.socket) as client:  # now stale: replaced
            assert client.request("status")["board"]["connected"]


@pytest.mark.timeout(60)
def test_stopping_during_a_capture_stores_nothing_half_done(tmp_path):
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board)
        daemon = Daemon(settings)
        daemon.start()
        try:
            board.inject(Fault.JITTER, counts=3)  # the arm never settles
            outcome = []

            def capture():
                try:
                    with DaemonClient(settings.socket) as client:
                        client.request("capture", timeout_s=30, hole="C7", height_mm=40, settle_timeout_s=20)
                except Exception as err:  # noqa: BLE001 - the daemon closes under it: asserted below
                    outcome.append(err)

            worker = threading.Thread(target=capture)
            worker.start()
            wait_for(lambda: daemon.capture_lock.locked(), what="the capture to start waiting")
        finally:
            daemon.close()
        worker.join(timeout=20)
        assert len(outcome) == 1 and not isinstance(outcome[0], AssertionError)
        with open_store(settings.db) as store:
            assert store.poses.count(include_excluded=True) == 0
            assert all(s.ended_utc for s in store.sessions.rows())
