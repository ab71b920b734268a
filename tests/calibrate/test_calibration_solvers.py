"""Solvers: perturb a known arm, simulate 10-bit readings at plate holes, fit.

The quantisation floor is the error of the *true* arm on the same truncated
readings (each count read as the centre of its bin, so the true encoder
zeros carry no bias).  It is what a perfect calibration would achieve on
poses it has never seen.
"""

import json

import numpy as np
import pytest
from support import FakeClock

from calibrate.errors import CalibrationError, InputError
from calibrate.fit import (
    METHODS,
    CalibrationReport,
    FitOptions,
    evaluate_params,
    predict_tip_m,
    run_calibration,
    tip_uncertainty_m,
)
from calibrate.params import INDEX, ZERO, nominal_vector
from calibrate.simulate import capture_plan, perturbed_arm, simulate_poses
from calibrate.station import StationConfig

STATION = StationConfig()
NOMINAL = nominal_vector(STATION)


def floor_params(true_params, station=STATION):
    """The true arm: with counts read as bin centres its zeros need no correction."""
    return np.asarray(true_params, float).copy()


@pytest.fixture(scope="module")
def arm60():
    rng = np.random.default_rng(2011)
    true = perturbed_arm(STATION, rng)
    counts, targets = simulate_poses(true, STATION, capture_plan(STATION, 60, rng), rng)
    floor = evaluate_params(floor_params(true), counts, targets, STATION)["sum_rms_m"]
    return true, counts, targets, floor


@pytest.fixture(scope="module")
def lm60(arm60):
    _, counts, targets, _ = arm60
    return run_calibration(counts, targets, STATION, FitOptions(method="lm"))


@pytest.fixture(scope="module", params=METHODS)
def fitted(request, arm60):
    _, counts, targets, _ = arm60
    return run_calibration(counts, targets, STATION, FitOptions(method=request.param, seed=3))


def test_every_method_beats_nominal_on_held_out_poses(fitted):
    assert fitted.holdout_sum_rms_m is not None
    assert fitted.holdout_sum_rms_m < 0.5 * fitted.sum_rms_nominal_m
    assert fitted.sum_rms_estimated_m < fitted.sum_rms_nominal_m
    assert np.all(fitted.improvement_pct > 0)


def test_every_method_reaches_lms_cost(fitted, lm60):
    assert fitted.final_cost <= lm60.final_cost * 1.03
    assert fitted.final_cost >= lm60.final_cost * (1 - 1e-6)  # lm is the least-squares optimum


def test_lm_full_reaches_the_quantisation_floor(lm60, arm60):
    *_, floor = arm60
    assert lm60.holdout_sum_rms_m <= 1.10 * floor
    assert lm60.converged


def test_fitted_parameters_agree_with_the_true_arm_within_their_errors(lm60, arm60):
    true = floor_params(arm60[0])
    est, std = lm60.estimated, lm60.std
    # d2 stands for d2 + d3 + de (the others are held at nominal)
    expected = true.copy()
    expected[INDEX["d2"]] = true[8 + 1:12].sum() - NOMINAL[10] - NOMINAL[11]
    ident = lm60.identified
    z = np.abs(est - expected)[ident] / std[ident]
    assert np.all(z < 5), dict(zip(np.flatnonzero(ident), z.round(2)))


def test_identifiability_at_the_nominal_arm(lm60):
    assert lm60.identified.sum() == 12
    for name in ("alpha3", "d3", "de"):
        assert not lm60.identified[INDEX[name]]
        assert np.isnan(lm60.std[INDEX[name]])
        assert lm60.estimated[INDEX[name]] == NOMINAL[INDEX[name]]
    assert "d2 + d3 + de" in lm60.identified_combinations
    assert any("alpha3" in n and "no effect" in n for n in lm60.notes)
    assert 1 < lm60.condition_number < 1e3
    assert np.all(lm60.covariance[INDEX["d3"]] == 0)


def test_paper12_holds_the_zeros(arm60):
    _, counts, targets, _ = arm60
    rep = run_calibration(counts, targets, STATION, FitOptions(param_set="paper12", holdout=False))
    assert rep.fitted.sum() == 9
    # the zeros' mounting error stays in the arm: the residuals are far above the
    # noise model, the posterior is inflated by them, and alpha1 is left to the prior
    assert not rep.identified[INDEX["alpha1"]] and rep.identified.sum() == 8
    assert np.all(rep.estimated[ZERO] == NOMINAL[ZERO])
    assert rep.holdout_sum_rms_m is None and "not requested" in rep.holdout_note


def test_fewer_than_four_poses_is_refused(arm60):
    _, counts, targets, _ = arm60
    with pytest.raises(CalibrationError, match=r"only 3 poses.*4 are needed"):
        run_calibration(counts[:3], targets[:3], STATION)


