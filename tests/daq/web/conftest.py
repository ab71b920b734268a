"""One simulated board, daemon and ``armcal web`` for the console's tests (and one browser)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from daemon_support import running_daemon, settings_for, sim_board
from web_support import CHROMIUM, CHROMIUM_ARGS, Station, first_line, start_web, stop


@pytest.fixture(scope="package")
def station(tmp_path_factory):
    """A simulated board, the daemon on it and ``armcal web --port 0`` in front of it."""
    tmp = tmp_path_factory.mktemp("web")
    with sim_board(tmp, seed=2) as board:
        board.set_pose(hole="C7", height_mm=40, elbow="up")
        # a capture the test cancels waits for the arm until the cancel comes, however loaded the machine
        settings = settings_for(tmp, board, settle_timeout_s=30.0)
        with running_daemon(settings, operator=None):
            proc = start_web(settings, "--port", "0")
            try:
                url = first_line(proc, 60.0)
                assert url.startswith("http://127.0.0.1:") and "/?token=" in url, url
                base, token = url.split("/?token=")
                yield Station(board, settings, url, base, token, proc)
            finally:
                stop(proc)


@pytest.fixture(scope="package")
def browser():
    """Debian's chromium, driven by Playwright (never a browser of Playwright's own download)."""
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (the test extra)")
    if not Path(CHROMIUM).exists() and shutil.which("chromium") is None:
        pytest.skip("chromium is not installed (apt-get install chromium)")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM if Path(CHROMIUM).exists() else shutil.which("chromium"),
                              args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            b.close()
