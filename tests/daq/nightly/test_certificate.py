"""The report as a calibration certificate: its sections, from a database a station would hold."""

import contextlib
import hashlib
import html
import io
import json
import re
import shutil
import subprocess
import tempfile
from datetime import datetime, timedelta
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from calibrate.simulate import capture_plan, perturbed_arm, simulate_poses
from calibrate.station import StationConfig
from daq.cli import armcal_version, main
from daq.nightly.certificate import CERTIFICATE_PLOTS, DRAFT_HEADING, _id_ranges
from daq.nightly.conformity_pages import BAR_CHECKS_PLOT, CHECKS_PLOT
from daq.nightly.promotion import PromotionPolicy
from daq.nightly.run import calibrate_and_promote
from daq.service.capture import verification_plan
from daq.store.storage import PoseRecord, open_store
from daq.store.tables import NewSession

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
        sid = store.sessions.start(NewSession(operator="kim", board_serial="SIM0042", firmware="1.4",
            station_json=STATION.model_dump_json(), temperature_c=20.5))
        store.poses.add_many(_records(true, capture_plan(STATION, 30, np.random.default_rng(1)), 1, session_id=sid))
        vplan = [(s.hole, s.height_mm, s.elbow) for s in verification_plan(STATION)]
        store.poses.add_many(_records(true, vplan, 2, purpose="verification", session_id=sid))
        store.sessions.end(sid)
        first = calibrate_and_promote(store, STATION)
        victim = store.poses.rows()[3]
        store.poses.exclude(victim.id, "tip slipped out of the hole")
        sid2 = store.sessions.start(NewSession(operator="lee", board_serial="SIM0042", firmware="1.4",
            temperature_c=23.5))
        store.poses.add_many(_records(true, capture_plan(STATION, 12, np.random.default_rng(9)), 9, session_id=sid2))
        second = calibrate_and_promote(store, STATION, policy=PromotionPolicy(mode="always"))
        third = calibrate_and_promote(store, STATION, policy=PromotionPolicy(mode="never"))
    return path, first.calibration_id, second.calibration_id, victim.id, third.calibration_id


def _report(path, cid, out, capsys):
    assert main(["report", str(cid), "--db", str(path), "--out", str(out), "--no-compare"]) == 0
    capsys.readouterr()
    return (out / "index.html").read_text(encoding="utf-8")


@pytest.fixture(scope="module")
def second_report(station_db, tmp_path_factory):
    """The second calibration's certificate, written once for the tests that only read it:
    (its folder, its page)."""
    path, _, second, _, _ = station_db
    out = tmp_path_factory.mktemp("second") / "r"
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(["report", str(second), "--db", str(path), "--out", str(out), "--no-compare"]) == 0
    return out, (out / "index.html").read_text(encoding="utf-8")


@pytest.mark.timeout(180)
def test_the_certificate_has_every_section(station_db, second_report, capsys):
    path, first, second, _victim, _ = station_db
    folder, page = second_report
    text = re.sub(r"<[^>]+>", " ", page)
    text = re.sub(r"\s+", " ", text)

    # traceability: the version armcal --version prints, the station and its digest, board, people, dates
    with pytest.raises(SystemExit):
        main(["--version"])
    printed = capsys.readouterr().out.strip()
    assert printed == f"armcal {armcal_version()}" and f"software armcal {armcal_version()}" in text
    with open_store(path) as store:
        cal = store.calibrations.get(second)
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
    for name in (n for n in CERTIFICATE_PLOTS if n not in (CHECKS_PLOT, BAR_CHECKS_PLOT)):  # no interim check here
        png = folder / name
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
        store.poses.import_records(_records(true, capture_plan(STATION, 20, np.random.default_rng(1)), 1))
        cid = calibrate_and_promote(store, STATION).calibration_id
    text = re.sub(r"\s+", " ", re.sub(r"<[^>]+>", " ", _report(path, cid, tmp_path / "r", capsys)))
    assert "Verification: not done — no verification points" in text
    assert "board not recorded (poses imported from files)" in text
    assert not (tmp_path / "r" / "verification_length.png").exists()