def test_four_poses_fit_only_what_they_determine(arm60):
    _, counts, targets, _ = arm60
    rep = run_calibration(counts[:4], targets[:4], STATION)
    assert rep.fitted.sum() == 11
    assert any("only 4 poses" in n and "held at nominal" in n for n in rep.notes)
    assert rep.holdout_sum_rms_m is None and "too few poses" in rep.holdout_note
    assert np.all(np.isfinite(rep.std[rep.fitted]))
    # 12 coordinates cannot determine 11 parameters: most stay with the prior
    assert rep.identified.sum() < rep.fitted.sum()
    assert any("mostly determined by the prior" in n for n in rep.notes)


def test_bad_inputs():
    counts = np.full((6, 3), 512)
    targets = np.zeros((6, 3))
    with pytest.raises(InputError, match="unknown method 'newton'"):
        run_calibration(counts, targets, STATION, FitOptions(method="newton"))
    with pytest.raises(InputError, match="parameter set"):
        run_calibration(counts, targets, STATION, FitOptions(param_set="all"))
    bad = targets.copy()
    bad[2, 1] = np.nan
    with pytest.raises(CalibrationError, match="non-finite"):
        run_calibration(counts, bad, STATION)
    with pytest.raises(CalibrationError, match="shape"):
        run_calibration(counts[:, :2], targets[:, :2], STATION)


def test_small_data_uses_leave_one_out(arm60):
    _, counts, targets, _ = arm60
    rep = run_calibration(counts[:9], targets[:9], STATION)
    assert "leave-one-out" in rep.holdout_note and rep.holdout_sum_rms_m > 0


def test_report_round_trips_through_json(lm60, arm60):
    d = json.loads(json.dumps(lm60.to_dict()))
    for key in ("method", "params", "n_poses", "rms_nominal_m", "rms_estimated_m", "sum_rms_nominal_m",
                "sum_rms_estimated_m", "improvement_pct", "sum_improvement_pct", "holdout_sum_rms_m",
                "iterations", "evaluations", "elapsed_s", "final_cost", "parameters"):
        assert key in d
    assert d["parameters"]["a0"]["unit"] == "m" and d["parameters"]["zero1"]["unit"] == "deg"
    assert d["parameters"]["alpha3"]["std"] is None and not d["parameters"]["alpha3"]["identified"]
    back = CalibrationReport.from_dict(d)
    _, counts, _, _ = arm60
    np.testing.assert_allclose(predict_tip_m(back.estimated, counts, STATION),
                               predict_tip_m(lm60.estimated, counts, STATION), atol=1e-12)
    np.testing.assert_allclose(back.covariance, lm60.covariance)


def test_tip_uncertainty_is_small_and_consistent(lm60, arm60):
    _, counts, _, _ = arm60
    sigma = tip_uncertainty_m(lm60.estimated, lm60.covariance, counts, STATION)
    assert sigma.shape == (60, 3)
    assert np.all(sigma >= 0) and np.all(sigma < 1e-3)
    assert np.all(tip_uncertainty_m(lm60.estimated, np.zeros((15, 15)), counts, STATION) == 0)


def test_robust_loss_resists_an_outlier(arm60):
    _true, counts, targets, _ = arm60
    spoiled = targets.copy()
    spoiled[5] += [0.0, 0.0, 0.015]  # tip seated on the wrong gauge block
    plain = run_calibration(counts, spoiled, STATION, FitOptions(holdout=False))
    robust = run_calibration(counts, spoiled, STATION, FitOptions(loss="huber", holdout=False))
    clean = np.delete(np.arange(60), 5)
    reference = run_calibration(counts[clean], targets[clean], STATION, FitOptions(holdout=False))
    plain_err, robust_err, best = (
        evaluate_params(r.estimated, counts[clean], targets[clean], STATION)["sum_rms_m"]
        for r in (plain, robust, reference)
    )
    assert plain_err > 1.02 * best  # the outlier drags the plain fit (the whitened fit a little less than Eq. 3)
    assert robust_err < 1.02 * best  # huber all but ignores it
    swarm = run_calibration(counts, spoiled, STATION, FitOptions(method="pso", loss="huber", holdout=False))
    assert any("lm only" in n for n in swarm.notes)


