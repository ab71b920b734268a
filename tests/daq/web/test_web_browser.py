"""The console in a real browser (Debian's chromium through Playwright) on the simulated board.

One board, daemon, console, browser and page for the whole file (the tests
follow one operator through a session, in order).  Waits are on the page's
own state (selectors, attributes), never on sleeps.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest

from daq.store.storage import open_store
from daq.store.tables import FittedValues
from firmware_sim.faults import Fault

WAIT_MS = 20_000


@pytest.fixture(scope="module")
def page(station, browser):
    """A page of the console, opened through the printed URL; fails on any console error."""
    context = browser.new_context(viewport={"width": 1280, "height": 800})
    pg = context.new_page()
    errors: list[str] = []
    pg.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    pg.on("pageerror", lambda e: errors.append(str(e)))
    pg.goto(station.url)
    pg.wait_for_selector('[data-testid="tip"][visibility="visible"]', timeout=WAIT_MS)
    pg.errors = errors
    pg.refusals = 0  # captures a test expects refused: the browser logs each 409 answer as an error
    yield pg
    context.close()
    refused = [e for e in errors if "status of 409" in e]
    assert len(refused) == pg.refusals and [e for e in errors if e not in refused] == [], errors


def poses(station) -> list:
    with open_store(station.settings.db) as store:
        return store.poses.rows(include_excluded=True, purpose=None)


def rest(station, hole: str, height_mm: float, elbow: str = "up") -> None:
    station.board.set_motion(None)
    station.board.set_pose(hole=hole, height_mm=height_mm, elbow=elbow)


def tip_xy(page) -> tuple[float, float]:
    tip = page.locator('[data-testid="tip"]')
    return float(tip.get_attribute("data-x-mm")), float(tip.get_attribute("data-y-mm"))


@pytest.mark.timeout(180)
def test_the_page_loads_with_every_hole_and_the_tip_follows_the_arm(station, page):
    assert page.locator('[data-testid="plate"] [data-hole]').count() == 150
    assert page.locator('[data-hole="C7"]').count() == 1
    page.wait_for_selector('[data-testid="board"][data-state="ok"]', timeout=WAIT_MS)
    rest(station, "C7", 40)
    page.wait_for_selector('[data-testid="tag"][data-tag="C7 40 up"]', timeout=WAIT_MS)
    x0, y0 = tip_xy(page)
    rest(station, "H12", 40)  # five columns and rows away: 100 mm in x and y
    page.wait_for_selector('[data-testid="tag"][data-tag="H12 40 up"]', timeout=WAIT_MS)
    x1, y1 = tip_xy(page)
    assert math.isclose(x1 - x0, 100.0, abs_tol=15.0) and math.isclose(y1 - y0, 100.0, abs_tol=15.0)
    assert page.locator('[data-hole="H12"]').count() == 1
    ring = page.locator("#nearest-ring")
    assert ring.get_attribute("visibility") == "visible"


@pytest.mark.timeout(180)
def test_a_capture_from_the_page_is_stored_and_drawn(station, page):
    rest(station, "D9", 0)
    page.wait_for_selector('[data-testid="tag"][data-tag="D9 0 up"]', timeout=WAIT_MS)
    before = len(poses(station))
    page.keyboard.press("Space")  # the first capture of this browser asks who is capturing
    page.fill('[data-testid="operator-name"]', "ana <b>lab</b>")
    page.click('[data-testid="operator-ok"]')
    page.wait_for_selector('[data-testid="message"][data-kind="ok"]', timeout=WAIT_MS)
    rows = poses(station)
    assert len(rows) == before + 1
    new = rows[-1]
    assert (new.hole, new.height_mm, new.elbow, new.purpose) == ("D9", 0.0, "up", "calibration")
    login = page.locator('[data-testid="operator"]').get_attribute("data-login")
    assert new.note == "source: web; shown as ana <b>lab</b>"  # the name typed is only shown
    with open_store(station.settings.db) as store:
        assert store.sessions.get(new.session_id).operator == login  # the token's login is the operator
    page.wait_for_selector('[data-hole="D9"] [data-slot="0-up"][data-state="calibration"]', timeout=WAIT_MS)
    assert page.locator('[data-testid="operator"]').text_content() == f"{login} (ana <b>lab</b>)"
    assert page.locator("header b").count() == 0  # shown as text, never as markup
    # the lab's view lists it, the name escaped
    page.click('[data-testid="tab-lab"]')
    row = page.locator(f'[data-testid="poses-table"] tr[data-pose="{new.id}"]')
    row.wait_for(timeout=WAIT_MS)
    assert login in row.text_content() and row.locator("b").count() == 0
    # exclude it with a reason, then put it back: the store's change and its audit row, by this operator
    row.locator('[data-testid="exclude"]').click()
    page.fill('[data-testid="reason"]', "probe slipped")
    page.click('[data-testid="reason-ok"]')
    page.locator(f'tr.excluded[data-pose="{new.id}"]').wait_for(timeout=WAIT_MS)
    page.wait_for_selector('[data-hole="D9"] [data-slot="0-up"][data-state="excluded"]', state="attached",
                           timeout=WAIT_MS)
    page.locator(f'tr[data-pose="{new.id}"] [data-testid="include"]').click()
    page.fill('[data-testid="reason"]', "it had not")
    page.click('[data-testid="reason-ok"]')
    page.locator(f'tr:not(.excluded)[data-pose="{new.id}"] [data-testid="exclude"]').wait_for(timeout=WAIT_MS)
    with open_store(station.settings.db) as store:
        trail = [(a.action, a.actor, a.reason) for a in store.audit.rows(pose_id=new.id)]
        assert not store.poses.get(new.id).excluded
    assert trail == [("exclude", login, "probe slipped"), ("include", login, "it had not")]
    page.click('[data-testid="tab-station"]')


@pytest.mark.timeout(180)
def test_a_wrong_hole_is_refused_in_the_daemons_words_and_nothing_is_stored(station, page):
    rest(station, "E4", 80)
    page.wait_for_selector('[data-testid="tag"][data-tag="E4 80 up"]', timeout=WAIT_MS)
    before = len(poses(station))
    page.refusals += 1
    page.click('[data-hole="J15"]')  # the tip rests in E4
    page.wait_for_selector('[data-testid="message"][data-kind="refused"]', timeout=WAIT_MS)
    text = page.locator('[data-testid="message"]').text_content()
    assert "J15" in text and "E4" in text  # the daemon names the hole it sees
    assert len(poses(station)) == before
    likely = page.locator("#likely-ring")
    e4 = page.evaluate("(() => { const g = document.querySelector('[data-hole=E4]'); "
                       "return g.getAttribute('transform'); })()")
    assert likely.get_attribute("visibility") == "visible"
    assert f"translate({likely.get_attribute('cx')} {likely.get_attribute('cy')})" == e4


@pytest.mark.timeout(180)
def test_cancel_during_settling_stores_nothing(station, page):
    rest(station, "F6", 40)
    page.wait_for_selector('[data-testid="tag"][data-tag="F6 40 up"]', timeout=WAIT_MS)
    base = np.array(station.board.angles_deg)
    # a hand still on the arm: joint 3 swings by 2 counts, so the settle window never holds
    step = 360.0 / 1024
    station.board.set_motion(lambda t: (base[0], base[1], base[2] + 2 * step * ((t * 10) % 2 < 1)))
    before = len(poses(station))
    try:
        for how in ("the button", "Esc"):
            page.click('[data-testid="capture"]')
            page.wait_for_selector('[data-testid="message"][data-kind="busy"]', timeout=WAIT_MS)
            assert page.locator('[data-testid="cancel"]').is_enabled()
            page.refusals += 1  # a cancelled capture is answered as a refusal
            if how == "Esc":
                page.keyboard.press("Escape")
            else:
                page.click('[data-testid="cancel"]')
            page.wait_for_selector('[data-testid="message"][data-kind="cancelled"]', timeout=WAIT_MS)
            assert page.locator('[data-testid="message"]').text_content() == "cancelled: nothing stored", how
    finally:
        station.board.set_motion(None)
    assert len(poses(station)) == before
    assert page.locator('[data-testid="cancel"]').is_disabled()


@pytest.mark.timeout(180)
def test_an_unplug_shows_and_clears_by_itself(station, page):
    page.wait_for_selector('[data-testid="board"][data-state="ok"]', timeout=WAIT_MS)
    station.board.inject(Fault.UNPLUG, seconds=2.0)
    # the state and its words in one look: the page may clear it again soon after (the board is back)
    page.wait_for_selector('[data-testid="board"][data-state="gone"]:has-text("board gone")', timeout=WAIT_MS)
    page.wait_for_selector('[data-testid="board"][data-state="ok"]', timeout=WAIT_MS)


@pytest.mark.timeout(60)
def test_the_browser_without_the_token_gets_401(station, browser):
    from playwright.sync_api import Error

    context = browser.new_context()
    try:
        pg = context.new_page()
        with pg.expect_response(station.base + "/") as answer:
            try:
                pg.goto(station.base + "/")
            except Error:  # chromium shows its own error page for an empty 401
                pass
        assert answer.value.status == 401
        assert pg.locator("[data-testid], [data-hole]").count() == 0  # nothing of the console
    finally:
        context.close()


@pytest.mark.timeout(180)
def test_a_stalled_board_disables_capture_and_draws_the_tip_stale(station, page):
    """Past the daemon's freshness limit the tip is stale and Capture cannot be pressed, until readings return."""
    rest(station, "C7", 40)
    page.wait_for_selector('[data-testid="capture"][data-why=""]', timeout=WAIT_MS)
    station.board.inject(Fault.STALL, seconds=1.5)  # three times the daemon's 0.5 s freshness limit
    page.wait_for_function("""() => {
        const c = document.querySelector('[data-testid="capture"]');
        return c.disabled && ['stale', 'gone'].includes(c.dataset.why) &&
               document.querySelector('#tip').classList.contains('stale');
    }""", timeout=WAIT_MS)
    page.wait_for_selector('[data-testid="capture"][data-why=""]', timeout=WAIT_MS)
    assert not page.locator("#tip").evaluate("t => t.classList.contains('stale')")


