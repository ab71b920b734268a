"""A reading older than the station's freshness limit is shown as stale, never as the arm's position.

After an unplug the daemon still holds the board's last reading; the arm may
have moved since.  ``latest``, ``status``, ``armcal measure`` and the capture
session's toolbar carry the reading's age and say STALE past
``reading_fresh_s``.  The pure parts run on a fake clock; the whole path runs
against the simulated board, unplugged.
"""

from __future__ import annotations

import json

import pytest
from daemon_support import move_to, running_daemon, settings_for, sim_board
from support import wait_for

from calibrate.errors import ConfigError
from daq.cli import main, nightly_cmds
from daq.cli.capture_session import Received, live_lines
from daq.cli.daemon_cmds import format_status
from daq.service.ipc import DaemonClient
from daq.service.replies import Reading, StatusReply, is_stale, stale_words
from daq.settings import load_settings
from firmware_sim.board import Fault


def _streamed(received_s: float, age_s: float = 0.01, **extra) -> Received:
    reading = Reading.model_validate({
        "seq": 1, "t_us": 1000, "flags": 0, "words": [512, 256, 700], "counts": [512, 256, 700],
        "valid": [True] * 3, "reasons": [None] * 3, "warnings": [False] * 3, "host_utc": None,
        "host_monotonic_s": received_s - age_s, "model": "nominal", "angles_deg": [10.0, -20.0, 90.0],
        "tip_m": [-0.3, 0.02, 0.04], "elbow": "up", "tip_u_mm": 0.4, "age_s": age_s, "stale": False,
        "fresh_limit_s": 0.5, **extra})
    return Received(reading, received_s)


def test_the_freshness_rule():
    assert not is_stale(0.5, 0.5) and is_stale(0.501, 0.5)
    assert is_stale(None, 0.5) and is_stale(float("nan"), 0.5)
    assert stale_words(18.23) == "STALE (18.2 s old): board gone?"


def test_the_toolbar_shows_a_fresh_reading_with_its_age_and_an_old_one_as_stale_on_a_fake_clock():
    reading = _streamed(received_s=100.0, age_s=0.02)
    arm, board = live_lines(reading, now_s=100.1)
    assert arm.startswith("angles ") and "tip" in arm and board == "board ok, reading 0.12 s old"
    arm, board = live_lines(reading, now_s=118.2)  # the board went 18 s ago: nothing came since
    assert arm == "angles -- STALE (18.2 s old): board gone?" and "tip" not in arm
    assert board.startswith("board: no reading for 18 s")
    # the daemon's own limit wins over the caller's default
    arm, _ = live_lines(_streamed(received_s=100.0, fresh_limit_s=2.0), now_s=101.5, fresh_s=0.5)
    assert "STALE" not in arm
    arm, _ = live_lines(_streamed(received_s=100.0, stale=True), now_s=100.0)
    assert "STALE" in arm


def test_measure_text_never_shows_a_stale_position():
    old = _streamed(received_s=100.0, age_s=18.2, counts=[1, 2, 3], stale=True, angles_deg=None, tip_m=None,
                    elbow=None, tip_u_mm=None).reading
    stale = nightly_cmds.stale_measurement(old, "nominal")
    assert stale.tip_m is None and stale.stale and stale.age_s == 18.2 and stale.to_dict()["tip_m"] is None
    text = nightly_cmds.measure_text(stale, "nominal")
    assert text.startswith("STALE (18.2 s old): board gone?") and " mm" not in text


@pytest.mark.parametrize("value", ["0", "-1", "1e308", "nan"])
def test_the_freshness_limit_has_a_physical_range(tmp_path, value):
    cfg = tmp_path / "armcal.toml"
    cfg.write_text(f"[armcal]\nreading_fresh_s = {value}\n")
    with pytest.raises(ConfigError, match="reading_fresh_s"):
        load_settings(cfg)


@pytest.mark.timeout(120)
def test_after_an_unplug_every_view_says_stale_and_none_shows_the_old_position(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(nightly_cmds, "MEASURE_WAIT_S", 0.3)
    with sim_board(tmp_path) as board:
        # a limit well above a loaded machine's delays: fresh is fresh however busy the test machine is
        settings = settings_for(tmp_path, board, reading_fresh_s=2.0)
        with running_daemon(settings), DaemonClient(settings.socket) as client:
            at_c7 = list(move_to(board, client, "C7", 40, "up"))
            fresh = client.request("latest")["reading"]
            assert fresh["stale"] is False and 0 <= fresh["age_s"] <= 2.0 and fresh["fresh_limit_s"] == 2.0
            sock = str(settings.socket)
            assert main(["measure", "--socket", sock, "--db", str(settings.db), "--once", "--json"]) == 0
            m = json.loads(capsys.readouterr().out)
            assert m["stale"] is False and len(m["tip_m"]) == 3 and 0 <= m["age_s"] <= 2.0

            board.inject(Fault.UNPLUG, seconds=60)
            board.set_pose("H3", 0, "down")  # the arm moves while the board is gone
            old = wait_for(lambda: (r := client.request("latest")["reading"])["stale"] and r,
                           what="the last reading to go stale")
            assert old["age_s"] > 2.0 and old["tip_m"] is None and old["angles_deg"] is None
            assert old["counts"] == at_c7  # the counts are the old ones, said to be old

            st = client.request("status")
            assert st["board"]["last_reading_stale"] is True and st["board"]["reading_fresh_s"] == 2.0
            assert "last reading STALE (" in format_status(StatusReply.model_validate(st))

            assert main(["measure", "--socket", sock, "--db", str(settings.db), "--once", "--json"]) == 6
            out, err = capsys.readouterr()
            m = json.loads(out)
            assert m["stale"] is True and m["tip_m"] is None and m["age_s"] > 2.0
            assert "no position measured: STALE (" in err and len(err.strip().splitlines()) == 1

            assert main(["measure", "--socket", sock, "--db", str(settings.db), "--once"]) == 6
            out, _ = capsys.readouterr()
            assert out.startswith("STALE (") and "board gone?" in out and " mm" not in out
