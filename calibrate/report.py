"""The result of a calibration: :class:`CalibrationReport` and its JSON form."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibrate.json_safe import json_safe
from calibrate.params import N_PARAMS, PARAM_NAMES, PARAM_UNITS
from calibrate.setups import Placement


def _floats(a) -> list[float]:
    return [float(v) for v in np.asarray(a, dtype=float).ravel()]



def cost_unit(weighting: str, prior: str) -> str:
    """The unit of a fit's cost: ``mm^2`` for the paper's unweighted Eq. 3, else ``chi^2`` (no unit)."""
    return "mm^2" if weighting == "none" and prior == "none" else "chi^2"


def cost_unit_label(unit: str) -> str:
    """The final cost's unit as printed: ``mm²`` for the paper's Eq. 3, ``χ²`` (no unit) for the weighted fit."""
    return "mm²" if unit == "mm^2" else "χ² (dimensionless)"


def cost_in_words(value: float, unit: str, n_poses: int) -> str:
    """The final cost said with its unit and what it means.

    ``mm^2``: the paper's Eq. 3, the sum of squared position errors over the
    poses (with its RMS per pose).  ``chi^2``: each pose's position error
    weighted by the noise the model predicts for it (the joints'
    quantisation carried to the tip, plus the plate's), plus the priors'
    penalty: a number without unit, about 3 per pose when the noise model
    holds.
    """
    if unit == "mm^2":
        rms = (value / max(n_poses, 1)) ** 0.5
        return (f"{value:.4g} mm² (the sum of squared position errors over the {n_poses} poses; "
                f"an RMS of {rms:.3f} mm per pose)")
    return (f"χ² = {value:.4g} (dimensionless: each pose's position error weighted by the noise predicted for "
            f"it, plus the priors' penalty; about {3 * n_poses} expected for {n_poses} poses when the noise "
            "model holds)")

@dataclass(frozen=True)
class CalibrationReport:
    """Everything a calibration found, in :data:`PARAM_NAMES` order, deg and m.

    Residuals are ``target - predicted`` (m).  ``std`` is NaN and the rows
    and columns of ``covariance`` are zero for parameters that were fixed or
    not identified.  ``elapsed_s`` is the wall time of the fit itself
    (without identifiability analysis or cross-validation).  ``final_cost``
    is the fit's cost over the fitted poses, in ``final_cost_unit``: ``mm^2``
    for the paper's Eq. 3, ``chi^2`` (dimensionless) for the weighted fit.
    """

    method: str
    param_set: str
    n_poses: int
    nominal: np.ndarray
    estimated: np.ndarray
    free: np.ndarray
    identified: np.ndarray
    std: np.ndarray
    covariance: np.ndarray
    condition_number: float
    identified_combinations: tuple[str, ...]
    notes: tuple[str, ...]
    residuals_nominal_m: np.ndarray
    residuals_estimated_m: np.ndarray
    rms_nominal_m: np.ndarray
    rms_estimated_m: np.ndarray
    sum_rms_nominal_m: float
    sum_rms_estimated_m: float
    improvement_pct: np.ndarray
    sum_improvement_pct: float
    max_error_nominal_m: float
    max_error_estimated_m: float
    holdout_sum_rms_m: float | None
    holdout_note: str
    iterations: int
    evaluations: int
    elapsed_s: float
    final_cost: float
    history: np.ndarray
    converged: bool
    optimality_gap: float = float("nan")
    fitted: np.ndarray | None = None  # bool (15,): moved by the fit (else held at nominal)
    data_fraction: np.ndarray | None = None  # (15,): 1 - posterior/prior variance
    tolerance: np.ndarray | None = None  # (15,) deg and m: the prior's sigma
    volume_uncertainty_mm: dict | None = None  # {"max", "mean"} 1 sigma; "max_k2": 95 % bound of the worst error
    volume_where: str = ""
    volume_limit_mm: float | None = None
    coverage: dict | None = None  # {"heights_mm", "elbows", "n_poses"}
    coverage_advice: str = ""
    implausible: tuple[str, ...] = ()
    on_bound: tuple[str, ...] = ()
    weighting: str = "none"
    prior: str = "none"
    final_cost_unit: str = "mm^2"
    loss: str = "linear"  # lm's robust loss (the swarms minimise the plain sum of squares)
    n_locations: int | None = None  # distinct (location, elbow) of the poses; repeats count once
    goodness_of_fit: dict | None = None  # calibrate.gof.GoodnessOfFit.to_dict()
    noise: dict | None = None  # calibrate.fit.NoiseEstimate.to_dict(): joint noise beside quantisation
    holdout_residuals_m: np.ndarray | None = None  # (N, 3) each pose's residual when its fold was held out
    placements: tuple[Placement, ...] = ()  # the extra plate setups' placements the fit carried (calibrate.setups)
    encoder_terms: dict | None = None  # calibrate.encoder_model.EncoderTerms.to_dict(): None, none carried
    encoder_selection: dict | None = None  # calibrate.encoder_select.Selection.to_dict(): why those terms
    # the fit's error with the harmonics its poses cannot hold allowed for (calibrate.encoder_select.BoundModel:
    # "covariance" 15x15, "encoder_terms" the carried terms and the unheld ones at 0): None, no term unheld
    bound_model: dict | None = None

    @property
    def improbable(self) -> bool:
        """The residuals are improbable under the noise model (χ² beyond :data:`calibrate.gof.P_IMPROBABLE`)."""
        return bool(self.goodness_of_fit and self.goodness_of_fit.get("improbable"))

    @property
    def encoder(self):
        """The encoder terms the calibration carries (:class:`calibrate.encoder_model.EncoderTerms`),
        or None."""
        from calibrate.encoder_model import EncoderTerms

        return None if not self.encoder_terms else EncoderTerms.from_dict(self.encoder_terms)

    @property
    def bound(self):
        """What the k = 2 bound samples and a verification's prediction over the volume carries
        (:class:`calibrate.encoder_select.BoundModel`): the covariance widened by the harmonics the
        poses cannot hold, with them at 0; None when no term is unheld (then the fit's own)."""
        from calibrate.encoder_select import BoundModel

        return None if not self.bound_model else BoundModel.from_dict(self.bound_model)

    @property
    def covers_volume(self) -> bool:
        """The predicted tip uncertainty over the working volume is under the limit."""
        v = self.volume_uncertainty_mm
        if not v or v.get("max") is None or self.volume_limit_mm is None:
            return False
        return bool(v["max"] <= self.volume_limit_mm)

    def to_dict(self) -> dict:
        """A JSON-able dict (the ``armcal calibrate --json`` object, less the
        storage fields).  ``params`` is the parameter set's name."""
        return {
            "method": self.method,
            "params": self.param_set,
            "n_poses": int(self.n_poses),
            "rms_nominal_m": _floats(self.rms_nominal_m),
            "rms_estimated_m": _floats(self.rms_estimated_m),
            "sum_rms_nominal_m": float(self.sum_rms_nominal_m),
            "sum_rms_estimated_m": float(self.sum_rms_estimated_m),
            "improvement_pct": _floats(self.improvement_pct),
            "sum_improvement_pct": float(self.sum_improvement_pct),
            "max_error_nominal_m": float(self.max_error_nominal_m),
            "max_error_estimated_m": float(self.max_error_estimated_m),
            "holdout_sum_rms_m": None if self.holdout_sum_rms_m is None else float(self.holdout_sum_rms_m),
            "holdout_note": self.holdout_note,
            "iterations": int(self.iterations),
            "evaluations": int(self.evaluations),
            "elapsed_s": float(self.elapsed_s),
            "final_cost": float(self.final_cost),
            "final_cost_unit": self.final_cost_unit,
            "n_locations": None if self.n_locations is None else int(self.n_locations),
            "goodness_of_fit": json_safe(self.goodness_of_fit),
            "noise": json_safe(self.noise),
            "plate_setups": [json_safe(p.to_dict()) for p in self.placements],
            "converged": bool(self.converged),
            "optimality_gap": json_safe(float(self.optimality_gap)),
            "weighting": self.weighting,
            "prior": self.prior,
            "loss": self.loss,
            "volume_uncertainty_mm": None if self.volume_uncertainty_mm is None else {
                "max": json_safe(float(self.volume_uncertainty_mm["max"])), "mean": json_safe(float(self.volume_uncertainty_mm["mean"])),
                "max_k2": json_safe(self.volume_uncertainty_mm.get("max_k2")),
            },
            "volume_where": self.volume_where,
            "volume_limit_mm": None if self.volume_limit_mm is None else float(self.volume_limit_mm),
            "covers_volume": self.covers_volume,
            "coverage": self.coverage,
            "coverage_advice": self.coverage_advice,
            "implausible": list(self.implausible),
            "plausible": not self.implausible,
            "on_bound": list(self.on_bound),
            "condition_number": json_safe(float(self.condition_number)),
            "identified_combinations": list(self.identified_combinations),
            "notes": list(self.notes),
            "parameters": {
                name: {
                    "value": float(self.estimated[i]),
                    "nominal": float(self.nominal[i]),
                    "std": json_safe(float(self.std[i])),
                    "unit": PARAM_UNITS[i],
                    "identified": bool(self.identified[i]),
                    "free": bool(self.free[i]),
                    "fitted": bool(self.identified[i] if self.fitted is None else self.fitted[i]),
                    "data_fraction": None if self.data_fraction is None else float(self.data_fraction[i]),
                    "tolerance": None if self.tolerance is None else float(self.tolerance[i]),
                }
                for i, name in enumerate(PARAM_NAMES)
            },
            "covariance": [_floats(row) for row in self.covariance],
            "encoder_terms": self.encoder_terms,
            "encoder_selection": self.encoder_selection,
            "bound_model": self.bound_model,
        }

    @classmethod
    def from_dict(cls, d: dict) -> CalibrationReport:
        """Re-create a report from :meth:`to_dict` output (e.g. loaded from the
        database).  Residuals and history are not stored there and come back
        empty; ``covariance`` comes back when present (else zeros)."""
        params = d["parameters"]
        missing = [n for n in PARAM_NAMES if n not in params]
        if missing:
            raise ValueError(f"calibration record lacks parameters {missing}")

        def col(key, default=np.nan):
            return np.array([
                default if params[n].get(key) is None else params[n].get(key) for n in PARAM_NAMES
            ], dtype=float)

        identified = np.array([bool(params[n].get("identified", False)) for n in PARAM_NAMES])
        free = np.array([bool(params[n].get("free", params[n].get("identified", False))) for n in PARAM_NAMES])
        cov = np.asarray(d.get("covariance") or np.zeros((N_PARAMS, N_PARAMS)), dtype=float)
        hold = d.get("holdout_sum_rms_m")
        cond = d.get("condition_number")
        return cls(
            method=str(d["method"]), param_set=str(d.get("params", "full")),
            n_poses=int(d.get("n_poses", 0)),
            nominal=col("nominal"), estimated=col("value"), free=free, identified=identified,
            std=col("std"), covariance=cov.reshape(N_PARAMS, N_PARAMS),
            condition_number=float("nan") if cond is None else float(cond),
            identified_combinations=tuple(d.get("identified_combinations", ())),
            notes=tuple(d.get("notes", ())),
            residuals_nominal_m=np.zeros((0, 3)), residuals_estimated_m=np.zeros((0, 3)),
            rms_nominal_m=np.asarray(d.get("rms_nominal_m", [np.nan] * 3), float),
            rms_estimated_m=np.asarray(d.get("rms_estimated_m", [np.nan] * 3), float),
            sum_rms_nominal_m=float(d.get("sum_rms_nominal_m", np.nan)),
            sum_rms_estimated_m=float(d.get("sum_rms_estimated_m", np.nan)),
            improvement_pct=np.asarray(d.get("improvement_pct", [np.nan] * 3), float),
            sum_improvement_pct=float(d.get("sum_improvement_pct", np.nan)),
            max_error_nominal_m=float(d.get("max_error_nominal_m", np.nan)),
            max_error_estimated_m=float(d.get("max_error_estimated_m", np.nan)),
            holdout_sum_rms_m=None if hold is None else float(hold),
            holdout_note=str(d.get("holdout_note", "")),
            iterations=int(d.get("iterations", 0)), evaluations=int(d.get("evaluations", 0)),
            elapsed_s=float(d.get("elapsed_s", 0.0)), final_cost=float(d.get("final_cost", np.nan)),
            history=np.zeros(0), converged=bool(d.get("converged", False)),
            optimality_gap=float("nan") if d.get("optimality_gap") is None else float(d["optimality_gap"]),
            fitted=np.array([bool(params[n].get("fitted", params[n].get("identified", False))) for n in PARAM_NAMES]),
            data_fraction=col("data_fraction", 0.0) if any("data_fraction" in params[n] for n in PARAM_NAMES) else None,
            tolerance=col("tolerance") if any("tolerance" in params[n] for n in PARAM_NAMES) else None,
            volume_uncertainty_mm=d.get("volume_uncertainty_mm"), volume_where=str(d.get("volume_where", "")),
            volume_limit_mm=d.get("volume_limit_mm"), coverage=d.get("coverage"),
            coverage_advice=str(d.get("coverage_advice", "")), implausible=tuple(d.get("implausible", ())),
            on_bound=tuple(d.get("on_bound", ())), weighting=str(d.get("weighting", "none")),
            prior=str(d.get("prior", "none")), final_cost_unit=str(d.get("final_cost_unit", "mm^2")),
            loss=str(d.get("loss") or "linear"),
            n_locations=d.get("n_locations"), goodness_of_fit=d.get("goodness_of_fit"), noise=d.get("noise"),
            placements=tuple(Placement.of_dict(p) for p in d.get("plate_setups", ())),
            encoder_terms=d.get("encoder_terms"), encoder_selection=d.get("encoder_selection"),
            bound_model=d.get("bound_model"),
        )
