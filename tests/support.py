"""Helpers shared by the tests (not a test module): waiting, the CLI in-process, stores of simulated poses."""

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
                      station: StationConfig | None = None) -> list[PoseRecord]:
    """``n`` poses of a capture plan read by the arm ``true_params``, as the store takes them."""
    station = station or StationConfig()
    rng = np.random.default_rng(seed)
    plan = capture_plan(station, n, rng)
    counts, targets = simulate_poses(true_params, station, plan, rng)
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
