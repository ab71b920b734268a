"""The HTML report and its plots, from calibrations stored by the nightly job."""

import base64
import re
from html.parser import HTMLParser

import numpy as np
import pytest
from matplotlib.image import imread
from support import pose_db

from calibrate.options import FitOptions
from calibrate.params import PARAM_NAMES
from calibrate.station import StationConfig
from daq.cli import main
from daq.nightly.promotion import PromotionPolicy
from daq.nightly.report import PLOT_FILES
from daq.nightly.run import calibrate_and_promote
from daq.store.storage import open_store

STATION = StationConfig()
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def calibrated_db(tmp_path_factory, true_arm):
    path = pose_db(tmp_path_factory.mktemp("report") / "armcal.sqlite", true_arm)
    with open_store(path) as store:
        ids = {m: calibrate_and_promote(store, STATION, FitOptions(method=m), PromotionPolicy(mode="never")).calibration_id
               for m in ("lm", "pso")}
        store.calibrations.set_active(ids["lm"], reason="test")
    return path, ids


@pytest.fixture(scope="module")
def lm_report(calibrated_db, tmp_path_factory):
    """``armcal report`` of the active (lm) calibration, compare on, written once for the module.

    Returns the folder and the histories the convergence plot was drawn from
    (the real :func:`report_histories`, its result kept).
    """
    import daq.nightly.publish as publish

    path, _ = calibrated_db
    real, plotted = publish.report_histories, []

    def seen(*args, **kwargs):
        plotted.append(real(*args, **kwargs))
        return plotted[-1]

    out = tmp_path_factory.mktemp("lm-report") / "rep"
    publish.report_histories = seen
    try:
        assert main(["report", "--db", str(path), "--out", str(out)]) == 0
    finally:
        publish.report_histories = real
    (hist,) = plotted
    return out, hist


class _Collect(HTMLParser):
    def __init__(self):
        super().__init__()
        self.tags, self.imgs, self.cells = [], [], []
        self._in_cell = False

    def handle_starttag(self, tag, attrs):
        self.tags.append(tag)
        if tag == "img":
            self.imgs.append(dict(attrs)["src"])
        self._in_cell = tag in ("td", "th")

    def handle_data(self, data):
        if self._in_cell:
            self.cells.append(data.strip())


def _check_png(data: bytes):
    assert data[:8] == PNG_SIGNATURE
    assert len(data) > 10_000  # a real plot, not an empty canvas
    from io import BytesIO

    img = imread(BytesIO(data), format="png")
    assert img.shape[0] > 300 and img.shape[1] > 400
    rgb = img[..., :3].reshape(-1, 3)
    packed = np.round(rgb * 255).astype(np.int64) @ np.array([65536, 256, 1])
    assert len(np.unique(packed)) > 20  # lines, markers and text, not a blank image
    # something other than the white background covers a fair share of it
    assert np.mean(np.any(rgb < 0.9, axis=1)) > 0.01


@pytest.mark.timeout(120)
def test_report_writes_html_and_plots(calibrated_db, lm_report):
    path, ids = calibrated_db
    out, _ = lm_report  # active: lm
    for name in PLOT_FILES:
        _check_png((out / name).read_bytes())
    html = (out / "index.html").read_text(encoding="utf-8")
    assert html.startswith("<!DOCTYPE html>") and html.rstrip().endswith("</html>")
    parsed = _Collect()
    parsed.feed(html)
    assert {"html", "head", "body", "table", "img"} <= set(parsed.tags)
    # self-contained: every plot written is embedded (the certificate's too), no external resources
    assert len(parsed.imgs) == len(list(out.glob("*.png"))) >= len(PLOT_FILES)
    for src in parsed.imgs:
        assert src.startswith("data:image/png;base64,")
        _check_png(base64.b64decode(src.split(",", 1)[1]))
    assert not re.search(r'(src|href)="https?:', html)
    for name in PARAM_NAMES:
        assert name in parsed.cells
    # the unit column says what the values are shown in (lengths in mm, angles in degrees)
    assert "<tr><td>a0</td><td>mm</td><td>-510.0000 mm</td>" in html
    assert "<tr><td>alpha1</td><td>deg</td><td>-90.0000 °</td>" in html
    with open_store(path) as store:
        cal = store.calibrations.get(ids["lm"])
    n_unidentified = sum(bool(p.free) and not p.identified for p in cal.record.fit.parameters.values())
    assert n_unidentified >= 1  # alpha3 (and a d) cannot be told apart at this arm
    assert html.count("not identifiable") == n_unidentified
    assert f"Calibration {ids['lm']} (lm" in html
    assert "ΣRMS" in html and "held-out" in html
    # one row per pose
    assert html.count("<tr><td>") >= 24 + len(PARAM_NAMES)