def test_id_ranges():
    assert _id_ranges((1, 2, 3, 7, 9, 10)) == "1-3, 7, 9-10"
    assert _id_ranges(()) == "none"
    assert json.dumps(_id_ranges((5,))) == '"5"'



# ------------------------------------------------ what an auditor reads, parsed


class _Page(HTMLParser):
    """The page's tables by id (rows of cell texts), the text of elements by id, the order of the h2s."""

    def __init__(self):
        super().__init__()
        self.tables: dict[str, list[list[str]]] = {}
        self.texts: dict[str, str] = {}
        self.h2: list[str] = []
        self._table = None
        self._cell = None
        self._ids: list[tuple[str, str, list[str]]] = []  # (tag, id, text parts)
        self._in_h2 = None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "table" and a.get("id"):
            self._table = self.tables.setdefault(a["id"], [])
        elif tag == "tr" and self._table is not None:
            self._table.append([])
        elif tag in ("td", "th") and self._table is not None:
            self._cell = []
        if tag == "h2":
            self._in_h2 = []
        if a.get("id"):
            self._ids.append((tag, a["id"], []))

    def handle_endtag(self, tag):
        if tag in ("td", "th") and self._cell is not None and self._table is not None:
            self._table[-1].append(re.sub(r"\s+", " ", "".join(self._cell)).strip())
            self._cell = None
        elif tag == "table":
            self._table = None
        if tag == "h2" and self._in_h2 is not None:
            self.h2.append("".join(self._in_h2).strip())
            self._in_h2 = None
        if self._ids and self._ids[-1][0] == tag:
            _, key, parts = self._ids.pop()
            self.texts[key] = re.sub(r"\s+", " ", "".join(parts)).strip()

    def handle_data(self, data):
        if self._cell is not None:
            self._cell.append(data)
        if self._in_h2 is not None:
            self._in_h2.append(data)
        for _, _, parts in self._ids:
            parts.append(data)


def _parsed(page: str) -> _Page:
    p = _Page()
    p.feed(page)
    return p


