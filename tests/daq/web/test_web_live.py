"""The live feed's freshness on a fake clock: each reading's age, the daemon's limit, a page that opens late."""

from __future__ import annotations

import json

import pytest
from support import FakeClock

from daq.service.replies import BoardStatus, Reading
from daq.settings import Settings
from daq.web.live import LiveFeed, board_state


def reading(age_s: float = 0.02, fresh_limit_s: float | None = None) -> Reading:
    return Reading(seq=1, t_us=0, flags=0, words=(0, 0, 0), counts=(512, 300, 700), valid=(True, True, True),
                   reasons=(None, None, None), warnings=(False, False, False), host_utc=None,
                   host_monotonic_s=0.0, age_s=age_s, model="nominal", angles_deg=(0.0, 10.0, 20.0),
                   tip_m=(0.10, 0.20, 0.04), elbow="up", tip_u_mm=0.4, fresh_limit_s=fresh_limit_s)


def replayed(feed: LiveFeed) -> dict:
    """What a page that opens now is sent as the last reading."""
    for data in feed.open_page()._queue:  # type: ignore[attr-defined]
        event, payload = data.decode().split("\n")[:2]
        if event == "event: reading":
            return json.loads(payload.removeprefix("data: "))
    raise AssertionError("no reading replayed")


@pytest.fixture()
def feed(tmp_path):
    clock = FakeClock(100.0)
    return LiveFeed(Settings(db=tmp_path / "x.sqlite", socket=tmp_path / "x.sock", reading_fresh_s=0.5),
                    clock=clock), clock


def test_a_page_that_opens_late_gets_the_last_reading_with_its_age_then(feed):
    live, clock = feed
    live.publish_reading(reading(age_s=0.02), received_s=clock())
    first = replayed(live)
    assert (first["age_s"], first["stale"], first["fresh_s"]) == (0.02, False, 0.5)
    clock.advance(5.0)  # five seconds into a stall: the replay says so, never "current"
    late = replayed(live)
    assert late["age_s"] == pytest.approx(5.02) and late["stale"] is True
    assert late["tip_mm"] == first["tip_mm"]  # the last position is still told, marked stale


def test_the_daemons_limit_wins_over_the_consoles(feed):
    live, clock = feed
    live.publish_reading(reading(age_s=0.0, fresh_limit_s=2.0), received_s=clock())
    clock.advance(1.5)
    assert live.fresh_s() == 2.0 and replayed(live)["stale"] is False  # the page's old 1.5 s rule is gone
    clock.advance(0.6)
    assert replayed(live)["stale"] is True


def _board(age_s: float | None, connected: bool = True) -> object:
    return type("Status", (), {"board": BoardStatus(port="/dev/x", connected=connected, last_reading_age_s=age_s)})()


@pytest.mark.parametrize("age_s, fresh_s, state", [
    (0.4, 0.5, "ok"), (0.6, 0.5, "gone"), (1.5, 2.0, "ok"), (2.1, 2.0, "gone"), (None, 0.5, "waiting")])
def test_the_board_is_gone_past_the_freshness_limit(age_s, fresh_s, state):
    got = board_state(_board(age_s), None, None, None, fresh_s)  # type: ignore[arg-type]
    assert got["state"] == state


def test_a_disconnected_board_is_gone_whatever_its_last_age():
    assert board_state(_board(0.01, connected=False), None, 0.01, None, 0.5)["state"] == "gone"  # type: ignore[arg-type]
    assert board_state(None, "stall", 0.01, None, 0.5)["state"] == "gone"
