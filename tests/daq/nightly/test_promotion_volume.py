"""Promotion on simulated arms: a calibration that predicts the working volume
worse than the active one is never promoted, and no fit claims a gain it did
not make.

Sessions a real station also produces are fitted with the default
calibration: poses at one plate height, with one elbow, and a few poses.
The truth over the whole volume (every hole, height and elbow, the true
arm's counts) decides what "worse" means; the promotion rule sees only what
the nightly job sees.
"""

import numpy as np
import pytest

from calibrate.fit import FitOptions, predict_tip_m, run_calibration
from calibrate.params import nominal_vector
from calibrate.simulate import capture_plan, perturbed_arm, simulate_poses
from calibrate.station import StationConfig
from calibrate.volume import working_volume
from daq.nightly.promotion import (
    ActiveEvaluation,
    DecisionCode,
    PromotionPolicy,
    decide_promotion,
    report_identified,
)
from daq.nightly.run import sum_rms_m

STATION = StationConfig()
NOMINAL = nominal_vector(STATION)
GRID = working_volume(STATION)
GRID_PLAN = [(lab, h, e) for lab, h, e in zip(GRID.labels, GRID.heights_mm.tolist(), GRID.elbows)]


def _volume_error_m(params, vol):
    counts, targets = vol
    err = targets - predict_tip_m(params, counts, STATION)
    return float(np.linalg.norm(np.sqrt(np.mean(err**2, axis=0))))


def _sessions(rng):
    spread = lambda n: capture_plan(STATION, n, rng)  # noqa: E731
    return {
        "height 0": [(lab, 0.0, e) for lab, _, e in spread(40)],
        "height 80": [(lab, 80.0, e) for lab, _, e in spread(40)],
        "elbow up": [(lab, h, "up") for lab, h, _ in spread(40)],
        "elbow down": [(lab, h, "down") for lab, h, _ in spread(40)],
        "6 poses": spread(6),
        "9 poses": spread(9),
    }


@pytest.fixture(scope="module")
def outcomes():
    """Per arm and session: (name, new report, its volume error, [(active label, promoted, active volume error)])."""
    rows = []
    for seed in range(12):
        rng = np.random.default_rng([seed, 21])
        true = perturbed_arm(STATION, rng)
        vol = simulate_poses(true, STATION, GRID_PLAN, rng)
        good_counts, good_targets = simulate_poses(true, STATION, capture_plan(STATION, 60, rng), rng)
        good = run_calibration(good_counts, good_targets, STATION, FitOptions(holdout=False))
        for name, plan in _sessions(rng).items():
            counts, targets = simulate_poses(true, STATION, plan, rng)
            rep = run_calibration(counts, targets, STATION)
            decisions = []
            for label, params, active_rep in (("nominal", NOMINAL, None), ("active calibration 1", good.estimated, good)):
                active = ActiveEvaluation(
                    label, sum_rms_m(params, counts, targets, STATION),
                    identified=None if active_rep is None else report_identified(active_rep),
                    calibration_id=None if active_rep is None else 1,
                    volume_max_mm=None if active_rep is None else active_rep.volume_uncertainty_mm["max"],
                )
                d = decide_promotion(rep, active, PromotionPolicy())
                decisions.append((label, d.promoted, d, _volume_error_m(params, vol)))
            rows.append((seed, name, rep, _volume_error_m(rep.estimated, vol), decisions))
    return rows


@pytest.mark.slow
def test_never_promotes_a_calibration_that_predicts_the_volume_worse(outcomes):
    promoted_count = 0
    for seed, name, _rep, new_err, decisions in outcomes:
        for label, promoted, decision, active_err in decisions:
            if promoted:
                promoted_count += 1
                assert new_err < active_err, (seed, name, label, decision.reason, new_err, active_err)
    assert promoted_count > 0  # the rule is not simply "never"


def test_uncovered_sessions_say_what_to_capture(outcomes):
    seen = set()
    for _, name, _rep, _, decisions in outcomes:
        for _label, promoted, d, _ in decisions:
            if not promoted and d.code in (DecisionCode.VOLUME_NOT_COVERED, DecisionCode.VOLUME_LESS_CERTAIN):
                seen.add(name)
                assert "working volume" in d.reason
                if name == "height 0":
                    assert "height 0 mm only; take poses at 40 and 80 mm" in d.reason
                if name == "elbow up":
                    assert "elbow up only; take poses with the elbow down" in d.reason
    assert {"elbow up", "elbow down"} <= seen


def test_no_fit_claims_a_gain_it_did_not_make(outcomes):
    """An in-sample improvement is only reported as one when the fit is plausible,
    and then it is real over the whole volume (not just on the fitted poses)."""
    for seed, name, rep, new_err, decisions in outcomes:
        nominal_err = decisions[0][3]
        if rep.sum_improvement_pct > 0 and not rep.implausible:
            assert new_err < nominal_err, (seed, name, rep.sum_improvement_pct, new_err, nominal_err)
        for label, _promoted, d, active_err in decisions:
            if d.code is DecisionCode.PROMOTED:
                assert new_err < active_err, (seed, name, label, d.reason)
