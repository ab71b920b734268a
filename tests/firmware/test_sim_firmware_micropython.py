"""``armcal sim --firmware --micropython``'s board: the firmware's core in MicroPython under
Node behind a real pty, through the same tests as the core on CPython (``sim_firmware_cases.py``).

A file of its own, so that xdist runs it beside test_sim_firmware.py: each board
is started once for its file, and most of each file's time is spent waiting on
the pty.
"""

from __future__ import annotations

import pytest

from tests.firmware.sim_firmware_cases import *  # noqa: F403  (the board's tests, on this file's board)
from tests.firmware.sim_firmware_cases import board_fixture

pytestmark = pytest.mark.timeout(120)
board = board_fixture("micropython")
