"""What a verification cannot see: the predicted worst case over the volume, on hand-made covariances."""

import numpy as np
import pytest
from scipy import stats

from calibrate.arm import ArmModel
from calibrate.gof import chi2_p_value
from calibrate.params import INDEX, N_PARAMS, nominal_vector
from calibrate.station import StationConfig
from calibrate.verification import VerificationConfig
from calibrate.worst_case import (
    LengthObserved,
    Observed,
    conditioned,
    predicted_length_error,
    weak_locations,
    worst_tip_error_bound_mm,
)

STATION = StationConfig()
NOMINAL = nominal_vector(STATION)
MPE = VerificationConfig()


def one_parameter(name: str, sigma: float) -> np.ndarray:
    cov = np.zeros((N_PARAMS, N_PARAMS))
    cov[INDEX[name], INDEX[name]] = sigma**2
    return cov


def test_the_p_value_is_the_chi2_upper_tail():
    for chi2, dof in ((80.0, 60.0), (5.0, 12.5), (1e4, 60.0)):
        assert chi2_p_value(chi2, dof) == pytest.approx(stats.chi2.sf(chi2, dof), rel=1e-9, abs=1e-300)
    assert chi2_p_value(3.0, 0.0) == 1.0


def test_a_certain_calibration_is_bounded_by_quantisation_and_an_uncertain_one_is_not():
    quiet = predicted_length_error(ArmModel.of(NOMINAL, STATION), np.zeros((N_PARAMS, N_PARAMS)), STATION, MPE)
    assert quiet.worst_e_mm == pytest.approx(quiet.worst_e_k2_mm)  # no calibration error: quantisation only
    assert quiet.worst_ratio_k2 < 1.0 and quiet.p_exceed == 0.0
    loose = predicted_length_error(ArmModel.of(NOMINAL, STATION), one_parameter("a2", 3e-3), STATION, MPE)  # a2 known to 3 mm
    assert loose.worst_ratio_k2 > 1.0 and loose.worst_e_k2_mm > loose.worst_e_mm > quiet.worst_e_mm
    assert 0.0 < loose.p_exceed <= 1.0


def test_verification_points_that_saw_the_error_narrow_the_prediction():
    cov = one_parameter("a2", 3e-3)
    from calibrate.worst_case import _point_jacobians, volume_points

    pts = volume_points(STATION)
    jac = _point_jacobians(NOMINAL, STATION, pts)[:12]
    noise = np.broadcast_to(np.eye(3) * (0.2e-3) ** 2, (12, 3, 3))
    seen = Observed(jac, np.zeros((12, 3)), noise)  # the points measured no error
    mean, post = conditioned(cov, seen)
    assert np.allclose(mean, 0.0) and post[INDEX["a2"], INDEX["a2"]] < 0.01 * cov[INDEX["a2"], INDEX["a2"]]
    narrowed = predicted_length_error(ArmModel.of(NOMINAL, STATION), cov, STATION, MPE, observed=seen)
    assert narrowed.worst_ratio_k2 < 1.0
    off = Observed(jac, 2e-3 * jac[:, :, INDEX["a2"]], noise)  # the points saw a2 2 mm off
    mean_off, _ = conditioned(cov, off)
    assert mean_off[INDEX["a2"]] == pytest.approx(2e-3, rel=0.05)


def test_a_measured_length_conditions_the_prediction_like_the_points_do():
    """A bar's length along the direction a2 moves: a length that read 1 mm long puts a2's error at
    the lever's share of it; a length that read true narrows a2 and the volume's U with it."""
    cov = one_parameter("a2", 3e-3)
    rows = np.zeros((1, N_PARAMS))
    rows[0, INDEX["a2"]] = 0.5  # the length moves by half of a2's error
    long = LengthObserved(rows, np.array([1e-3]), np.array([(0.05e-3) ** 2]))
    none = (np.zeros((0, 3, N_PARAMS)), np.zeros((0, 3)), np.zeros((0, 3, 3)))  # no point, the length alone
    mean, post = conditioned(cov, Observed(*none, lengths=long))
    assert mean[INDEX["a2"]] == pytest.approx(2e-3, rel=0.01)
    assert post[INDEX["a2"], INDEX["a2"]] < 0.01 * cov[INDEX["a2"], INDEX["a2"]]
    free = predicted_length_error(ArmModel.of(NOMINAL, STATION), cov, STATION, MPE)
    read_true = Observed(*none, lengths=LengthObserved(rows, np.zeros(1), long.noise_m2))
    true = predicted_length_error(ArmModel.of(NOMINAL, STATION), cov, STATION, MPE, observed=read_true)
    assert true.U_ratio < 0.1 * free.U_ratio and true.n_lengths_observed == 1 and free.n_lengths_observed == 0
    assert free.to_dict()["U_ratio"] == pytest.approx(free.worst_ratio_k2 - free.worst_ratio)
    assert free.worst_length_mm > 0.0  # a length of the volume (here a short one: the MPE is tightest there)


