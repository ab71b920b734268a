"""The verification definitions on hand-made points: a known error gives a known E and L."""

import math

import numpy as np
import pytest

from calibrate.arm import ArmModel
from calibrate.errors import InputError
from calibrate.simulate import perturbed_arm, simulate_poses
from calibrate.station import StationConfig, plate_hole
from calibrate.verification import (
    Point,
    VerificationConfig,
    VerificationPoses,
    articulation_test,
    length_test,
    verification_uncertainty,
    verify,
    verify_model,
    worse_beyond_uncertainty,
)
from daq.service.capture import plan_remaining, verification_plan

STATION = StationConfig()
MPE = VerificationConfig(length_a_mm=1.0, length_k=100.0, articulation_mm=0.5)


def _pt(hole, height, elbow, offset_mm=(0.0, 0.0, 0.0), pid=None):
    h = plate_hole(STATION.plate, hole, height)
    meas = tuple(v + o / 1000.0 for v, o in zip(h.position_m, offset_mm))
    return Point(pid, h.label, h.height_mm, elbow, h.position_m, meas)


def test_a_known_stretch_gives_a_known_length_error():
    # A1 and J1 at 0 mm are 180 mm apart along x; J1 measured 0.3 mm farther out along x
    pts = [_pt("A1", 0, "up", pid=1), _pt("J1", 0, "up", (0.3, 0.0, 0.0), pid=2)]
    lt = length_test(pts)
    assert lt.n_pairs == 1
    assert lt.nominal_mm[0] == pytest.approx(180.0)
    assert lt.measured_mm[0] == pytest.approx(180.3)
    assert lt.error_mm[0] == pytest.approx(0.3)
    r = verify(pts, MPE)
    d = r.to_dict()
    assert d["length"]["e_max_mm"] == pytest.approx(0.3)
    assert d["length"]["e_rms_mm"] == pytest.approx(0.3)
    assert {d["length"]["worst"]["a"]["pose_id"], d["length"]["worst"]["b"]["pose_id"]} == {1, 2}
    assert d["length"]["worst"]["mpe_mm"] == pytest.approx(1.0 + 180.0 / 100.0)
    # one location each: no articulation test, so not passed, and it says why
    assert d["articulation"]["n_locations"] == 0 and d["articulation"]["l_max_mm"] is None
    assert d["passed"] is False and "articulation test not done" in d["failures"][0]


def test_pairs_at_one_location_are_not_lengths_and_spread_is_the_largest_distance():
    # C7 at 40 mm three times: up exact, down 0.4 mm off in y, a repeat 0.3 mm off in z
    pts = [
        _pt("C7", 40, "up", pid=1), _pt("C7", 40, "down", (0.0, 0.4, 0.0), pid=2),
        _pt("C7", 40, "up", (0.0, 0.0, 0.3), pid=3), _pt("C7", 0, "up", pid=4),
    ]
    lt = length_test(pts)
    # only pairs with the C7 @ 0 point: three of them (the three C7 @ 40 points are one location)
    assert lt.n_pairs == 3
    assert sorted(lt.nominal_mm) == pytest.approx([40.0] * 3)
    # the point 0.3 mm higher gives E = +0.3; the one 0.4 mm off in y gives sqrt(40² + 0.4²) - 40
    assert sorted(lt.error_mm) == pytest.approx(sorted([0.0, math.hypot(40.0, 0.4) - 40.0, 0.3]))
    spreads = articulation_test(pts)
    assert len(spreads) == 1
    s = spreads[0]
    assert (s.hole, s.height_mm, len(s.members)) == ("C7", 40.0, 3)
    assert s.spread_mm == pytest.approx(0.5)  # (0, 0.4, 0) to (0, 0, 0.3)
    assert set(s.pair) == {1, 2}
    r = verify(pts, MPE).to_dict()
    assert r["articulation"]["l_max_mm"] == pytest.approx(0.5)
    assert r["articulation"]["worst"]["hole"] == "C7" and r["articulation"]["worst"]["pose_ids"] == [1, 2, 3]
    assert r["passed"] is True  # 0.5 <= 0.5 and every |E| <= 1 + 40/100


