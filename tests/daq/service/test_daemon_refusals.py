"""Requests too big or too deep, signals at any moment, sockets served by strangers, two daemons on one file."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from daemon_support import running_daemon, serve_process, settings_for, sim_board, wait_for_socket

from calibrate.errors import StorageError, TransportError
from daq.service.ipc import MAX_LINE_BYTES, DaemonClient, decode_message
from daq.store.storage import open_store


def _raw(path):
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.settimeout(20)
    sock.connect(str(path))
    fh = sock.makefile("rb")
    json.loads(fh.readline())  # the greeting
    return sock, fh


def _replies(fh):
    out = []
    while True:
        line = fh.readline()
        if not line:
            return out
        msg = json.loads(line)
        if "event" not in msg:
            out.append(msg)


@pytest.mark.timeout(120)
def test_an_over_long_line_is_refused_whole_and_the_connection_closed(tmp_path):
    with sim_board(tmp_path) as board, running_daemon(settings_for(tmp_path, board)) as daemon:
        sock, fh = _raw(daemon.socket_path)
        tail = b'\n{"id": 2, "cmd": "status"}\n{"id": 3, "cmd": "status"}\n'
        big = b'{"id": 1, "cmd": "status", "note": "' + b"x" * (MAX_LINE_BYTES + 10) + b'"}' + tail
        try:
            sock.sendall(big)
        except (BrokenPipeError, ConnectionResetError):
            pass  # the daemon may close before it has read everything
        replies = _replies(fh)
        sock.close()
        assert len(replies) == 1, replies  # one refusal; the tail never ran as requests
        assert replies[0]["ok"] is False and replies[0]["error"]["reason"] == "line_too_long"
        with DaemonClient(daemon.socket_path) as client:  # the daemon serves the others as before
            assert client.request("status")["daemon"]["pid"] == os.getpid()


@pytest.mark.parametrize("line, why", [
    (b"[" * 5000 + b"]" * 5000, "nests at most"),
    (b'{"id": 1, "cmd": "status", "n": ' + b"9" * 5000 + b"}", "not a JSON line"),
    (b'{"id": 1, "cmd": "status", "a": ' + b'{"b": ' * 40 + b"1" + b"}" * 40 + b"}", "nests at most"),
])
def test_deep_and_huge_json_is_a_protocol_refusal_not_an_internal_error(line, why):
    from calibrate.errors import DaemonProtocolError

    with pytest.raises(DaemonProtocolError, match=why):
        decode_message(line)


@pytest.mark.timeout(120)
def test_deep_arrays_and_huge_numbers_get_the_usual_one_line_refusal_from_the_daemon(tmp_path):
    with sim_board(tmp_path) as board, running_daemon(settings_for(tmp_path, board)) as daemon:
        sock, fh = _raw(daemon.socket_path)
        for line in (b"[" * 5000 + b"]" * 5000, b'{"id": 1, "cmd": "status", "n": ' + b"9" * 5000 + b"}"):
            sock.sendall(line + b"\n")
            reply = json.loads(fh.readline())
            assert reply["ok"] is False and "internal error" not in reply["error"]["message"], reply
        sock.close()


def _fake_daemon_as(uid: int, path, received_path):
    """A process of user ``uid`` serving a socket that greets like armcal's and records what it gets."""
    code = f"""
import json, os, socket, sys
os.setgid({uid}); os.setuid({uid})
s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
s.bind({str(path)!r}); s.listen(1)
print("ready", flush=True)
c, _ = s.accept()
c.settimeout(3)
got = b""
try:
    c.sendall(json.dumps({{"armcal": "daemon", "protocol": 1}}).encode() + b"\\n")
    while True:
        d = c.recv(4096)
        if not d:
            break
        got += d
except OSError:
    pass
open({str(received_path)!r}, "wb").write(got)
"""
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)


