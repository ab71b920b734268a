"""The calibration API used by the CLI, the nightly job and the report.

``run_calibration`` checks the data, finds what it can identify
(:mod:`calibrate.identify`), fits it with one of :data:`METHODS`, estimates
standard errors, and measures the error before and after, in sample and
cross-validated.
"""

from __future__ import annotations

import numpy as np

from calibrate.errors import CalibrationError, InputError
from calibrate.identify import POOR_CONDITION, analyse
from calibrate.jacobian import tip_jacobian
from calibrate.kinematics import tip_from_counts_m
from calibrate.metrics import (
    MIN_POSES, MIN_POSES_HOLDOUT, cv_folds, improvement_pct, max_error_m, rms_per_axis_m, sum_rms_m,
)
from calibrate.params import METHODS, N_PARAMS, PARAM_NAMES, PARAM_SETS, free_mask, nominal_vector
from calibrate.problem import SCALE, Problem
from calibrate.report import CalibrationReport
from calibrate.solvers import solve
from calibrate.station import StationConfig

__all__ = [
    "METHODS", "LOSSES", "CalibrationReport", "run_calibration", "evaluate_params",
    "predict_tip_m", "tip_uncertainty_m",
]

LOSSES = ("linear", "soft_l1", "huber")


def _enc(station: StationConfig):
    return station.encoders.signs, station.encoders.counts_per_turn


def predict_tip_m(params15: np.ndarray, counts: np.ndarray, station: StationConfig) -> np.ndarray:
    """Tip positions (N, 3) in metres predicted from encoder counts (N, 3)."""
    signs, cpt = _enc(station)
    return tip_from_counts_m(np.asarray(params15, float), np.asarray(counts, float).reshape(-1, 3), signs, cpt)


def evaluate_params(params15: np.ndarray, counts: np.ndarray, targets_m: np.ndarray,
                    station: StationConfig) -> dict:
    """Error measures of one parameter vector on poses.

    Returns
    -------
    dict
        ``rms_m`` (3,), ``sum_rms_m``, ``max_error_m`` and ``residuals_m``
        (N, 3) = target - predicted, all metres.
    """
    res = np.asarray(targets_m, float).reshape(-1, 3) - predict_tip_m(params15, counts, station)
    rms = rms_per_axis_m(res)
    return {"rms_m": rms, "sum_rms_m": sum_rms_m(rms), "max_error_m": max_error_m(res), "residuals_m": res}


def tip_uncertainty_m(params15: np.ndarray, covariance15: np.ndarray, counts: np.ndarray,
                      station: StationConfig) -> np.ndarray:
    """1-sigma uncertainty (N, 3) of each predicted tip coordinate, metres,
    from the parameter covariance (deg and m): ``sqrt(diag(J C J^T))``."""
    signs, cpt = _enc(station)
    jac = tip_jacobian(np.asarray(params15, float), np.asarray(counts, float).reshape(-1, 3), signs, cpt)
    var = np.einsum("nip,pq,niq->ni", jac, np.asarray(covariance15, float), jac)
    return np.sqrt(np.maximum(var, 0.0))


def _check_inputs(counts, targets_m, method, param_set, loss):
    if method not in METHODS:
        raise InputError(f"unknown method {method!r} (choose one of {', '.join(METHODS)})")
    if isinstance(param_set, str):
        if param_set not in PARAM_SETS:
            raise InputError(f"unknown parameter set {param_set!r} (choose one of {', '.join(PARAM_SETS)})")
    else:
        names = tuple(param_set)
        unknown = [n for n in names if n not in PARAM_NAMES]
        if unknown or not names:
            raise InputError(f"free parameters must be some of {', '.join(PARAM_NAMES)}; got {list(names)}")
    if loss not in LOSSES:
        raise InputError(f"unknown loss {loss!r} (choose one of {', '.join(LOSSES)})")
    try:
        c = np.asarray(counts, dtype=float)
        t = np.asarray(targets_m, dtype=float)
    except (TypeError, ValueError) as err:
        raise CalibrationError(f"poses are not numeric: {err}") from err
    if c.ndim != 2 or c.shape[1] != 3 or t.shape != c.shape:
        raise CalibrationError(f"need counts and targets of shape (N, 3); got {c.shape} and {t.shape}")
    if not (np.all(np.isfinite(c)) and np.all(np.isfinite(t))):
        raise CalibrationError("the poses contain non-finite counts or target coordinates")
    if len(c) < MIN_POSES:
        raise CalibrationError(
            f"only {len(c)} pose{'s' if len(c) != 1 else ''} stored; {MIN_POSES} are needed to calibrate"
        )
    return c, t


def _fit(counts, targets, station, method, free, rng, polish, loss, callback):
    """Identify and fit once; returns (estimated15, identifiability, problem, result)."""
    signs, cpt = _enc(station)
    nominal = nominal_vector(station)
    full = Problem(counts, targets, nominal, np.arange(N_PARAMS), signs, cpt)
    ident = analyse(full.jacobian_mm(full.x_of(nominal)), free, len(counts))
    problem = Problem(counts, targets, nominal, np.flatnonzero(ident.identified), signs, cpt)
    settings = {"loss": loss} if method == "lm" else {}
    result = solve(method, problem, rng, callback=callback, polish=polish, **settings)
    return problem.params_of(result.x), ident, problem, result


