"""Pose records across sessions: armcal poses, exclude and include, end to end through the database."""

import json

import pytest
from support import simulated_records

from daq.cli import main
from daq.store.storage import open_store
from daq.store.tables import ImportSource


def _run(argv, capsys):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture
def two_sessions(tmp_path, true_arm):
    """Two import sessions; the second holds a repeat of a pose of the first (the same reading)."""
    path = tmp_path / "armcal.sqlite"
    first = simulated_records(true_arm, 10, seed=1)
    with open_store(path) as store:
        s1, ids1 = store.poses.import_records(first, ImportSource(operator="ana"))
        s2, ids2 = store.poses.import_records([*simulated_records(true_arm, 4, seed=2), first[3]],
            ImportSource(operator="ben"))
    return path, (s1, ids1), (s2, ids2)


def test_poses_lists_every_session_and_marks_repeats(two_sessions, capsys):
    db, (s1, ids1), (s2, ids2) = two_sessions
    code, out, _ = _run(["poses", "--db", db, "--json"], capsys)
    assert code == 0
    rows = json.loads(out)
    assert [r["id"] for r in rows] == ids1 + ids2
    assert {r["session_id"] for r in rows} == {s1, s2}
    repeat = rows[-1]
    assert repeat["repeat_of"] == ids1[3] and sum(r["repeat_of"] is not None for r in rows) == 1
    assert set(rows[0]) >= {"hole", "height_mm", "elbow", "counts", "purpose", "excluded", "excluded_reason"}
    code, out, _ = _run(["poses", "--db", db], capsys)
    assert code == 0 and f"repeats pose {ids1[3]} (identical reading)" in out
    assert "15 poses, 0 excluded; 14 distinct readings: 1 repeat an identical reading" in out
    code, out, _ = _run(["poses", "--db", db, "--session", s2, "--json"], capsys)
    assert [r["id"] for r in json.loads(out)] == ids2
    code, _, err = _run(["poses", "--db", db, "--session", 99], capsys)
    assert code == 2 and "no session with id 99" in err and "Traceback" not in err


def test_exclude_and_include_across_sessions_with_audit_rows(two_sessions, capsys):
    db, (s1, ids1), (_, ids2) = two_sessions
    code, out, _ = _run(["exclude", ids1[0], ids2[-1], "--db", db, "--reason", "probe slipped", "--by", "cy"],
                        capsys)
    assert code == 0, out
    assert f"excluded pose {ids1[0]} (" in out and f"session {s1}" in out and f"excluded pose {ids2[-1]}" in out
    assert "13 calibration poses" in out and "done by cy" in out
    with open_store(db) as store:
        assert store.poses.get(ids1[0]).excluded and store.poses.get(ids1[0]).excluded_reason == "probe slipped"
        rows = store.audit.rows(action="exclude")
        assert [(r.pose_id, r.actor, r.reason) for r in rows] == [(ids1[0], "cy", "probe slipped"),
                                                                   (ids2[-1], "cy", "probe slipped")]
    code, out, _ = _run(["poses", "--db", db, "--excluded", "--json"], capsys)
    listed = json.loads(out)
    assert [r["id"] for r in listed] == [ids1[0], ids2[-1]] and listed[0]["excluded_by"] == "cy"
    code, out, _ = _run(["poses", "--db", db], capsys)
    assert "repeats pose" not in out  # the repeat is excluded: what is fitted repeats nothing
    # all or nothing: one unknown id changes none of them
    code, _, err = _run(["include", ids1[0], 999, "--db", db, "--by", "dee"], capsys)
    assert code == 2 and "no pose with id 999" in err
    with open_store(db) as store:
        assert store.poses.get(ids1[0]).excluded and store.audit.rows(action="include") == []
    code, out, _ = _run(["include", ids1[0], "--db", db, "--by", "dee", "--reason", "it was the other pose"],
                        capsys)
    assert code == 0 and f"included pose {ids1[0]}" in out and "it was excluded: probe slipped" in out
    code, out, _ = _run(["include", ids1[0], "--db", db, "--by", "dee"], capsys)
    assert code == 0 and "is not excluded: unchanged" in out
    with open_store(db) as store:
        assert not store.poses.get(ids1[0]).excluded
        (row,) = store.audit.rows(action="include")
        assert (row.pose_id, row.actor, row.reason) == (ids1[0], "dee", "it was the other pose")
        assert len(store.audit.rows(action="exclude")) == 2  # nothing rewritten


def test_exclude_needs_a_reason_and_known_ids(two_sessions, capsys):
    db, _, _ = two_sessions
    with pytest.raises(SystemExit) as stop:
        main(["exclude", "1", "--db", str(db)])
    assert stop.value.code == 2 and "--reason" in capsys.readouterr().err
    code, _, err = _run(["exclude", "1", "--db", db, "--reason", "  "], capsys)
    assert code == 2 and "--reason needs a few words" in err
    with pytest.raises(SystemExit) as stop:
        main(["exclude", "x1", "--db", str(db), "--reason", "r"])
    assert stop.value.code == 2
    with open_store(db) as store:
        assert store.audit.rows(action="exclude") == []


def _old_rows(store):
    """``repeat_of`` and ``excluded_by`` as the command found them before: a dict of every reading."""
    from daq.store.names import PURPOSES

    by = {a.pose_id: a.actor for a in store.audit.rows(action="exclude")}
    first_of, out = {}, []
    for p in store.poses.iter(include_excluded=True, purpose=None):
        key = (*p.counts, *(round(v * 1e9) for v in p.position_m), PURPOSES.index(p.purpose))
        first = None if p.excluded else first_of.setdefault(key, p.id)
        out.append((p.id, None if first in (None, p.id) else first, by.get(p.id) if p.excluded else None))
    return out


def test_poses_are_read_a_page_at_a_time_as_they_are_printed(two_sessions, monkeypatch):
    from daq.cli.pose_cmds import pose_rows
    from daq.store import queries

    db, (_, ids1), (_, ids2) = two_sessions
    with open_store(db) as store:
        store.poses.exclude(ids1[3], "slipped", actor="ana")  # the repeat's first: the repeat is then the first
        store.poses.exclude(ids2[0], "slipped", actor="ben")
        pages = []
        real = store.poses.page
        monkeypatch.setattr(store.poses, "page", lambda *a, **k: pages.append(1) or real(*a, **k))
        rows = pose_rows(store, queries.PoseFilter(), page_size=4)
        first = next(rows)
        assert first.pose.id == ids1[0] and len(pages) == 1  # one page read for the first row, not all of them
        got = [first.to_dict(), *(r.to_dict() for r in rows)]
        assert len(pages) == 4  # 15 poses, 4 a page
        assert [(r["id"], r["repeat_of"], r["excluded_by"]) for r in got] == _old_rows(store)


def test_poses_json_writes_each_row_before_the_next_is_read():
    import io

    from daq.cli.pose_cmds import write_json_array

    out = io.StringIO()

    def rows():
        yield {"id": 1}
        assert out.getvalue() == '[{"id": 1}'  # on its way out before the second is read
        yield {"id": 2}

    assert write_json_array(rows(), out) == 2 and json.loads(out.getvalue()) == [{"id": 1}, {"id": 2}]
    empty = io.StringIO()
    assert write_json_array(iter(()), empty) == 0 and json.loads(empty.getvalue()) == []
