"""The promotion policy and the outlier guard (pure functions)."""

import numpy as np
import pytest

from calibrate.params import PARAM_NAMES
from daq.nightly.promotion import (
    REMEDIES,
    ActiveEvaluation,
    Decision,
    DecisionCode,
    Outlier,
    PromotionPolicy,
    decide_promotion,
    find_outliers,
    report_identified,
    robust_sigma_m,
)

IDENT12 = tuple(n not in ("alpha3", "d3", "de") for n in PARAM_NAMES)


def _report(holdout=1.0e-3, insample=0.9e-3, cond=50.0, identified=IDENT12, converged=True):
    return {
        "holdout_sum_rms_m": holdout, "sum_rms_estimated_m": insample, "condition_number": cond,
        "identified": list(identified), "converged": converged, "message": "ok",
    }


ACTIVE = ActiveEvaluation("active calibration 3", 1.5e-3, identified=IDENT12, calibration_id=3)
NOMINAL = ActiveEvaluation("nominal", 6.0e-3)


def test_promotes_a_better_fit_and_says_by_how_much():
    d = decide_promotion(_report(holdout=1.0e-3), ACTIVE)
    assert d.code is DecisionCode.PROMOTED and d.promoted
    assert "1.000 mm" in d.reason and "1.500 mm" in d.reason and "held-out" in d.reason


def test_refuses_a_worse_fit_and_keeps_the_active_one():
    d = decide_promotion(_report(holdout=1.6e-3), ACTIVE)
    assert d.code is DecisionCode.NOT_BETTER and not d.promoted and not d.needs_a_person
    assert "not better" in d.reason and "active calibration 3 kept" in d.reason


def test_equal_error_is_not_better():
    assert decide_promotion(_report(holdout=1.5e-3), ACTIVE).code is DecisionCode.NOT_BETTER


def test_margin_is_required_when_configured():
    policy = PromotionPolicy(min_gain_rel=0.5)
    assert decide_promotion(_report(holdout=1.0e-3), ACTIVE, policy).code is DecisionCode.NOT_BETTER  # 33 % < 50 %
    assert decide_promotion(_report(holdout=0.7e-3), ACTIVE, policy).promoted


def test_refuses_a_fit_that_loses_an_identified_parameter():
    lost = tuple(v and n != "zero2" for n, v in zip(PARAM_NAMES, IDENT12))
    d = decide_promotion(_report(holdout=0.5e-3, identified=lost), ACTIVE)
    assert d.code is DecisionCode.LOST_IDENTIFIABILITY and not d.promoted
    assert "zero2" in d.reason and "identifiable" in d.reason


def test_refuses_an_ill_conditioned_fit():
    d = decide_promotion(_report(holdout=0.5e-3, cond=1e9), ACTIVE)
    assert d.code is DecisionCode.POORLY_DETERMINED and not d.promoted
    assert "condition number" in d.reason


def test_refuses_a_fit_that_did_not_converge_even_when_always():
    for mode in ("auto", "always"):
        d = decide_promotion(_report(converged=False), ACTIVE, PromotionPolicy(mode=mode))
        assert d.code is DecisionCode.NOT_CONVERGED and not d.promoted and d.needs_a_person
        assert "did not converge" in d.reason


def test_never_and_always():
    # the library says it in its own words; a front end passes its own (the CLI: its flags)
    assert decide_promotion(_report(holdout=0.1e-3), ACTIVE, PromotionPolicy(mode="never")) == Decision(
        code=DecisionCode.NOT_REQUESTED, reason="not promoted: promotion mode 'never'")
    assert decide_promotion(_report(holdout=0.1e-3), ACTIVE, PromotionPolicy(
        mode="never", remedies={**REMEDIES, "promote_never": "--promote never"})) == Decision(
        code=DecisionCode.NOT_REQUESTED, reason="not promoted: --promote never")
    d = decide_promotion(_report(holdout=9e-3), ACTIVE, PromotionPolicy(mode="always"))
    assert d.code is DecisionCode.PROMOTED_ON_REQUEST and d.promoted and "always" in d.reason
    with pytest.raises(ValueError):
        PromotionPolicy(mode="sometimes")


