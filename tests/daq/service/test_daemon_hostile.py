"""The daemon against clients and files that are not what they should be.

Malformed and oversized request fields, names full of terminal escapes,
clients that connect and never send, requests that ask to hold the capture
lock for ever, files planted where the socket, its lock or its folder go,
and the signals a terminal or an init system may send.
"""

from __future__ import annotations

import json
import os
import pwd
import signal
import socket
import stat
import subprocess
import threading

import pytest
from daemon_support import (
    ARMCAL,
    armcal_here,
    move_to,
    running_daemon,
    serve_process,
    settings_for,
    sim_board,
    wait_for,
    wait_for_socket,
)

from calibrate.errors import CaptureRefused, InputError, TransportError
from daq.service.daemon import Daemon
from daq.service.ipc import DaemonClient
from daq.service.replies import ReadingEvent
from daq.store.storage import open_store

ESCAPES = "ana\x1b]0;owned\x07\x1b[2J\r\nroot"
LOGIN = pwd.getpwuid(os.geteuid()).pw_name  # the daemon's own session is its user's


class RawClient:
    """A client that sends whatever bytes it is given, one line each, and reads one reply line."""

    def __init__(self, path, timeout_s: float = 10.0):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.settimeout(timeout_s)
        self.sock.connect(str(path))
        self.fh = self.sock.makefile("rb")
        self.greeting = json.loads(self.fh.readline())

    def ask(self, text: str) -> dict:
        self.sock.sendall(text.encode() + b"\n")
        while True:
            reply = json.loads(self.fh.readline())
            if "event" not in reply:
                return reply

    def close(self) -> None:
        self.fh.close()
        self.sock.close()


def armcal_process(*args, timeout_s=60):
    """``armcal ARGS`` as a process of its own (a ``serve`` that must not run in the tests' process)."""
    return subprocess.run([*ARMCAL, *args], capture_output=True, text=True, timeout=timeout_s)


armcal = armcal_here  # a client command: in this process, through main()


def sessions(settings):
    with open_store(settings.db) as store:
        return [(s.id, s.operator, s.ended_utc is not None) for s in store.sessions.rows()]


# ------------------------------------------------------------------ request fields


BAD_REQUESTS = [
    ('{"id": 1, "cmd": "capture", "hole": "C7", "height_mm": 40, "operator": {"name": "bo"}}', "operator"),
    ('{"id": 1, "cmd": "capture", "hole": "C7", "height_mm": 40, "operator": ["bo"]}', "operator"),
    ('{"id": 1, "cmd": "capture", "hole": "C7", "height_mm": 40, "operator": "' + "b" * 100_000 + '"}', "operator"),
    ('{"id": 1, "cmd": "capture", "hole": "C7", "height_mm": "40"}', "height_mm"),
    ('{"id": 1, "cmd": "capture", "hole": "C7", "height_mm": NaN}', "height_mm"),
    ('{"id": 1, "cmd": "capture", "hole": 7, "height_mm": 40}', "hole"),
    ('{"id": 1, "cmd": "capture", "hole": "C7", "height_mm": 40, "force": "yes"}', "force"),
    ('{"id": 1, "cmd": "capture", "hole": "C7", "height_mm": 40, "note": "' + "n" * 100_000 + '"}', "note"),
    ('{"id": 1, "cmd": "capture", "hole": "C7", "height_mm": 40, "settle_timeout_s": Infinity}', "settle_timeout_s"),
    ('{"id": 1, "cmd": "capture", "hole": "C7", "height_mm": 40, "elbow": "sideways"}', "elbow"),
    ('{"id": 1, "cmd": "capture", "hole": "C7", "height_mm": 40, "opertor": "bo"}', "opertor"),
    ('{"id": 1, "cmd": "session", "operator": {"name": "bo"}}', "operator"),
    ('{"id": 1, "cmd": "undo", "session_id": 99999999999999999999}', "session_id"),
    ('{"id": 1, "cmd": "list", "session_id": "1"}', "session_id"),
    ('{"id": 1, "cmd": "next", "n": 1e9}', "n"),
    ('{"id": 1, "cmd": "subscribe", "rate_hz": NaN}', "rate_hz"),
    ('{"id": 1, "cmd": ["status"]}', "unknown command"),
]