@pytest.mark.timeout(120)
def test_report_of_a_swarm_shows_its_history_and_the_other_runs(calibrated_db, tmp_path, capsys):
    path, ids = calibrated_db
    out = tmp_path / "pso"
    assert main(["report", str(ids["pso"]), "--db", str(path), "--out", str(out), "--no-compare"]) == 0
    _check_png((out / "convergence.png").read_bytes())  # its history beside the stored lm run
    html = (out / "index.html").read_text(encoding="utf-8")
    assert "(pso" in html and "not active" in html


@pytest.mark.timeout(120)
def test_convergence_plot_has_every_method_on_the_same_poses(calibrated_db, lm_report):
    from daq.nightly.compare import OtherMethods, report_histories

    path, ids = calibrated_db
    out, hist = lm_report
    _check_png((out / "convergence.png").read_bytes())
    # the stored pso run is used; ga, qpso and sapso are fitted for the plot, and nothing is stored
    assert sorted(hist) == ["ga (same poses, not stored)", f"pso (calibration {ids['pso']})",
                            "qpso (same poses, not stored)", "sapso (same poses, not stored)"]
    assert all(len(h) > 20 and h[-1] <= h[0] for h in hist.values())
    with open_store(path) as store:
        assert len(store.calibrations.rows()) == 2
        cal = store.calibrations.get(ids["lm"])
        poses = [store.poses.get(i) for i in cal.pose_ids]
        # runs just made (the demo's comparison) are used instead of fitting again
        given = report_histories(store, cal, poses, STATION, OtherMethods(fitted={"ga": [3.0, 2.0, 1.0]}, fit_missing=False))
        assert given == {f"pso (calibration {ids['pso']})": hist[f"pso (calibration {ids['pso']})"],
                         "ga (same poses, not stored)": [3.0, 2.0, 1.0]}
        # --no-compare: the stored runs alone
        assert report_histories(store, cal, poses, STATION, OtherMethods(fit_missing=False)) == {
            f"pso (calibration {ids['pso']})": hist[f"pso (calibration {ids['pso']})"]}


