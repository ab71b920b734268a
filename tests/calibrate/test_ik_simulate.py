"""Inverse kinematics and the simulated arm."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calibrate.errors import InputError
from calibrate.ik import elbow_of, inverse_kinematics_deg
from calibrate.kinematics import counts_to_angles_deg, forward_kinematics_m, tip_from_counts_m
from calibrate.params import ZERO, nominal_vector
from calibrate.simulate import capture_plan, perturbed_arm, simulate_poses
from calibrate.station import StationConfig, all_holes

STATION = StationConfig()
NOMINAL = nominal_vector(STATION)
PERTURBED = perturbed_arm(STATION, np.random.default_rng(7))


@pytest.mark.parametrize("arm", ["nominal", "perturbed"])
@pytest.mark.parametrize("elbow", ["up", "down"])
@pytest.mark.parametrize("height_mm", STATION.plate.heights_mm)
def test_ik_round_trips_every_hole(arm, elbow, height_mm):
    params = NOMINAL if arm == "nominal" else PERTURBED
    for hole in all_holes(STATION.plate, height_mm):
        angles = inverse_kinematics_deg(params, hole.position_m, elbow, STATION)
        tip = forward_kinematics_m(params, angles[None, :])[0]
        assert np.linalg.norm(tip - hole.position_m) < 1e-9, hole.label
        assert elbow_of(angles) == elbow
        for value, (lo, hi) in zip(angles, STATION.arm.joint_limits_deg):
            assert lo <= value <= hi


def test_elbow_is_the_sign_of_theta3():
    assert elbow_of(np.array([0.0, 0.0, 10.0])) == "up"
    assert elbow_of(np.array([0.0, 0.0, -10.0])) == "down"
    assert elbow_of(np.array([[0, 0, 5.0], [0, 0, -5.0]])).tolist() == ["up", "down"]


def test_unreachable_point_is_an_input_error():
    with pytest.raises(InputError, match="out of the arm's reach"):
        inverse_kinematics_deg(NOMINAL, [0.5, 0.0, 0.0], "up", STATION)
    with pytest.raises(InputError, match="reach"):
        inverse_kinematics_deg(NOMINAL, [-0.51, 0.0, 0.10], "down", STATION)


def test_joint_limit_is_an_input_error():
    limited = STATION.model_copy(
        update={"arm": STATION.arm.model_copy(update={"joint_limits_deg": ((-10, 10), (-120, 120), (-170, 170))})}
    )
    with pytest.raises(InputError, match="joint limit"):
        inverse_kinematics_deg(NOMINAL, [-0.3, -0.14, 0.0], "up", limited)


def test_perturbed_arm_has_realistic_errors():
    rng = np.random.default_rng(1)
    diff = perturbed_arm(STATION, rng) - NOMINAL
    lengths = np.abs(diff[[4, 5, 6, 7, 8, 9, 10]])
    assert np.all((lengths >= 0.5e-3) & (lengths <= 2e-3))
    assert np.all((np.abs(diff[:3]) >= 0.2) & (np.abs(diff[:3]) <= 1.0))
    assert diff[3] == 0.0 and diff[11] == 0.0
    assert np.all(np.abs(diff[ZERO]) < 1.0)


def test_capture_plan_is_spread():
    plan = capture_plan(STATION, 60, np.random.default_rng(2))
    assert len(plan) == 60
    assert {h for _, h, _ in plan} == set(STATION.plate.heights_mm)
    assert [e for *_, e in plan].count("up") == 30
    for height in STATION.plate.heights_mm:
        elbows = {e for _, h, e in plan if h == height}
        assert elbows == {"up", "down"}
    assert len({label for label, *_ in plan}) == 60


@pytest.mark.parametrize("signs", [(1, 1, 1), (1, -1, 1)])
def test_simulated_counts_are_the_true_arms_truncated_readings(signs):
    station = STATION.model_copy(
        update={"encoders": STATION.encoders.model_copy(update={"signs": signs})}
    )
    rng = np.random.default_rng(3)
    plan = capture_plan(station, 30, rng)
    counts, targets = simulate_poses(PERTURBED, station, plan, rng)
    assert counts.dtype.kind == "i" and counts.shape == (30, 3)
    assert np.all((counts >= 0) & (counts <= 1023))
    # the true shaft angle lies inside the bin the count names: read back as the
    # bin's centre with the true zeros, it is off by at most half a count
    step = 360.0 / 1024
    true_angles = np.array(
        [inverse_kinematics_deg(PERTURBED, t, e, station) for t, (_, _, e) in zip(targets, plan)]
    )
    read = counts_to_angles_deg(counts, PERTURBED[ZERO], signs)
    delta = (true_angles - read) * np.asarray(signs)
    delta = (delta + 180) % 360 - 180
    assert np.all(np.abs(delta) <= 0.5 * step + 1e-9)
    assert abs(np.mean(delta)) < 0.1 * step  # no half-count bias
    # and the tip predicted from them lies within the quantisation error
    tips = tip_from_counts_m(PERTURBED, counts, signs)
    assert np.max(np.linalg.norm(tips - targets, axis=1)) < 0.46 * np.deg2rad(3 * step)


def test_jitter_moves_readings():
    plan = capture_plan(STATION, 20, np.random.default_rng(4))
    c0, _ = simulate_poses(PERTURBED, STATION, plan, np.random.default_rng(5))
    c1, _ = simulate_poses(PERTURBED, STATION, plan, np.random.default_rng(5), jitter_counts=2.0)
    assert np.any(c0 != c1)
    assert np.max(np.abs(c0 - c1)) < 20


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    col=st.sampled_from("ABCDEFGHIJ"),
    row=st.integers(1, 15),
    height=st.sampled_from([0.0, 40.0, 80.0]),
    elbow=st.sampled_from(["up", "down"]),
)
def test_ik_round_trips_any_perturbed_arm(seed, col, row, height, elbow):
    from calibrate.station import plate_hole

    params = perturbed_arm(STATION, np.random.default_rng(seed), perturb_de=True)
    hole = plate_hole(STATION.plate, f"{col}{row}", height)
    angles = inverse_kinematics_deg(params, hole.position_m, elbow, STATION)
    assert np.linalg.norm(forward_kinematics_m(params, angles[None])[0] - hole.position_m) < 1e-9
    assert elbow_of(angles) == elbow


def test_unreachable_plan_entry_names_the_hole():
    far = STATION.model_copy(update={"plate": STATION.plate.model_copy(update={"origin_x_m": 0.2})})
    with pytest.raises(InputError, match=r"plan entry 1 \(A1 at 0 mm, elbow up\)"):
        simulate_poses(NOMINAL, far, [("A1", 0.0, "up")], np.random.default_rng(0))


@pytest.mark.parametrize("elbow", ["up", "down"])
def test_many_points_at_once_agree_with_one_at_a_time(elbow):
    """The vectorised solver gives the same angles, and refuses the same points, as the one-point solver:
    inside and outside the reach, and past a joint limit."""
    from calibrate.ik import inverse_kinematics_many_deg

    limited = STATION.model_copy(
        update={"arm": STATION.arm.model_copy(update={"joint_limits_deg": ((-170, -10), (-120, 120), (-170, 170))})}
    )
    grid = np.stack(np.meshgrid(np.linspace(-0.7, 0.7, 9), np.linspace(-0.7, 0.7, 9), np.linspace(-0.3, 0.5, 5)),
                    axis=-1).reshape(-1, 3)
    tips = np.vstack([grid, [h.position_m for h in all_holes(STATION.plate, 40.0)], [[np.nan, 0.0, 0.0]]])
    for station in (STATION, limited):
        angles, reached = inverse_kinematics_many_deg(PERTURBED, tips, elbow, station)
        for tip, a, ok in zip(tips, angles, reached):
            try:
                one = inverse_kinematics_deg(PERTURBED, tip, elbow, station)
            except InputError:
                assert not ok and np.all(np.isnan(a)), tip
                continue
            assert ok and np.abs(a - one).max() < 1e-8, tip
        assert 0 < reached.sum() < len(tips)  # both kinds of points are there


@pytest.mark.parametrize("signs", [(1, 1, 1), (1, -1, 1)])
def test_an_encoders_harmonic_error_is_in_its_readings_and_nowhere_else(signs):
    from calibrate.simulate import EncoderHarmonics

    station = STATION.model_copy(update={"encoders": STATION.encoders.model_copy(update={"signs": signs})})
    plan = capture_plan(station, 30, np.random.default_rng(4))
    enc = EncoderHarmonics.one_joint(2, 0.4, 30.0)
    counts, targets = simulate_poses(PERTURBED, station, plan, np.random.default_rng(5), encoder_error=enc)
    exact, same_targets = simulate_poses(PERTURBED, station, plan, np.random.default_rng(5))
    assert np.array_equal(targets, same_targets) and np.array_equal(counts[:, [0, 2]], exact[:, [0, 2]])
    true_angles = np.array([inverse_kinematics_deg(PERTURBED, t, e, station) for t, (_, _, e) in zip(targets, plan)])
    phi = (true_angles[:, 1] - PERTURBED[ZERO][1]) * signs[1]  # the encoder's own angle
    read = (counts_to_angles_deg(counts, PERTURBED[ZERO], signs)[:, 1] - PERTURBED[ZERO][1]) * signs[1]
    error = (read - phi + 180) % 360 - 180
    expected = 0.4 * np.sin(np.deg2rad(phi) + np.deg2rad(30.0))
    assert np.all(np.abs(error - expected) <= 0.5 * 360 / 1024 + 1e-9)  # the harmonic, within half a count
    assert np.array_equal(enc.error_deg(np.zeros((1, 3))), [[0.0, 0.4 * np.sin(np.deg2rad(30.0)), 0.0]])


def test_a_re_clamped_plate_moves_where_the_tip_rests_not_the_tags():
    from calibrate.simulate import PlateSetup
    from calibrate.station import plate_centre_xy_m

    plan = capture_plan(STATION, 20, np.random.default_rng(6))
    setup = PlateSetup(dx_mm=1.0, dy_mm=-0.5, dz_mm=0.2, rotation_deg=0.2)
    counts, targets = simulate_poses(PERTURBED, STATION, plan, np.random.default_rng(7), plate_setup=setup)
    _, tagged = simulate_poses(PERTURBED, STATION, plan, np.random.default_rng(7))
    assert np.array_equal(targets, tagged)
    moved = setup.moved_m(targets, plate_centre_xy_m(STATION.plate))
    tips = tip_from_counts_m(PERTURBED, counts, STATION.encoders.signs)
    step = 360.0 / 1024
    assert np.max(np.linalg.norm(tips - moved, axis=1)) < 0.46 * np.deg2rad(3 * step)  # at the moved holes
    centre = np.array([*plate_centre_xy_m(STATION.plate), 0.0])
    assert np.allclose(setup.moved_m(centre[None, :], plate_centre_xy_m(STATION.plate))[0] - centre,
                       [1e-3, -0.5e-3, 0.2e-3])  # the centre only shifts