@pytest.mark.timeout(90)
def test_every_malformed_field_gets_one_reply_naming_it_and_touches_no_session(tmp_path):
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board)
        with running_daemon(settings, operator="ana") as daemon:
            before = sessions(settings)
            raw = RawClient(settings.socket)
            try:
                for line, field in BAD_REQUESTS:
                    reply = raw.ask(line)
                    assert reply["ok"] is False and reply["id"] == 1, line[:80]
                    assert reply["error"]["type"] == "InputError" and field in reply["error"]["message"], line[:80]
                    assert len(reply["error"]["message"]) < 400
                assert raw.ask('{"id": 2, "cmd": "status"}')["ok"] is True  # the connection goes on
            finally:
                raw.close()
            assert sessions(settings) == before and daemon.session_operator == "ana"
            with DaemonClient(settings.socket) as client:
                move_to(board, client, "C7", 40, "up")
                stored = client.request("capture", timeout_s=30, hole="C7", height_mm=40)
            assert stored["session_id"] == before[0][0]  # lands in the open session, not an ended one
        assert [s[:2] for s in sessions(settings)] == [(before[0][0], "ana")]


@pytest.mark.timeout(90)
def test_a_refused_capture_for_a_new_operator_starts_no_session(tmp_path):
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board)
        with running_daemon(settings, operator="ana"), DaemonClient(settings.socket) as client:
            move_to(board, client, "C7", 40, "up")
            first = sessions(settings)
            with pytest.raises(CaptureRefused, match="most likely C7 at 40 mm"):
                client.request("capture", timeout_s=30, hole="J1", height_mm=0, operator="bo")
            with pytest.raises(CaptureRefused, match="not a plate height"):
                client.request("capture", timeout_s=30, hole="C7", height_mm=20, operator="bo")
            assert sessions(settings) == first
            assert client.request("status")["daemon"]["operator"] == "ana"
            stored = client.request("capture", timeout_s=30, hole="C7", height_mm=40, operator="bo")
            assert stored["session_poses"] == 1
        rows = sessions(settings)
        assert [(op, ended) for _, op, ended in rows] == [("ana", True), ("bo", True)]
        assert stored["session_id"] == rows[1][0] and stored["pose"]["session_id"] == rows[1][0]


# ------------------------------------------------------------------ holding the daemon hostage


@pytest.mark.timeout(90)
def test_a_client_that_never_sends_is_dropped_after_the_idle_timeout(tmp_path):
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board, client_idle_timeout_s=1.0)
        with running_daemon(settings):
            silent = RawClient(settings.socket, timeout_s=15.0)
            follower = DaemonClient(settings.socket)
            stream = follower.subscribe(rate_hz=5)
            try:
                closing = json.loads(silent.fh.readline())
                assert closing == {"event": "closing", "reason": "sent nothing for 1 s (client_idle_timeout_s)"}
                assert silent.fh.readline() == b""  # then the daemon closed it
                for _ in range(15):  # a client following the stream is not idle: 3 s more of readings
                    assert isinstance(next(stream), ReadingEvent)
            finally:
                silent.close()
                follower.close()


@pytest.mark.timeout(90)
def test_a_client_closed_while_idle_reconnects_and_the_capture_session_goes_on(tmp_path):
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board, client_idle_timeout_s=1.0)
        with running_daemon(settings) as daemon:
            with DaemonClient(settings.socket) as client:
                pid = client.request("status")["daemon"]["pid"]
                wait_for(lambda: not daemon.clients, what="the idle client to be closed")
                assert client.request("status")["daemon"]["pid"] == pid  # opened again, unasked
            proc = subprocess.Popen([*ARMCAL, "capture", "--socket", str(settings.socket), "--operator", "ana"],
                                    stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            try:
                proc.stdin.write("count\n")
                proc.stdin.flush()
                wait_for(lambda: daemon.clients and all(c.subscribed for c in daemon.clients),
                         what="the session's command connection to be closed while idle")
                out, err = proc.communicate("count\nquit\n", timeout=30)
            finally:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait(timeout=10)
            session_id = [s for s in daemon.store.sessions.rows() if s.operator == "ana"][-1].id  # quit ended it
        assert proc.returncode == 0, err
        assert "error:" not in out and out.count("0 pose(s) in this session") == 2
        assert out.count("capture session ") == 1 and f"capture session {session_id} " in out


@pytest.mark.timeout(120)
def test_64_silent_clients_do_not_lock_out_the_operator(tmp_path):
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board)
        with running_daemon(settings):
            silent = [RawClient(settings.socket) for _ in range(64)]
            try:
                with DaemonClient(settings.socket) as client:
                    st = client.request("status")
                    assert st["daemon"]["clients"] == 64  # the longest idle one made room
                    assert client.request("latest")["reading"]
                assert silent[0].fh.readline().startswith(b'{"event":"closing"')
            finally:
                for c in silent:
                    c.close()


