"""The model pieces under the fit: Jacobian, swarm cost, solver contract."""

import numpy as np
import pytest

from calibrate.identify import analyse
from calibrate.jacobian import tip_jacobian
from calibrate.kinematics import tip_from_counts_m
from calibrate.params import N_PARAMS, free_mask, nominal_vector
from calibrate.problem import Problem
from calibrate.simulate import capture_plan, perturbed_arm, simulate_poses
from calibrate.solvers import SolverResult, solve
from calibrate.station import StationConfig

STATION = StationConfig()
NOMINAL = nominal_vector(STATION)


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(99)
    true = perturbed_arm(STATION, rng, perturb_de=True)
    counts, targets = simulate_poses(true, STATION, capture_plan(STATION, 40, rng), rng)
    return true, counts, targets


@pytest.mark.parametrize("signs", [(1, 1, 1), (-1, 1, -1)])
def test_analytic_jacobian_matches_finite_differences(data, signs):
    true, counts, _ = data
    jac = tip_jacobian(true, counts, signs)
    assert jac.shape == (40, 3, N_PARAMS)
    for j in range(N_PARAMS):
        h = 1e-6
        dp = np.zeros(N_PARAMS)
        dp[j] = h
        fd = (tip_from_counts_m(true + dp, counts, signs) - tip_from_counts_m(true - dp, counts, signs)) / (2 * h)
        np.testing.assert_allclose(jac[:, :, j], fd, atol=1e-8, err_msg=f"parameter {j}")


def test_swarm_cost_equals_the_direct_sum(data):
    true, counts, targets = data
    problem = Problem(counts, targets, NOMINAL, np.arange(N_PARAMS))
    rng = np.random.default_rng(0)
    xs = problem.x_of(true) + rng.normal(0, 0.5, (25, N_PARAMS))
    direct = np.array([problem.cost(x) for x in xs])
    np.testing.assert_allclose(problem.swarm_cost(xs), direct, rtol=1e-9)
    np.testing.assert_allclose(problem.swarm_cost_direct(xs), direct, rtol=1e-9)


def _problem(data):
    _, counts, targets = data
    full = Problem(counts, targets, NOMINAL, np.arange(N_PARAMS))
    ident = analyse(full.jacobian_mm(full.x_of(NOMINAL)), free_mask("full"), len(counts))
    return Problem(counts, targets, NOMINAL, np.flatnonzero(ident.identified))


@pytest.mark.parametrize("method", ["lm", "pso", "ga", "qpso", "sapso"])
def test_solver_contract(data, method):
    problem = _problem(data)
    calls = []
    settings = {} if method == "lm" else {"iterations": 60}
    res = solve(method, problem, np.random.default_rng(5), callback=lambda k, c: calls.append((k, c)),
                **settings)
    assert isinstance(res, SolverResult)
    assert res.cost == pytest.approx(problem.cost(res.x))
    assert np.all(np.diff(res.history) <= 0) and res.history[-1] == pytest.approx(res.cost)
    assert len(calls) == len(res.history) and calls[-1][1] == res.history[-1]
    assert res.evaluations >= res.iterations > 0 and res.elapsed_s > 0
    again = solve(method, problem, np.random.default_rng(5), **settings)
    np.testing.assert_array_equal(again.x, res.x)  # seeded: reproducible


def test_callback_can_stop_a_swarm(data):
    problem = _problem(data)
    res = solve("pso", problem, np.random.default_rng(1), callback=lambda k, c: k >= 7)
    assert res.iterations == 7 and len(res.history) == 7


@pytest.mark.parametrize("method", ["pso", "ga", "qpso", "sapso"])
def test_polish_reaches_lm(data, method):
    problem = _problem(data)
    lm = solve("lm", problem, np.random.default_rng(0))
    res = solve(method, problem, np.random.default_rng(2), polish=True, iterations=40)
    assert res.cost <= lm.cost * 1.001
    assert "polished" in res.message


@pytest.mark.parametrize("anneal_n", [1.0, 2.0])
def test_sapso_schedule_really_cools(anneal_n):
    from calibrate.swarm import sapso_schedule

    k = np.arange(0, 109)
    temp, w = sapso_schedule(k, 108, t0=50.0, anneal_n=anneal_n)
    assert temp[0] == pytest.approx(50.0) and temp[-1] == pytest.approx(50.0 * 1e-6)
    assert np.all(np.diff(temp) < 0)
    assert w[0] == pytest.approx(1.0) and w[-1] == pytest.approx(0.5, abs=1e-6)


