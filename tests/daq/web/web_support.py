"""Helpers of the console's tests: start ``armcal web``, read what it prints, stop it (not a test module)."""

from __future__ import annotations

import os
import select
import signal
import subprocess
import time
from dataclasses import dataclass

from daemon_support import ARMCAL

from daq.settings import Settings
from firmware_sim.board import SimulatedBoard

NO_SYSTEM_CONFIG = "/nonexistent-armcal-test/armcal.toml"
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync"]


@dataclass
class Station:
    board: SimulatedBoard
    settings: Settings
    url: str  # as printed: with the token
    base: str  # http://127.0.0.1:PORT
    token: str
    proc: subprocess.Popen


def first_line(proc: subprocess.Popen, timeout_s: float, stream: str = "stdout") -> str:
    """The first line the process prints on ``stream`` (it must come within ``timeout_s``)."""
    deadline = time.monotonic() + timeout_s
    buf = b""
    fd = getattr(proc, stream).fileno()
    while b"\n" not in buf:
        left = deadline - time.monotonic()
        if left <= 0 or proc.poll() is not None:
            raise AssertionError(f"armcal web printed no URL (exit {proc.poll()}): "
                                 f"{proc.stderr.read().decode(errors='replace') if proc.poll() is not None else ''}")
        ready, _, _ = select.select([fd], [], [], left)
        if ready:
            chunk = os.read(fd, 4096)
            if not chunk:
                continue
            buf += chunk
    return buf.split(b"\n", 1)[0].decode()


def start_web(settings: Settings, *extra: str) -> subprocess.Popen:
    env = {**os.environ, "ARMCAL_SYSTEM_CONFIG": NO_SYSTEM_CONFIG, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen([*ARMCAL, "web", "--socket", str(settings.socket), "--db", str(settings.db), *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)
    for f in (proc.stdout, proc.stderr):
        if f is not None:
            f.close()