def test_first_calibration_is_judged_against_nominal():
    assert decide_promotion(_report(holdout=1e-3), NOMINAL).promoted
    d = decide_promotion(_report(holdout=7e-3), NOMINAL)
    assert d.code is DecisionCode.NOT_BETTER and "nominal" in d.reason


def test_without_held_out_error_nothing_is_promoted_on_in_sample_evidence():
    # neither nominal nor an active calibration is replaced by a fit whose only
    # figure is its in-sample error (smallest when most over-fitted)
    for baseline in (NOMINAL, ACTIVE):
        d = decide_promotion(_report(holdout=None, insample=1e-5), baseline)
        assert d.code is DecisionCode.NO_HOLDOUT and "too few poses" in d.reason and baseline.label in d.reason
    # the operator may still insist
    assert decide_promotion(_report(holdout=None), NOMINAL, PromotionPolicy(mode="always")).promoted


def test_outliers_block_auto_and_always():
    out = [Outlier(12, "C7", 40.0, "up", 0.0183, 0.0004)]
    for mode in ("auto", "always"):
        d = decide_promotion(_report(holdout=0.5e-3), ACTIVE, PromotionPolicy(mode=mode), outliers=out)
        assert d.code is DecisionCode.OUTLIERS and not d.promoted and d.needs_a_person
        assert "pose 12 (C7 @ 40 mm, up): 18.3 mm" in d.reason and "with the outliers excluded" in d.reason
        assert "--" not in d.reason  # no command-line flag in the library's words


def test_a_decision_is_its_code_not_its_words():
    """Whatever a front end's remedies say, the code decides (promoted, a person needed)."""
    odd = dict.fromkeys(REMEDIES, "«whatever»")
    d = decide_promotion(_report(converged=False), ACTIVE, PromotionPolicy(remedies=odd))
    assert d.code is DecisionCode.NOT_CONVERGED and d.needs_a_person
    assert {c for c in DecisionCode if Decision(code=c, reason="").promoted} == {
        DecisionCode.PROMOTED, DecisionCode.PROMOTED_ON_REQUEST}
    assert {c for c in DecisionCode if Decision(code=c, reason="").needs_a_person} == {
        DecisionCode.NOT_CONVERGED, DecisionCode.OUTLIERS, DecisionCode.VOLUME_NOT_COVERED,
        DecisionCode.IMPROBABLE_FIT}


def test_report_identified_reads_dict_forms():
    params = {n: {"identified": v} for n, v in zip(PARAM_NAMES, IDENT12)}
    assert report_identified({"parameters": params}) == IDENT12
    assert report_identified({"identified": dict(zip(PARAM_NAMES, IDENT12))}) == IDENT12
    assert report_identified({}) is None


# ------------------------------------------------------------- outlier guard


def _residuals(n=30, sigma_m=0.8e-3, seed=0):
    rng = np.random.default_rng(seed)
    return rng.normal(0.0, sigma_m, (n, 3))


def test_flags_a_mis_tag_by_pose_id_and_hole():
    res = _residuals()
    res[7] += (0.015, -0.006, 0.0)  # the neighbouring hole, less what the fit absorbed
    ids = list(range(100, 130))
    holes = [f"C{k % 15 + 1}" for k in range(30)]
    found = find_outliers(res, ids, holes, [40.0] * 30, ["down"] * 30)
    assert [o.pose_id for o in found] == [107]
    assert found[0].hole == "C8" and found[0].elbow == "down"
    assert found[0].residual_m == pytest.approx(np.linalg.norm(res[7]))
    assert "pose 107 (C8 @ 40 mm, down)" in found[0].describe()


