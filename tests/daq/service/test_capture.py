"""The pure capture logic: stable windows, tags, most-likely hole, next poses."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from support import FakeClock

from calibrate.errors import CaptureRefused, InputError, Remedy
from calibrate.params import nominal_vector
from calibrate.simulate import perturbed_arm, simulate_poses
from calibrate.station import StationConfig, all_holes, plate_hole
from daq.enc3.codec import encode_word
from daq.service import capture
from daq.settings import Settings

STATION = StationConfig()


@dataclass(frozen=True)
class R:
    """The fields of a driver Reading that the capture logic uses."""

    counts: tuple[int, int, int]
    host_monotonic_s: float
    valid: tuple[bool, bool, bool] = (True, True, True)
    reasons: tuple = (None, None, None)
    warnings: tuple[bool, bool, bool] = (False, False, False)
    t_us: int = 0
    host_utc: str = "2026-01-01T00:00:00Z"

    @property
    def words(self) -> tuple[int, int, int]:
        return tuple(encode_word(c) for c in self.counts)


def judged(readings, now_s, settle_s, **kw):
    """stable_reading's one result, split for the asserts: (the stable reading, None) or (None, why)."""
    out = capture.stable_reading(readings, now_s, settle_s, **kw)
    return (out, None) if isinstance(out, capture.StableReading) else (None, out)


def stream(counts_list, start_s=0.0, period_s=0.01, **kw):
    return [R(tuple(c), start_s + i * period_s, t_us=i * 10_000, **kw) for i, c in enumerate(counts_list)]


