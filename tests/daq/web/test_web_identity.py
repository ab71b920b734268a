"""Each person's own token: granted, kept hashed, revoked; every web action records its login.

The tokens file and ``armcal web grant|revoke|grants`` run in this process;
the console's app is driven as ASGI messages (no socket, no daemon) on a
small database.
"""

from __future__ import annotations

import json
import stat

import pytest
from support import armcal_here
from test_web_bounds import request

from calibrate.errors import ConfigError, InputError
from daq.settings import Settings
from daq.store.storage import PoseRecord, open_store
from daq.store.tables import ImportSource
from daq.web.app import make_app
from daq.web.grants import GrantBook, Identity, grant, read_grants, revoke, token_hash
from daq.web.security import cookie_header

START = "s" * 43


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    """A database with two poses, its tokens file with ana (may release) and lee, the app in front."""
    tmp = tmp_path_factory.mktemp("identity")
    db = tmp / "armcal.sqlite"
    with open_store(db) as store:
        store.poses.import_records([PoseRecord(hole=h, height_mm=0.0, elbow="up", x_m=0.1, y_m=0.2, z_m=0.0,
                                       count1=1, count2=2, count3=3) for h in ("C7", "D8")],
            ImportSource(operator="kim"))
        pids = [p.id for p in store.poses.rows()]
    tokens = tmp / "web-tokens.json"
    ana, _ = grant(tokens, "ana", True, "2026-12-24T10:00:00Z")
    lee, _ = grant(tokens, "lee", False, "2026-12-24T10:01:00Z")
    book = GrantBook(tokens, Identity("console-user"), START)
    app = make_app(Settings(db=db, socket=tmp / "none.sock"), book)
    return {"app": app, "db": db, "tokens": tokens, "ana": ana, "lee": lee, "pids": pids, "book": book}


def as_(lab, who: str) -> dict:
    return {"x-armcal-token": lab.get(who, who)}


def test_the_file_keeps_only_hashes_and_only_its_owner_may_read_it(lab):
    raw = lab["tokens"].read_text()
    assert lab["ana"] not in raw and lab["lee"] not in raw and token_hash(lab["ana"]) in raw
    assert stat.S_IMODE(lab["tokens"].stat().st_mode) == 0o600
    assert [(g.login, g.may_release) for g in read_grants(lab["tokens"])] == [("ana", True), ("lee", False)]


def test_a_tokens_file_others_may_read_is_refused(tmp_path):
    path = tmp_path / "web-tokens.json"
    grant(path, "ana", False, "2026-12-24T10:00:00Z")
    path.chmod(0o640)
    with pytest.raises(ConfigError, match="chmod 600"):
        read_grants(path)


@pytest.mark.parametrize("login", ["Ana", "ana lima", "", "a" * 33, "ana;rm", "-x", "ａna"])
def test_a_login_is_a_login(tmp_path, login):
    with pytest.raises(InputError, match="is not a login"):
        grant(tmp_path / "t.json", login, False, "2026-12-24T10:00:00Z")
    assert not (tmp_path / "t.json").exists()


def test_each_token_is_its_own_login_and_the_start_token_the_consoles(lab):
    for who, login, may in (("ana", "ana", True), ("lee", "lee", False), (START, "console-user", False)):
        status, _, body = request(lab["app"], path="/api/me", headers=as_(lab, who))
        assert status == 200 and json.loads(body) == {"login": login, "may_release": may, "pending": []}
    assert request(lab["app"], path="/api/me", headers={"x-armcal-token": "x" * 43})[0] == 401


def test_the_page_carries_the_readers_own_token(lab):
    status, _, page = request(lab["app"], path="/", headers={"cookie": cookie_header(lab["lee"]).decode()
                                                             .split(";")[0], "x-armcal-token": ""})
    assert status == 200 and f'content="{lab["lee"]}"'.encode() in page and START.encode() not in page


