"""Named kinematic parameters, their units, and the parameter sets.

A parameter vector always has all 15 entries, in :data:`PARAM_NAMES` order
and in the units of :data:`PARAM_UNITS` (degrees for angles, metres for
lengths).  A parameter *set* says which of them a fit may move; the others
stay at nominal.
"""

from __future__ import annotations

import numpy as np

from calibrate.station import StationConfig

PARAM_NAMES: tuple[str, ...] = (
    "alpha0", "alpha1", "alpha2", "alpha3",
    "a0", "a1", "a2", "a3",
    "d1", "d2", "d3", "de",
    "zero1", "zero2", "zero3",
)
PARAM_UNITS: tuple[str, ...] = ("deg",) * 4 + ("m",) * 8 + ("deg",) * 3
N_PARAMS = len(PARAM_NAMES)
INDEX = {name: i for i, name in enumerate(PARAM_NAMES)}

ALPHA = slice(0, 4)
A = slice(4, 8)
D = slice(8, 12)
ZERO = slice(12, 15)

PARAM_SETS: dict[str, tuple[str, ...]] = {
    "paper12": PARAM_NAMES[:12],
    "full": PARAM_NAMES,
}

METHODS: tuple[str, ...] = ("lm", "pso", "ga", "qpso", "sapso")
"""The identification methods a fit may be asked for (:func:`calibrate.fit.run_calibration`).

Kept here, beside the parameter sets, so that the command line can check a
method name without importing the solvers (and scipy).
"""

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
