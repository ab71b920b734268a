"""The board's encoders follow its simulated TRUE arm."""

from __future__ import annotations

import numpy as np
import pytest

from calibrate.errors import InputError
from calibrate.kinematics import angles_to_counts, forward_kinematics_m, tip_from_counts_m
from calibrate.params import ZERO, nominal_vector
from calibrate.simulate import perturbed_arm
from calibrate.station import StationConfig, plate_hole
from daq.enc3.codec import EncoderWord, Read, Sample
from firmware_sim.api import BoardSpec
from firmware_sim.board import SimulatedBoard

pytestmark = pytest.mark.timeout(60)

STATION = StationConfig()
STEP_DEG = 360.0 / 1024


def one_count_bound_m(params: np.ndarray, angles_deg: np.ndarray) -> float:
    """How far the tip moves when every joint moves by one count (triangle bound)."""
    base = forward_kinematics_m(params, angles_deg[None, :])[0]
    total = 0.0
    for j in range(3):
        moved = angles_deg.copy()
        moved[j] += STEP_DEG
        total += float(np.linalg.norm(forward_kinematics_m(params, moved[None, :])[0] - base))
    return total


def test_default_true_arm_is_the_seeded_perturbed_arm():
    b = SimulatedBoard(BoardSpec(seed=5))
    expected = perturbed_arm(STATION, np.random.default_rng(5))
    assert np.array_equal(b.true_params, expected)
    assert not np.allclose(b.true_params, nominal_vector(STATION))


@pytest.mark.parametrize(
    "hole,height_mm,elbow",
    [("C7", 40, "up"), ("C7", 40, "down"), ("A1", 0, "up"), ("J15", 80, "down"), ("E8", 80, "up")],
)
def test_pose_by_hole_reads_counts_of_the_true_arm(hole, height_mm, elbow):
    b = SimulatedBoard(BoardSpec(seed=3))
    angles = b.set_pose(hole, height_mm, elbow)
    target = np.array(plate_hole(STATION.plate, hole, height_mm).position_m)
    assert np.linalg.norm(b.true_tip_m - target) < 1e-9
    assert (angles[2] > 0) == (elbow == "up")
    counts = np.array(b.counts)
    tip = tip_from_counts_m(b.true_params, counts[None, :], STATION.encoders.signs)[0]
    err = float(np.linalg.norm(tip - target))
    assert err <= one_count_bound_m(b.true_params, angles)
    # the counts are the truncated readings, not rounded: the true angle is
    # at or above the angle the count reads, by less than one count
    read_deg = b.true_params[ZERO] + counts * STEP_DEG
    excess = (angles - read_deg) % 360.0
    assert np.all(excess < STEP_DEG + 1e-9)


def test_pose_by_hole_goes_out_in_the_sample_words(board, client):
    board.set_pose("G3", 40, "down")
    client.send(Read())
    sample = client.expect(Sample)
    decoded = [EncoderWord.decode(w) for w in sample.words]
    assert [w.count for w in decoded] == list(board.counts)
    assert all(w.valid and not w.magnet_warning for w in decoded)


def test_joint_angles_read_their_counts():
    b = SimulatedBoard(BoardSpec(seed=2))
    b.set_joint_angles_deg((10.0, -20.0, 95.0))
    expected = angles_to_counts(np.array([[10.0, -20.0, 95.0]]), b.true_params[ZERO])[0]
    assert list(b.counts) == expected.tolist()
    assert np.allclose(b.true_tip_m, forward_kinematics_m(b.true_params, np.array([[10.0, -20.0, 95.0]]))[0])


def test_explicit_true_params_are_used():
    p = nominal_vector(STATION)
    b = SimulatedBoard(BoardSpec(true_params=p))
    b.set_pose("C7", 0, "up")
    assert np.array_equal(b.true_params, p)


@pytest.mark.parametrize("hole,height,elbow", [("Z9", 0, "up"), ("C7", 10, "up"), ("C7", 0, "sideways")])
def test_bad_pose_is_refused_and_the_pose_kept(hole, height, elbow):
    b = SimulatedBoard()
    before = b.counts
    with pytest.raises(InputError):
        b.set_pose(hole, height, elbow)
    assert b.counts == before


def test_a_moving_arm_is_latched_where_it_is_at_each_sample(board, client):
    still, moved = (10.0, -20.0, 95.0), (10.0, -20.0, 95.0 + 5 * STEP_DEG)
    switch = board.now + 0.3  # the board's clock
    board.set_motion(lambda t: still if t < switch else moved)
    zeros = board.true_params[ZERO]
    client.send(Read())
    before = client.expect(Sample)
    client.away(switch - board.now + 0.05)
    client.send(Read())
    after = client.expect(Sample)
    board.set_motion(None)  # held where it was last latched
    want = angles_to_counts(np.array([still, moved]), zeros)
    assert [EncoderWord.decode(w).count for w in before.words] == want[0].tolist()
    assert [EncoderWord.decode(w).count for w in after.words] == want[1].tolist() == list(board.counts)