def test_quadratic_crossover_finds_a_parabolas_vertex_and_guards_zero_denominators():
    from calibrate.swarm import _quadratic_child, _Space

    space = _Space(np.zeros(1), np.eye(1), np.full(1, -10.0), np.full(1, 10.0), np.full(1, -10.0), np.full(1, 10.0))
    pbest = np.array([[2.5], [0.0], [5.0]])
    cost = (pbest[:, 0] - 3.0) ** 2
    child = _quadratic_child(np.random.default_rng(0), pbest, cost, space)
    assert child == pytest.approx([3.0])
    same = np.array([[1.0], [1.0], [1.0]])
    child = _quadratic_child(np.random.default_rng(0), same, np.array([1.0, 2.0, 3.0]), space)
    assert np.all(np.isfinite(child)) and child == pytest.approx([1.0])


@pytest.mark.parametrize("method,size_key,size", [("pso", "swarm_size", 40), ("ga", "population", 16),
                                                  ("qpso", "swarm_size", 40), ("sapso", "swarm_size", 100)])
def test_each_swarm_iteration_is_one_vectorised_cost_call(data, method, size_key, size):
    base = _problem(data)
    batches, gap_checks = [], []

    class Counting(Problem):
        def swarm_cost(self, xs):
            batches.append(len(np.atleast_2d(xs)))
            return super().swarm_cost(xs)

        def normal_equations(self, x):
            gap_checks.append(1)
            return super().normal_equations(x)

    problem = Counting(base.counts, base.targets_m, base.base, base.free_idx)
    res = solve(method, problem, np.random.default_rng(4), iterations=30)
    assert len(batches) == res.iterations + 1  # the initial swarm, then one call per iteration
    assert batches[0] == size and max(batches) <= size + 1  # QPSO's offspring rides in the same call
    # the stopping rule's checks of the best point count as 2k + 1 evaluations each;
    # the result's own gap (the last call) is not part of the run
    k = len(base.free_idx)
    assert res.evaluations == sum(batches) + (len(gap_checks) - 1) * (2 * k + 1)


def _dh_matrix(alpha_deg, a_m, theta_deg, d_m):
    """Craig's modified DH link transform RotX(alpha) TransX(a) RotZ(theta) TransZ(d), 4x4."""
    ca, sa = np.cos(np.deg2rad(alpha_deg)), np.sin(np.deg2rad(alpha_deg))
    ct, st = np.cos(np.deg2rad(theta_deg)), np.sin(np.deg2rad(theta_deg))
    rot_x = np.array([[1, 0, 0, 0], [0, ca, -sa, 0], [0, sa, ca, 0], [0, 0, 0, 1]])
    trans_x = np.eye(4)
    trans_x[0, 3] = a_m
    rot_z = np.array([[ct, -st, 0, 0], [st, ct, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    trans_z = np.eye(4)
    trans_z[2, 3] = d_m
    return rot_x @ trans_x @ rot_z @ trans_z


def test_forward_kinematics_is_the_chain_of_modified_dh_matrices_for_p_arms_at_once():
    from calibrate.kinematics import forward_kinematics_m

    rng = np.random.default_rng(8)
    arms = np.array([perturbed_arm(STATION, rng, perturb_de=True) for _ in range(4)])
    angles = rng.uniform(-150, 150, (6, 3))
    tips = forward_kinematics_m(arms, angles)
    assert tips.shape == (4, 6, 3)
    for p, arm in enumerate(arms):
        np.testing.assert_allclose(forward_kinematics_m(arm, angles), tips[p], atol=1e-15)
        for n, th in enumerate(angles):
            chain = np.eye(4)
            for i in range(3):
                chain = chain @ _dh_matrix(arm[i], arm[4 + i], th[i], arm[8 + i])
            chain = chain @ _dh_matrix(arm[3], arm[7], 0.0, arm[11])
            np.testing.assert_allclose(tips[p, n], chain[:3, 3], atol=1e-12)