def test_an_exclusion_records_the_login_never_a_name_the_browser_sends(lab):
    pid = lab["pids"][0]
    status, _, body = request(lab["app"], "POST", f"/api/poses/{pid}/exclude", headers=as_(lab, "lee"),
                              chunks=[b'{"reason": "tip slipped", "actor": "ana"}'])
    assert status == 400 and b"actor" in body  # no actor field: the login is the actor
    status, _, _ = request(lab["app"], "POST", f"/api/poses/{pid}/exclude", headers=as_(lab, "lee"),
                           chunks=[b'{"reason": "tip slipped"}'])
    assert status == 200
    status, _, _ = request(lab["app"], "POST", f"/api/poses/{pid}/include", headers=as_(lab, START),
                           chunks=[b'{"reason": "it had not"}'])
    assert status == 200
    with open_store(lab["db"]) as store:
        trail = [(a.action, a.actor, a.reason) for a in store.audit.rows(pose_id=pid)]
    assert trail == [("exclude", "lee", "tip slipped"), ("include", "console-user", "it had not")]


def test_release_from_the_page_only_for_a_login_allowed_to(lab):
    status, _, body = request(lab["app"], "POST", "/api/calibrations/1/release", headers=as_(lab, "lee"),
                              chunks=[b"{}"])
    assert status == 403 and "lee may not release" in json.loads(body)["error"]["message"]
    status, _, body = request(lab["app"], "POST", "/api/calibrations/1/release", headers=as_(lab, START),
                              chunks=[b"{}"])
    assert status == 403
    status, _, body = request(lab["app"], "POST", "/api/calibrations/99/release", headers=as_(lab, "ana"),
                              chunks=[b"{}"])
    assert status == 404 and "no calibration" in json.loads(body)["error"]["message"]


def test_a_revoked_token_opens_nothing_on_the_next_request(lab, tmp_path):
    tokens = tmp_path / "web-tokens.json"
    kim, _ = grant(tokens, "kim", False, "2026-12-24T10:00:00Z")
    book = GrantBook(tokens, Identity("console-user"), START)
    assert book.lookup(kim) == Identity("kim", False)
    revoke(tokens, "kim", "2026-12-24T11:00:00Z")
    assert book.lookup(kim) is None  # the file changed: read again
    again, _ = grant(tokens, "kim", True, "2026-12-24T12:00:00Z")
    assert book.lookup(again) == Identity("kim", True) and book.lookup(kim) is None
    assert [g.revoked_utc for g in read_grants(tokens)] == ["2026-12-24T11:00:00Z", None]


def test_grant_revoke_and_list_on_the_command_line(tmp_path):
    db = tmp_path / "armcal.sqlite"
    env = {"ARMCAL_SYSTEM_CONFIG": "/nonexistent-armcal-test/armcal.toml"}
    got = armcal_here("web", "grant", "ana", "--release", "--db", db, env=env)
    token = got.stdout.strip()
    assert got.returncode == 0 and len(token) == 43 and "shown only now" in got.stderr
    path = tmp_path / "web-tokens.json"
    assert stat.S_IMODE(path.stat().st_mode) == 0o600 and token not in path.read_text()
    listed = json.loads(armcal_here("web", "grants", "--json", "--db", db, env=env).stdout)
    assert [(g["login"], g["may_release"], g["revoked_utc"]) for g in listed["grants"]] == [("ana", True, None)]
    got = armcal_here("web", "revoke", "ana", "--db", db, env=env)
    assert got.returncode == 0 and "revoked" in got.stdout
    got = armcal_here("web", "revoke", "ana", "--db", db, env=env)
    assert got.returncode == 2 and got.stderr.count("\n") == 1 and "no token granted to ana" in got.stderr
    got = armcal_here("web", "grant", "Ana Lima", "--db", db, env=env)
    assert got.returncode == 2 and "is not a login" in got.stderr and "Traceback" not in got.stderr
    assert armcal_here("web", "grant", "--help").returncode == 0
