"""What every benchmark shares: the machine's line, a markdown table, a child's peak memory.

Not a benchmark itself (``run_all.py`` and the suite's smoke test skip files
whose name starts with ``_``).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SMOKE_HELP = "the smallest size, a few seconds (what the test suite runs): proves the benchmark runs, measures nothing"


def add_smoke(ap: argparse.ArgumentParser) -> None:
    """The ``--smoke`` flag every benchmark takes."""
    ap.add_argument("--smoke", action="store_true", help=SMOKE_HELP)


def machine() -> str:
    """When and on what: the UTC time, the load average and the core count."""
    load = ", ".join(f"{v:.2f}" for v in os.getloadavg())
    return (f"{datetime.now(UTC).strftime('%Y-%m-%d %H:%M UTC')}, load average {load} (1, 5, 15 min), "
            f"{os.cpu_count()} cores")


def print_machine() -> None:
    """The machine's line, first in a benchmark's output."""
    print(f"machine: {machine()}", flush=True)


def table(header: Sequence[str], rows: Iterable[Sequence[object]]) -> str:
    """A markdown table (what ``run_all.py`` copies into benchmarks/README.md)."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


def print_table(header: Sequence[str], rows: Iterable[Sequence[object]]) -> None:
    print(table(header, rows), flush=True)


def armcal_command() -> list[str]:
    """How to start ``armcal`` from this interpreter (the console script beside it, else ``-m daq``)."""
    script = Path(sys.executable).with_name("armcal")
    return [str(script)] if script.exists() else [sys.executable, "-m", "daq"]


@dataclass(frozen=True)
class Child:
    """How one child process ran: wall and CPU seconds, peak RSS, exit code and stdout."""

    wall_s: float
    cpu_s: float
    rss_mb: float
    exit_code: int
    stdout: str


def run_child(argv: list[str], env: dict[str, str] | None = None, check: bool = True) -> tuple[float, float, int, str]:
    """(wall s, peak RSS MB, exit code, stdout) of one child process, its own peak (``wait4``)."""
    c = child(argv, env, check)
    return c.wall_s, c.rss_mb, c.exit_code, c.stdout


def child(argv: list[str], env: dict[str, str] | None = None, check: bool = True) -> Child:
    """Run one child process: its own figures (``wait4``: its CPU and peak RSS, not this process's)."""
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        t0 = time.perf_counter()
        proc = subprocess.Popen(argv, stdout=out, stderr=err, text=True, env=env, cwd=ROOT)
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t0
        proc.returncode = code = os.waitstatus_to_exitcode(status)
        out.seek(0)
        err.seek(0)
        if check and code != 0:
            raise SystemExit(f"{' '.join(argv[:3])} failed ({code}): {err.read().strip()[-500:]}")
        return Child(wall, usage.ru_utime + usage.ru_stime, usage.ru_maxrss / 1024.0, code, out.read().strip())