@pytest.mark.timeout(90)
def test_a_capture_asking_to_wait_longer_than_the_daemon_allows_is_refused_at_once(tmp_path):
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board)
        with running_daemon(settings) as daemon, DaemonClient(settings.socket) as client:
            # a request the daemon never accepts: bad input (its class kept on the socket), not a capture refused
            with pytest.raises(InputError, match=r"settle_timeout_s 1e\+09 is more than this daemon's "
                                                 r"maximum of 60 s") as refused:
                client.request("capture", timeout_s=5, hole="C7", height_mm=40, settle_timeout_s=1e9)
            assert refused.type is InputError
            assert not daemon.capture_lock.locked()
            move_to(board, client, "C7", 40, "up")
            assert client.request("capture", timeout_s=30, hole="C7", height_mm=40, settle_timeout_s=60)["pose"]


@pytest.mark.timeout(60)
def test_a_configured_settle_timeout_beyond_the_maximum_is_one_line(tmp_path):
    config = tmp_path / "station.toml"
    config.write_text("[armcal]\nsettle_timeout_s = 100\n")
    proc = armcal("serve", "--config", str(config), "--port", str(tmp_path / "none"))
    assert proc.returncode == 2 and proc.stderr.splitlines() == [
        "armcal serve: error: invalid settings: Value error, settle_timeout_s 100 is more than "
        "max_request_timeout_s 60"]


# ------------------------------------------------------------------ names shown escaped


@pytest.mark.timeout(120)
def test_names_with_escapes_are_shown_escaped_in_status_and_the_journal(tmp_path):
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board)
        with serve_process(settings, "--operator", ESCAPES) as proc:
            wait_for_socket(proc, settings.socket)
            with DaemonClient(settings.socket) as client, \
                    pytest.raises(InputError, match=r"field 'operator'.* at most 64 characters"):
                client.request("session", operator="x" * 100_000)
            status = armcal("status", "--socket", str(settings.socket))
            assert status.returncode == 0
            assert "\x1b" not in status.stdout and "\r" not in status.stdout
            assert len(status.stdout.splitlines()) == 6
            assert "operator ana\\x1b]0;owned\\x07\\x1b[2J\\r\\nroot)" in status.stdout
            refused = armcal("capture", "--socket", str(settings.socket), "--hole", "C7\x1b[31m", "--height", "40")
            assert refused.returncode == 2 and "\x1b" not in refused.stderr
            assert "C7\\x1b[31m" in refused.stderr and len(refused.stderr.splitlines()) == 1
            proc.send_signal(signal.SIGTERM)
            _, journal = proc.communicate(timeout=30)
        assert "\x1b" not in journal and "\r" not in journal
        started = [line for line in journal.splitlines() if "session 1 started" in line]
        assert len(started) == 1
        assert started[0].startswith(f"<6>session 1 started operator=ana\\x1b]0;owned\\x07\\x1b[2J\\r\\nroot login={LOGIN} ")


@pytest.mark.timeout(90)
def test_the_interactive_session_shows_an_operator_with_escapes_escaped(tmp_path):
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board)
        with running_daemon(settings):
            proc = subprocess.run([*ARMCAL, "capture", "--socket", str(settings.socket), "--operator", ESCAPES],
                                  input="C7 40\x1b[5m\nquit\n", capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "\x1b" not in proc.stdout and "\r" not in proc.stdout
    assert "(operator ana\\x1b]0;owned\\x07\\x1b[2J\\r\\nroot, temperature not given)" in proc.stdout
    assert "\\x1b[5m" in proc.stdout  # the tag as typed, refused, shown escaped


# ------------------------------------------------------------------ the socket, its lock and its folder


def folder_for(settings, mode=0o700):
    settings.socket.parent.mkdir(mode=mode)
    os.chmod(settings.socket.parent, mode)
    return settings.socket.parent


@pytest.mark.timeout(60)
def test_a_regular_file_at_the_socket_path_is_refused_not_deleted(tmp_path):
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board)
        folder_for(settings)
        settings.socket.write_text("precious")
        with pytest.raises(TransportError, match="is a regular file, not a socket: refused"):
            Daemon(settings).start()
        assert settings.socket.read_text() == "precious" and not settings.db.exists()


@pytest.mark.timeout(60)
def test_a_symlinked_lock_is_refused_and_its_target_untouched(tmp_path):
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board)
        folder_for(settings)
        victim = tmp_path / "victim.conf"
        victim.write_text("keep me\n")
        (settings.socket.parent / "armcal.sock.lock").symlink_to(victim)
        with pytest.raises(TransportError, match="is a symbolic link: refused"):
            Daemon(settings).start()
        assert victim.read_text() == "keep me\n" and not settings.socket.exists()


