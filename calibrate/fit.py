"""The calibration API used by the CLI, the nightly job and the report.

``run_calibration`` reads as its four steps: it checks the poses, fits them
(what it can identify, :mod:`calibrate.identify`, with one of :data:`METHODS`,
and the standard errors), assesses the fit (notes, plausibility, the working
volume) and reports it with the error before and after, in sample and
cross-validated.  How to fit is one :class:`~calibrate.options.FitOptions`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibrate.arm import ArmModel, prior_covariance
from calibrate.errors import CalibrationError
from calibrate.identify import POOR_CONDITION, Identifiability, analyse
from calibrate.metrics import (
    MIN_POSES,
    MIN_POSES_HOLDOUT,
    cv_folds,
    evaluate_params,
    improvement_pct,
    rms_per_axis_m,
    sum_rms_m,
)
from calibrate.options import LOSSES, FitOptions
from calibrate.params import (
    INDEX,
    METHODS,
    N_PARAMS,
    PARAM_NAMES,
    nominal_vector,
    tolerance_vector,
)
from calibrate.problem import SCALE, Problem
from calibrate.report import CalibrationReport
from calibrate.solver_base import SolverResult
from calibrate.solvers import CONVERGENCE_TOL, SEARCH_SIGMAS, solve, solve_gauss_newton
from calibrate.station import StationConfig
from calibrate.volume import coverage, coverage_advice, volume_uncertainty_mm

__all__ = [
    "LOSSES",
    "METHODS",
    "CalibrationReport",
    "FitOptions",
    "evaluate_params",
    "predict_tip_m",
    "prior_covariance",
    "run_calibration",
    "tip_uncertainty_m",
]

MAD_TO_SIGMA = 1.4826
#: a fitted parameter is *identified* (data-determined) when the data
#: shrink its prior variance by at least this fraction
IDENTIFIED_FRACTION = 0.9


def _enc(station: StationConfig):
    return station.encoders.signs, station.encoders.counts_per_turn


def predict_tip_m(params15: np.ndarray, counts: np.ndarray, station: StationConfig) -> np.ndarray:
    """Tip positions (N, 3) in metres predicted from encoder counts (N, 3)."""
    return ArmModel.of(params15, station).tip_m(np.asarray(counts, float).reshape(-1, 3))


def tip_uncertainty_m(params15: np.ndarray, covariance15: np.ndarray, counts: np.ndarray,
                      station: StationConfig, quantisation: bool = False) -> np.ndarray:
    """1-sigma uncertainty (N, 3) of each predicted tip coordinate, metres,
    from the parameter covariance (deg and m): ``sqrt(diag(J C J^T))``, plus
    the reading's own quantisation when ``quantisation``."""
    arm = ArmModel.of(params15, station)
    return arm.tip_uncertainty_m(np.asarray(counts, float).reshape(-1, 3), covariance15, quantisation)


def pose_weights(arm: ArmModel, counts: np.ndarray, tip_sigma_m: float) -> np.ndarray:
    """(N, 3, 3) whitening matrices (1/mm) of the noise model.

    ``Sigma_k = J_theta Sigma_q J_theta^T + tip_sigma^2 I`` (m^2) at each
    pose (joint quantisation, uniform in each count's bin, independent
    across joints and poses, plus the plate and probe), and
    ``W_k = L_k^-1`` with ``Sigma_k = L_k L_k^T`` in mm^2, so that
    ``|W_k r_k|^2 = r_k^T Sigma_k^-1 r_k``.
    """
    cov = arm.quantisation_covariance_m2(counts) + (tip_sigma_m**2) * np.eye(3)
    chol = np.linalg.cholesky(cov * 1e6)
    return np.linalg.inv(chol)


def _check_poses(counts, targets_m) -> tuple[np.ndarray, np.ndarray]:
    """The poses as (N, 3) float arrays, or a CalibrationError saying what is wrong."""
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


@dataclass(frozen=True)
class _Setup:
    """What every fit of one data set shares (done once, folds included):
    the identifiability analysis, the noise model's weights, the prior and
    the search box."""

    problem: Problem
    ident: Identifiability
    bounds: tuple[np.ndarray, np.ndarray]


