"""The calibration API used by the CLI, the nightly job and the report.

``run_calibration`` checks the data, finds what it can identify
(:mod:`calibrate.identify`), fits it with one of :data:`METHODS`, estimates
standard errors, and measures the error before and after, in sample and
cross-validated.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from calibrate.arm import ArmModel, prior_covariance
from calibrate.encoder_model import EncoderProblem, EncoderTerms
from calibrate.encoder_select import (
    BoundModel,
    Gate,
    Selection,
    bound_model,
    describe_unheld,
    extended_bounds,
    select_terms,
    unheld_terms,
)
from calibrate.errors import CalibrationError
from calibrate.gof import (
    GoodnessOfFit,
    PoseTags,
    SessionChecks,
    goodness_of_fit,
    location_groups,
    session_shifts,
)
from calibrate.identify import POOR_CONDITION, Identifiability, analyse
from calibrate.ik import elbow_of
from calibrate.kinematics import encoder_angles_deg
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
    ZERO,
    nominal_vector,
    tolerance_vector,
)
from calibrate.problem import SCALE, Problem
from calibrate.progress import ProgressCallback, report_step
from calibrate.report import CalibrationReport
from calibrate.setups import (
    Placement,
    SetupFacts,
    SetupPlan,
    fitted_placements,
    placed_targets_m,
    plan_setups,
)
from calibrate.solver_base import SolverResult
from calibrate.solvers import CONVERGENCE_TOL, SEARCH_SIGMAS, solve, solve_gauss_newton
from calibrate.station import StationConfig, plate_centre_xy_m
from calibrate.systematic import Residuals, systematic_findings
from calibrate.thermal import describe as describe_thermal
from calibrate.thermal import reference_targets_m
from calibrate.volume import coverage, coverage_advice, volume_uncertainty_mm
from calibrate.worst_case import model_error_mm, worst_tip_error_bound_mm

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


def pose_weights(arm: ArmModel, counts: np.ndarray, tip_sigma_m: float,
                 joint_noise_counts: np.ndarray | None = None, multiplicity: np.ndarray | None = None) -> np.ndarray:
    """(N, 3, 3) whitening matrices (1/mm) of the noise model.

    ``Sigma_k = J_theta (Sigma_q + Sigma_n) J_theta^T + tip_sigma^2 I`` (m^2)
    at each pose (joint quantisation, uniform in each count's bin,
    independent across joints and poses; the joints' measured noise
    ``joint_noise_counts`` (N, 3) or (3,), standard deviations in counts;
    plus the plate and probe), and ``W_k = L_k^-1`` with ``Sigma_k = L_k
    L_k^T`` in mm^2, so that ``|W_k r_k|^2 = r_k^T Sigma_k^-1 r_k``.  A pose
    whose location was taken ``m`` times (``multiplicity``) is weighted by
    ``1/sqrt(m)``: its copies together count as one location (the same
    counts carry the same quantisation error, so copies are not independent).
    """
    jac = arm.jacobian(counts)
    cov = arm.quantisation_covariance_m2(jac=jac)
    if joint_noise_counts is not None:
        step_deg = 360.0 / arm.counts_per_turn
        var = (np.broadcast_to(np.asarray(joint_noise_counts, float), (len(jac), 3)) * step_deg) ** 2
        jt = jac[:, :, ZERO]
        cov = cov + np.einsum("nij,nj,nkj->nik", jt, var, jt)
    cov = cov + (tip_sigma_m**2) * np.eye(3)
    chol = np.linalg.cholesky(cov * 1e6)
    w = np.linalg.inv(chol)
    if multiplicity is not None:
        w = w / np.sqrt(np.asarray(multiplicity, float))[:, None, None]
    return w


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
    plate_setups: tuple[SetupPlan, ...] = ()  # each extra plate setup: carried or not, and why


def _setup(counts, targets, station, options: FitOptions, joint_noise=None, multiplicity=None,
           tags: PoseTags | None = None) -> _Setup:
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
        weights = pose_weights(ArmModel.of(nominal, station), counts, station.calibration.tip_sigma_m,
                               joint_noise, multiplicity)
    tol_x = tolerance_vector(station)[idx] * SCALE[idx]
    problem = Problem(counts, targets, nominal, idx, signs, cpt, weights,
                      tol_x if options.prior == "tolerances" else None)
    x0 = problem.x_of(nominal)
    problem, plans = _with_plate_setups(problem, station, tags or PoseTags())
    return _Setup(problem, ident, (x0 - SEARCH_SIGMAS * tol_x, x0 + SEARCH_SIGMAS * tol_x), plans)


def _with_plate_setups(problem: Problem, station: StationConfig, tags: PoseTags) -> tuple[Problem, tuple]:
    """The problem with the extra plate setups' placements it can identify (:mod:`calibrate.setups`)."""
    n = problem.n_poses
    cx, cy = plate_centre_xy_m(station.plate)
    facts = SetupFacts(tags.column("plate_setups", n), tags.column("holes", n), problem.targets_m * 1e3,
                       (cx * 1e3, cy * 1e3), problem.weights)
    terms, plans = plan_setups(facts, problem.jacobian_mm(problem.x_of(problem.base)), problem.prior_sigma)
    return (problem if terms is None else dataclasses.replace(problem, setups=terms)), plans