def test_decision_is_simple_acceptance_against_a_plus_length_over_k():
    base = [_pt("A1", 0, "up", pid=1), _pt("A1", 0, "down", pid=2)]
    # E = MPE_E(180 mm) = 2.8 mm exactly passes, a little more fails
    ok = verify(base + [_pt("J1", 0, "up", (2.8, 0, 0), pid=3)], MPE)
    assert ok.passed and ok.e_max_mm == pytest.approx(2.8)
    bad = verify(base + [_pt("J1", 0, "up", (2.81, 0, 0), pid=3)], MPE)
    assert not bad.passed and "exceed MPE_E" in bad.failures[0]
    # the guard band narrows the zone: the same 2.8 mm fails with a 0.05 mm band
    assert not verify(base + [_pt("J1", 0, "up", (2.8, 0, 0), pid=3)], MPE, guard_band_mm=0.05).passed
    # a spread over MPE_L fails the articulation test
    wide = verify([_pt("A1", 0, "up"), _pt("A1", 0, "down", (0.6, 0, 0)), _pt("J1", 0, "up")], MPE)
    assert not wide.passed and any("MPE_L" in f for f in wide.failures)


def test_no_point_and_a_single_location_are_clear_errors():
    with pytest.raises(InputError, match="no verification points"):
        verify([], MPE)
    with pytest.raises(InputError, match="one location"):
        verify([_pt("A1", 0, "up"), _pt("A1", 0, "down")], MPE)


def test_measured_positions_are_the_models_tips_and_the_nominal_arm_fails_on_a_perturbed_arm():
    true = perturbed_arm(STATION, np.random.default_rng(3))
    plan = [(s.hole, s.height_mm, s.elbow) for s in verification_plan(STATION)]
    counts, targets = simulate_poses(true, STATION, plan, np.random.default_rng(0))
    kw = {"holes": [p[0] for p in plan], "heights_mm": [p[1] for p in plan], "elbows": [p[2] for p in plan]}
    default = VerificationConfig()
    # the true arm measures every hole to within the 10-bit quantisation: passes
    exact = verify_model(ArmModel.of(true, STATION), VerificationPoses.of(counts, targets, **kw), STATION, default)
    assert exact.passed, exact.failures
    nominal = verify_model(ArmModel.nominal(STATION), VerificationPoses.of(counts, targets, **kw), STATION, default)
    assert not nominal.passed
    assert nominal.e_max_mm > exact.e_max_mm and nominal.l_max_mm > exact.l_max_mm


def test_uncertainty_of_the_figures_and_the_worse_beyond_uncertainty_rule():
    pts_a = [_pt("A1", 0, "up"), _pt("A1", 0, "down", (0.2, 0, 0)), _pt("J1", 0, "up", (0.5, 0, 0))]
    pts_b = [_pt("A1", 0, "up"), _pt("A1", 0, "down", (0.2, 0, 0)), _pt("J1", 0, "up", (1.5, 0, 0))]
    a, b = verify(pts_a, MPE), verify(pts_b, MPE)
    assert worse_beyond_uncertainty(a, b) == []  # a is better
    assert worse_beyond_uncertainty(b, a)[0].startswith("E max 1.500 mm against 0.500 mm")
    # with a 0.4 mm standard uncertainty on each figure, a 1 mm gap is within 2 * sqrt(2) * 0.4
    fuzzy_a = verify(pts_a, MPE).__class__(**{**a.__dict__, "u_e_max_mm": 0.4})
    fuzzy_b = verify(pts_b, MPE).__class__(**{**b.__dict__, "u_e_max_mm": 0.4})
    assert worse_beyond_uncertainty(fuzzy_b, fuzzy_a) == []