@pytest.mark.timeout(180)
def test_verification_mode_is_unmistakable_and_warns_on_a_calibration_slot(station, page):
    rest(station, "D9", 0)  # the capture test stored a calibration pose there
    page.wait_for_selector('[data-testid="tag"][data-tag="D9 0 up"]', timeout=WAIT_MS)
    assert page.locator('[data-testid="slot-warning"]').is_hidden()
    page.click('[data-testid="verify"]')
    page.wait_for_selector('[data-testid="slot-warning"][data-slot="D9 0 up"]', timeout=WAIT_MS)
    assert "holds 1 calibration pose" in page.locator('[data-testid="slot-warning"]').text_content()
    assert page.locator('[data-testid="mode-banner"]').is_visible()
    assert page.locator("body").get_attribute("data-mode") == "verification"
    assert page.locator('[data-testid="verify"]').get_attribute("aria-pressed") == "true"
    assert page.locator('[data-testid="capture"]').text_content().startswith("Capture verification D9")
    rest(station, "F3", 80)  # nothing stored there: no warning
    page.wait_for_selector('[data-testid="tag"][data-tag="F3 80 up"]', timeout=WAIT_MS)
    assert page.locator('[data-testid="slot-warning"]').is_hidden()
    page.click('[data-testid="mode-calibration"]')
    assert page.locator('[data-testid="mode-banner"]').is_hidden()
    assert page.locator("body").get_attribute("data-mode") == "calibration"


