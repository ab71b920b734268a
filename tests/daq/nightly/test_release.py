"""Release by a person, end to end: the nightly job in release mode, armcal release and
--revoke, armcal calibrations, the audit trail and the certificate's approval."""

import json
import re
from datetime import datetime, timedelta

import numpy as np
import pytest
from support import simulated_records

from calibrate.simulate import simulate_poses
from calibrate.station import StationConfig
from daq.cli import main
from daq.service.capture import verification_plan
from daq.store.storage import PoseRecord, open_store
from daq.store.tables import ImportSource

STATION = StationConfig()


def _run(argv, capsys):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture
def station(tmp_path, true_arm):
    """A database with calibration and verification poses, and a configuration in release mode."""
    db = tmp_path / "armcal.sqlite"
    plan = [(s.hole, s.height_mm, s.elbow) for s in verification_plan(STATION)]
    counts, targets = simulate_poses(true_arm, STATION, plan, np.random.default_rng(5))
    with open_store(db) as store:
        store.poses.import_records(simulated_records(true_arm, 30, seed=1), ImportSource(temperature_c=20.0))
        store.poses.import_records([PoseRecord(hole=h, height_mm=z, elbow=e, x_m=t[0], y_m=t[1], z_m=t[2],
                                       count1=int(c[0]), count2=int(c[1]), count3=int(c[2]), purpose="verification")
                            for (h, z, e), c, t in zip(plan, counts, targets)],
            ImportSource(temperature_c=20.0))
    cfg = tmp_path / "armcal.toml"
    certs = tmp_path / "certificates"
    cfg.write_text(f'[armcal]\ndb = "{db}"\n[nightly]\npromote = "release"\ncertificates_dir = "{certs}"\n')
    return db, cfg, certs


def _page_text(path):
    return re.sub(r"\s+", " ", re.sub(r"<[^>]+>", " ", path.read_text(encoding="utf-8")))