def _reweighted(setup: _Setup, problem: Problem) -> _Setup:
    """The same setup with another problem (the same poses, other weights)."""
    return _Setup(problem, setup.ident, setup.bounds, setup.plate_setups)


def _solve(setup: _Setup, problem: Problem, options: FitOptions, rng, callback=None, x0=None):
    settings: dict = {"loss": options.loss} if options.method == "lm" else {}
    if x0 is not None:
        settings["x0"] = x0
    return solve(options.method, problem, rng, bounds=setup.bounds, callback=callback, polish=options.polish,
                 **settings)


def _covariance(problem: Problem, x: np.ndarray, multiplicity: np.ndarray | None = None,
                loss: str = "linear", f_scale: float = 1.0):
    """Parameter covariance (deg and m, 15x15) of the fit, the scaled
    Jacobian's condition number and the covariance in x units (k x k).

    * Eq. 3 (no weights, no prior): ``s^2 (J^T J)^-1`` with ``s^2 = SSR /
      (3N - k)``;
    * whitened residuals (and prior rows): ``(J^T J)^-1``, the posterior
      covariance, inflated by the residuals' variance per degree of freedom
      (coordinates beyond 5 robust sigmas left out) when they are larger
      than the noise model says (never shrunk);
    * a robust ``loss`` (``f_scale`` its soft threshold): Huber's sandwich
      (:func:`_robust_sandwich`), since the loss does not weigh every row
      as ``(J^T J)^-1`` assumes; for the linear loss it is the line above.
    """
    r_mm = problem.residuals_mm(x)
    k = len(x)  # the 15 parameters' free ones, then any encoder terms' coefficients
    # each coordinate's share of a location (copies of one location count once)
    share = np.ones(r_mm.size) if multiplicity is None else np.repeat(1.0 / np.asarray(multiplicity, float), 3)
    dof = float(share.sum()) - k - (0 if problem.setups is None else problem.setups.n_terms)
    cov15 = np.zeros((N_PARAMS, N_PARAMS))
    # separability of the 15 parameters' tip directions, whatever the weights (and the encoder terms)
    data_jac = problem.jacobian_mm(x)[:, : len(problem.free_idx)]
    norms = np.linalg.norm(data_jac, axis=0)
    sv = np.linalg.svd(data_jac / np.where(norms > 0, norms, 1.0), compute_uv=False)
    cond = float(sv[0] / sv[-1]) if len(sv) and sv[-1] > 0 else float("inf")
    if k == 0:
        return cov15, cond, np.zeros((0, 0))
    r = problem.residuals(x)[: r_mm.size]
    weighted = not (problem.weights is None and problem.prior_sigma is None)
    if dof <= 0 and problem.prior_sigma is None:
        return cov15, cond, np.full((k, k), np.nan)
    if loss != "linear":
        cov_x = _robust_sandwich(problem, x, loss, f_scale, dof, weighted)
    else:
        if not weighted:
            s2 = float(r @ r) / dof
        else:
            # the noise model's scale, checked against the residuals: their
            # variance per degree of freedom without the coordinates beyond 5
            # robust sigmas (so that one outlier does not inflate every standard
            # error); it only ever widens the covariance
            s2 = 1.0
            if dof > 0:
                rn = r / np.sqrt(share)  # each coordinate at full weight, for the robust scale
                sigma = max(MAD_TO_SIGMA * float(np.median(np.abs(rn))), 1.0)
                inlier = np.abs(rn) <= 5.0 * sigma
                s2 = max(1.0, float(np.sum(r[inlier] ** 2))
                         / max(dof * float(share[inlier].sum()) / float(share.sum()), 1.0))
        jtj, _, _ = problem.normal_equations(x)  # J^T J of the objective, prior rows included
        cov_x = s2 * np.linalg.pinv(jtj)
    idx = problem.free_idx
    cov15[np.ix_(idx, idx)] = cov_x[: len(idx), : len(idx)] / np.outer(SCALE[idx], SCALE[idx])
    return cov15, cond, cov_x


#: Gauss-Hermite nodes and weights for expectations over the standard normal
_HERMITE = np.polynomial.hermite_e.hermegauss(80)


