"""``armcal check``: five plate holes against control limits from the station's own checks."""

import json

import numpy as np
import pytest

from calibrate.params import ZERO
from calibrate.simulate import capture_plan, perturbed_arm, simulate_poses
from calibrate.station import StationConfig
from daq.cli import main
from daq.nightly.check import check_locations
from daq.nightly.run import calibrate_and_promote
from daq.store.storage import PoseRecord, open_store

STATION = StationConfig()


def _check_session(store, true, seed, jitter=0.2):
    plan = [(h, z, "up") for h, z in check_locations(STATION)]
    counts, targets = simulate_poses(true, STATION, plan, np.random.default_rng(seed), jitter)
    store.poses.import_records([PoseRecord(hole=h, height_mm=z, elbow=e, x_m=t[0], y_m=t[1], z_m=t[2], count1=int(c[0]),
                                   count2=int(c[1]), count3=int(c[2]), purpose="verification")
                        for (h, z, e), c, t in zip(plan, counts, targets)])


@pytest.fixture(scope="module")
def station(tmp_path_factory):
    true = perturbed_arm(STATION, np.random.default_rng(31))
    path = tmp_path_factory.mktemp("check") / "station.sqlite"
    rng = np.random.default_rng(2)
    plan = capture_plan(STATION, 36, rng)
    counts, targets = simulate_poses(true, STATION, plan, rng)
    with open_store(path) as store:
        store.poses.import_records([PoseRecord(hole=h, height_mm=z, elbow=e, x_m=t[0], y_m=t[1], z_m=t[2],
                                       count1=int(c[0]), count2=int(c[1]), count3=int(c[2]))
                            for (h, z, e), c, t in zip(plan, counts, targets)])
        assert calibrate_and_promote(store, STATION).promoted
    return path, true


def _check(path, capsys, *extra):
    code = main(["check", "--db", str(path), "--json", *extra])
    out, err = capsys.readouterr()
    return code, (json.loads(out) if out else None), err


def test_the_locations_are_the_corners_across_heights_and_the_centre():
    assert check_locations(STATION) == [("A1", 0.0), ("J15", 80.0), ("J1", 80.0), ("A15", 0.0), ("E8", 40.0)]


@pytest.mark.timeout(60)
def test_five_checks_set_the_limits_and_a_moved_zero_is_out_of_control(station, capsys):
    path, true = station
    code, _, err = _check(path, capsys)
    assert code == 2 and "no session holds verification poses at 3 of the check locations" in err
    values = []
    for k in range(6):
        with open_store(path) as store:
            _check_session(store, true, 100 + k)
        code, out, err = _check(path, capsys)
        assert code == 0 and out["format"] == 1 and out["n_points"] == 5 and err == ""
        values.append(out["value_mm"])
        assert out["verdict"]["limits"] is (k >= 5)
    assert out["verdict"]["in_control"] and out["verdict"]["lcl_mm"] < out["value_mm"] < out["verdict"]["ucl_mm"]
    moved = true.copy()
    moved[ZERO.start + 1] += 1.5  # an encoder knocked: every length through joint 2 changes
    with open_store(path) as store:
        _check_session(store, moved, 200)
    code, out, err = _check(path, capsys, "--by", "Ana Lima")
    assert code == 9 and not out["verdict"]["in_control"] and out["verdict"]["rule"].startswith("Shewhart")
    assert out["by"] == "Ana Lima"
    assert err.startswith("armcal check: OUT OF CONTROL: interim check ") and len(err.strip().splitlines()) == 1
    with open_store(path) as store:
        checks = store.checks.rows()
        assert [c.in_control for c in checks] == [True] * 6 + [False]
        assert checks[-1].result["by"] == "Ana Lima" and checks[0].result["by"]  # stored with it; a login by default
        assert [c.value_mm for c in checks[:6]] == pytest.approx(values)
    # an earlier, good session judged again: in the Shewhart limits, but the EWMA remembers the knock
    code, out, _ = _check(path, capsys, "--session", "3")
    assert out["session_id"] == 3 and out["value_mm"] == pytest.approx(values[1])
    assert code == 9 and out["verdict"]["rule"] == "EWMA: a sustained shift"


def test_the_chart_the_note_and_the_banner_of_checks_out_of_control():
    from calibrate.control import chart_series
    from daq.nightly.conformity_pages import banner_html, checks_html, plot_checks
    from daq.nightly.figures import png

    values = [1.0, 1.2, 1.1, 0.9, 1.0, 1.05, 3.0]
    checks = [(f"2026-12-{10 + k:02d}T09:00:00Z", v) for k, v in enumerate(chart_series(values))]
    page = checks_html(checks, "<img>")
    assert "NOTE: 1 of 7 interim checks were out of control: 2026-12-16: check value 3.000 mm, OUT OF CONTROL" in page
    assert checks_html([], "") .count("No interim check") == 1
    assert checks_html(checks[:6], "").count("every one in control") == 1
    assert png(plot_checks(checks))[:8] == b"\x89PNG\r\n\x1a\n"
    # the next calibration's certificate notes the checks of the one it replaced that were out of control
    after = checks_html([], "", ["check 7 on 2026-12-16: ..."], "calibration 1")
    assert "NOTE: interim checks of the calibration this one replaced (calibration 1) were out of control" in after
    assert banner_html([]) == "" and "OUT OF CONTROL: check 7" in banner_html(["check 7 on 2026-12-16: ..."])
    # the bar's checks: a section and a chart of their own on the certificate
    assert "<h2>Interim checks with the bar</h2>" in checks_html(checks, "", title="Interim checks with the bar")


