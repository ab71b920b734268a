"""``armcal import``, ``calibrate`` and ``predict``, driven as a user would."""

import csv
import io
import json
import os
import subprocess

import numpy as np
import pytest
from support import armcal_here

from calibrate.kinematics import tip_from_counts_m
from calibrate.params import PARAM_NAMES, nominal_vector
from calibrate.simulate import capture_plan, perturbed_arm, simulate_poses
from calibrate.station import StationConfig
from daq.cli import main
from daq.store.record import CalibrationRecord, FitRecord
from daq.store.storage import PoseRecord, open_store
from daq.store.tables import FittedValues

STATION = StationConfig()
HEADER = "count1,count2,count3,hole,height_mm,elbow,note"


def _simulated(n: int, seed: int = 1):
    rng = np.random.default_rng(seed)
    true = perturbed_arm(STATION, rng)
    plan = capture_plan(STATION, n, rng)
    counts, targets = simulate_poses(true, STATION, plan, rng)
    return true, plan, counts, targets


def _tag_csv(path, plan, counts):
    lines = [HEADER] + [
        f"{c[0]},{c[1]},{c[2]},{hole},{height:g},{elbow},pose {i}"
        for i, ((hole, height, elbow), c) in enumerate(zip(plan, counts))
    ]
    path.write_text("\n".join(lines) + "\n")
    return path


def _run(capsys, *argv):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def _armcal(*argv, env=None, timeout=120):
    return subprocess.run(
        ["armcal", *[str(a) for a in argv]], capture_output=True, text=True, timeout=timeout,
        env={**os.environ, **(env or {})},
    )


@pytest.fixture
def sim():
    return _simulated(24)


# ------------------------------------------------------------------ import


def test_import_plate_tags_stores_every_row(tmp_path, capsys, sim):
    _, plan, counts, targets = sim
    db = tmp_path / "db.sqlite"
    rc, out, err = _run(capsys, "import", "--db", db, "--operator", "ann", _tag_csv(tmp_path / "p.csv", plan, counts))
    assert rc == 0 and err == ""
    assert "imported 24 poses" in out and "24 poses stored" in out
    with open_store(db) as s:
        poses = s.poses.rows()
        session = s.sessions.get(poses[0].session_id)
    assert session.source == "import" and session.operator == "ann"
    assert StationConfig.model_validate_json(session.station_json) == STATION
    assert [p.counts for p in poses] == [tuple(int(v) for v in c) for c in counts]
    assert np.allclose([p.position_m for p in poses], targets)
    assert [(p.hole, p.height_mm, p.elbow) for p in poses] == [(h, z, e) for h, z, e in plan]
    assert poses[3].note == "pose 3" and poses[0].word1 is None
    assert poses[0].angle1_deg == pytest.approx(-180.0 + (counts[0][0] + 0.5) * 360 / 1024)  # bin centre
    # a second import adds to the total
    rc, out, _ = _run(capsys, "import", "--db", db, _tag_csv(tmp_path / "q.csv", plan[:2], counts[:2]))
    assert rc == 0 and "imported 2 poses" in out and "26 poses stored" in out


def test_import_xyz_columns(tmp_path, capsys):
    path = tmp_path / "xyz.csv"
    path.write_text("x_m,y_m,z_m,count1,count2,count3,elbow\n-0.1,0.02,0.04,1,2,3,down\n-0.2,0.0,0,4,5,6,\n")
    db = tmp_path / "db.sqlite"
    assert _run(capsys, "import", "--db", db, path)[0] == 0
    with open_store(db) as s:
        poses = s.poses.rows()
    assert [p.position_m for p in poses] == [(-0.1, 0.02, 0.04), (-0.2, 0.0, 0.0)]
    assert [p.elbow for p in poses] == ["down", None] and poses[0].hole is None


def test_import_uses_armcal_db_from_the_environment(tmp_path, capsys, monkeypatch, sim):
    _, plan, counts, _ = sim
    db = tmp_path / "env" / "db.sqlite"
    monkeypatch.setenv("ARMCAL_DB", str(db))
    assert _run(capsys, "import", _tag_csv(tmp_path / "p.csv", plan[:5], counts[:5]))[0] == 0
    with open_store(db) as s:
        assert s.poses.count() == 5


GOOD = "512,600,700,C7,40,up,ok"


@pytest.mark.parametrize(
    "body,line,fragment",
    [
        (f"{HEADER}\n{GOOD}\n512,600,1024,C7,40,up,x\n", 3, "count3 1024 is outside 0..1023"),
        (f"{HEADER}\n-1,600,700,C7,40,up,x\n", 2, "count1 -1 is outside"),
        (f"{HEADER}\n{GOOD}\n{GOOD}\n1,2,3,K7,40,up,x\n", 4, "not on the plate"),
        (f"{HEADER}\n1,2,3,C7,20,up,x\n", 2, "not a plate height"),
        (f"{HEADER}\n1,two,3,C7,40,up,x\n", 2, "count2 'two' is not a whole number"),
        (f"{HEADER}\n1,2,3,C7,forty,up,x\n", 2, "height_mm 'forty' is not a number"),
        (f"{HEADER}\n{GOOD}\n1,2\n", 3, "has 2 fields"),
        (f"{HEADER}\n1,2,3,C7,40,sideways,x\n", 2, "elbow"),
        (f"{HEADER}\n\n{GOOD}\n1,2,3,,,up,x\n", 4, "hole is empty"),
        ("count1,count2,hole,height_mm\n1,2,C7,40\n", 1, "missing column count3"),
        ("count1,count2,count3,hole\n1,2,3,C7\n", 1, "either hole,height_mm or x_m,y_m,z_m"),
    ],
)
def test_a_bad_row_imports_nothing(tmp_path, capsys, body, line, fragment):
    db = tmp_path / "db.sqlite"
    with open_store(db) as s:
        s.poses.add(PoseRecord(x_m=0, y_m=0, z_m=0, count1=1, count2=2, count3=3))
    path = tmp_path / "bad.csv"
    path.write_text(body)
    rc, out, err = _run(capsys, "import", "--db", db, path)
    msg = _one_line(err)
    assert rc == 2 and out == ""
    assert f"line {line}:" in msg and fragment in msg
    if line > 1:
        assert "nothing was imported" in msg
    with open_store(db) as s:
        assert s.poses.count(include_excluded=True) == 1 and len(s.sessions.rows()) == 0