@pytest.mark.timeout(180)
def test_the_certificate_reads_as_an_auditor_reads_it(station_db, second_report, tmp_path, capsys):
    path, _, second, _, _ = station_db
    page = second_report[1]
    doc = _parsed(page)
    facts = {row[0]: row[1] for row in doc.tables["identity"]}
    # made active by the promotion rules, released by nobody: a draft, with no number
    assert facts["certificate number"].startswith("DRAFT: no certificate issued yet")
    assert DRAFT_HEADING in page and "Calibration certificate No." not in page  # heading, margin of every page
    with open_store(path) as store:
        assert [c for c in store.db.conn.execute("SELECT calibration_id FROM certificates") if c[0] == second] == []
    released = tmp_path / "released.sqlite"  # a person releases it (on a copy: the other tests read it unreleased)
    shutil.copy(path, released)
    with open_store(released) as store:
        store.calibrations.release(second, by="Ana Lima")
        released_utc = store.calibrations.get(second).released_utc
    page = _report(released, second, tmp_path / "numbered", capsys)
    facts = {row[0]: row[1] for row in _parsed(page).tables["identity"]}
    with open_store(released) as store:
        (cert,) = [c for c in store.db.conn.execute(
            "SELECT number, calibration_id, simulated, issued_utc FROM certificates") if c[1] == second]
    number = f"{cert[0]:06d}"
    assert facts["certificate number"].startswith(number) and cert[2] == 1 and cert[3] >= released_utc
    assert f"Calibration certificate No. {number}" in page and DRAFT_HEADING not in page
    assert facts["laboratory"] == "not stated"
    assert facts["instrument"] == "articulated-arm CMM, model not stated, serial not stated"
    assert facts["reference plate"].endswith("hole positions ±10 µm (taken as uniform)")
    assert facts["gauge blocks"].endswith("lengths ±2 µm (taken as uniform)")
    # the same report written again keeps its number; the sequence is the station's
    again = _parsed(_report(released, second, tmp_path / "again", capsys))
    assert {r[0]: r[1] for r in again.tables["identity"]}["certificate number"].startswith(number)
    # SIMULATED: the board was the simulated one (serial SIM...): in the page and in the margin of every page
    assert "SIMULATED" in doc.texts["simulated"] and '"SIMULATED: not a calibration of a real arm"' in page
    # environment: each session's temperature, and a warning for the one outside the allowed range
    env = {row[0]: row[2:] for row in doc.tables["environment"][1:]}
    assert any(t == ["20.5 °C", "within range"] for t in env.values())
    assert any(t[0] == "23.5 °C" and "outside the station's allowed range 18 to 22 °C" in t[1] for t in env.values())
    assert "Warning: session" in page
    # the MPEs and their source
    mpe = {row[0]: row[1] for row in doc.tables["mpe"]}
    assert mpe["length error"].startswith("MPE_E = 3.5 mm + L/500") and mpe["articulated location error"] == "MPE_L = 4 mm"
    assert mpe["source"].startswith("user stated: armcal's defaults, chosen on simulated arms")
    # results first, then the test uncertainty, the decision rule, the deviations, approval; the model after
    order = [h.split(":")[0] for h in doc.h2]
    expected = ["Environment", "Maximum permissible errors", "Results", "Test uncertainty", "Decision rule",
                "Decision with three outcomes", "Interim checks", "Deviations from ISO 10360-12", "Approval", "Calibration model and fit details",
                "Predicted uncertainty over the plate", "Error (mm)", "Plots", "Parameters (full)"]
    assert order[:len(expected)] == expected
    assert order.index("Traceability") > order.index("Calibration model and fit details")
    assert page.index("optimality gap") > page.index("Approval") > page.index("worst location")
    results = {row[0]: row[1] for row in doc.tables["results"]}
    assert results["result"] in ("PASSED",) or results["result"].startswith("FAILED")
    # the decision with three outcomes and its U, and the interim checks (none here)
    assert re.search(r"Decision \(ISO 14253-1\): (conforms|does not conform|not proven).* U = [\d.]+ mm \(k = 2\)",
                     doc.texts["conformity"])
    assert "No interim check was made with this calibration" in doc.texts["interim-checks"]
    assert {"verification points", "length test", "worst pair", "articulation test", "worst location"} <= set(results)
    # the test uncertainty U (k = 2) of E and L and its budget, every figure labelled
    tu = doc.tables["test-uncertainty"]
    assert tu[0][:2] == ["contribution", "σ (k = 1), one point"]
    assert [r[0].split(" (")[0] for r in tu[1:4]] == ["plate hole position", "gauge blocks", "probing repeatability"]
    assert tu[1][1] == f"{0.01 / 3**0.5:.4f} mm" and tu[2][1] == f"{0.002 / 3**0.5:.4f} mm"
    assert tu[4][0] == "expanded uncertainty U (k = 2)" and tu[4][2].startswith("U_E = ") and tu[4][3].startswith("U_L = ")
    assert "σ (k = 1) max" in page and "U (k = 2)" in page
    assert "the test uncertainty U is not taken into account" in doc.texts["decision-rule"]
    assert "ISO 14253-1 simple acceptance" in doc.texts["decision-rule"]
    deviations = doc.texts["deviations"]
    for words in ("ball bar", "P_Size and P_Form are not tested", "not independent", "elbow up or down",
                  "not compensated"):
        assert words in deviations
    approval = {row[0]: row[1] for row in doc.tables["approval"]}
    assert approval["state"].startswith("NOT RELEASED by a person: made active by the promotion rules")
    with open_store(path) as store:
        activated = store.calibrations.get(second).activated_utc
    due = (datetime.fromisoformat(activated) + timedelta(days=365)).date().isoformat()
    assert approval["next calibration due"] == f"{due} (365 days after it was put in service)"
    assert "counter(page)" in page and "counter(pages)" in page  # page numbers in print