def test_the_k2_max_bounds_the_worst_tip_error_and_exceeds_twice_one_sigma_at_one_location():
    cov = one_parameter("zero2", 0.05) + one_parameter("a1", 1e-3)
    bound = worst_tip_error_bound_mm(NOMINAL, cov, STATION)
    from calibrate.volume import volume_uncertainty_mm

    one_sigma = volume_uncertainty_mm(NOMINAL, cov, STATION)["max"]
    assert one_sigma < bound <= 2.5 * one_sigma


def test_weak_locations_are_where_an_uncertain_twist_moves_lengths_most():
    # a shoulder twist tilts the arm: the rising space diagonals between opposite corners change most
    weak = weak_locations(NOMINAL, one_parameter("alpha1", 0.5), STATION, n=4)
    assert set(weak) == {("A1", 0.0), ("J15", 80.0), ("A15", 0.0), ("J1", 80.0)}


def test_the_decision_rule_fails_what_the_points_cannot_see():
    """A calibration error the four points are blind to (the null space of their Jacobian) that
    moves lengths elsewhere by millimetres: the measured test passes, the volume rule fails it."""
    from calibrate.simulate import simulate_poses
    from calibrate.verification import VerificationPoses, measured_tips_jacobian, verify_model
    from calibrate.worst_case import _point_jacobians, volume_points

    plan = [("E8", 40.0, "up"), ("E8", 40.0, "down"), ("F8", 40.0, "up"), ("F8", 40.0, "down")]
    counts, nominal = simulate_poses(NOMINAL, STATION, plan, np.random.default_rng(0))
    jac = measured_tips_jacobian(ArmModel.of(NOMINAL, STATION), counts).reshape(-1, N_PARAMS)
    _, _, vt = np.linalg.svd(jac)
    blind = vt[jac.shape[0]:]  # directions the points do not see
    vol = _point_jacobians(NOMINAL, STATION, volume_points(STATION)).reshape(-1, N_PARAMS)
    v = blind[np.argmax(np.linalg.norm(vol @ blind.T, axis=0))]
    v = v * 3e-3 / np.max(np.abs(vol @ v))  # up to 3 mm at the tip somewhere in the volume
    tags = {"holes": [p[0] for p in plan], "heights_mm": [p[1] for p in plan], "elbows": [p[2] for p in plan]}
    seen = verify_model(ArmModel.of(NOMINAL, STATION), VerificationPoses.of(counts, nominal, **tags), STATION, MPE,
                        covariance=np.zeros((N_PARAMS, N_PARAMS)))
    assert seen.passed and seen.volume.worst_ratio_k2 < 1.0
    blind_cal = verify_model(ArmModel.of(NOMINAL, STATION), VerificationPoses.of(counts, nominal, **tags), STATION, MPE, covariance=np.outer(v, v))
    assert not any("lengths exceed" in f for f in blind_cal.failures)  # every measured length is fine
    assert not blind_cal.passed and blind_cal.volume.worst_ratio_k2 > 1.0
    assert any("the volume the test did not measure" in f for f in blind_cal.failures)



def _finding(cause, estimate, p_value, large_enough=False):
    from calibrate.systematic import Finding

    return Finding(cause, "-", estimate, 0.0, 1, 1, p_value, large_enough, "-")


def test_a_probable_error_of_the_probe_the_plate_or_an_encoder_widens_the_bound_by_its_size():
    from calibrate.systematic import Finding
    from calibrate.worst_case import P_MODEL_ERROR, model_error_mm

    probe = _finding("probe_changed", (-0.25,), 0.001)  # below its alarm (p < 0.001 and large enough)
    assert model_error_mm([probe], STATION) == pytest.approx(0.25)
    # an estimate the model explains (p at the limit or above) adds nothing; an alarm (the fit fails) adds its size
    likely = _finding("probe_changed", (0.2,), P_MODEL_ERROR)
    assert model_error_mm([likely], STATION) == 0.0
    alarm = _finding("probe_changed", (0.9,), 1e-5, large_enough=True)
    assert model_error_mm([alarm, likely], STATION) == pytest.approx(0.9)
    # a plate moved by (0.3, 0.4, 0) mm and not turned: its shift; the terms of several tests add
    plate = _finding("plate_moved", (0.3, 0.4, 0.0, 0.0), 0.005)
    assert model_error_mm([plate, probe], STATION) == pytest.approx(0.5 + 0.25)
    turned = model_error_mm([_finding("plate_moved", (0.0, 0.0, 0.0, 0.1), 0.005)], STATION)
    assert 0.1 * np.pi / 180 * 100 < turned < 0.1 * np.pi / 180 * 1000  # the turn times a radius of 0.1-1 m
    # an encoder harmonic: what the fit leaves of it at the poses
    encoder = Finding("encoder_error", "-", (0.4, 10.0), 0.0, 2, 6, 0.004, True, "-", left_mm=0.35)
    assert model_error_mm([encoder, probe], STATION) == pytest.approx(0.35 + 0.25)