def _robust_sandwich(problem: Problem, x: np.ndarray, loss: str, f_scale: float, dof: float,
                     weighted: bool) -> np.ndarray:
    """Covariance (x units) of a robust fit: Huber's sandwich ``lambda H^-1 (J^T J) H^-1``.

    A robust loss solves ``sum psi(r_i) J_i = 0``, not the normal
    equations: a row's information is the slope ``psi'(r_i)`` of its
    influence, and its noise enters as ``psi(r_i)``
    (:func:`calibrate.solver_base.loss_derivatives`).  With ``H = J^T
    diag(psi') J`` (prior rows included: the loss applies to them too) and
    ``lambda = sum psi(r_i)^2 / dof`` over the data rows, the covariance is
    ``lambda H^-1 (J^T J) H^-1`` (the third of Huber's estimates, Robust
    Statistics, 1981; statsmodels' RLM ``H3``; without its factor ``1/K``,
    ``K >= 1`` and ``1 + O(k/N)``: leaving it out never narrows).  A pose the loss sets aside (``psi' ~ 0``) then
    carries no information, where ``(J^T J)^-1`` counted it in full.  For
    the linear loss (``psi = r``, ``psi' = 1``) it is ``s^2 (J^T J)^-1``.
    With whitened residuals ``lambda`` is never below what the noise model
    expects, ``E[psi(e)^2]`` for ``e ~ N(0, 1)`` (the covariance is never
    shrunk below the noise model's).
    """
    from calibrate.solver_base import loss_derivatives

    n_data = 3 * problem.n_poses
    rows = problem.residuals(x)
    jac = problem.jacobian(x)
    _, psi, dpsi = loss_derivatives(rows, loss, f_scale)
    lam = float(np.sum(psi[:n_data] ** 2)) / dof if dof > 0 else 0.0
    if weighted:
        nodes, w = _HERMITE
        expected = float(np.sum(w * loss_derivatives(nodes, loss, f_scale)[1] ** 2) / np.sum(w))
        lam = max(lam, expected)
    bread = np.linalg.pinv(jac.T @ (dpsi[:, None] * jac))
    cov = lam * bread @ (jac.T @ jac) @ bread
    return 0.5 * (cov + cov.T)


def _holdout(counts, targets, station, setup: _Setup, options: FitOptions, x_full, groups=None, progress=None):
    """Cross-validated ΣRMS, its note and the held-out residuals (N, 3, m): each fold refitted
    with the same options (method, parameter subset, weights and prior), warm-started from the
    full fit.  Folds hold whole locations (``groups``): no copy of a test pose is trained on.
    ``progress`` is told each fold done."""
    seed, method = options.seed, options.method
    folds = cv_folds(len(counts), np.random.default_rng([seed, 1]), groups=groups)
    if folds is None:
        n_loc = len(counts) if groups is None else len(np.unique(groups))
        if n_loc == len(counts):
            return None, f"too few poses for a held-out error ({len(counts)}; at least {MIN_POSES_HOLDOUT} needed)", None
        return None, (f"too few distinct locations for a held-out error ({n_loc} locations for {len(counts)} "
                      f"poses; at least {MIN_POSES_HOLDOUT} needed)"), None
    held = np.empty_like(targets)
    for i, test in enumerate(folds):
        sub = setup.problem.without(test)
        if method == "lm" and options.loss == "linear":  # the same least-squares minimum, from the warm start
            res = solve_gauss_newton(sub, x_full)
        else:
            res = _solve(setup, sub, options, np.random.default_rng([seed, 2, i]), x0=x_full)
        est = sub.params_of(res.x)
        terms = sub.terms_at(res.x) if isinstance(sub, EncoderProblem) else None  # the fold's encoder terms
        held[test] = _placed_for(setup.problem, sub, res.x, test) - ArmModel.of(est, station, terms).tip_m(counts[test])
        report_step(progress, "cross-validation", i + 1, len(folds), "folds")
    n_loc = len(counts) if groups is None else len(np.unique(groups))
    kind = f"{len(folds)}-fold"
    if len(folds) == n_loc:
        kind = "leave-one-out" if n_loc == len(counts) else "leave-one-location-out"
    grouped = "" if n_loc == len(counts) else f" (folds by location: {n_loc} locations for {len(counts)} poses)"
    return sum_rms_m(rms_per_axis_m(held)), f"{kind} cross-validation{grouped}, refitting with {method}", held


def _placed_for(problem: Problem, fold: Problem, x: np.ndarray, test: np.ndarray) -> np.ndarray:
    """(n, 3) m the held-out poses' holes where the fold's fit ``x`` puts their plate setups."""
    if problem.setups is None or fold.setups is None:
        return problem.targets_m[test]
    plain = dataclasses.replace(fold, setups=None)
    values = fold.setups.placement(plain.residuals_mm(x).reshape(-1, 3), fold.weights)
    return problem.targets_m[test] + problem.setups.subset(test).displacement_mm(values) * 1e-3


