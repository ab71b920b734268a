"""What every identification method shares: the callback type, :class:`SolverResult`
and the one convergence test.

Each solver is ``solve_<name>(problem, rng, bounds, callback=None, **settings)
-> SolverResult``: ``problem`` is a :class:`calibrate.problem.Problem`
(pure in ``x``), ``rng`` a ``numpy.random.Generator``, ``bounds`` a pair of
``(k,)`` arrays in the problem's scaled units (deg, mm), ``callback(iteration,
best_cost)`` is called once per iteration (return ``True`` to stop early).
``lm`` lives in :mod:`calibrate.solvers`, the swarms in :mod:`calibrate.swarm`;
both import this module and not each other's.  Every method's result goes
through :func:`finish_result`: the same optimality gap, ``converged`` flag and
bound check for all five.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from enum import IntEnum

import numpy as np

from calibrate.problem import Problem

__all__ = ["CONVERGENCE_TOL", "SEARCH_SIGMAS", "STATUS_MESSAGES", "Callback", "SolverResult", "SolverStatus",
           "finish_result", "optimality_gap"]

Callback = Callable[[int, float], object]


class SolverStatus(IntEnum):
    """The outcome of the one convergence test (:func:`finish_result`), as scipy's ``status``:
    a code a program branches on, said in words by :data:`STATUS_MESSAGES`."""

    NOT_CHECKED = -1  # the method's result before finish_result
    NOT_CONVERGED = 0  # a Gauss-Newton step would still gain CONVERGENCE_TOL of the cost, or more
    CONVERGED = 1  # the optimality gap is below CONVERGENCE_TOL


STATUS_MESSAGES: dict[SolverStatus, str] = {
    SolverStatus.NOT_CHECKED: "not checked for convergence",
    SolverStatus.NOT_CONVERGED: "optimality gap {gap:.2e} (not converged: tolerance {tol:g})",
    SolverStatus.CONVERGED: "optimality gap {gap:.2e} (converged: tolerance {tol:g})",
}
"""Each status in words (formatted with the result's ``gap`` and the tolerance ``tol``)."""


@dataclass(frozen=True)
class SolverResult:
    """What every method returns.

    Attributes
    ----------
    x : ndarray (k,)
        Best point, scaled units (deg, mm).
    cost : float
        The problem's cost at ``x``: Eq. 3 in mm^2 for an unweighted problem,
        chi^2 (dimensionless) for a weighted one (``Problem.weights``).
    history : ndarray
        Best cost so far after each iteration (for ``lm``: after each
        residual evaluation), in the unit of ``cost``.
    evaluations : int
        Cost evaluations (one per particle per iteration; for ``lm``
        residual plus Jacobian evaluations).
    iterations : int
    elapsed_s : float
        Wall time of the solver.
    converged : bool
        The same test for every method: a Gauss-Newton step from ``x``
        would lower the cost by less than :data:`CONVERGENCE_TOL` of it
        (``optimality_gap < CONVERGENCE_TOL``).
    stop_message : str
        The method's own words of why it stopped (scipy's message, the
        iterations a swarm ran and its stopping rule, a polish).
    message : str
        ``stop_message`` and the convergence test's words (:data:`STATUS_MESSAGES`),
        composed by :func:`finish_result`; never parsed.
    status : SolverStatus
        The convergence test's outcome as a code (``converged`` is
        ``status is SolverStatus.CONVERGED``).
    optimality_gap : float
        The cost decrease a Gauss-Newton step from ``x`` predicts, relative
        to the cost (0 at a minimum; about what a polish would gain).
    on_bound : tuple of int
        Indices (into ``x``) of the parameters that ended on (or outside)
        the search bounds; empty when none did.
    f_scale : float
        The soft threshold of a robust loss (in the residuals' unit; 1 for
        the linear loss): the covariance's sandwich needs it.
    """

    x: np.ndarray
    cost: float
    history: np.ndarray
    evaluations: int
    iterations: int
    elapsed_s: float
    converged: bool
    stop_message: str = ""
    message: str = ""
    status: SolverStatus = SolverStatus.NOT_CHECKED
    optimality_gap: float = float("nan")
    on_bound: tuple[int, ...] = ()
    f_scale: float = 1.0


#: a result is converged when a Gauss-Newton step from it would lower the
#: cost by less than this fraction: a cost within 0.1 % of the optimum
#: predicts held-out errors equal to the optimum's in the fourth digit
CONVERGENCE_TOL = 1e-3
#: swarm search boxes span this many tolerances (1 sigma of the prior)
#: either side of nominal
SEARCH_SIGMAS = 4.0


def loss_derivatives(r: np.ndarray, loss: str, f_scale: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(rho'(z), psi(r), psi'(r))`` of scipy's robust ``loss`` at the residuals ``r``.

    The objective is ``sum f^2 rho(z)`` with ``z = (r / f)^2``: ``rho'(z)``
    is each residual's weight in the reweighted least squares, ``psi(r) =
    rho'(z) r`` its influence (the estimating equations are ``sum psi(r_i)
    dr_i/dx = 0``) and ``psi'(r) = rho'(z) + 2 z rho''(z)`` the slope of
    that influence.  ``linear``: 1, ``r``, 1; ``soft_l1``: ``(1 + z)^-1/2``,
    ``r (1 + z)^-1/2``, ``(1 + z)^-3/2``; ``huber``: 1, ``r``, 1 within
    ``f`` and ``|r|^-1 f``, ``f sign(r)``, 0 beyond.
    """
    r = np.asarray(r, float)
    if loss == "linear":
        one = np.ones_like(r)
        return one, r.copy(), one
    z = (r / f_scale) ** 2
    if loss == "soft_l1":
        rho1 = 1.0 / np.sqrt(1.0 + z)
        return rho1, rho1 * r, rho1 ** 3
    if loss == "huber":
        inside = z <= 1.0
        rho1 = np.where(inside, 1.0, 1.0 / np.sqrt(np.maximum(z, 1e-300)))
        return rho1, rho1 * r, np.where(inside, 1.0, 0.0)
    raise ValueError(f"unknown loss {loss!r}")


def optimality_gap(problem: Problem, x: np.ndarray, loss: str = "linear", f_scale: float = 1.0) -> float:
    """Relative cost decrease predicted by one Gauss-Newton step from ``x``.

    ``(|r|^2 - |r + J d|^2) / |r|^2`` with ``d`` the least-squares step: for
    a cost that is nearly quadratic (the arm's is) this is the fraction of
    the cost that lies above the minimum.  For a robust ``loss`` the
    residuals and Jacobian carry the iteratively-reweighted factors
    ``sqrt(rho'(z))``, so a robust minimum has a gap of zero too.
    """
    if len(x) == 0:
        return 0.0
    if loss == "linear":
        jtj, g, cost = problem.normal_equations(x)  # from the Gram form: no pass over the poses
    else:
        r = problem.residuals(x)
        jac = problem.jacobian(x)
        w = np.sqrt(loss_derivatives(r, loss, f_scale)[0])
        r, jac = r * w, jac * w[:, None]
        jtj, g, cost = jac.T @ jac, jac.T @ r, float(r @ r)
    if cost <= 0.0:
        return 0.0
    return float(min(_predicted_decrease(jtj, g), cost) / cost)


def _predicted_decrease(jtj: np.ndarray, g: np.ndarray) -> float:
    """``|r|^2 - |r + J d|^2 = g^T (J^T J)^+ g`` for the Gauss-Newton step ``d``
    (the columns scaled to unit length first, so the k x k system stays well conditioned)."""
    n = np.sqrt(np.maximum(np.diag(jtj), 1e-300))
    step, *_ = np.linalg.lstsq(jtj / np.outer(n, n), g / n, rcond=None)
    return max(float((g / n) @ step), 0.0)


def finish_result(problem: Problem, result: SolverResult, bounds, loss: str = "linear", f_scale: float = 1.0,
            extra_bound: tuple[int, ...] = ()) -> SolverResult:
    """Set ``optimality_gap``, ``converged`` and ``on_bound`` the same way for every method."""
    gap = optimality_gap(problem, result.x, loss, f_scale)
    on = set(extra_bound)
    if bounds is not None:
        lo, hi = (np.asarray(b, float) for b in bounds)
        margin = 1e-6 * np.maximum(hi - lo, 1e-12)
        on |= set(np.flatnonzero((result.x <= lo + margin) | (result.x >= hi - margin)).tolist())
    status = SolverStatus.CONVERGED if gap < CONVERGENCE_TOL else SolverStatus.NOT_CONVERGED
    msg = result.stop_message + "; " + STATUS_MESSAGES[status].format(gap=gap, tol=CONVERGENCE_TOL)
    if on:
        msg += f"; stopped on the search bound of {len(on)} parameter(s)"
    return replace(result, optimality_gap=gap, converged=status is SolverStatus.CONVERGED, status=status,
                   on_bound=tuple(sorted(on)), message=msg, f_scale=f_scale)