def test_flags_several_largest_first():
    res = _residuals(seed=1)
    res[3, 2] += 0.040  # a forgotten gauge block
    res[20, 0] -= 0.020
    found = find_outliers(res, list(range(30)))
    assert [o.pose_id for o in found] == [3, 20]


def test_no_outlier_in_ordinary_quantisation_noise():
    for seed in range(20):
        assert find_outliers(_residuals(n=40, seed=seed)) == []


def test_small_spread_does_not_flag_below_the_absolute_floor():
    res = _residuals(sigma_m=1e-5)
    res[0] += 1e-3  # 100 sigma, but only 1 mm: not a mis-tag
    assert find_outliers(res) == []
    assert [o.pose_id for o in find_outliers(res, list(range(30)), min_residual_m=0.5e-3)] == [0]


def test_too_few_poses_for_a_robust_sigma():
    assert find_outliers(np.array([[0.0, 0, 0], [0.05, 0, 0], [0, 0, 0]])) == []


def test_robust_sigma_is_the_scaled_mad():
    rng = np.random.default_rng(3)
    x = np.abs(rng.normal(0.0, 1.0, 20000)) + 5.0
    assert robust_sigma_m(np.concatenate([x, [1e6] * 50])) == pytest.approx(
        1.4826 * np.median(np.abs(x - np.median(x))), rel=0.02)


# ------------------------------------------------------------ the order of the checks


def _failing(cause, improbable=True, systematic=False, **report):
    gof = {"improbable": improbable, "systematic": systematic, "cause": cause,
           "advice": f"the poses do not fit the model: {cause} words"}
    return _report(**report) | {"goodness_of_fit": gof}


OUTLIER = Outlier(pose_id=12, hole="C7", height_mm=40.0, elbow="up", residual_m=0.018, robust_sigma_m=0.0004)


def test_an_improbable_fit_is_named_before_identifiability_and_exits_as_a_failure():
    lost = tuple(v and n != "zero2" for n, v in zip(PARAM_NAMES, IDENT12))
    d = decide_promotion(_failing("session_height", identified=lost, cond=5e6), ACTIVE)
    assert d.code is DecisionCode.IMPROBABLE_FIT and d.needs_a_person
    assert "cause session_height" in d.reason and "identifiable" not in d.reason


@pytest.mark.parametrize("cause", ["session_height", "plate_moved", "probe_changed", "mixed_probes",
                                   "encoder_error"])
def test_a_whole_session_or_setup_that_is_off_is_named_as_such_never_as_one_pose(cause):
    d = decide_promotion(_failing(cause), ACTIVE, outliers=[OUTLIER])
    assert d.code is DecisionCode.IMPROBABLE_FIT and f"cause {cause}" in d.reason and "pose 12" not in d.reason


def test_outlier_poses_come_before_a_cause_that_is_not_a_session_and_the_cause_is_still_said():
    d = decide_promotion(_failing("noise"), ACTIVE, outliers=[OUTLIER])
    assert d.code is DecisionCode.OUTLIERS and d.needs_a_person
    assert "pose 12" in d.reason and "cause noise" in d.reason


def test_an_error_a_targeted_test_finds_blocks_promotion_though_the_chi2_passes():
    d = decide_promotion(_failing("probe_changed", improbable=False, systematic=True, holdout=0.5e-3), ACTIVE)
    assert d.code is DecisionCode.IMPROBABLE_FIT and "cause probe_changed" in d.reason


@pytest.mark.parametrize("mode", ["never", "always"])
def test_an_improbable_fit_is_a_failure_whatever_the_mode(mode):
    d = decide_promotion(_failing("noise"), ACTIVE, PromotionPolicy(mode=mode))
    assert d.code is DecisionCode.IMPROBABLE_FIT and d.needs_a_person and "cause noise" in d.reason
    assert decide_promotion(_report(), ACTIVE, PromotionPolicy(mode="never")).code is DecisionCode.NOT_REQUESTED