def _setup(counts, targets, station, options: FitOptions) -> _Setup:
    signs, cpt = _enc(station)
    free = options.free
    nominal = nominal_vector(station)
    full = Problem(counts, targets, nominal, np.arange(N_PARAMS), signs, cpt)
    # the analysis needs only the column space: the 15 x 15 R of a QR of the
    # (3N, 15) Jacobian has the same norms, angles and singular values
    jac = full.jacobian_mm(full.x_of(nominal))
    col_space = jac
    if jac.shape[0] > N_PARAMS:
        # numpy's stubs give every mode the QRResult type; mode="r" returns R alone
        col_space = np.linalg.qr(jac, mode="r")  # type: ignore[assignment]
    ident = analyse(col_space, free, len(counts))
    idx = np.flatnonzero(ident.identified)
    weights = None
    if options.weighting == "joint":
        weights = pose_weights(ArmModel.of(nominal, station), counts, station.calibration.tip_sigma_m)
    tol_x = tolerance_vector(station)[idx] * SCALE[idx]
    problem = Problem(counts, targets, nominal, idx, signs, cpt, weights,
                      tol_x if options.prior == "tolerances" else None)
    x0 = problem.x_of(nominal)
    return _Setup(problem, ident, (x0 - SEARCH_SIGMAS * tol_x, x0 + SEARCH_SIGMAS * tol_x))


def _solve(setup: _Setup, problem: Problem, options: FitOptions, rng, callback=None, x0=None):
    settings: dict = {"loss": options.loss} if options.method == "lm" else {}
    if x0 is not None:
        settings["x0"] = x0
    return solve(options.method, problem, rng, bounds=setup.bounds, callback=callback, polish=options.polish,
                 **settings)


def _covariance(problem: Problem, x: np.ndarray):
    """Parameter covariance (deg and m, 15x15) of the fit, the scaled
    Jacobian's condition number and the covariance in x units (k x k).

    * Eq. 3 (no weights, no prior): ``s^2 (J^T J)^-1`` with ``s^2 = SSR /
      (3N - k)``;
    * whitened residuals (and prior rows): ``(J^T J)^-1``, the posterior
      covariance, inflated by the residuals' variance per degree of freedom
      (coordinates beyond 5 robust sigmas left out) when they are larger
      than the noise model says (never shrunk).
    """
    r_mm = problem.residuals_mm(x)
    k = len(problem.free_idx)
    dof = r_mm.size - k
    cov15 = np.zeros((N_PARAMS, N_PARAMS))
    data_jac = problem.jacobian_mm(x)  # separability of the tip directions, whatever the weights
    norms = np.linalg.norm(data_jac, axis=0)
    sv = np.linalg.svd(data_jac / np.where(norms > 0, norms, 1.0), compute_uv=False)
    cond = float(sv[0] / sv[-1]) if k and sv[-1] > 0 else float("inf")
    if k == 0:
        return cov15, cond, np.zeros((0, 0))
    r = problem.residuals(x)[: r_mm.size]
    if problem.weights is None and problem.prior_sigma is None:
        if dof <= 0:
            return cov15, cond, np.full((k, k), np.nan)
        s2 = float(r @ r) / dof
    else:
        # the noise model's scale, checked against the residuals: their
        # variance per degree of freedom without the coordinates beyond 5
        # robust sigmas (so that one outlier does not inflate every standard
        # error); it only ever widens the covariance
        s2 = 1.0
        if dof > 0:
            sigma = max(MAD_TO_SIGMA * float(np.median(np.abs(r))), 1.0)
            inlier = np.abs(r) <= 5.0 * sigma
            n_in = int(inlier.sum())
            s2 = max(1.0, float(np.sum(r[inlier] ** 2)) / max(n_in * dof / r.size, 1.0))
        if problem.prior_sigma is None and dof <= 0:
            return cov15, cond, np.full((k, k), np.nan)
    jtj, _, _ = problem.normal_equations(x)  # J^T J of the objective, prior rows included
    cov_x = s2 * np.linalg.pinv(jtj)
    idx = problem.free_idx
    cov15[np.ix_(idx, idx)] = cov_x / np.outer(SCALE[idx], SCALE[idx])
    return cov15, cond, cov_x


def _holdout(counts, targets, station, setup: _Setup, options: FitOptions, x_full):
    """Cross-validated ΣRMS: each fold refitted with the same options (method,
    parameter subset, weights and prior), warm-started from the full fit."""
    seed, method = options.seed, options.method
    folds = cv_folds(len(counts), np.random.default_rng([seed, 1]))
    if folds is None:
        return None, (f"too few poses for a held-out error ({len(counts)}; "
                      f"at least {MIN_POSES_HOLDOUT} needed)")
    held = np.empty_like(targets)
    for i, test in enumerate(folds):
        sub = setup.problem.without(test)
        if method == "lm" and options.loss == "linear":  # the same least-squares minimum, from the warm start
            res = solve_gauss_newton(sub, x_full)
        else:
            res = _solve(setup, sub, options, np.random.default_rng([seed, 2, i]), x0=x_full)
        est = sub.params_of(res.x)
        held[test] = targets[test] - predict_tip_m(est, counts[test], station)
    kind = "leave-one-out" if len(folds) == len(counts) else f"{len(folds)}-fold"
    return sum_rms_m(rms_per_axis_m(held)), f"{kind} cross-validation, refitting with {method}"


