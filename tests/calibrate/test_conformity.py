"""The ISO 14253-1 decision with three outcomes, the test value's U, the bar and its positions."""

import datetime as dt

import numpy as np
import pytest

from calibrate.arm import ArmModel
from calibrate.artefact import POSITIONS, ArtefactConfig, end_points_m, fitting_positions, position
from calibrate.bar_test import BarSeating, bar_repeatability, bar_test
from calibrate.conformity import (
    EXIT_CODES,
    Conformity,
    Repeatability,
    Temperature,
    ValueGroup,
    bar_length_u_mm,
    corrected_length_mm,
    decide,
    pooled_repeatability,
)
from calibrate.errors import InputError
from calibrate.mpe import VerificationConfig
from calibrate.simulate import simulate_bar_seatings
from calibrate.station import StationConfig
from calibrate.verification import BarInput, make_points, measured_tips_m, verify, with_conformity

STATION = StationConfig()
MPE = VerificationConfig()
BAR = ArtefactConfig(name="bar-200", length_mm=200.0, U_mm=0.002, certificate="K-1", calibrated_on=dt.date(2026, 4, 12))


def _values(v, mpe=3.0, u=0.5):
    v = np.atleast_1d(np.asarray(v, float))
    return ValueGroup("plate length", v, np.full(v.shape, mpe), np.full(v.shape, u))


@pytest.mark.parametrize(("values", "outcome"), [
    ([1.0, 2.5], Conformity.CONFORMS),           # all within MPE - U (3.0 - 0.5)
    ([1.0, 2.5 + 1e-12], Conformity.CONFORMS),   # at the limit, by rounding
    ([1.0, 2.6], Conformity.NOT_PROVEN),         # inside the uncertainty zone, under the MPE
    ([1.0, 3.4], Conformity.NOT_PROVEN),         # over the MPE, but not proven beyond MPE + U
    ([1.0, 3.6], Conformity.DOES_NOT_CONFORM),   # beyond MPE + U
    ([3.6, 2.9], Conformity.DOES_NOT_CONFORM),   # one beyond decides, whatever the others
])
def test_the_three_outcomes_follow_the_zones(values, outcome):
    assert decide([_values(values)]).outcome is outcome


def test_the_governing_value_and_the_findings_outside_the_test_values():
    d = decide([_values([1.0, 2.7]), ValueGroup("articulation", np.array([0.5]), np.array([4.0]), np.array([0.3]))])
    assert d.outcome is Conformity.NOT_PROVEN and d.kind == "plate length" and d.value_mm == 2.7 and d.U_mm == 0.5
    assert d.to_dict()["decision"] == "not_proven" and d.to_dict()["U_mm"] == 0.5
    # the volume the test did not measure keeps a result from conforming, never makes it non-conforming
    unproven = decide([_values([1.0])], unproven=["the volume"])
    assert unproven.outcome is Conformity.NOT_PROVEN and unproven.reasons == ("the volume",)
    assert decide([_values([1.0])], beyond=["x"]).outcome is Conformity.DOES_NOT_CONFORM
    assert decide([]).outcome is Conformity.NOT_PROVEN
    assert EXIT_CODES == {Conformity.CONFORMS: 0, Conformity.DOES_NOT_CONFORM: 1, Conformity.NOT_PROVEN: 8}


def test_a_prediction_keeps_a_result_from_conforming_and_never_rejects_it():
    measured = _values([1.0])
    pred = ValueGroup("volume prediction", np.array([2.9]), np.array([3.0]), np.array([0.2]), rejects=False)
    d = decide([measured, pred])  # 2.9 + 0.2 > 3.0: inside the prediction's uncertainty zone
    assert d.outcome is Conformity.NOT_PROVEN and d.kind == "volume prediction" and d.U_mm == 0.2
    assert d.U_max_mm == 0.5 and dict(d.U_by_kind) == {"plate length": 0.5, "volume prediction": 0.2}
    far = ValueGroup("volume prediction", np.array([9.0]), np.array([3.0]), np.array([0.2]), rejects=False)
    assert decide([measured, far]).outcome is Conformity.NOT_PROVEN  # beyond MPE + U, yet not measured
    low = ValueGroup("volume prediction", np.array([2.7]), np.array([3.0]), np.array([0.2]), rejects=False)
    assert decide([measured, low]).outcome is Conformity.CONFORMS
    assert decide([measured, low]).to_dict()["U_by_kind_mm"] == {"plate length": 0.5, "volume prediction": 0.2}