def _two_setups(first_setup_poses=20):
    """A baseline fitted on setup 1 (0.5 mm there, 2 mm on the re-clamped setup 2) and a candidate
    of both setups at 0.8 mm everywhere: better on the whole set, worse on setup 1's poses."""
    n2 = 40
    base = np.zeros((first_setup_poses + n2, 3))
    base[:first_setup_poses, 0], base[first_setup_poses:, 0] = 0.5e-3, 2.0e-3
    held = np.zeros_like(base)
    held[:, 0] = 0.8e-3
    setups = (1,) * first_setup_poses + (2,) * n2
    report = {**_report(holdout=0.8e-3), "holdout_residuals_m": held}
    base_rms = float(np.sqrt(np.mean(np.sum(base**2, axis=1))))
    return report, base, setups, base_rms


def test_a_fit_of_two_plate_setups_must_beat_the_baseline_on_each():
    report, base, setups, base_rms = _two_setups()
    active = ActiveEvaluation("active calibration 3", base_rms, identified=IDENT12, calibration_id=3,
                              residuals_m=base, plate_setups=setups)
    d = decide_promotion(report, active)
    assert d.code is DecisionCode.NOT_BETTER and not d.promoted
    assert "plate setup 1" in d.reason and "0.800 mm" in d.reason and "0.500 mm" in d.reason
    # the same figures with the setups unrecorded, or one setup: the whole set decides
    for unknown in ((None,) * len(setups), (1,) * len(setups), None):
        same = ActiveEvaluation("active calibration 3", base_rms, identified=IDENT12, calibration_id=3,
                                residuals_m=base, plate_setups=unknown)
        assert decide_promotion(report, same).code is DecisionCode.PROMOTED


def test_on_a_carried_setup_and_its_reference_the_words_say_what_the_fit_did():
    report, base, setups, base_rms = _two_setups()
    carried = {**report, "plate_setups": [{"setup": 2, "reference": 1, "n_poses": 40}]}
    nominal = ActiveEvaluation("nominal", base_rms, residuals_m=base, plate_setups=setups)
    d = decide_promotion(carried, nominal)
    assert d.code is DecisionCode.NOT_BETTER and "plate setup 1" in d.reason
    assert "setup 1 is the reference the fit's placements of the others are measured from" in d.reason
    active = ActiveEvaluation("active calibration 3", base_rms, identified=IDENT12, calibration_id=3,
                              residuals_m=base, plate_setups=setups)
    assert "a re-clamp it absorbed" in decide_promotion(report, active).reason


def test_a_fit_carrying_a_placement_never_replaces_a_calibration_in_service_by_itself():
    """However much better it looks on its poses: the placement takes up part of the arm's error there."""
    report, base, setups, _ = _two_setups()
    better = {**report, "holdout_sum_rms_m": 1e-5, "holdout_residuals_m": np.full_like(base, 1e-6),
              "plate_setups": [{"setup": 2, "reference": 1, "n_poses": 40}]}
    active = ActiveEvaluation("active calibration 3", 1.0e-3, identified=IDENT12, calibration_id=3,
                              residuals_m=base, plate_setups=setups)
    d = decide_promotion(better, active)
    assert d.code is DecisionCode.NOT_BETTER and not d.promoted
    assert "carries the placement of plate setup 2" in d.reason and "armcal activate" in d.reason
    nominal = ActiveEvaluation("nominal", 1.0e-3, residuals_m=base, plate_setups=setups)
    assert decide_promotion(better, nominal).promoted  # over the nominal arm the comparison stands


def test_a_plate_setup_with_too_few_poses_is_not_compared_on_its_own():
    from daq.nightly.promotion import MIN_SETUP_POSES

    report, base, setups, base_rms = _two_setups(MIN_SETUP_POSES - 1)
    active = ActiveEvaluation("active calibration 3", base_rms, identified=IDENT12, calibration_id=3,
                              residuals_m=base, plate_setups=setups)
    assert decide_promotion(report, active).code is DecisionCode.PROMOTED
