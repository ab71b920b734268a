"""Reads that cost the same at any size: the paging contract, the slots, the plan from aggregates."""

from __future__ import annotations

import numpy as np
import pytest
from support import simulated_records

from calibrate.errors import InputError
from calibrate.plan import PlanChoice, candidate_poses, plan_from_taken, plan_poses
from calibrate.station import StationConfig
from daq.service.planning import model_of, taken_state
from daq.store import queries
from daq.store.migrations import LOCATION_KEY
from daq.store.queries import PoseFilter
from daq.store.record import CalibrationRecord, FitRecord
from daq.store.storage import open_store
from daq.store.tables import FittedValues, ImportSource

STATION = StationConfig()


@pytest.fixture(scope="module")
def store(tmp_path_factory, true_arm):
    """Two import sessions of simulated poses, verification poses, an untagged pose, two exclusions."""
    path = tmp_path_factory.mktemp("queries") / "armcal.sqlite"
    with open_store(path) as s:
        recs = simulated_records(true_arm, 30, seed=11)
        s.poses.import_records(recs[:18], ImportSource(operator="ana"))
        s.poses.import_records([r.model_copy(update={"purpose": "verification"}) for r in recs[18:24]],
            ImportSource(operator="ben"))
        untagged = recs[24].model_copy(update={"hole": None, "height_mm": None, "elbow": None})
        s.poses.import_records([*recs[25:], untagged, recs[0]], ImportSource(operator="ana"))  # recs[0] again: a repeated reading
        ids = [p.id for p in s.poses.iter(purpose=None)]
        s.poses.exclude(ids[3], "tip slipped", actor="ana")
        s.poses.exclude(ids[20], "wrong block", actor="ana")
        yield s


def _walk(store, which, limit, newest_first, between=None):
    """Every page of ``which`` in turn; ``between(i)`` runs after page ``i`` (a capture meanwhile)."""
    seen, cursor, i = [], None, 0
    while True:
        page = store.poses.page(which, cursor, limit, newest_first)
        seen += [p.id for p in page.rows]
        assert len(page.rows) <= limit
        if between is not None:
            between(i)
        if page.next_cursor is None:
            return seen
        cursor, i = page.next_cursor, i + 1


def test_pages_give_every_pose_once_in_id_order_whatever_the_filter(store):
    for which in (PoseFilter(), PoseFilter(purpose="verification"), PoseFilter(excluded="only"),
                  PoseFilter(excluded="no", purpose="calibration"), PoseFilter(session_id=1)):
        everything = [p.id for p in store.poses.iter(include_excluded=which.excluded != "no",
                                                     session_id=which.session_id, purpose=which.purpose,
                                                     only_excluded=which.excluded == "only")]
        for limit in (1, 4, 1000):
            assert _walk(store, which, limit, newest_first=False) == everything
            assert _walk(store, which, limit, newest_first=True) == everything[::-1]
        assert store.poses.total(which) == len(everything)


def test_poses_stored_between_pages_never_shift_a_page(tmp_path, true_arm):
    with open_store(tmp_path / "armcal.sqlite") as s:
        recs = simulated_records(true_arm, 12, seed=5)
        s.poses.import_records(recs)
        before = [p.id for p in s.poses.iter(purpose=None)]
        capture = lambda i: s.poses.add(recs[i])  # noqa: E731 - one pose stored after each page
        # newest first: what is stored meanwhile lands before the first page, never in the walk
        assert _walk(s, PoseFilter(), 5, newest_first=True, between=capture) == before[::-1]
        now = [p.id for p in s.poses.iter(purpose=None)]
        # oldest first: it lands after the last page read so far, each pose once
        walked = _walk(s, PoseFilter(), 5, newest_first=False, between=capture)
        assert walked == sorted(set(walked)) and walked[:len(now)] == now