@pytest.mark.timeout(600)
def test_a_calibration_goes_into_service_only_when_a_person_releases_it(station, tmp_path, capsys):
    db, cfg, certs = station
    # the nightly job in release mode: stored, verified, certified; not active
    code, out, err = _run(["calibrate", "--config", cfg, "--json"], capsys)
    assert code == 0, err
    first = json.loads(out)
    cid = first["calibration_id"]
    assert first["promotion_code"] == "awaiting_release" and first["recommended"] and not first["promoted"]
    assert first["promotion_reason"].startswith("awaiting release by a person; the promotion rules recommend it")
    folder = certs / first["certificate"]["folder"].split("/")[-1]
    assert re.fullmatch(rf"\d{{4}}-\d\d-\d\dT\d{{6}}Z-calibration-{cid}", folder.name)
    assert {p.name for p in folder.iterdir()} >= {"index.html", "verification.json"}
    verification = json.loads((folder / "verification.json").read_text())
    assert verification["calibration_id"] == cid and verification["verification"]["candidate"]["passed"]
    assert f"written to {folder}" in err and f"armcal release {cid} --by NAME" in err  # the journal line
    assert "NOT RELEASED: no person has released this calibration" in _page_text(folder / "index.html")
    assert first["certificate"]["number"] is None and first["certificate"]["draft"]  # no number before release
    assert "DRAFT calibration certificate: not released, no number" in _page_text(folder / "index.html")
    with open_store(db) as store:
        assert store.calibrations.active() is None and store.audit.rows() == []
    # it cannot be slipped into service by activate either
    code, _, err = _run(["activate", cid, "--config", cfg], capsys)
    assert code == 2 and "nobody released it" in err and f"armcal release {cid} --by NAME" in err

    # a person releases it
    code, out, err = _run(["release", cid, "--by", "Ana Lima", "--reason", "verification passed", "--config", cfg,
                           "--json"], capsys)
    assert code == 0, err
    released = json.loads(out)
    assert released["released"] == cid and released["released_by"] == "Ana Lima" and released["before"] is None
    with open_store(db) as store:
        cal = store.calibrations.get(cid)
        assert cal.active and cal.released_by == "Ana Lima"
        rows = [(r.action, r.actor, r.calibration_from, r.calibration_to) for r in store.audit.rows()]
        assert rows == [("release", "Ana Lima", None, cid), ("activate", "Ana Lima", None, cid)]
        assert store.audit.rows(action="release")[0].reason == "verification passed"
    code, out, _ = _run(["calibrations", "--config", cfg, "--json"], capsys)
    (row,) = json.loads(out)["calibrations"]
    assert row["released_by"] == "Ana Lima" and row["released_utc"] == cal.released_utc and row["active"]
    assert row["promotion_reason"].startswith("released by Ana Lima") and "awaiting release" not in row["promotion_reason"]
    code, out, _ = _run(["calibrations", "--config", cfg], capsys)
    assert f"Ana Lima {cal.released_utc[:16]}" in out
    code, _, err = _run(["release", cid, "--by", "Ana Lima", "--config", cfg], capsys)
    assert code == 2 and "already released" in err
    # its certificate now says who released it, and when it is due again
    assert _run(["report", cid, "--config", cfg, "--out", tmp_path / "r", "--no-compare"], capsys)[0] == 0
    text = _page_text(tmp_path / "r" / "index.html")
    due = (datetime.fromisoformat(cal.released_utc) + timedelta(days=365)).date().isoformat()
    assert f"released by Ana Lima on {cal.released_utc} (UTC)" in text
    assert f"next calibration due {due} (365 days after it was put in service)" in text

    # the next night's candidate waits; released, it replaces the first; revoked, the first comes back
    code, out, err = _run(["calibrate", "--config", cfg, "--json"], capsys)
    second = json.loads(out)["calibration_id"]
    assert code == 0 and second != cid
    with open_store(db) as store:
        assert store.calibrations.active().id == cid
    assert _run(["release", second, "--by", "Bo Chen", "--config", cfg], capsys)[0] == 0
    code, _, err = _run(["release", "--revoke", "--by", "Bo Chen", "--config", cfg], capsys)
    assert code == 2 and "--reason" in err
    code, out, err = _run(["release", "--revoke", "--by", "Bo Chen", "--reason", "probe was loose", "--config", cfg],
                          capsys)
    assert code == 0, err
    assert f"calibration {second} revoked by Bo Chen" in out and f"active now: calibration {cid}" in out
    with open_store(db) as store:
        assert store.calibrations.active().id == cid
        revoke = store.audit.rows(action="revoke")[-1]
        assert (revoke.actor, revoke.calibration_from, revoke.calibration_to, revoke.reason) == (
            "Bo Chen", second, cid, "probe was loose")
        assert [(r.calibration_from, r.calibration_to) for r in store.audit.rows(action="activate")] == [
            (None, cid), (cid, second), (second, cid)]
    code, out, _ = _run(["calibrations", "--config", cfg, "--json"], capsys)
    rows = {r["id"]: r for r in json.loads(out)["calibrations"]}
    assert rows[second]["revoked_by"] == "Bo Chen" and not rows[second]["active"] and rows[cid]["active"]

    # a calibration whose latest verification failed is not released
    with open_store(db) as store:
        store.verifications.add({"n_points": 26, "length": {"e_max_mm": 9.5}, "articulation": {"l_max_mm": 8.0},
                                "passed": False}, second)
    code, _, err = _run(["release", second, "--by", "Ana Lima", "--config", cfg], capsys)
    assert code == 3 and "failed its latest verification" in err and "E max 9.500 mm" in err


@pytest.mark.timeout(300)
def test_auto_keeps_promoting_by_the_rules_and_the_audit_names_the_nightly_job(station, capsys):
    db, cfg, _ = station
    cfg.write_text(cfg.read_text().replace('promote = "release"', 'promote = "auto"'))
    code, out, err = _run(["calibrate", "--config", cfg, "--json"], capsys)
    assert code == 0, err
    r = json.loads(out)
    assert r["promoted"] and "awaiting_release" not in r
    with open_store(db) as store:
        (row,) = store.audit.rows()
        assert (row.action, row.actor, row.calibration_from, row.calibration_to) == (
            "activate", "nightly", None, r["calibration_id"])
        assert store.calibrations.get(r["calibration_id"]).released_by is None


def test_a_release_names_a_person(station, capsys):
    _, cfg, _ = station
    with pytest.raises(SystemExit) as info:
        main(["release", "1", "--by", " ", "--config", str(cfg)])
    assert info.value.code == 2 and "not a person's name" in capsys.readouterr().err
