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
    code, out, err = _check(path, capsys)
    assert code == 9 and not out["verdict"]["in_control"] and out["verdict"]["rule"].startswith("Shewhart")
    assert err.startswith("armcal check: OUT OF CONTROL: interim check ") and len(err.strip().splitlines()) == 1
    with open_store(path) as store:
        checks = store.checks.rows()
        assert [c.in_control for c in checks] == [True] * 6 + [False]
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
