"""The capture plan: what it chooses, what it predicts, and the armcal plan command."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest

from calibrate.errors import InputError
from calibrate.params import nominal_vector
from calibrate.plan import STOP_GAIN_PCT, candidate_poses, plan_poses
from calibrate.simulate import capture_plan, perturbed_arm, simulate_poses
from calibrate.station import StationConfig
from daq.cli import main
from daq.store.storage import PoseRecord, open_store

STATION = StationConfig()
NOMINAL = nominal_vector(STATION)
CAND = candidate_poses(STATION, NOMINAL)


def test_from_an_empty_station_the_plan_lowers_the_worst_uncertainty_pose_by_pose():
    plan = plan_poses(STATION, NOMINAL, np.zeros((0, 3)), (), n=6, candidates=CAND)
    assert len(plan.poses) == 6 and np.isfinite(plan.current_max_u_mm) and plan.n_taken == 0
    u = [plan.current_max_u_mm] + [p.predicted_max_u_mm for p in plan.poses]
    assert all(b < a for a, b in itertools.pairwise(u))  # every pose helps
    tags = [(p.hole, p.height_mm, p.elbow) for p in plan.poses]
    assert len(set(tags)) == len(tags)
    assert {e for _, _, e in tags} == {"up", "down"} and len({h for _, h, _ in tags}) >= 2
    d = plan.to_dict()
    assert set(d) >= {"plan", "current_max_u_mm"}
    assert set(d["plan"][0]) >= {"hole", "height_mm", "elbow", "predicted_max_u_mm"}


def test_the_plan_never_repeats_a_pose_of_the_station_and_says_when_poses_stop_paying():
    true = perturbed_arm(STATION, np.random.default_rng(3))
    taken = capture_plan(STATION, 60, np.random.default_rng(4))
    counts, _ = simulate_poses(true, STATION, taken, np.random.default_rng(5))
    plan = plan_poses(STATION, NOMINAL, counts, taken, n=4, candidates=CAND, exchange_passes=0)
    assert not {(p.hole, p.height_mm, p.elbow) for p in plan.poses} & set(taken)
    # with 60 well-spread poses the worst case is near its floor: more poses stop paying
    assert plan.current_max_u_mm < 0.5
    assert plan.stops_paying_at == 0 and not plan.poses[0].pays and plan.poses[0].gain_pct < STOP_GAIN_PCT
    assert plan.good_enough_now and "good enough to promote" in plan.advice()
    # few poses: promotion needs more, whatever the gain
    few = plan_poses(STATION, NOMINAL, counts[:3], taken[:3], n=4, candidates=CAND, exchange_passes=0)
    assert not few.good_enough_now and few.current_max_u_mm > plan.current_max_u_mm


def test_a_plan_needs_a_pose_and_a_known_criterion():
    with pytest.raises(InputError, match="at least 1 pose"):
        plan_poses(STATION, NOMINAL, np.zeros((0, 3)), (), n=0, candidates=CAND)
    with pytest.raises(InputError, match="unknown plan criterion"):
        plan_poses(STATION, NOMINAL, np.zeros((0, 3)), (), n=1, candidates=CAND, criterion="best")


def test_armcal_plan_json_on_an_empty_and_on_a_filled_station(tmp_path, capsys):
    empty = tmp_path / "new.sqlite"
    assert main(["plan", "--db", str(empty), "--n", "3", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert len(d["plan"]) == 3 and d["n_taken"] == 0 and d["model"] == "nominal"
    assert not empty.exists()  # planning writes nothing
    true = perturbed_arm(STATION, np.random.default_rng(11))
    taken = capture_plan(STATION, 10, np.random.default_rng(1))
    counts, targets = simulate_poses(true, STATION, taken, np.random.default_rng(2))
    db = tmp_path / "armcal.sqlite"
    with open_store(db) as store:
        store.import_poses([PoseRecord(hole=h, height_mm=z, elbow=e, x_m=t[0], y_m=t[1], z_m=t[2],
                                       count1=int(c[0]), count2=int(c[1]), count3=int(c[2]))
                            for (h, z, e), c, t in zip(taken, counts, targets)])
    assert main(["plan", "--db", str(db), "--n", "4", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["n_taken"] == 10 and d["current_max_u_mm"] < 126
    assert not {(s["hole"], s["height_mm"], s["elbow"]) for s in d["plan"]} & set(taken)
    assert main(["plan", "--db", str(db), "--n", "2"]) == 0
    out = capsys.readouterr().out
    assert "10 pose(s) at this station, nominal model" in out and " 1. " in out
    assert main(["plan", "--db", str(db), "--n", "0"]) == 2
    assert "--n 0" in capsys.readouterr().err
