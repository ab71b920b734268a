"""Long commands speak on a terminal (a bar on stderr) and stay quiet under --json or off a terminal."""

import csv
import io
import sys

import pytest
from support import simulated_records

from calibrate.progress import Step
from daq.cli import main
from daq.cli.progress import TerminalProgress


class FakeTty(io.StringIO):
    """stderr as a terminal: what a person at the station sees."""

    def isatty(self):
        return True


def _run(argv, monkeypatch, tty: bool):
    err = FakeTty() if tty else io.StringIO()
    out = io.StringIO()
    monkeypatch.setattr(sys, "stderr", err)
    monkeypatch.setattr(sys, "stdout", out)
    code = main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


def test_the_bar_draws_each_stage_on_a_terminal_and_nothing_elsewhere():
    def feed(bar):
        for k in range(1, 4):
            bar(Step("cross-validation", k, 3, "folds"))
        bar(Step("lm fit", 7, None, "iterations", "best cost 12.5 χ²"))
        bar.close()

    tty = FakeTty()
    feed(TerminalProgress(tty, interval_s=0.0))  # every step drawn, whatever the clock says
    text = tty.getvalue()
    assert "cross-validation" in text and "3/3" in text and "lm fit" in text and "best cost 12.5 χ²" in text
    plain = io.StringIO()
    feed(TerminalProgress(plain))
    assert plain.getvalue() == ""
    quiet = FakeTty()
    feed(TerminalProgress(quiet, enabled=False))  # --json
    assert quiet.getvalue() == ""


@pytest.mark.timeout(120)
def test_calibrate_shows_the_fit_and_the_folds_on_a_terminal_only(db, monkeypatch):
    code, out, err = _run(["calibrate", "--db", db], monkeypatch, tty=True)
    assert code == 0
    assert "lm fit" in err and "cross-validation" in err and "5/5" in err
    assert "lm fit" not in out  # the bar is on stderr, the report on stdout
    code, out, err = _run(["calibrate", "--db", db], monkeypatch, tty=False)
    assert code == 0 and "cross-validation" not in err and "\r" not in err
    code, out, err = _run(["calibrate", "--db", db, "--json"], monkeypatch, tty=True)
    assert code == 0 and "cross-validation" not in err and "\r" not in err
    assert out.lstrip().startswith("{")


@pytest.mark.timeout(120)
def test_import_counts_its_rows_and_report_its_plots_on_a_terminal(tmp_path, true_arm, monkeypatch):
    path = tmp_path / "poses.csv"
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["count1", "count2", "count3", "x_m", "y_m", "z_m", "elbow"])
        for r in simulated_records(true_arm, 24, seed=3):
            w.writerow([*r.counts, *r.position_m, r.elbow])
    db = tmp_path / "armcal.sqlite"
    code, _, err = _run(["import", "--db", db, path], monkeypatch, tty=True)
    assert code == 0 and "import" in err and "24 rows" in err
    code, _, err = _run(["import", "--db", db, "--again", path], monkeypatch, tty=False)
    assert code == 0 and "rows" not in err
    assert _run(["calibrate", "--db", db, "--json"], monkeypatch, tty=False)[0] == 0
    code, _, err = _run(["report", "--db", db, "--out", tmp_path / "rep", "--no-compare"], monkeypatch, tty=True)
    assert code == 0 and "plots" in err and "writing" in err
    code, _, err = _run(["report", "--db", db, "--out", tmp_path / "rep2", "--no-compare"], monkeypatch,
                        tty=False)
    assert code == 0 and err == ""
