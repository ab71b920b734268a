"""Which encoder terms a plan's poses hold: :func:`calibrate.plan.term_hold` against the selection rule."""

from __future__ import annotations

import numpy as np
import pytest

from calibrate.encoder_select import MIN_DATA_FRACTION
from calibrate.fit import run_calibration
from calibrate.kinematics import counts_to_angles_deg
from calibrate.options import FitOptions
from calibrate.params import ZERO
from calibrate.plan import term_hold
from calibrate.setups import placement_columns_mm
from calibrate.simulate import capture_plan, perturbed_arm, simulate_poses
from calibrate.station import StationConfig, plate_centre_xy_m

STATION = StationConfig()
SEED = 9790  # an arm no rule was chosen on


@pytest.fixture(scope="module")
def default_poses():
    """The default 60-pose plan as one arm reads it: its true arm, counts, targets and joint angles."""
    rng = np.random.default_rng(SEED)
    true = perturbed_arm(STATION, np.random.default_rng(SEED))
    counts, targets = simulate_poses(true, STATION, capture_plan(STATION, 60, rng), rng)
    angles = counts_to_angles_deg(counts, true[ZERO], STATION.encoders.signs, STATION.encoders.counts_per_turn)
    return true, counts, targets, angles


def test_the_default_plan_holds_joint_3s_first_harmonic_and_not_joint_1s_nor_2s(default_poses):
    true, _, _, angles = default_poses
    held = {t: term_hold(STATION, true, angles, t) for t in ((1, 1), (2, 1), (3, 1))}
    assert held[(3, 1)].held >= MIN_DATA_FRACTION
    assert held[(1, 1)].held < MIN_DATA_FRACTION and held[(2, 1)].held < MIN_DATA_FRACTION
    # what takes them: each joint's cos coefficient is its zero's alias over the angles the plate reaches
    assert held[(1, 1)].absorbed_by[0] == "zero1" and held[(2, 1)].absorbed_by[0] == "zero2"
    assert held[(1, 1)].correlation[0] > 0.9 and held[(2, 1)].correlation[0] > 0.9


def test_it_is_the_selection_rules_own_data_fraction(default_poses):
    """The fit's first screen scores every term at its fitted arm; the plan's figure at the true arm
    is the same decision and the same number to within the linearisation's difference."""
    true, counts, targets, angles = default_poses
    report = run_calibration(counts, targets, STATION, FitOptions(holdout=False))
    screened = {tuple(t["term"]): t["data_fraction"] for t in report.encoder_selection["trials"][:6]}
    for term, rule in screened.items():
        plan = term_hold(STATION, true, angles, term).held
        assert plan == pytest.approx(rule, abs=0.02)
        assert (plan >= MIN_DATA_FRACTION) == (rule >= MIN_DATA_FRACTION)


def test_a_placement_carried_as_free_takes_information_and_never_adds_it(default_poses):
    """Half the poses marked as a second plate setup whose placement is fitted: joint 3's term, held
    by the elbow's range within each setup, stays held; no data fraction rises."""
    true, _, targets, angles = default_poses
    cx, cy = plate_centre_xy_m(STATION.plate)
    cols = placement_columns_mm(targets * 1e3, (cx * 1e3, cy * 1e3))
    cols[: len(cols) // 2] = 0.0
    for term in ((1, 1), (3, 1)):
        alone, placed = term_hold(STATION, true, angles, term), term_hold(STATION, true, angles, term, cols)
        assert all(p <= a + 1e-9 for p, a in zip(placed.data_fraction, alone.data_fraction))
    assert term_hold(STATION, true, angles, (3, 1), cols).held >= MIN_DATA_FRACTION