@pytest.mark.parametrize("body,fragment", [("", "is empty"), ("  \n", "is empty"), (f"{HEADER}\n", "no rows")])
def test_empty_file_is_refused(tmp_path, capsys, body, fragment):
    path = tmp_path / "empty.csv"
    path.write_text(body)
    rc, _out, err = _run(capsys, "import", "--db", tmp_path / "db.sqlite", path)
    assert rc == 2 and fragment in _one_line(err)
    assert not (tmp_path / "db.sqlite").exists()


def test_missing_file_is_one_line(tmp_path, capsys):
    rc, _, err = _run(capsys, "import", "--db", tmp_path / "db.sqlite", tmp_path / "nope.csv")
    assert rc == 2 and "does not exist" in _one_line(err)


def test_database_that_is_a_directory_is_one_line(tmp_path, capsys, sim):
    _, plan, counts, _ = sim
    rc, _, err = _run(capsys, "import", "--db", tmp_path, _tag_csv(tmp_path / "p.csv", plan, counts))
    assert rc == 4 and "is a directory" in _one_line(err)


@pytest.mark.timeout(120)
def test_import_through_the_console_script(tmp_path, sim):
    _, plan, counts, _ = sim
    db = tmp_path / "db.sqlite"
    good = _tag_csv(tmp_path / "p.csv", plan, counts)
    r = _armcal("import", "--db", db, good)
    assert r.returncode == 0 and "imported 24 poses" in r.stdout and r.stderr == ""
    bad = tmp_path / "bad.csv"
    bad.write_text(f"{HEADER}\n{GOOD}\n1,2,3,Z9,40,up,x\n")
    r = _armcal("import", "--db", db, bad)
    assert r.returncode == 2 and r.stdout == ""
    assert "line 3" in _one_line(r.stderr) and r.stderr.startswith("armcal import: error:")
    with open_store(db) as s:
        assert s.poses.count() == 24


# ----------------------------------------------------------------- predict


def _counts_csv(path, counts, extra_xyz=None):
    lines = ["id,count1,count2,count3" + (",x_m,y_m,z_m" if extra_xyz is not None else "")]
    for i, c in enumerate(counts):
        tail = "," + ",".join(f"{v:g}" for v in extra_xyz[i]) if extra_xyz is not None else ""
        lines.append(f"p{i},{c[0]},{c[1]},{c[2]}{tail}")
    path.write_text("\n".join(lines) + "\n")
    return path


def _read_out(out):
    rows = list(csv.DictReader(io.StringIO(out)))
    xyz = np.array([[float(r[c]) for c in ("x_m", "y_m", "z_m")] for r in rows])
    return rows, xyz


def test_predict_nominal_needs_no_database(tmp_path, capsys, sim):
    _, _, counts, _ = sim
    rc, out, err = _run(capsys, "predict", "--nominal", "--db", tmp_path / "none.sqlite",
                        "--csv", _counts_csv(tmp_path / "c.csv", counts))
    assert rc == 0 and err == ""
    rows, xyz = _read_out(out)
    assert list(rows[0]) == ["id", "count1", "count2", "count3", "x_m", "y_m", "z_m"]
    assert [r["id"] for r in rows] == [f"p{i}" for i in range(len(counts))]
    assert np.allclose(xyz, tip_from_counts_m(nominal_vector(STATION), counts), atol=1e-9)
    assert not (tmp_path / "none.sqlite").exists()


def test_predict_uncertainty_nominal_is_the_prior_and_covers_the_real_error(tmp_path, capsys, sim):
    _true, _, counts, targets = sim
    path = _counts_csv(tmp_path / "c.csv", counts, extra_xyz=targets)
    rc, out, err = _run(capsys, "predict", "--nominal", "--uncertainty", "--csv", path)
    assert rc == 0 and err == ""
    rows, xyz = _read_out(out)
    assert list(rows[0])[-6:] == ["x_m", "y_m", "z_m", "ux_m", "uy_m", "uz_m"]
    u = np.array([[float(r[c]) for c in ("ux_m", "uy_m", "uz_m")] for r in rows])
    assert np.all(u > 0)
    # the nominal arm's ± comes from the station's tolerances: it covers its real error
    assert np.mean(np.abs(xyz - targets) < 1.96 * u) >= 0.95
    # quantisation alone (the ± before) is far smaller
    from calibrate.arm import ArmModel
    q = ArmModel.nominal(STATION).tip_uncertainty_m(counts, None)
    assert np.all(u > 3 * q)