def test_report_without_active_calibration_is_a_clear_error(tmp_path, capsys):
    path = tmp_path / "empty.sqlite"
    open_store(path).close()
    assert main(["report", "--db", str(path), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "no active calibration" in err and "Traceback" not in err
    assert not (tmp_path / "r").exists()


def test_report_into_an_unwritable_place_is_one_line(calibrated_db, tmp_path, capsys):
    path, _ = calibrated_db
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    assert main(["report", "--db", str(path), "--out", str(blocker / "rep"), "--no-compare"]) == 2
    err = capsys.readouterr().err
    assert "cannot create the report directory" in err and "Traceback" not in err


def _pose_table_rows(html: str) -> list[str]:
    """The rows of the page's pose table (after its header)."""
    table = html.split("<h2>Poses</h2>", 1)[1].split("</table>", 1)[0]
    return re.findall(r"<tr><td>\d+</td><td>\d*</td>", table)


@pytest.mark.timeout(120)
def test_past_its_limits_the_report_summarises_and_links_every_pose_to_the_csv(calibrated_db, lm_report, tmp_path):
    """The same 24 poses with the limits set low: the page summarises, the CSV holds them all
    (beside the module's report of the same calibration within its limits)."""
    import csv

    from daq.nightly.compare import OtherMethods
    from daq.nightly.publish import build_report
    from daq.nightly.report import POSES_CSV, ReportLimits
    from daq.settings import Settings

    path, ids = calibrated_db
    full_dir, _ = lm_report  # the active calibration: lm
    settings = Settings(db=path)
    with open_store(path) as store:
        cal = store.calibrations.get(ids["lm"])
        small = build_report(store, cal, settings, tmp_path / "small", OtherMethods(fit_missing=False),
                             limits=ReportLimits(table_rows=10, worst_rows=5, plot_poses=10, plot_bins=6)).files
    full = {p.name for p in full_dir.iterdir()}
    assert full == {p.name for p in small} and POSES_CSV in full
    page = (full_dir / "index.html").read_text(encoding="utf-8")
    assert len(_pose_table_rows(page)) == 24 and f'<a href="{POSES_CSV}">' in page  # every pose, and the CSV
    page = (tmp_path / "small" / "index.html").read_text(encoding="utf-8")
    assert len(_pose_table_rows(page)) == 5  # the worst five
    summary = re.search(r"<p class=poses-summary>(.*?)</p>", page, re.S).group(1)
    assert "24 poses" in summary and f'<a href="{POSES_CSV}">{POSES_CSV}</a>' in summary
    assert "median" in summary and "95th percentile" in summary and "The 5 poses with the largest error" in summary
    # the rows listed are the worst: none left out has a larger estimated error
    with (tmp_path / "small" / POSES_CSV).open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 24 and [int(r["pose_id"]) for r in rows] == list(cal.pose_ids)
    assert {"hole", "height_mm", "elbow", "error_estimated_mm", "ex_nominal_mm", "ez_estimated_mm"} <= set(rows[0])
    errors = sorted((float(r["error_estimated_mm"]) for r in rows), reverse=True)
    listed = [float(v) for v in re.findall(r"<td>([\d.]+)</td></tr>", page.split("<h2>Poses</h2>", 1)[1])]
    assert listed == pytest.approx(errors[:5], abs=1e-3)
    # each plot is drawn aggregated past the plot limit, and still a real plot; the page says so
    for name in ("errors_per_axis.png", "plate_map.png"):
        _check_png((tmp_path / "small" / name).read_bytes())
        assert (tmp_path / "small" / name).read_bytes() != (full_dir / name).read_bytes()
    assert "aggregated: 24 poses in 6 bins of about 4 consecutive poses" in page
    assert "aggregated: the mean residual of 24 poses at each of their 24 locations" in page
    assert "aggregated" not in (full_dir / "index.html").read_text(encoding="utf-8")


def test_the_methods_fitted_for_the_plot_keep_every_location():
    from daq.nightly.compare import plot_fit_poses

    groups = np.array([0, 1, 0, 2, 1, 0, 0, 3, 3, 3])  # 4 locations, in order of first appearance
    assert plot_fit_poses(groups, 4, 100).tolist() == list(range(10))  # under the limit: every pose
    assert plot_fit_poses(groups, 4, 8).tolist() == [0, 1, 2, 3, 4, 7, 8]  # the first two of each location
    assert plot_fit_poses(groups, 4, 4).tolist() == [0, 1, 3, 7]  # one of each
    assert plot_fit_poses(groups, 4, 2).tolist() == [0, 7]  # fewer than the locations: spread over them


@pytest.mark.timeout(120)
def test_the_report_warns_of_repeated_identical_readings(tmp_path, true_arm, lm_report):
    from support import simulated_records

    from daq.nightly.compare import OtherMethods
    from daq.nightly.publish import build_report
    from daq.settings import Settings

    path = tmp_path / "repeats.sqlite"
    records = simulated_records(true_arm, 24, seed=1)
    with open_store(path) as store:
        store.poses.import_records(records + [records[0]] * 3)  # one reading stored four times
        cal = store.calibrations.get(calibrate_and_promote(store, STATION).calibration_id)
        build_report(store, cal, Settings(db=path), tmp_path / "rep", OtherMethods(fit_missing=False))
    page = (tmp_path / "rep" / "index.html").read_text(encoding="utf-8")
    assert "3 of the 27 poses repeat an identical reading" in page and "only 24 distinct readings" in page
    assert "<li>poses: 27 (24 distinct readings) at 24 locations" in page
    clean, _ = lm_report  # the module's report: the same 24 poses (pose_db's), none repeated
    assert "repeat an identical reading" not in (clean / "index.html").read_text(encoding="utf-8")
