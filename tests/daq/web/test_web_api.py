"""``armcal web``'s API and its token, over HTTP against a real daemon on a simulated board."""

from __future__ import annotations

import json
import threading
import urllib.error
import urllib.request
from http.client import HTTPResponse

import numpy as np
import pytest
from web_support import first_line, start_web, stop

from calibrate.readiness import MIN_POSES_TO_CALIBRATE, calibration_readiness
from daq.store.storage import open_store


class NoRedirect(urllib.request.HTTPRedirectHandler):
    def redirect_request(self, *args, **kw):
        return None


OPENER = urllib.request.build_opener(NoRedirect)


def call(url: str, method: str = "GET", body: object = None, headers: dict | None = None,
         timeout_s: float = 30.0) -> tuple[int, dict, bytes]:
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, method=method, headers=headers or {})
    if data is not None:
        req.add_header("content-type", "application/json")
    try:
        resp: HTTPResponse = OPENER.open(req, timeout=timeout_s)
    except urllib.error.HTTPError as err:
        return err.code, dict(err.headers), err.read()
    with resp:
        return resp.status, dict(resp.headers), resp.read()


def cookie(station) -> dict:
    return {"cookie": f"armcal_token={station.token}"}


def both(station) -> dict:
    return {**cookie(station), "x-armcal-token": station.token}


@pytest.mark.timeout(120)
@pytest.mark.parametrize("path", ["/", "/lab", "/api/station", "/api/events", "/api/poses", "/api/plan",
                                  "/static/app.js", "/certificate/1", "/nothing-here"])
def test_without_the_token_every_request_gets_401_and_nothing_else(station, path):
    for headers in ({}, {"cookie": "armcal_token=wrong"}, {"x-armcal-token": station.token[:-1] + "x"},
                    {"cookie": "armcal_token"}):
        status, _, body = call(station.base + path, headers=headers)
        assert (status, body) == (401, b""), (path, headers)
    status, _, body = call(station.base + path + "?token=" + station.token[::-1])
    assert (status, body) == (401, b"")


@pytest.mark.timeout(120)
def test_the_printed_url_puts_the_token_in_a_strict_httponly_cookie(station):
    status, headers, body = call(station.url)
    assert status == 303 and body == b""
    assert headers["location"] == "/"  # the token leaves the address bar
    set_cookie = headers["set-cookie"]
    assert set_cookie.startswith(f"armcal_token={station.token};")
    assert "HttpOnly" in set_cookie and "SameSite=Strict" in set_cookie
    status, headers, page = call(station.base + "/", headers=cookie(station))
    assert status == 200 and b'data-testid="plate"' in page
    assert "script-src 'self'" in headers["content-security-policy"]
    assert headers["x-frame-options"] == "DENY"


@pytest.mark.timeout(120)
def test_a_change_needs_the_token_in_a_header_not_only_the_cookie(station):
    """A page of another site can make the browser post a form with the cookie, never with the header."""
    with open_store(station.settings.db) as store:
        before = store.poses.count(purpose=None)
    tag = {"hole": "C7", "height_mm": 40.0}
    for headers in (cookie(station), {**cookie(station), "x-armcal-token": "wrong"}):
        status, _, body = call(station.base + "/api/capture", "POST", tag, headers)
        assert (status, body) == (401, b"")
    status, _, body = call(station.base + "/api/cancel", "POST", {}, cookie(station))
    assert (status, body) == (401, b"")
    with open_store(station.settings.db) as store:
        assert store.poses.count(purpose=None) == before


@pytest.mark.timeout(120)
def test_the_station_lists_every_hole_of_the_plate(station):
    status, _, body = call(station.base + "/api/station", headers=cookie(station))
    st = json.loads(body)
    plate = station.settings.station.plate
    assert status == 200 and len(st["holes"]) == len(plate.columns) * plate.rows == 150
    assert st["heights_mm"] == [0.0, 40.0, 80.0] and {h["hole"] for h in st["holes"]} >= {"A1", "C7", "J15"}


