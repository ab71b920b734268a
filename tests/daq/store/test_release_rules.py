"""Release and certificates: a number only for a released calibration, releases that say what they override."""

from __future__ import annotations

import json

import pytest

from calibrate.errors import InputError
from daq.cli import main
from daq.store import storage
from daq.store.record import CalibrationRecord, Decision, DecisionCode, FitRecord
from daq.store.schema import PoseRecord
from daq.store.storage import open_store
from daq.store.tables import FittedValues

SHA = "ab" * 32
AWAITING = "awaiting release by a person; the promotion rules recommend it: held-out ΣRMS 0.9 mm beats 7.7 mm"


@pytest.fixture
def store(tmp_path):
    with open_store(tmp_path / "station.sqlite") as s:
        yield s


def _pose(i: int) -> PoseRecord:
    return PoseRecord(hole="C7", height_mm=40.0, x_m=-0.3, y_m=0.1 + i * 1e-3, z_m=0.04,
                      count1=100 + i, count2=200, count3=300)


def _calibration(store, pose_ids=(), activate=False) -> int:
    record = CalibrationRecord(fit=FitRecord(holdout_sum_rms_m=0.001, sum_rms_estimated_m=0.0008, method="lm"),
                               decision=Decision(code=DecisionCode.AWAITING_RELEASE, reason=AWAITING))
    return store.calibrations.add(record, FittedValues([0.0] * 15, list(pose_ids), method="lm",
        param_set="full"), activate=activate)


def test_a_certificate_number_exists_only_for_a_released_calibration(store):
    automatic = _calibration(store, activate=True)  # in service by the rules, released by nobody
    assert store.certificates.number_for(automatic, SHA, simulated=False) is None
    assert store.certificates.number_for(None, None, simulated=False) is None  # the nominal arm: nobody released it
    assert store.certificates.last_number() == 0
    store.calibrations.release(automatic, by="Ana Lima")
    issued = store.certificates.number_for(automatic, SHA, simulated=False)
    cal = store.calibrations.get(automatic)
    assert issued is not None and issued.number == 1 and issued.issued_utc >= cal.released_utc
    store.calibrations.revoke(by="Bo Chen", reason="probe was loose")
    assert store.certificates.number_for(automatic, "cd" * 32, simulated=False) is None  # revoked: no new number
    assert store.certificates.number_for(automatic, SHA, simulated=False) == issued  # the one issued stays its own


def test_a_number_is_never_issued_before_the_release_even_with_the_clock_set_back(store, monkeypatch):
    cid = _calibration(store)
    store.calibrations.release(cid, by="Ana Lima")
    released = store.calibrations.get(cid).released_utc
    monkeypatch.setattr(storage, "utc_now", lambda: "2020-01-01T00:00:00.000000Z")  # NTP stepped it back
    issued = store.certificates.number_for(cid, SHA, simulated=False)
    assert issued is not None and issued.issued_utc >= released


def test_a_release_needs_a_stated_reason_when_its_poses_were_excluded_after_the_fit(store):
    ids = store.poses.add_many([_pose(i) for i in range(3)])
    cid = _calibration(store, ids)
    store.poses.exclude(ids[1], "tip slipped out of the hole", actor="kim")
    with pytest.raises(InputError, match=rf"fitted with 1 pose\(s\) excluded after its fit: {ids[1]} \(tip slipped"):
        store.calibrations.release(cid, by="Ana Lima")
    assert not store.calibrations.get(cid).released and store.audit.rows(action="release") == []
    store.calibrations.release(cid, by="Ana Lima", reason="one pose of 300: the fit holds without it")
    (row,) = store.audit.rows(action="release")
    assert row.reason == "one pose of 300: the fit holds without it" and row.detail["excluded_after_fit"] == [ids[1]]


def test_a_revoked_calibration_goes_back_only_by_an_audited_override(store):
    cid = _calibration(store)
    store.calibrations.release(cid, by="Ana Lima")
    store.calibrations.revoke(by="Bo Chen", reason="probe was loose")
    for kwargs in ({}, {"reason": "probe tightened"}, {"override_revocation": True}):
        with pytest.raises(InputError, match=r"was revoked by Bo Chen at .*: a revoked calibration goes back into "
                                             r"service by a new fit; or override its revocation explicitly"):
            store.calibrations.release(cid, by="Ana Lima", **kwargs)
    assert store.calibrations.get(cid).revoked and store.calibrations.active() is None
    store.calibrations.release(cid, by="Ana Lima", reason="probe tightened, verified again", override_revocation=True)
    cal = store.calibrations.get(cid)
    assert cal.released and not cal.revoked and cal.active
    assert (cal.revoked_by, cal.revoked_utc is not None) == ("Bo Chen", True)  # its revocation stays on record
    assert cal.released_utc > cal.revoked_utc
    again = store.audit.rows(action="release")[-1]
    assert again.detail["overrides_revocation"] == {"by": "Bo Chen", "utc": cal.revoked_utc}


def test_the_reason_follows_the_state(store):
    cid = _calibration(store)
    assert store.calibrations.get(cid).reason == AWAITING
    store.calibrations.release(cid, by="Ana Lima")
    cal = store.calibrations.get(cid)
    assert cal.reason == (f"released by Ana Lima at {cal.released_utc}; the promotion rules recommend it: "
                          "held-out ΣRMS 0.9 mm beats 7.7 mm")
    store.calibrations.revoke(by="Bo Chen", reason="probe was loose")
    assert store.calibrations.get(cid).reason.startswith("revoked by Bo Chen at ")


def test_calibrations_json_shows_the_whole_history(tmp_path, capsys):
    db = tmp_path / "station.sqlite"
    with open_store(db) as store:
        cid = _calibration(store)
        store.calibrations.release(cid, by="Ana Lima")
        store.calibrations.revoke(by="Bo Chen", reason="probe was loose")
        store.calibrations.release(cid, by="Ana Lima", reason="probe tightened", override_revocation=True)
    capsys.readouterr()
    assert main(["calibrations", "--db", str(db), "--json"]) == 0
    (row,) = json.loads(capsys.readouterr().out)["calibrations"]
    assert row["state"] == "released" and row["revoked_by"] == "Bo Chen" and row["released_by"] == "Ana Lima"
    assert "awaiting release" not in row["promotion_reason"]
    assert [(h["action"], h["by"]) for h in row["history"]] == [
        ("release", "Ana Lima"), ("activate", "Ana Lima"), ("revoke", "Bo Chen"), ("activate", "Bo Chen"),
        ("release", "Ana Lima"), ("activate", "Ana Lima")]
    assert row["history"][4]["overrides_revocation"]["by"] == "Bo Chen"