@pytest.mark.parametrize(("cursor", "limit"), [(None, 0), (None, queries.MAX_PAGE + 1), (-1, 10), (2**63, 10)])
def test_a_page_out_of_bounds_is_refused_naming_it(store, cursor, limit):
    with pytest.raises(InputError, match=r"cursor|limit"):
        store.poses.page(PoseFilter(), cursor, limit)
    with pytest.raises(InputError, match=r"cursor|limit"):
        store.sessions.page(cursor, limit)


def test_a_filter_out_of_range_is_refused():
    for bad in ({"session_id": 2**63}, {"purpose": "fit"}, {"excluded": "maybe"}):
        with pytest.raises(InputError):
            PoseFilter(**bad)  # type: ignore[arg-type]


def test_sessions_page_by_the_same_rules(store):
    ids = [s.id for s in store.sessions.rows()]
    page = store.sessions.page(None, 2, newest_first=True)
    assert [s.id for s in page.rows] == ids[::-1][:2] and page.next_cursor == ids[-2]
    assert [s.id for s in store.sessions.page(page.next_cursor, 2, newest_first=True).rows] == ids[::-1][2:4]


def test_slots_say_what_each_location_holds_as_the_poses_do(store):
    want: dict[tuple, list[int]] = {}
    for p in store.poses.iter(include_excluded=True, purpose=None):
        if p.hole and p.elbow and p.height_mm is not None:
            n = want.setdefault((p.hole, p.height_mm, p.elbow), [0, 0, 0])
            n[2 if p.excluded else 0 if p.purpose == "calibration" else 1] += 1
    got = {(s.hole, s.height_mm, s.elbow): [s.calibration, s.verification, s.excluded] for s in store.poses.slot_states()}
    assert got == want


def _old_plan(store, n, candidates):
    """The plan as it was made before: every pose of the station read as an object."""
    poses = [p for p in store.poses.rows() if p.hole and p.elbow]
    params, _ = model_of(store, STATION)
    return plan_poses(STATION, params, np.array([p.counts for p in poses], float).reshape(-1, 3),
                      [(p.hole, float(p.height_mm), p.elbow) for p in poses],
                      PlanChoice(n=n, candidates=candidates, exchange_passes=0))


def _same_plan(new, old):
    assert [q.tag() for q in new.poses] == [q.tag() for q in old.poses]
    assert (new.n_taken, new.stops_paying_at, new.good_enough_at) == (old.n_taken, old.stops_paying_at,
                                                                      old.good_enough_at)
    assert new.current_max_u_mm == pytest.approx(old.current_max_u_mm, rel=1e-9)
    assert [q.predicted_max_u_mm for q in new.poses] == pytest.approx([q.predicted_max_u_mm for q in old.poses],
                                                                      rel=1e-9)


def test_the_plan_from_aggregates_is_the_plan_from_every_pose(store):
    params, model = model_of(store, STATION)
    candidates = candidate_poses(STATION, params)  # once for both: the plate as the arm reaches it
    state = taken_state(store, STATION, params)
    new = plan_from_taken(STATION, params, state.taken, PlanChoice(3, candidates, exchange_passes=0))
    assert model == "nominal" and new.n_taken == 23  # 24 tagged calibration poses (one a repeat), one excluded
    _same_plan(new, _old_plan(store, 3, candidates))


def _same_information(a, b):
    """Equal to rounding: sums in another order differ by ~1e-16 of the largest entry."""
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * np.abs(b).max())


