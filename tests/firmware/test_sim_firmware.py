"""``armcal sim --firmware [--micropython]``: the firmware's core on CPython behind a real pty,
and the command itself.

The board's tests are in ``sim_firmware_cases.py`` (the same tests run on the
core in MicroPython in test_sim_firmware_micropython.py, on another worker).
"""

from __future__ import annotations

import signal
import subprocess

import pytest
from daemon_support import ARMCAL
from support import armcal_here

from tests.firmware.node import require_micropython
from tests.firmware.sim_firmware_cases import *  # noqa: F403  (the board's tests, on this file's board)
from tests.firmware.sim_firmware_cases import BOOT, IDENT, INFO, board_fixture
from tests.firmware.spec_client import SpecClient

pytestmark = pytest.mark.timeout(120)
board = board_fixture("cpython")


def test_the_sim_command_refuses_flags_the_firmware_does_not_take():
    r = armcal_here("sim", "--micropython")
    assert r.returncode == 2 and "give --firmware too" in r.stderr
    r = armcal_here("sim", "--firmware", "--max-rate", "100")
    assert r.returncode == 2 and "claims its own max_rate_hz" in r.stderr


def test_armcal_sim_firmware_micropython_serves_the_core_until_sigterm(tmp_path):
    """The command a new user runs: its lines, a board that answers IDENT, a clean stop."""
    require_micropython()
    link = tmp_path / "enc3"
    proc = subprocess.Popen([*ARMCAL, "sim", "--firmware", "--micropython", "--link", str(link),
                             "--control", str(tmp_path / "ctl.sock")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        first = proc.stdout.readline()
        assert first.startswith("armcal sim: board SIM00001") and "(max 500 Hz)" in first
        lines = [proc.stdout.readline() for _ in range(3)]
        assert lines[1] == f"link: {link}\n"
        spec = SpecClient(str(link))
        try:
            spec.send(IDENT)
            frames = spec.until(INFO)
        finally:
            spec.close()
        assert set(frames[:-1]) <= {(BOOT, bytes((0,)))}  # a BOOT sent before the port opened may be lost
        assert frames[-1][1][:5] == bytes((1, 1, 0, 3, 10))
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for stream in (proc.stdout, proc.stderr):
            if stream is not None:
                stream.close()
    assert not link.exists()
