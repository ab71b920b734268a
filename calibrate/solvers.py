"""Every identification method by name: ``lm`` here, the swarms from :mod:`calibrate.swarm`.

All follow the one contract of :mod:`calibrate.solver_base` (``solve_<name>(problem,
rng, bounds, callback=None, **settings) -> SolverResult``); :func:`solve`
dispatches and adds the optional ``lm`` polish.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
from scipy.optimize import least_squares

from calibrate.problem import Problem
from calibrate.solver_base import (
    CONVERGENCE_TOL,
    SEARCH_SIGMAS,
    Callback,
    SolverResult,
    finish_result,
    optimality_gap,
)
from calibrate.swarm import SWARM_SOLVERS, swarm_options

__all__ = [
    "CONVERGENCE_TOL",
    "SEARCH_SIGMAS",
    "Callback",
    "SolverResult",
    "default_bounds",
    "optimality_gap",
    "solve",
    "solve_gauss_newton",
    "solve_lm",
]

def default_bounds(problem: Problem, length_mm: float = 20.0, angle_deg: float = 4.0):
    """Search box around the base parameters (scaled units): :data:`SEARCH_SIGMAS`
    prior sigmas either side when the problem has a prior, else +-20 mm, +-4 deg."""
    x0 = problem.x_of(problem.base)
    if problem.prior_sigma is not None:
        half = SEARCH_SIGMAS * np.asarray(problem.prior_sigma, float)
    else:
        half = np.where(problem.scale == 1.0, angle_deg, length_mm)
    return x0 - half, x0 + half


def solve_lm(
    problem: Problem,
    rng: np.random.Generator | None = None,
    bounds=None,
    callback: Callback | None = None,
    x0: np.ndarray | None = None,
    loss: str = "linear",
    max_evaluations: int = 200,
) -> SolverResult:
    """Nonlinear least squares with the analytic Jacobian, from nominal (or ``x0``).

    ``loss="linear"`` uses MINPACK's Levenberg-Marquardt (unbounded: the
    start is nominal and the problem is nearly linear there); a robust loss
    (``"soft_l1"``, ``"huber"``) uses the trust-region-reflective method,
    within ``bounds`` when given.  ``rng`` is accepted for the common
    contract and unused (the method is deterministic).
    """
    start = time.perf_counter()
    x_start = problem.x_of(problem.base) if x0 is None else np.asarray(x0, float)
    history: list[float] = []
    best = [np.inf]

    def fun(x):
        r = problem.residuals(x)
        c = float(r @ r)
        best[0] = min(best[0], c)
        history.append(best[0])
        if callback is not None:
            callback(len(history), best[0])
        return r

    f_scale = 1.0
    if loss == "linear":
        res = least_squares(fun, x_start, jac=problem.jacobian, method="lm",
                            xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=max_evaluations)
        use_bounds = None
    else:
        lo, hi = (-np.inf, np.inf) if bounds is None else bounds
        x_start = np.clip(x_start, lo, hi) if bounds is not None else x_start
        f_scale = _robust_scale(problem, x_start)
        res = least_squares(fun, x_start, jac=problem.jacobian, method="trf", loss=loss,
                            f_scale=f_scale, bounds=(lo, hi),
                            xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=max_evaluations)
        use_bounds = bounds
    cost = problem.cost(res.x)
    njev = int(res.njev or 0)
    result = SolverResult(
        x=res.x, cost=cost, history=np.array(history), evaluations=int(res.nfev) + njev,
        iterations=int(res.nfev), elapsed_s=time.perf_counter() - start,
        converged=bool(res.status > 0), stop_message=str(res.message),
    )
    return finish_result(problem, result, use_bounds, loss, f_scale)


def solve_gauss_newton(problem: Problem, x0: np.ndarray, max_iterations: int = 20) -> SolverResult:
    """Gauss-Newton steps from a nearby start (a warm start): the same
    least-squares minimum as :func:`solve_lm`, at a fraction of its cost
    when the start is already close (cross-validation folds start from the
    fit of all the poses).  Each step solves the k x k normal equations of
    the column-scaled Jacobian, assembled from the Gram form of the cost
    (:meth:`calibrate.problem.Problem.normal_equations`), so an iteration
    costs the same for 100 poses or 100,000; a step that does not lower the
    cost is halved.  It stops when a step would gain less than 1e-12 of the cost.
    """
    start = time.perf_counter()
    x = np.asarray(x0, dtype=float).copy()
    jtj, g, cost = problem.normal_equations(x)  # the Gram form: no pass over the poses
    history, evaluations, it = [cost], 1, 0
    for it in range(1, max_iterations + 1):  # noqa: B007 - the count is reported after the loop
        n = np.sqrt(np.maximum(np.diag(jtj), 1e-300))
        step, *_ = np.linalg.lstsq(jtj / np.outer(n, n), -g / n, rcond=None)
        predicted = float(-(g / n) @ step)
        if predicted <= 1e-12 * max(cost, 1e-300):
            break
        step = step / n
        for _ in range(30):
            x_new = x + step
            jtj_new, g_new, c_new = problem.normal_equations(x_new)
            evaluations += 1
            if c_new <= cost:
                break
            step = 0.5 * step
        else:
            break
        x, jtj, g, cost = x_new, jtj_new, g_new, c_new
        history.append(cost)
    result = SolverResult(x=x, cost=cost, history=np.array(history), evaluations=evaluations,
                          iterations=it, elapsed_s=time.perf_counter() - start, converged=False,
                          stop_message=f"Gauss-Newton from a warm start: {it} iterations")
    return finish_result(problem, result, None)


def _robust_scale(problem: Problem, x0: np.ndarray) -> float:
    """Soft threshold for robust losses: 3x the median absolute residual of a
    first linear fit, never below 0.05 mm (about the quantisation floor) for
    the unweighted cost, or one standard deviation for the whitened one."""
    quick = least_squares(problem.residuals, x0, jac=problem.jacobian, method="lm", max_nfev=30)
    med = float(np.median(np.abs(quick.fun)))
    return max(3.0 * med, 0.05 if problem.weights is None else 1.0)


def solve(
    method: str,
    problem: Problem,
    rng: np.random.Generator,
    bounds=None,
    callback: Callback | None = None,
    polish: bool = False,
    **settings,
) -> SolverResult:
    """Run one method by name, optionally polished by ``lm`` from its result."""
    if bounds is None:
        bounds = default_bounds(problem)
    if method == "lm":
        return solve_lm(problem, rng, bounds, callback, **settings)
    if method not in SWARM_SOLVERS:
        raise ValueError(f"unknown method {method!r}")
    result = SWARM_SOLVERS[method](problem, rng, bounds, callback, swarm_options(method, **settings))
    if not polish:
        return result
    fine = solve_lm(problem, rng, None, None, x0=result.x)
    better = fine.cost <= result.cost
    polished = replace(
        result,
        x=fine.x if better else result.x,
        cost=min(fine.cost, result.cost),
        history=np.concatenate([result.history, np.minimum.accumulate(
            np.minimum(fine.history, result.cost))]),
        evaluations=result.evaluations + fine.evaluations,
        elapsed_s=result.elapsed_s + fine.elapsed_s,
        stop_message=result.stop_message + f"; polished by lm ({fine.evaluations} evaluations)",
    )
    return finish_result(problem, polished, bounds)