SCREENS = ((1280, 800), (1024, 768), (768, 1024))
CLIPPED_JS = """() => {
  const out = [];
  const name = (e) => e.id ? '#' + e.id : (e.dataset.testid ? `[${e.dataset.testid}]` :
      e.tagName.toLowerCase() + (e.className && typeof e.className === 'string' ? '.' + e.className.split(' ')[0] : ''));
  const scrolls = (e) => { const s = getComputedStyle(e); return /(auto|scroll)/.test(s.overflowX + s.overflowY); };
  for (const e of document.querySelectorAll('body *')) {
    if (e.closest('svg') && e.tagName.toLowerCase() !== 'svg') continue;  // inside the map: drawn to scale
    if (e.closest('[hidden]') || !e.getClientRects().length) continue;
    const s = getComputedStyle(e);
    if (s.visibility === 'hidden') continue;
    const r = e.getBoundingClientRect();
    let box = null;  // the nearest scrolling ancestor: it may scroll up and down, never sideways
    for (let p = e.parentElement; p && p !== document.body; p = p.parentElement) if (scrolls(p)) { box = p; break; }
    const b = box ? box.getBoundingClientRect() : {left: 0, right: innerWidth, top: 0, bottom: innerHeight};
    if (r.left < b.left - 1 || r.right > b.right + 1) out.push(name(e) + ' sticks out sideways');
    if (!box && (r.top < -1 || r.bottom > innerHeight + 1)) out.push(name(e) + ' below the window');
    const cuts = /(hidden|clip)/.test(s.overflowX) || s.textOverflow === 'ellipsis';
    if (cuts && e.scrollWidth > e.clientWidth + 1) out.push(name(e) + ' text cut');
    if (scrolls(e) && e.scrollWidth > e.clientWidth + 1) out.push(name(e) + ' scrolls sideways');
    if (!scrolls(e) && e.clientHeight > 0 && e.scrollHeight > e.clientHeight + 2) out.push(name(e) + ' spills out');
  }
  const sections = [...document.querySelectorAll('main:not([hidden]) > section')].filter((e) => e.getClientRects().length);
  for (const [i, a] of sections.entries()) for (const b of sections.slice(i + 1)) {  // a table spilling over the next
    const p = a.getBoundingClientRect(), q = b.getBoundingClientRect();
    if (p.left < q.right - 1 && q.left < p.right - 1 && p.top < q.bottom - 1 && q.top < p.bottom - 1)
      out.push(name(a) + ' overlaps ' + name(b));
  }
  for (const id of ['board', 'link', 'operator', 'large', 'tip-xyz', 'tag', 'capture', 'message', 'verify']) {
    const e = document.querySelector(`[data-testid="${id}"]`);
    if (document.querySelector('#station-view').hidden) continue;
    if (!e || !e.getClientRects().length) { out.push(id + ' not shown'); continue; }
    const r = e.getBoundingClientRect();
    if (r.top < 0 || r.bottom > innerHeight || r.left < 0 || r.right > innerWidth) out.push(id + ' not in view');
  }
  return out;
}"""
LARGE_PX = 38.0  # docs/web.md: 16 minutes of arc at 1.5 m, capitals 0.73 of the font size, 96 px an inch
LONG_REASON = ("the probe was loose in its holder after the night shift: the plate's E4 and J15 read 0.4 mm apart "
               "on two elbows; see /var/lib/armcal/notes/2026-12-24-probe-holder-inspection-report-ana-lima.pdf")