def test_predict_uncertainty_with_a_calibration_uses_its_covariance(imported_db, capsys, tmp_path):
    rc, out, _ = _run(capsys, "calibrate", "--db", imported_db, "--json")
    assert rc == 0
    with open_store(imported_db) as s:
        poses = s.poses.rows()
    counts = np.array([p.counts for p in poses])
    targets = np.array([p.position_m for p in poses])
    path = _counts_csv(tmp_path / "c.csv", counts)
    rc, out, _ = _run(capsys, "predict", "--db", imported_db, "--uncertainty", "--csv", path)
    assert rc == 0
    rows, xyz = _read_out(out)
    u = np.array([[float(r[c]) for c in ("ux_m", "uy_m", "uz_m")] for r in rows])
    rc, out, _ = _run(capsys, "predict", "--nominal", "--uncertainty", "--csv", path)
    u_nominal = np.array([[float(r[c]) for c in ("ux_m", "uy_m", "uz_m")] for r in _read_out(out)[0]])
    assert np.all(u < u_nominal) and np.all(u < 2e-3)  # calibrated: about the quantisation
    assert np.mean(np.abs(xyz - targets) < 1.96 * u) >= 0.85


def _store_calibration(db, values, activate=True):
    with open_store(db) as s:
        return s.calibrations.add(CalibrationRecord(fit=FitRecord(sum_rms_estimated_m=0.001)),
            FittedValues(values, [], method="lm", param_set="full"), activate=activate, reason="test")


def test_predict_uses_the_active_calibration_or_the_one_named(tmp_path, capsys, sim):
    true, _, counts, targets = sim
    db = tmp_path / "db.sqlite"
    wrong = nominal_vector(STATION).copy()
    wrong[4] += 0.01  # a0 off by 10 mm
    c_wrong = _store_calibration(db, wrong)
    c_true = _store_calibration(db, true)
    path = _counts_csv(tmp_path / "c.csv", counts, extra_xyz=targets)
    rc, out, _ = _run(capsys, "predict", "--db", db, "--csv", path)
    assert rc == 0
    rows, xyz = _read_out(out)
    assert np.allclose(xyz, tip_from_counts_m(true, counts), atol=1e-9)
    assert float(rows[0]["given_x_m"]) == pytest.approx(targets[0][0])
    # the true arm predicts the plate holes to within the 10-bit quantisation (a few mm)
    err_true = np.linalg.norm(xyz - targets, axis=1)
    assert err_true.max() < 5e-3
    rc, out, _ = _run(capsys, "predict", "--db", db, "--csv", path, "--calibration", c_wrong)
    assert rc == 0
    assert np.allclose(_read_out(out)[1], tip_from_counts_m(wrong, counts), atol=1e-9)
    assert c_true != c_wrong


def test_predict_without_active_calibration_is_one_line(tmp_path, capsys, sim):
    _, _, counts, _ = sim
    db = tmp_path / "db.sqlite"
    _store_calibration(db, nominal_vector(STATION), activate=False)
    path = _counts_csv(tmp_path / "c.csv", counts)
    rc, out, err = _run(capsys, "predict", "--db", db, "--csv", path)
    assert rc == 2 and out == "" and "--nominal" in _one_line(err)
    rc, out, err = _run(capsys, "predict", "--db", db, "--csv", path, "--calibration", 42)
    assert rc == 2 and out == "" and "no calibration with id 42" in _one_line(err)
    rc, out, err = _run(capsys, "predict", "--db", tmp_path / "missing.sqlite", "--csv", path)
    assert rc == 4 and out == "" and "does not exist" in _one_line(err)
    assert not (tmp_path / "missing.sqlite").exists()


def test_predict_bad_row_writes_nothing(tmp_path, capsys):
    path = tmp_path / "c.csv"
    path.write_text("count1,count2,count3\n1,2,3\n4,5,6\n7,8,2000\n")
    rc, out, err = _run(capsys, "predict", "--nominal", "--csv", path)
    assert rc == 2 and out == "" and "line 4" in _one_line(err)
    path.write_text("count1,count3\n1,2\n")
    rc, out, err = _run(capsys, "predict", "--nominal", "--csv", path)
    assert rc == 2 and out == "" and "missing column count2" in _one_line(err)


@pytest.mark.timeout(120)
def test_predict_through_the_console_script(tmp_path, sim):
    _, _, counts, _ = sim
    path = _counts_csv(tmp_path / "c.csv", counts[:3])
    r = _armcal("predict", "--nominal", "--csv", path)
    assert r.returncode == 0 and r.stderr == ""
    assert np.allclose(_read_out(r.stdout)[1], tip_from_counts_m(nominal_vector(STATION), counts[:3]), atol=1e-9)
    r = _armcal("predict", "--db", tmp_path / "nothing.sqlite", "--csv", path)
    assert r.returncode == 4 and r.stdout == "" and "does not exist" in _one_line(r.stderr)


# --------------------------------------------------------------- calibrate

CONTRACT_KEYS = {
    "method", "params", "n_poses", "rms_nominal_m", "rms_estimated_m", "sum_rms_nominal_m",
    "sum_rms_estimated_m", "improvement_pct", "sum_improvement_pct", "holdout_sum_rms_m",
    "iterations", "evaluations", "elapsed_s", "final_cost", "calibration_id", "promoted", "parameters",
}


