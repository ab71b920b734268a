"""The interactive capture session, driven through a pty as an operator would."""

from __future__ import annotations

import fcntl
import os
import re
import select
import struct
import subprocess
import termios
import time

import pytest
from daemon_support import ARMCAL, move_to, running_daemon, settings_for, sim_board
from support import armcal_here, wait_for

from daq.service.ipc import DaemonClient
from daq.store.storage import open_store

ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]|\x1b\][^\x07]*\x07|\x1b[=>]")


class Terminal:
    """The master side of a pty running ``armcal capture``."""

    def __init__(self, *args: str):
        self.master, slave = os.openpty()
        fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 80, 0, 0))  # an 80x24 terminal
        env = {**os.environ, "TERM": "xterm"}
        self.proc = subprocess.Popen([*ARMCAL, "capture", *args], stdin=slave, stdout=slave, stderr=slave,
                                     start_new_session=True, close_fds=True, env=env)
        os.close(slave)
        self.seen = ""

    def expect(self, pattern: str, timeout_s: float = 30.0) -> re.Match:
        """Read until ``pattern`` appears in the text after the previous match."""
        regex = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        while True:
            m = regex.search(self.seen)
            if m:
                self.seen = self.seen[m.end():]
                return m
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(f"did not see {pattern!r}; the screen shows: {self.seen[-800:]!r}")
            ready, _, _ = select.select([self.master], [], [], min(left, 0.5))
            if ready:
                try:
                    data = os.read(self.master, 4096)
                except OSError:  # the program ended and the pty closed
                    data = b""
                if b"\x1b[6n" in data:  # a cursor position request: answer as a terminal does
                    os.write(self.master, b"\x1b[1;1R")
                if not data and self.proc.poll() is not None:
                    raise AssertionError(f"armcal capture exited {self.proc.returncode}; last: {self.seen[-800:]!r}")
                self.seen += ANSI.sub("", data.decode(errors="replace")).replace("\r", "\n")

    def type(self, text: str) -> None:
        for ch in text:  # a person types one key at a time
            os.write(self.master, ch.encode())
        os.write(self.master, b"\r")

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=10)
        os.close(self.master)


@pytest.mark.timeout(120)
def test_an_operator_session_at_the_terminal(tmp_path):
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board)
        with running_daemon(settings, operator=None) as daemon, DaemonClient(settings.socket) as client:
            move_to(board, client, "C7", 40, "up")
            term = Terminal("--socket", str(settings.socket), "--operator", "pat")
            try:
                term.expect(r"capture session \d+ \(operator pat, temperature not given\)")
                m = term.expect(r"angles +(-?\d+\.\d\d) +(-?\d+\.\d\d) +(-?\d+\.\d\d) deg +tip +([-+]\d+\.\d) "
                                r"+([-+]\d+\.\d) +([-+]\d+\.\d) mm ±\d+\.\d +up")
                assert abs(float(m.group(4)) - (-260)) < 20 and abs(float(m.group(6)) - 40) < 20
                term.type("help")
                term.expect(r"quit +end the session")
                term.type("C7 40")
                term.expect(r"capturing C7 at 40 mm")
                term.expect(r"stored pose 1: C7 at 40 mm, elbow up .* 1 in this session, 1 stored, "
                            r"a calibration needs at least 8 poses")
                term.type("c7 40 up")
                term.expect(r"REFUSED: C7 at 40 mm with the elbow up is already captured at this station as pose 1: "
                            r".*exclude pose 1 \('armcal exclude 1 --reason TEXT'\), or type 'force c7 40 up' "
                            r"to repeat it on purpose")
                term.type("K7 0")
                term.expect(r"REFUSED: hole 'K7' is not on the plate")
                term.type("F12 0")
                term.expect(r"REFUSED: the tip is [\d.]+ mm from F12 at 0 mm .* most likely C7 at 40 mm.*type .force F12 0. to store it anyway")
                move_to(board, client, "H3", 0, "down")
                term.type("H3 0")
                term.expect(r"stored pose 2: H3 at 0 mm, elbow down")
                term.type("list")
                term.expect(r"pose +1 +C7 +40 mm +elbow up")
                term.expect(r"pose +2 +H3 +0 mm +elbow down")
                term.expect(r"2 pose\(s\) in this session, 2 stored in all")
                term.type("undo")
                term.expect(r"undone pose 2: H3 at 0 mm, elbow down \(kept in the database, excluded\); 1 in this session")
                term.type("next")
                term.expect(r"take next \(1 pose\(s\) at this station; worst tip uncertainty [\d.]+ mm\):"
                            r"\s+[A-J]\d+ +(0|40|80) (up|down) +-> [\d.]+ mm")
                term.type("count")
                term.expect(r"1 pose\(s\) in this session, 1 stored in all; too few poses for a calibration \(1; at least 8")
                term.type("quit")
                term.expect(r"session ended")
                assert term.proc.wait(timeout=20) == 0
            finally:
                term.close()
            assert daemon.session_id is None  # quit ended it
            sid = [s for s in daemon.store.sessions.rows() if s.operator == "pat"][-1].id
        with open_store(settings.db) as store:
            assert store.sessions.get(sid).operator == "pat" and store.sessions.get(sid).ended_utc
            rows = store.poses.rows(include_excluded=True, session_id=sid)
            assert [(r.hole, r.height_mm, r.elbow, r.excluded) for r in rows] == [
                ("C7", 40.0, "up", False), ("H3", 0.0, "down", True)]


