"""The nightly recalibration on a database of simulated poses, and the history commands."""

import json
import os
import stat
import threading
from pathlib import Path

import numpy as np
import pytest
from support import armcal_here, simulated_records

from calibrate.errors import CalibrationError, InputError
from calibrate.options import FitOptions
from calibrate.params import INDEX, PARAM_NAMES
from calibrate.station import StationConfig
from daq.cli import main
from daq.nightly.promotion import DecisionCode, OutlierGuard, PromotionPolicy
from daq.nightly.run import calibrate_and_promote
from daq.store.export import read_export
from daq.store.files import check_writable
from daq.store.storage import PoseRecord, open_store

STATION = StationConfig()


def _run(argv, capsys):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.timeout(120)
def test_first_fit_is_promoted_against_nominal_and_a_rerun_keeps_it(db):
    with open_store(db) as store:
        first = calibrate_and_promote(store, STATION)
        assert first.decision.code is DecisionCode.PROMOTED and first.promoted and first.exit_code == 0
        assert "beats nominal" in first.reason
        assert store.calibrations.active().id == first.calibration_id
        again = calibrate_and_promote(store, STATION)
        assert again.decision.code is DecisionCode.NOT_BETTER and not again.promoted and again.exit_code == 0
        assert f"active calibration {first.calibration_id} kept" in again.reason
        assert store.calibrations.active().id == first.calibration_id
        stored = store.calibrations.get(again.calibration_id)
        assert not stored.active and stored.record.decision == again.decision
        assert stored.record == again.record and stored.record.history  # kept for the report
    line = again.log_line()
    assert "\n" not in line and "held-out ΣRMS" in line and "kept" in line


@pytest.mark.timeout(120)
def test_two_runs_at_once_are_judged_against_the_calibration_active_when_promoting(db):
    """Run A finishes its fit, then run B fits and promotes before A stores: A must be judged against B."""
    a_store, b_store = open_store(db), open_store(db)
    a_fitted, b_done = threading.Event(), threading.Event()
    transaction = a_store.transaction

    def held_until_b_is_done():  # the hook: A stops where it is about to store
        a_fitted.set()
        assert b_done.wait(60), "run B did not finish"
        return transaction()

    a_store.transaction = held_until_b_is_done
    runs = {}

    def run_a():
        try:
            runs["a"] = calibrate_and_promote(a_store, STATION)
        except BaseException as err:  # noqa: BLE001 - reported by the main thread
            runs["a"] = err

    thread = threading.Thread(target=run_a, daemon=True)
    thread.start()
    try:
        assert a_fitted.wait(60), "run A did not finish its fit"
        runs["b"] = calibrate_and_promote(b_store, STATION)
        b_done.set()
        thread.join(60)
    finally:
        b_done.set()
        a_store.close()
        b_store.close()
    a, b = runs["a"], runs["b"]
    assert not isinstance(a, BaseException), a
    assert b.promoted and "beats nominal" in b.reason
    assert a.baseline.calibration_id == b.calibration_id and a.record.baseline.calibration_id == b.calibration_id
    assert not a.promoted and f"active calibration {b.calibration_id} kept" in a.reason, a.reason
    with open_store(db) as store:
        assert store.calibrations.active().id == b.calibration_id
        assert [h.calibration_id for h in store.calibrations.activations()] == [b.calibration_id]
        assert store.calibrations.get(a.calibration_id).reason == a.reason


@pytest.mark.timeout(120)
def test_a_drifted_arm_gets_the_new_calibration(db, true_arm):
    with open_store(db) as store:
        old = calibrate_and_promote(store, STATION)
        for p in store.poses.rows():
            store.poses.exclude(p.id, "before the encoder of joint 2 was remounted")
        drifted = true_arm.copy()
        drifted[INDEX["zero2"]] += 0.8
        store.poses.import_records(simulated_records(drifted, 24, seed=2))
        new = calibrate_and_promote(store, STATION)
        assert new.promoted, new.reason
        assert f"active calibration {old.calibration_id}'s" in new.reason
        assert store.calibrations.active().id == new.calibration_id
        assert new.baseline.sum_rms_m > new.record.fit.holdout_sum_rms_m


