"""One reading's counts as a measurement: the tip and its uncertainty (``armcal measure``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from calibrate.json_safe import json_safe


@dataclass(frozen=True)
class Measurement:
    """One reading as a measurement: the tip and its 1-sigma (k = 1) uncertainty per axis, from
    the calibration's covariance and the quantisation; a stale reading's has its counts and age
    and no position."""

    counts: tuple[int, ...]
    calibration: str  # which model: "nominal", "calibration 7"
    tip_m: tuple[float, ...] | None = None
    sigma_m: tuple[float, ...] | None = None  # the total per axis
    sigma_calibration_m: list | None = None  # the calibration's share per axis (None where not finite)
    sigma_quantisation_m: tuple[float, ...] | None = None
    covariance_source: str | None = None
    age_s: float | None = None  # how old the reading was when measured
    stale: bool = False
    fresh_limit_s: float | None = None

    def to_dict(self) -> dict[str, Any]:
        """The document ``armcal measure --json`` prints (after its ``format``)."""
        if self.stale:
            return {"stale": True, "age_s": self.age_s, "fresh_limit_s": self.fresh_limit_s,
                    "counts": list(self.counts), "tip_m": None, "sigma_m": None,
                    "ux_m": None, "uy_m": None, "uz_m": None, "calibration": self.calibration}
        return {
            "counts": list(self.counts), "tip_m": _listed(self.tip_m), "sigma_m": _listed(self.sigma_m),
            "sigma_calibration_m": self.sigma_calibration_m, "sigma_quantisation_m": _listed(self.sigma_quantisation_m),
            "covariance_source": self.covariance_source, "calibration": self.calibration,
            "age_s": self.age_s, "stale": False, "fresh_limit_s": self.fresh_limit_s,
        }


def _listed(v: tuple[float, ...] | None) -> list[float] | None:
    return None if v is None else list(v)


def measurement(counts, params15, cov, station, label: str, encoder=None) -> Measurement:
    """Tip position and its 1-sigma (k = 1) uncertainty per axis for one reading's counts.

    The calibration's share is the parameter covariance ``cov`` (deg and m,
    15x15) carried to the tip; ``None`` means the nominal arm, whose
    covariance is the prior (the station's tolerances), so the ± covers the
    nominal arm's real error.  The quantisation share is a count's uniform
    error (the shaft anywhere in the bin, sigma = count/sqrt(12)) carried
    through the joint Jacobian.  ``encoder`` the calibration's encoder terms
    (:class:`calibrate.encoder_model.EncoderTerms`, None: none): each joint angle read is
    corrected by them, and their uncertainty is in the calibration's share.  They add in quadrature; ``sigma_m`` is the total per axis
    (what ``armcal predict --uncertainty`` writes as ``ux_m, uy_m, uz_m``).
    """
    from calibrate.arm import ArmModel, reading_uncertainty_m

    arm = ArmModel.of(params15, station, encoder)
    c = np.asarray(counts, dtype=float).reshape(3)
    tip = arm.tip_m(c)
    cal_sigma, q_sigma = reading_uncertainty_m(arm, c, cov, station)
    total = np.sqrt(cal_sigma**2 + q_sigma**2)
    return Measurement(
        counts=tuple(int(v) for v in c), tip_m=tuple(tip.tolist()), sigma_m=tuple(total.tolist()),
        sigma_calibration_m=json_safe(cal_sigma), sigma_quantisation_m=tuple(q_sigma.tolist()),
        covariance_source="prior (station tolerances)" if cov is None else "calibration", calibration=label,
    )
