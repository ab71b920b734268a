"""The lab's view over HTTP: poses, calibrations, verifications, the trend, the certificate; no daemon needed."""

from __future__ import annotations

import http.client
import json

import numpy as np
import pytest
from test_web_api import call
from web_support import first_line, start_web, stop

from calibrate.simulate import capture_plan, perturbed_arm, simulate_poses
from calibrate.station import StationConfig
from daq.nightly.run import NightlyOptions, calibrate_and_promote
from daq.service.capture import verification_plan
from daq.settings import Settings
from daq.store.storage import PoseRecord, open_store
from daq.store.tables import ImportSource
from daq.web.grants import grant

STATION = StationConfig()


def _records(true, plan, seed, purpose="calibration"):
    counts, targets = simulate_poses(true, STATION, plan, np.random.default_rng(seed))
    return [PoseRecord(hole=h, height_mm=z, elbow=e, x_m=t[0], y_m=t[1], z_m=t[2], count1=int(c[0]),
                       count2=int(c[1]), count3=int(c[2]), purpose=purpose)
            for (h, z, e), c, t in zip(plan, counts, targets)]


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    """A station database with poses, verification poses and one calibration; the console, no daemon."""
    tmp = tmp_path_factory.mktemp("lab")
    db = tmp / "armcal.sqlite"
    true = perturbed_arm(STATION, np.random.default_rng(4))
    with open_store(db) as store:
        store.poses.import_records(_records(true, capture_plan(STATION, 24, np.random.default_rng(1)), 1),
            ImportSource(operator="kim <i>x</i>"))
        vplan = [(s.hole, s.height_mm, s.elbow) for s in verification_plan(STATION)]
        store.poses.import_records(_records(true, vplan, 2, purpose="verification"),
            ImportSource(operator="kim"))
        cid = calibrate_and_promote(store, STATION).calibration_id
        store.poses.exclude(store.poses.rows()[0].id, "tip slipped")
    settings = Settings(db=db, socket=tmp / "no-daemon.sock")
    proc = start_web(settings, "--port", "0")
    try:
        url = first_line(proc, 60.0)
        base, token = url.split("/?token=")
        yield base, {"x-armcal-token": token}, cid, len(vplan), db
    finally:
        stop(proc)


def get(lab, path, timeout_s: float = 30.0):
    base, headers, *_ = lab
    status, hdrs, body = call(base + path, headers=headers, timeout_s=timeout_s)
    return status, hdrs, body


@pytest.mark.timeout(180)
def test_poses_filtered_by_purpose_and_exclusion(lab):
    _, _, _, n_verification, _ = lab
    everything = json.loads(get(lab, "/api/poses")[2])
    assert everything["count"] == 24 + n_verification
    ver = json.loads(get(lab, "/api/poses?purpose=verification")[2])
    assert ver["count"] == n_verification and {p["purpose"] for p in ver["poses"]} == {"verification"}
    only = json.loads(get(lab, "/api/poses?excluded=only")[2])["poses"]
    assert [p["excluded_reason"] for p in only] == ["tip slipped"]
    assert json.loads(get(lab, "/api/poses?excluded=no&purpose=calibration")[2])["count"] == 23
    first = everything["poses"][0]
    assert first["operator"] == "kim <i>x</i>" and first["source"] == "import"  # data, as stored
    sessions = json.loads(get(lab, "/api/sessions")[2])["sessions"]
    one = json.loads(get(lab, f"/api/poses?session={sessions[1]['id']}")[2])
    assert one["count"] == n_verification
    for bad in ("purpose=fit", "excluded=maybe", "session=%D9%A3"):
        assert get(lab, f"/api/poses?{bad}")[0] == 400


@pytest.mark.timeout(180)
def test_the_lists_come_a_page_at_a_time_by_a_cursor(lab):
    everything = [p["id"] for p in json.loads(get(lab, "/api/poses")[2])["poses"]]
    seen, cursor = [], ""
    while True:
        page = json.loads(get(lab, f"/api/poses?order=newest&limit=7{cursor}")[2])
        assert page["count"] == len(page["poses"]) <= 7 and page["total"] == len(everything)
        seen += [p["id"] for p in page["poses"]]
        if page["next_cursor"] is None:
            break
        cursor = f"&cursor={page['next_cursor']}"
    assert seen == everything[::-1]
    sessions = json.loads(get(lab, "/api/sessions?order=newest&limit=1")[2])
    assert len(sessions["sessions"]) == 1 and sessions["next_cursor"] == sessions["sessions"][0]["id"]
    for bad in ("limit=0", "limit=1001", "cursor=-1", f"cursor={2**63}", "order=random"):
        status, _, body = get(lab, f"/api/poses?{bad}")
        assert status == 400 and json.loads(body)["error"]["type"] == "InputError", bad
    status, _, body = get(lab, "/api/poses?session=99999999999999999999")  # an id no row can have names none
    assert status == 404 and json.loads(body)["error"]["type"] == "NotFound"
    assert get(lab, "/api/calibrations?limit=5000")[0] == 400 and get(lab, "/api/trend?limit=0")[0] == 400