@dataclass(frozen=True)
class NoiseEstimate:
    """The joints' noise beside their quantisation (standard deviations, counts) and where it came from."""

    joint_counts: np.ndarray  # (3,) pooled over the poses
    source: str  # "spreads" (measured while the arm settled) or "chi2" (what the residuals show)
    quantisation_counts: float = 1.0 / np.sqrt(12.0)

    @classmethod
    def of(cls, noise_counts: np.ndarray, station: StationConfig, source: str) -> NoiseEstimate:
        n = np.asarray(noise_counts, float).reshape(-1, 3)
        return cls(np.sqrt(np.mean(n * n, axis=0)), source)

    @property
    def above_quantisation(self) -> bool:
        """Noise that matters: more than half the quantisation's standard deviation on some joint."""
        return bool(np.max(self.joint_counts) > 0.5 * self.quantisation_counts)

    def describe(self) -> str:
        how = ("measured from the poses' count spreads while the arm settled" if self.source == "spreads"
               else "estimated from the residuals' χ² (no count spreads stored)")
        joints = ", ".join(f"{v:.2f}" for v in self.joint_counts)
        return (f"joint noise {joints} counts (joints 1-3, 1 sigma; {how}) beside the quantisation's "
                f"{self.quantisation_counts:.2f}: the fit is weighted with it and its ± widened accordingly")

    def to_dict(self) -> dict:
        return {"joint_counts": [float(v) for v in self.joint_counts], "source": self.source,
                "quantisation_counts": self.quantisation_counts, "above_quantisation": self.above_quantisation}


def joint_noise_from_spreads(sd_counts: np.ndarray) -> np.ndarray | None:
    """Per-pose joint noise (N, 3), counts, from the readings' standard deviations while each pose
    settled; a pose without them takes the pooled value of the others.  None when no pose has them."""
    sd = np.asarray(sd_counts, float).reshape(-1, 3)
    have = np.all(np.isfinite(sd), axis=1)
    if not have.any():
        return None
    pooled = np.sqrt(np.mean(sd[have] ** 2, axis=0))
    return np.where(have[:, None], sd, pooled[None, :])


#: a robust fit's χ² leaves out the poses beyond this many robust sigmas, as long as they are
#: at most :data:`ROBUST_MAX_LEFT_OUT` of the poses (beyond that the loss cannot tell which are right)
ROBUST_K_SIGMA = 5.0
ROBUST_MAX_LEFT_OUT = 0.2


@dataclass(frozen=True)
class _Judged:
    """What a fit's residuals are judged with: each pose's multiplicity, tags and counts, the
    station, the joints' noise (None: quantisation only) and the parameters held that the fit
    would otherwise move."""

    mult: np.ndarray
    tags: PoseTags
    station: StationConfig
    counts: np.ndarray
    noise: NoiseEstimate | None
    held: tuple[str, ...] = ()

    def subset(self, keep: np.ndarray) -> _Judged:
        """The same for the poses ``keep`` (bool, (N,))."""
        return _Judged(self.mult[keep], self.tags.subset(np.flatnonzero(keep).tolist()), self.station,
                       self.counts[keep], self.noise, self.held)