@pytest.mark.timeout(120)
def test_a_fit_that_identifies_less_and_does_not_fit_is_refused_for_its_chi2_first(db):
    """paper12 holds the encoder zeros, so it identifies less than the active full fit, and the
    poses do not fit it: the χ² is judged before identifiability, so the decision names its cause
    (the held parameters) and exits 3, instead of an identifiability verdict that exits 0 and
    hides it (the identifiability rule alone: test_promotion.py)."""
    with open_store(db) as store:
        full = calibrate_and_promote(store, STATION, FitOptions(param_set="full"))
        fewer = calibrate_and_promote(store, STATION, FitOptions(param_set="paper12"))
        assert fewer.decision.code is DecisionCode.IMPROBABLE_FIT and fewer.exit_code == 3
        assert "cause model" in fewer.reason and "no longer identifiable" not in fewer.reason
        assert "cause model" in fewer.log_line()
        assert store.calibrations.active().id == full.calibration_id


@pytest.mark.timeout(120)
def test_never_stores_without_promoting(db):
    with open_store(db) as store:
        res = calibrate_and_promote(store, STATION, policy=PromotionPolicy(mode="never"))
        assert res.decision.code is DecisionCode.NOT_REQUESTED and not res.promoted and res.exit_code == 0
        assert store.calibrations.active() is None
        assert len(store.calibrations.rows()) == 1


def _mis_tag(db):
    """Re-tag one stored pose as the hole one row up (20 mm off): what a slip looks like."""
    with open_store(db) as store:
        victim = store.poses.rows()[5]
        store.poses.exclude(victim.id, "replaced by its mis-tagged copy")
        rec = PoseRecord(**{k: getattr(victim, k) for k in PoseRecord.model_fields})
        (new_id,) = store.poses.add_many([rec.model_copy(update={"y_m": victim.y_m + 0.020, "note": "mis-tag"})])
    return new_id


@pytest.mark.timeout(120)
def test_an_outlier_blocks_promotion_and_is_named(db):
    bad = _mis_tag(db)
    with open_store(db) as store:
        res = calibrate_and_promote(store, STATION)
        assert [o.pose_id for o in res.outliers] == [bad]
        assert res.decision.code is DecisionCode.OUTLIERS and res.exit_code == CalibrationError.exit_code
        assert f"pose {bad} (" in res.reason and "with the outliers excluded" in res.reason
        assert store.calibrations.active() is None
        assert not store.poses.get(bad).excluded  # nothing done behind the operator's back
        assert res.record.outliers[0].pose_id == bad


@pytest.mark.timeout(120)
def test_exclude_outliers_soft_excludes_and_refits(db):
    bad = _mis_tag(db)
    with open_store(db) as store:
        res = calibrate_and_promote(store, STATION, guard=OutlierGuard(exclude=True))
        assert [o.pose_id for o in res.excluded] == [bad]
        assert res.promoted and res.exit_code == 0
        pose = store.poses.get(bad)
        assert pose.excluded and "outlier" in pose.excluded_reason
        cal = store.calibrations.get(res.calibration_id)
        assert bad not in cal.pose_ids and cal.n_poses == 23
        assert cal.sum_rms_estimated_m < 2e-3


@pytest.mark.timeout(120)
def test_robust_fit_flags_but_is_not_blocked(db):
    bad = _mis_tag(db)
    with open_store(db) as store:
        res = calibrate_and_promote(store, STATION, FitOptions(loss="soft_l1"))
        assert res.record.fit.loss == "soft_l1"
        assert [o.pose_id for o in res.outliers] == [bad]
        assert res.exit_code == 0
        assert not store.poses.get(bad).excluded


