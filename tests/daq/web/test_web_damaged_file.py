"""The console refuses a damaged station file whose earlier verdict is remembered beside it.

The app is driven as ASGI messages (no socket, no daemon) on a copy of a
small station file, checked once (its verdict remembered), then one byte
flipped in place with its times put back.
"""

from __future__ import annotations

import json

from support import damaging_flip, flip_in_place, pose_db
from test_web_bounds import TOKEN, request

from daq.settings import Settings
from daq.store import guard
from daq.store.storage import open_store
from daq.web.app import make_app
from daq.web.grants import GrantBook, Identity


def test_api_poses_refuses_a_flipped_file_in_one_json_line(tmp_path, true_arm):
    db = pose_db(tmp_path / "armcal.sqlite", true_arm, n=12)
    open_store(db, create=False).close()
    assert guard.verdict_path(db).exists()
    flip_in_place(db, damaging_flip(db))
    app = make_app(Settings(db=db, socket=tmp_path / "none.sock"), GrantBook(tmp_path / "t.json", Identity("ana"),
                                                                             TOKEN))
    status, headers, body = request(app, path="/api/poses?limit=5")
    assert status == 503 and headers["content-type"] == "application/json" and body.count(b"\n") <= 1
    assert "fails SQLite's integrity check" in json.loads(body)["error"]["message"]
