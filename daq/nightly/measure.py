"""One reading's counts as a measurement: the tip and its uncertainty (``armcal measure``)."""

from __future__ import annotations

from typing import Any

import numpy as np

from calibrate.json_safe import json_safe


def measurement(counts, params15, cov, station, label: str, encoder=None) -> dict[str, Any]:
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
    return {
        "counts": [int(v) for v in c], "tip_m": tip.tolist(), "sigma_m": total.tolist(),
        "sigma_calibration_m": json_safe(cal_sigma), "sigma_quantisation_m": q_sigma.tolist(),
        "covariance_source": "prior (station tolerances)" if cov is None else "calibration",
        "calibration": label,
    }
