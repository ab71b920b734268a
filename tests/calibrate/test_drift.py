"""The drift of the zeros against the calibration in service: each night's offsets and the detector."""

import datetime as dt

import numpy as np
import pytest

from calibrate.arm import ArmModel
from calibrate.drift import MeanDrift, NightOffsets, detect_drift, night_offsets
from calibrate.params import INDEX, ZERO
from calibrate.simulate import capture_plan, perturbed_arm, simulate_poses
from calibrate.station import StationConfig

STATION = StationConfig()
DAY0 = dt.date(2026, 12, 17)


def _night(n, offset2, se=0.02, night_se=None):
    """Night ``n``: joint 2's zero offset (deg); ``se`` with the calibration's share, ``night_se`` without."""
    ns = se if night_se is None else night_se
    return NightOffsets(DAY0 + dt.timedelta(days=n), 24, (0.0, offset2, 0.0), (se, se, se), (0, 0, 0), (1, 1, 1),
                        (ns, ns, ns))


def test_a_steady_drift_is_named_with_its_joint_rate_and_start():
    nights = [_night(1, 0.01), _night(2, 0.002), _night(3, 0.065), _night(4, 0.125)]  # moving from night 3
    (d,) = detect_drift(nights, DAY0)
    assert d.joint == 2 and d.rule == "Shewhart" and d.since == DAY0 + dt.timedelta(days=3)
    assert d.rate_deg_per_day == pytest.approx(0.06, abs=0.01)
    assert d.words().startswith("joint 2 zero moving about +0.06°/day since 2026-12-20")


def test_a_slow_drift_is_named_by_the_cusum_before_any_night_is_beyond_three_sigma():
    # the calibration's own error dominates se (0.1°), so no night is beyond 3 se; the change from night
    # to night is measured to 0.03°: the CUSUM of the changes since night 1 is 0.21, 1.12, 2.74, 5.07
    nights = [_night(n, 0.03 * n, se=0.1, night_se=0.03) for n in range(1, 6)]
    assert detect_drift(nights[:4], DAY0) == []
    (d,) = detect_drift(nights, DAY0)
    assert d.rule == "CUSUM" and d.joint == 2 and d.since == DAY0 + dt.timedelta(days=4)  # s 1.2 and 1.5 > 1
    assert d.rate_deg_per_day == pytest.approx(0.03)


def test_the_calibrations_own_error_is_not_a_drift():
    # the same offset every night (the calibration's error as these poses see it): no change to sum
    nights = [_night(n, 0.25, se=0.1, night_se=0.03) for n in range(1, 15)]
    assert detect_drift(nights, DAY0) == []


def _mean_night(n, mean_x, se=0.02):
    """Night ``n``: zeros still, the residual mean x the zeros leave at ``mean_x`` mm."""
    z = (0.0, 0.0, 0.0)
    return NightOffsets(DAY0 + dt.timedelta(days=n), 24, z, (0.02,) * 3, z, (1, 1, 1), (0.02,) * 3,
                        left_mean_mm=(mean_x, 0.0, 0.0), left_se_mm=(se,) * 3, left_night_se_mm=(se,) * 3)


def test_a_residual_mean_the_zeros_leave_is_named_as_a_drift_of_its_axis():
    nights = [_mean_night(1, 0.01), _mean_night(2, -0.01), _mean_night(3, 0.05), _mean_night(4, 0.1)]
    (d,) = detect_drift(nights, DAY0)
    assert isinstance(d, MeanDrift) and d.axis == "x" and d.rule == "Shewhart"
    assert d.since == DAY0 + dt.timedelta(days=3) and d.rate_mm_per_day == pytest.approx(0.05, abs=0.01)
    assert d.words().startswith("residual mean x moving about +0.05")
    assert detect_drift(nights, DAY0, means=False) == []  # the zeros alone do not see it
    assert detect_drift([_mean_night(n, 0.02 * (-1) ** n) for n in range(1, 15)], DAY0) == []


def test_noise_alone_is_not_a_drift_and_an_alarm_of_the_past_is_not_tonight():
    quiet = [_night(n, 0.02 * (-1) ** n) for n in range(1, 15)]  # one standard error either way, night by night
    assert detect_drift(quiet, DAY0) == []
    spike_then_back = [_night(1, 0.2), _night(2, 0.0), _night(3, -0.01)]
    assert [d.rule for d in detect_drift(spike_then_back[:1], DAY0)] == ["Shewhart"]
    assert detect_drift(spike_then_back, DAY0) == []


@pytest.fixture(scope="module")
def arm():
    return perturbed_arm(STATION, np.random.default_rng(21))


def test_night_offsets_recover_a_zero_moved_since_the_calibration(arm):
    rng = np.random.default_rng(5)
    moved = arm.copy()
    moved[ZERO.start + 1] += 0.3
    counts, targets = simulate_poses(moved, STATION, capture_plan(STATION, 24, rng), rng)
    n = night_offsets(DAY0, ArmModel.of(arm, STATION), None, counts, targets)
    assert n.n_poses == 24 and n.zero_offset_deg[1] == pytest.approx(0.3, abs=4 * n.zero_se_deg[1])
    assert abs(n.zero_offset_deg[0]) < 4 * n.zero_se_deg[0] and abs(n.zero_offset_deg[2]) < 4 * n.zero_se_deg[2]
    assert n.to_dict()["night"] == "2026-12-17"
    # the calibration's own uncertainty widens the standard errors
    wider = night_offsets(DAY0, ArmModel.of(arm, STATION), np.eye(15) * 1e-4, counts, targets)
    assert all(w > s for w, s in zip(wider.zero_se_deg, n.zero_se_deg))


def test_the_residual_means_the_zeros_leave_see_a_moved_plate_the_zeros_cannot_explain(arm):
    """The plate 0.5 mm along x (the arm's base a0, as the poses see it): no zero moves beyond 3 se,
    the residual mean x is beyond 4; a zero moved 0.3° leaves no residual mean beyond 3."""
    def night(param, delta):
        rng = np.random.default_rng(5)
        moved = arm.copy()
        moved[param] += delta
        counts, targets = simulate_poses(moved, STATION, capture_plan(STATION, 24, rng), rng)
        return night_offsets(DAY0, ArmModel.of(arm, STATION), np.eye(15) * 1e-10, counts, targets)

    plate = night(INDEX["a0"], 0.5e-3)
    assert all(abs(z) < 3 * se for z, se in zip(plate.zero_offset_deg, plate.zero_se_deg))
    assert plate.left_mean_mm[0] > 4 * plate.left_se_mm[0] and plate.to_dict()["left_mean_mm"][0] > 0.3
    zero = night(ZERO.start + 1, 0.3)
    assert zero.zero_offset_deg[1] > 4 * zero.zero_se_deg[1]
    assert all(abs(m) < 3 * se for m, se in zip(zero.left_mean_mm, zero.left_se_mm))