def test_one_plate_height_is_flagged_as_poorly_conditioned():
    rng = np.random.default_rng(5)
    true = perturbed_arm(STATION, rng)
    plan = [(label, 0.0, elbow) for label, _, elbow in capture_plan(STATION, 40, rng)]
    counts, targets = simulate_poses(true, STATION, plan, rng)
    # the paper's unweighted fit without priors: alpha1 runs off, flagged by the condition number
    rep = run_calibration(counts, targets, STATION, FitOptions(holdout=False, weighting="none", prior="none"))
    assert rep.condition_number > 1e3
    assert any("poorly separated" in n and "every plate height" in n for n in rep.notes)
    assert rep.std[INDEX["alpha1"]] > 10 * rep.std[INDEX["alpha0"]]
    assert "alpha1" in rep.implausible
    # the default (priors): alpha1 stays near nominal, is said to come from the prior,
    # and the report says which heights to take
    rep = run_calibration(counts, targets, STATION, FitOptions(holdout=False))
    assert not rep.identified[INDEX["alpha1"]] and rep.data_fraction[INDEX["alpha1"]] < 0.5
    assert abs(rep.estimated[INDEX["alpha1"]] - NOMINAL[INDEX["alpha1"]]) < 1.0 and not rep.implausible
    assert any("alpha1" in n and "prior" in n for n in rep.notes)
    assert rep.coverage["heights_mm"] == [0.0]


def test_reversed_encoder_mounting_is_fitted_too():
    station = STATION.model_copy(
        update={"encoders": STATION.encoders.model_copy(update={"signs": (1, -1, -1)})}
    )
    rng = np.random.default_rng(17)
    true = perturbed_arm(station, rng)
    counts, targets = simulate_poses(true, station, capture_plan(station, 45, rng), rng)
    floor = evaluate_params(floor_params(true, station), counts, targets, station)["sum_rms_m"]
    rep = run_calibration(counts, targets, station)
    assert rep.holdout_sum_rms_m <= 1.15 * floor
    z = np.abs(rep.estimated[ZERO] - floor_params(true, station)[ZERO]) / rep.std[ZERO]
    assert np.all(z < 4), z


def test_standard_errors_use_3n_minus_k_degrees_of_freedom(arm60):
    """The paper's unweighted Eq. 3 without a prior: s^2 (J^T J)^-1."""
    from calibrate.problem import SCALE, Problem

    _, counts, targets, _ = arm60
    lm60 = run_calibration(counts, targets, STATION, FitOptions(weighting="none", prior="none", holdout=False))
    assert lm60.final_cost_unit == "mm^2"
    idx = np.flatnonzero(lm60.identified)
    problem = Problem(counts, targets, lm60.estimated, idx)
    x = problem.x_of(lm60.estimated)
    r, jac = problem.residuals_mm(x), problem.jacobian_mm(x)
    assert r @ r == pytest.approx(lm60.final_cost)
    s2 = (r @ r) / (3 * 60 - len(idx))  # 180 coordinates, 12 fitted parameters
    expected = np.sqrt(np.diag(s2 * np.linalg.inv(jac.T @ jac))) / SCALE[idx]
    np.testing.assert_allclose(lm60.std[idx], expected, rtol=1e-6)


def test_elapsed_s_is_the_fit_alone_without_cross_validation(arm60, monkeypatch):
    from types import SimpleNamespace

    import calibrate.fit as fit
    import calibrate.solvers as solvers

    _, counts, targets, _ = arm60
    clock = FakeClock(tick_s=1e-3)  # the solvers' clock, faked: a millisecond a reading, and the folds take 1000 s
    monkeypatch.setattr(solvers, "time", SimpleNamespace(perf_counter=clock))
    real_holdout = fit._holdout

    def holdout_taking_1000_s(*args, **kwargs):
        clock.advance(1000.0)
        return real_holdout(*args, **kwargs)

    monkeypatch.setattr(fit, "_holdout", holdout_taking_1000_s)
    rep = run_calibration(counts, targets, STATION, FitOptions(method="lm"))
    assert rep.holdout_sum_rms_m is not None
    assert 0 < rep.elapsed_s < 1.0  # the fit's own readings of the clock, none of the 1000 s of folds


def test_any_parameter_can_be_fixed(arm60):
    from calibrate.params import PARAM_NAMES

    _, counts, targets, _ = arm60
    free = tuple(n for n in PARAM_NAMES if n not in ("a0", "zero2"))
    rep = run_calibration(counts, targets, STATION, FitOptions(param_set=free, holdout=False))
    for name in ("a0", "zero2"):
        assert not rep.free[INDEX[name]] and not rep.identified[INDEX[name]]
        assert rep.estimated[INDEX[name]] == NOMINAL[INDEX[name]] and np.isnan(rep.std[INDEX[name]])
    assert rep.identified.sum() == 10 and rep.param_set == ",".join(free)
    assert rep.sum_rms_estimated_m < rep.sum_rms_nominal_m
    with pytest.raises(InputError, match="free parameters must be some of"):
        run_calibration(counts, targets, STATION, FitOptions(param_set=("a0", "a9")))