def _fit_quality(problem: Problem, x: np.ndarray, judged: _Judged, robust: bool = False):
    """χ² of the fit's whitened residuals, per group, with the session checks (:mod:`calibrate.gof`).

    A robust fit is judged on the poses its loss keeps (within
    :data:`ROBUST_K_SIGMA` robust sigmas), unless it leaves out more than
    :data:`ROBUST_MAX_LEFT_OUT` of them."""
    mult, tags, station, counts, noise, held = (judged.mult, judged.tags, judged.station, judged.counts,
                                                judged.noise, judged.held)
    r = problem.residuals(x)
    if robust:
        norms = np.linalg.norm(r[: 3 * problem.n_poses].reshape(-1, 3) * np.sqrt(mult)[:, None], axis=1)
        keep = norms <= ROBUST_K_SIGMA * max(MAD_TO_SIGMA * float(np.median(norms)), np.sqrt(3.0))
        if 0 < (~keep).sum() <= ROBUST_MAX_LEFT_OUT * len(keep):
            return _fit_quality(problem.subset(keep), x, judged.subset(keep))
    r = problem.residuals(x)
    jac = problem.jacobian(x)
    n3 = 3 * problem.n_poses
    jtj_total = jac.T @ jac
    jtj_data = jac[:n3].T @ jac[:n3]
    p_eff = float(np.trace(np.linalg.lstsq(jtj_total, jtj_data, rcond=None)[0])) if jac.shape[1] else 0.0
    if problem.setups is not None:  # the placements: fitted too, each term fully determined
        cols = problem.setups.whitened(problem.weights)
        jac = np.hstack([jac, np.vstack([cols, np.zeros((len(r) - n3, cols.shape[1]))])])
        p_eff += problem.setups.n_terms
    arm_jac = ArmModel.of(problem.params_of(x), station).jacobian(counts)
    probe = arm_jac[:, :, INDEX["a3"]] * 1.0  # m/m = mm/mm
    sessions = tags.column("sessions", len(counts))
    weights = problem.weights if problem.weights is not None else np.broadcast_to(np.eye(3), (len(counts), 3, 3))
    shifts = session_shifts(jac, r, weights, probe, sessions)
    signs, cpt = _enc(station)
    cx, cy = plate_centre_xy_m(station.plate)
    residuals = Residuals(
        q=np.linalg.qr(jac)[0], r=r, weights=weights, joint_dir_mm=arm_jac[:, :, ZERO] * 1e3,
        encoder_deg=encoder_angles_deg(counts, signs, cpt), signs=signs, probe_dir=probe,
        targets_mm=problem.targets_m * 1e3, plate_centre_mm=(cx * 1e3, cy * 1e3), sessions=sessions,
        pose_ids=tags.column("pose_ids", len(counts)))
    words = ("the joints' quantisation and their measured noise" if noise is not None
             else "the joints' quantisation")
    zeros_free = bool(np.all(np.isin(np.arange(N_PARAMS)[ZERO], problem.free_idx)))
    checks = SessionChecks(tuple(shifts), systematic_findings(residuals, encoder=zeros_free))
    return goodness_of_fit(r[:n3], mult, p_eff, tags, checks=checks,
                           plate_heights_mm=station.plate.heights_mm, joint_noise=words, held=held)


def _noise_from_chi2(problem: Problem, x: np.ndarray, station: StationConfig, counts: np.ndarray,
                     mult: np.ndarray, dof: float) -> float:
    """The joint noise (counts, 1 sigma, every joint alike) at which the fit's χ² equals its dof."""
    arm = ArmModel.of(problem.base, station)
    r3 = problem.residuals_mm(x).reshape(-1, 3)

    def chi2(sigma: float) -> float:
        w = pose_weights(arm, counts, station.calibration.tip_sigma_m, np.full(3, sigma), mult)
        rw = np.einsum("nij,nj->ni", w, r3)
        return float(np.sum(rw * rw))

    lo, hi = 0.0, 1.0
    while chi2(hi) > dof and hi < 1e3:
        lo, hi = hi, 2.0 * hi
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if chi2(mid) > dof else (lo, mid)
    return hi


def _refit(setup: _Setup, problem: Problem, options: FitOptions, previous):
    """The fit again from ``previous`` with new weights (the noise estimated from χ²)."""
    if options.method == "lm" and options.loss == "linear":
        res = solve_gauss_newton(problem, previous.x)
        return dataclasses.replace(res, history=np.concatenate([previous.history, res.history]),
                                   iterations=previous.iterations + res.iterations,
                                   evaluations=previous.evaluations + res.evaluations,
                                   elapsed_s=previous.elapsed_s + res.elapsed_s)
    return _solve(setup, problem, options, np.random.default_rng([options.seed, 3]), x0=previous.x)


@dataclass(frozen=True)
class _Locations:
    """Where the poses are: each pose's location, how often each was taken, and the tags."""

    groups: np.ndarray  # (N,) location index of each pose
    multiplicity: np.ndarray  # (N,) how many poses share its location
    tags: PoseTags

    @property
    def n(self) -> int:
        return int(self.groups.max()) + 1


@dataclass(frozen=True)
class _Fit:
    """The solver's result, what the data determined of it and how well it fits."""

    setup: _Setup  # the one the result was solved in (reweighted by the noise the residuals show)
    result: SolverResult
    estimated: np.ndarray  # (15,) deg and m
    covariance: np.ndarray  # (15, 15) deg and m
    condition_number: float
    fitted: np.ndarray  # (15,) bool: moved by the fit
    identified: np.ndarray  # (15,) bool: determined by the data, not the prior
    data_fraction: np.ndarray  # (15,)
    std: np.ndarray  # (15,) deg and m; NaN where not fitted
    noise: NoiseEstimate | None
    gof: GoodnessOfFit | None
    placements: tuple[Placement, ...] = ()  # the extra plate setups' placements it carried
    encoder: EncoderTerms | None = None  # the encoder terms carried (None: none)
    selection: Selection | None = None  # why those (calibrate.encoder_select)
    bound: BoundModel | None = None  # the k = 2 bound's model: the unheld terms allowed for (None: none)


