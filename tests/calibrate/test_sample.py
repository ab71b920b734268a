"""The stratified sample a very large station's fit reads (pure)."""

import numpy as np

from calibrate.gof import location_groups
from calibrate.sample import fit_sample, stratified_rows


def _station_of(copies: int, locations: int = 30) -> tuple[np.ndarray, list[str]]:
    """``copies`` poses at each of ``locations`` plate locations, interleaved as a station takes them."""
    rng = np.random.default_rng(3)
    spots = np.round(rng.uniform(-0.1, 0.1, (locations, 3)), 3)
    which = np.tile(np.arange(locations), copies)
    return spots[which], ["up" if i % 2 else "down" for i in which]


def test_every_pose_is_fitted_up_to_the_limit():
    targets, elbows = _station_of(4)
    sample = fit_sample(targets, elbows, seed=0, max_poses=len(targets))
    assert sample.everything and sample.rows.tolist() == list(range(len(targets)))
    assert sample.describe() == f"all {len(targets)} poses fitted"


def test_above_the_limit_every_location_keeps_its_share_and_a_rerun_fits_the_same_poses():
    targets, elbows = _station_of(10)  # 300 poses at 30 locations
    sample = fit_sample(targets, elbows, seed=4, max_poses=90)
    groups, n_loc = location_groups(targets, elbows)
    kept = np.bincount(groups[sample.rows], minlength=n_loc)
    assert not sample.everything and sample.per_location == 3 and kept.tolist() == [3] * n_loc
    assert np.all(np.diff(sample.rows) > 0)
    assert fit_sample(targets, elbows, seed=4, max_poses=90).rows.tolist() == sample.rows.tolist()
    assert fit_sample(targets, elbows, seed=5, max_poses=90).rows.tolist() != sample.rows.tolist()
    assert "90 of the 300 poses" in sample.describe() and "at most 3 copies" in sample.describe()


def test_more_locations_than_the_limit_fits_one_pose_of_that_many():
    targets, elbows = _station_of(2, locations=50)
    groups, n_loc = location_groups(targets, elbows)
    rows = stratified_rows(groups, n_loc, 20, np.random.default_rng(1))
    assert len(rows) == 20 and len(set(groups[rows].tolist())) == 20
    evenly = stratified_rows(groups, n_loc, 20)  # no rng: the first copy of evenly spaced locations
    assert len(evenly) == 20 and np.all(np.diff(evenly) > 0)