@pytest.mark.timeout(60)
@pytest.mark.skipif(os.geteuid() != 0, reason="serving a socket as another user needs root")
def test_a_socket_served_by_another_user_receives_nothing(tmp_path):
    import shutil
    import tempfile
    from pathlib import Path

    top = Path(tempfile.mkdtemp(prefix="armcal-peer-"))  # a folder the stranger can reach
    request_cleanup = shutil.rmtree
    os.chmod(top, 0o755)
    folder = top / "armcal-1000"  # as a stranger would plant the fallback folder in /tmp
    folder.mkdir()
    os.chown(folder, 65534, 65534)
    received = folder / "received"
    proc = _fake_daemon_as(65534, folder / "armcal.sock", received)
    try:
        assert proc.stdout.readline().strip() == "ready"
        os.environ.pop("ARMCAL_SERVICE_USER", None)
        client = DaemonClient(folder / "armcal.sock")
        with pytest.raises(TransportError, match=r"served by uid 65534 .*refused, nothing was sent"):
            client.connect()
        proc.wait(timeout=20)
        assert received.read_bytes() == b""
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        request_cleanup(top, ignore_errors=True)


@pytest.mark.timeout(120)
def test_a_second_daemon_on_the_same_database_is_refused(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    with sim_board(tmp_path / "a", seed=1) as board_a, sim_board(tmp_path / "b", seed=2) as board_b:
        first = settings_for(tmp_path, board_a)
        second = settings_for(tmp_path, board_b, socket=tmp_path / "run2" / "armcal.sock")
        assert first.db == second.db
        with running_daemon(first):
            from daq.service.daemon import Daemon

            other = Daemon(second, operator="two")
            with pytest.raises(StorageError, match="another armcal daemon already serves database"):
                other.start()
            assert not second.socket.exists()
        with running_daemon(second):  # once the first is gone, the file is free
            pass


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_signals_at_random_moments_always_stop_the_daemon(tmp_path):
    """SIGTERM (and its kin) at random moments of start-up and service: the daemon always ends, cleanly."""
    rng = np.random.default_rng(1616)
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board)
        for attempt in range(8):
            signum = [signal.SIGTERM, signal.SIGINT, signal.SIGHUP, signal.SIGQUIT][attempt % 4]
            with serve_process(settings, "--operator", "sig") as proc:
                if attempt % 2:
                    wait_for_socket(proc, settings.socket)
                    # signals while clients are asking: a burst, at random gaps
                    with DaemonClient(settings.socket) as client:
                        for _ in range(int(rng.integers(1, 6))):
                            client.request("status")
                        for _ in range(3):
                            proc.send_signal(signum)
                            time.sleep(float(rng.uniform(0, 0.01)))
                else:
                    time.sleep(float(rng.uniform(0.0, 1.0)))  # somewhere in start-up
                    proc.send_signal(signum)
                _, journal = proc.communicate(timeout=30)
            assert proc.returncode in (0, -signum), (attempt, journal)
            assert "Traceback" not in journal, journal
            assert not settings.socket.exists() or proc.returncode != 0
        with open_store(settings.db) as store:
            assert all(s.ended_utc is not None for s in store.sessions.rows())


def test_a_subscriber_whose_queue_stays_full_is_dropped_on_the_fake_clock():
    from daq.service import daemon as daemon_module

    class Owner:
        dropped_events = 0

    a, b = socket.socketpair()
    try:
        client = daemon_module._Client(Owner(), a, 1)  # type: ignore[arg-type]
        for _ in range(daemon_module.SUBSCRIBER_QUEUE):
            client.offer(b"x\n", now=100.0)
        assert client.full_since is None and not client.closed.is_set()
        client.offer(b"x\n", now=100.0)  # full from t = 100 s
        client.offer(b"x\n", now=100.0 + daemon_module.SUBSCRIBER_STALL_S - 0.1)
        assert not client.closed.is_set() and client.dropped == 2
        client.offer(b"x\n", now=100.0 + daemon_module.SUBSCRIBER_STALL_S)
        assert client.closed.is_set()
        assert b'"event":"closing"' in b.recv(4096)
    finally:
        b.close()


