"""CPU time of an ``armcal`` process before it does anything: the parser, ``status``, ``--help``.

Run: ``python3 benchmarks/bench_startup.py [--repeats 7] [--baseline REV]``.

Each command runs as ``python -m daq ...`` in a child process, and its CPU
time is the child's user + system time (``resource.getrusage(RUSAGE_CHILDREN)``
before and after).  The baseline is the same commands run from the tree of the
commit before commands imported what they run when they run (``--baseline``,
by default the parent of the commit that added ``daq/cli/options.py``),
unpacked with ``git archive`` into a temporary directory (no worktree, nothing
left behind) and put first on ``PYTHONPATH``.  Both trees run in the same
interpreter, with byte-code written (one unmeasured run of each command first)
and the runs of the two trees interleaved, so that the machine's load falls on
both alike.  ``python -c pass`` is the floor: the interpreter itself.

The commands: ``--version``; ``status --socket /nonexistent/armcal.sock``
(no daemon there: one line and exit 6, after the client's imports); ``serve
--help``; ``serve --port /nonexistent/ttyACM0 ...`` (no board there: one line
and exit 78, after the daemon's imports).  Prints the median CPU of each, per
tree, and the ratio.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

from _bench import ROOT, add_smoke, print_machine, print_table

COMMANDS: dict[str, list[str]] = {
    "--version": ["--version"],
    "status (no daemon)": ["status", "--socket", "/nonexistent/armcal.sock"],
    "serve --help": ["serve", "--help"],
    "serve (no board)": ["serve", "--port", "/nonexistent/ttyACM0", "--socket", "/nonexistent/armcal.sock",
                         "--db", "/nonexistent/armcal.sqlite"],
}


def _git(*args: str) -> str:
    return subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True, check=True).stdout.strip()


def default_baseline() -> str:
    """The parent of the commit that added daq/cli/options.py (the parsers' light options)."""
    added = _git("log", "--diff-filter=A", "--format=%H", "--", "daq/cli/options.py").splitlines()
    if not added:
        raise SystemExit("no commit adds daq/cli/options.py here: give --baseline REV")
    return _git("rev-parse", f"{added[-1]}^")


def unpack(rev: str, into: Path) -> Path:
    """The tree of ``rev`` (its packages only) under ``into``."""
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", "--format=tar", rev, "daq", "calibrate",
                              "firmware_sim"], capture_output=True, check=True).stdout
    tar_path = into / "tree.tar"
    tar_path.write_bytes(archive)
    with tarfile.open(tar_path) as tar:
        tar.extractall(into / "tree", filter="data")
    return into / "tree"


def child_cpu_s(argv: list[str], tree: Path, env: dict[str, str]) -> float:
    """User + system CPU seconds of one child running ``argv`` on ``tree``."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run(argv, cwd=tree, env={**env, "PYTHONPATH": str(tree)}, stdin=subprocess.DEVNULL,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=120)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7, help="runs of each command on each tree (default 7)")
    ap.add_argument("--baseline", metavar="REV", help="the commit to compare with (default: see the docstring)")
    add_smoke(ap)
    args = ap.parse_args(argv)
    commands = {} if args.smoke else COMMANDS  # smoke: the floor alone, once (the trees' code never compiled)
    if args.smoke:
        args.repeats = 1
    rev = args.baseline or default_baseline()
    print_machine()
    env = {k: v for k, v in os.environ.items() if not k.startswith("ARMCAL_") and k != "PYTHONDONTWRITEBYTECODE"}
    env["ARMCAL_SYSTEM_CONFIG"] = "/nonexistent/armcal.toml"
    print(f"baseline {rev[:10]}; {args.repeats} runs each; median CPU (user + system) of the child")
    with tempfile.TemporaryDirectory(prefix="armcal-bench-startup-") as tmp:
        trees = {"now": ROOT, "baseline": unpack(rev, Path(tmp))}
        runs = {"python -c pass": [sys.executable, "-c", "pass"]} | {
            name: [sys.executable, "-m", "daq", *argv] for name, argv in commands.items()}
        for argv in runs.values():  # byte-code written, caches warm
            for tree in trees.values():
                if not args.smoke:
                    child_cpu_s(argv, tree, env)
        cpu: dict[tuple[str, str], list[float]] = {}
        for _ in range(args.repeats):
            for name, argv in runs.items():
                for label, tree in trees.items():
                    cpu.setdefault((name, label), []).append(child_cpu_s(argv, tree, env))
    rows = []
    for name in runs:
        now, base = statistics.median(cpu[name, "now"]), statistics.median(cpu[name, "baseline"])
        rows.append([name, f"{now:.3f}", f"{base:.3f}", f"{base / now if now else float('nan'):.1f}×"])
    print_table(["command", "now s", "baseline s", "baseline / now"], rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