@pytest.mark.timeout(60)
def test_a_socket_folder_writable_by_others_or_owned_by_another_user_is_refused(tmp_path):
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board)
        folder = folder_for(settings, 0o777)
        with pytest.raises(TransportError, match=r"writable by others \(mode 0777\): refused"):
            Daemon(settings).start()
        assert os.listdir(folder) == [] and not settings.db.exists()
        os.chmod(folder, 0o770)
        with pytest.raises(TransportError, match=r"writable by its group \(mode 0770\)"):
            Daemon(settings).start()
        os.chmod(folder, 0o700)
        if os.geteuid() == 0:
            os.chown(folder, 65534, 65534)
            with pytest.raises(TransportError, match="belongs to uid 65534, not to this user"):
                Daemon(settings).start()
            assert os.listdir(folder) == []
            os.chown(folder, 0, 0)
        os.chmod(folder, 0o750)  # a group may be let in to connect
        with running_daemon(settings), DaemonClient(settings.socket) as client:
            assert client.request("status")["board"]["connected"]


@pytest.mark.timeout(60)
def test_the_socket_folder_is_created_0700(tmp_path):
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board, socket=tmp_path / "a" / "run" / "armcal.sock")
        old = os.umask(0)
        try:
            with running_daemon(settings):
                assert stat.S_IMODE(os.stat(settings.socket.parent).st_mode) == 0o700
                assert stat.S_IMODE(os.stat(str(settings.socket) + ".lock").st_mode) == 0o600
        finally:
            os.umask(old)


@pytest.mark.timeout(60)
def test_a_folder_at_the_socket_path_is_one_line_for_serve_and_status(tmp_path):
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board)
        folder_for(settings)
        settings.socket.mkdir()
        serve = armcal_process("serve", "--port", board.link, "--db", str(settings.db), "--socket", str(settings.socket))
        assert serve.returncode == 6 and "Traceback" not in serve.stderr
        assert serve.stderr.strip().splitlines() == [
            f"armcal serve: error: {settings.socket} is a folder, not a socket: refused (nothing was changed); "
            "remove it; or give another --socket"]
        status = armcal("status", "--socket", str(settings.socket))
        assert status.returncode == 6 and status.stderr.strip().splitlines() == [
            f"armcal status: error: no daemon at {settings.socket} (it is a folder, not a socket): "
            "start it with armcal serve"]
        assert settings.socket.is_dir() and not settings.db.exists()


# ------------------------------------------------------------------ ids SQLite cannot hold


@pytest.mark.timeout(120)
@pytest.mark.parametrize("command", [["activate"], ["export"], ["report", "--out", "r"], ["predict", "--csv", "c.csv",
                                                                                           "--calibration"]])
def test_an_id_too_big_for_sqlite_is_one_line(tmp_path, command):
    db = tmp_path / "station.sqlite"
    open_store(db).close()
    proc = armcal(*command, "99999999999999999999", "--db", str(db))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "'99999999999999999999' is not a stored id" in lines[0]


# ------------------------------------------------------------------ signals


@pytest.mark.timeout(120)
@pytest.mark.parametrize("signum", [signal.SIGHUP, signal.SIGQUIT])
def test_sighup_and_sigquit_stop_the_daemon_as_sigterm_does(tmp_path, signum):
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board)
        with serve_process(settings, "--operator", "bo") as proc:
            wait_for_socket(proc, settings.socket)
            proc.send_signal(signum)
            _, journal = proc.communicate(timeout=30)
            assert proc.returncode == 0, journal
        assert f"stopping on {signal.Signals(signum).name}" in journal
        assert not settings.socket.exists()
        assert [(op, ended) for _, op, ended in sessions(settings)] == [("bo", True)]


@pytest.mark.timeout(30)
def test_a_client_waits_for_room_in_a_full_accept_queue_instead_of_saying_no_daemon(tmp_path):
    # A burst of clients fills the daemon's queue of connections not yet accepted; a
    # connect then fails at once with EAGAIN, which read as "no daemon at ...".
    from daq.service.ipc import PROTOCOL_VERSION

    path = tmp_path / "full.sock"
    server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    server.bind(str(path))
    server.listen(0)
    waiting = []
    try:
        for _ in range(8):  # fill the queue: nothing is accepted
            c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            c.setblocking(False)
            try:
                c.connect(str(path))
            except BlockingIOError:
                c.close()
                break
            waiting.append(c)
        else:
            pytest.skip("the accept queue never filled")
        with pytest.raises(TransportError, match="busy: its queue of new connections stayed full"):
            DaemonClient(path, timeout_s=0.3).connect()
        greeting = (json.dumps({"armcal": "daemon", "protocol": PROTOCOL_VERSION}) + "\n").encode()

        def serve():
            for _ in range(len(waiting) + 1):
                conn, _ = server.accept()
                conn.sendall(greeting)
                waiting.append(conn)

        t = threading.Thread(target=serve, daemon=True)
        client = DaemonClient(path, timeout_s=10.0)
        threading.Timer(0.3, t.start).start()  # room comes while the client waits
        assert client.connect().armcal == "daemon"
        client.close()
        t.join(5)
    finally:
        for c in waiting:
            c.close()
        server.close()