@pytest.fixture
def imported_db(tmp_path, capsys):
    _, plan, counts, _ = _simulated(30, seed=7)
    db = tmp_path / "db.sqlite"
    assert _run(capsys, "import", "--db", db, _tag_csv(tmp_path / "p.csv", plan, counts))[0] == 0
    return db


def test_calibrate_refuses_too_few_poses(tmp_path, capsys, sim):
    _, plan, counts, _ = sim
    db = tmp_path / "db.sqlite"
    _run(capsys, "import", "--db", db, _tag_csv(tmp_path / "p.csv", plan[:3], counts[:3]))
    rc, out, err = _run(capsys, "calibrate", "--db", db)
    msg = _one_line(err)
    assert rc == 3 and out == "" and "3 poses" in msg and "at least 4" in msg
    with open_store(db) as s:
        assert s.calibrations.rows() == []


@pytest.mark.parametrize(
    "argv,code,fragment",
    [
        (["--method", "newton"], 2, "unknown method 'newton'"),
        (["--params", "paper9"], 2, "unknown parameter set 'paper9'"),
    ],
)
def test_calibrate_bad_option_is_one_line(imported_db, capsys, argv, code, fragment):
    rc, out, err = _run(capsys, "calibrate", "--db", imported_db, *argv)
    assert rc == code and out == "" and fragment in _one_line(err)


def test_calibrate_missing_database_is_not_created(tmp_path, capsys):
    rc, _, err = _run(capsys, "calibrate", "--db", tmp_path / "none.sqlite")
    assert rc == 4 and "does not exist" in _one_line(err)
    assert not (tmp_path / "none.sqlite").exists()


def test_calibrate_json_stores_and_activates(imported_db, capsys):
    with open_store(imported_db) as s:
        ids = [p.id for p in s.poses.rows()]
        s.poses.exclude(ids[5], "test: wrong hole")
    rc, out, err = _run(capsys, "calibrate", "--db", imported_db, "--json")
    # stdout is the JSON object; stderr is the one summary line for the journal
    assert rc == 0 and _one_line(err).startswith("armcal calibrate: calibration ")
    result = json.loads(out)
    assert set(result) >= CONTRACT_KEYS
    assert result["method"] == "lm" and result["params"] == "full" and result["n_poses"] == 29
    assert len(result["rms_nominal_m"]) == 3 and len(result["improvement_pct"]) == 3
    assert result["sum_rms_estimated_m"] < result["sum_rms_nominal_m"]
    assert result["holdout_sum_rms_m"] is not None
    assert result["holdout_sum_rms_m"] < result["sum_rms_nominal_m"]
    assert set(result["parameters"]) == set(PARAM_NAMES)
    for p in result["parameters"].values():
        assert {"value", "nominal", "std", "unit", "identified"} <= set(p)
        assert 0.0 <= p["data_fraction"] <= 1.0
    assert result["optimality_gap"] < 1e-3 and result["converged"] is True
    assert set(result["volume_uncertainty_mm"]) == {"max", "mean", "max_k2"}  # 1 sigma, and the k = 2 bound
    assert result["volume_uncertainty_mm"]["max_k2"] > 0
    assert 0 < result["volume_uncertainty_mm"]["mean"] <= result["volume_uncertainty_mm"]["max"]
    # covariance: rows and columns in the order of `parameters`, units of each value (deg, m)
    cov = np.array(result["covariance"])
    assert list(result["parameters"]) == list(PARAM_NAMES) and cov.shape == (15, 15)
    std = np.array([p["std"] if p["std"] is not None else 0.0 for p in result["parameters"].values()])
    np.testing.assert_allclose(np.sqrt(np.diag(cov)), std, rtol=1e-9)
    assert result["promoted"] is True
    with open_store(imported_db) as s:
        cal = s.calibrations.active()
        assert cal.id == result["calibration_id"] and cal.method == "lm" and cal.param_set == "full"
        assert list(cal.pose_ids) == [i for i in ids if i != ids[5]]
        assert cal.values == pytest.approx([result["parameters"][n]["value"] for n in PARAM_NAMES])
        assert cal.record.fit.sum_rms_estimated_m == result["sum_rms_estimated_m"]
        assert cal.reason == result["promotion_reason"] and str(cal.record.decision.code) == result["promotion_code"]
    # a second calibration (a swarm method, polished: converged whatever the swarm's luck
    # at this seed) on the same poses is stored; its held-out error cannot beat the active
    # fit's error on its own poses, so it is kept aside, and the decision says so
    rc, out, _ = _run(capsys, "calibrate", "--db", imported_db, "--json", "--method", "pso", "--seed", 3,
                      "--polish")
    second = json.loads(out)
    assert rc == 0 and second["method"] == "pso" and second["calibration_id"] != result["calibration_id"]
    assert second["converged"] is True and second["promoted"] is False and second["promotion_code"] == "not_better"
    assert second["promotion_reason"].startswith("not promoted: held-out ΣRMS")
    assert f"is not better than active calibration {result['calibration_id']}'s" in second["promotion_reason"]
    with open_store(imported_db) as s:
        assert s.calibrations.active().id == result["calibration_id"] and len(s.calibrations.rows()) == 2
        assert s.calibrations.get(second["calibration_id"]).seed == 3
    # the operator can insist
    rc, out, _ = _run(capsys, "calibrate", "--db", imported_db, "--json", "--method", "pso", "--seed", 3,
                      "--polish", "--promote", "always")
    third = json.loads(out)
    assert rc == 0 and third["promoted"] is True
    with open_store(imported_db) as s:
        assert s.calibrations.active().id == third["calibration_id"]


