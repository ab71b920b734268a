"""Lifecycle, the JSON-lines control socket, and ``armcal sim`` / ``armcal sim-ctl``."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading

import pytest
from sim_client import Client
from support import armcal_here

from calibrate.errors import TransportError
from daq.enc3.codec import EncoderWord, Ident, Info, Read, Sample
from firmware_sim.api import BoardSpec
from firmware_sim.board import SimulatedBoard
from firmware_sim.control import send

pytestmark = pytest.mark.timeout(60)


def sim_threads(besides: frozenset = frozenset()) -> list[str]:
    """The simulator's threads now, but those in ``besides`` (another test's board, still running)."""
    return sorted(t.name for t in threading.enumerate() if t.name.startswith("sim-") and t not in besides)


def running_threads() -> frozenset:
    return frozenset(threading.enumerate())


def test_stop_removes_the_link_and_leaves_no_threads(tmp_path):
    link = tmp_path / "ttyENC3"
    ctl = tmp_path / "ctl.sock"
    before = running_threads()
    b = SimulatedBoard(link=link, control=ctl)
    b.start()
    assert link.is_symlink() and ctl.is_socket()
    assert sim_threads(before) == ["sim-board", "sim-control"]
    c = Client(str(link))
    c.send(Ident())
    c.expect(Info)
    b.stop()
    c.close()
    assert not os.path.lexists(link) and not os.path.exists(ctl)
    assert sim_threads(before) == []
    b.stop()  # idempotent


def test_default_link_lives_in_a_temporary_directory_that_is_removed():
    with SimulatedBoard() as b:
        parent = os.path.dirname(b.link)
        assert os.path.islink(b.link)
    assert not os.path.exists(parent)


def test_a_regular_file_at_the_link_path_is_not_replaced(tmp_path):
    from calibrate.errors import InputError

    path = tmp_path / "precious"
    path.write_text("keep")
    before = running_threads()
    with pytest.raises(InputError):
        SimulatedBoard(link=path).start()
    assert path.read_text() == "keep"
    assert sim_threads(before) == []


def test_control_socket_requests(tmp_path):
    ctl = tmp_path / "ctl.sock"
    with SimulatedBoard(BoardSpec(seed=8), control=ctl) as b:
        st = send(ctl, {"cmd": "status"})
        assert st["ok"] and st["link"] == b.link and st["device"] == b.device
        r = send(ctl, {"cmd": "pose", "hole": "C7", "height_mm": 40, "elbow": "down"})
        assert r["ok"] and r["counts"] == list(b.counts)
        assert abs(r["true_tip_m"][0] + 0.26) < 1e-9
        r = send(ctl, {"cmd": "angles", "deg": [5, -10, 80]})
        assert r["ok"] and abs(b.angles_deg[2] - 80) < 1e-12
        r = send(ctl, {"cmd": "fault", "kind": "encoder_status", "joint": 2, "flag": "cof", "count": 1})
        assert r["ok"] and r["stats"]["encoder_status"] == 1
        c = Client(b.link)
        try:
            c.send(Read())
            assert EncoderWord.decode(c.expect(Sample).words[2]).invalid_reason == "cof"
        finally:
            c.close()
        r = send(ctl, {"cmd": "sent"})
        assert r["ok"] and r["total"] == 1 and r["samples"][0]["intact"]
        r = send(ctl, {"cmd": "rates", "spec": "bitflip=0.5,jitter=2"})
        assert r["ok"] and r["rates"] == {"bit_flip": 0.5}
        assert send(ctl, {"cmd": "status"})["jitter_counts"] == 2
        for bad in ({"cmd": "pose", "hole": "Q1", "height_mm": 0},
                    {"cmd": "fault", "kind": "nosuch"},
                    {"cmd": "angles", "deg": [1, 2]},
                    {"cmd": "launch"},
                    {"nocmd": 1}):
            r = send(ctl, bad)
            assert r["ok"] is False and r["error"]
        # not JSON at all: one error line back, the server carries on
        with socket.socket(socket.AF_UNIX) as s:
            s.settimeout(5)
            s.connect(str(ctl))
            s.sendall(b"{nope\n")
            assert json.loads(s.makefile().readline())["ok"] is False
        assert send(ctl, {"cmd": "status"})["ok"]


def test_send_to_a_missing_socket_is_a_transport_error(tmp_path):
    with pytest.raises(TransportError):
        send(tmp_path / "none.sock", {"cmd": "status"})


run_armcal = armcal_here  # the commands in this process, through main(); armcal sim below runs as its own


def test_cli_sim_runs_until_sigterm_and_cleans_up(tmp_path):
    link, ctl = tmp_path / "enc3", tmp_path / "enc3.ctl"
    proc = subprocess.Popen(
        [sys.executable, "-m", "daq", "sim", "--link", str(link), "--control", str(ctl),
         "--seed", "9", "--baud", "230400", "--faults", "garbage=0.1", "--encoder", "2:field=weak"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        lines = {}
        while "control" not in lines:
            line = proc.stdout.readline()
            assert line, proc.stderr.read()
            key, _, value = line.partition(": ")
            lines[key] = value.strip()
        assert lines["link"] == str(link) and lines["control"] == str(ctl)
        assert os.path.realpath(link) == lines["device"]
        ok = run_armcal("sim-ctl", "--control", str(ctl), "pose", "C7", "40", "up")
        assert ok.returncode == 0, ok.stderr
        assert json.loads(ok.stdout)["ok"]
        # a builder's board check sees the encoder the flag gave a magnet too far from its chip
        check = run_armcal("board", "check", "--port", str(link), "--baud", "230400", "--seconds", "0.3", "--json",
                           env={"ARMCAL_CONFIG": "", "ARMCAL_SYSTEM_CONFIG": str(tmp_path / "none.toml")})
        assert check.returncode == 1, check.stderr
        assert [f["code"] for f in json.loads(check.stdout)["encoders"][1]["findings"]] == ["too_far"]
        fixed = run_armcal("sim-ctl", "--control", str(ctl), "encoder", "2:field=ok")
        assert fixed.returncode == 0 and json.loads(fixed.stdout)["encoders"][1]["field"] == "ok"
        flt = run_armcal("sim-ctl", "--control", str(ctl), "fault", "jitter", "--counts", "1")
        assert flt.returncode == 0 and json.loads(flt.stdout)["stats"]["jitter"] == 1
        bad = run_armcal("sim-ctl", "--control", str(ctl), "pose", "Z1", "40")
        assert bad.returncode != 0 and bad.stderr.count("\n") == 1 and "Z1" in bad.stderr
        st = json.loads(run_armcal("sim-ctl", "--control", str(ctl), "status").stdout)
        assert st["baud"] == 230400 and st["max_rate_hz"] == 1280 and st["rates"] == {"garbage": 0.1}
    finally:
        proc.send_signal(signal.SIGTERM)
        _out, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    assert not os.path.lexists(link) and not os.path.exists(ctl)


@pytest.mark.parametrize("argv", [
    ["sim", "--faults", "bogus=1"],
    ["sim", "--link", "/nonexistent-dir/enc3"],
    ["sim", "--baud", "0"],
    ["sim", "--serial", "ENC3-042"],  # the simulated board never passes for a real one
    ["sim-ctl", "--control", "/nonexistent-dir/ctl", "status"],
])
def test_cli_errors_are_one_line(argv, monkeypatch):
    monkeypatch.delenv("ARMCAL_SIM_CONTROL", raising=False)
    r = run_armcal(*argv)
    assert r.returncode != 0
    assert r.stderr.count("\n") == 1 and "Traceback" not in r.stderr, r.stderr


def test_sim_ctl_without_a_socket_says_so(monkeypatch):
    monkeypatch.delenv("ARMCAL_SIM_CONTROL", raising=False)
    r = run_armcal("sim-ctl", "status")
    assert r.returncode == 2 and "--control" in r.stderr


def test_sent_limit_keeps_the_newest_and_indexes_stay_absolute(tmp_path):
    ctl = tmp_path / "ctl.sock"
    with SimulatedBoard(BoardSpec(sent_limit=5), control=ctl) as b:
        c = Client(b.link)
        try:
            for _ in range(8):
                c.send(Read())
                c.expect(Sample)
        finally:
            c.close()
        assert b.sent_count == 8
        assert [s.seq for s in b.sent] == [3, 4, 5, 6, 7]
        first, entries = b.sent_since(0, limit=2)
        assert first == 3 and [s.seq for s in entries] == [3, 4]
        assert b.sent_since(7)[1][0].seq == 7 and b.sent_since(8)[1] == []
        r = send(ctl, {"cmd": "sent", "start": 6})
        assert r["total"] == 8 and r["start"] == 6 and [s["seq"] for s in r["samples"]] == [6, 7]


def test_time_faults_need_a_running_board():
    from calibrate.errors import InputError
    from firmware_sim.board import Fault

    b = SimulatedBoard()
    for kind in (Fault.UNPLUG, Fault.STALL, Fault.RESET):
        with pytest.raises(InputError):
            b.inject(kind)
    b.inject(Fault.BIT_FLIP, count=2)  # frame faults may be armed before start
    assert b.stats == {"bit_flip": 1}