BAR_CONFIG = '[[artefacts]]\nname = "bar-200"\nlength_mm = 200.0\nU_mm = 0.002\n'


def _bar_session(store, true, seed, positions=("P1", "P2", "P4"), jitter=0.2):
    """The bar's two ends in each of ``positions``, one session."""
    from calibrate.artefact import end_points_m, position
    from calibrate.simulate import simulate_bar_seatings

    plan = [(p, e, "up") for p in positions for e in "AB"]
    counts = simulate_bar_seatings(true, STATION, 200.0, plan, np.random.default_rng(seed), jitter)
    ends = {p: end_points_m(STATION, position(p), 200.0) for p in positions}
    store.poses.import_records([PoseRecord(hole=None, height_mm=None, elbow=el, x_m=ends[p]["AB".index(e)][0],
                                   y_m=ends[p]["AB".index(e)][1], z_m=ends[p]["AB".index(e)][2],
                                   count1=int(c[0]), count2=int(c[1]), count3=int(c[2]), purpose="verification",
                                   artefact="bar-200", artefact_position=p, artefact_end=e)
                        for (p, e, el), c in zip(plan, counts)])


@pytest.mark.timeout(60)
def test_the_bar_in_three_positions_is_a_check_of_its_own_under_the_same_limits(station, capsys, tmp_path):
    import shutil

    path, true = station
    db = tmp_path / "bar.sqlite"
    shutil.copy(path, db)
    config = tmp_path / "armcal.toml"
    config.write_text(BAR_CONFIG)
    bar = ["--config", str(config), "--bar", "bar-200"]
    code, _, err = _check(db, capsys, "--config", str(config), "--bar", "bar-9")
    assert code == 2 and "no artefact 'bar-9': bar-200" in err
    for session in (("P1", "P2"), ("P1", "P3", "P5")):  # too few, and three positions not the check's
        with open_store(db) as store:
            _bar_session(store, true, 300, positions=session)
        code, _, err = _check(db, capsys, *bar)
        assert code == 2 and "no session holds both ends of bar-200 in 3 positions (the check's are P1, P2, P4)" in err
    for k in range(5):  # the first five set the bar's limits (the plate's checks do not take part)
        with open_store(db) as store:  # the last a whole bar test: the check takes its three positions alone
            _bar_session(store, true, 310 + k, positions=("P1", "P2", "P3", "P4", "P5", "P6", "P7") if k == 4
                         else ("P1", "P2", "P4"))
        code, out, err = _check(db, capsys, *bar)
        assert code == 0 and out["kind"] == "bar" and out["n_points"] == 6 and err == ""
        assert out["locations"] == ["bar-200 in P1", "bar-200 in P2", "bar-200 in P4"]
        assert not out["verdict"]["limits"] and out["verdict"]["n_history"] == k
    moved = true.copy()
    moved[ZERO.start + 1] += 1.5  # an encoder knocked: the bar's lengths change with joint 2
    with open_store(db) as store:
        _bar_session(store, moved, 400)
    code, out, err = _check(db, capsys, *bar)
    assert code == 9 and out["verdict"]["limits"] and not out["verdict"]["in_control"]
    assert err.startswith("armcal check: OUT OF CONTROL: interim check ") and "(the bar)" in err
    with open_store(db) as store:
        from daq.nightly.check import chart_of, out_of_control_since

        active = store.calibrations.active()
        plate = [c for c in store.checks.rows() if c.kind == "plate"]  # the plate's own chart is untouched
        assert len(chart_of(store, active.id, "bar")) == 6 and len(chart_of(store, active.id)) == len(plate)
        # the banner's and the next certificate's lines: the bar's check with the plate's
        assert len(out_of_control_since(store, active.id)) == 1 + sum(not c.in_control for c in plate)
        # the certificate: the bar's checks in a section and a chart of their own, beside the plate's
        from calibrate.mpe import VerificationConfig
        from daq.nightly.certificate import (
            certificate_plots,
            gather_certificate,
            render_certificate,
        )
        from daq.nightly.conformity_pages import BAR_CHECKS_PLOT

        cert = gather_certificate(store, active, STATION, VerificationConfig(), issue=False)
        assert len(cert.bar_checks) == 6 and len(cert.checks) == len(plate)
        assert BAR_CHECKS_PLOT in certificate_plots(cert, STATION, lambda fig: b"")
        summary = render_certificate(cert, {}, lambda png: "")["summary"]
        assert "<h2>Interim checks with the bar</h2>" in summary
