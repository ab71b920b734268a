"""Goodness of fit, grouped folds and the noise estimate, each guard on hand-made data.

The simulated sets are fixed (seeded) and their figures far from the limits
(a mis-tagged session: χ²/dof in the hundreds against about 1), so every
assertion is a decision, not luck.
"""

import numpy as np
import pytest

from calibrate.fit import FitOptions, joint_noise_from_spreads, run_calibration
from calibrate.gof import P_IMPROBABLE, PoseTags, goodness_of_fit, location_multiplicity
from calibrate.metrics import cv_folds
from calibrate.readiness import calibration_readiness
from calibrate.simulate import capture_plan, perturbed_arm, simulate_poses
from calibrate.station import StationConfig

STATION = StationConfig()


def tags_of(plan, sessions):
    return PoseTags(sessions=sessions, heights_mm=[z for _, z, _ in plan], elbows=[e for *_, e in plan],
                    holes=[h for h, *_ in plan])


@pytest.fixture(scope="module")
def arm():
    rng = np.random.default_rng(17)
    return perturbed_arm(STATION, rng)


# ------------------------------------------------------------ χ² by hand


def test_residuals_at_the_noise_model_are_probable_and_three_times_them_are_noise():
    n = 40
    # whitened residuals whose sum of squares is exactly the dof: probability about one half
    r = np.ones((n, 3)) * np.sqrt((3 * n - 10) / (3 * n))
    tags = PoseTags(sessions=[i % 2 for i in range(n)], heights_mm=[(0.0, 40.0)[i % 2] for i in range(n)],
                    elbows=["up", "down"] * (n // 2))
    ok = goodness_of_fit(r, np.ones(n), 10.0, tags)
    assert ok.dof == pytest.approx(110.0) and ok.chi2_per_dof == pytest.approx(1.0)
    assert 0.3 < ok.p_value < 0.7 and not ok.improbable and ok.cause == ""
    noisy = goodness_of_fit(3.0 * r, np.ones(n), 10.0, tags)  # the same excess in every group
    assert noisy.improbable and noisy.p_value < P_IMPROBABLE
    assert noisy.cause == "noise" and "noise above quantisation" in noisy.advice
    assert "coverage" not in noisy.advice
    assert {g.kind for g in noisy.groups} == {"session", "height", "elbow"}


def test_one_session_carrying_the_excess_is_named():
    n = 40
    r = np.full((n, 3), 0.95)
    r[:10] *= 6.0  # session 0 only
    tags = PoseTags(sessions=[0] * 10 + [1] * 15 + [2] * 15)
    gof = goodness_of_fit(r, np.ones(n), 10.0, tags)
    assert gof.improbable and gof.cause == "group" and "session 0 (10 poses) carries it" in gof.advice


def test_locations_grouped_in_one_sort_are_the_keys_groups():
    from calibrate.gof import location_groups, location_keys

    rng = np.random.default_rng(3)
    targets = rng.integers(0, 4, (500, 3)) * 0.02 + rng.integers(0, 2, (500, 3)) * 2e-6  # µm apart: distinct
    elbows = [("up", "down", None)[i] for i in rng.integers(0, 3, 500)]
    groups, n = location_groups(targets, elbows)
    assert groups.tolist() == location_multiplicity(location_keys(targets, elbows))[0].tolist()
    assert n == len(set(location_keys(targets, elbows)))
    assert location_groups(np.zeros((0, 3)), [])[1] == 0


def test_equal_rows_are_grouped_exactly_even_when_their_hashes_collide(monkeypatch):
    import calibrate.repeats as repeats

    keys = np.array([[1, 2], [3, 4], [1, 2], [5, 6], [3, 4], [1, 2]])
    expect = [0, 1, 0, 2, 1, 0]
    assert repeats.row_groups(keys)[0].tolist() == expect
    monkeypatch.setattr(repeats, "_row_hash", lambda k: np.zeros(len(k), dtype=np.uint64))  # every row collides
    groups, n = repeats.row_groups(keys)
    assert groups.tolist() == expect and n == 3
    assert repeats.distinct_readings(np.array([[1, 2, 3], [1, 2, 3], [1, 2, 4]]), np.zeros((3, 3))) == (2, 1)


def test_copies_of_a_location_count_once():
    keys = [(1, 2, 3, "up"), (1, 2, 3, "up"), (4, 5, 6, "up"), (1, 2, 3, "down")]
    groups, mult = location_multiplicity(keys)
    assert groups.tolist() == [0, 0, 1, 2] and mult.tolist() == [2, 2, 1, 1]
    r = np.ones((4, 3)) / np.sqrt(mult)[:, None]
    gof = goodness_of_fit(r, mult, 0.0)
    assert gof.dof == pytest.approx(9.0) and gof.chi2 == pytest.approx(9.0)


# ------------------------------------------------------------ grouped folds


def test_folds_never_split_a_location():
    groups = np.repeat(np.arange(12), 3)  # 12 locations, 3 copies each
    folds = cv_folds(len(groups), np.random.default_rng(0), groups=groups)
    assert folds is not None and len(folds) == 5
    assert sorted(np.concatenate(folds).tolist()) == list(range(36))
    for f in folds:
        assert set(groups[f]).isdisjoint(set(np.delete(groups, f)))
    assert cv_folds(24, np.random.default_rng(0), groups=np.repeat(np.arange(7), 4)[:24]) is None


def test_readiness_counts_distinct_locations():
    assert calibration_readiness(24).ok
    r = calibration_readiness(24, n_locations=6)
    assert not r.ok and "6 locations" in r.reason and "2 more" in r.reason
    assert calibration_readiness(24, n_locations=8).ok


def test_repeated_poses_are_held_out_whole(arm):
    rng = np.random.default_rng(5)
    plan = capture_plan(STATION, 8, rng) * 3
    counts, targets = simulate_poses(arm, STATION, plan, rng)
    rep = run_calibration(counts, targets, STATION, tags=tags_of(plan, [1] * 24))
    assert rep.n_locations == 8
    assert "leave-one-location-out" in rep.holdout_note and "8 locations for 24 poses" in rep.holdout_note
    assert any("24 poses at 8 distinct locations (16 repeats)" in n for n in rep.notes)
    # the same eight poses once: the same fit (copies weigh one location) and the same degrees of freedom
    once = run_calibration(counts[:8], targets[:8], STATION, FitOptions(holdout=False))
    np.testing.assert_allclose(rep.estimated, once.estimated, rtol=0, atol=1e-6)  # solver tolerance
    assert rep.goodness_of_fit["dof"] == pytest.approx(once.goodness_of_fit["dof"])


# ------------------------------------------------------------ session checks


def test_a_session_tagged_one_gauge_block_too_high_is_named(arm):
    rng = np.random.default_rng(6)
    plan = capture_plan(STATION, 45, rng)
    counts, targets = simulate_poses(arm, STATION, plan, rng)
    wrong = np.array([z == 40.0 for _, z, _ in plan])
    targets = targets.copy()
    targets[wrong, 2] += 0.040  # the 40 mm session tagged 80 mm
    sessions = [{0.0: 1, 40.0: 2, 80.0: 3}[z] for _, z, _ in plan]
    tagged = [(h, 80.0 if z == 40.0 else z, e) for h, z, e in plan]
    rep = run_calibration(counts, targets, STATION, tags=tags_of(tagged, sessions))
    gof = rep.goodness_of_fit
    assert rep.improbable and gof["cause"] == "session_height"
    assert "session 2 (15 poses)" in gof["advice"] and "40 mm too high" in gof["advice"]
    clean = run_calibration(counts[~wrong], targets[~wrong], STATION)
    assert not clean.improbable


def test_a_session_with_another_probe_is_named(arm):
    rng = np.random.default_rng(7)
    plan = capture_plan(STATION, 48, rng)
    c1, t1 = simulate_poses(arm, STATION, plan[:24], rng)
    longer = arm.copy()
    longer[7] += 0.002  # a3: the probe 2 mm longer
    c2, t2 = simulate_poses(longer, STATION, plan[24:], rng)
    rep = run_calibration(np.vstack([c1, c2]), np.vstack([t1, t2]), STATION, tags=tags_of(plan, [1] * 24 + [2] * 24))
    gof = rep.goodness_of_fit
    assert rep.improbable and gof["cause"] == "mixed_probes" and "mix probes" in gof["advice"]
    shift = max((s for s in gof["shifts"] if s["kind"] == "probe_mm"), key=lambda s: s["chi2_gain"])
    assert abs(abs(shift["value_mm"]) - 2.0) < 0.5


# ------------------------------------------------------------ the noise that is there


def test_noise_without_spreads_is_estimated_from_chi2_and_widens_the_uncertainty(arm):
    rng = np.random.default_rng(8)
    plan = capture_plan(STATION, 36, rng)
    counts, targets = simulate_poses(arm, STATION, plan, rng, jitter_counts=1.0)
    rep = run_calibration(counts, targets, STATION, tags=tags_of(plan, [1] * 36))
    assert rep.improbable and rep.goodness_of_fit["cause"] == "noise"
    assert rep.noise["source"] == "chi2" and 0.5 < max(rep.noise["joint_counts"]) < 2.0
    assert any("estimated from the residuals' χ²" in n for n in rep.notes)
    quiet = run_calibration(*simulate_poses(arm, STATION, plan, np.random.default_rng(8)), STATION, FitOptions(holdout=False))
    assert not quiet.improbable and quiet.noise is None
    assert rep.volume_uncertainty_mm["max"] > 2.0 * quiet.volume_uncertainty_mm["max"]


def test_measured_spreads_weight_the_fit_and_name_the_noise(arm):
    rng = np.random.default_rng(9)
    plan = capture_plan(STATION, 36, rng)
    counts, targets = simulate_poses(arm, STATION, plan, rng, jitter_counts=1.0)
    sd = np.full((36, 3), 1.0)
    sd[:4] = np.nan  # poses without a spread take the pooled one
    noise = joint_noise_from_spreads(sd)
    assert np.all(noise == 1.0)
    assert joint_noise_from_spreads(np.full((3, 3), np.nan)) is None
    rep = run_calibration(counts, targets, STATION, tags=tags_of(plan, [1] * 36), joint_noise_counts=noise)
    assert not rep.improbable
    assert rep.noise["source"] == "spreads" and rep.noise["above_quantisation"]
    assert any("measured from the poses' count spreads" in n for n in rep.notes)