@pytest.mark.timeout(120)
def test_a_fit_that_did_not_converge_is_stored_not_promoted_and_exits_3(db, capsys, monkeypatch):
    import dataclasses

    import calibrate.fit

    real = calibrate.fit.run_calibration

    def stalled(*args, **kwargs):  # the real fit, its convergence test reported failed
        return dataclasses.replace(real(*args, **kwargs), converged=False)

    monkeypatch.setattr(calibrate.fit, "run_calibration", stalled)
    code, out, err = _run(["calibrate", "--db", db, "--method", "pso", "--json", "--promote", "always"], capsys)
    res = json.loads(out)
    assert code == CalibrationError.exit_code and res["promoted"] is False and res["converged"] is False
    assert res["promotion_code"] == "not_converged" and res["format"] == 1
    assert "did not converge" in res["promotion_reason"] and "--polish" in res["promotion_reason"]
    assert err.count("\n") == 1 and "did not converge" in err
    with open_store(db) as store:
        assert store.calibrations.active() is None
        stored = store.calibrations.get(res["calibration_id"])
        assert stored.reason == res["promotion_reason"] and stored.record.decision.code is DecisionCode.NOT_CONVERGED


@pytest.mark.timeout(60)
def test_too_few_poses(tmp_path, true_arm):
    with open_store(tmp_path / "few.sqlite") as store:
        store.poses.import_records(simulated_records(true_arm, 3, seed=1))
        with pytest.raises(CalibrationError, match=r"3 poses usable.*at least 4"):
            calibrate_and_promote(store, STATION)
        assert store.calibrations.rows() == []


# ------------------------------------------------------------------ CLI


@pytest.mark.timeout(120)
def test_history_rollback_and_export_round_trip(db, capsys, tmp_path):
    with open_store(db) as store:
        a = calibrate_and_promote(store, STATION).calibration_id
        for p in store.poses.rows()[:4]:
            store.poses.exclude(p.id, "test")
        b = calibrate_and_promote(store, STATION, policy=PromotionPolicy(mode="always")).calibration_id
    code, out, _ = _run(["calibrations", "--db", db, "--json"], capsys)
    doc = json.loads(out)
    rows = doc["calibrations"]
    assert code == 0 and doc["format"] == 1 and [r["id"] for r in rows] == [a, b]
    assert [r["active"] for r in rows] == [False, True]
    assert rows[1]["promotion_reason"] == "promoted: promotion mode 'always'"  # made by the library: its words
    assert [r["promotion_code"] for r in rows] == ["promoted", "promoted_on_request"]
    assert rows[0]["holdout_sum_rms_m"] > 0 and rows[0]["n_poses"] == 24

    code, out, _ = _run(["calibrations", "--db", db], capsys)
    active_rows = [line.split() for line in out.splitlines() if line.startswith("* ") and line[2:].strip()]
    assert code == 0 and [r[1] for r in active_rows if r[1].isdigit()] == [str(b)]

    code, out, _ = _run(["activate", a, "--db", db], capsys)  # rollback
    assert code == 0 and f"calibration {a}" in out
    with open_store(db) as store:
        assert store.calibrations.active().id == a
        values = store.calibrations.get(a).values
        history = store.calibrations.activations()
    assert history[-1].calibration_id == a and "by hand" in history[-1].reason

    code, out, _ = _run(["export", "--db", db], capsys)  # default: the active one
    doc = json.loads(out)
    assert doc["calibration_id"] == a
    assert doc["parameters"]["a0"]["unit"] == "m" and doc["parameters"]["zero1"]["unit"] == "deg"
    assert doc["parameters"]["zero1"]["std"] > 0
    assert tuple(read_export(out).values()) == values  # exact round trip

    target = tmp_path / "cal.csv"
    code, _, _ = _run(["export", b, "--db", db, "--format", "csv", "--out", target], capsys)
    text = target.read_text()
    assert code == 0 and text.splitlines()[0] == "name,unit,value,std,nominal,identified"
    with open_store(db) as store:
        assert tuple(read_export(text).values()) == store.calibrations.get(b).values
    assert [line.split(",")[0] for line in text.splitlines()[1:]] == list(PARAM_NAMES)


def test_activate_and_export_errors(db, capsys, tmp_path):
    code, _, err = _run(["activate", "99", "--db", db], capsys)
    assert code == 2 and "no calibration with id 99" in err and "Traceback" not in err
    code, _, err = _run(["export", "--db", db], capsys)
    assert code == 2 and "no active calibration" in err
    code, _, err = _run(["calibrations", "--db", tmp_path / "missing.sqlite"], capsys)
    assert code != 0 and "does not exist" in err
    assert not (tmp_path / "missing.sqlite").exists()


