"""Helpers shared by the tests (not a test module): waiting, the fake clock, the CLI in-process, stores of
simulated poses."""

from __future__ import annotations

import io
import os
import subprocess
import time
from collections.abc import Callable
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from calibrate.simulate import capture_plan, simulate_poses
from calibrate.station import StationConfig
from daq.cli import main
from daq.store.storage import PoseRecord, open_store

REPO = Path(__file__).resolve().parents[1]
"""The repository's root (contrib/, docs/, ...), wherever a test file sits."""

T = TypeVar("T")


def wait_for(pred: Callable[[], T], timeout_s: float = 15.0, interval_s: float = 0.02,
             what: str = "condition") -> T:
    """Poll ``pred`` until it returns something truthy and return that; fail the test at the timeout."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = pred()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(interval_s)


class FakeClock:
    """The tests' one fake clock: a monotonic time, in seconds, that moves only when the test moves it.

    Calling it reads the time, so it stands in for ``time.monotonic`` or ``time.perf_counter``
    wherever code takes a clock (``LiveFeed(clock=...)``, ``store.monotonic``, a module's ``time``
    as ``SimpleNamespace(monotonic=clock)``); ``advance(dt_s)`` moves it on and returns the new
    time; ``tick_s`` moves it on by that much after each reading (a clock that every look finds
    later); ``us`` is the same time in whole microseconds (MicroPython's ``time.ticks_us``). It
    keeps whole nanoseconds, so a time advanced in steps is exactly the sum of its steps.
    """

    def __init__(self, t0_s: float = 0.0, *, tick_s: float = 0.0) -> None:
        self._ns = round(t0_s * 1e9)
        self._tick_ns = round(tick_s * 1e9)

    @property
    def now_s(self) -> float:
        return self._ns / 1e9

    @property
    def us(self) -> int:
        return self._ns // 1000

    def __call__(self) -> float:
        now_s = self.now_s
        self._ns += self._tick_ns
        return now_s

    def advance(self, dt_s: float) -> float:
        self._ns += round(dt_s * 1e9)
        return self.now_s


def armcal_here(*args: object, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    """``armcal ARGS`` run in this process, as the console script runs it (``main()``).

    Its exit status, stdout and stderr, as :func:`subprocess.run` would give
    them: a client command talking to a daemon that runs as a process of its
    own, or a command whose words and exit status are what is tested, without
    paying for an interpreter start each time.  ``env`` is added to the
    environment for the call.
    """
    argv = [str(a) for a in args]
    out, err = io.StringIO(), io.StringIO()
    saved = {k: os.environ.get(k) for k in env or {}}
    os.environ.update(env or {})
    try:
        with redirect_stdout(out), redirect_stderr(err):
            try:
                code = main(argv)
            except SystemExit as exc:  # argparse
                code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return subprocess.CompletedProcess(["armcal", *argv], code, out.getvalue(), err.getvalue())


def simulated_records(true_params: np.ndarray, n: int, seed: int,
                      station: StationConfig | None = None, **simulated: Any) -> list[PoseRecord]:
    """``n`` poses of a capture plan read by the arm ``true_params``, as the store takes them
    (``simulated``: :func:`calibrate.simulate.simulate_poses`' options, an encoder error...)."""
    station = station or StationConfig()
    rng = np.random.default_rng(seed)
    plan = capture_plan(station, n, rng)
    counts, targets = simulate_poses(true_params, station, plan, rng, **simulated)
    return [
        PoseRecord(hole=h, height_mm=z, elbow=e, x_m=t[0], y_m=t[1], z_m=t[2],
                   count1=int(c[0]), count2=int(c[1]), count3=int(c[2]))
        for (h, z, e), c, t in zip(plan, counts, targets)
    ]


def pose_db(path: Path, true_params: np.ndarray, n: int = 24, seed: int = 1, **kw: Any) -> Path:
    """A station database at ``path`` holding ``n`` imported simulated poses."""
    with open_store(path) as store:
        store.poses.import_records(simulated_records(true_params, n, seed, **kw))
    return path


def damaging_flip(path: Path) -> int:
    """The offset of a byte of database ``path`` whose flip (xor 0xFF) SQLite's own quick check refuses:
    the page-type byte of the last b-tree page that does, found on a scratch copy."""
    import shutil
    import sqlite3
    import tempfile

    data = path.read_bytes()
    page = int.from_bytes(data[16:18], "big") or 65536
    with tempfile.TemporaryDirectory() as tmp:
        scratch = Path(tmp) / "scratch.sqlite"
        for start in range(len(data) - page, page - 1, -page):
            shutil.copyfile(path, scratch)
            flip_in_place(scratch, start)
            conn = sqlite3.connect(scratch)
            try:
                damaged = conn.execute("PRAGMA quick_check").fetchall() != [("ok",)]
            except sqlite3.DatabaseError:
                damaged = True
            finally:
                conn.close()
            if damaged:
                return start
    raise AssertionError(f"no page of {path} fails the quick check with its type byte flipped")


def flip_in_place(path: Path, offset: int) -> None:
    """Flip one byte of ``path`` in place and put its times back as they were (``touch -r``)."""
    before = os.stat(path)
    with open(path, "r+b") as fh:
        fh.seek(offset)
        byte = fh.read(1)
        fh.seek(offset)
        fh.write(bytes([byte[0] ^ 0xFF]))
    os.utime(path, ns=(before.st_atime_ns, before.st_mtime_ns))