@dataclass(frozen=True)
class _Fit:
    """The solver's result and what the data determined of it."""

    result: SolverResult
    estimated: np.ndarray  # (15,) deg and m
    covariance: np.ndarray  # (15, 15) deg and m
    condition_number: float
    fitted: np.ndarray  # (15,) bool: moved by the fit
    identified: np.ndarray  # (15,) bool: determined by the data, not the prior
    data_fraction: np.ndarray  # (15,)
    std: np.ndarray  # (15,) deg and m; NaN where not fitted


@dataclass(frozen=True)
class _Assessment:
    """What a person must know of a fit: notes, plausibility, the volume it covers."""

    notes: tuple[str, ...]
    implausible: tuple[str, ...]
    on_bound: tuple[str, ...]
    volume: dict
    coverage: dict
    coverage_advice: str
    combinations: tuple[str, ...]  # the parameter combinations the poses determine


def run_calibration(counts, targets_m, station: StationConfig, options: FitOptions | None = None,
                    callback=None) -> CalibrationReport:
    """Fit the arm's parameters to measured poses: check, fit, assess, report.

    Parameters
    ----------
    counts : array_like, shape (N, 3)
        Raw encoder counts of each pose.
    targets_m : array_like, shape (N, 3)
        Known tip positions (plate holes) in frame 0, metres.
    station : StationConfig
        Nominal model, encoder mounting, tolerances and noise model.
    options : FitOptions, optional
        Method, parameter set, seed, polish, loss, weighting, prior and
        whether to compute the held-out error (checked when it was made);
        default ``FitOptions()``: lm, the full set, weighted, with priors.
    callback : callable(iteration, best_cost), optional
        Progress of the main fit.

    Returns
    -------
    CalibrationReport

    Raises
    ------
    CalibrationError
        Fewer than 4 poses, mis-shaped or non-finite data.
    """
    options = FitOptions() if options is None else options
    counts, targets = _check_poses(counts, targets_m)
    setup = _setup(counts, targets, station, options)
    fit = _fit(setup, station, options, callback)
    assessment = _assess(fit, setup, counts, targets, station, options)
    if options.holdout:
        holdout = _holdout(counts, targets, station, setup, options, fit.result.x)
    else:
        holdout = (None, "held-out error not requested")
    return _report(fit, assessment, holdout, counts, targets, station, options)


def _fit(setup: _Setup, station: StationConfig, options: FitOptions, callback) -> _Fit:
    """Solve, and find the covariance and which parameters the data determined."""
    problem, ident = setup.problem, setup.ident
    result = _solve(setup, problem, options, np.random.default_rng(options.seed), callback)
    cov15, cond, cov_x = _covariance(problem, result.x)
    fitted = ident.identified.copy()
    idx = problem.free_idx
    data_fraction = np.zeros(N_PARAMS)
    if options.prior == "tolerances" and len(idx):
        prior_var = (tolerance_vector(station)[idx] * SCALE[idx]) ** 2
        data_fraction[idx] = np.clip(1.0 - np.diag(cov_x) / prior_var, 0.0, 1.0)
        identified = fitted & (data_fraction >= IDENTIFIED_FRACTION)
    else:
        data_fraction[idx] = 1.0
        identified = fitted.copy()
    std = np.where(fitted, np.sqrt(np.maximum(np.diag(cov15), 0.0)), np.nan)
    if 3 * problem.n_poses - len(idx) <= 0 and options.prior == "none":
        std = np.full(N_PARAMS, np.nan)  # no degrees of freedom left
    return _Fit(result, problem.params_of(result.x), cov15, cond, fitted, identified, data_fraction, std)


