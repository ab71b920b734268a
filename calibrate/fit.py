"""The calibration API used by the CLI, the nightly job and the report.

``run_calibration`` checks the data, finds what it can identify
(:mod:`calibrate.identify`), fits it with one of :data:`METHODS`, estimates
standard errors, and measures the error before and after, in sample and
cross-validated.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibrate.arm import ArmModel, prior_covariance
from calibrate.errors import CalibrationError, InputError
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
from calibrate.params import (
    INDEX,
    METHODS,
    N_PARAMS,
    PARAM_NAMES,
    PARAM_SETS,
    free_mask,
    nominal_vector,
    tolerance_vector,
)
from calibrate.problem import SCALE, Problem
from calibrate.progress import ProgressCallback, report_step
from calibrate.report import CalibrationReport, cost_unit
from calibrate.solvers import CONVERGENCE_TOL, SEARCH_SIGMAS, solve, solve_gauss_newton
from calibrate.station import StationConfig
from calibrate.volume import coverage, coverage_advice, volume_uncertainty_mm

__all__ = [
    "LOSSES",
    "METHODS",
    "CalibrationReport",
    "evaluate_params",
    "predict_tip_m",
    "prior_covariance",
    "run_calibration",
    "tip_uncertainty_m",
]

MAD_TO_SIGMA = 1.4826
LOSSES = ("linear", "soft_l1", "huber")
WEIGHTINGS = ("joint", "none")
"""``joint``: whitened residuals from the joints' quantisation (default);
``none``: the paper's unweighted Eq. 3."""
PRIORS = ("tolerances", "none")
"""``tolerances``: Gaussian priors from the station's tolerances, maximum a
posteriori (default); ``none``: least squares on the data alone."""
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


def _check_inputs(counts, targets_m, method, param_set, loss, weighting="joint", prior="tolerances"):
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
    if weighting not in WEIGHTINGS:
        raise InputError(f"unknown weighting {weighting!r} (choose one of {', '.join(WEIGHTINGS)})")
    if prior not in PRIORS:
        raise InputError(f"unknown prior {prior!r} (choose one of {', '.join(PRIORS)})")
    if prior != "none" and weighting == "none":
        raise InputError("a prior needs the noise model to weigh the data against it: use weighting "
                         "'joint' with the prior, or prior 'none' for the paper's unweighted Eq. 3")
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


def _setup(counts, targets, station, free, weighting, prior) -> _Setup:
    signs, cpt = _enc(station)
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
    if weighting == "joint":
        weights = pose_weights(ArmModel.of(nominal, station), counts, station.calibration.tip_sigma_m)
    tol_x = tolerance_vector(station)[idx] * SCALE[idx]
    problem = Problem(counts, targets, nominal, idx, signs, cpt, weights,
                      tol_x if prior == "tolerances" else None)
    x0 = problem.x_of(nominal)
    return _Setup(problem, ident, (x0 - SEARCH_SIGMAS * tol_x, x0 + SEARCH_SIGMAS * tol_x))


def _solve(setup: _Setup, problem: Problem, method, rng, polish, loss, callback, x0=None):
    settings = {"loss": loss} if method == "lm" else {}
    if x0 is not None:
        settings["x0"] = x0
    return solve(method, problem, rng, bounds=setup.bounds, callback=callback, polish=polish, **settings)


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


def _holdout(counts, targets, station, setup: _Setup, method, seed, polish, loss, x_full, progress=None):
    """Cross-validated ΣRMS: each fold refitted with the same method, parameter
    subset, weights and prior, warm-started from the full fit (``progress``
    told each fold done)."""
    folds = cv_folds(len(counts), np.random.default_rng([seed, 1]))
    if folds is None:
        return None, (f"too few poses for a held-out error ({len(counts)}; "
                      f"at least {MIN_POSES_HOLDOUT} needed)")
    held = np.empty_like(targets)
    for i, test in enumerate(folds):
        sub = setup.problem.without(test)
        if method == "lm" and loss == "linear":  # the same least-squares minimum, from the warm start
            res = solve_gauss_newton(sub, x_full)
        else:
            res = _solve(setup, sub, method, np.random.default_rng([seed, 2, i]), polish, loss, None, x0=x_full)
        est = sub.params_of(res.x)
        held[test] = targets[test] - predict_tip_m(est, counts[test], station)
        report_step(progress, "cross-validation", i + 1, len(folds), "folds")
    kind = "leave-one-out" if len(folds) == len(counts) else f"{len(folds)}-fold"
    return sum_rms_m(rms_per_axis_m(held)), f"{kind} cross-validation, refitting with {method}"