@pytest.mark.timeout(180)
def test_the_lab_identities_and_a_manufacturers_mpe_are_on_the_certificate(tmp_path, capsys):
    cfg = tmp_path / "lab.toml"
    cfg.write_text(
        '[station.identity]\nlab = "Metrology lab 4"\narm_model = "ENC3 arm"\narm_serial = "ARM-0042"\n'
        "calibration_interval_days = 180\n"
        '[station.plate]\nid = "PL-17"\ncertificate = "DKD-K-12345"\n'
        '[station.gauge_blocks]\nid = "GB-3"\ncertificate = "cal-118"\n'
        '[verification]\nmpe_source = "manufacturer"\nmpe_reference = "ENC3 arm datasheet rev C"\nguard_band = true\n'
    )
    from daq.settings import load_settings

    settings = load_settings(cfg)
    path = tmp_path / "armcal.sqlite"
    true = perturbed_arm(STATION, np.random.default_rng(4))
    with open_store(path) as store:
        sid = store.sessions.start(NewSession(operator="kim", board_serial="ENC3-0007", firmware="2.0"))
        store.poses.add_many(_records(true, capture_plan(STATION, 24, np.random.default_rng(1)), 1, session_id=sid))
        vplan = [(s.hole, s.height_mm, s.elbow) for s in verification_plan(STATION)]
        store.poses.add_many(_records(true, vplan, 2, purpose="verification", session_id=sid))
        cid = calibrate_and_promote(store, settings.station, policy=PromotionPolicy(mode="never")).calibration_id
    assert main(["report", str(cid), "--db", str(path), "--out", str(tmp_path / "r"), "--no-compare",
                 "--config", str(cfg)]) == 0
    capsys.readouterr()
    page = (tmp_path / "r" / "index.html").read_text(encoding="utf-8")
    doc = _parsed(page)
    facts = {row[0]: row[1] for row in doc.tables["identity"]}
    assert facts["laboratory"] == "Metrology lab 4"
    assert facts["instrument"] == "articulated-arm CMM, model ENC3 arm, serial ARM-0042"
    assert facts["reference plate"].startswith("PL-17, certificate DKD-K-12345")
    assert facts["gauge blocks"].startswith("GB-3, certificate cal-118")
    assert {r[0]: r[1] for r in doc.tables["mpe"]}["source"] == "the manufacturer's specification (ENC3 arm datasheet rev C)"
    assert "simulated" not in doc.texts and "SIMULATED" not in page  # a real board's serial
    assert "U is taken into account" in doc.texts["decision-rule"] and "MPE_E(L) − U_E" in doc.texts["decision-rule"]
    env = doc.tables["environment"][1:]
    assert env and all(row[2] == "not recorded" and row[3] == "not recorded" for row in env)
    approval = {row[0]: row[1] for row in doc.tables["approval"]}
    assert approval["state"].startswith("NOT RELEASED: no person has released this calibration")
    assert approval["next calibration due"] == "none: not in service"
    assert '"Metrology lab 4"' in page  # in the margin of every printed page


# ---------------------------------------------------------------- on paper

PRINT_TOOLS = ("chromium", "pdftotext", "pdftoppm", "pdfinfo")