def test_a_dropped_subscriber_holds_no_place_before_its_thread_forgets_it(monkeypatch):
    """The victim a newcomer evicts is closed at once, but its own thread forgets it later: between the
    two, ``status`` counts it no longer and the limit has room for it (it had read 9 of 8 under load)."""
    import threading
    from types import SimpleNamespace

    from daq.service import daemon as daemon_module

    monkeypatch.setattr(daemon_module, "MAX_SUBSCRIBERS", 2)

    class Owner:
        dropped_events = 0

    pairs = [socket.socketpair() for _ in range(3)]
    try:
        subs = [daemon_module._Client(Owner(), a, n) for n, (a, _) in enumerate(pairs)]
        for c in subs:
            c.subscribed = True
        daemon = SimpleNamespace(clients=set(subs[:2]), _clients_lock=threading.Lock(), dropped_events=0)
        subs[0].full_since = time.monotonic() - 1.0  # behind: it makes room
        daemon_module.Daemon.make_room_for_subscriber(daemon, subs[2])  # type: ignore[arg-type]
        assert subs[0].closed.is_set() and subs[0] in daemon.clients  # dropped, not yet forgotten
        daemon.clients.add(subs[2])
        assert daemon_module.Daemon.client_figures(daemon).subscribers == 2  # type: ignore[arg-type]
        daemon_module.Daemon.make_room_for_subscriber(daemon, subs[2])  # type: ignore[arg-type]  # room enough
        assert not subs[1].closed.is_set() and not subs[2].closed.is_set()
    finally:
        for a, b in pairs:
            a.close()
            b.close()


@pytest.mark.timeout(180)
def test_subscribers_that_never_read_hold_no_request_place_and_the_operator_is_served(tmp_path, monkeypatch):
    from daq.service import daemon as daemon_module

    monkeypatch.setattr(daemon_module, "MAX_CLIENTS", 8)
    monkeypatch.setattr(daemon_module, "MAX_SUBSCRIBERS", 8)
    with sim_board(tmp_path) as board, running_daemon(settings_for(tmp_path, board)) as daemon:
        silent = []
        for _ in range(8):  # every subscriber place taken by clients that never read
            sock, fh = _raw(daemon.socket_path)
            sock.sendall(b'{"id": 1, "cmd": "subscribe", "rate_hz": 0.1}\n')
            assert json.loads(fh.readline())["ok"] is True
            silent.append((sock, fh))
        with DaemonClient(daemon.socket_path) as operator:  # a request client has its own places
            assert operator.request("status")["daemon"]["subscribers"] == 8
            with pytest.raises(Exception, match="already streams to 8 clients, all of them reading"):
                DaemonClient(daemon.socket_path).subscribe(5.0).__next__()
            for c in list(daemon.clients):
                if c.subscribed:  # one of them is behind (its queue full since a second ago): it makes room
                    c.offer = lambda data, now=None: None  # type: ignore[method-assign]  # stays behind
                    c.full_since = time.monotonic() - 1.0
                    break
            stream = DaemonClient(daemon.socket_path).subscribe(5.0)
            assert next(stream)  # the newcomer follows the stream
            assert operator.request("status")["daemon"]["subscribers"] == 8
        for sock, fh in silent:
            fh.close()
            sock.close()


@pytest.mark.timeout(120)
def test_a_capture_waits_for_another_at_most_its_own_timeout(tmp_path):
    from calibrate.errors import CaptureRefused

    with sim_board(tmp_path) as board, running_daemon(settings_for(tmp_path, board)) as daemon:
        daemon.capture_lock.acquire()  # a capture that never ends
        try:
            with DaemonClient(daemon.socket_path) as client, pytest.raises(CaptureRefused) as refused:
                client.request("capture", timeout_s=30, hole="C7", height_mm=40, settle_timeout_s=1)
            assert refused.value.detail["reason"] == "busy"
            assert "still under way after 1 s" in str(refused.value)
        finally:
            daemon.capture_lock.release()
        assert daemon.store.poses.count(purpose=None) == 0


