"""Verification poses captured through the daemon: ``capture --verify`` and the session's verify mode."""

from __future__ import annotations

import json

import pytest
from daemon_support import move_to, running_daemon, settings_for, sim_board
from test_capture_session import Terminal

from daq.cli import main
from daq.service.ipc import DaemonClient
from daq.store.storage import open_store


@pytest.mark.timeout(120)
def test_capture_verify_stores_verification_poses_and_may_repeat_a_location(tmp_path, capsys):
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board)
        with running_daemon(settings) as daemon, DaemonClient(settings.socket) as client:
            move_to(board, client, "C7", 40, "up")
            assert main(["capture", "--socket", str(settings.socket), "--hole", "C7", "--height", "40"]) == 0
            capsys.readouterr()
            for _ in range(2):  # a verification may repeat the same hole, height and elbow
                code = main(["capture", "--socket", str(settings.socket), "--hole", "C7", "--height", "40",
                             "--verify", "--json"])
                out = json.loads(capsys.readouterr().out)
                assert code == 0 and out["pose"]["purpose"] == "verification" and out["purpose"] == "verification"
            # a calibration pose may not repeat
            assert main(["capture", "--socket", str(settings.socket), "--hole", "C7", "--height", "40"]) == 2
            assert "already captured" in capsys.readouterr().err
            code = main(["capture", "--socket", str(settings.socket), "--hole", "C7", "--height", "40", "--json"])
            refused = json.loads(capsys.readouterr().out)
            assert code == 2 and refused["format"] == 2 and refused["stored"] is False
            assert refused["refusal"] == "duplicate" and "already captured" in refused["reason"]
            assert "give --force" in refused["reason"] and refused["pose_id"] is not None
            plan = client.request("plan", session_id=daemon.session_id)
            assert len(plan["remaining"]) == len(plan["plan"])  # C7 @ 40 is not in the plan
        with open_store(settings.db) as store:
            assert [p.purpose for p in store.poses.rows(purpose=None)] == ["calibration", "verification", "verification"]
            assert store.poses.count() == 1 and store.poses.count(purpose="verification") == 2


@pytest.mark.timeout(120)
def test_the_session_verify_mode_and_plan(tmp_path):
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board)
        with running_daemon(settings, operator=None), DaemonClient(settings.socket) as client:
            move_to(board, client, "A1", 0, "up")
            term = Terminal("--socket", str(settings.socket), "--operator", "pat")
            try:
                term.expect(r"capture session \d+ \(operator pat, temperature not given\)")
                term.type("plan")
                term.expect(r"verification plan: 0 of 26 poses taken in this session; type 'verify' first")
                term.expect(r"A1 +0 mm  elbow up and down +corner; long diagonal to J15 at 80 mm")
                term.type("verify")
                term.expect(r"verify mode: poses are stored as verification poses")
                term.expect(r"verify>")  # the prompt names the mode
                term.type("A1 0")
                term.expect(r"stored pose 1 \(verification\): A1 at 0 mm, elbow up .* 1 in this session, "
                            r"1 verification poses stored \(0 for calibration\)")
                move_to(board, client, "A1", 0, "down")
                term.type("A1 0")
                term.expect(r"stored pose 2 \(verification\): A1 at 0 mm, elbow down")
                term.type("plan")
                term.expect(r"verification plan: 2 of 26 poses taken in this session")
                term.expect(r"A1 +80 mm  elbow up and down")
                term.type("list")
                term.expect(r"pose +1 +A1 +0 mm +elbow up .* verification")
                term.type("calibrate")
                term.expect(r"calibration mode")
                term.type("A1 0")
                term.expect(r"stored pose 3: A1 at 0 mm, elbow down")
                term.type("quit")
                term.expect(r"session ended")
                assert term.proc.wait(timeout=20) == 0
            finally:
                term.close()
        with open_store(settings.db) as store:
            assert [p.purpose for p in store.poses.rows(purpose=None)] == ["verification", "verification", "calibration"]
