"""The interactive session in a real terminal: tmux at 80x24, keys sent, the screen read back.

Drives capture, a refusal, undo, a cancel during settling (nothing stored),
an unplug and replug of the board (the toolbar comes back live) and quit,
against the simulated board and the daemon.  Skipped when tmux is missing.
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import time

import pytest
from daemon_support import ARMCAL, move_to, running_daemon, settings_for, sim_board

from daq.service.ipc import DaemonClient
from daq.store.storage import open_store
from firmware_sim.board import Fault

TMUX = shutil.which("tmux")
pytestmark = pytest.mark.skipif(TMUX is None, reason="tmux is not installed")


class Tmux:
    """One tmux server of its own, one 80x24 window running ``armcal capture``."""

    def __init__(self, tmp_path, *args: str):
        self.sock = str(tmp_path / "tmux.sock")
        cmd = " ".join(shlex.quote(a) for a in [*ARMCAL, "capture", *args])
        env = {k: v for k, v in os.environ.items() if not k.startswith("TMUX")}
        subprocess.run([TMUX, "-S", self.sock, "-f", "/dev/null", "new-session", "-d", "-s", "t", "-x", "80",
                        "-y", "24", f"{cmd}; echo EXIT=$?; sleep 60"], check=True, env=env, timeout=20)

    def screen(self) -> str:
        return subprocess.run([TMUX, "-S", self.sock, "capture-pane", "-p", "-t", "t"], capture_output=True,
                              text=True, timeout=10).stdout

    def wait(self, pattern: str, timeout_s: float = 30.0) -> str:
        regex = re.compile(pattern, re.S)
        deadline = time.monotonic() + timeout_s
        while True:
            text = self.screen()
            if regex.search(text):
                return text
            if time.monotonic() > deadline:
                raise AssertionError(f"did not see {pattern!r}; the screen shows:\n{text}")
            time.sleep(0.2)

    def keys(self, *keys: str) -> None:
        subprocess.run([TMUX, "-S", self.sock, "send-keys", "-t", "t", *keys], check=True, timeout=10)

    def type(self, text: str) -> None:
        self.keys("-l", text)
        self.keys("Enter")

    def close(self) -> None:
        subprocess.run([TMUX, "-S", self.sock, "kill-server"], capture_output=True, timeout=10)


def toolbar(screen: str) -> list[str]:
    return [line for line in screen.splitlines() if line.strip()][-2:]


@pytest.mark.timeout(180)
def test_the_session_at_80_by_24_in_tmux(tmp_path):
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board, settle_timeout_s=20.0)
        with running_daemon(settings, operator=None) as daemon, DaemonClient(settings.socket) as client:
            move_to(board, client, "C7", 40, "up")
            term = Tmux(tmp_path, "--socket", str(settings.socket), "--operator", "pat")
            try:
                live = r"angles +-?\d+\.\d\d +-?\d+\.\d\d +-?\d+\.\d\d deg +tip +[-+]\d+\.\d +[-+]\d+\.\d +[-+]\d+\.\d mm ±\d+\.\d +up"
                screen = term.wait(live)
                assert "capture session" in screen and "(operator pat, temperature not given)" in screen
                assert all(len(line) <= 80 for line in screen.splitlines())
                assert re.fullmatch(r"board ok, reading \d\.\d\d s old \| 0 in session, 0 stored",
                                    toolbar(screen)[1].strip())

                term.type("C7 40")
                screen = term.wait(r"stored pose 1: C7 at 40 mm, elbow up")
                term.wait(r"board ok, reading \d\.\d\d s old \| 1 in session, 1 stored")
                term.type("F12 0")  # a refusal: the tip is not there
                term.wait(r"REFUSED: the tip is [\d.]+ mm from F12 at 0 mm")

                move_to(board, client, "H3", 0, "down")
                term.type("H3 0")
                term.wait(r"stored pose 2: H3 at 0 mm, elbow down")
                term.type("undo")
                term.wait(r"undone pose 2: H3 at 0 mm, elbow down")

                # Ctrl-C while the arm does not settle: cancelled, nothing stored
                board.inject(Fault.JITTER, counts=3)
                term.type("H3 0")
                term.wait(r"board ok, reading \d\.\d\d s old \| capturing H3 0: hold still \(\^C cancels\)")
                term.keys("C-c")
                term.wait(r"cancelled H3 0: nothing stored")
                board.inject(Fault.JITTER, counts=0)
                time.sleep(1.0)  # longer than the settle window: a late store would show now
                assert daemon.store.poses.count() == 1

                # unplug for a few seconds: the toolbar says so, then is live again
                board.inject(Fault.UNPLUG, seconds=5)
                screen = term.wait(r"board: no reading for \d+ s", timeout_s=15)
                assert re.search(r"angles -- STALE \(\d+\.\d s old\): board gone\?", screen)
                assert not re.search(r"tip +[-+]\d", toolbar(screen)[0])  # never the last position as the arm's
                seen_unplugged = toolbar(screen)
                move_to(board, client, "B2", 80, "up")  # waits for the board to be back
                screen = term.wait(r"board ok", timeout_s=20)
                term.wait(live)
                seen_back = toolbar(term.screen())

                # history: the up arrow brings back the last line
                term.keys("Up")
                term.wait(r"capture> H3 0\s*\n")
                term.keys("C-c")  # clears the line, the session goes on
                term.type("quit")
                screen = term.wait(r"session ended.*EXIT=0")
                assert "Traceback" not in screen
                assert all(len(line) <= 80 for line in screen.splitlines())
            finally:
                print("\n".join(["--- unplugged:"] + locals().get("seen_unplugged", [])
                                + ["--- back:"] + locals().get("seen_back", [])))
                term.close()
            sid = [s for s in daemon.store.sessions.rows() if s.operator == "pat"][-1].id
        with open_store(settings.db) as store:
            assert store.sessions.get(sid).ended_utc  # quit ends the session in the database
            rows = store.poses.rows(include_excluded=True)
            assert [(r.hole, r.height_mm, r.excluded) for r in rows] == [("C7", 40.0, False), ("H3", 0.0, True)]
