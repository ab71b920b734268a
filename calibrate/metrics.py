"""The paper's error measures (Eq. 5-6), honestly: in-sample and held out.

The one place per-axis RMS and ΣRMS are computed: the fit, the nightly
baseline, the comparison of methods, the report and the demo all use
:func:`error_measures` (residuals in hand) or :func:`evaluate_params` (a
parameter vector on poses, through :class:`calibrate.arm.ArmModel`).
"""

from __future__ import annotations

import numpy as np

from calibrate.arm import ArmModel
from calibrate.encoder_model import EncoderTerms
from calibrate.readiness import MIN_POSES_TO_CALIBRATE, MIN_POSES_TO_FIT
from calibrate.station import StationConfig


def rms_per_axis_m(residuals_m: np.ndarray) -> np.ndarray:
    """Eq. 5 per axis: sqrt(mean(residual^2)) over poses, (3,) metres."""
    r = np.asarray(residuals_m, dtype=float).reshape(-1, 3)
    return np.sqrt(np.mean(r * r, axis=0))


def sum_rms_m(rms_m: np.ndarray) -> float:
    """ΣRMS: the length of the per-axis RMS vector (metres)."""
    return float(np.linalg.norm(rms_m))


def improvement_pct(before: np.ndarray | float, after: np.ndarray | float) -> np.ndarray:
    """Eq. 6: (RMS_n - RMS_e) / RMS_n * 100; 0 where RMS_n is 0."""
    b = np.asarray(before, dtype=float)
    a = np.asarray(after, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(b > 0, (b - a) / b * 100.0, 0.0)
    return out


def max_error_m(residuals_m: np.ndarray) -> float:
    """Largest tip error over the poses (vector length, metres)."""
    r = np.asarray(residuals_m, dtype=float).reshape(-1, 3)
    return float(np.max(np.linalg.norm(r, axis=1))) if len(r) else 0.0


def error_measures(residuals_m: np.ndarray) -> dict:
    """``rms_m`` (3,), ``sum_rms_m``, ``max_error_m`` and ``residuals_m`` (N, 3) of residuals, all metres."""
    res = np.asarray(residuals_m, dtype=float).reshape(-1, 3)
    rms = rms_per_axis_m(res)
    return {"rms_m": rms, "sum_rms_m": sum_rms_m(rms), "max_error_m": max_error_m(res), "residuals_m": res}


def evaluate_params(params15: np.ndarray, counts: np.ndarray, targets_m: np.ndarray,
                    station: StationConfig, encoder: EncoderTerms | None = None) -> dict:
    """Error measures of one parameter vector on poses.

    ``encoder`` the calibration's encoder terms (None: none).

    Returns
    -------
    dict
        ``rms_m`` (3,), ``sum_rms_m``, ``max_error_m`` and ``residuals_m``
        (N, 3) = target - predicted, all metres.
    """
    predicted = ArmModel.of(params15, station, encoder).tip_m(np.asarray(counts, float).reshape(-1, 3))
    return error_measures(np.asarray(targets_m, float).reshape(-1, 3) - predicted)


MIN_POSES = MIN_POSES_TO_FIT
#: fewest distinct locations for a held-out error (:mod:`calibrate.readiness` keeps the rule)
MIN_POSES_HOLDOUT = MIN_POSES_TO_CALIBRATE


def cv_folds(n_poses: int, rng: np.random.Generator, max_folds: int = 5,
             groups: np.ndarray | None = None) -> list[np.ndarray] | None:
    """Held-out index sets, grouped by location: leave-one-location-out below 10
    locations, else ``max_folds`` folds.

    ``groups`` (N,) names each pose's location (:func:`calibrate.gof.location_multiplicity`);
    every copy of a location is in the same fold, so no copy of a test pose is
    ever trained on.  Without it every pose is its own location.

    Returns ``None`` when there are fewer than :data:`MIN_POSES_HOLDOUT` distinct locations.
    """
    g = np.arange(n_poses) if groups is None else np.asarray(groups, dtype=int).reshape(n_poses)
    labels = np.unique(g)
    if len(labels) < MIN_POSES_HOLDOUT:
        return None
    k = len(labels) if len(labels) < 10 else max_folds
    order = labels[rng.permutation(len(labels))]
    return [np.sort(np.flatnonzero(np.isin(g, f))) for f in np.array_split(order, k)]