def _db_is_whole(path, n_poses):
    assert path.read_bytes()[:16] == b"SQLite format 3\x00"
    with open_store(path, create=False) as store:
        assert store.poses.count() == n_poses and store.calibrations.active() is not None


@pytest.mark.timeout(120)
def test_export_and_report_never_write_over_a_database_and_keep_a_replaced_file_mode(db, capsys, tmp_path):
    with open_store(db) as store:
        calibrate_and_promote(store, STATION)
        n = store.poses.count()
    (tmp_path / "link.sqlite").symlink_to(db)
    with open_store(tmp_path / "other.sqlite"):
        pass
    refusals = {
        db: "it is the configured database",
        tmp_path / "link.sqlite": "it is the configured database",
        Path(str(db) + "-wal"): "it is the configured database's wal file",
        tmp_path / "other.sqlite": "it is a SQLite database",
    }
    for out, why in refusals.items():
        before = out.read_bytes() if out.exists() else None
        code, _, err = _run(["export", "--db", db, "--format", "csv", "--out", out], capsys)
        assert code == 2 and f"refusing to write over {out}: {why}" in err, err
        assert "Traceback" not in err and len(err.strip().splitlines()) == 1
        if before is not None:
            assert out.read_bytes() == before
    _db_is_whole(db, n)
    assert (tmp_path / "link.sqlite").is_symlink()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary left
    hard = tmp_path / "hard.sqlite"  # a second name of the database: no command opens it then
    os.link(db, hard)
    code, _, err = _run(["export", "--db", db, "--format", "csv", "--out", hard], capsys)
    assert code == 4 and "has 2 names (a hard link to it exists): refused" in err, err
    with pytest.raises(InputError, match="it is the configured database"):  # and the writer knows it by its inode
        check_writable(hard, protect=[db])
    hard.unlink()

    kept = tmp_path / "cal.json"
    assert _run(["export", "--db", db, "--out", kept], capsys)[0] == 0  # an earlier export, kept private
    kept.chmod(0o600)
    code, _, err = _run(["export", "--db", db, "--out", kept], capsys)
    assert code == 0, err
    assert stat.S_IMODE(kept.stat().st_mode) == 0o600 and read_export(kept.read_text())
    (tmp_path / "cal-link.json").symlink_to(kept)  # a link planted where the file goes is never followed
    before = kept.read_bytes()
    code, _, err = _run(["export", "--db", db, "--format", "csv", "--out", tmp_path / "cal-link.json"], capsys)
    assert code == 2 and "it is a symbolic link" in err and len(err.strip().splitlines()) == 1, err
    assert (tmp_path / "cal-link.json").is_symlink() and kept.read_bytes() == before
    assert stat.S_IMODE(kept.stat().st_mode) == 0o600

    report = tmp_path / "report"
    report.mkdir()
    (report / "index.html").symlink_to(db)
    code, _, err = _run(["report", "--db", db, "--out", report, "--no-compare"], capsys)
    assert code == 2 and f"refusing to write over {report / 'index.html'}: it is the configured database" in err
    assert sorted(p.name for p in report.iterdir()) == ["index.html"]  # no plot written either
    _db_is_whole(db, n)


