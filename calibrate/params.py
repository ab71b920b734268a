"""Named kinematic parameters, their units, and the parameter sets.

A parameter vector always has all 15 entries, in :data:`PARAM_NAMES` order
and in the units of :data:`PARAM_UNITS` (degrees for angles, metres for
lengths).  A parameter *set* says which of them a fit may move; the others
stay at nominal.  The names themselves live in :mod:`calibrate.names`
(without numpy, for the command line); this module adds the slices, the
masks and the station's vectors.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from calibrate.names import METHODS, PARAM_NAMES, PARAM_SETS, PARAM_UNITS

if TYPE_CHECKING:
    from calibrate.station import StationConfig

__all__ = [
    "ALPHA", "INDEX", "IS_ANGLE", "METHODS", "N_PARAMS", "PARAM_NAMES", "PARAM_SETS", "PARAM_UNITS", "ZERO", "A", "D",
    "free_mask", "nominal_vector", "tolerance_vector",
]

N_PARAMS = len(PARAM_NAMES)
INDEX = {name: i for i, name in enumerate(PARAM_NAMES)}

ALPHA = slice(0, 4)
A = slice(4, 8)
D = slice(8, 12)
ZERO = slice(12, 15)

IS_ANGLE = np.array([u == "deg" for u in PARAM_UNITS])


def nominal_vector(station: StationConfig) -> np.ndarray:
    """The station's nominal 15-vector (deg and m, :data:`PARAM_NAMES` order); ``a3`` is the
    probe's nominal length (the arm's ``a3_m`` unless the probe in use gives its own)."""
    arm, enc = station.arm, station.encoders
    return np.array(
        [
            arm.alpha0_deg, arm.alpha1_deg, arm.alpha2_deg, arm.alpha3_deg,
            arm.a0_m, arm.a1_m, arm.a2_m, station.probe.nominal_length_m(arm),
            arm.d1_m, arm.d2_m, arm.d3_m, arm.de_m,
            *enc.zeros_deg,
        ],
        dtype=float,
    )


def free_mask(param_set: str | tuple[str, ...]) -> np.ndarray:
    """Boolean mask of the parameters a set lets a fit move."""
    names = PARAM_SETS[param_set] if isinstance(param_set, str) else tuple(param_set)
    unknown = set(names) - set(PARAM_NAMES)
    if unknown:
        raise ValueError(f"unknown parameters {sorted(unknown)}")
    return np.array([n in names for n in PARAM_NAMES])


def tolerance_vector(station: StationConfig) -> np.ndarray:
    """The station's 1-sigma tolerances (15,), deg and m, :data:`PARAM_NAMES` order.

    They are the standard deviations of the Gaussian prior of the default
    fit (:class:`calibrate.station.Tolerances`).
    """
    tol = station.calibration.tolerances
    return np.array(
        [getattr(tol, f"{n}_{'deg' if u == 'deg' else 'm'}") for n, u in zip(PARAM_NAMES, PARAM_UNITS)],
        dtype=float,
    )
