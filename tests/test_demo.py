"""``armcal demo`` end to end, as a user runs it: a subprocess with nothing configured."""

import json
import os
import re
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from daq.nightly.report import PLOT_FILES


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def _stop_demo(proc: subprocess.Popen) -> None:
    """Kill the demo if it is still running, and the daemon it started (its own session)."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
        out, _ = proc.communicate(timeout=30)
        for pid in re.findall(r"armcal serve, pid (\d+)\)", out or ""):
            try:
                os.kill(int(pid), signal.SIGKILL)
            except ProcessLookupError:
                pass


def _start_demo(tmp_path: Path) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if not k.startswith("ARMCAL_")}
    env["HOME"] = str(tmp_path / "home")
    env["PYTHONUNBUFFERED"] = "1"
    return subprocess.Popen(
        [sys.executable, "-m", "daq", "demo", "--quick", "--seed", "3", "--out", str(tmp_path / "report")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=tmp_path,
        start_new_session=True,
    )


def _wait_for_daemon_line(proc: subprocess.Popen) -> tuple[int, Path]:
    """Read the demo's output until it names its daemon; return its pid and the board's link."""
    link = None
    for line in proc.stdout:
        m = re.search(r"\(link (\S+)\)", line)
        if m:
            link = Path(m.group(1))
        m = re.search(r"armcal serve, pid (\d+)\)", line)
        if m:
            return int(m.group(1)), link
    raise AssertionError(f"the demo ended before starting its daemon: {proc.stderr.read()}")


def _gone(pid: int, timeout_s: float = 15.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not _pid_alive(pid) or _zombie(pid):
            return True
        time.sleep(0.05)
    return False


def _zombie(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] == "Z"
    except OSError:
        return False


@pytest.mark.timeout(90)
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL], ids=["sigterm", "sigkill"])
def test_a_demo_killed_midway_takes_its_daemon_with_it(tmp_path, sig):
    proc = _start_demo(tmp_path)
    daemon_pid = None
    try:
        daemon_pid, link = _wait_for_daemon_line(proc)
        os.kill(proc.pid, sig)
        proc.wait(timeout=30)
        assert _gone(daemon_pid), f"armcal serve (pid {daemon_pid}) outlived the demo killed by {sig.name}"
        if sig == signal.SIGTERM:  # unwound: the board's link and the temporary files are gone too
            assert proc.returncode == 128 + signal.SIGTERM
            assert link is not None and not link.parent.exists()
    finally:
        _stop_demo(proc)
        if daemon_pid is not None and _pid_alive(daemon_pid):
            os.kill(daemon_pid, signal.SIGKILL)


@pytest.mark.slow(cpu_s=15)  # this file
@pytest.mark.timeout(240)
def test_demo_runs_the_whole_job_and_cleans_up(tmp_path):
    out = tmp_path / "report"
    env = {k: v for k, v in os.environ.items() if not k.startswith("ARMCAL_")}
    env["HOME"] = str(tmp_path / "home")  # nothing configured, and nothing written to the real home
    env["XDG_DATA_HOME"] = str(tmp_path / "home" / "data")
    # a station configured for real work in the environment is not the demo's: it runs on the built-in one
    station_cfg = tmp_path / "elsewhere.toml"
    station_cfg.write_text("[station.plate]\norigin_x_m = -0.32\n")
    env["ARMCAL_CONFIG"] = str(station_cfg)
    proc = subprocess.Popen(
        [sys.executable, "-m", "daq", "demo", "--quick", "--seed", "3", "--out", str(out), "--web"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=tmp_path,
        start_new_session=True,
    )
    try:
        # --web: once the report is written the station stays open behind the console, until Ctrl-C
        before = []
        for line in proc.stdout:
            before.append(line)
            if line.startswith("console: "):
                break
        url = before[-1].removeprefix("console: ").strip()
        assert url.startswith("http://127.0.0.1:") and "/?token=" in url, "".join(before)
        base = url.split("/?token=")[0]
        with pytest.raises(urllib.error.HTTPError) as no_token:
            urllib.request.urlopen(base + "/api/station", timeout=30)
        assert no_token.value.code == 401
        token = url.split("/?token=")[1]
        req = urllib.request.Request(base + "/api/poses", headers={"x-armcal-token": token})
        with urllib.request.urlopen(req, timeout=30) as resp:
            assert json.loads(resp.read())["count"] == 24 + 26  # the demo's station, as it was left
        os.killpg(proc.pid, signal.SIGINT)
        rest, stderr = proc.communicate(timeout=60)
        stdout = "".join(before) + rest
    finally:
        _stop_demo(proc)
    assert proc.returncode == 0, stderr + stdout
    assert "Traceback" not in stderr

    # every planned pose went through the daemon and was stored
    m = re.search(r"captured (\d+) poses", stdout)
    assert m and int(m.group(1)) == 24, stdout
    assert "refused" not in stdout.split("captured")[1].splitlines()[0]
    assert "elbow up" in stdout and "elbow down" in stdout
    for h in ("@  0 mm", "@ 40 mm", "@ 80 mm"):
        assert h in stdout

    # the first calibration beats the nominal arm and is promoted
    assert re.search(r"calibration 1 \(lm, full, 24 poses\).*promoted: held-out", stdout), stdout

    def sum_rms(label: str) -> float:
        line = next(line for line in stdout.splitlines() if line.startswith(label))
        return float(line.split()[-1])

    nominal = sum_rms("nominal arm, captured poses")
    fresh_nominal = sum_rms("nominal arm, 60 fresh poses")
    fresh_cal = sum_rms("calibrated, 60 fresh poses")
    held = sum_rms("calibrated, held out")
    assert fresh_cal < 0.3 * fresh_nominal and held < 0.3 * nominal

    # the verification plan was captured, and verify ran on the nominal and the calibrated arm
    m = re.search(r"captured (\d+) verification poses", stdout)
    assert m and int(m.group(1)) == 26, stdout
    assert "verification: candidate E max" in stdout  # the nightly job verified both
    block = stdout.split("verification on 26 verification points")[1].splitlines()
    assert block[1].split() == ["nominal", "calibrated"]
    rows = {line[:26].strip(): line[26:].split() for line in block[2:7]}
    e_nom, e_cal = (float(v) for v in rows["E max (mm)"])
    l_nom, l_cal = (float(v) for v in rows["L max (mm)"])
    assert e_cal < 0.6 * e_nom and l_cal < 0.6 * l_nom
    assert rows["passed"] == ["no", "yes"]

    # the five methods side by side on the captured poses (the paper's table shape, plus held out)
    table = stdout.split("the five methods on the same poses")[1].splitlines()
    assert table[1].split() == ["lm", "pso", "ga", "qpso", "sapso"]
    held_row = next(line for line in table if line.startswith("held-out ΣRMS (mm)"))
    held_by_method = [float(v) for v in held_row.split()[3:]]
    assert len(held_by_method) == 5 and max(held_by_method) < 0.3 * nominal
    assert any(line.startswith("final cost (χ²)") for line in table)  # whitened residuals and priors
    assert any(line.startswith("optimality gap") for line in table)

    # the report is there
    assert (out / "index.html").read_text(encoding="utf-8").startswith("<!DOCTYPE html>")
    for name in PLOT_FILES:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # as a certificate of a simulated station: marked SIMULATED, the auditor's sections first
    # promoted by the rules, released by nobody: a draft, no number (a number exists only once a person releases it)
    assert "(a DRAFT certificate: not released, no number, marked SIMULATED)" in stdout
    page = (out / "index.html").read_text(encoding="utf-8")
    text = re.sub(r"\s+", " ", re.sub(r"<[^>]+>", " ", page))
    assert "SIMULATED: these data come from a simulated board or the demo" in text
    assert '"SIMULATED: not a calibration of a real arm"' in page  # in the margin of every printed page
    heads = re.findall(r"<h2>([^<:]+)", page)
    assert heads[:10] == ["Environment", "Maximum permissible errors", "Results", "Test uncertainty", "Decision rule",
                          "Decision with three outcomes", "Interim checks", "Deviations from ISO 10360-12", "Approval",
                          "Calibration model and fit details"]
    assert "laboratory armcal demo (simulated station)" in text and "serial SIM-ARM-seed-3" in text
    assert "20 °C within range" in text and "expanded uncertainty U (k = 2) U_E = " in text
    assert "NOT RELEASED by a person: made active by the promotion rules" in text

    # and everything was shut down and removed
    daemon_pid = int(re.search(r"pid (\d+)\)", stdout).group(1))
    assert not _pid_alive(daemon_pid)
    tmp_db = Path(re.search(r"database (\S+)", stdout).group(1))
    assert not tmp_db.parent.exists()
    # nothing configured and no station data left behind (matplotlib may cache its fonts)
    assert not (tmp_path / "home" / "data" / "armcal").exists()
    assert not (tmp_path / "home" / ".local" / "share" / "armcal").exists()