def test_calibrate_text_report_reads_like_the_paper(imported_db, capsys):
    rc, out, err = _run(capsys, "calibrate", "--db", imported_db, "--params", "paper12", "--promote", "never")
    # paper12 holds the encoder zeros at nominal: the poses do not fit that model, and an improbable
    # χ² exits 3 and names its cause even when promotion was not asked for
    assert rc == 3 and _one_line(err).startswith("armcal calibrate: calibration ") and "cause model" in err
    for fragment in ("RMS x (mm)", "RMS y (mm)", "RMS z (mm)", "ΣRMS (mm)", "held-out ΣRMS", "iterations",
                     "final cost", "std error", "identified", "paper12", "working volume", "optimality gap",
                     "from data"):
        assert fragment in out
    table = [line.split()[0] for line in out.splitlines() if line.split()[:1] and line.split()[0] in PARAM_NAMES]
    assert table == list(PARAM_NAMES)


@pytest.mark.timeout(120)
def test_calibrate_through_the_console_script(imported_db, tmp_path, sim):
    r = _armcal("calibrate", "--db", imported_db, "--json")
    assert r.returncode == 0, r.stderr
    result = json.loads(r.stdout)
    assert set(result) >= CONTRACT_KEYS
    # the stored calibration is then the one predict uses
    _, _, counts, _ = sim
    path = _counts_csv(tmp_path / "c.csv", counts[:4])
    p = _armcal("predict", "--db", imported_db, "--csv", path)
    values = np.array([result["parameters"][n]["value"] for n in PARAM_NAMES])
    assert np.allclose(_read_out(p.stdout)[1], tip_from_counts_m(values, counts[:4]), atol=1e-9)
    empty = tmp_path / "empty.sqlite"
    open_store(empty).close()
    r = _armcal("calibrate", "--db", empty)
    assert r.returncode == 3 and r.stdout == "" and "0 poses" in _one_line(r.stderr)