@pytest.mark.timeout(180)
def test_the_plate_map_reads_one_row_a_slot(lab):
    _, _, _, n_verification, _ = lab
    slots = json.loads(get(lab, "/api/slots")[2])["slots"]
    assert sum(s["calibration"] for s in slots) == 23 and sum(s["excluded"] for s in slots) == 1
    assert sum(s["verification"] for s in slots) == n_verification
    assert len({(s["hole"], s["height_mm"], s["elbow"]) for s in slots}) == len(slots)


@pytest.mark.timeout(180)
def test_calibrations_with_their_verification_and_the_trend(lab):
    _, _, cid, _, _ = lab
    cals = json.loads(get(lab, "/api/calibrations")[2])
    (row,) = cals["calibrations"]
    assert row["id"] == cid and row["active"] and row["holdout_sum_rms_m"] > 0
    v = row["last_verification"]
    assert v is not None and v["e_max_mm"] > 0 and v["l_max_mm"] > 0 and isinstance(v["passed"], bool)
    trend = json.loads(get(lab, "/api/trend")[2])
    assert [c["id"] for c in trend["calibrations"]] == [cid]
    assert trend["calibrations"][0]["holdout_sum_rms_mm"] == pytest.approx(row["holdout_sum_rms_m"] * 1000)
    assert any(t["calibration_id"] == cid and t["e_max_mm"] == v["e_max_mm"] for t in trend["verifications"])


@pytest.mark.timeout(300)
def test_the_certificate_of_a_calibration_is_one_printable_page(lab):
    _, _, cid, _, _ = lab
    status, headers, body = get(lab, f"/certificate/{cid}", timeout_s=240.0)  # made when first asked
    page = body.decode()
    assert status == 200 and headers["content-type"].startswith("text/html")
    assert "default-src 'none'" in headers["content-security-policy"]  # no script runs on it
    assert "<script" not in page and "@media print" in page and "data:image/png;base64," in page
    assert "Verification" in page or "verification" in page
    status, _, body = get(lab, "/certificate/999")
    assert status == 404 and "no calibration" in json.loads(body)["error"]["message"]
    assert get(lab, "/certificate/x")[0] == 400


def _content(db) -> tuple[str, int]:
    """(SHA-256 of the database's SQL dump, certificates issued), read through a read-only connection."""
    import hashlib
    import sqlite3

    conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        dump = "\n".join(conn.iterdump())
        (issued,) = conn.execute("SELECT count(*) FROM certificates").fetchone()
    finally:
        conn.close()
    return hashlib.sha256(dump.encode("utf-8")).hexdigest(), issued


@pytest.mark.timeout(300)
def test_viewing_a_certificate_writes_nothing_and_shows_the_number_once_issued(lab, tmp_path):
    from daq.nightly.compare import OtherMethods
    from daq.nightly.publish import build_report

    _, _, cid, _, db = lab
    before = _content(db)
    status, _, body = get(lab, f"/certificate/{cid}", timeout_s=240.0)
    assert status == 200 and "no certificate issued yet" in body.decode()
    assert _content(db) == before  # a GET leaves the database as it was: no number issued on view
    assert before[1] == 0
    # once a person released it, the report's writing issues the number; the page shows it from then on
    with open_store(db) as store:
        store.calibrations.release(cid, by="Ana Lima", reason="the pose excluded after the fit slipped; the fit holds")
        number = build_report(store, store.calibrations.get(cid), Settings(db=db), tmp_path / "rep",
                              OtherMethods(fit_missing=False)).certificate_number
    status, _, body = get(lab, f"/certificate/{cid}", timeout_s=240.0)
    page = body.decode()
    assert status == 200 and f"Calibration certificate No. {number:06d}" in page
    assert "no certificate issued yet" not in page and _content(db)[1] == 1


@pytest.mark.timeout(120)
def test_without_the_daemon_the_console_says_so(lab):
    status, _, body = get(lab, "/api/status")
    err = json.loads(body)["error"]
    assert status == 503 and err["type"] == "DaemonNotRunning" and "no-daemon.sock" in err["message"]
    base, headers, *_ = lab
    host, port = base.removeprefix("http://").rsplit(":", 1)
    conn = http.client.HTTPConnection(host, int(port), timeout=30)
    try:
        conn.request("GET", "/api/events", headers=headers)
        resp = conn.getresponse()
        assert resp.status == 200 and resp.getheader("content-type").startswith("text/event-stream")
        event = None
        while True:
            line = resp.fp.readline().decode().rstrip("\n")
            if line.startswith("event: "):
                event = line[7:]
            elif line.startswith("data: ") and event == "board":
                board = json.loads(line[6:])
                break
        assert board["state"] == "no-daemon" and "daemon not reachable" in board["text"]
    finally:
        conn.close()


