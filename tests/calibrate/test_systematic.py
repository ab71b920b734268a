"""The targeted tests for the errors a real arm has: an encoder's harmonic, a moved plate, a changed probe."""

import numpy as np
import pytest

from calibrate.fit import run_calibration
from calibrate.gof import PoseTags
from calibrate.options import FitOptions
from calibrate.params import INDEX
from calibrate.simulate import (
    EncoderHarmonics,
    PlateSetup,
    capture_plan,
    perturbed_arm,
    simulate_poses,
)
from calibrate.station import StationConfig
from calibrate.systematic import Residuals, _fit_columns, plate_finding, probe_finding

STATION = StationConfig()
TRUE = perturbed_arm(STATION, np.random.default_rng(61))
PLAN = sorted(capture_plan(STATION, 60, np.random.default_rng(62)), key=lambda p: p[1])  # a session a height
SESSIONS = [1 + int(z // 40) for _, z, _ in PLAN]
TAGS = PoseTags(sessions=SESSIONS, heights_mm=[z for _, z, _ in PLAN], elbows=[e for *_, e in PLAN],
                pose_ids=list(range(101, 161)))
CUT = 30  # the probe changes from the 31st pose on, in the middle of session 2


NO_HOLDOUT = FitOptions(holdout=False)


def _fit(true=TRUE, plan=PLAN, options=NO_HOLDOUT, **simulated):
    counts, targets = simulate_poses(true, STATION, plan, np.random.default_rng(63), **simulated)
    return run_calibration(counts, targets, STATION, options, tags=TAGS)


def _fit_probe_change(change_m):
    changed = TRUE.copy()
    changed[INDEX["a3"]] += change_m
    c1, t1 = simulate_poses(TRUE, STATION, PLAN[:CUT], np.random.default_rng(64))
    c2, t2 = simulate_poses(changed, STATION, PLAN[CUT:], np.random.default_rng(65))
    return run_calibration(np.vstack([c1, c2]), np.vstack([t1, t2]), STATION, FitOptions(holdout=False),
                           tags=TAGS).goodness_of_fit


@pytest.fixture(scope="module")
def fits():
    harmonic = EncoderHarmonics.one_joint(3, 0.4, 70.0)
    return {
        "ordinary": _fit().goodness_of_fit,
        # the targeted test is what names a harmonic the fit does not carry
        "encoder": _fit(options=FitOptions(holdout=False, encoder_terms=False), encoder_error=harmonic).goodness_of_fit,
        "encoder_modelled": _fit(encoder_error=harmonic),
        "probe": _fit_probe_change(0.7e-3),
    }


@pytest.fixture(scope="module")
def reclamped():
    first = [p for p in PLAN if p[1] == 0.0]
    rest = [p for p in PLAN if p[1] != 0.0]
    c1, t1 = simulate_poses(TRUE, STATION, first, np.random.default_rng(66))
    c2, t2 = simulate_poses(TRUE, STATION, rest, np.random.default_rng(67),
                            plate_setup=PlateSetup(dx_mm=0.8, dy_mm=-0.6, rotation_deg=0.2))
    return run_calibration(np.vstack([c1, c2]), np.vstack([t1, t2]), STATION, FitOptions(holdout=False),
                           tags=TAGS).goodness_of_fit


def _finding(gof, cause):
    return next(f for f in gof["findings"] if f["cause"] == cause)


def test_an_ordinary_arm_shows_none_of_them(fits):
    gof = fits["ordinary"]
    assert not gof["systematic"] and not gof["fails"] and gof["cause"] == ""
    assert {f["cause"] for f in gof["findings"]} == {"encoder_error", "plate_moved", "probe_changed"}


def test_an_encoders_first_harmonic_is_named_with_its_joint_amplitude_and_phase(fits):
    gof = fits["encoder"]
    f = _finding(gof, "encoder_error")
    assert gof["fails"] and gof["cause"] == "encoder_error" and f["significant"]
    assert f["where"] == "joint 3, first harmonic"
    amplitude, phase = f["estimate"]
    assert amplitude == pytest.approx(0.4, abs=0.1) and abs((phase - 70.0 + 180) % 360 - 180) < 25
    assert "joint 3's encoder" in gof["advice"]


def test_by_default_the_fit_carries_that_harmonic_and_then_fits_the_poses(fits):
    report = fits["encoder_modelled"]
    assert not report.goodness_of_fit["fails"] and report.goodness_of_fit["cause"] == ""
    assert report.encoder.terms == ((3, 1),)
    (amplitude, phase), = report.encoder.amplitude_phase_deg()
    assert amplitude == pytest.approx(0.4, abs=0.1) and abs((phase - 70.0 + 180) % 360 - 180) < 25
    assert any(n.startswith("encoder error modelled: joint 3, first harmonic") for n in report.notes)
    # joints 1 and 2's first harmonics are not held by these poses: tried, never entered
    trials = {tuple(t["term"]): t for t in report.encoder_selection["trials"]}
    for term in ((1, 1), (2, 1)):
        assert trials[term]["data_fraction"] < 0.9 and not trials[term]["entered"]
    assert trials[(3, 1)]["entered"] and trials[(3, 1)]["drop"] > report.encoder_selection["price"]


def test_a_re_clamped_plate_is_named_with_its_shift_and_turn(reclamped):
    f = _finding(reclamped, "plate_moved")
    assert reclamped["cause"] == "plate_moved" and f["significant"] and f["where"] == "session 2 on"
    dx, dy, _dz, rot = f["estimate"]
    assert dx == pytest.approx(0.8, abs=0.25) and dy == pytest.approx(-0.6, abs=0.25)
    assert rot == pytest.approx(0.2, abs=0.06)
    assert ("the plate moved about 1.0 mm in x and y and 0.2° about its normal since session 2 (re-clamped?): "
            "the holes of it and every later" in reclamped["advice"])


def test_a_probe_changed_mid_session_is_named_with_the_change_and_the_first_pose_after_it(fits):
    gof = fits["probe"]
    f = _finding(gof, "probe_changed")
    assert gof["cause"] == "probe_changed" and f["significant"]
    assert abs(f["first_pose"] - CUT) <= 2 and f["estimate"][0] == pytest.approx(0.7, abs=0.2)
    assert f"pose {101 + f['first_pose']}" in gof["advice"] and "within session 2" in gof["advice"]


def _linear_case(rng, n=40, k=6):
    """A constructed linear fit: an orthonormal Jacobian basis, and residuals made of a known regressor."""
    q, _ = np.linalg.qr(rng.normal(size=(3 * n + k, k)))
    weights = np.broadcast_to(np.eye(3), (n, 3, 3))
    probe = rng.normal(size=(n, 3))
    targets = rng.uniform(-300, 300, size=(n, 3))
    sessions = [1] * 15 + [2] * 15 + [3] * 10
    res = Residuals(q=q, r=np.zeros(3 * n + k), weights=weights, joint_dir_mm=np.zeros((n, 3, 3)),
                    encoder_deg=np.zeros((n, 3)), signs=(1, 1, 1), probe_dir=probe, targets_mm=targets,
                    plate_centre_mm=(-210.0, 0.0), sessions=sessions, pose_ids=list(range(n)))
    return res, q


def test_the_change_point_scan_finds_the_cut_and_the_size_it_was_built_with():
    rng = np.random.default_rng(5)
    res, q = _linear_case(rng)
    u = np.zeros(len(res.r))
    u[3 * 22: 3 * 40] = res.probe_dir[22:].ravel()  # r = +W probe_dir v from pose 22 on
    u -= q @ (q.T @ u)
    f = probe_finding(Residuals(**{**res.__dict__, "r": 0.9 * u}))
    assert f is not None and f.first_pose == 22 and f.estimate[0] == pytest.approx(0.9)
    assert f.chi2_gain == pytest.approx(0.81 * float(u @ u)) and "within session 2" in f.words


def test_the_plate_test_recovers_the_placement_it_was_built_with():
    rng = np.random.default_rng(6)
    res, q = _linear_case(rng)
    t = res.targets_mm
    rows = np.arange(40) >= 30  # session 3 on
    turn = np.column_stack([-(t[:, 1] + 0.0), t[:, 0] + 210.0, np.zeros(40)]) * np.deg2rad(1.0)
    d = np.concatenate([np.broadcast_to(np.eye(3), (40, 3, 3)), turn[:, :, None]], axis=2)
    cols = res.whitened(np.where(rows[:, None, None], d, 0.0))
    cols -= q @ (q.T @ cols)
    truth = np.array([0.5, -1.0, 0.2, 0.15])
    f = plate_finding(Residuals(**{**res.__dict__, "r": cols @ truth}))
    assert f is not None and f.where == "session 3" and np.allclose(f.estimate, truth)
    coef, gain, rank = _fit_columns(Residuals(**{**res.__dict__, "r": cols @ truth}), cols)
    assert rank == 4 and np.allclose(coef, truth) and gain == pytest.approx(float((cols @ truth) @ (cols @ truth)))


def test_links_that_grew_with_heat_are_referred_back_to_the_reference_temperature():
    from calibrate.params import A, D
    from calibrate.station import LinkExpansion, Thermal

    steel = LinkExpansion(**dict.fromkeys(("a0", "a1", "a2", "a3", "d1", "d2", "d3", "de"), 11.5))
    station = STATION.model_copy(update={"thermal": Thermal(expansion_ppm_per_k=steel)})
    warm = TRUE.copy()
    warm[A] *= 1 + 11.5e-6 * 10.0
    warm[D] *= 1 + 11.5e-6 * 10.0
    counts, targets = simulate_poses(warm, station, PLAN, np.random.default_rng(68))
    at_30 = PoseTags(temperatures_c=[30.0] * len(PLAN))
    referred = run_calibration(counts, targets, station, FitOptions(holdout=False), tags=at_30)
    as_read = run_calibration(counts, targets, station, FitOptions(holdout=False))
    grown_m = 11.5e-6 * 10.0 * station.arm.a0_m  # the longest link, along x: 59 µm
    assert (referred.estimated[INDEX["a0"]] - as_read.estimated[INDEX["a0"]]) == pytest.approx(-grown_m, abs=3e-6)
    assert any("referred to 20 °C" in n and "30 °C" in n for n in referred.notes)
    untagged = run_calibration(counts, targets, station, FitOptions(holdout=False), tags=PoseTags())
    assert np.array_equal(untagged.estimated, as_read.estimated)  # no temperature: taken at the reference


def test_an_encoder_finding_says_how_much_of_its_error_the_fit_leaves_at_the_poses():
    from calibrate.systematic import encoder_finding

    rng = np.random.default_rng(7)
    res, q = _linear_case(rng)
    n = res.n
    joint_dir = np.zeros((n, 3, 3))
    joint_dir[:, :, 2] = rng.normal(size=(n, 3))  # mm per deg of joint 3
    phi = rng.uniform(0.0, 360.0, size=(n, 3))
    res = Residuals(**{**res.__dict__, "joint_dir_mm": joint_dir, "encoder_deg": phi})
    along = joint_dir[:, :, 2]
    d = along * (0.3 * np.sin(np.deg2rad(phi[:, 2])))[:, None]  # a first harmonic of 0.3 deg at phase 0
    col = res.whitened(d[:, :, None])[:, 0]
    left = col - q @ (q.T @ col)  # what the fit cannot absorb, in residual rows
    f = encoder_finding(Residuals(**{**res.__dict__, "r": left}))
    assert f is not None and f.where == "joint 3, first harmonic" and f.estimate[0] == pytest.approx(0.3)
    assert f.left_mm == pytest.approx(float(np.max(np.linalg.norm(left[: 3 * n].reshape(n, 3), axis=1))))
    assert 0.0 < f.left_mm < float(np.max(np.linalg.norm(d, axis=1)))  # part of it is absorbed
