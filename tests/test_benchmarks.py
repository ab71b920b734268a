"""Every benchmark runs at its smallest size (``--smoke``), in this process, and prints its table.

Nothing here times anything: a benchmark's figures are for benchmarks/README.md
(``benchmarks/run_all.py``); what the suite checks is that each still runs
(a benchmark nothing runs rots) and prints a markdown table after its
``machine:`` line.  Which files are benchmarks is the convention of
``run_all.py`` (every ``benchmarks/*.py`` not starting with ``_``), so a new
benchmark is run here as soon as it exists.
"""

from __future__ import annotations

import runpy
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH))
import run_all  # noqa: E402  (benchmarks/ is no package)

SCRIPTS = [p.name for p in run_all.benchmarks(BENCH)]


def _has_table(text: str) -> bool:
    _, tables, _ = run_all.split_output(text)
    return any(len(t.splitlines()) >= 3 and set(t.splitlines()[1]) <= set("|-") for t in tables)


def test_two_tables_printed_one_under_the_other_are_two_tables():
    text = "machine: now\n| a | b |\n|---|---|\n| 1 | 2 |\n| c |\n|---|\n| 3 |\nnote"
    machine, tables, notes = run_all.split_output(text)
    assert (machine, notes) == ("now", ["note"])
    assert tables == ["| a | b |\n|---|---|\n| 1 | 2 |", "| c |\n|---|\n| 3 |"]


def test_the_convention_finds_the_benchmarks():
    assert "bench_nightly.py" in SCRIPTS and "run_all.py" not in SCRIPTS and "_bench.py" not in SCRIPTS


@pytest.mark.slow  # the file first: one worker takes it whole
@pytest.mark.timeout(120)
@pytest.mark.parametrize("name", SCRIPTS)
def test_each_benchmark_runs_at_its_smallest_size_and_prints_its_table(name, capsys, monkeypatch):
    monkeypatch.syspath_prepend(str(BENCH))  # and whatever the script puts on sys.path is undone after
    monkeypatch.setattr(sys, "argv", [str(BENCH / name), "--smoke"])
    namespace = runpy.run_path(str(BENCH / name), run_name=f"smoke_{Path(name).stem}")
    code = namespace["main"](["--smoke"])
    out = capsys.readouterr().out
    assert code in run_all.RAN, out[-2000:]  # 1: it ran and a target was missed (a smoke size proves nothing)
    assert out.startswith("machine: ") and _has_table(out), out[-2000:]


def test_run_all_rewrites_a_block_and_appends_a_missing_one():
    out = ("machine: 2026-12-25 01:00 UTC, load average 1.00, 1.00, 1.00 (1, 5, 15 min), 2 cores\n"
           "some words\n| a | b |\n|---|---|\n| 1 | 2 |\nafter\n")
    run = run_all.Run("bench_x.py", "python3 benchmarks/bench_x.py", 0, 12.3, out, "later, 2 cores")
    body = run_all.render(run)
    assert "| 1 | 2 |" in body and "2026-12-25 01:00 UTC" in body and "later, 2 cores" in body
    assert "```text\nsome words\nafter\n```" in body and "exit 0 (targets met), 12 s" in body
    readme = "# B\n\n<!-- run_all: bench_x.py -->\nold\n<!-- /run_all: bench_x.py -->\n\ntail\n"
    again = run_all.rewrite(readme, "bench_x.py", body)
    assert "old" not in again and body in again and again.endswith("\n\ntail\n")
    appended = run_all.rewrite(again, "bench_y.py", "new")
    assert appended.startswith(again.rstrip("\n")) and appended.endswith(
        "## `bench_y.py`\n\n<!-- run_all: bench_y.py -->\nnew\n<!-- /run_all: bench_y.py -->\n")

