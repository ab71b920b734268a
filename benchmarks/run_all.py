"""Run every benchmark at its full size and rewrite its figures in benchmarks/README.md.

Run: ``nice -n 10 python3 benchmarks/run_all.py [--only NAME ...] [--skip NAME ...] [--smoke] [--dry-run]``.

The convention (benchmarks/README.md, "Running them all"): a benchmark is a
file ``benchmarks/*.py`` whose name does not start with ``_`` (and is not this
one); it has ``main(argv)``, takes ``--smoke`` (its smallest size, what the
suite runs), and prints a ``machine:`` line and its figures as markdown tables.
Each benchmark runs here as its own process, one at a time, at its defaults
(the full size).  Its last run is kept in README.md between the two markers::

    <!-- run_all: bench_x.py -->
    ...
    <!-- /run_all: bench_x.py -->

rewritten from what it printed: the command, its exit status and time, the
date, the load average and the core count at its start and its end, its
tables, and the rest of its output as text.  A benchmark without markers gets
them at the end of README.md, so a new benchmark joins by being a file.  A
benchmark that fails (a traceback, an exit status other than 0 or 1: 1 is
"ran, a target missed") leaves its block as it was; the run then ends with
status 1, naming it.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from _bench import machine

HERE = Path(__file__).resolve().parent
README = HERE / "README.md"
RAN = (0, 1)  # exit statuses of a benchmark that ran: targets met, a target missed


def benchmarks(folder: Path = HERE) -> list[Path]:
    """Every benchmark of the convention in ``folder``, by name."""
    return sorted(p for p in folder.glob("*.py") if not p.name.startswith("_") and p.name != Path(__file__).name)


@dataclass(frozen=True)
class Run:
    """One benchmark's run: what was run, how it ended and what it printed."""

    name: str
    command: str
    exit_code: int
    seconds: float
    output: str
    machine_after: str

    @property
    def ran(self) -> bool:
        return self.exit_code in RAN


def split_output(text: str) -> tuple[str, list[str], list[str]]:
    """(the ``machine:`` line's text, the markdown tables, the other lines) of a benchmark's output."""
    machine_line, tables, notes, current = "", [], [], []
    lines = text.splitlines()
    for k, line in enumerate(lines):
        if line.startswith("|"):
            header_next = k + 1 < len(lines) and set(lines[k + 1].strip()) <= set("|-:") and "-" in lines[k + 1]
            if header_next and len(current) > 1:  # a header row right under a table: a table of its own
                tables.append("\n".join(current))
                current = []
            current.append(line)
            continue
        if current:
            tables.append("\n".join(current))
            current = []
        if line.startswith("machine: ") and not machine_line:
            machine_line = line.removeprefix("machine: ")
        elif line.strip():
            notes.append(line.rstrip())
    if current:
        tables.append("\n".join(current))
    return machine_line, tables, notes


def render(run: Run) -> str:
    """The README block's body for one run."""
    started, tables, notes = split_output(run.output)
    status = "targets met" if run.exit_code == 0 else "a target missed"
    parts = [f"Last run by `run_all.py`: `{run.command}`, exit {run.exit_code} ({status}), "
             f"{run.seconds:.0f} s; started {started or 'at an unknown time'}; ended {run.machine_after}."]
    parts += tables
    if notes:
        parts.append("```text\n" + "\n".join(notes) + "\n```")
    return "\n\n".join(parts)


def markers(name: str) -> tuple[str, str]:
    return f"<!-- run_all: {name} -->", f"<!-- /run_all: {name} -->"


def rewrite(readme: str, name: str, body: str) -> str:
    """``readme`` with the block of ``name`` holding ``body`` (appended at the end when it has none)."""
    start, end = markers(name)
    block = f"{start}\n{body}\n{end}"
    pattern = re.compile(re.escape(start) + r".*?" + re.escape(end), re.DOTALL)
    if pattern.search(readme):
        return pattern.sub(lambda _: block, readme, count=1)
    return readme.rstrip("\n") + f"\n\n## `{name}`\n\n{block}\n"


def run_one(path: Path, smoke: bool, timeout_s: float) -> Run:
    """Run one benchmark as its own process and keep what it printed."""
    argv = [sys.executable, str(path), *(["--smoke"] if smoke else [])]
    command = "python3 benchmarks/" + path.name + (" --smoke" if smoke else "")
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s, cwd=HERE.parent)
        code, out, err = proc.returncode, proc.stdout, proc.stderr
    except subprocess.TimeoutExpired as exc:
        code, out, err = -1, exc.stdout or "", f"timed out after {timeout_s:g} s"
        out = out.decode() if isinstance(out, bytes) else out
    seconds = time.perf_counter() - t0
    if code not in RAN:
        tail = (err or "").strip().splitlines()[-3:]
        print(f"  {path.name} failed ({code}): {' | '.join(tail)}", file=sys.stderr)
    return Run(path.name, command, code, seconds, out, machine())


def write_atomically(path: Path, text: str) -> None:
    """Replace ``path`` by ``text`` in one step (after each benchmark: no run lost, no half file)."""
    tmp = path.with_name(f".{path.name}.run_all")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="+", metavar="NAME", help="these benchmarks only (bench_nightly or bench_nightly.py)")
    ap.add_argument("--skip", nargs="+", metavar="NAME", default=[], help="leave these out")
    ap.add_argument("--smoke", action="store_true", help="each at its smallest size (a check that all run)")
    ap.add_argument("--dry-run", action="store_true", help="print the blocks instead of rewriting README.md")
    ap.add_argument("--timeout", type=float, default=3600.0, help="longest run of one benchmark, s (default 3600)")
    ap.add_argument("--readme", type=Path, default=README, help="the file to rewrite (default benchmarks/README.md)")
    args = ap.parse_args(argv)

    def named(names: list[str] | None) -> set[str]:
        return {n if n.endswith(".py") else f"{n}.py" for n in names or ()}

    chosen = [p for p in benchmarks() if (not args.only or p.name in named(args.only)) and p.name not in named(args.skip)]
    unknown = named(args.only) - {p.name for p in chosen}
    if unknown:
        print(f"run_all: no such benchmark: {', '.join(sorted(unknown))}", file=sys.stderr)
        return 2
    failed = []
    for path in chosen:
        print(f"{path.name} ...", flush=True)
        run = run_one(path, args.smoke, args.timeout)
        if not run.ran:
            failed.append(path.name)
            continue
        if args.dry_run or args.smoke:
            print(render(run), flush=True)
            continue
        write_atomically(args.readme, rewrite(args.readme.read_text(encoding="utf-8"), path.name, render(run)))
    if failed:
        print(f"run_all: failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
