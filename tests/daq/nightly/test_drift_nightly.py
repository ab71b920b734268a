"""A drift named by the nightly job: the refit of the poses since, the margin off, or a person asked."""

import datetime as dt
import json
import shutil

import numpy as np
import pytest
from support import simulated_records

from calibrate.params import ZERO
from calibrate.simulate import perturbed_arm
from calibrate.station import StationConfig
from daq.cli import main
from daq.nightly.promotion import DecisionCode
from daq.nightly.run import calibrate_and_promote
from daq.store.storage import open_store

STATION = StationConfig()
DAY0 = dt.date(2026, 12, 17)


def _records(true, n, seed, night):
    """``n`` simulated poses captured on ``night``."""
    return [r.model_copy(update={"host_utc": f"{night.isoformat()}T14:00:00Z"})
            for r in simulated_records(true, n, seed, STATION)]


@pytest.fixture(scope="module")
def station_db(tmp_path_factory):
    """Day 0: 36 poses and the calibration in service; night 1: 24 poses with joint 2's zero moved 0.5°."""
    true = perturbed_arm(STATION, np.random.default_rng(8))
    path = tmp_path_factory.mktemp("drift") / "station.sqlite"
    with open_store(path) as store:
        store.poses.import_records(_records(true, 36, 1, DAY0))
        first = calibrate_and_promote(store, STATION)
        assert first.promoted and first.drift is not None and not first.drift.named
        moved = true.copy()
        moved[ZERO.start + 1] += 0.5
        store.poses.import_records(_records(moved, 24, 2, DAY0 + dt.timedelta(days=1)))
    return path


@pytest.mark.timeout(60)
def test_a_named_drift_refits_the_poses_since_and_replaces_the_stale_calibration(station_db, tmp_path):
    path = tmp_path / "auto.sqlite"
    shutil.copy(station_db, path)
    with open_store(path) as store:
        res = calibrate_and_promote(store, STATION)
    (d,) = res.drift.drifts
    assert d.joint == 2 and d.since == DAY0 + dt.timedelta(days=1) and d.rate_deg_per_day == pytest.approx(0.5, abs=0.1)
    assert res.reason.startswith("drift: joint 2 zero moving about +0.") and "since 2026-12-18" in res.reason
    assert res.record.fit.n_poses == 24  # the night since the drift began, not the stale day 0
    assert res.decision.code is DecisionCode.PROMOTED and res.exit_code == 0
    assert "drift: joint 2" in res.log_line()


@pytest.mark.timeout(60)
def test_with_release_a_named_drift_asks_a_person(station_db, tmp_path, capsys):
    path = tmp_path / "release.sqlite"
    shutil.copy(station_db, path)
    with open_store(path) as store:
        active = store.calibrations.active().id
    code = main(["calibrate", "--db", str(path), "--promote", "release", "--json"])
    out, err = capsys.readouterr()
    doc = json.loads(out)
    with open_store(path) as store:
        assert store.calibrations.active().id == active  # nothing in service changed
    assert code == 0 and doc["promotion_code"] == "awaiting_release"
    assert doc["promotion_reason"].startswith("awaiting release by a person; the promotion rules recommend it: "
                                              "drift: joint 2 zero moving about +0.")
    (d,) = doc["drift"]["drifts"]
    assert d["joint"] == 2 and d["since"] == "2026-12-18" and doc["drift"]["calibration_id"] == active
    assert [n["night"] for n in doc["drift"]["nights"]] == ["2026-12-18"]
    assert "drift: joint 2" in err and "armcal release" in err