def test_a_plan_kept_up_to_date_equals_one_summed_again(tmp_path, true_arm):
    with open_store(tmp_path / "armcal.sqlite") as s:
        recs = simulated_records(true_arm, 20, seed=8)
        s.poses.import_records(recs[:10])
        params, _ = model_of(s, STATION)
        state = taken_state(s, STATION, params)
        ids = [p.id for p in s.poses.iter()]
        s.poses.add_many(recs[10:16])
        s.poses.exclude(ids[2], "slipped", actor="ana")
        s.poses.exclude(ids[5], "slipped", actor="ana")
        s.poses.include(ids[5], actor="ana")
        kept = taken_state(s, STATION, params, state)
        again = taken_state(s, STATION, params)
        assert kept.marks == again.marks and kept.marks.planned_poses == 15
        assert dict(kept.slots) == dict(again.slots) and kept.taken.n == again.taken.n == 15
        assert kept.taken.tags == again.taken.tags
        _same_information(kept.taken.information, again.taken.information)
        # a change the audit trail does not show (an edit by hand) is seen by the count and summed again
        s.db.conn.execute("UPDATE poses SET excluded = 1 WHERE id = ?", (ids[7],))
        edited = taken_state(s, STATION, params, kept)
        assert edited.marks.planned_poses == edited.taken.n == 14
        _same_information(edited.taken.information, taken_state(s, STATION, params).taken.information)


def test_calibration_heads_are_the_calibrations_less_their_pose_ids(tmp_path):
    with open_store(tmp_path / "armcal.sqlite") as s:
        for i in range(3):
            record = CalibrationRecord(fit=FitRecord(holdout_sum_rms_m=0.001 * (i + 1), method="lm"))
            s.calibrations.add(record, FittedValues([0.01 * i] * 15, list(range(1, 5001)), method="lm",
                param_set="full"), activate=i == 1, reason=f"night {i}")
        full = s.calibrations.rows()
        heads = s.calibrations.heads(None, 2, newest_first=True)
        assert [h.id for h in heads.rows] == [full[2].id, full[1].id] and heads.next_cursor == full[1].id
        for head, cal in zip(queries.iter_heads(s), full, strict=True):
            assert (head.id, head.values, head.n_poses, head.active, head.reason, head.record) == (
                cal.id, cal.values, cal.n_poses, cal.active, cal.reason, cal.record)
        active = s.calibrations.active_head()
        assert active is not None and active.id == full[1].id and active.n_poses == 5000
        s.verifications.add({"n_points": 4, "passed": True, "length": {"e_max_mm": 1.0}}, calibration_id=full[1].id)
        s.verifications.add({"n_points": 4, "passed": False, "length": {"e_max_mm": 2.0}}, calibration_id=full[1].id)
        s.verifications.add({"n_points": 4, "passed": False}, calibration_id=None)
        last = s.verifications.last_of([full[0].id, full[1].id], nominal=True)
        assert set(last) == {full[1].id, None} and last[full[1].id].e_max_mm == 2.0
        assert last == {k: v for k, v in s.verifications.last_of_each().items() if k in last}
        t = queries.trend(s, 2)
        assert [c.id for c in t.calibrations] == [full[1].id, full[2].id] and not t.complete
        assert queries.trend(s, 10).complete


def test_untagged_poses_are_not_planned(store):
    params, _ = model_of(store, STATION)
    state = taken_state(store, STATION, params)
    assert state.marks.planned_poses == state.taken.n == store.poses.count() - 1  # the untagged pose


def _grouped(store):
    """``slot_counts`` and ``reading_counts`` as they should be: the poses grouped."""
    conn = store.db.conn
    tagged = "hole IS NOT NULL AND hole != '' AND height_mm IS NOT NULL AND elbow IS NOT NULL"
    slots = conn.execute(f"SELECT hole, height_mm, elbow, purpose, excluded, count(*) FROM poses WHERE {tagged}"
                         " GROUP BY 1, 2, 3, 4, 5 ORDER BY 1, 2, 3, 4, 5").fetchall()
    readings = conn.execute("SELECT count1, count2, count3, hole, height_mm, elbow, count(*) FROM poses WHERE"
                            f" excluded = 0 AND purpose = 'calibration' AND {tagged} GROUP BY 1, 2, 3, 4, 5, 6"
                            " ORDER BY 1, 2, 3, 4, 5, 6").fetchall()
    counts = conn.execute("SELECT purpose, excluded, count(*) FROM poses GROUP BY 1, 2 ORDER BY 1, 2").fetchall()
    key = LOCATION_KEY.format(p="poses")
    locations = conn.execute(f"SELECT purpose, count(DISTINCT {key}) FROM poses WHERE excluded = 0 GROUP BY 1"
                             " ORDER BY 1").fetchall()
    return slots, readings, counts, locations


