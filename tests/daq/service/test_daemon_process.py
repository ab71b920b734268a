"""``armcal serve`` as a real process: systemd readiness, CLI clients, signals, kill -9.

The daemon runs as a process of its own; the client commands (``capture``,
``status``) run in this process through ``main()`` (:func:`armcal_here`),
except where a test is about the client as a process of its own.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import sqlite3
import subprocess
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import pytest
from daemon_support import (
    ARMCAL,
    armcal_here,
    move_to,
    serve_process,
    settings_for,
    sim_board,
    wait_for_socket,
)
from support import REPO, wait_for

from calibrate.errors import ArmcalError, CaptureRefused
from daq.service.commands import MIN_WINDOW_FRACTION
from daq.service.ipc import DaemonClient
from daq.store.storage import open_store


def armcal_process(*args, timeout_s=60):
    """``armcal ARGS`` as a process of its own."""
    return subprocess.run([*ARMCAL, *args], capture_output=True, text=True, timeout=timeout_s)


armcal = armcal_here


def notify_socket(tmp_path):
    """A datagram socket standing in for systemd's $NOTIFY_SOCKET (tmp_path / "notify")."""
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(tmp_path / "notify"))
    notify.settimeout(30)
    return notify


@pytest.mark.timeout(120)
def test_serve_notifies_systemd_serves_the_cli_and_stops_cleanly_on_sigterm(tmp_path):
    notify = notify_socket(tmp_path)
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board)
        with serve_process(settings, "--operator", "bo", env={"NOTIFY_SOCKET": str(tmp_path / "notify")}) as proc:
            ready = notify.recv(4096).decode()
            assert "READY=1" in ready.splitlines()
            greeting = wait_for_socket(proc, settings.socket)
            assert greeting.pid == proc.pid

            with DaemonClient(settings.socket) as client:
                counts = move_to(board, client, "E5", 80, "down")
            sock = str(settings.socket)
            ok = armcal("capture", "--socket", sock, "--hole", "E5", "--height", "80", "--json")
            assert ok.returncode == 0, ok.stderr
            stored = json.loads(ok.stdout)
            assert stored["stored"] is True and stored["pose"]["hole"] == "E5"
            assert [stored["pose"][f"count{i}"] for i in (1, 2, 3)] == list(counts)
            again = armcal("capture", "--socket", sock, "--hole", "E5", "--height", "80")
            assert again.returncode == 2 and "already captured" in again.stderr
            assert len(again.stderr.strip().splitlines()) == 1
            wrong = armcal("capture", "--socket", sock, "--hole", "J1", "--height", "0")
            assert wrong.returncode == 2 and "most likely E5 at 80 mm" in wrong.stderr
            # duplicates are checked against the whole station, whoever captures: --force repeats on purpose
            other = armcal("capture", "--socket", sock, "--hole", "E5", "--height", "80", "--operator", "cy")
            assert other.returncode == 2 and "already captured at this station as pose 1" in other.stderr
            assert "exclude pose 1 ('armcal exclude 1 --reason TEXT')" in other.stderr
            assert "give --force to repeat it on purpose" in other.stderr
            human = armcal("capture", "--socket", sock, "--hole", "E5", "--height", "80", "--elbow", "down",
                           "--operator", "cy", "--force")
            assert human.returncode == 0 and human.stdout.startswith("stored pose 2 FORCED: E5 at 80 mm, elbow down")

            st = armcal("status", "--socket", sock, "--json")
            assert st.returncode == 0
            status = json.loads(st.stdout)
            assert status["format"] == 1 and status["board"]["connected"] and status["poses"]["stored"] == 2
            assert status["daemon"]["operator"] == "cy" and status["calibration"] is None
            text = armcal("status", "--socket", sock)
            assert "board: connected" in text.stdout and "poses: 2 stored" in text.stdout

            proc.send_signal(signal.SIGTERM)
            assert proc.wait(timeout=20) == 0
            err = proc.stderr.read()
        assert not settings.socket.exists()
        lines = err.strip().splitlines()
        assert lines and all(line[0] == "<" and line[2] == ">" for line in lines), err
        assert "\x1b" not in err and "stopping on SIGTERM" in err and "pose 1 stored" in err
        with open_store(settings.db) as store:
            sessions = store.sessions.rows()
            assert [s.operator for s in sessions] == ["bo", "cy"]
            assert all(s.ended_utc for s in sessions)
    notify.close()