@dataclass(frozen=True)
class _Assessment:
    """What a person must know of a fit: notes, plausibility, the volume it covers."""

    notes: tuple[str, ...]
    implausible: tuple[str, ...]
    on_bound: tuple[str, ...]
    volume: dict
    coverage: dict
    coverage_advice: str


def run_calibration(counts, targets_m, station: StationConfig, options: FitOptions | None = None,
                    callback=None, tags: PoseTags | None = None,
                    joint_noise_counts: np.ndarray | None = None,
                    progress: ProgressCallback | None = None) -> CalibrationReport:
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
    tags : calibrate.gof.PoseTags, optional
        Session, height, elbow (and hole, probe) of each pose: the χ² per
        group, the session checks and the locations (an untagged pose's
        location is its target and the elbow its counts give).
    joint_noise_counts : array_like, shape (N, 3) or (3,), optional
        The joints' measured noise (standard deviations, counts) beside
        their quantisation, e.g. from each pose's count spread while the arm
        settled (:func:`joint_noise_from_spreads`); without it the noise is
        estimated from χ² when the residuals show more than quantisation.
    progress : callable(Step), optional
        Told each cross-validation fold done (stage ``cross-validation``,
        fold k of K).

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
    tags = tags or PoseTags()
    # the lengths at the reference temperature: each pose's target as the reference arm would read it
    targets = reference_targets_m(counts, targets, tags.column("temperatures_c", len(counts)), station)
    where = _locations(counts, targets, station, tags)
    measured_noise = None if joint_noise_counts is None else np.asarray(joint_noise_counts, float)
    setup = _setup(counts, targets, station, options, measured_noise, where.multiplicity, tags)
    fit = _fit(setup, counts, station, options, where, measured_noise, callback)
    assessment = _assess(fit, counts, targets, station, options, where)
    if options.holdout:
        holdout = _holdout(counts, targets, station, fit.setup, options, fit.result.x,
                           where.groups if where.n < len(counts) else None, progress)
    else:
        holdout = (None, "held-out error not requested", None)
    return _report(fit, assessment, holdout, counts, targets, station, options, where)


def _locations(counts, targets, station: StationConfig, tags: PoseTags) -> _Locations:
    """Each pose's location (target and elbow; an untagged elbow from the nominal arm's angles)."""
    elbows = tags.column("elbows", len(counts))
    if any(e is None for e in elbows):
        guessed = np.atleast_1d(elbow_of(ArmModel.of(nominal_vector(station), station).angles_deg(counts)))
        elbows = [g if e is None else e for e, g in zip(elbows, guessed.tolist())]
    groups, n_locations = location_groups(targets, elbows)
    mult = np.bincount(groups, minlength=n_locations)[groups]
    return _Locations(groups, mult, tags)


def _fit(setup: _Setup, counts, station: StationConfig, options: FitOptions, where: _Locations,
         measured_noise: np.ndarray | None, callback) -> _Fit:
    """Solve; judge the fit's χ² (refitting with the noise the residuals show when it is
    the noise and none was measured); find the covariance and what the data determined."""
    mult = where.multiplicity
    result = _solve(setup, setup.problem, options, np.random.default_rng(options.seed), callback)
    noise = NoiseEstimate.of(measured_noise, station, "spreads") if measured_noise is not None else None
    held = tuple(n for n, f in zip(PARAM_NAMES, options.free) if not f and n not in ("alpha3", "d3", "de"))
    judged = _Judged(mult, where.tags, station, counts, noise, held)
    gof = None
    if options.weighting == "joint":
        gof = _fit_quality(setup.problem, result.x, judged, robust=options.robust)
    setup, result, selection = _with_encoder_terms(setup, result, options, where,
                                                   gof.cause if gof is not None and gof.fails else "")
    problem, ident = setup.problem, setup.ident
    if gof is not None:
        if isinstance(problem, EncoderProblem) and problem.terms:  # judged again, with the terms
            gof = _fit_quality(problem, result.x, judged, robust=options.robust)
        if gof.improbable and gof.cause == "noise" and measured_noise is None:
            # the noise the residuals show, weighted in and the ± widened; the fit stays improbable
            # under the noise model it was judged by (the noise is not measured)
            sigma_n = _noise_from_chi2(problem, result.x, station, counts, mult, gof.dof)
            noise = NoiseEstimate.of(np.full(3, sigma_n), station, "chi2")
            problem = dataclasses.replace(problem, weights=pose_weights(
                ArmModel.of(nominal_vector(station), station), counts, station.calibration.tip_sigma_m,
                np.full(3, sigma_n), mult))
            setup = _reweighted(setup, problem)
            result = _refit(setup, problem, options, result)
    cov15, cond, cov_x = _covariance(problem, result.x, mult, options.loss if options.method == "lm" else "linear",
                                     result.f_scale)
    fitted = ident.identified.copy()
    idx = problem.free_idx
    data_fraction = _data_fraction(cov_x[: len(idx), : len(idx)], idx, station, options)
    identified = fitted & (data_fraction >= IDENTIFIED_FRACTION) if options.prior == "tolerances" else fitted.copy()
    std = np.where(fitted, np.sqrt(np.maximum(np.diag(cov15), 0.0)), np.nan)
    if 3 * where.n - len(idx) <= 0 and options.prior == "none":
        std = np.full(N_PARAMS, np.nan)  # no degrees of freedom left
    placed = fitted_placements(problem, result.x, cov_x, where.tags.column("plate_setups", problem.n_poses))
    encoder, bound = None, None
    if isinstance(problem, EncoderProblem):
        encoder = problem.encoder_terms(result.x, cov_x) if problem.terms else None
        bound = bound_model(problem, result.x, cov_x, unheld_terms(selection))
    return _Fit(setup, result, problem.params_of(result.x), cov15, cond, fitted, identified, data_fraction, std,
                noise, gof, placements=placed, encoder=encoder, selection=selection, bound=bound)