def run_calibration(counts, targets_m, station: StationConfig, method: str = "lm",
                    param_set: str | tuple[str, ...] = "full", seed: int = 0, polish: bool = False,
                    loss: str = "linear", callback=None, holdout: bool = True,
                    weighting: str = "joint", prior: str = "tolerances",
                    progress: ProgressCallback | None = None) -> CalibrationReport:
    """Fit the arm's parameters to measured poses.

    Parameters
    ----------
    counts : array_like, shape (N, 3)
        Raw encoder counts of each pose.
    targets_m : array_like, shape (N, 3)
        Known tip positions (plate holes) in frame 0, metres.
    station : StationConfig
        Nominal model, encoder mounting, tolerances and noise model.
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
        Robust loss, for ``lm`` only (the swarms minimise the plain sum of squares and say so).
    callback : callable(iteration, best_cost), optional
        Progress of the main fit.
    holdout : bool
        Also compute the cross-validated ΣRMS (refits once per fold).
    weighting : {"joint", "none"}
        ``joint`` (default) fits the residuals whitened by each pose's
        covariance from the joints' quantisation; ``none`` is the paper's
        unweighted Eq. 3 (mm^2).
    prior : {"tolerances", "none"}
        ``tolerances`` (default): the maximum a posteriori fit with Gaussian
        priors of the station's tolerances around nominal; ``none``: the
        data alone.  ``weighting="none", prior="none"`` reproduces the paper.
    progress : callable(Step), optional
        Told each cross-validation fold done (stage ``cross-validation``,
        fold k of K).

    Returns
    -------
    CalibrationReport

    Raises
    ------
    InputError
        Unknown method, parameter set, loss, weighting or prior, or a prior
        without weighting.
    CalibrationError
        Fewer than 4 poses, mis-shaped or non-finite data.
    """
    counts, targets = _check_inputs(counts, targets_m, method, param_set, loss, weighting, prior)
    free = free_mask(param_set)
    if not isinstance(param_set, str):
        param_set = ",".join(n for n, f in zip(PARAM_NAMES, free) if f)
    nominal = nominal_vector(station)
    tol = tolerance_vector(station)
    cal = station.calibration
    rng = np.random.default_rng(seed)
    setup = _setup(counts, targets, station, free, weighting, prior)
    ident, problem = setup.ident, setup.problem
    result = _solve(setup, problem, method, rng, polish, loss, callback)
    estimated = problem.params_of(result.x)
    cov15, cond, cov_x = _covariance(problem, result.x)
    fitted = ident.identified.copy()
    idx = problem.free_idx
    data_fraction = np.zeros(N_PARAMS)
    if prior == "tolerances" and len(idx):
        prior_var = (tol[idx] * SCALE[idx]) ** 2
        data_fraction[idx] = np.clip(1.0 - np.diag(cov_x) / prior_var, 0.0, 1.0)
        identified = fitted & (data_fraction >= IDENTIFIED_FRACTION)
    else:
        data_fraction[idx] = 1.0
        identified = fitted.copy()
    notes = list(ident.notes)
    weak = [PARAM_NAMES[j] for j in idx if not identified[j]]
    if weak:
        notes.append(
            f"{', '.join(weak)}: mostly determined by the prior, not the poses (data fraction "
            + ", ".join(f"{data_fraction[INDEX[n]]:.2f}" for n in weak)
            + "); they stay near nominal"
        )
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
    dof = 3 * len(counts) - len(idx)
    std = np.where(fitted, np.sqrt(np.maximum(np.diag(cov15), 0.0)), np.nan)
    if dof <= 0 and prior == "none":
        notes.append("no degrees of freedom left: standard errors cannot be estimated")
        std = np.full(N_PARAMS, np.nan)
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
    deviation = np.abs(estimated - nominal) / tol
    implausible = tuple(n for n, dev, f in zip(PARAM_NAMES, deviation, fitted)
                        if f and dev > cal.plausible_sigmas)
    if implausible:
        notes.append(
            "implausible estimates: " + ", ".join(
                f"{n} {deviation[INDEX[n]]:.1f} tolerances from nominal" for n in implausible)
            + f" (more than {cal.plausible_sigmas:g}): not an improvement, whatever the residuals say"
        )
    volume = volume_uncertainty_mm(estimated, cov15, station)
    cover = coverage(targets, ArmModel.of(estimated, station).angles_deg(counts), station)
    advice = ""
    if not np.isfinite(volume["max"]) or volume["max"] > cal.max_volume_uncertainty_mm:
        advice = coverage_advice(cover, station)
        notes.append(
            f"the working volume is not covered: predicted tip uncertainty up to {volume['max']:.2f} mm "
            f"(at {volume['where']}; limit {cal.max_volume_uncertainty_mm:g} mm); {advice}"
        )
    nom = evaluate_params(nominal, counts, targets, station)
    est = evaluate_params(estimated, counts, targets, station)
    if holdout:
        hold, hold_note = _holdout(counts, targets, station, setup, method, seed, polish, loss, result.x,
                                   progress)
    else:
        hold, hold_note = None, "held-out error not requested"
    return CalibrationReport(
        method=method, param_set=param_set, n_poses=len(counts),
        nominal=nominal, estimated=estimated, free=free, identified=identified, std=std,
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
        optimality_gap=result.optimality_gap, fitted=fitted, data_fraction=data_fraction,
        tolerance=tol, volume_uncertainty_mm={"max": volume["max"], "mean": volume["mean"]},
        volume_where=volume["where"], volume_limit_mm=cal.max_volume_uncertainty_mm,
        coverage=cover, coverage_advice=advice, implausible=implausible, on_bound=on_bound,
        weighting=weighting, prior=prior,
        final_cost_unit=cost_unit(weighting, prior),
    )
