"""The arm's links at the reference temperature: each pose's targets corrected for the links' growth.

A link of length ``l`` at the reference temperature ``T0`` is ``l (1 + c (T -
T0))`` at ``T`` (``c`` its expansion coefficient, ``[station.thermal]``).
The tip is linear in every length, so a pose taken at ``T`` reads where an
arm of the reference lengths would put the tip plus ``J_l dl`` (``J_l`` d tip
/ d length at the pose, ``dl = c (T - T0) l``).  Taking ``J_l dl`` off the
pose's target makes the pose one of the reference arm: the fit then
estimates the lengths at ``T0`` from poses at any temperature.  ``J_l`` and
``l`` are the nominal arm's: the difference to the true arm's is the length
error (a few mm) times ``c dT`` (1e-4 for 10 K of steel), under 1 µm.
Pure numpy.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from calibrate.arm import ArmModel
from calibrate.params import A, D, nominal_vector
from calibrate.station import StationConfig

LENGTHS = np.r_[np.arange(12)[A], np.arange(12)[D]]  # a0..a3, d1..d3, de in PARAM_NAMES order


def temperature_offsets_k(temperatures_c: Sequence[float | None], station: StationConfig) -> np.ndarray:
    """Each pose's temperature above the reference (K); 0 where its session recorded none."""
    ref = station.thermal.reference_c
    return np.array([0.0 if t is None else float(t) - ref for t in temperatures_c], dtype=float)


def growth_m(station: StationConfig, offsets_k: np.ndarray) -> np.ndarray:
    """(N, 8) each length's growth (m) at each pose's temperature offset, a0..a3, d1..d3, de."""
    c = np.asarray(station.thermal.expansion_ppm_per_k.vector(), float) * 1e-6
    return np.asarray(offsets_k, float)[:, None] * c[None, :] * nominal_vector(station)[LENGTHS][None, :]


def reference_targets_m(counts: np.ndarray, targets_m: np.ndarray, temperatures_c: Sequence[float | None],
                        station: StationConfig) -> np.ndarray:
    """The targets (N, 3) m the reference-temperature arm would have read the poses at.

    ``temperatures_c`` is each pose's session temperature (°C, None: not
    recorded, taken at the reference).  Unchanged when every coefficient is 0
    or every pose is at the reference.
    """
    t = np.asarray(targets_m, float).reshape(-1, 3)
    offsets = temperature_offsets_k(temperatures_c, station)
    if not np.any(offsets) or not any(station.thermal.expansion_ppm_per_k.vector()):
        return t
    jac = ArmModel.nominal(station).jacobian(np.asarray(counts, float).reshape(-1, 3))[:, :, LENGTHS]  # m per m
    return t - np.einsum("nil,nl->ni", jac, growth_m(station, offsets))


def describe(temperatures_c: Sequence[float | None], station: StationConfig) -> str | None:
    """A note for the report: which temperatures the lengths were referred from, or None."""
    known = sorted({float(t) for t in temperatures_c if t is not None})
    if not known or not any(station.thermal.expansion_ppm_per_k.vector()):
        return None
    ref = station.thermal.reference_c
    if all(t == ref for t in known):
        return None
    temps = ", ".join(f"{t:g}" for t in known)
    return (f"link lengths referred to {ref:g} °C from the sessions' temperatures ({temps} °C) with the "
            "configured expansion coefficients ([station.thermal])")
