"""A calibrated bar on the simulated station: its ends seated through the daemon, its E in verify."""

from __future__ import annotations

import json

import numpy as np
import pytest
from daemon_support import latest_counts, running_daemon, settings_for, sim_board
from support import wait_for

from calibrate.artefact import ArtefactConfig
from calibrate.errors import CaptureRefused, ConfigError, InputError
from calibrate.simulate import simulate_poses
from daq.cli import main
from daq.service.capture import verification_plan
from daq.service.ipc import DaemonClient
from daq.service.requests import SeatRequest, parse_request
from daq.store.storage import PoseRecord, open_store

BAR = ArtefactConfig(name="bar-200", length_mm=200.0, U_mm=0.002, certificate="K-7")
CONFIG = '[[artefacts]]\nname = "bar-200"\nlength_mm = 200.0\nU_mm = 0.002\ncertificate = "K-7"\n'


def _seat(board, client, position, end, **kw):
    board.set_seat(position, end, "up", 200.0)
    want = tuple(int(c) for c in board.counts)
    wait_for(lambda: latest_counts(client) == want, what=f"the daemon to read {position} {end}")
    return client.send(SeatRequest(artefact="bar-200", position=position, end=end, **kw), timeout_s=20.0)


@pytest.mark.timeout(90)
def test_a_bar_seated_through_the_daemon_is_measured_by_verify(tmp_path, capsys):
    with sim_board(tmp_path) as board:
        settings = settings_for(tmp_path, board, artefacts=(BAR,), settle_s=0.05)
        with running_daemon(settings), DaemonClient(settings.socket) as client:
            first = _seat(board, client, "P1", "A")
            assert first.pose.artefact == "bar-200" and first.pose.artefact_position == "P1"
            assert first.pose.purpose == "verification" and first.pose.hole is None and first.distance_mm < 25.0
            with pytest.raises(CaptureRefused, match="from where position P1 puts end B of bar-200"):
                client.send(SeatRequest(artefact="bar-200", position="P1", end="B"), timeout_s=20.0)
            with pytest.raises(ConfigError, match="no artefact 'rod'"):
                client.send(SeatRequest(artefact="rod", position="P1", end="A"), timeout_s=20.0)
            for position, end in (("P1", "B"), ("P4", "A"), ("P4", "B"), ("P4", "B")):
                _seat(board, client, position, end)
        true = board.true_params
    plan = [(s.hole, s.height_mm, s.elbow) for s in verification_plan(settings.station)][:8]
    counts, targets = simulate_poses(true, settings.station, plan, np.random.default_rng(3))
    with open_store(settings.db) as store:
        store.poses.import_records([PoseRecord(hole=h, height_mm=z, elbow=e, x_m=t[0], y_m=t[1], z_m=t[2], count1=int(c[0]),
                                       count2=int(c[1]), count3=int(c[2]), purpose="verification")
                            for (h, z, e), c, t in zip(plan, counts, targets)])
    cfg = tmp_path / "station.toml"
    cfg.write_text(CONFIG)
    code = main(["verify", "--db", str(settings.db), "--nominal", "--json", "--config", str(cfg)])
    out = json.loads(capsys.readouterr().out)
    assert code in (0, 1, 8) and out["n_points"] == 8  # the seatings are not plate points
    bar = out["bar"]
    assert [p["position"] for p in bar["positions"]] == ["P1", "P4"] and bar["positions"][1]["n_b"] == 2
    assert all(abs(p["e_mm"]) < 15.0 and p["nominal_mm"] == 200.0 for p in bar["positions"])
    assert "repeated seatings of the bar's ends" in out["repeatability"]["source"]
    assert code == {"conforms": 0, "does_not_conform": 1, "not_proven": 8}[out["decision"]]


def test_a_seating_is_refused_before_the_daemon_when_the_bar_or_position_is_wrong(tmp_path, capsys):
    cfg = tmp_path / "station.toml"
    cfg.write_text(CONFIG)
    sock = ["--socket", str(tmp_path / "none.sock"), "--config", str(cfg)]
    for argv, words in ((["--artefact", "bar-200", "--position", "P2", "--end", "A"], "give --verify"),
                        (["--verify", "--artefact", "rod", "--position", "P2", "--end", "A"], "no artefact 'rod'"),
                        (["--verify", "--artefact", "bar-200", "--position", "P9", "--end", "A"], "one of P1"),
                        (["--verify", "--artefact", "bar-200", "--end", "A"], "needs --artefact NAME, --position")):
        assert main(["capture", *sock, *argv]) == 2
        err = capsys.readouterr().err
        assert words in err and len(err.strip().splitlines()) == 1
    with pytest.raises(InputError, match="seat: field 'end'"):  # the daemon refuses it in one line too
        parse_request({"cmd": "seat", "artefact": "bar-200", "position": "P1", "end": "C"})
