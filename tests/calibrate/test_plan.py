"""The capture plan: what it chooses, what it predicts, and the armcal plan command."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest

from calibrate.errors import InputError
from calibrate.params import nominal_vector
from calibrate.plan import (
    STOP_GAIN_PCT,
    PlanChoice,
    candidate_poses,
    design_bound_mm,
    design_terms,
    plan_poses,
    volume_rms_mm,
)
from calibrate.simulate import capture_plan, perturbed_arm, simulate_poses
from calibrate.station import StationConfig
from daq.cli import main
from daq.store.storage import PoseRecord, open_store

STATION = StationConfig()
NOMINAL = nominal_vector(STATION)
CAND = candidate_poses(STATION, NOMINAL)


def test_from_an_empty_station_the_plan_lowers_the_worst_uncertainty_pose_by_pose():
    plan = plan_poses(STATION, NOMINAL, np.zeros((0, 3)), (), PlanChoice(n=6, candidates=CAND))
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
    plan = plan_poses(STATION, NOMINAL, counts, taken, PlanChoice(n=4, candidates=CAND, exchange_passes=0))
    assert not {(p.hole, p.height_mm, p.elbow) for p in plan.poses} & set(taken)
    # with 60 well-spread poses the worst case is near its floor: more poses stop paying
    assert plan.current_max_u_mm < 0.5
    assert plan.stops_paying_at == 0 and not plan.poses[0].pays and plan.poses[0].gain_pct < STOP_GAIN_PCT
    assert plan.good_enough_now and "good enough to promote" in plan.advice()
    # few poses: promotion needs more, whatever the gain
    few = plan_poses(STATION, NOMINAL, counts[:3], taken[:3], PlanChoice(n=4, candidates=CAND, exchange_passes=0))
    assert not few.good_enough_now and few.current_max_u_mm > plan.current_max_u_mm


def test_the_design_bound_is_the_analytic_optimum_of_a_hand_made_problem():
    """Two parameters, each seen by one candidate (unit information), weighed
    4 : 1 over the volume: the best split of n poses puts w_i in proportion to
    sqrt(q_i), and tr(Q M^-1) = (sum sqrt(q_i))^2 / n; a third candidate that
    sees both at once is worth less and gets nothing."""
    info = np.array([[[1.0, 0.0], [0.0, 0.0]], [[0.0, 0.0], [0.0, 1.0]], [[0.25, 0.25], [0.25, 0.25]]])
    q = np.diag([4.0, 1.0])
    for n in (3, 12):
        bound = design_bound_mm(info, q, 1e-9 * np.eye(2), n)
        assert bound == pytest.approx(3.0 / np.sqrt(n), rel=1e-6)
    # no design of whole poses does better; 2 + 1 reaches it when n = 3
    assert volume_rms_mm(1e-9 * np.eye(2) + 2 * info[0] + info[1], q) == pytest.approx(3.0 / np.sqrt(3), rel=1e-6)
    with pytest.raises(InputError, match="at least 1 pose"):
        design_bound_mm(info, q, np.eye(2), 0)


def test_the_plan_of_an_empty_station_is_near_the_least_any_n_poses_can_give():
    terms = design_terms(STATION, NOMINAL, CAND)
    plan = plan_poses(STATION, NOMINAL, np.zeros((0, 3)), (), PlanChoice(n=12, candidates=CAND))
    index = {t: i for i, t in enumerate(CAND.tags)}
    picked = [index[(p.hole, p.height_mm, p.elbow)] for p in plan.poses]
    planned = volume_rms_mm(terms.prior + terms.pose_info[picked].sum(axis=0), terms.volume_q)
    bound = design_bound_mm(terms.pose_info, terms.volume_q, terms.prior, 12)
    assert bound <= planned <= 1.05 * bound


def test_a_station_with_one_height_and_elbow_is_planned_at_the_others():
    """Eight poses at 0 mm with the elbow up: the plan's first poses go where
    those cannot see (other heights, the elbow down), not to more of the same."""
    taken = [(f"{c}{r}", 0.0, "up") for c, r in zip("ABCDEFGH", (1, 3, 5, 7, 9, 11, 13, 15))]
    counts, _ = simulate_poses(NOMINAL, STATION, taken, np.random.default_rng(0))
    plan = plan_poses(STATION, NOMINAL, counts, taken, PlanChoice(n=4, candidates=CAND))
    tags = [(p.hole, p.height_mm, p.elbow) for p in plan.poses]
    assert all(h != 0.0 or e != "up" for _, h, e in tags)
    assert {e for _, _, e in tags} >= {"down"} and any(h != 0.0 for _, h, _ in tags)


def test_a_plan_needs_a_pose_and_a_known_criterion():
    with pytest.raises(InputError, match="at least 1 pose"):
        plan_poses(STATION, NOMINAL, np.zeros((0, 3)), (), PlanChoice(n=0, candidates=CAND))
    with pytest.raises(InputError, match="unknown plan criterion"):
        plan_poses(STATION, NOMINAL, np.zeros((0, 3)), (), PlanChoice(n=1, candidates=CAND, criterion="best"))


def test_armcal_plan_json_on_an_empty_and_on_a_filled_station(tmp_path, capsys):
    empty = tmp_path / "new.sqlite"
    assert main(["plan", "--db", str(empty), "--n", "3", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["format"] == 1 and len(d["plan"]) == 3 and d["n_taken"] == 0 and d["model"] == "nominal"
    assert not empty.exists()  # planning writes nothing
    true = perturbed_arm(STATION, np.random.default_rng(11))
    taken = capture_plan(STATION, 10, np.random.default_rng(1))
    counts, targets = simulate_poses(true, STATION, taken, np.random.default_rng(2))
    db = tmp_path / "armcal.sqlite"
    with open_store(db) as store:
        store.poses.import_records([PoseRecord(hole=h, height_mm=z, elbow=e, x_m=t[0], y_m=t[1], z_m=t[2],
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