def _data_fraction(cov_x: np.ndarray, idx: np.ndarray, station: StationConfig, options: FitOptions) -> np.ndarray:
    """(15,) each fitted parameter's ``1 - posterior / prior variance`` (1 without a prior)."""
    out = np.zeros(N_PARAMS)
    if options.prior == "tolerances" and len(idx):
        prior_var = (tolerance_vector(station)[idx] * SCALE[idx]) ** 2
        out[idx] = np.clip(1.0 - np.diag(cov_x) / prior_var, 0.0, 1.0)
    else:
        out[idx] = 1.0
    return out


def _with_encoder_terms(setup: _Setup, result: SolverResult, options: FitOptions, where: _Locations,
                        named: str) -> tuple[_Setup, SolverResult, Selection]:
    """The setup and fit with the encoder terms the poses hold (:mod:`calibrate.encoder_select`);
    ``named`` the cause the goodness of fit names without them ("" none)."""

    def refit(problem: EncoderProblem, x0: np.ndarray) -> SolverResult:
        bigger = dataclasses.replace(setup, problem=problem, bounds=extended_bounds(setup.bounds, problem.n_coefficients))
        return _solve(bigger, problem, options, np.random.default_rng(options.seed), x0=x0)

    gate = Gate(where.n, options.method, options.weighting, options.encoder_terms, named)
    problem, result, selection = select_terms(setup.problem, result, gate, refit)
    bigger = dataclasses.replace(setup, problem=problem, bounds=extended_bounds(setup.bounds, problem.n_coefficients))
    return bigger, result, selection


def _assess(fit: _Fit, counts, targets, station: StationConfig, options: FitOptions,
            where: _Locations) -> _Assessment:
    """The notes a person reads: repeats, noise, χ², weakly determined, held or bounded
    parameters, convergence, plausibility and the working volume."""
    cal = station.calibration
    method, result, idx, noise = options.method, fit.result, fit.setup.problem.free_idx, fit.noise
    notes = list(fit.setup.ident.notes)
    notes += [p.why for p in fit.setup.plate_setups] + [p.words() for p in fit.placements]
    if where.n < len(counts):
        notes.append(f"{len(counts)} poses at {where.n} distinct locations ({len(counts) - where.n} repeats): "
                     "copies of a location count once in the fit, its uncertainty and its cross-validation")
    if noise is not None and noise.above_quantisation:
        notes.append(noise.describe())
    if fit.encoder is not None:
        notes.append(fit.encoder.describe())
    if fit.selection is not None and describe_unheld(fit.selection):
        notes.append(describe_unheld(fit.selection))
    heat = describe_thermal(where.tags.column("temperatures_c", len(counts)), station)
    if heat:
        notes.append(heat)
    if fit.gof is not None and fit.gof.fails:
        notes.append(fit.gof.advice)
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
    if 3 * where.n - len(idx) <= 0 and options.prior == "none":
        notes.append("no degrees of freedom left: standard errors cannot be estimated")
    on_bound = tuple(PARAM_NAMES[idx[i]] for i in result.on_bound if i < len(idx))
    if on_bound:
        notes.append(f"{method} stopped on the search bound of {', '.join(on_bound)} "
                     f"({SEARCH_SIGMAS:g} tolerances from nominal)")
    if not result.converged:
        notes.append(
            f"not converged: a Gauss-Newton step would still lower the cost by "
            f"{result.optimality_gap * 100:.3g} % (tolerance {CONVERGENCE_TOL * 100:g} %)"
            + ("; finishing it with lm (a polish) makes it converge" if method != "lm" else "")
        )
    deviation = np.abs(fit.estimated - nominal_vector(station)) / tolerance_vector(station)
    implausible = tuple(n for n, dev, f in zip(PARAM_NAMES, deviation, fit.fitted)
                        if f and dev > cal.plausible_sigmas)
    if implausible:
        notes.append(
            "implausible estimates: " + ", ".join(
                f"{n} {deviation[INDEX[n]]:.1f} tolerances from nominal" for n in implausible)
            + f" (more than {cal.plausible_sigmas:g}): not an improvement, whatever the residuals say"
        )
    volume = volume_uncertainty_mm(fit.estimated, fit.covariance, station, fit.encoder)
    cover = coverage(targets, ArmModel.of(fit.estimated, station).angles_deg(counts), station)
    cover["n_locations"] = where.n
    advice = ""
    if not np.isfinite(volume["max"]) or volume["max"] > cal.max_volume_uncertainty_mm:
        advice = coverage_advice(cover, station, noise.describe() if noise is not None and noise.above_quantisation
                                 else "")
        notes.append(
            f"the working volume is not covered: predicted tip uncertainty up to {volume['max']:.2f} mm "
            f"(at {volume['where']}; limit {cal.max_volume_uncertainty_mm:g} mm); {advice}"
        )
    return _Assessment(tuple(notes), implausible, on_bound, volume, cover, advice)


