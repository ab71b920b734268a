"""``armcal board check`` against the simulated board on a real pty, an encoder given a fault as armcal sim gives it."""

from __future__ import annotations

import json

import pytest
from support import armcal_here

from daq.cli.sim_cmds import sim_encoders
from firmware_sim.api import BoardSpec
from firmware_sim.board import SimulatedBoard
from firmware_sim.encoders import PERFECT_ENCODERS


@pytest.fixture(scope="module")
def board():
    b = SimulatedBoard(BoardSpec(seed=4))
    b.start()
    yield b
    b.stop()


@pytest.mark.timeout(30)
def test_a_magnet_too_far_fails_the_check_and_names_the_encoder(board):
    board.set_encoders(sim_encoders(None, ["2:field=weak", "1:flicker=0.3"]))  # armcal sim --encoder ...
    run = armcal_here("board", "check", "--port", board.link, "--seconds", "0.3", "--json",
                      env={"ARMCAL_CONFIG": "", "ARMCAL_SYSTEM_CONFIG": "/nonexistent"})
    assert run.returncode == 1, run.stderr
    doc = json.loads(run.stdout)
    assert doc["format"] == 1 and doc["verdict"] == "fault" and doc["exit_code"] == 1
    assert doc["board"]["serial"] == "SIM00001" and doc["link"]["lost_frames"] == 0
    assert doc["link"]["samples"] >= 20 and 80 < doc["link"]["achieved_rate_hz"] < 120
    one, two, three = doc["encoders"]
    assert two["rates"]["mag_dec"] == 1.0 and two["valid_fraction"] == 1.0
    assert [(f["level"], f["code"]) for f in two["findings"]] == [("fault", "too_far")]
    assert two["findings"][0]["words"] == "magnet too far from the chip (MagDEC 100 %): move it closer"
    # a count flickering between neighbours is normal: never more than one count, 0.5 counts RMS at most
    assert one["verdict"] == "ok" and one["spread_counts"] <= 1 and one["noise_counts_rms"] <= 0.5
    assert three["verdict"] == "ok" and three["noise_counts_rms"] == 0.0


@pytest.mark.timeout(30)
def test_a_good_board_passes_in_words(board):
    board.set_encoders(PERFECT_ENCODERS)
    run = armcal_here("board", "check", "--port", board.link, "--seconds", "0.2",
                      env={"ARMCAL_CONFIG": "", "ARMCAL_SYSTEM_CONFIG": "/nonexistent"})
    assert run.returncode == 0, run.stderr
    lines = run.stdout.splitlines()
    assert lines[0].startswith("board SIM00001 firmware 1.4 on ")
    assert [ln.split(":")[0] for ln in lines if ln.startswith("OK")] == ["OK     encoder 1", "OK     encoder 2",
                                                                          "OK     encoder 3"]
    assert lines[-1] == "verdict: ok: ready (exit 0)"


def test_no_port_or_a_bad_flag_is_one_line(tmp_path):
    env = {"ARMCAL_CONFIG": "", "ARMCAL_PORT": "", "ARMCAL_SYSTEM_CONFIG": str(tmp_path / "none.toml")}
    run = armcal_here("board", "check", env=env)
    assert run.returncode == 2 and run.stderr.count("\n") == 1 and "no board port" in run.stderr
    gone = armcal_here("board", "check", "--port", str(tmp_path / "ttyNONE"), env=env)
    assert gone.returncode == 6 and "no such port" in gone.stderr and gone.stdout == ""
    bad = armcal_here("board", "check", "--seconds", "0", env=env)
    assert bad.returncode == 2 and "--seconds" in bad.stderr