@pytest.mark.timeout(60)
def test_clients_without_a_daemon_say_so_in_one_line(tmp_path):
    sock = str(tmp_path / "nobody.sock")
    for args in (("status", "--socket", sock), ("capture", "--socket", sock, "--hole", "C7", "--height", "0")):
        proc = armcal(*args)  # the client's words and exit status, not its process: in this one
        assert proc.returncode != 0
        assert proc.stderr.strip().splitlines() == [
            f"armcal {args[0]}: error: no daemon at {sock}: start it with armcal serve"]


def inet_sockets_of(pid: int) -> list[str]:
    """The IPv4/IPv6 sockets (TCP or UDP) among the open files of process ``pid``."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    found = []
    for table in ("tcp", "tcp6", "udp", "udp6"):
        try:
            lines = Path(f"/proc/{pid}/net/{table}").read_text().splitlines()[1:]
        except OSError:
            continue
        found += [f"{table}: {line.strip()}" for line in lines if line.split()[9] in inodes]
    return found


@pytest.mark.timeout(60)
def test_a_second_serve_refuses_with_a_clear_message(tmp_path):
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board)
        with serve_process(settings) as proc:
            wait_for_socket(proc, settings.socket)
            assert inet_sockets_of(proc.pid) == []  # the socket is a Unix one; nothing listens on the network
            second = armcal_process("serve", "--port", board.link, "--db", str(settings.db), "--socket", str(settings.socket))
            assert second.returncode != 0 and "another armcal daemon" in second.stderr
            third = armcal_process("serve", "--port", board.link, "--db", str(tmp_path / "x.sqlite"),
                           "--socket", str(tmp_path / "x.sock"))
            assert third.returncode != 0 and "in use" in third.stderr
            assert not (tmp_path / "x.sock").exists()
            assert proc.poll() is None
            proc.send_signal(signal.SIGINT)  # Ctrl-C in the daemon's terminal
            assert proc.wait(timeout=20) == 0
            assert not settings.socket.exists() and "stopping on SIGINT" in proc.stderr.read()


PLAN = [("A1", 0.0, "up"), ("J15", 40.0, "down"), ("J1", 80.0, "up"), ("A15", 0.0, "down"),
        ("E8", 40.0, "up"), ("C12", 80.0, "down"), ("H4", 0.0, "up"), ("B6", 40.0, "down")]


@pytest.mark.timeout(150)
def test_kill_9_mid_session_keeps_every_committed_pose_and_no_partial_one(tmp_path):
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board)
        acked: list[dict] = []
        in_flight = threading.Event()
        failures: list[BaseException] = []

        def operator():
            try:
                with DaemonClient(settings.socket) as client:
                    for hole, height, elbow in PLAN:
                        move_to(board, client, hole, height, elbow)
                        in_flight.set()
                        acked.append(client.request("capture", timeout_s=30, hole=hole, height_mm=height)["pose"])
                        in_flight.clear()
            except (CaptureRefused, AssertionError) as err:
                failures.append(err)
            except (ArmcalError, OSError):
                pass  # the daemon was killed under us: expected

        with serve_process(settings) as proc:
            wait_for_socket(proc, settings.socket)
            worker = threading.Thread(target=operator)
            worker.start()
            wait_for(lambda: len(acked) >= 3 and in_flight.is_set(), timeout_s=60, interval_s=0.002,
                     what="a capture in flight after three stored")
            time.sleep(0.05)  # inside the settle wait, the commit, or the reply
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
            worker.join(timeout=30)
        assert not failures, failures
        n_acked = len(acked)
        assert settings.socket.exists()  # left behind by the kill

        with serve_process(settings) as proc:  # the restart takes over the stale socket and lock
            wait_for_socket(proc, settings.socket)
            with open_store(settings.db) as store:
                rows = store.poses.rows(include_excluded=True)
                assert [r.model_dump() for r in rows[:n_acked]] == acked
                assert n_acked <= len(rows) <= n_acked + 1  # a commit whose reply the kill cut off
                for row, (hole, height, elbow) in zip(rows, PLAN):
                    assert (row.hole, row.height_mm, row.elbow) == (hole, height, elbow)
            with DaemonClient(settings.socket) as client:
                hole, height, elbow = PLAN[-1]
                move_to(board, client, hole, height, elbow)
                assert client.request("capture", timeout_s=30, hole=hole, height_mm=height)["pose"]["id"] == len(rows) + 1
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(timeout=20) == 0
        conn = sqlite3.connect(settings.db)
        try:
            assert conn.execute("PRAGMA integrity_check").fetchone() == ("ok",)
            nulls = conn.execute("SELECT count(*) FROM poses WHERE hole IS NULL OR word1 IS NULL OR window_n IS NULL"
                                 " OR host_utc IS NULL").fetchone()[0]
            assert nulls == 0
        finally:
            conn.close()


@pytest.mark.timeout(60)
def test_serve_takes_its_settings_from_the_config_file(tmp_path):
    with sim_board(tmp_path) as board:
        sock, db = tmp_path / "cfg.sock", tmp_path / "cfg.sqlite"
        cfg = tmp_path / "armcal.toml"
        cfg.write_text(f'[armcal]\nport = "{board.link}"\nsocket = "{sock}"\ndb = "{db}"\nrate_hz = 50\n'
                       f'settle_s = 0.2\n')
        proc = subprocess.Popen([*ARMCAL, "serve", "--config", str(cfg)], stderr=subprocess.PIPE, text=True)
        try:
            greeting = wait_for_socket(proc, sock)
            assert greeting.port == board.link
            st = json.loads(armcal("status", "--config", str(cfg), "--json").stdout)
            assert st["daemon"]["db"] == str(db) and st["board"]["connected"]
            with DaemonClient(sock) as client:
                move_to(board, client, "J8", 40, "up")
                pose = client.request("capture", timeout_s=30, hole="J8", height_mm=40)["pose"]
                assert board.rate_hz == 50  # the daemon asked the board for the configured rate
                # a stable window of the configured 0.2 s holds at least half its 10 readings at 50 Hz
                assert pose["window_n"] >= math.ceil(0.2 * 50 * MIN_WINDOW_FRACTION)
                # an arm that never keeps still is refused in the words of the configured window
                board.set_motion(lambda t: (10.0, -20.0, 95.0 + 3.0 * math.sin(25.0 * t)))
                with pytest.raises(CaptureRefused, match=r"\b0\.2 s\b"):
                    client.request("capture", timeout_s=30, hole="C7", height_mm=0, settle_timeout_s=1.0)
                board.set_motion(None)
        finally:
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(timeout=20) == 0
            proc.stderr.close()


@pytest.mark.timeout(60)
def test_a_serve_that_cannot_open_the_board_says_so_and_leaves_no_database(tmp_path):
    db, sock = tmp_path / "station.sqlite", tmp_path / "d.sock"
    proc = armcal_process("serve", "--port", str(tmp_path / "no-board"), "--db", str(db), "--socket", str(sock))
    # a distinct exit status the unit does not restart on (RestartPreventExitStatus=78), one line for the journal
    assert proc.returncode == 78
    assert proc.stderr.strip().splitlines() == [
        f"armcal serve: error: the board's port {tmp_path / 'no-board'} does not exist: plug the board in (or fix "
        f"'port'; 'armcal ports' lists the boards), then start the daemon again (exit 78: the unit is not "
        f"restarted for it)"]
    assert not db.exists() and not sock.exists()
    unit = (REPO / "contrib" / "systemd" / "armcal.service").read_text()
    assert "RestartPreventExitStatus=78" in unit and "WatchdogSec=" in unit


@pytest.mark.timeout(60)
def test_the_daemon_pings_the_systemd_watchdog(tmp_path):
    notify = notify_socket(tmp_path)
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board)
        env = {"NOTIFY_SOCKET": str(tmp_path / "notify"), "WATCHDOG_USEC": "400000"}  # ping every 0.2 s
        with serve_process(settings, env=env) as proc:
            seen = []
            while seen.count("WATCHDOG=1") < 3:
                seen.extend(notify.recv(4096).decode().splitlines())
            assert "READY=1" in seen and seen.index("READY=1") < seen.index("WATCHDOG=1")
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(timeout=20) == 0


@contextmanager
def serving_one_pose(tmp_path):
    """``armcal serve`` on a simulated board with pose 1 (E5 at 80 mm) stored through the CLI."""
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board)
        with serve_process(settings) as proc:
            wait_for_socket(proc, settings.socket)
            with DaemonClient(settings.socket) as client:
                move_to(board, client, "E5", 80, "down")
                ok = armcal("capture", "--socket", str(settings.socket), "--hole", "E5", "--height", "80")
                assert ok.returncode == 0 and ok.stdout.startswith("stored pose 1"), ok.stderr
                yield board, settings, proc, client


def _stop(proc):
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=20) == 0
    return proc.stderr.read()


@pytest.mark.timeout(120)
@pytest.mark.parametrize("how", ["deleted", "replaced"])
def test_a_database_deleted_or_replaced_under_the_daemon_stops_capturing(tmp_path, how):
    with serving_one_pose(tmp_path) as (board, settings, proc, client):
        sock = str(settings.socket)
        if how == "deleted":
            settings.db.unlink()
        else:
            with open_store(tmp_path / "other.sqlite"):
                pass
            os.replace(tmp_path / "other.sqlite", settings.db)
        move_to(board, client, "B3", 0, "up")
        refused = armcal("capture", "--socket", sock, "--hole", "B3", "--height", "0")
        assert refused.returncode == 4, refused.stdout + refused.stderr
        assert "stored" not in refused.stdout
        why = "was deleted (or moved away)" if how == "deleted" else "was replaced by another file"
        assert f"database {settings.db} {why} while in use" in refused.stderr
        assert "capturing stopped" in refused.stderr and len(refused.stderr.strip().splitlines()) == 1
        status = client.request("status")
        assert why in status["daemon"]["capture_stopped"]
        assert status["poses"]["stored"] == 1  # what the open (gone) file holds: no more claimed
        text = armcal("status", "--socket", sock)
        assert text.returncode == 0 and f"CAPTURING STOPPED: database {settings.db} {why}" in text.stdout
        move_to(board, client, "I2", 0, "down")
        again = armcal("capture", "--socket", sock, "--hole", "I2", "--height", "0")
        assert again.returncode == 4 and "capturing stopped" in again.stderr
        err = _stop(proc)
    assert f"capturing stopped: database {settings.db} {why}" in err
    assert err.count("capture not stored") == 2
    # the daemon's WAL is not replayed onto the file put in its place, nor onto a new one
    with open_store(settings.db) as store:
        assert store.poses.count() == 0 and store.sessions.rows() == []


@pytest.mark.timeout(120)
def test_a_store_that_fails_on_a_full_file_is_logged_and_the_next_one_is_stored(tmp_path):
    resource = pytest.importorskip("resource")
    with serving_one_pose(tmp_path) as (board, settings, proc, client):
        sock = str(settings.socket)
        # ulimit -f on the running daemon: its files may not grow past their size now
        # the log emptied first (a checkpoint that truncates it), so the next commit must grow it
        wal = settings.db.with_name(settings.db.name + "-wal")
        reader = sqlite3.connect(settings.db)
        assert reader.execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchone()[0] == 0
        limit = wal.stat().st_size
        resource.prlimit(proc.pid, resource.RLIMIT_FSIZE, (limit, resource.RLIM_INFINITY))
        move_to(board, client, "B3", 0, "up")
        full = armcal("capture", "--socket", sock, "--hole", "B3", "--height", "0")
        assert full.returncode == 4 and "stored" not in full.stdout, full.stdout + full.stderr
        assert "ulimit -f" in full.stderr and len(full.stderr.strip().splitlines()) == 1
        resource.prlimit(proc.pid, resource.RLIMIT_FSIZE, (resource.RLIM_INFINITY, resource.RLIM_INFINITY))
        reader.close()
        ok = armcal("capture", "--socket", sock, "--hole", "B3", "--height", "0")
        assert ok.returncode == 0 and ok.stdout.startswith("stored pose 2"), ok.stdout + ok.stderr
        assert client.request("status")["daemon"]["capture_stopped"] is None
        err = _stop(proc)
    failed = [line for line in err.splitlines() if "not stored" in line]
    assert len(failed) == 1 and failed[0].startswith("<3>capture not stored")
    assert "hole=B3 height_mm=0" in failed[0] and "SQLITE_IOERR_WRITE" in failed[0]
    with open_store(settings.db) as store:
        assert [p.hole for p in store.poses.rows()] == ["E5", "B3"]