def test_an_operators_connection_is_evicted_after_every_viewer(tmp_path):
    from daq.service import daemon as daemon_module
    from daq.settings import Settings

    daemon = daemon_module.Daemon(Settings(db=tmp_path / "a.sqlite", socket=tmp_path / "run" / "s", port="/dev/null"))
    pairs = [socket.socketpair() for _ in range(3)]
    try:
        operator, viewer, script = (daemon_module._Client(daemon, a, i) for i, (a, _) in enumerate(pairs))
        now = time.monotonic()
        operator.captured, operator.last_active = True, now - 500.0  # idle the longest, but captures
        viewer.last_active = now - 10.0
        script.last_active = now - 20.0
        daemon.clients = {operator, viewer, script}
        assert daemon._oldest_idle() is script
        daemon.clients = {operator, viewer}
        assert daemon._oldest_idle() is viewer
        daemon.clients = {operator}
        assert daemon._oldest_idle() is operator  # only when nobody else can make room
    finally:
        for a, b in pairs:
            a.close()
            b.close()


_AS_USER = """
import json, os, pwd, sys
sys.path.insert(0, {root!r})
from daq.service.ipc import DaemonClient, trusted_uids
from calibrate.errors import ArmcalError
os.setgroups([0]); os.setgid({uid}); os.setuid({uid})  # after the imports: the code may live where only root reads
args = json.loads(sys.argv[1])
try:
    with DaemonClient({sock!r}, timeout_s=30) as c:
        print(json.dumps({{"ok": True, "result": c.request(args.pop("cmd"), timeout_s=30, **args)}}, default=str))
except ArmcalError as err:
    print(json.dumps({{"ok": False, "error": str(err), "detail": getattr(err, "detail", {{}})}}))
"""