def add_calibrations(station) -> int:
    """Calibrations in each state the lab's table shows, with long reasons: released (in service, conforms),
    revoked (does not conform), a draft awaiting release (not proven), one the rules refused; how many."""
    from calibrate.params import nominal_vector
    from daq.store.record import CalibrationRecord, Decision, DecisionCode, FitRecord

    values = [float(v) for v in nominal_vector(station.settings.station)]
    verdicts = {"conforms": True, "does_not_conform": False, "not_proven": False}

    def add(code: DecisionCode, reason: str, decision: str | None) -> int:
        record = CalibrationRecord(fit=FitRecord(holdout_sum_rms_m=0.00091, sum_rms_estimated_m=0.0008, method="lm"),
                                   decision=Decision(code=code, reason=reason))
        cid = store.calibrations.add(record, FittedValues(values, [p.id for p in store.poses.rows()], method="sapso",
                                                          param_set="full"), reason=reason, activate=False)
        if decision is not None:
            store.verifications.add({"n_points": 26, "length": {"e_max_mm": 2.512}, "articulation": {"l_max_mm": 1.874},
                                    "passed": verdicts[decision], "decision": decision, "U_mm": 0.412}, cid)
        return cid

    awaiting = "awaiting release by a person; the promotion rules recommend it: held-out ΣRMS 0.91 mm beats 7.74 mm"
    with open_store(station.settings.db) as store:
        released = add(DecisionCode.AWAITING_RELEASE, awaiting, "conforms")
        store.calibrations.release(released, by="Ana Lima", reason="checked against the plate's E4 and J15 at three heights")
        revoked = add(DecisionCode.AWAITING_RELEASE, awaiting, "does_not_conform")
        store.calibrations.release(revoked, by="Ana Lima", reason="the night's fit, as the rules recommend")
        store.calibrations.revoke(by="Bo Chen", reason=LONG_REASON, calibration_id=revoked)
        add(DecisionCode.AWAITING_RELEASE, awaiting + "; " + LONG_REASON, "not_proven")
        add(DecisionCode.VOLUME_NOT_COVERED, "its predicted tip uncertainty over the working volume is 0.93 mm at "
            "J15 80 mm elbow down, over the 0.50 mm limit: take more poses at the plate's far corner (J13–J15)", None)
        return len(store.calibrations.rows())