@pytest.mark.timeout(180)
def test_compare_runs_every_method_on_the_same_poses(tmp_path, true_arm, capsys, monkeypatch):
    path = tmp_path / "c.sqlite"
    with open_store(path) as store:
        store.poses.import_records(simulated_records(true_arm, 16, seed=3))
    code, out, _ = _run(["compare", "--db", path, "--json", "--seed", "2"], capsys)
    doc = json.loads(out)
    assert code == 0 and doc["n_poses"] == 16 and doc["format"] == 1
    methods = [m["method"] for m in doc["methods"]]
    assert methods == ["lm", "pso", "ga", "qpso", "sapso"]
    for m in doc["methods"]:
        assert m["n_poses"] == 16 and m["holdout_sum_rms_m"] is not None
        assert len(m["history"]) == m["iterations"] and m["history"][-1] == pytest.approx(m["final_cost"], rel=1e-6)
        assert m["sum_rms_estimated_m"] < m["sum_rms_nominal_m"]
        assert m["iterations"] > 0 and m["elapsed_s"] > 0
        assert m["final_cost_unit"] == "chi^2"  # the default fit: whitened residuals and priors
    with open_store(path) as store:
        assert store.calibrations.rows() == []  # compare stores nothing

    # the table and the flags that reach the fits, on the rows just fitted (no fit again)
    import daq.nightly.compare
    from calibrate.report import cost_unit

    asked = []

    def canned(counts, targets, station, options, progress=True):
        asked.append({"n": len(counts), "seed": options.seed, "weighting": options.weighting, "prior": options.prior})
        return [{**m, "final_cost_unit": cost_unit(options.weighting, options.prior)} for m in doc["methods"]]

    monkeypatch.setattr(daq.nightly.compare, "compare_methods", canned)  # the command imports it when it runs
    code, out, _ = _run(["compare", "--db", path, "--seed", "2"], capsys)
    assert code == 0 and asked[-1] == {"n": 16, "seed": 2, "weighting": "joint", "prior": "tolerances"}
    for label in ("RMS x nominal (mm)", "ΣRMS improvement", "held-out ΣRMS (mm)", "iterations",
                  "converged", "optimality gap", "volume σ max (mm)", "final cost (χ²)", "time (ms)"):
        assert label in out
    assert out.splitlines()[0].split() == ["lm", "pso", "ga", "qpso", "sapso"]
    # the paper's unweighted Eq. 3, in mm²
    code, out, _ = _run(["compare", "--db", path, "--weighting", "none", "--prior", "none"], capsys)
    assert code == 0 and asked[-1]["weighting"] == "none" and asked[-1]["prior"] == "none"
    assert "final cost (mm²)" in out and "final cost (χ²)" not in out


# ----------------------------------------------------------------- measure


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_measure_once_through_the_daemon(tmp_path):
    from daq.cli.demo_cmd import _start_daemon, _stop_daemon
    from firmware_sim.api import BoardSpec
    from firmware_sim.board import SimulatedBoard

    board = SimulatedBoard(BoardSpec(station=STATION, seed=4), link=tmp_path / "enc3")
    db, sock = tmp_path / "armcal.sqlite", tmp_path / "armcal.sock"
    with open_store(db) as store:
        store.poses.import_records(simulated_records(board.true_params, 30, seed=6))
        cal_id = calibrate_and_promote(store, STATION).calibration_id
    proc = None
    try:
        board.start()
        proc, _log = _start_daemon(tmp_path, str(board.link), db, sock, settle_s=0.3)
        board.set_pose("C7", 40.0, "down")
        # the client in this process (main()), the daemon a process of its own
        run = armcal_here("measure", "--socket", sock, "--once", "--json")
        assert run.returncode == 0, run.stderr
        m = json.loads(run.stdout)
        assert m["calibration"] == f"calibration {cal_id}"
        tip, true_tip = np.array(m["tip_m"]), np.asarray(board.true_tip_m)
        sigma = np.array(m["sigma_m"])
        cal_sigma = np.array(m["sigma_calibration_m"])
        q_sigma = np.array(m["sigma_quantisation_m"])
        assert np.all(cal_sigma > 0) and np.all(q_sigma > 0)
        np.testing.assert_allclose(sigma, np.sqrt(cal_sigma**2 + q_sigma**2), rtol=1e-9)
        assert m["format"] == 1 and not {"ux_m", "uy_m", "uz_m"} & set(m)  # one key per fact: sigma_m
        assert m["covariance_source"] == "calibration"
        # the calibrated arm measures the hole to within a few of its own sigmas (truncating
        # encoders: the worst case is about a count, ~2.5 mm at full reach)
        assert np.all(np.abs(tip - true_tip) < np.maximum(4 * sigma, 1.0e-3)), (tip - true_tip, sigma)
        assert np.linalg.norm(tip - true_tip) < 3e-3
    finally:
        if proc is not None:
            _stop_daemon(proc)
        board.stop()


