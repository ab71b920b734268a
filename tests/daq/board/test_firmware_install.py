"""``armcal firmware install`` where no board with MicroPython is: each failure is one clear line.

No hardware: a missing port, a pty where the simulated ENC3 board answers
(no MicroPython there: the builder is told how to flash it), mpremote
missing, firmware files missing; and the check after the reset, IDENT ->
INFO, against the firmware's own core behind a pty.
"""

from __future__ import annotations

import sys

import pytest
from daemon_support import sim_board
from support import armcal_here

from calibrate.errors import BoardProtocolError, InputError
from daq.board.firmware_install import InstallOptions, check_info, install_firmware
from firmware_sim.firmware_core import BOARD_FILES, firmware_dir
from firmware_sim.firmware_engine import FirmwareBoard

pytestmark = pytest.mark.timeout(30)


def test_a_missing_port_is_named(tmp_path):
    r = armcal_here("firmware", "install", "--port", tmp_path / "ttyACM9")
    assert r.returncode == 6 and r.stdout == ""
    assert "no port at" in r.stderr and "armcal ports" in r.stderr and "Traceback" not in r.stderr


def test_a_board_without_micropython_is_told_how_to_flash_it(tmp_path):
    with sim_board(tmp_path) as board:
        r = armcal_here("firmware", "install", "--port", board.link, "--repl-timeout", "0.2")
    assert r.returncode == 5 and r.stdout == "" and len(r.stderr.strip().splitlines()) == 1
    assert "does not answer as MicroPython" in r.stderr and "BOOTSEL" in r.stderr and "UF2" in r.stderr


def test_bad_timeouts_are_refused():
    r = armcal_here("firmware", "install", "--port", "/dev/null", "--repl-timeout", "0")
    assert r.returncode == 2 and "must be positive" in r.stderr


def test_without_mpremote_the_extra_is_named(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "mpremote.transport", None)
    port = tmp_path / "tty"
    port.touch()
    with pytest.raises(InputError, match=r"armcal\[firmware\]"):
        install_firmware(str(port), firmware_dir(), BOARD_FILES)


def test_missing_firmware_files_are_listed(tmp_path):
    with pytest.raises(InputError, match=r"board\.py, main\.py"):
        install_firmware("/dev/null", tmp_path, ("board.py", "main.py"))


def test_after_the_reset_the_firmware_must_answer_ident_with_a_conforming_info(tmp_path):
    with FirmwareBoard(link=tmp_path / "enc3") as board:
        info = check_info(board.link, InstallOptions(reboot_timeout_s=2.0, answer_timeout_s=2.0))
    assert (info.proto, info.n_enc, info.bits, info.max_rate_hz) == (1, 3, 10, 500)
    assert info.firmware == "1.0" and info.serial == "SIM00001"


def test_a_board_that_never_answers_ident_is_said_so(tmp_path):
    with sim_board(tmp_path) as board:
        board.inject("stall", seconds=3.0)
        with pytest.raises(BoardProtocolError, match="does not answer IDENT"):
            check_info(board.link, InstallOptions(reboot_timeout_s=1.0, answer_timeout_s=0.3))
