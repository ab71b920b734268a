"""Helpers shared by the daemon and capture-session tests (not a test module)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from contextlib import contextmanager
from pathlib import Path

from support import armcal_here, wait_for

from calibrate.errors import ArmcalError
from daq.service.daemon import Daemon
from daq.service.ipc import DaemonClient
from daq.service.replies import Greeting
from daq.settings import Settings
from firmware_sim.api import BoardSpec
from firmware_sim.board import SimulatedBoard

__all__ = ["ARMCAL", "armcal_here"]

ARMCAL = [sys.executable, "-c", "import sys; from daq.cli import main; sys.exit(main())"]


@contextmanager
def sim_board(tmp_path: Path, seed: int = 1, **kw):
    board = SimulatedBoard(BoardSpec(seed=seed, **kw), link=str(tmp_path / "enc3"))
    board.start()
    try:
        yield board
    finally:
        board.stop()


def settings_for(tmp_path: Path, board: SimulatedBoard, **kw) -> Settings:
    values = {"db": tmp_path / "armcal.sqlite", "socket": tmp_path / "run" / "armcal.sock",
                  "port": board.link, "rate_hz": 100, "settle_timeout_s": 5.0}
    values.update(kw)
    return Settings(**values)


@contextmanager
def running_daemon(settings: Settings, operator: str | None = "tester"):
    daemon = Daemon(settings, operator=operator)
    daemon.start()
    try:
        yield daemon
    finally:
        daemon.close()


def latest_counts(client: DaemonClient):
    try:
        reading = client.request("latest")["reading"]
    except ArmcalError:  # the daemon is not serving yet
        return None
    return None if reading is None else tuple(reading["counts"])


def move_to(board: SimulatedBoard, client: DaemonClient, hole: str, height_mm: float, elbow: str) -> tuple:
    """Rest the simulated tip in a hole and wait until the daemon reads the new counts."""
    board.set_pose(hole=hole, height_mm=height_mm, elbow=elbow)
    want = tuple(int(c) for c in board.counts)
    wait_for(lambda: latest_counts(client) == want, what=f"the daemon to read {hole} {height_mm} {elbow}")
    return want


@contextmanager
def serve_process(settings: Settings, *extra: str, env: dict | None = None):
    """``armcal serve`` as a subprocess; killed (and waited for) on exit."""
    cmd = [*ARMCAL, "serve", "--port", str(settings.port), "--db", str(settings.db),
           "--socket", str(settings.socket), "--rate", str(settings.rate_hz), *extra]
    full_env = {**os.environ, **(env or {})}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=full_env, text=True)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
        proc.communicate(timeout=10)


def wait_for_socket(proc: subprocess.Popen, socket_path: Path, timeout_s: float = 20.0) -> Greeting:
    def up():
        if proc.poll() is not None:
            raise AssertionError(f"armcal serve exited {proc.returncode}: {proc.stderr.read()}")
        try:
            with DaemonClient(socket_path, timeout_s=2.0) as c:
                return c.greeting
        except ArmcalError:  # not listening yet
            return None

    return wait_for(up, timeout_s, 0.1, what=f"armcal serve at {socket_path}")