OLD_COUNT = "UPDATE pose_counts SET n = n WHERE 0"  # the two insert triggers of before, as m010 finds them


def _kept(store):
    conn = store.db.conn
    return (conn.execute("SELECT * FROM slot_counts WHERE n > 0 ORDER BY 1, 2, 3, 4, 5").fetchall(),
            conn.execute("SELECT * FROM reading_counts WHERE n > 0 ORDER BY 1, 2, 3, 4, 5, 6").fetchall(),
            conn.execute("SELECT * FROM pose_counts WHERE n > 0 ORDER BY 1, 2").fetchall(),
            conn.execute("SELECT * FROM location_counts WHERE n > 0 ORDER BY 1").fetchall())


def test_the_trigger_kept_counts_follow_every_change_and_an_upgrade_fills_them(tmp_path, true_arm):
    path = tmp_path / "armcal.sqlite"
    recs = simulated_records(true_arm, 16, seed=9)
    with open_store(path) as s:
        s.poses.import_records([*recs[:8], recs[0], recs[1].model_copy(update={"purpose": "verification"})])
        ids = [p.id for p in s.poses.iter(purpose=None)]
        s.poses.exclude(ids[2], "slipped", actor="ana")
        s.poses.exclude(ids[3], "slipped", actor="ana")
        s.poses.include(ids[3], actor="ana")
        with s.transaction() as conn:  # by hand: a tag, a count and a purpose changed
            conn.execute("UPDATE poses SET hole = 'A1', count1 = count1 + 1 WHERE id = ?", (ids[4],))
            conn.execute("UPDATE poses SET purpose = 'verification' WHERE id = ?", (ids[5],))
            conn.execute("UPDATE poses SET hole = NULL WHERE id = ?", (ids[6],))
        assert _kept(s) == _grouped(s)
        s.poses.add_many(recs[8:12])
        s.poses.import_records(recs[12:])  # counted a chunk at a time, not by the triggers
        assert _kept(s) == _grouped(s)
        with s.transaction() as conn:  # a database from before the tables: the upgrade fills them
            for name in ("poses_counted_insert", "slot_counts_update", "reading_counts_update"):
                conn.execute(f"DROP TRIGGER {name}")
            for name in ("slot_counts", "reading_counts", "bulk_rows"):
                conn.execute(f"DROP TABLE {name}")
            conn.execute(f"CREATE TRIGGER pose_counts_insert AFTER INSERT ON poses BEGIN {OLD_COUNT}; END")
            conn.execute(f"CREATE TRIGGER pose_locations_insert AFTER INSERT ON poses BEGIN {OLD_COUNT}; END")
            conn.execute("UPDATE pose_counts SET n = 0")  # and counts it all again
            conn.execute("DELETE FROM _sqlite_migrations WHERE name = 'm010_slot_and_reading_counts'")
    with open_store(path) as s:
        assert _kept(s) == _grouped(s) and len(_kept(s)[1]) > 8


def test_a_bulk_insert_that_fails_midway_leaves_the_counts_right_and_the_triggers_on(tmp_path, true_arm):
    recs = simulated_records(true_arm, 6, seed=4)
    with open_store(tmp_path / "armcal.sqlite") as s:
        with s.transaction():
            try:
                with s.poses.counting_in_bulk():
                    s.poses.add_many(recs[:3])
                    raise RuntimeError("a bad row")
            except RuntimeError:
                pass  # the caller goes on: what it stored is kept
        s.poses.add(recs[3])  # counted by the triggers again
        assert _kept(s) == _grouped(s) and s.poses.count() == 4
        assert s.db.conn.execute("SELECT count(*) FROM bulk_rows").fetchone()[0] == 0