def test_the_bar_length_uncertainty_budget():
    known = Temperature.of(21.0, (18.0, 22.0), 0.3)
    U, u_cal, u_th, u_rep = bar_length_u_mm(200.0, 0.002, 11.5e-6, 1e-6, known, Repeatability(0.1, 5, "x"))
    assert u_cal == 0.001 and u_rep == 0.1
    assert u_th == pytest.approx(200.0 * np.hypot(11.5e-6 * 0.3, 1e-6 * 1.0))
    assert pytest.approx(2 * np.sqrt(u_cal**2 + u_th**2 + 2 * 0.1**2)) == U
    unknown = Temperature.of(None, (18.0, 22.0), 0.3)  # anywhere in the allowed range: uniform
    assert unknown.t_c == 20.0 and unknown.u_k == pytest.approx(2 / np.sqrt(3)) and not unknown.entered
    assert corrected_length_mm(200.0, 11.5e-6, 22.0) == pytest.approx(200.0 * (1 + 2 * 11.5e-6))


def test_repeatability_is_pooled_from_repeated_seatings_only():
    a = np.array([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0]])
    r = pooled_repeatability([a, np.array([[5.0, 5.0, 5.0]])])  # a single seating adds nothing
    assert r is not None and r.dof == 1 and r.u_mm == pytest.approx(np.sqrt(2 * 0.15**2 / 3))
    assert pooled_repeatability([np.zeros((1, 3))]) is None


def test_seven_positions_over_the_volume_hold_a_200_mm_bar_in_reach():
    assert len(POSITIONS) >= 7 and len({p.name for p in POSITIONS}) == len(POSITIONS)
    assert [p.name for p in fitting_positions(STATION, 200.0)] == [p.name for p in POSITIONS]
    box = STATION.plate.volume_m()
    dirs = []
    for p in POSITIONS:
        a, b = end_points_m(STATION, p, 200.0)
        assert np.linalg.norm(np.subtract(b, a)) == pytest.approx(0.2)
        assert all(lo - 1e-12 <= v <= hi + 1e-12 for end in (a, b) for v, (lo, hi) in zip(end, box))
        dirs.append(np.subtract(b, a) / 0.2)
    assert np.linalg.matrix_rank(np.array(dirs)) == 3  # every direction of space, not one plane
    with pytest.raises(ValueError, match="does not fit position P1"):
        end_points_m(STATION, position("p1"), 300.0)
    with pytest.raises(ValueError, match="one of P1"):
        position("P9")


@pytest.fixture(scope="module")
def bar_seatings():
    """A bar measured by the true (here: the nominal) arm in every position, P1's ends twice."""
    from calibrate.params import nominal_vector

    p = nominal_vector(STATION)
    plan = [(pos.name, e, "up") for pos in POSITIONS for e in "AB"] + [("P1", "A", "up"), ("P1", "B", "up")]
    counts = simulate_bar_seatings(p, STATION, 200.0, plan, np.random.default_rng(3), jitter_counts=0.3)
    tips = measured_tips_m(ArmModel.of(p, STATION), counts)
    return p, tuple(BarSeating(n, e, el, tuple(t), None, tuple(float(x) for x in c))
                    for (n, e, el), t, c in zip(plan, tips, counts))


def test_the_bar_test_measures_every_position_with_both_ends(bar_seatings):
    _, seat = bar_seatings
    rep = bar_repeatability(seat)
    assert rep is not None and rep.dof == 2  # P1's two ends, each seated twice
    t = bar_test(BAR, seat, MPE, Temperature.of(20.0, (18.0, 22.0), 0.3), rep)
    assert [x.position for x in t.lengths] == [p.name for p in POSITIONS] and t.incomplete == ()
    assert t.lengths[0].n_a == 2 and all(x.nominal_mm == 200.0 for x in t.lengths)
    # the nominal arm reads its own bar within its quantisation (a count is 0.35 deg)
    assert t.e_max_mm is not None and t.e_max_mm < 6.0
    assert t.to_dict()["positions"][0]["U_mm"] == t.lengths[0].U_mm
    with pytest.raises(InputError, match="no position has both ends"):
        bar_test(BAR, [s for s in seat if s.end == "A"], MPE, Temperature.of(20.0, (18.0, 22.0), 0.3), rep)