def test_station_and_database_come_from_the_config_file(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("ARMCAL_DB", raising=False)
    db = tmp_path / "from-config.sqlite"
    config = tmp_path / "armcal.toml"
    config.write_text(f'[armcal]\ndb = "{db}"\n\n[station.plate]\nheights_mm = [0, 20]\n')
    path = tmp_path / "p.csv"
    path.write_text(f"{HEADER}\n1,2,3,C7,20,up,raised on a 20 mm block\n")
    # 20 mm is not a height of the default plate ...
    rc, _, err = _run(capsys, "import", "--db", tmp_path / "other.sqlite", path)
    assert rc == 2 and "not a plate height" in _one_line(err)
    # ... but is one of the configured plate, and the database is the configured one
    rc, out, err = _run(capsys, "import", "--config", config, path)
    assert rc == 0 and str(db) in out
    with open_store(db) as s:
        assert s.poses.rows()[0].z_m == pytest.approx(0.020)


@pytest.mark.timeout(120)
@pytest.mark.parametrize(
    "argv,fragment",
    [
        (["import"], "required: FILE.csv"),
        (["calibrate", "--seed", "x"], "is not a whole number"),
        (["predict", "--nominal", "--calibration", "3", "--csv", "c.csv"], "not allowed with"),
        # the same for every command, nested ones and the top level included
        (["activate", "abc"], "is not a whole number"),
        (["sim-ctl", "pose"], "required: hole"),
        (["frob"], "invalid choice"),
    ],
)
def test_usage_errors_are_one_line(argv, fragment):
    from support import armcal_here

    r = armcal_here(*argv)  # main() as the console script runs it (the script itself: the tests above)
    assert r.returncode == 2 and r.stdout == ""
    line = _one_line(r.stderr)
    assert fragment in line and "--help" in line


def test_the_same_file_is_not_imported_twice_by_mistake(tmp_path, capsys, sim):
    _, plan, counts, _ = sim
    db = tmp_path / "db.sqlite"
    path = _tag_csv(tmp_path / "p.csv", plan, counts)
    assert _run(capsys, "import", "--db", db, path)[0] == 0
    rc, out, err = _run(capsys, "import", "--db", db, path)
    assert rc == 2 and out == "" and "already imported" in _one_line(err) and "--again" in err
    with open_store(db) as s:
        assert s.poses.count() == 24
    rc, out, _ = _run(capsys, "import", "--db", db, path, "--again")
    assert rc == 0 and "48 poses stored" in out
    with open_store(db) as s:
        assert [x.source_file for x in s.sessions.rows()] == [str(path)] * 2


def test_the_same_rows_under_another_name_line_ending_or_order_are_refused(tmp_path, capsys, sim):
    _, plan, counts, _ = sim
    db = tmp_path / "db.sqlite"
    path = _tag_csv(tmp_path / "p.csv", plan, counts)
    assert _run(capsys, "import", "--db", db, path)[0] == 0
    header, *rows = path.read_text().splitlines()
    crlf = tmp_path / "renamed.csv"
    crlf.write_bytes(("\r\n".join([header, *reversed(rows)]) + "\r\n").encode())
    rc, out, err = _run(capsys, "import", "--db", db, crlf)
    line = _one_line(err)
    assert rc == 2 and out == "" and "already imported from" in line and str(path) in line and "--again" in line
    with open_store(db) as s:
        assert s.poses.count() == 24 and len(s.sessions.rows()) == 1
    rc, _, err = _run(capsys, "import", "--db", db, "--verify", crlf)  # as verification poses: the same readings
    assert rc == 2 and "already imported from" in _one_line(err)
    changed = tmp_path / "changed.csv"  # one reading differs: new poses, imported
    first = rows[0].split(",")
    count_col = header.split(",").index("count1")
    first[count_col] = str(int(first[count_col]) + 1)
    changed.write_text("\n".join([header, ",".join(first), *rows[1:]]) + "\n")
    assert _run(capsys, "import", "--db", db, changed)[0] == 0
    rc, out, _ = _run(capsys, "import", "--db", db, crlf, "--again")
    assert rc == 0 and "72 poses stored" in out


def test_check_reads_the_file_and_writes_nothing(tmp_path, capsys, sim):
    _, plan, counts, _ = sim
    db = tmp_path / "db.sqlite"
    rc, out, err = _run(capsys, "import", "--db", db, "--check", _tag_csv(tmp_path / "p.csv", plan, counts))
    assert rc == 0 and "24 poses would be imported" in out and err == ""
    assert not db.exists()


def test_the_cli_offers_exactly_the_fit_methods():
    from calibrate.fit import METHODS as FIT_METHODS
    from daq.cli.data_cmds import METHODS

    assert METHODS == FIT_METHODS


@pytest.mark.parametrize("command", [["import", "p.csv"], ["calibrate"], ["predict", "--nominal", "--csv", "c.csv"]])
@pytest.mark.parametrize(
    "toml,field",
    [("[station.arm]\na0_m = 'long'\n", "station.arm.a0_m"),
     ("[station.plate]\ncolumns = ''\n", "station.plate.columns"),
     ("[station.encoders]\nsigns = [1, 2, 1]\n", "station.encoders.signs")],
)
def test_a_bad_config_file_is_one_line_naming_the_field(tmp_path, capsys, monkeypatch, command, toml, field):
    from calibrate.errors import ConfigError

    monkeypatch.chdir(tmp_path)
    (tmp_path / "p.csv").write_text(f"{HEADER}\n1,2,3,C7,40,up,x\n")
    (tmp_path / "c.csv").write_text("count1,count2,count3\n1,2,3\n")
    config = tmp_path / "bad.toml"
    config.write_text(toml)
    rc, out, err = _run(capsys, command[0], "--config", config, "--db", tmp_path / "db.sqlite", *command[1:])
    assert rc == ConfigError.exit_code and out == ""
    assert f"invalid field '{field}'" in _one_line(err)
    assert not (tmp_path / "db.sqlite").exists()


# ------------------------------------------- targets, digits, streams, quotes

XYZ_HEADER = "count1,count2,count3,x_m,y_m,z_m"


def _store_is_empty(db) -> bool:
    if not db.exists():
        return True
    with open_store(db) as s:
        return s.poses.count(include_excluded=True) == 0 and s.sessions.rows() == []


def test_targets_in_millimetres_are_refused_naming_the_line_and_the_unit(tmp_path, capsys):
    path = tmp_path / "xyz_mm.csv"
    path.write_text(f"{XYZ_HEADER}\n1,2,3,-0.1,0.02,0.04\n4,5,6,-300,-140,40\n7,8,9,-260,-20,80\n")
    db = tmp_path / "mm.sqlite"
    rc, out, err = _run(capsys, "import", "--db", db, path)
    msg = _one_line(err)
    assert rc == 2 and out == ""
    assert "line 3:" in msg and "(and 1 more bad row)" in msg
    assert "millimetres" in msg and "(-0.3, -0.14, 0.04)" in msg and "nothing was imported" in msg
    assert _store_is_empty(db)


@pytest.mark.parametrize(
    "xyz,fragment",
    [("1e308,0,0", "beyond its reach"), ("-0.1,0.02,5", "not on the plate"), ("-0.9,0,0.1", "not on the plate")],
)
def test_a_target_off_the_plate_or_out_of_reach_is_refused(tmp_path, capsys, xyz, fragment):
    path = tmp_path / "far.csv"
    path.write_text(f"{XYZ_HEADER}\n1,2,3,{xyz}\n")
    rc, _, err = _run(capsys, "import", "--db", tmp_path / "db.sqlite", path)
    msg = _one_line(err)
    assert rc == 2 and "line 2:" in msg and fragment in msg and "millimetres" not in msg


@pytest.mark.timeout(120)
@pytest.mark.parametrize("bad", [(1e308, 0.0, 0.0), (float("inf"), 0.0, 0.0), (-300.0, -140.0, 40.0)])
def test_calibrate_refuses_absurd_stored_targets_in_one_line(tmp_path, sim, bad):
    _, _plan, counts, targets = sim
    db = tmp_path / "db.sqlite"
    with open_store(db) as s:  # a database written before targets were checked on import
        for c, t in zip(counts, targets):
            s.poses.add(PoseRecord(x_m=t[0], y_m=t[1], z_m=t[2], count1=c[0], count2=c[1], count3=c[2]))
        pid = s.poses.add(PoseRecord(x_m=bad[0], y_m=bad[1], z_m=bad[2], count1=1, count2=2, count3=3))
    r = armcal_here("calibrate", "--db", db)  # the refusal's words and exit status: main(), in this process
    msg = _one_line(r.stderr)
    assert r.returncode == 3 and r.stdout == ""
    assert f"stored pose {pid}" in msg and "no calibration can be fitted" in msg
    with open_store(db) as s:
        assert s.calibrations.rows() == []


@pytest.mark.parametrize(
    "row,fragment",
    [("5_12,600,700,C7,40,up,x", "count1 '5_12' is not a whole number"),
     ("٥١٢,600,700,C7,40,up,x", "count1 '٥١٢' is not a whole number"),
     ("512,６００,700,C7,40,up,x", "count2 '６００' is not a whole number"),
     ("512,600,700,C٧,40,up,x", "hole 'C٧' is not a plate label"),
     ("512,600,700,C7,٤٠,up,x", "height_mm '٤٠' is not a number")],
)
def test_counts_holes_and_heights_take_ascii_digits_only(tmp_path, capsys, row, fragment):
    path = tmp_path / "digits.csv"
    path.write_text(f"{HEADER}\n{GOOD}\n{row}\n", encoding="utf-8")
    db = tmp_path / "db.sqlite"
    rc, _, err = _run(capsys, "import", "--db", db, path)
    msg = _one_line(err)
    assert rc == 2 and "line 3:" in msg and fragment in msg
    assert _store_is_empty(db)


def test_predict_takes_ascii_digit_counts_only(tmp_path, capsys):
    path = tmp_path / "c.csv"
    path.write_text("count1,count2,count3\n512,600,700\n５１２,600,700\n", encoding="utf-8")
    rc, out, err = _run(capsys, "predict", "--nominal", "--csv", path)
    assert rc == 2 and out == "" and "line 3: count1 '５１２' is not a whole number" in _one_line(err)


@pytest.mark.parametrize("argv", [["activate", "٥"], ["calibrate", "--seed", "1_0"], ["report", "５", "--out", "x"]])
def test_command_line_numbers_take_ascii_digits_only(capsys, argv):
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    assert "is not a whole number" in _one_line(capsys.readouterr().err)


def _tag_text(plan, counts, first=0):
    return HEADER + "\n" + "".join(
        f"{c[0]},{c[1]},{c[2]},{hole},{height:g},{elbow},pose {first + i}\n"
        for i, ((hole, height, elbow), c) in enumerate(zip(plan, counts))
    )


@pytest.mark.timeout(120)
def test_import_from_a_pipe_hashes_what_was_read(tmp_path, sim):
    import hashlib

    _, plan, counts, _ = sim
    db = tmp_path / "db.sqlite"
    first, second = _tag_text(plan[:12], counts[:12]), _tag_text(plan[12:], counts[12:], first=12)
    for text in (first, second):
        r = subprocess.run(["armcal", "import", "--db", str(db), "-"], input=text, capture_output=True,
                           text=True, timeout=60)
        assert r.returncode == 0 and "imported 12 poses from standard input" in r.stdout, r.stderr
    r = subprocess.run(["armcal", "import", "--db", str(db), "-"], input=first, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and "already imported" in _one_line(r.stderr)
    with open_store(db) as s:
        sessions = s.sessions.rows()
        assert s.poses.count() == 24
    assert [x.source_sha256 for x in sessions] == [hashlib.sha256(t.encode()).hexdigest() for t in (first, second)]


@pytest.mark.timeout(60)
def test_import_from_a_fifo_hashes_what_was_read(tmp_path, sim):
    import hashlib
    import threading

    _, plan, counts, _ = sim
    db = tmp_path / "db.sqlite"
    fifo = tmp_path / "poses.fifo"
    os.mkfifo(fifo)
    texts = [_tag_text(plan[:12], counts[:12]), _tag_text(plan[12:], counts[12:], first=12)]
    for text in texts:
        writer = threading.Thread(target=fifo.write_text, args=(text,), daemon=True)
        writer.start()
        r = armcal_here("import", "--db", db, fifo)  # main() reads the fifo in this process
        writer.join(timeout=10)
        assert r.returncode == 0 and "imported 12 poses" in r.stdout, r.stderr
    with open_store(db) as s:
        assert [x.source_sha256 for x in s.sessions.rows()] == [hashlib.sha256(t.encode()).hexdigest() for t in texts]


def test_an_unclosed_quote_is_reported_where_it_opened(tmp_path, capsys):
    rows = [GOOD] * 40
    rows[5] = '512,600,700,C7,40,up,"an unclosed note'  # line 7 of the file
    path = tmp_path / "quote.csv"
    path.write_text(HEADER + "\n" + "\n".join(rows) + "\n")
    db = tmp_path / "db.sqlite"
    rc, _, err = _run(capsys, "import", "--db", db, path)
    msg = _one_line(err)
    assert rc == 2 and "line 7:" in msg and "quote" in msg and "never closed" in msg
    assert _store_is_empty(db)


def test_a_quoted_note_over_two_lines_is_still_one_row(tmp_path, capsys):
    path = tmp_path / "note.csv"
    path.write_text(f'{HEADER}\n{GOOD}\n512,600,700,C7,40,down,"two\nlines, and ""quotes"""\n{GOOD}\n')
    db = tmp_path / "db.sqlite"
    rc, out, _ = _run(capsys, "import", "--db", db, path, "--again")
    assert rc == 0 and "imported 3 poses" in out
    with open_store(db) as s:
        assert s.poses.rows()[1].note == 'two\nlines, and "quotes"'


def test_a_bad_row_after_the_first_chunk_imports_nothing(tmp_path, capsys, monkeypatch, sim):
    import daq.store.csvio

    monkeypatch.setattr(daq.store.csvio, "CHUNK_ROWS", 5)  # several chunks stored before the bad row
    _, plan, counts, _ = sim
    path = tmp_path / "late.csv"
    path.write_text(_tag_text(plan, counts) + "1,2,3,Z9,40,up,x\n")
    db = tmp_path / "db.sqlite"
    with open_store(db):
        pass
    rc, _, err = _run(capsys, "import", "--db", db, path)
    assert rc == 2 and "line 26:" in _one_line(err)
    assert _store_is_empty(db)


@pytest.mark.timeout(60)
def test_a_database_under_an_unsearchable_folder_is_one_line(tmp_path, sim):
    import tempfile

    _, plan, counts, _ = sim
    base = tempfile.mkdtemp(prefix="armcal-locked-")
    os.chmod(base, 0o755)
    csv_path = os.path.join(base, "p.csv")
    _tag_csv(type(tmp_path)(csv_path), plan, counts)
    os.chmod(csv_path, 0o644)
    locked = os.path.join(base, "locked")
    os.makedirs(os.path.join(locked, "sub"))
    os.chmod(locked, 0o000)
    # root may search any folder: root without the capabilities that override file modes then
    # (it still runs this checkout's armcal, even from a private clone another user cannot enter)
    no_override = "dac_override,-dac_read_search"
    as_user = ["setpriv", f"--bounding-set=-{no_override}", f"--inh-caps=-{no_override}"] \
        if os.geteuid() == 0 else []
    armcal = os.path.join(os.path.dirname(__import__("sys").executable), "armcal")
    armcal = armcal if os.path.exists(armcal) else "armcal"
    if as_user:
        probe = subprocess.run([*as_user, armcal, "--version"], capture_output=True, text=True, timeout=60)
        if probe.returncode != 0:
            os.chmod(locked, 0o755)
            pytest.skip("root cannot drop the capabilities that override file modes here: " + probe.stderr[-200:])
    try:
        for argv in (["import", "--db", f"{locked}/sub/db.sqlite", csv_path],
                     ["calibrate", "--db", f"{locked}/db.sqlite"]):
            r = subprocess.run([*as_user, armcal, *argv], capture_output=True, text=True, timeout=30,
                               env={**os.environ, "HOME": base})
            assert r.returncode == 4 and r.stdout == ""
            assert "Permission denied" in _one_line(r.stderr) and str(locked) in r.stderr
    finally:
        os.chmod(locked, 0o755)
        import shutil

        shutil.rmtree(base)


def test_a_byte_that_is_not_utf8_is_reported_at_its_line(tmp_path, capsys):
    path = tmp_path / "latin1.csv"
    path.write_bytes((f"{HEADER}\n{GOOD}\n{GOOD}\n512,600,700,C7,40,up,Gerät\n{GOOD}\n").encode("latin-1"))
    db = tmp_path / "db.sqlite"
    rc, _, err = _run(capsys, "import", "--db", db, path)
    assert rc == 2 and "line 4: not UTF-8 text" in _one_line(err)
    assert _store_is_empty(db)


def test_import_shows_a_hostile_file_name_escaped(tmp_path, capsys, sim):
    _, plan, counts, _ = sim
    path = _tag_csv(tmp_path / "poses\x1b[2J\u202egnp.csv", plan, counts)
    db = tmp_path / "db.sqlite"
    for argv in (("--check",), ()):
        rc, out, err = _run(capsys, "import", "--db", db, *argv, path)
        assert rc == 0 and err == ""
        assert "\x1b" not in out and "\u202e" not in out
        assert "poses\\x1b[2J\\u202egnp.csv" in out


def test_predict_cells_a_spreadsheet_would_run_are_written_as_text(tmp_path, capsys, sim):
    _, _, counts, _ = sim
    path = tmp_path / "c.csv"
    notes = ["=HYPERLINK(\"http://x\",\"y\")", "+1+2", "-2+3", "@SUM(A1)", "\tx", "-0.25", "plain", "'=kept"]
    lines = ["count1,count2,count3,note"] + [f"{c[0]},{c[1]},{c[2]},\"{n.replace(chr(34), chr(34) * 2)}\""
                                             for n, c in zip(notes, counts)]
    path.write_text("\n".join(lines) + "\n")
    rc, out, err = _run(capsys, "predict", "--nominal", "--csv", path)
    assert rc == 0 and err == ""
    rows = list(csv.DictReader(io.StringIO(out)))
    assert [r["note"] for r in rows] == [
        "'=HYPERLINK(\"http://x\",\"y\")", "'+1+2", "'-2+3", "'@SUM(A1)", "'\tx", "-0.25", "plain", "'=kept"]
    assert all(float(r["x_m"]) == float(r["x_m"]) for r in rows)  # coordinates (negative ones too) stay numbers
    assert any(r[c].startswith("-") for r in rows for c in ("x_m", "y_m", "z_m"))