def _assess(fit: _Fit, setup: _Setup, counts, targets, station: StationConfig, options: FitOptions) -> _Assessment:
    """The notes a person reads: weakly determined, held or bounded parameters,
    convergence, plausibility and the working volume."""
    cal = station.calibration
    method, result, idx = options.method, fit.result, setup.problem.free_idx
    notes = list(setup.ident.notes)
    weak = [PARAM_NAMES[j] for j in idx if not fit.identified[j]]
    if weak:
        notes.append(
            f"{', '.join(weak)}: mostly determined by the prior, not the poses (data fraction "
            + ", ".join(f"{fit.data_fraction[INDEX[n]]:.2f}" for n in weak)
            + "); they stay near nominal"
        )
    if not options.free[12:15].any():
        notes.append("encoder zeros held at nominal (parameter set "
                     f"{options.param_set_name!r}): their mounting error stays in the arm")
    if method != "lm" and options.loss != "linear":
        notes.append(f"loss {options.loss!r} applies to lm only; {method} minimised the plain sum of squares")
    if fit.condition_number > POOR_CONDITION:
        notes.append(
            f"poorly separated parameters (condition number {fit.condition_number:.3g}): their standard "
            "errors are large; capture poses at every plate height with both elbows"
        )
    if 3 * len(counts) - len(idx) <= 0 and options.prior == "none":
        notes.append("no degrees of freedom left: standard errors cannot be estimated")
    on_bound = tuple(PARAM_NAMES[idx[i]] for i in result.on_bound)
    if on_bound:
        notes.append(f"{method} stopped on the search bound of {', '.join(on_bound)} "
                     f"({SEARCH_SIGMAS:g} tolerances from nominal)")
    if not result.converged:
        notes.append(
            f"not converged: a Gauss-Newton step would still lower the cost by "
            f"{result.optimality_gap * 100:.3g} % (tolerance {CONVERGENCE_TOL * 100:g} %)"
            + ("; finishing it with lm (a polish) makes it converge" if method != "lm" else "")
        )
    tol = tolerance_vector(station)
    deviation = np.abs(fit.estimated - nominal_vector(station)) / tol
    implausible = tuple(n for n, dev, f in zip(PARAM_NAMES, deviation, fit.fitted)
                        if f and dev > cal.plausible_sigmas)
    if implausible:
        notes.append(
            "implausible estimates: " + ", ".join(
                f"{n} {deviation[INDEX[n]]:.1f} tolerances from nominal" for n in implausible)
            + f" (more than {cal.plausible_sigmas:g}): not an improvement, whatever the residuals say"
        )
    volume = volume_uncertainty_mm(fit.estimated, fit.covariance, station)
    cover = coverage(targets, ArmModel.of(fit.estimated, station).angles_deg(counts), station)
    advice = ""
    if not np.isfinite(volume["max"]) or volume["max"] > cal.max_volume_uncertainty_mm:
        advice = coverage_advice(cover, station)
        notes.append(
            f"the working volume is not covered: predicted tip uncertainty up to {volume['max']:.2f} mm "
            f"(at {volume['where']}; limit {cal.max_volume_uncertainty_mm:g} mm); {advice}"
        )
    return _Assessment(tuple(notes), implausible, on_bound, volume, cover, advice, setup.ident.combinations)


def _report(fit: _Fit, assessment: _Assessment, holdout: tuple[float | None, str], counts, targets,
            station: StationConfig, options: FitOptions) -> CalibrationReport:
    """The fit, its assessment and its errors before and after, as one report."""
    nominal = nominal_vector(station)
    nom = evaluate_params(nominal, counts, targets, station)
    est = evaluate_params(fit.estimated, counts, targets, station)
    result, volume = fit.result, assessment.volume
    return CalibrationReport(
        method=options.method, param_set=options.param_set_name, n_poses=len(counts),
        nominal=nominal, estimated=fit.estimated, free=options.free, identified=fit.identified, std=fit.std,
        covariance=fit.covariance, condition_number=fit.condition_number,
        identified_combinations=assessment.combinations, notes=assessment.notes,
        residuals_nominal_m=nom["residuals_m"], residuals_estimated_m=est["residuals_m"],
        rms_nominal_m=nom["rms_m"], rms_estimated_m=est["rms_m"],
        sum_rms_nominal_m=nom["sum_rms_m"], sum_rms_estimated_m=est["sum_rms_m"],
        improvement_pct=improvement_pct(nom["rms_m"], est["rms_m"]),
        sum_improvement_pct=float(improvement_pct(nom["sum_rms_m"], est["sum_rms_m"])),
        max_error_nominal_m=nom["max_error_m"], max_error_estimated_m=est["max_error_m"],
        holdout_sum_rms_m=holdout[0], holdout_note=holdout[1],
        iterations=result.iterations, evaluations=result.evaluations, elapsed_s=result.elapsed_s,
        final_cost=result.cost, history=result.history, converged=result.converged,
        optimality_gap=result.optimality_gap, fitted=fit.fitted, data_fraction=fit.data_fraction,
        tolerance=tolerance_vector(station), volume_uncertainty_mm={"max": volume["max"], "mean": volume["mean"]},
        volume_where=volume["where"], volume_limit_mm=station.calibration.max_volume_uncertainty_mm,
        coverage=assessment.coverage, coverage_advice=assessment.coverage_advice,
        implausible=assessment.implausible, on_bound=assessment.on_bound,
        weighting=options.weighting, prior=options.prior, loss=options.loss,
        final_cost_unit=options.cost_unit,
    )