def test_the_verification_decides_over_plate_and_bar(bar_seatings):
    p, seat = bar_seatings
    nominal = np.array([[-0.3, -0.14, 0.0], [-0.12, 0.14, 0.08], [-0.3, -0.14, 0.0]])
    counts = np.zeros((3, 3))
    pts = make_points(counts, nominal, ArmModel.of(p, STATION), [1, 2, 3], ["A1", "J15", "A1"], [0.0, 80.0, 0.0],
                      ["up", "up", "up"])
    # measured = nominal, A1 seated twice in one elbow at one place: repeatability zero
    pts = [type(q)(q.pose_id, q.hole, q.height_mm, q.elbow, q.nominal_m, q.nominal_m) for q in pts]
    base = verify(pts, MPE)
    r = with_conformity(base, STATION)
    assert r.conformity is not None and r.conformity.outcome is Conformity.CONFORMS
    assert r.repeatability is not None and r.repeatability.u_mm == 0.0
    assert r.to_dict()["decision"] == "conforms" and r.to_dict()["U_mm"] == pytest.approx(r.conformity.U_mm)
    bar = BarInput(BAR, seat, Temperature.of(20.0, (18.0, 22.0), 0.3))
    rb = with_conformity(base, STATION, bar)
    assert rb.bar is not None and rb.to_dict()["bar"]["artefact"] == "bar-200"
    assert rb.repeatability is not None and rb.repeatability.dof == 3  # the plate's 1 and the bar's 2
    # a bar that reads 10 mm long is proven beyond its MPE whatever the plate says
    long = tuple(BarSeating(s.position, s.end, s.elbow, tuple(np.add(s.measured_m, (0.01, 0, 0)))
                            if s.end == "B" and s.position == "P1" else s.measured_m) for s in seat)
    bad = with_conformity(base, STATION, BarInput(BAR, long, bar.temperature))
    assert bad.conformity is not None and bad.conformity.outcome is Conformity.DOES_NOT_CONFORM
    assert bad.conformity.kind == "bar length" and bad.conformity.label == "bar-200 in P1"


def test_the_bar_s_lengths_condition_the_prediction_over_the_volume(bar_seatings):
    """``verify_model`` with a bar: the volume's prediction takes the bar's seven lengths, and the
    decision states the prediction as a value of its own with its U."""
    from calibrate.simulate import simulate_poses
    from calibrate.verification import VerificationPoses, verify_model

    p, seat = bar_seatings
    plan = [("A1", 0.0, "up"), ("A1", 0.0, "down"), ("J15", 80.0, "up"), ("J15", 80.0, "down")]
    counts, targets = simulate_poses(p, STATION, plan, np.random.default_rng(0))
    poses = VerificationPoses.of(counts, targets, holes=[x[0] for x in plan], heights_mm=[x[1] for x in plan],
                                 elbows=[x[2] for x in plan])
    cov = np.diag(np.full(15, 1e-8))
    bar = BarInput(BAR, seat, Temperature.of(20.0, (18.0, 22.0), 0.3))
    plate = verify_model(ArmModel.of(p, STATION), poses, STATION, MPE, covariance=cov)
    both = verify_model(ArmModel.of(p, STATION), poses, STATION, MPE, covariance=cov, bar=bar)
    assert plate.volume is not None and both.volume is not None and both.conformity is not None
    assert plate.volume.n_lengths_observed == 0 and both.volume.n_lengths_observed == len(POSITIONS)
    assert both.volume.U_ratio < plate.volume.U_ratio
    kinds = dict(both.conformity.U_by_kind)
    assert kinds["volume prediction"] > 0.0 and "bar length" in kinds and both.bar is not None
    # a position whose two ends read the same counts (one cone seated twice, tagged A and B) observes no
    # direction: the prediction leaves it out and the bar test still judges its length
    same = tuple(BarSeating(s.position, s.end, s.elbow, seat[0].measured_m, None, seat[0].counts)
                 if s.position == "P1" else s for s in seat)
    once = verify_model(ArmModel.of(p, STATION), poses, STATION, MPE, covariance=cov, bar=BarInput(BAR, same, bar.temperature))
    assert once.volume is not None and once.volume.n_lengths_observed == len(POSITIONS) - 1
    assert once.conformity is not None and once.conformity.outcome is Conformity.DOES_NOT_CONFORM
    assert once.bar is not None and once.bar.lengths[0].measured_mm == 0.0


def test_a_bound_model_record_without_its_terms_is_one_clear_error():
    from calibrate.encoder_select import BoundModel

    with pytest.raises(InputError, match="the calibration's bound model cannot be read"):
        BoundModel.from_dict({"covariance": np.eye(15).tolist()})