def test_still_arm_gives_the_low_median_of_the_window():
    counts = [(500 + (i % 2), 300, 700 - (i % 3 == 0)) for i in range(100)]
    rs = stream(counts)
    now = rs[-1].host_monotonic_s + 0.001
    stable, reason = judged(rs, now, 0.3)
    assert reason is None
    window = [r for r in rs if r.host_monotonic_s >= rs[-1].host_monotonic_s - 0.3]  # ends at the last reading
    assert stable.window_n == len(window)
    for j in range(3):
        vals = sorted(r.counts[j] for r in window)
        assert stable.counts[j] == vals[(len(vals) - 1) // 2]
        assert stable.words[j] == encode_word(stable.counts[j])
    assert stable.spread_counts == 1
    assert stable.t_us == rs[-1].t_us and stable.host_monotonic_s == rs[-1].host_monotonic_s


def test_the_window_keeps_each_joints_spread_and_standard_deviation():
    counts = [(500 + (i % 2), 300, 700 - (i % 4 == 0)) for i in range(100)]
    rs = stream(counts)
    now = rs[-1].host_monotonic_s + 0.001
    stable, _ = judged(rs, now, 0.3)
    window = np.array([r.counts for r in rs if r.host_monotonic_s >= rs[-1].host_monotonic_s - 0.3])
    assert stable.joint_spreads_counts == (1, 0, 1)
    np.testing.assert_allclose(stable.joint_sd_counts, np.std(window, axis=0, ddof=1))
    wrapped, _ = judged(stream([(1023 if i % 2 else 0, 10, 10) for i in range(60)]), 0.59, 0.3)
    assert wrapped.joint_spreads_counts[0] == 1 and 0.4 < wrapped.joint_sd_counts[0] < 0.6  # across the wrap


def test_a_host_late_with_its_readings_still_judges_a_whole_window():
    """The window ends at the last reading: judged 0.12 s after it (a busy host), a drift of a
    count every 0.1 s over the 0.3 s before it is movement, not the last 0.18 s of near stillness."""
    counts = [(500, 300, 700 + i // 10) for i in range(60)]  # joint 3: a count every 0.1 s
    rs = stream(counts)
    late = rs[-1].host_monotonic_s + 0.12  # within the 0.25 s the stream may be quiet
    stable, reason = judged(rs, late, 0.3, min_readings=15)
    assert stable is None and reason.code == "moved" and "joint 3 moved" in reason.message, reason
    still = stream([(500, 300, 700)] * 60)
    stable, reason = judged(still, still[-1].host_monotonic_s + 0.2, 0.3, min_readings=15)
    assert reason is None and stable.window_n == 31


def test_a_gap_the_board_overran_into_does_not_shorten_what_the_window_judges():
    """A host that reads late makes the board drop samples: a gap (under the 0.25 s a stream may
    be quiet) just after the window's start leaves only its last 0.15 s inside it.  The reading
    the window starts from is judged with them: over the whole 0.3 s joint 3 crept 3 counts."""
    creep = [(500, 300, 700 + i // 10) for i in range(100)]  # joint 3: a count every 0.1 s
    rs = stream(creep)
    last = rs[-1].host_monotonic_s
    kept = [r for r in rs if not last - 0.305 < r.host_monotonic_s < last - 0.155]  # 0.15 s dropped
    stable, reason = judged(kept, last, 0.3, min_readings=15)
    assert stable is None and reason.code == "moved" and "joint 3 moved 3 counts" in reason.message, reason
    # the same gap in a still arm's stream: settled, on the readings inside the window
    still = [r for r in stream([(500, 300, 700)] * 100) if not last - 0.305 < r.host_monotonic_s < last - 0.155]
    stable, reason = judged(still, last, 0.3, min_readings=15)
    assert reason is None and stable.counts == (500, 300, 700) and stable.window_n == 16


def test_counts_across_the_wrap_are_still():
    rs = stream([(1023 if i % 2 else 0, 10, 10) for i in range(60)])
    stable, reason = judged(rs, rs[-1].host_monotonic_s, 0.3)
    assert reason is None and stable.counts[0] in (0, 1023) and stable.spread_counts == 1


def test_a_moving_joint_is_named():
    rs = stream([(500, 300 + i // 10, 700) for i in range(100)])
    stable, reason = judged(rs, rs[-1].host_monotonic_s, 0.3)
    assert stable is None and reason.message.startswith("joint 2 moved 3 counts")


def test_movement_before_the_window_does_not_matter():
    rs = stream([(500, 300 if i > 40 else i, 700) for i in range(100)])
    stable, reason = judged(rs, rs[-1].host_monotonic_s, 0.3)
    assert reason is None and stable.counts == (500, 300, 700)


def test_invalid_word_and_magnet_warning_are_named():
    good = stream([(500, 300, 700)] * 100)
    bad = good[:-5] + [
        R(r.counts, r.host_monotonic_s, valid=(True, True, False), reasons=(None, None, "ocf")) for r in good[-5:]
    ]
    stable, reason = judged(bad, bad[-1].host_monotonic_s, 0.3)
    assert stable is None and reason.message.startswith("joint 3 encoder reading invalid (ocf)")
    warn = good[:-1] + [R(good[-1].counts, good[-1].host_monotonic_s, warnings=(True, False, False))]
    stable, reason = judged(warn, warn[-1].host_monotonic_s, 0.3)
    assert stable is None and "joint 1" in reason.message and "magnet" in reason.message


def test_too_little_history_stale_stream_and_gaps_are_refused():
    rs = stream([(500, 300, 700)] * 10)  # 0.09 s of readings
    assert judged(rs, rs[-1].host_monotonic_s, 0.3)[1].message.startswith("only 0.09 s")
    rs = stream([(500, 300, 700)] * 100)
    assert "no reading from the board for 1.0 s" in judged(rs, rs[-1].host_monotonic_s + 1.0, 0.3)[1].message
    gappy = [r for r in rs if not 0.70 < r.host_monotonic_s < 0.97]
    assert "interrupted" in judged(gappy, gappy[-1].host_monotonic_s, 0.3)[1].message
    assert judged([], 0.0, 0.3) == (None, capture.Unsettled(capture.UnsettledCode.NO_READINGS,
                                                            "no readings from the board yet"))


def test_parse_tag():
    assert capture.parse_tag("c7 40") == ("C7", 40.0, None)
    assert capture.parse_tag(" J15 80mm down ") == ("J15", 80.0, "down")
    for bad in ("C7", "C7 forty", "C7 40 sideways", "C7 40 up extra"):
        with pytest.raises(InputError):
            capture.parse_tag(bad)


def test_tags_the_plate_cannot_have_are_refused():
    plate = STATION.plate
    with pytest.raises(InputError, match="not on the plate"):
        capture.check_tag(plate, "K7", 40, None, [])
    with pytest.raises(InputError, match="not a plate height"):
        capture.check_tag(plate, "C7", 20, None, [])
    taken = [("C7", 40.0, "up")]
    with pytest.raises(InputError, match="already captured"):
        capture.check_tag(plate, "C7", 40, "up", taken)
    assert capture.check_tag(plate, "C7", 40, "down", taken).label == "C7"
    assert capture.check_tag(plate, "C7", 0, "up", taken).height_mm == 0.0


def counts_at(params, hole, height, elbow):
    counts, _ = simulate_poses(params, STATION, [(hole, float(height), elbow)], np.random.default_rng(0))
    return counts[0]


def test_a_right_tag_matches_with_the_true_arm(true_arm):
    c = counts_at(true_arm, "D9", 80, "down")
    chk = capture.check_position(STATION, true_arm, c, plate_hole(STATION.plate, "D9", 80), 6e-3)
    assert chk.ok and chk.distance_m < 4e-3 and chk.likely.hole.label == "D9" and chk.likely.hole.height_mm == 80


def test_a_neighbouring_hole_is_refused_with_the_hole_it_is(true_arm):
    c = counts_at(true_arm, "D9", 40, "up")
    chk = capture.check_position(STATION, true_arm, c, plate_hole(STATION.plate, "D10", 40), 6e-3, "calibration 1")
    assert not chk.ok
    assert (chk.likely.hole.label, chk.likely.hole.height_mm) == ("D9", 40.0)
    assert "most likely D9 at 40 mm" in chk.message() and "gauge" not in chk.message()


def test_a_missing_gauge_block_is_told(true_arm):
    c = counts_at(true_arm, "G4", 0, "up")  # operator thinks the plate is at 40 mm
    chk = capture.check_position(STATION, nominal_vector(STATION), c, plate_hole(STATION.plate, "G4", 40), 15e-3)
    assert not chk.ok
    assert (chk.likely.hole.label, chk.likely.hole.height_mm) == ("G4", 0.0)
    assert "gauge block missing" in chk.message()
    assert [m.hole.height_mm for m in chk.nearest] == [0.0, 40.0, 80.0]


NOMINAL_TOL_M = Settings().tag_tolerance_nominal_mm / 1e3
MARGIN_M = Settings().tag_nearer_margin_mm / 1e3


def test_a_neighbour_inside_the_nominal_tolerance_is_refused_because_its_neighbour_is_nearer(true_arm):
    c = counts_at(true_arm, "E8", 40, "up")
    named = plate_hole(STATION.plate, "F8", 40)  # one pitch (20 mm) along +x
    plain = capture.check_position(STATION, nominal_vector(STATION), c, named, NOMINAL_TOL_M)
    assert plain.ok and plain.distance_m < NOMINAL_TOL_M  # the tolerance alone lets it through
    chk = capture.check_position(STATION, nominal_vector(STATION), c, named, NOMINAL_TOL_M, margin_m=MARGIN_M)
    assert not chk.ok and chk.other_is_nearer
    assert (chk.likely.hole.label, chk.likely.hole.height_mm) == ("E8", 40.0)
    assert "farther than from E8 at 40 mm" in chk.message() and "most likely E8 at 40 mm" in chk.message()


def _plate_plan():
    labels = [h.label for h in all_holes(STATION.plate, 0.0)]
    return [(lab, z, e) for lab in labels for z in STATION.plate.heights_mm for e in ("up", "down")]


def _neighbours(label):
    cols, ci, row = STATION.plate.columns, STATION.plate.columns.index(label[0]), int(label[1:])
    for dc, dr in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        if 0 <= ci + dc < len(cols) and 1 <= row + dr <= STATION.plate.rows:
            yield f"{cols[ci + dc]}{row + dr}"


def test_over_the_whole_plate_the_margin_refuses_no_right_tag_and_most_neighbours(true_arm):
    plan = _plate_plan()
    counts, _ = simulate_poses(true_arm, STATION, plan, np.random.default_rng(0))
    nominal = nominal_vector(STATION)
    right = wrong_plain = wrong_margin = n_wrong = 0
    for (label, z, _e), c in zip(plan, counts):
        right += capture.check_position(
            STATION, nominal, c, plate_hole(STATION.plate, label, z), NOMINAL_TOL_M, margin_m=MARGIN_M).ok
        for nb in _neighbours(label):
            named = plate_hole(STATION.plate, nb, z)
            chk = capture.check_position(STATION, nominal, c, named, NOMINAL_TOL_M, margin_m=MARGIN_M)
            n_wrong += 1
            wrong_plain += chk.distance_m <= NOMINAL_TOL_M
            wrong_margin += chk.ok
    assert right == len(plan)  # every right tag of the uncalibrated arm is still accepted
    assert wrong_plain > 0  # the tolerance alone misses some neighbours on this arm ...
    assert wrong_margin < wrong_plain / 2, (wrong_plain, wrong_margin, n_wrong)  # ... the margin most of them


def test_suggestions_fill_every_height_and_elbow_and_spread():
    sugg = capture.suggest_next(STATION, [], n=6)
    cells = {(s.height_mm, s.elbow) for s in sugg}
    assert cells == {(h, e) for h in (0.0, 40.0, 80.0) for e in ("up", "down")}
    holes = [plate_hole(STATION.plate, s.hole, 0) for s in sugg]
    xy = np.array([(h.x_m, h.y_m) for h in holes])
    pair = np.linalg.norm(xy[:, None] - xy[None], axis=2)[np.triu_indices(6, 1)]
    assert pair.min() >= 0.05  # spread over the plate, not clustered
    taken = [("A1", 0.0, "up"), ("A1", 0.0, "down"), ("J15", 40.0, "up")]
    nxt = capture.suggest_next(STATION, taken, n=3)
    assert {(s.height_mm, s.elbow) for s in nxt} == {(40.0, "down"), (80.0, "up"), (80.0, "down")}
    assert all(s.hole not in ("A1", "J15") for s in nxt)


def test_one_rule_for_enough_poses_the_one_the_nightly_job_promotes_by():
    from calibrate.metrics import cv_folds
    from calibrate.readiness import MIN_POSES_TO_CALIBRATE, calibration_readiness

    assert not capture.calibration_possible(7) and capture.calibration_possible(8)
    r = calibration_readiness(5)
    assert not r.ok and "at least 8 are needed, 3 more" in r.reason and "held-out" in r.reason
    # the rule is where a held-out error (the promotion's evidence) first exists
    rng = np.random.default_rng(0)
    assert cv_folds(MIN_POSES_TO_CALIBRATE - 1, rng) is None and cv_folds(MIN_POSES_TO_CALIBRATE, rng) is not None


@pytest.mark.parametrize("seed", [0, 2])
def test_following_the_suggestions_gives_a_well_determined_fit(seed):
    from calibrate.fit import FitOptions, predict_tip_m, run_calibration
    from calibrate.simulate import capture_plan

    arm = perturbed_arm(STATION, np.random.default_rng(seed))
    held_plan = capture_plan(STATION, 60, np.random.default_rng(99))
    held_counts, held_targets = simulate_poses(arm, STATION, held_plan, np.random.default_rng(1))

    def held_out_rms_m(plan):
        counts, targets = simulate_poses(arm, STATION, plan, np.random.default_rng(0))
        report = run_calibration(counts, targets, STATION, FitOptions(holdout=False))
        err = np.linalg.norm(predict_tip_m(report.estimated, held_counts, STATION) - held_targets, axis=1)
        return float(np.sqrt(np.mean(err**2))), report

    suggested = [(s.hole, s.height_mm, s.elbow) for s in capture.suggest_next(STATION, [], n=12)]
    one_height_one_elbow = [(h, 0.0, "up") for h in
                            ("A1", "J15", "J1", "A15", "E8", "C12", "H4", "B6", "F3", "D14", "I10", "G7")]
    rms_suggested, rep_suggested = held_out_rms_m(suggested)
    rms_flat, rep_flat = held_out_rms_m(one_height_one_elbow)
    assert rms_suggested < 2e-3  # about the 10-bit quantisation floor at this reach
    # the priors keep the flat session from running off, but it stays worse and
    # does not cover the working volume; the suggested one does
    assert rms_suggested * 1.3 < rms_flat
    assert rep_suggested.covers_volume and not rep_flat.covers_volume
    assert rep_flat.volume_uncertainty_mm["max"] > 2 * rep_suggested.volume_uncertainty_mm["max"]
    assert "height 0 mm only" in rep_flat.coverage_advice and "elbow down" in rep_flat.coverage_advice


def test_after_a_reconnect_the_window_waits_for_its_full_duration_of_fresh_readings():
    clock = FakeClock()
    before = stream([(500, 300, 700)] * 100)  # 1 s at rest before the link broke
    broke_s = clock.advance(1.0)  # the stall is seen, the port closed
    restored_s = clock.advance(2.5)  # reopened, streaming again from here
    fresh: list[R] = []
    first_stable = None
    for i in range(60):  # 0.6 s of fresh readings, the tip still in its hole
        fresh.append(R((500, 300, 700), restored_s + 0.001 + i * 0.01, t_us=(1000 + i) * 10_000))
        now = clock.advance(0.01) if i else clock.advance(0.001)
        stable, reason = judged(before + fresh, now, 0.3, fresh_after_s=restored_s,
                                                min_readings=15)
        if stable is None:
            assert "since the link was restored" in reason.message or "readings" in reason.message, reason
        elif first_stable is None:
            first_stable = (now, stable)
    assert first_stable is not None
    at, stable = first_stable
    assert at - restored_s >= 0.3  # the whole window is fresh
    assert stable.window_n >= 30
    # the readings of before the break never count, even with no break time given: the gap shows it
    seven = [R((500, 300, 700), broke_s + 2.5 + i * 0.01) for i in range(7)]
    now = seven[-1].host_monotonic_s + 0.01
    stable, reason = judged(before + seven, now, 0.3)
    assert stable is None and "interrupted" in reason.message
    stable, reason = judged(before + seven, now, 0.3, fresh_after_s=restored_s - 0.001)
    assert stable is None and reason.message.startswith("only 0.06 s of readings since the link was restored")
    # judged late, the span said is still that of the readings, never more than the window
    stable, reason = judged(before + seven, now + 0.2, 0.3, fresh_after_s=restored_s - 0.001)
    assert stable is None and reason.message.startswith("only 0.06 s of readings"), reason
    stable, reason = judged(before, now, 0.3, fresh_after_s=restored_s)
    assert stable is None and reason.message.startswith("no reading from the board since the link was restored")


def test_a_slowly_moving_arm_is_refused_right_after_a_reconnect():
    clock = FakeClock(10.0)
    before = stream([(500, 300, 700)] * 100, start_s=8.0)
    restored_s = clock.now_s
    fresh = [R((500, 300, 700 + i // 10), restored_s + 0.001 + i * 0.01) for i in range(40)]  # 1 count / 100 ms
    for k in range(7, len(fresh)):
        now = fresh[k - 1].host_monotonic_s + 0.005
        stable, reason = judged(before + fresh[:k], now, 0.3)  # the gap alone refuses it
        assert stable is None, f"a moving arm settled {now - restored_s:.2f} s after the reconnect"
        stable, reason = judged(before + fresh[:k], now, 0.3, fresh_after_s=restored_s,
                                                min_readings=15)
        assert stable is None, f"a moving arm settled {now - restored_s:.2f} s after the reconnect"
    assert reason.message.startswith("joint 3 moved 3 counts")


def test_the_window_holds_the_readings_its_rate_promises():
    rs = stream([(500, 300, 700)] * 20, period_s=0.05)  # 20 Hz where 100 Hz is expected
    now = rs[-1].host_monotonic_s + 0.01
    assert judged(rs, now, 0.3)[1] is None
    stable, reason = judged(rs, now, 0.3, min_readings=15)
    assert stable is None and reason.message == "only 6 readings in the 0.3 s settle window (need 15)"


@pytest.mark.parametrize("text", ["C٧ 40", "C７ 40", "C7 ٤٠", "C7 ４０", "C7 4_0"])
def test_a_tag_takes_ascii_digits_only(text):
    with pytest.raises(InputError, match=r"not a plate label|not a number of millimetres"):
        hole, height, elbow = capture.parse_tag(text)
        capture.check_tag(STATION.plate, hole, height, elbow, [])


def test_the_verification_plan_adds_where_the_calibration_is_weak():
    base = capture.verification_plan(STATION)
    plan = capture.verification_plan(STATION, [("C3", 0.0), ("A1", 0.0)])  # A1 @ 0 is already a corner
    added = [s for s in plan if (s.hole, s.height_mm) == ("C3", 0.0)]
    assert len(plan) == len(base) + 2 and [s.elbow for s in added] == ["up", "down"]
    assert all("predicts its lengths worst" in s.why for s in added)


# ------------------------------------------------------------ the decision


C7 = plate_hole(STATION.plate, "C7", 40)
C8 = plate_hole(STATION.plate, "C8", 40)


def _at(hole, distance_m: float, nearest=None, tolerance_m: float = 6e-3) -> capture.PositionCheck:
    """A position check of a tip ``distance_m`` from ``hole`` (the hole nearest the tip: ``nearest``)."""
    likely = capture.HoleMatch(nearest or hole, 0.0 if nearest else distance_m)
    return capture.PositionCheck(tip_m=hole.position_m, named=hole, distance_m=distance_m, tolerance_m=tolerance_m,
                                 nearest=(likely,), model="nominal")


def _facts(**kw) -> capture.CaptureFacts:
    base = {"target": C7, "elbow_tagged": None, "elbow_seen": "up", "force": False, "taken": (),
            "position": _at(C7, 1e-3)}
    return capture.CaptureFacts(**{**base, **kw})


def test_a_capture_whose_checks_pass_is_accepted_with_the_elbow_it_shows():
    decision = capture.decide_capture(_facts(elbow_seen="down"))
    assert decision.code is capture.CaptureCode.ACCEPTED and decision.stored
    assert decision.elbow == "down" and decision.forced == ()
    with pytest.raises(ValueError):
        decision.refused()


@pytest.mark.parametrize("facts, code, detail", [
    (_facts(elbow_tagged="down"), capture.CaptureCode.ELBOW, {"reason": "elbow", "elbow_seen": "up"}),
    (_facts(taken=[("C7", 40.0, "up", 12)]), capture.CaptureCode.DUPLICATE,
     {"reason": "duplicate", "pose_id": 12, "hole": "C7", "height_mm": 40.0, "elbow": "up"}),
    (_facts(position=_at(C7, 9e-3, nearest=C8)), capture.CaptureCode.POSITION,
     {"reason": "position", "likely": {"hole": "C8", "height_mm": 40.0, "distance_mm": 0.0}, "distance_mm": 9.0}),
], ids=lambda v: v.value if isinstance(v, capture.CaptureCode) else None)
def test_the_first_check_that_fails_refuses_it_with_its_code(facts, code, detail):
    decision = capture.decide_capture(facts)
    assert decision.code is code and not decision.stored and decision.detail == detail
    refused = decision.refused()
    assert isinstance(refused, CaptureRefused) and refused.refusal == code.value and str(refused)
    assert (refused.remedy is Remedy.FORCE) is (code is not capture.CaptureCode.DUPLICATE)


def test_a_forced_capture_is_stored_with_every_check_that_failed():
    facts = _facts(elbow_tagged="down", taken=[("C7", 40.0, "down", 3)], position=_at(C7, 9e-3, nearest=C8),
                   force=True)
    decision = capture.decide_capture(facts)
    assert decision.code is capture.CaptureCode.FORCED and decision.stored and decision.elbow == "down"
    assert len(decision.forced) == 3 and "not elbow down" in decision.forced[0]
    assert "on purpose" in decision.forced[1] and "most likely C8" in decision.forced[2]


def test_a_tag_that_names_no_hole_is_a_refused_capture():
    with pytest.raises(CaptureRefused, match="not on the plate"):
        capture.check_tag(STATION.plate, "Z99", 40, None, [])