def _covariance(problem: Problem, x: np.ndarray):
    """Parameter covariance (deg and m, 15x15) from the residual variance with
    3N - k degrees of freedom, and the scaled Jacobian's condition number."""
    r = problem.residuals_mm(x)
    jac = problem.jacobian_mm(x)
    k = jac.shape[1]
    dof = r.size - k
    cov15 = np.zeros((N_PARAMS, N_PARAMS))
    norms = np.linalg.norm(jac, axis=0)
    sv = np.linalg.svd(jac / np.where(norms > 0, norms, 1.0), compute_uv=False)
    cond = float(sv[0] / sv[-1]) if k and sv[-1] > 0 else float("inf")
    if k == 0 or dof <= 0:
        return cov15, cond
    s2 = float(r @ r) / dof
    cov_x = s2 * np.linalg.pinv(jac.T @ jac)
    idx = problem.free_idx
    cov15[np.ix_(idx, idx)] = cov_x / np.outer(SCALE[idx], SCALE[idx])
    return cov15, cond


def _holdout(counts, targets, station, method, free, seed, polish, loss):
    folds = cv_folds(len(counts), np.random.default_rng([seed, 1]))
    if folds is None:
        return None, (f"too few poses for a held-out error ({len(counts)}; "
                      f"at least {MIN_POSES_HOLDOUT} needed)")
    held = np.empty_like(targets)
    for i, test in enumerate(folds):
        train = np.setdiff1d(np.arange(len(counts)), test)
        est, *_ = _fit(counts[train], targets[train], station, method, free,
                       np.random.default_rng([seed, 2, i]), polish, loss, None)
        held[test] = targets[test] - predict_tip_m(est, counts[test], station)
    kind = "leave-one-out" if len(folds) == len(counts) else f"{len(folds)}-fold"
    return sum_rms_m(rms_per_axis_m(held)), f"{kind} cross-validation, refitting with {method}"


def run_calibration(counts, targets_m, station: StationConfig, method: str = "lm",
                    param_set: str | tuple[str, ...] = "full", seed: int = 0, polish: bool = False,
                    loss: str = "linear", callback=None, holdout: bool = True) -> CalibrationReport:
    """Fit the arm's parameters to measured poses.

    Parameters
    ----------
    counts : array_like, shape (N, 3)
        Raw encoder counts of each pose.
    targets_m : array_like, shape (N, 3)
        Known tip positions (plate holes) in frame 0, metres.
    station : StationConfig
        Nominal model and encoder mounting.
    method : {"lm", "pso", "ga", "qpso", "sapso"}
    param_set : {"full", "paper12"} or tuple of str
        A named set, or the names of the parameters free to move (the
        others are fixed at nominal; the report's ``param_set`` is then
        the names joined by commas).
    seed : int
        Seeds the ``numpy.random.Generator`` of the swarms and of the folds.
    polish : bool
        Finish a swarm method with ``lm`` from its result.
    loss : {"linear", "soft_l1", "huber"}
        Robust loss, for ``lm`` only (the swarms minimise Eq. 3 and say so).
    callback : callable(iteration, best_cost_mm2), optional
        Progress of the main fit.
    holdout : bool
        Also compute the cross-validated ΣRMS (refits once per fold).

    Returns
    -------
    CalibrationReport

    Raises
    ------
    InputError
        Unknown method, parameter set or loss.
    CalibrationError
        Fewer than 4 poses, mis-shaped or non-finite data.
    """
    counts, targets = _check_inputs(counts, targets_m, method, param_set, loss)
    free = free_mask(param_set)
    if not isinstance(param_set, str):
        param_set = ",".join(n for n, f in zip(PARAM_NAMES, free) if f)
    nominal = nominal_vector(station)
    rng = np.random.default_rng(seed)
    estimated, ident, problem, result = _fit(counts, targets, station, method, free, rng, polish,
                                             loss, callback)
    cov15, cond = _covariance(problem, result.x)
    notes = list(ident.notes)
    if not free[12:15].any():
        notes.append("encoder zeros held at nominal (parameter set "
                     f"{param_set!r}): their mounting error stays in the arm")
    if method != "lm" and loss != "linear":
        notes.append(f"loss {loss!r} applies to lm only; {method} minimised the plain sum of squares")
    if cond > POOR_CONDITION:
        notes.append(
            f"poorly separated parameters (condition number {cond:.3g}): their standard errors are "
            "large; capture poses at every plate height with both elbows"
        )
    dof = 3 * len(counts) - int(ident.identified.sum())
    if dof <= 0:
        notes.append("no degrees of freedom left: standard errors cannot be estimated")
    std = np.where(ident.identified, np.sqrt(np.diag(cov15)), np.nan)
    if dof <= 0:
        std = np.full(N_PARAMS, np.nan)
    nom = evaluate_params(nominal, counts, targets, station)
    est = evaluate_params(estimated, counts, targets, station)
    if holdout:
        hold, hold_note = _holdout(counts, targets, station, method, free, seed, polish, loss)
    else:
        hold, hold_note = None, "held-out error not requested"
    return CalibrationReport(
        method=method, param_set=param_set, n_poses=len(counts),
        nominal=nominal, estimated=estimated, free=free, identified=ident.identified, std=std,
        covariance=cov15, condition_number=cond,
        identified_combinations=ident.combinations, notes=tuple(notes),
        residuals_nominal_m=nom["residuals_m"], residuals_estimated_m=est["residuals_m"],
        rms_nominal_m=nom["rms_m"], rms_estimated_m=est["rms_m"],
        sum_rms_nominal_m=nom["sum_rms_m"], sum_rms_estimated_m=est["sum_rms_m"],
        improvement_pct=improvement_pct(nom["rms_m"], est["rms_m"]),
        sum_improvement_pct=float(improvement_pct(nom["sum_rms_m"], est["sum_rms_m"])),
        max_error_nominal_m=nom["max_error_m"], max_error_estimated_m=est["max_error_m"],
        holdout_sum_rms_m=hold, holdout_note=hold_note,
        iterations=result.iterations, evaluations=result.evaluations, elapsed_s=result.elapsed_s,
        final_cost=result.cost, history=result.history, converged=result.converged,
    )