@pytest.mark.timeout(180)
def test_nothing_is_clipped_on_three_screens_and_large_text_reads_from_the_arm(station, page, tmp_path_factory):
    shots = Path(os.environ.get("ARMCAL_SCREENSHOTS") or tmp_path_factory.mktemp("screens"))
    shots.mkdir(parents=True, exist_ok=True)
    page.locator('[data-testid="message"]').evaluate(  # the longest words the panel shows: a refusal
        "m => { m.className = 'message refused'; m.textContent = 'refused: the tip is in E4 (5.1 mm away), not in "
        "J15 (134.2 mm); rest it in J15 or tag the pose E4 80 up'; }")
    n_calibrations = add_calibrations(station)
    clipped, small = {}, {}
    for w, h in SCREENS:
        page.set_viewport_size({"width": w, "height": h})
        for large in (False, True):
            if (page.locator('[data-testid="large"]').get_attribute("aria-pressed") == "true") != large:
                page.click('[data-testid="large"]')
            page.evaluate("() => new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))")
            tag = f"station-{w}x{h}-{'large' if large else 'normal'}"
            if large:  # the normal size is checked the same way; one picture a screen is enough to look at
                page.screenshot(path=str(shots / f"{tag}.jpeg"), type="jpeg", quality=60)
            clipped[tag] = page.evaluate(CLIPPED_JS)
            if large:
                sizes = page.evaluate("""() => ['tip-xyz', 'tag', 'message', 'capture'].map((id) =>
                    parseFloat(getComputedStyle(document.querySelector(`[data-testid="${id}"]`)).fontSize))""")
                small[tag] = [px for px in sizes if px < LARGE_PX]
        page.click('[data-testid="tab-lab"]')
        page.locator('[data-testid="poses-table"] tbody tr').first.wait_for(timeout=WAIT_MS)
        page.wait_for_function(f"() => document.querySelectorAll('[data-testid=\"cals-table\"] tbody tr').length"
                               f" === {n_calibrations}", timeout=WAIT_MS)
        released = page.eval_on_selector_all('[data-testid="cals-table"] tbody tr',
                                             "rows => rows.map((r) => r.cells[10].textContent)")
        assert released[:3] == ["–", "–", "revoked by Bo Chen"] and released[3].startswith("Ana Lima "), released
        page.screenshot(path=str(shots / f"lab-{w}x{h}.jpeg"), type="jpeg", quality=60)
        clipped[f"lab-{w}x{h}"] = page.evaluate(CLIPPED_JS)
        page.click('[data-testid="tab-station"]')
    page.click('[data-testid="large"]')
    page.set_viewport_size({"width": 1280, "height": 800})
    print(f"screenshots in {shots}")
    assert {k: v for k, v in clipped.items() if v} == {}
    assert {k: v for k, v in small.items() if v} == {}  # the text to read from the arm, in px