def test_the_test_uncertainty_of_e_and_l_comes_from_the_plate_the_blocks_and_the_probing_scatter():
    # A1 probed three times: 0.1 mm either side of the first along x and one on it -> scatter about the mean
    pts = [_pt("A1", 0, "up"), _pt("A1", 0, "down", (0.1, 0, 0)), _pt("A1", 0, "up", (-0.1, 0, 0)),
           _pt("J1", 0, "up"), _pt("J1", 0, "down", (0.0, 0.3, 0))]
    spreads = articulation_test(pts)
    b = verification_uncertainty(pts, spreads, hole_tolerance_m=10e-6, gauge_tolerance_m=2e-6)
    # Σ|p - mean|²: A1 0.01 + 0.01 + 0 mm², J1 2 * 0.15² mm²; dof 2 + 1; three axes
    u_probe = math.sqrt((0.02 + 2 * 0.15**2) / (3 * 3))
    assert (b.u_probe_mm, b.probe_dof) == (pytest.approx(u_probe), 3)
    assert b.u_hole_mm == pytest.approx(0.01 / math.sqrt(3)) and b.u_gauge_mm == pytest.approx(0.002 / math.sqrt(3))
    assert b.U_e_mm == pytest.approx(2 * math.sqrt(2 * (0.01**2 / 3 + 0.002**2 / 3 + u_probe**2)))
    assert b.U_l_mm == pytest.approx(2 * math.sqrt(2) * u_probe)  # same hole, same height: plate and blocks cancel
    none = verification_uncertainty(pts[:1] + pts[3:4], [], 10e-6, 2e-6)
    assert none.u_probe_mm is None and none.U_l_mm is None
    assert none.U_e_mm == pytest.approx(2 * math.sqrt(2 * (0.01**2 + 0.002**2) / 3))


def test_the_guard_band_is_the_test_uncertainty_u_e_on_mpe_e_and_u_l_on_mpe_l():
    plan = [("A1", 0.0, "up"), ("A1", 0.0, "down"), ("J15", 80.0, "up"), ("J15", 80.0, "down")]
    true = perturbed_arm(STATION, np.random.default_rng(3))
    counts, targets = simulate_poses(true, STATION, plan, np.random.default_rng(0))
    kw = {"holes": [p[0] for p in plan], "heights_mm": [p[1] for p in plan], "elbows": [p[2] for p in plan]}
    simple = verify_model(ArmModel.of(true, STATION), VerificationPoses.of(counts, targets, **kw), STATION, MPE)
    guarded = verify_model(ArmModel.of(true, STATION), VerificationPoses.of(counts, targets, **kw), STATION, MPE.model_copy(update={"guard_band": True}))
    budget = guarded.test_uncertainty
    assert simple.guard_band_mm == 0.0 and simple.test_uncertainty == budget  # stated either way
    d = guarded.to_dict()
    assert d["guard_band_mm"] == pytest.approx(budget.U_e_mm) and d["guard_band_l_mm"] == pytest.approx(budget.U_l_mm)
    assert d["test_uncertainty"]["U_e_mm"] == pytest.approx(budget.U_e_mm) and d["test_uncertainty"]["k"] == 2.0
    # an MPE_L just above L passes by simple acceptance and fails inside the conformance zone
    lmax = simple.l_max_mm
    tight = MPE.model_copy(update={"articulation_mm": lmax + budget.U_l_mm / 2, "length_a_mm": 50.0})
    assert verify_model(ArmModel.of(true, STATION), VerificationPoses.of(counts, targets, **kw), STATION, tight).passed
    assert not verify_model(ArmModel.of(true, STATION), VerificationPoses.of(counts, targets, **kw), STATION, tight.model_copy(update={"guard_band": True})).passed


