"""``armcal monitor`` end to end, in a subprocess, against the simulated board."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from support import armcal_here, wait_for

from daq.enc3.codec import BootReason

board_mod = pytest.importorskip("firmware_sim.board")
SimulatedBoard, BoardSpec, Fault = board_mod.SimulatedBoard, board_mod.BoardSpec, board_mod.Fault

MONITOR = [sys.executable, "-m", "daq", "monitor"]


def run_monitor(args, timeout_s=40):
    env = dict(os.environ)
    env.pop("ARMCAL_PORT", None)
    env.pop("ARMCAL_CONFIG", None)
    return subprocess.run(MONITOR + args, capture_output=True, text=True, timeout=timeout_s,
                          env=env, stdin=subprocess.DEVNULL)


def parse_jsonl(stdout):
    lines = [json.loads(line) for line in stdout.splitlines()]
    assert lines and "summary" in lines[-1]
    assert all("summary" not in line for line in lines[:-1])
    return lines[:-1], lines[-1]["summary"]


@pytest.mark.timeout(60)
def test_jsonl_count_every_line_matches_the_board():
    with SimulatedBoard(BoardSpec(seed=3)) as board:
        board.inject(Fault.ENCODER_STATUS, joint=2, flag="lin", count=500)
        proc = run_monitor(["--port", board.link, "--rate", "200", "--count", "150", "--jsonl"])
        assert proc.returncode == 0, proc.stderr
        wait_for(lambda: not board.streaming, 10, what="the board to stop streaming")  # STOP was sent
        sent = {s.seq: s for s in board.sent if s.intact}
    rows, summary = parse_jsonl(proc.stdout)
    assert len(rows) == 150 == summary["samples"]
    seqs = [r["seq"] for r in rows]
    assert seqs == list(range(seqs[0], seqs[0] + 150))
    for r in rows:  # the contract's keys, three of each, of the contract's types
        assert {"seq", "t_us", "counts", "valid", "angles_deg"} <= r.keys()
        assert len(r["counts"]) == len(r["valid"]) == len(r["angles_deg"]) == 3
        assert all(isinstance(v, bool) for v in r["valid"])
        s = sent[r["seq"]]
        assert r["t_us"] == s.t_us and r["words"] == list(s.words)
        assert r["valid"] == [True, True, False] and r["angles_deg"][2] is None
        assert all(isinstance(a, float) for a in r["angles_deg"][:2])
        assert all(isinstance(c, int) for c in r["counts"])
    assert {"samples", "crc_errors", "lost_samples", "invalid_readings", "board_resets",
            "reconnects"} <= summary.keys()
    # every reading the link received had joint 3 flagged: the 150 printed, and any that arrived
    # before the board answered STOP ("received" counts them; how many depends on the machine)
    assert summary["invalid_readings"] == summary["received"] >= 150
    for key in ("crc_errors", "lost_samples", "board_resets", "reconnects"):
        assert summary[key] == 0


@pytest.mark.timeout(60)
def test_jsonl_keeps_going_across_reset_and_unplug():
    with SimulatedBoard(BoardSpec(seed=4)) as board:
        env = dict(os.environ)
        env.pop("ARMCAL_CONFIG", None)
        proc = subprocess.Popen(
            MONITOR + ["--port", board.link, "--rate", "100", "--count", "400", "--jsonl"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
            stdin=subprocess.DEVNULL,
        )

        def after(n: int) -> None:  # until the board has streamed n more samples (not a clock)
            target = board.sent_count + n
            wait_for(lambda: board.sent_count >= target or proc.poll() is not None, 30,
                     what=f"{n} more samples")
            assert proc.poll() is None, proc.stderr.read()

        try:
            wait_for(lambda: board.streaming or proc.poll() is not None, 30, what="the monitor to start the stream")
            after(80)
            board.inject(Fault.BIT_FLIP, count=2)
            after(50)
            board.inject(Fault.RESET, reason=BootReason.BROWN_OUT)
            after(100)
            board.inject(Fault.UNPLUG, seconds=1.0)  # the monitor reconnects and reads on to 400
            out, err = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
        expected = [s.seq for s in board.sent if s.intact and s.flags & 1]
    assert proc.returncode == 0, err
    rows, summary = parse_jsonl(out)
    assert [r["seq"] for r in rows] == expected[:400]
    assert summary["samples"] == 400
    assert summary["crc_errors"] == 2 and summary["lost_samples"] == 2
    assert summary["board_resets"] >= 1 and summary["reconnects"] == 1
    assert "board reset (brown-out)" in err and "board back on" in err


@pytest.mark.timeout(30)
def test_missing_port_is_one_line_and_nonzero(tmp_path):
    proc = armcal_here("monitor", "--port", tmp_path / "ttyGONE", "--jsonl")
    assert proc.returncode != 0 and proc.stdout == ""
    assert proc.stderr.count("\n") == 1 and "ttyGONE" in proc.stderr
    assert "Traceback" not in proc.stderr


@pytest.mark.timeout(30)
def test_silent_port_is_one_line_and_nonzero():
    master, slave = os.openpty()
    try:
        proc = armcal_here("monitor", "--port", os.ttyname(slave), "--count", "5")
    finally:
        os.close(master)
        os.close(slave)
    assert proc.returncode == 7, proc.stderr  # BoardTimeout
    assert proc.stderr.count("\n") == 1 and "did not answer IDENT" in proc.stderr
    assert proc.stdout == "" and "Traceback" not in proc.stderr
    # it gives up rather than waits (the test's timeout); after how long is the session's rule,
    # tested on a fake clock in test_board_session.py


@pytest.mark.timeout(60)
def test_human_view_prints_plain_lines_when_not_a_tty():
    with SimulatedBoard(BoardSpec(seed=5)) as board:
        proc = armcal_here("monitor", "--port", board.link, "--rate", "100", "--count", "10")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert len(lines) == 11 and lines[-1].startswith("summary: ")
    assert all(line.startswith("seq ") and "angles_deg" in line for line in lines[:-1])
    assert "\r" not in proc.stdout


@pytest.mark.timeout(60)
def test_live_view_on_a_terminal_refreshes_one_status_line():
    master, slave = os.openpty()
    try:
        with SimulatedBoard(BoardSpec(seed=6)) as board:
            proc = subprocess.run(MONITOR + ["--port", board.link, "--rate", "100", "--duration", "1.5"],
                                  stdout=slave, stderr=subprocess.PIPE, text=True, timeout=40,
                                  stdin=subprocess.DEVNULL)
        os.set_blocking(master, False)
        screen = b""
        while True:
            try:
                chunk = os.read(master, 65536)
            except (BlockingIOError, OSError):
                break
            if not chunk:
                break
            screen += chunk
    finally:
        os.close(master)
        os.close(slave)
    assert proc.returncode == 0, proc.stderr
    text = screen.decode()
    assert text.count("\r\x1b[K") >= 3  # the status line was redrawn in place
    assert "link ok" in text and "reconnects 0" in text and "summary: samples" in text