@pytest.mark.timeout(60)
def test_the_session_says_when_no_daemon_runs(tmp_path):
    term = Terminal("--socket", str(tmp_path / "none.sock"))
    try:
        term.expect(r"armcal capture: error: no daemon at .*none\.sock: start it with armcal serve")
        assert term.proc.wait(timeout=20) != 0
    finally:
        term.close()


@pytest.mark.timeout(90)
def test_the_session_reads_tags_from_a_pipe_too(tmp_path):
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board)
        with running_daemon(settings) as _, DaemonClient(settings.socket) as client:
            move_to(board, client, "B2", 80, "down")
            proc = subprocess.run([*ARMCAL, "capture", "--socket", str(settings.socket)], input="B2 80\nlist\n",
                                  capture_output=True, text=True, timeout=60)
        assert proc.returncode == 0, proc.stderr
        assert "stored pose 1: B2 at 80 mm, elbow down" in proc.stdout
        assert re.search(r"pose +1 +B2 +80 mm +elbow down", proc.stdout) and "session ended" in proc.stdout
        assert "\x1b" not in proc.stdout


@pytest.mark.timeout(120)
def test_the_session_reconnects_after_the_daemon_restarts(tmp_path):
    from daq.service.daemon import Daemon

    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board)
        first = Daemon(settings)
        first.start()
        term = Terminal("--socket", str(settings.socket), "--operator", "pat")
        try:
            term.expect(r"capture session 2 \(operator pat, temperature not given\)")
            first.close()
            second = Daemon(settings)
            second.start()
            try:
                with DaemonClient(settings.socket) as client:
                    move_to(board, client, "D4", 0, "up")
                term.type("D4 0")
                term.expect(r"error: .*the next command reconnects")
                term.type("D4 0")
                term.expect(r"capture session 4 \(operator pat, temperature not given\)")
                term.expect(r"stored pose 1: D4 at 0 mm, elbow up")
                term.type("quit")
                assert term.proc.wait(timeout=20) == 0
            finally:
                second.close()
        finally:
            term.close()


@pytest.mark.timeout(120)
def test_another_clients_session_does_not_take_over_the_operators_undo(tmp_path):
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board)
        sock = str(settings.socket)
        with running_daemon(settings) as _, DaemonClient(settings.socket) as client:
            term = Terminal("--socket", sock, "--operator", "ana")
            try:
                term.expect(r"capture session 2 \(operator ana, temperature not given\)")
                move_to(board, client, "B2", 80, "down")
                term.type("B2 80")
                term.expect(r"stored pose 1: B2 at 80 mm")
                move_to(board, client, "C3", 0, "up")
                other = armcal_here("capture", "--socket", sock, "--hole", "C3", "--height", "0", "--operator", "bo")
                assert other.returncode == 0 and other.stdout.startswith("stored pose 2: C3"), other.stderr
                term.type("undo")
                term.expect(r"undone pose 1: B2 at 80 mm")
                move_to(board, client, "D4", 40, "up")
                term.type("D4 40")
                term.expect(r"yours goes on as capture session 4 \(operator ana\)")
                term.expect(r"stored pose 3: D4 at 40 mm")
                term.type("quit")
                assert term.proc.wait(timeout=20) == 0
            finally:
                term.close()
        with open_store(settings.db) as store:
            poses = {p.id: p for p in store.poses.rows(include_excluded=True)}
            operators = {s.id: s.operator for s in store.sessions.rows()}
        assert poses[1].excluded and operators[poses[1].session_id] == "ana"
        assert not poses[2].excluded and operators[poses[2].session_id] == "bo"
        assert not poses[3].excluded and operators[poses[3].session_id] == "ana"


@pytest.mark.timeout(90)
def test_an_idle_connection_the_daemon_closed_does_not_end_the_operators_session(tmp_path):
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board, client_idle_timeout_s=1.0)
        with running_daemon(settings) as daemon, DaemonClient(settings.socket) as client:
            term = Terminal("--socket", str(settings.socket), "--operator", "ana")
            try:
                m = term.expect(r"capture session (\d+) \(operator ana, temperature not given\)")
                # the command connections (the session's and this test's) are closed as idle;
                # only the session's stream, which is never idle, stays
                wait_for(lambda: all(c.subscribed for c in list(daemon.clients)), 30,
                         what="the daemon to close the idle command connections")
                move_to(board, client, "B2", 80, "down")
                term.type("B2 80")
                term.expect(r"stored pose 1: B2 at 80 mm")
                assert daemon.store.poses.rows()[0].session_id == int(m.group(1))
                term.type("quit")
                assert term.proc.wait(timeout=20) == 0
            finally:
                term.close()


@pytest.mark.timeout(120)
def test_keys_typed_before_the_session_is_ready_are_not_lost(tmp_path):
    # An operator who types while the session starts (or a script that does)
    # must not lose the keys when the terminal is switched to key-at-a-time input.
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board)
        with running_daemon(settings, operator=None), DaemonClient(settings.socket) as client:
            move_to(board, client, "C7", 40, "up")
            term = Terminal("--socket", str(settings.socket), "--operator", "pat")
            try:
                term.type("help")  # at once: the program has not even started
                term.expect(r"capture session \d+ \(operator pat, temperature not given\)")
                term.expect(r"quit +end the session")
                term.type("quit")
                term.expect(r"session ended")
                assert term.proc.wait(timeout=20) == 0
            finally:
                term.close()