def test_uncertainty_from_the_covariance_is_the_propagated_distance_sigma():
    true = perturbed_arm(STATION, np.random.default_rng(3))
    plan = [("A1", 0.0, "up"), ("J15", 80.0, "up"), ("A1", 0.0, "down")]
    counts, targets = simulate_poses(true, STATION, plan, np.random.default_rng(0))
    cov = np.zeros((15, 15))
    cov[4, 4] = (1e-3) ** 2  # a0 known to 1 mm: moves every point the same, no length changes
    poses = VerificationPoses.of(counts, targets, holes=[p[0] for p in plan], heights_mm=[p[1] for p in plan],
                                 elbows=[p[2] for p in plan])
    r = verify_model(ArmModel.of(true, STATION), poses, STATION, MPE, covariance=cov)
    assert r.u_e_max_mm == pytest.approx(0.0, abs=1e-9) and r.u_l_max_mm == pytest.approx(0.0, abs=1e-9)
    cov = np.zeros((15, 15))
    cov[6, 6] = (1e-3) ** 2  # a2 to 1 mm: lengths change
    poses = VerificationPoses.of(counts, targets, holes=[p[0] for p in plan], heights_mm=[p[1] for p in plan],
                                 elbows=[p[2] for p in plan])
    r = verify_model(ArmModel.of(true, STATION), poses, STATION, MPE, covariance=cov)
    assert 0.0 < r.u_e_max_mm < 2.0


def test_the_verification_plan_spreads_over_the_plate_heights_and_both_elbows():
    plan = verification_plan(STATION)
    locs = {(s.hole, s.height_mm) for s in plan}
    assert len(plan) == 2 * len(locs)
    for loc in locs:
        assert {s.elbow for s in plan if (s.hole, s.height_mm) == loc} == {"up", "down"}
    assert {s.height_mm for s in plan} == {0.0, 40.0, 80.0}
    # the long space diagonals: opposite corners at opposite heights
    assert {("A1", 0.0), ("J15", 80.0), ("J1", 0.0), ("A15", 80.0)} <= locs
    # every pose is reachable by a perturbed arm (the simulator raises otherwise)
    for seed in range(3):
        true = perturbed_arm(STATION, np.random.default_rng(seed))
        simulate_poses(true, STATION, [(s.hole, s.height_mm, s.elbow) for s in plan], np.random.default_rng(0))
    left = plan_remaining(plan, [("A1", 0.0, "up"), ("E8", 40.0, "down")])
    assert len(left) == len(plan) - 2 and all(s.tag() not in ("A1 0 up", "E8 40 down") for s in left)


def test_the_uncertainty_over_the_plate_is_the_covariance_carried_to_every_hole():
    """Every hole and elbow at once gives, hole by hole, k·sqrt(trace(J C Jᵀ)) of the one-point inverse kinematics."""
    from calibrate.ik import inverse_kinematics_deg
    from calibrate.jacobian import joint_space_jacobian
    from calibrate.verification import plate_uncertainty

    arm = perturbed_arm(STATION, np.random.default_rng(5))
    a = np.random.default_rng(6).normal(size=(15, 15)) * 1e-5
    cov = a @ a.T
    maps = plate_uncertainty(arm, cov, STATION)
    assert [m.height_mm for m in maps] == list(STATION.plate.heights_mm)
    for m in maps:
        for r in range(STATION.plate.rows):
            for c, col in enumerate(STATION.plate.columns):
                hole = plate_hole(STATION.plate, f"{col}{r + 1}", m.height_mm)
                for e, elbow in enumerate(m.elbows):
                    try:
                        theta = inverse_kinematics_deg(arm, np.array(hole.position_m), elbow, STATION)
                    except InputError:
                        assert math.isnan(m.u_mm[r, c, e])
                        continue
                    jac = joint_space_jacobian(arm, theta[None, :])[0]
                    want = 2.0 * math.sqrt(float(np.trace(jac @ cov @ jac.T))) * 1e3
                    assert m.u_mm[r, c, e] == pytest.approx(want, rel=1e-9)
