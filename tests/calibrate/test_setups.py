"""The plate's setups as nuisance parameters: the projected problem, the rule that carries a
placement, and a re-clamped plate modelled through the fit, the report and the baseline."""

from types import SimpleNamespace

import numpy as np
import pytest

from calibrate.arm import ArmModel
from calibrate.fit import pose_weights, predict_tip_m, run_calibration
from calibrate.gof import PoseTags
from calibrate.metrics import evaluate_params
from calibrate.options import FitOptions
from calibrate.params import N_PARAMS, nominal_vector, tolerance_vector
from calibrate.problem import SCALE, Problem
from calibrate.report import CalibrationReport
from calibrate.setups import (
    MAX_ROTATION_SIGMA_DEG,
    MAX_SHIFT_SIGMA_MM,
    MIN_SETUP_POSES,
    SetupFacts,
    SetupTerms,
    placement_columns_mm,
    plan_setups,
    with_own_placements_m,
)
from calibrate.simulate import PlateSetup, capture_plan, perturbed_arm, simulate_poses
from calibrate.station import StationConfig, plate_centre_xy_m
from daq.nightly.certificate import _setups_html
from daq.nightly.drift import track_drift
from daq.nightly.promotion import carried_setups
from daq.nightly.run import calibrate_and_promote
from daq.store.record import FitRecord
from daq.store.storage import PoseRecord, open_store
from daq.store.tables import ImportSource

STATION = StationConfig()
TRUE = perturbed_arm(STATION, np.random.default_rng(71))
PLAN = sorted(capture_plan(STATION, 60, np.random.default_rng(72)), key=lambda p: p[1])  # a session a height
FIRST = 20  # the first session on setup 1, the other two on setup 2
MOVE = PlateSetup(dx_mm=-0.6, dy_mm=0.8, rotation_deg=-0.2)
CENTRE_MM = tuple(v * 1e3 for v in plate_centre_xy_m(STATION.plate))
NOMINAL = nominal_vector(STATION)