def _report(fit: _Fit, assessment: _Assessment, holdout: tuple[float | None, str, np.ndarray | None], counts,
            targets,
            station: StationConfig, options: FitOptions, where: _Locations) -> CalibrationReport:
    """The fit, its assessment and its errors before and after, as one report."""
    nominal = nominal_vector(station)
    nom = evaluate_params(nominal, counts, targets, station)
    # the fit's own residuals: against the holes where its plate setups' placements put them
    est = evaluate_params(fit.estimated, counts, placed_targets_m(fit.setup.problem, fit.result.x), station, fit.encoder)
    result, volume = fit.result, assessment.volume
    return CalibrationReport(
        method=options.method, param_set=options.param_set_name, n_poses=len(counts),
        nominal=nominal, estimated=fit.estimated, free=options.free, identified=fit.identified, std=fit.std,
        covariance=fit.covariance, condition_number=fit.condition_number,
        identified_combinations=fit.setup.ident.combinations, notes=assessment.notes,
        residuals_nominal_m=nom["residuals_m"], residuals_estimated_m=est["residuals_m"],
        rms_nominal_m=nom["rms_m"], rms_estimated_m=est["rms_m"],
        sum_rms_nominal_m=nom["sum_rms_m"], sum_rms_estimated_m=est["sum_rms_m"],
        improvement_pct=improvement_pct(nom["rms_m"], est["rms_m"]),
        sum_improvement_pct=float(improvement_pct(nom["sum_rms_m"], est["sum_rms_m"])),
        max_error_nominal_m=nom["max_error_m"], max_error_estimated_m=est["max_error_m"],
        holdout_sum_rms_m=holdout[0], holdout_note=holdout[1], holdout_residuals_m=holdout[2],
        iterations=result.iterations, evaluations=result.evaluations, elapsed_s=result.elapsed_s,
        final_cost=result.cost, history=result.history, converged=result.converged,
        optimality_gap=result.optimality_gap, fitted=fit.fitted, data_fraction=fit.data_fraction,
        tolerance=tolerance_vector(station),
        volume_uncertainty_mm={"max": volume["max"], "mean": volume["mean"],
                               "max_k2": _k2_bound_mm(fit, station)},
        volume_where=volume["where"], volume_limit_mm=station.calibration.max_volume_uncertainty_mm,
        coverage=assessment.coverage, coverage_advice=assessment.coverage_advice,
        implausible=assessment.implausible, on_bound=assessment.on_bound,
        weighting=options.weighting, prior=options.prior, loss=options.loss,
        final_cost_unit=options.cost_unit,
        n_locations=where.n,
        goodness_of_fit=None if fit.gof is None else fit.gof.to_dict(),
        noise=None if fit.noise is None else fit.noise.to_dict(),
        placements=fit.placements,
        encoder_terms=None if fit.encoder is None else fit.encoder.to_dict(),
        encoder_selection=None if fit.selection is None else fit.selection.to_dict(),
        bound_model=None if fit.bound is None else fit.bound.to_dict(),
    )


def _k2_bound_mm(fit: _Fit, station: StationConfig) -> float:
    """The k = 2 bound of the worst tip error over the volume: the fit's covariance and encoder
    terms (with the unheld terms allowed for), plus what the targeted tests leave unmodelled."""
    cov, encoder = (fit.covariance, fit.encoder) if fit.bound is None else (fit.bound.covariance15, fit.bound.encoder)
    return (worst_tip_error_bound_mm(fit.estimated, cov, station, encoder=encoder)
            + model_error_mm(() if fit.gof is None else fit.gof.findings, station))