def _as_user(uid: int, sock, **request):
    from pathlib import Path

    root = str(Path(__file__).resolve().parents[3])
    code = _AS_USER.format(root=root, uid=uid, sock=str(sock))
    out = subprocess.run([sys.executable, "-c", code, json.dumps(request)], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


@pytest.mark.timeout(180)
@pytest.mark.skipif(os.geteuid() != 0, reason="clients of other users need root to start")
def test_the_operator_is_the_peers_login_and_undo_and_end_act_on_ones_own_session(tmp_path, caplog):
    import logging
    import shutil
    import tempfile
    from pathlib import Path

    from daemon_support import move_to

    top = Path(tempfile.mkdtemp(prefix="armcal-peers-"))
    try:
        os.chmod(top, 0o755)
        run = top / "run"
        run.mkdir(mode=0o750)  # the station's group (here root's) may reach the socket
        caplog.set_level(logging.INFO, logger="armcal")
        with sim_board(tmp_path) as board, running_daemon(
                settings_for(tmp_path, board, socket=run / "armcal.sock"), operator="svc") as daemon:
            with DaemonClient(daemon.socket_path) as root_client:
                move_to(board, root_client, "C7", 40, "up")
            got = _as_user(65534, daemon.socket_path, cmd="capture", hole="C7", height_mm=40,
                           operator="Ana at the arm", settle_timeout_s=10)
            assert got["ok"], got
            sid = got["result"]["session_id"]
            session = daemon.store.sessions.get(sid)
            assert (session.login, session.operator) == ("nobody", "Ana at the arm")
            for cmd in ("undo", "end"):
                other = _as_user(65533, daemon.socket_path, cmd=cmd, session_id=sid)
                assert not other["ok"] and other["detail"]["reason"] == "not_your_session", other
                assert "nobody's" in other["error"]
            assert daemon.store.poses.count() == 1  # nothing undone by the stranger
            mine = _as_user(65534, daemon.socket_path, cmd="undo", session_id=sid)
            assert mine["ok"], mine
            assert daemon.store.poses.count() == 0
            with DaemonClient(daemon.socket_path) as root_client:  # the service's user or root may end it
                assert root_client.request("end", session_id=sid)["ended"] is True
        undos = [r.getMessage() for r in caplog.records if "undone" in r.getMessage()]
        assert len(undos) == 1 and f"session={sid} by=nobody" in undos[0]
    finally:
        shutil.rmtree(top, ignore_errors=True)


@pytest.mark.timeout(120)
def test_a_pose_from_a_board_that_is_not_the_stations_is_refused(tmp_path):
    from daemon_support import move_to

    from calibrate.errors import CaptureRefused

    with sim_board(tmp_path, seed=1) as board, running_daemon(settings_for(tmp_path, board)) as daemon:
        serial = daemon.service.board_info()["serial"]
        daemon.store.board.claim("ENC3-OTHER")  # the station's poses came from another board
        with DaemonClient(daemon.socket_path) as client:
            move_to(board, client, "C7", 40, "up")
            with pytest.raises(CaptureRefused) as refused:
                client.request("capture", timeout_s=30, hole="C7", height_mm=40, settle_timeout_s=5)
        assert refused.value.detail["reason"] == "wrong_board"
        assert serial in str(refused.value) and "ENC3-OTHER" in str(refused.value)
        assert daemon.store.poses.count(purpose=None) == 0


@pytest.mark.timeout(120)
def test_a_swapped_board_is_named_in_the_refusal(tmp_path):
    from calibrate.errors import CaptureRefused
    from daq.board.events import Reconnected, WrongBoard

    with sim_board(tmp_path, seed=1) as board, running_daemon(settings_for(tmp_path, board)) as daemon:
        serial = daemon.service.board_info()["serial"]
        # what the board session says when another board answers after a reopen
        daemon.service.on_board_event(WrongBoard(port=str(board.link), serial="FAKE0002", expected=serial))
        with DaemonClient(daemon.socket_path) as client, pytest.raises(CaptureRefused) as refused:
            client.request("capture", timeout_s=30, hole="C7", height_mm=40, settle_timeout_s=5)
        assert refused.value.detail["reason"] == "wrong_board"
        assert "FAKE0002" in str(refused.value) and serial in str(refused.value)
        daemon.service.on_board_event(Reconnected(port=str(board.link), serial=serial))
        assert daemon.service.wrong_board is None


def test_a_database_folder_others_may_write_is_refused(tmp_path):
    from daq.service.commands import check_database_folder

    shared = tmp_path / "state"
    shared.mkdir()
    for mode, who in ((0o770, "its group"), (0o777, "every user")):
        shared.chmod(mode)
        with pytest.raises(StorageError, match=f"may be written by {who}"):
            check_database_folder(shared / "armcal.sqlite")
    shared.chmod(0o750)
    check_database_folder(shared / "armcal.sqlite")
    shared.chmod(0o1777)  # sticky, as /tmp: nobody else may move the file
    check_database_folder(shared / "armcal.sqlite")
    if os.geteuid() == 0:
        shared.chmod(0o750)
        os.chown(shared, 65534, 65534)
        with pytest.raises(StorageError, match="belongs to uid 65534"):
            check_database_folder(shared / "armcal.sqlite")


@pytest.mark.timeout(60)
@pytest.mark.parametrize("reply", [
    b'{"id": 1, "ok": true, "result": [1, 2]}',
    b'{"id": 1, "ok": false, "error": "no"}',
    b"[" * 3000 + b"]" * 3000,
    b'{"id": 1, "ok": true, "result": {"n": ' + b"9" * 5000 + b"}}",
    b"\xff\xfe not json",
    b'{"id": 1, "ok": true, "result": {"x": "' + b"y" * (MAX_LINE_BYTES + 10) + b'"}}',
])
def test_a_malformed_reply_from_the_daemon_is_one_line_for_the_client(tmp_path, reply, capsys):
    import threading

    from daq.cli import main
    from daq.service.ipc import PROTOCOL_VERSION

    path = tmp_path / "armcal.sock"
    server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    server.bind(str(path))
    server.listen(1)

    def serve():
        conn, _ = server.accept()
        with conn:
            conn.sendall(json.dumps({"armcal": "daemon", "protocol": PROTOCOL_VERSION}).encode() + b"\n")
            conn.recv(65536)
            try:
                conn.sendall(reply + b"\n")
            except OSError:
                pass

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        code = main(["status", "--socket", str(path)])
    finally:
        thread.join(timeout=10)
        server.close()
    err = capsys.readouterr().err
    assert code != 0 and "Traceback" not in err, err
    assert len(err.strip().splitlines()) == 1, err