@pytest.mark.timeout(120)
def test_exclude_and_include_with_a_reason_and_an_audit_row_naming_the_login(lab):
    base, headers, _, _, db = lab
    poses = json.loads(get(lab, "/api/poses?excluded=no&purpose=calibration")[2])["poses"]
    pid = poses[-1]["id"]
    login = json.loads(get(lab, "/api/me")[2])["login"]
    url = f"{base}/api/poses/{pid}/exclude"
    # a change needs the header and a reason; who makes it is the token's login, never a field
    assert call(url, "POST", {"reason": "probe slipped"})[0] == 401
    for bad in ({}, {"reason": "  "}, {"reason": "x", "actor": "ana"}, {"reason": "x", "when": "now"}):
        status, _, body = call(url, "POST", bad, headers)
        assert status == 400 and "\n" not in json.loads(body)["error"]["message"]
    assert call(f"{base}/api/poses/99999/exclude", "POST", {"reason": "x"}, headers)[0] == 404
    assert call(f"{base}/api/poses/{pid}/delete", "POST", {"reason": "x"}, headers)[0] == 404
    status, _, body = call(url, "POST", {"reason": "probe slipped"}, headers)
    assert status == 200 and json.loads(body)["excluded"] is True
    status, _, body = call(f"{base}/api/poses/{pid}/include", "POST", {"reason": "it was fine"}, headers)
    assert status == 200 and json.loads(body)["excluded"] is False
    with open_store(db) as store:
        trail = [(a.action, a.actor, a.reason) for a in store.audit.rows(pose_id=pid)]
        assert not store.poses.get(pid).excluded
    assert trail == [("exclude", login, "probe slipped"), ("include", login, "it was fine")]


@pytest.mark.timeout(120)
def test_the_interim_check_from_the_page_and_its_chart(lab):
    base, headers, cid, _, _ = lab
    status, _, body = get(lab, "/api/checks")
    checks = json.loads(body)
    assert status == 200 and checks["calibration_id"] == cid and checks["checks"] == [] and checks["banner"] == ""
    assert len(checks["locations"]) == 5 and checks["locations"][0] == {"hole": "A1", "height_mm": 0.0}
    status, _, _ = call(base + "/api/check", method="POST", body={})  # a change needs the token in a header
    assert status == 401
    status, _, body = call(base + "/api/check", method="POST", body={"session_id": 0}, headers=headers)
    assert status == 400 and "check:" in json.loads(body)["error"]["message"]
    status, _, body = call(base + "/api/check", method="POST", body={}, headers=headers)
    result = json.loads(body)
    assert status == 200 and result["session_id"] == 2 and result["n_points"] >= 5  # the verification session
    assert result["by"] == json.loads(get(lab, "/api/me")[2])["login"]  # the token's login ran it
    assert not result["verdict"]["limits"] and "no control limits yet (0 of 5" in result["verdict"]["words"]
    status, _, body = get(lab, "/api/checks")
    assert [c["verdict"]["value_mm"] for c in json.loads(body)["checks"]] == [result["value_mm"]]
    status, _, page = get(lab, "/lab")
    assert b'id="check-banner"' in page and b'id="checks-chart"' in page and b"/static/checks.js" in page
    # the bar check names a configured bar: none is configured here
    assert checks["bar_checks"] == [] and b'id="run-bar-check"' in page and b'id="bar-checks-chart"' in page
    status, _, body = call(base + "/api/check", method="POST", body={"artefact": "bar-9"}, headers=headers)
    assert status == 400 and "no artefact 'bar-9': none is configured" in json.loads(body)["error"]["message"]
    # a bar's seating goes to the daemon (not running here); a bad body is refused before
    assert checks["artefacts"] == [] and b'id="seat-row"' in page
    status, _, body = call(base + "/api/seat", method="POST", body={"artefact": "bar", "position": "P1", "end": "C"},
                           headers=headers)
    assert status == 400 and "seat: field 'end' refused" in json.loads(body)["error"]["message"]
    status, _, body = call(base + "/api/seat", method="POST", body={"artefact": "bar", "position": "P1", "end": "A"},
                           headers=headers)
    assert status == 503 and json.loads(body)["error"]["type"] == "DaemonNotRunning"


@pytest.mark.timeout(120)
def test_a_login_allowed_to_release_releases_from_the_page(lab):
    base, headers, _, _, db = lab
    with open_store(db) as store:  # a calibration of its own, awaiting release (the lab's is released above)
        cid = calibrate_and_promote(store, STATION, options=NightlyOptions(release=True)).calibration_id
        assert not store.calibrations.get(cid).released
    kim, _ = grant(db.parent / "web-tokens.json", "kim", True, "2026-12-24T10:00:00Z")
    assert call(f"{base}/api/calibrations/{cid}/release", "POST", {"reason": "x"}, headers)[0] == 403
    status, _, body = call(f"{base}/api/calibrations/{cid}/release", "POST", {"reason": "verification passed"},
                           {"x-armcal-token": kim})
    assert status == 200 and json.loads(body)["released_by"] == "kim"
    with open_store(db) as store:
        cal = store.calibrations.get(cid)
        assert (cal.released_by, cal.active) == ("kim", True)
    status, _, body = call(f"{base}/api/calibrations/{cid}/release", "POST", {}, {"x-armcal-token": kim})
    assert status == 400 and "already released" in json.loads(body)["error"]["message"]