def test_measure_without_a_daemon_is_a_clear_error(tmp_path, capsys):
    code, _, err = _run(["measure", "--socket", tmp_path / "none.sock", "--once", "--json"], capsys)
    assert code != 0 and "no daemon at" in err and "Traceback" not in err


def test_robust_needs_lm_and_excludes_exclusion(db, capsys):
    from calibrate.errors import InputError

    with open_store(db) as store:
        with pytest.raises(InputError, match="the robust loss needs method lm"):
            calibrate_and_promote(store, STATION, FitOptions(method="pso", loss="soft_l1"))
        with pytest.raises(InputError, match="a robust fit and excluding the outliers"):
            calibrate_and_promote(store, STATION, FitOptions(loss="soft_l1"), guard=OutlierGuard(exclude=True))
        assert store.calibrations.rows() == []
    # the command says it with its flags, before it touches the database
    capsys.readouterr()
    assert main(["calibrate", "--db", str(db), "--method", "pso", "--robust"]) == InputError.exit_code
    assert "--robust needs --method lm" in capsys.readouterr().err


def test_demo_refuses_an_unwritable_report_dir_before_starting(tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    code, out, err = _run(["demo", "--out", blocker / "rep"], capsys)
    assert code == 2 and "cannot write the report into" in err and out == ""


def test_demo_refuses_a_config_file_it_would_not_use(tmp_path, capsys):
    cfg = tmp_path / "station.toml"
    cfg.write_text("[station.plate]\norigin_x_m = -0.32\n")
    code, out, err = _run(["demo", "--config", cfg, "--out", tmp_path / "rep"], capsys)
    assert code == 2 and "built-in station" in err and out == ""
    assert not (tmp_path / "rep").exists()


# ------------------------------------------------- armcal calibrate, the nightly job


@pytest.mark.timeout(180)
def test_calibrate_command_exit_codes_json_and_journal_line(db, capsys):
    bad = _mis_tag(db)
    code, out, err = _run(["calibrate", "--db", db, "--json"], capsys)
    res = json.loads(out)
    assert code == 3 and res["promoted"] is False and res["promotion_code"] == "outliers"
    assert [o["pose_id"] for o in res["outliers"]] == [bad]
    assert f"pose {bad}" in res["promotion_reason"]
    assert err.count("\n") == 1 and err.startswith("armcal calibrate: calibration ")  # one journal line
    assert f"pose {bad}" in err

    code, out, err = _run(["calibrate", "--db", db, "--json", "--exclude-outliers"], capsys)
    res = json.loads(out)
    assert code == 0 and res["promoted"] is True and res["promotion_code"] == "promoted" and res["n_poses"] == 23
    assert [o["pose_id"] for o in res["excluded_outliers"]] == [bad]
    assert "excluded pose" in err and "promoted" in err

    code, out, err = _run(["calibrate", "--db", db, "--json", "--promote", "never"], capsys)
    res = json.loads(out)
    assert code == 0 and res["promoted"] is False and res["promotion_reason"] == "not promoted: --promote never"
    assert res["promotion_code"] == "not_requested"
    with open_store(db) as store:
        assert store.calibrations.active().id == res["calibration_id"] - 1

    with pytest.raises(SystemExit) as exc:  # argparse refuses the pair
        main(["calibrate", "--db", str(db), "--robust", "--exclude-outliers"])
    assert exc.value.code == 2 and "not allowed with" in capsys.readouterr().err


def test_the_final_cost_is_said_in_the_unit_of_the_fit_that_made_it():
    from calibrate.report import cost_in_words, cost_unit

    assert cost_unit("none", "none") == "mm^2" and cost_unit("joint", "tolerances") == "chi^2"
    eq3 = cost_in_words(36.0, "mm^2", 4)
    assert eq3.startswith("36 mm² (the sum of squared position errors over the 4 poses") and "RMS of 3.000 mm" in eq3
    weighted = cost_in_words(98.3, "chi^2", 36)
    assert weighted.startswith("χ² = 98.3 (dimensionless") and "about 108 expected for 36 poses" in weighted
    assert "mm" not in weighted
