"""The report as a calibration certificate: its sections, from a database a station would hold."""

import hashlib
import html
import json
import re

import numpy as np
import pytest
from matplotlib.image import imread

from calibrate.simulate import capture_plan, perturbed_arm, simulate_poses
from calibrate.station import StationConfig
from daq.cli import armcal_version, main
from daq.nightly.certificate import CERTIFICATE_PLOTS, _id_ranges
from daq.nightly.run import calibrate_and_promote
from daq.service.capture import verification_plan
from daq.store.storage import PoseRecord, open_store

STATION = StationConfig()


def _records(true, plan, seed, purpose="calibration", session_id=None):
    counts, targets = simulate_poses(true, STATION, plan, np.random.default_rng(seed))
    return [
        PoseRecord(session_id=session_id, hole=h, height_mm=z, elbow=e, x_m=t[0], y_m=t[1], z_m=t[2],
                   count1=int(c[0]), count2=int(c[1]), count3=int(c[2]), purpose=purpose)
        for (h, z, e), c, t in zip(plan, counts, targets)
    ]


@pytest.fixture(scope="module")
def station_db(tmp_path_factory):
    path = tmp_path_factory.mktemp("certificate") / "armcal.sqlite"
    true = perturbed_arm(STATION, np.random.default_rng(4))
    with open_store(path) as store:
        sid = store.start_session(operator="kim", board_serial="SIM0042", firmware="1.4",
                                  station_json=STATION.model_dump_json())
        store.add_poses(_records(true, capture_plan(STATION, 30, np.random.default_rng(1)), 1, session_id=sid))
        vplan = [(s.hole, s.height_mm, s.elbow) for s in verification_plan(STATION)]
        store.add_poses(_records(true, vplan, 2, purpose="verification", session_id=sid))
        store.end_session(sid)
        first = calibrate_and_promote(store, STATION)
        victim = store.poses()[3]
        store.exclude_pose(victim.id, "tip slipped out of the hole")
        sid2 = store.start_session(operator="lee", board_serial="SIM0042", firmware="1.4")
        store.add_poses(_records(true, capture_plan(STATION, 12, np.random.default_rng(9)), 9, session_id=sid2))
        second = calibrate_and_promote(store, STATION, promote="always")
        third = calibrate_and_promote(store, STATION, promote="never")
    return path, first.calibration_id, second.calibration_id, victim.id, third.calibration_id


def _report(path, cid, out, capsys):
    assert main(["report", str(cid), "--db", str(path), "--out", str(out), "--no-compare"]) == 0
    capsys.readouterr()
    return (out / "index.html").read_text(encoding="utf-8")


@pytest.mark.timeout(180)
def test_the_certificate_has_every_section(station_db, tmp_path, capsys):
    path, first, second, _victim, _ = station_db
    page = _report(path, second, tmp_path / "r", capsys)
    text = re.sub(r"<[^>]+>", " ", page)
    text = re.sub(r"\s+", " ", text)

    # traceability: the version armcal --version prints, the station and its digest, board, people, dates
    with pytest.raises(SystemExit):
        main(["--version"])
    printed = capsys.readouterr().out.strip()
    assert printed == f"armcal {armcal_version()}" and f"software armcal {armcal_version()}" in text
    with open_store(path) as store:
        cal = store.calibration(second)
    assert hashlib.sha256(cal.station_json.encode()).hexdigest() in text
    assert '"counts_per_turn": 1024' in html.unescape(page)  # the configuration itself is on the page
    assert "serial SIM0042, firmware 1.4" in text
    assert "operators kim, lee" in text
    assert re.search(r"poses captured \d{4}-\d\d-\d\dT[\d:.]+\S* to \d{4}-", text)
    assert f"poses used {cal.n_poses} (ids" in text
    assert "tip slipped out of the hole" in text and "poses excluded 1" in text
    assert f"fitted {cal.created_utc}" in text

    # the verification, in words, with its worst pair and location and both plots
    assert re.search(r"Verification (PASSED|FAILED)", text)
    assert "worst pair" in text and "worst location" in text
    assert re.search(r"largest length error is \d+\.\d{3} mm over \d+ lengths", text)
    # the predicted uncertainty over the plate, per height
    assert "Predicted uncertainty over the plate" in text and "k = 2" in text
    for h in ("0 mm", "40 mm", "80 mm"):
        assert f"<td>{h}</td>" in page
    # the comparison with the calibration it replaced: parameters, held-out error, verification
    assert f"Comparison with the calibration it replaced (calibration {first})" in text
    assert "held-out ΣRMS (own poses)" in text and "E max (verification points)" in text
    assert "difference" in text
    # converged and the final cost in words with units, identified combinations and correlations
    # (the default fit weighs each pose by its predicted noise: its cost is a chi-square, no unit)
    assert re.search(r"The fit converged; its final cost is χ² = [\d.]+ \(dimensionless", text)
    assert "Identified combinations" in text and "d2 + d3 + de" in text
    # it prints cleanly
    assert "@media print" in page and "@page" in page
    for name in CERTIFICATE_PLOTS:
        png = tmp_path / "r" / name
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
        assert imread(png).shape[0] > 200
        assert f'alt="{name}"' in page


@pytest.mark.timeout(120)
def test_the_first_calibration_is_compared_with_the_nominal_arm(station_db, tmp_path, capsys):
    path, first, _, _, _ = station_db
    text = re.sub(r"\s+", " ", re.sub(r"<[^>]+>", " ", _report(path, first, tmp_path / "r1", capsys)))
    assert "Comparison with the calibration it replaced (nominal arm)" in text
    assert "Verification PASSED" in text  # a good calibration of this arm passes the default MPEs


@pytest.mark.timeout(120)
def test_a_calibration_kept_out_is_compared_with_the_one_it_was_judged_against(station_db, tmp_path, capsys):
    path, _, second, _, third = station_db
    text = re.sub(r"\s+", " ", re.sub(r"<[^>]+>", " ", _report(path, third, tmp_path / "r3", capsys)))
    assert (f"Comparison with the calibration it was judged against (it was not promoted) "
            f"(calibration {second})") in text


@pytest.mark.timeout(120)
def test_without_verification_points_the_certificate_says_so(tmp_path, capsys):
    path = tmp_path / "armcal.sqlite"
    true = perturbed_arm(STATION, np.random.default_rng(4))
    with open_store(path) as store:
        store.import_poses(_records(true, capture_plan(STATION, 20, np.random.default_rng(1)), 1))
        cid = calibrate_and_promote(store, STATION).calibration_id
    text = re.sub(r"\s+", " ", re.sub(r"<[^>]+>", " ", _report(path, cid, tmp_path / "r", capsys)))
    assert "Verification: not done — no verification points" in text
    assert "board not recorded (poses imported from files)" in text
    assert not (tmp_path / "r" / "verification_length.png").exists()


def test_id_ranges():
    assert _id_ranges((1, 2, 3, 7, 9, 10)) == "1-3, 7, 9-10"
    assert _id_ranges(()) == "none"
    assert json.dumps(_id_ranges((5,))) == '"5"'