def print_to_pdf(html_path: Path, pdf: Path) -> None:
    """Print a page to PDF with headless Chromium, as a person would."""
    with tempfile.TemporaryDirectory() as profile:
        subprocess.run(
            ["chromium", "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             f"--user-data-dir={profile}", f"--print-to-pdf={pdf}", html_path.resolve().as_uri()],
            check=True, capture_output=True, timeout=180,
        )


def _squeeze(text: str) -> str:
    return "".join(text.split())


def check_printed(pdf: Path, page_html: str) -> list[str]:
    """What is wrong with a printed certificate: text missing (clipped) or outside the paper,
    words drawn over each other, ink in the side margins, a scrolling box in print."""
    problems = []
    n = int(re.search(r"Pages:\s+(\d+)", subprocess.run(["pdfinfo", str(pdf)], capture_output=True, text=True,
                                                        check=True, timeout=60).stdout).group(1))
    raw = subprocess.run(["pdftotext", "-raw", str(pdf), "-"], capture_output=True, text=True, check=True,
                         timeout=60).stdout
    pages = raw.split("\f")[:n]
    doc = _parsed(page_html)
    found = re.search(r"Calibration certificate No\. (\d+)", page_html)
    heading = f"Calibration certificate No. {found.group(1)}" if found else DRAFT_HEADING
    for i, text in enumerate(pages, start=1):
        if f"page {i} of {n}" not in text:
            problems.append(f"page {i}: no page number 'page {i} of {n}'")
        if _squeeze(heading) not in _squeeze(text):
            problems.append(f"page {i}: no certificate number (or draft mark)")
        if "SIMULATED" in page_html and "SIMULATED: not a calibration of a real arm" not in text:
            problems.append(f"page {i}: no SIMULATED mark")
    # every line of the station configuration and every cell of the auditor's tables is printed whole
    printed = _squeeze(raw)
    station = html.unescape(re.search(r"<pre class=station>(.*?)</pre>", page_html, re.S).group(1))
    expected = [line for line in station.splitlines() if line.strip()]
    for key in ("identity", "environment", "mpe", "results", "test-uncertainty", "approval"):
        expected += [cell for row in doc.tables.get(key, [["(no table " + key + ")"]]) for cell in row if cell]
    expected += [doc.texts.get("decision-rule", "(no decision rule)"), doc.texts.get("deviations", "(no deviations)")]
    problems += [f"not printed whole: {e!r}" for e in expected if _squeeze(e) not in printed]
    # every word on the paper, none over another
    bbox = subprocess.run(["pdftotext", "-bbox", str(pdf), "-"], capture_output=True, text=True, check=True,
                          timeout=60).stdout
    for i, (w, h, body) in enumerate(re.findall(r'<page width="([\d.]+)" height="([\d.]+)">(.*?)</page>', bbox, re.S),
                                     start=1):
        words = [(float(a), float(b), float(c), float(d), t) for a, b, c, d, t in
                 re.findall(r'xMin="([\d.-]+)" yMin="([\d.-]+)" xMax="([\d.-]+)" yMax="([\d.-]+)">([^<]*)<', body)]
        for x0, y0, x1, y1, t in words:
            if x0 < 0 or y0 < 0 or x1 > float(w) or y1 > float(h):
                problems.append(f"page {i}: {t!r} is off the paper")
        words.sort()
        for k, (x0, y0, x1, y1, t) in enumerate(words):
            for x2, y2, x3, y3, u in words[k + 1:]:
                if x2 >= x1:
                    break
                ix, iy = min(x1, x3) - max(x0, x2), min(y1, y3) - max(y0, y2)
                if ix > 0 and iy > 0 and ix * iy > 0.2 * min((x1 - x0) * (y1 - y0), (x3 - x2) * (y3 - y2)):
                    problems.append(f"page {i}: {t!r} is drawn over {u!r}")
    # nothing runs into the side margins (a box wider than the paper, a scrollbar beside one)
    with tempfile.TemporaryDirectory() as png_dir:
        subprocess.run(["pdftoppm", "-r", "40", "-gray", "-png", str(pdf), f"{png_dir}/p"], check=True, timeout=120)
        for i, png in enumerate(sorted(Path(png_dir).glob("p-*.png")), start=1):
            img = imread(png)
            ink = img.min(axis=0) < 0.9  # columns with anything drawn
            margin = round(14 / 25.4 * 40) - 2  # the page's 14 mm margin, at 40 dpi, less a little
            if ink[:margin].any() or ink[-margin:].any():
                problems.append(f"page {i}: something is drawn in a side margin")
    # no scrolling box in print: every overflow: auto/scroll rule is made visible for paper
    style = re.search(r"<style>(.*?)</style>", page_html, re.S).group(1)
    screen, _, paper = style.partition("@media print")
    for selector in re.findall(r"([\w.#-]+)\s*\{[^}]*overflow(?:-[xy])?\s*:\s*(?:auto|scroll)", screen):
        if not re.search(rf"(^|[\s,}}]){re.escape(selector)}\s*\{{[^}}]*overflow\s*:\s*visible", paper):
            problems.append(f"{selector} scrolls in print")
    return problems


@pytest.mark.timeout(600)
@pytest.mark.skipif(any(shutil.which(t) is None for t in PRINT_TOOLS),
                    reason="Chromium and poppler-utils (pdftotext, pdftoppm) are not installed: "
                           "apt-get install chromium poppler-utils")
def test_the_certificate_prints_clean_on_every_page(second_report, tmp_path):
    folder, page = second_report
    pdf = tmp_path / "certificate.pdf"
    print_to_pdf(folder / "index.html", pdf)
    assert check_printed(pdf, page) == []