@pytest.mark.timeout(120)
@pytest.mark.parametrize("body, words", [
    ({"hole": "C7"}, "height_mm"),
    ({"hole": "C7", "height_mm": "40"}, "height_mm"),
    ({"hole": "C7", "height_mm": 40.0, "settle_timeout_s": 1}, "settle_timeout_s"),
    ({"hole": "C7", "height_mm": 40.0, "purpose": "fit"}, "purpose"),
])
def test_a_bad_capture_body_is_one_message_and_stores_nothing(station, body, words):
    with open_store(station.settings.db) as store:
        before = store.poses.count(purpose=None)
    status, _, raw = call(station.base + "/api/capture", "POST", body, both(station))
    err = json.loads(raw)["error"]
    assert status == 400 and words in err["message"] and "\n" not in err["message"]
    with open_store(station.settings.db) as store:
        assert store.poses.count(purpose=None) == before


@pytest.mark.timeout(120)
def test_a_refused_capture_comes_back_in_the_daemons_words(station):
    status, _, raw = call(station.base + "/api/capture", "POST", {"hole": "Z99", "height_mm": 40.0}, both(station))
    err = json.loads(raw)["error"]
    assert status == 409 and err["refused"] and "not on the plate" in err["message"]


@pytest.mark.timeout(120)
def test_the_plan_and_the_readiness_rule(station):
    status, _, raw = call(station.base + "/api/plan?n=3", headers=cookie(station))
    plan = json.loads(raw)
    assert status == 200 and len(plan["plan"]) == 3 and plan["current_max_u_mm"] > 0
    with open_store(station.settings.db) as store:
        rule = calibration_readiness(store.poses.count(), store.poses.location_count())  # the one rule
    assert plan["readiness"]["reason"] == rule.reason and plan["readiness"]["ok"] == rule.ok
    assert plan["readiness"]["needed"] == MIN_POSES_TO_CALIBRATE
    for bad in ("0", "31", "%D9%A3", "x", "1_0"):
        status, _, _ = call(station.base + f"/api/plan?n={bad}", headers=cookie(station))
        assert status == 400


@pytest.mark.timeout(120)
def test_another_address_only_when_asked_and_then_it_says_so(station):
    proc = start_web(station.settings, "--port", "0", "--listen", "0.0.0.0")
    try:
        url = first_line(proc, 60.0)
        said = first_line(proc, 30.0, stream="stderr")
    finally:
        stop(proc)
    assert url.startswith("http://") and "/?token=" in url and "127.0.0.1" not in url
    assert "listening on 0.0.0.0, not only on this machine" in said


@pytest.mark.timeout(60)
def test_a_taken_port_is_one_line_and_a_nonzero_exit(station):
    port = station.base.rsplit(":", 1)[1]
    proc = start_web(station.settings, "--port", port)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode != 0 and out == b""
    lines = err.decode().strip().splitlines()
    assert len(lines) == 1 and "cannot listen" in lines[0] and "Traceback" not in lines[0]


@pytest.mark.timeout(120)
def test_cancel_acts_only_on_ones_own_capture(station):
    """A bare cancel, or one naming another login's capture, cancels nothing of it."""
    from daq.web.grants import grant

    ben, _ = grant(station.settings.db.parent / "web-tokens.json", "ben", False, "2026-12-24T10:00:00Z")
    as_ben = {"x-armcal-token": ben}
    base = np.array(station.board.angles_deg)
    step = 360.0 / 1024  # a hand still on the arm: the settle window never holds
    station.board.set_motion(lambda t: (base[0], base[1], base[2] + 2 * step * ((t * 10) % 2 < 1)))
    answer: dict = {}
    capture = threading.Thread(target=lambda: answer.update(r=call(
        station.base + "/api/capture", "POST", {"hole": "C7", "height_mm": 40.0, "capture_id": "mine"},
        both(station), timeout_s=90)))
    capture.start()
    try:
        for _ in range(2000):
            if json.loads(call(station.base + "/api/me", headers=cookie(station))[2])["pending"] == ["mine"]:
                break
            threading.Event().wait(0.01)
        for body in ({}, {"capture_id": "mine"}):
            status, _, raw = call(station.base + "/api/cancel", "POST", body, as_ben)
            assert (status, json.loads(raw)) == (200, {"cancelled": []})
        assert json.loads(call(station.base + "/api/me", headers=cookie(station))[2])["pending"] == ["mine"]
        status, _, raw = call(station.base + "/api/cancel", "POST", {}, both(station))
        assert json.loads(raw) == {"cancelled": ["mine"]}
    finally:
        capture.join(timeout=90)
        station.board.set_motion(None)
    status, _, raw = answer["r"]
    assert status == 409 and json.loads(raw)["error"]["reason"] == "cancelled"