def _tags(setups):
    return PoseTags(sessions=[1 + int(z // 40) for _, z, _ in PLAN], heights_mm=[z for _, z, _ in PLAN],
                    elbows=[e for *_, e in PLAN], holes=[h for h, _, _ in PLAN], plate_setups=setups)


@pytest.fixture(scope="module")
def poses():
    c1, t1 = simulate_poses(TRUE, STATION, PLAN[:FIRST], np.random.default_rng(73))
    c2, t2 = simulate_poses(TRUE, STATION, PLAN[FIRST:], np.random.default_rng(74), plate_setup=MOVE)
    return np.vstack([c1, c2]), np.vstack([t1, t2])


@pytest.fixture(scope="module")
def carried(poses):
    return run_calibration(*poses, STATION, FitOptions(holdout=False),
                           tags=_tags([1] * FIRST + [2] * (len(PLAN) - FIRST)))


def _problem(poses, setups=None):
    counts, targets = poses
    return Problem(counts.astype(float), targets, NOMINAL, np.arange(N_PARAMS), STATION.encoders.signs,
                   STATION.encoders.counts_per_turn, None, tolerance_vector(STATION) * SCALE, setups)


def _terms(targets_m, first=FIRST):
    rows = np.arange(len(targets_m)) >= first
    d = placement_columns_mm(targets_m * 1e3, CENTRE_MM)
    return SetupTerms(np.where(rows[:, None, None], d, 0.0), (2,))


def test_the_projected_problem_is_one_problem_in_every_form(poses):
    """Residuals, Jacobian, the Gram form's normal equations and the swarm's cost agree with a
    placement projected out, and the placement is the least-squares one."""
    problem = _problem(poses, _terms(poses[1]))
    x = problem.x_of(NOMINAL) + 0.01
    r, jac = problem.residuals(x), problem.jacobian(x)
    jtj, jtr, cost = problem.normal_equations(x)
    assert cost == pytest.approx(float(r @ r), rel=1e-9)
    assert np.allclose(jtj, jac.T @ jac, rtol=1e-9, atol=1e-9 * np.abs(jtj).max())
    assert np.allclose(jtr, jac.T @ r, rtol=1e-9, atol=1e-9 * np.abs(jtr).max())
    swarm = np.vstack([x, x + 0.002])
    assert problem.swarm_cost(swarm) == pytest.approx(problem.swarm_cost_direct(swarm), rel=1e-9)
    assert problem.swarm_cost(x[None, :])[0] == pytest.approx(cost, rel=1e-9)
    step = np.zeros_like(x)
    step[3] = 1e-5
    numeric = (problem.residuals(x + step) - problem.residuals(x - step)) / 2e-5
    assert np.abs(numeric - jac[:, 3]).max() < 1e-6
    d = problem.setups.whitened(None)
    assert np.abs(d.T @ r[: d.shape[0]]).max() < 1e-9  # nothing of a placement is left in the residuals


def test_a_setup_is_carried_only_when_its_poses_determine_its_placement(poses):
    counts, targets = poses
    problem = _problem(poses)
    jac = problem.jacobian_mm(problem.x_of(NOMINAL))
    holes = [h for h, _, _ in PLAN]
    weights = pose_weights(ArmModel.of(NOMINAL, STATION), counts, STATION.calibration.tip_sigma_m)

    def plans(setups):
        facts = SetupFacts(setups, holes, targets * 1e3, CENTRE_MM, weights)
        return plan_setups(facts, jac, problem.prior_sigma)

    terms, (plan,) = plans([1] * FIRST + [2] * 40)
    assert terms is not None and terms.setups == (2,) and plan.carried and plan.n_poses == 40
    assert max(plan.sigma[:3]) <= MAX_SHIFT_SIGMA_MM and plan.sigma[3] <= MAX_ROTATION_SIGMA_DEG
    few = [1] * (len(PLAN) - MIN_SETUP_POSES + 1) + [2] * (MIN_SETUP_POSES - 1)
    terms, (plan,) = plans(few)
    assert terms is None and not plan.carried and "fewer than the 10 poses" in plan.why
    assert plans([1] * len(PLAN)) == (None, ())  # one setup: nothing to carry
    assert plans([None] * len(PLAN)) == (None, ())  # none recorded


def test_a_re_clamped_plate_is_modelled_not_refused(poses, carried):
    """The placement is recovered within three standard errors, the fit passes, the arm is
    as good as the true arm's floor allows, and the report says where the plate was."""
    gof = carried.goodness_of_fit
    assert not gof["fails"] and gof["cause"] == ""
    (placed,) = carried.placements
    built = (MOVE.dx_mm, MOVE.dy_mm, MOVE.dz_mm, MOVE.rotation_deg)
    assert placed.setup == 2 and placed.reference == 1 and placed.n_poses == 40
    assert all(abs(v - b) <= 3 * s for v, b, s in zip(placed.terms, built, placed.std))
    fresh_c, fresh_t = simulate_poses(TRUE, STATION, capture_plan(STATION, 90, np.random.default_rng(75)),
                                      np.random.default_rng(76))
    floor = evaluate_params(TRUE, fresh_c, fresh_t, STATION)["sum_rms_m"]
    assert evaluate_params(carried.estimated, fresh_c, fresh_t, STATION)["sum_rms_m"] < 1.3 * floor
    assert any(n.startswith("setup 2 (40 poses): the plate") for n in carried.notes)
    # the fit's residuals are against the holes where the placement puts them
    counts, targets = poses
    moved = PlateSetup(*placed.terms).moved_m(targets[FIRST:], plate_centre_xy_m(STATION.plate))
    expected = np.vstack([targets[:FIRST], moved]) - predict_tip_m(carried.estimated, counts, STATION)
    assert np.abs(carried.residuals_estimated_m - expected).max() < 1e-5  # the turn's second order


def test_a_moved_setup_too_small_to_carry_is_named_plate_moved(poses):
    """The last 9 poses on a setup of their own (one fewer than a placement needs), the plate moved
    for them: not carried, and the plate test names the move in words."""
    counts, targets = poses
    n = len(PLAN)
    c2, _ = simulate_poses(TRUE, STATION, PLAN[n - 9:], np.random.default_rng(77),
                           plate_setup=PlateSetup(dx_mm=1.5, rotation_deg=0.3))
    counts = np.vstack([simulate_poses(TRUE, STATION, PLAN[: n - 9], np.random.default_rng(78))[0], c2])
    tags = PoseTags(sessions=[1] * (n - 9) + [2] * 9, elbows=[e for *_, e in PLAN], holes=[h for h, _, _ in PLAN],
                    plate_setups=[1] * (n - 9) + [2] * 9)
    rep = run_calibration(counts, targets, STATION, FitOptions(holdout=False), tags=tags)
    assert rep.placements == () and any("9 poses at 9 holes, fewer than the 10" in note for note in rep.notes)
    gof = rep.goodness_of_fit
    assert gof["fails"] and gof["cause"] == "plate_moved"
    (found,) = (f for f in gof["findings"] if f["cause"] == "plate_moved")
    dx, _dy, _dz, rot = found["estimate"]
    assert found["where"] == "session 2" and dx == pytest.approx(1.5, abs=0.3) and rot == pytest.approx(0.3, abs=0.1)
    assert f"the plate sat about {np.hypot(*found['estimate'][:2]):.1f} mm in x and " in gof["advice"]
    assert "about its normal elsewhere for session 2 alone" in gof["advice"]


def test_the_placements_are_stored_with_the_calibration(carried):
    d = carried.to_dict()
    assert carried_setups(d) == carried_setups(carried) == {2}
    record = FitRecord.model_validate(d)
    assert record.plate_setups[0].setup == 2 and record.plate_setups[0].x_mm == pytest.approx(
        carried.placements[0].terms[0])
    back = CalibrationReport.from_dict(d)
    assert back.placements == carried.placements


def test_an_untagged_or_single_setup_fit_is_the_fit_it_was(poses):
    one = run_calibration(*poses, STATION, FitOptions(holdout=False), tags=_tags([1] * len(PLAN)))
    plain = run_calibration(*poses, STATION, FitOptions(holdout=False),
                            tags=_tags(None))
    assert one.placements == () and np.array_equal(one.estimated, plain.estimated)


def test_the_calibration_in_service_is_judged_against_its_own_placement(poses):
    _, targets = poses
    residuals = np.zeros_like(targets)  # a perfect arm on the moved plate but for the move itself
    setups = [1] * FIRST + [2] * 40
    move = MOVE.moved_m(targets[FIRST:], plate_centre_xy_m(STATION.plate)) - targets[FIRST:]
    residuals[FIRST:] = -move
    out = with_own_placements_m(residuals, targets, setups, [2], plate_centre_xy_m(STATION.plate))
    assert np.abs(out).max() < 5e-6  # the 0.2° turn's second order only
    assert np.array_equal(with_own_placements_m(residuals, targets, setups, [], (0.0, 0.0)), residuals)


def test_the_certificate_shows_the_placements_beside_the_reference_plate(carried):
    record = FitRecord.model_validate(carried.to_dict())
    row = _setups_html(SimpleNamespace(plate_setups=record.plate_setups))
    (placed,) = carried.placements
    assert "<td>plate setups</td>" in row and "setup 2 (40 poses) against setup 1" in row
    assert f"x {placed.terms[0]:+.2f} ± {placed.std[0]:.2f} mm" in row and "never used to measure" in row
    assert _setups_html(SimpleNamespace(plate_setups=())) == ""


def _night_records(true, n, seed, night, plate_setup=None):
    """``n`` poses captured on ``night`` with the plate where ``plate_setup`` puts it."""
    rng = np.random.default_rng(seed)
    plan = capture_plan(STATION, n, rng)
    counts, targets = simulate_poses(true, STATION, plan, rng, plate_setup=plate_setup)
    return [PoseRecord(hole=h, height_mm=z, elbow=e, x_m=t[0], y_m=t[1], z_m=t[2], count1=int(c[0]),
                       count2=int(c[1]), count3=int(c[2]), host_utc=f"{night}T14:00:00Z")
            for (h, z, e), c, t in zip(plan, counts, targets)]


def _on_setup(setup):
    return STATION.model_copy(update={"plate": STATION.plate.model_copy(update={"setup": setup})}).model_dump_json()


def test_a_recorded_re_clamp_is_not_read_as_a_drift_of_joint_1(tmp_path):
    """A night on a setup the calibration in service was not fitted on is not tracked (a shift across
    the arm is joint 1's zero to the drift check); the same night with the setup unrecorded is named
    a drift of joint 1."""
    with open_store(tmp_path / "station.sqlite") as store:
        store.poses.import_records(_night_records(TRUE, 36, 81, "2026-12-17"), ImportSource(station_json=_on_setup(1)))
        assert calibrate_and_promote(store, STATION).promoted
        night = _night_records(TRUE, 24, 83, "2026-12-18", PlateSetup(dy_mm=1.0, rotation_deg=0.2))
        store.poses.import_records(night, ImportSource(station_json=_on_setup(2)))
        assert track_drift(store, STATION).nights == ()
        store.poses.import_records(night, ImportSource(station_json=None))  # the same night, its re-clamp not recorded
        (drift,) = track_drift(store, STATION).drifts
        assert drift.joint == 1


def test_a_re_clamp_and_an_encoder_harmonic_together_are_both_carried():
    """A joint-3 first harmonic of 0.4° on every pose and the plate re-clamped (1 mm, 0.2°) for
    the second half: the fit carries the placement and the harmonic at once, and the poses fit."""
    from calibrate.simulate import EncoderHarmonics

    rng = np.random.default_rng([7, 4242])
    true = perturbed_arm(STATION, rng)
    plan = capture_plan(STATION, 90, rng)
    harmonic = EncoderHarmonics(amplitude_deg=((0.0, 0.0), (0.0, 0.0), (0.4, 0.0)),
                                phase_deg=((0.0, 0.0), (0.0, 0.0), (35.0, 0.0)))
    c1, t1 = simulate_poses(true, STATION, plan[:45], rng, encoder_error=harmonic)
    c2, t2 = simulate_poses(true, STATION, plan[45:], rng, encoder_error=harmonic,
                            plate_setup=PlateSetup(dx_mm=1.0, rotation_deg=0.2))
    tags = PoseTags(sessions=[1] * 45 + [2] * 45, elbows=[e for *_, e in plan], holes=[h for h, _, _ in plan],
                    plate_setups=[1] * 45 + [2] * 45)
    rep = run_calibration(np.vstack([c1, c2]), np.vstack([t1, t2]), STATION, FitOptions(holdout=False), tags=tags)
    (placed,) = rep.placements
    # each term within 4 of its own standard errors of the true move (20 arms tried: all within 2.0)
    z = (np.array(placed.terms) - (1.0, 0.0, 0.0, 0.2)) / np.array(placed.std)
    assert np.all(np.abs(z) <= 4.0), z
    assert rep.encoder_terms is not None and [3, 1] in [list(t) for t in rep.encoder_terms["terms"]]
    assert not rep.goodness_of_fit["fails"]


def test_a_fold_and_a_robust_fit_keep_the_placements(poses):
    """Every subset of the poses (a cross-validation fold, a robust fit's inliers) carries its plate
    setups' placements: a fold's held-out poses are judged against the holes where its placement puts
    them, so a carried re-clamp's held-out error is near the unmoved plate's, not the moved one's."""
    counts, targets = poses
    problem = _problem(poses, _terms(targets))
    rows = np.arange(0, len(PLAN), 2)
    assert problem.subset(rows).setups is not None and problem.without(rows).setups is not None
    assert np.array_equal(problem.subset(rows).setups.columns_mm, problem.setups.columns_mm[rows])
    held = run_calibration(counts, targets, STATION, FitOptions(), tags=_tags([1] * FIRST + [2] * (len(PLAN) - FIRST)))
    untagged = run_calibration(counts, targets, STATION, FitOptions(), tags=_tags(None))
    unmoved = run_calibration(*simulate_poses(TRUE, STATION, PLAN, np.random.default_rng(73)), STATION, FitOptions(),
                              tags=_tags(None))
    assert held.placements and held.holdout_sum_rms_m is not None
    assert untagged.holdout_sum_rms_m is not None and unmoved.holdout_sum_rms_m is not None
    assert held.holdout_sum_rms_m < untagged.holdout_sum_rms_m
    assert held.holdout_sum_rms_m < 1.1 * unmoved.holdout_sum_rms_m
