"""The working volume: every reachable plate location, and how well a
calibration predicts the tip over all of them.

A calibration is fitted to the poses it was given; the arm then measures
everywhere.  :func:`volume_uncertainty_mm` carries a parameter covariance
to the tip at every hole of the plate, at every height, with both elbows,
and reports the largest and the mean standard uncertainty (mm).  Poses at
one plate height, or with one elbow only, leave directions that only the
prior limits; the volume figure shows it where the fitted poses' residuals
cannot.  :func:`coverage_advice` says in words which heights and elbows
the poses lack.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibrate.encoder_model import EncoderTerms, with_terms
from calibrate.errors import InputError
from calibrate.ik import ELBOWS, elbow_of, inverse_kinematics_deg
from calibrate.jacobian import joint_space_jacobian
from calibrate.params import nominal_vector
from calibrate.station import StationConfig, all_holes

#: fewest poses a calibration should be taken from, spread over every
#: height and both elbows (below it the advice asks for more)
WELL_SPREAD_POSES = 12


@dataclass(frozen=True)
class VolumeGrid:
    """Joint angles (deg, nominal arm) of every reachable plate location."""

    angles_deg: np.ndarray  # (M, 3)
    labels: tuple[str, ...]
    heights_mm: np.ndarray  # (M,)
    elbows: tuple[str, ...]


_GRIDS: dict[str, VolumeGrid] = {}


def reachable_locations(station: StationConfig, params15: np.ndarray | None = None) -> VolumeGrid:
    """Every plate hole at every height with each elbow that the arm ``params15``
    (default: the nominal arm) reaches, with its joint angles."""
    arm = nominal_vector(station) if params15 is None else np.asarray(params15, float)
    angles, labels, heights, elbows = [], [], [], []
    for height in station.plate.heights_mm:
        for hole in all_holes(station.plate, height):
            for elbow in ELBOWS:
                try:
                    a = inverse_kinematics_deg(arm, np.array(hole.position_m), elbow, station)
                except InputError:
                    continue  # out of reach or beyond a joint limit: not part of the volume
                angles.append(a)
                labels.append(hole.label)
                heights.append(height)
                elbows.append(elbow)
    return VolumeGrid(np.array(angles).reshape(-1, 3), tuple(labels), np.array(heights, float), tuple(elbows))


def working_volume(station: StationConfig) -> VolumeGrid:
    """Every (hole, height, elbow) the nominal arm reaches (computed once per station)."""
    key = station.model_dump_json()
    grid = _GRIDS.get(key)
    if grid is None:
        if len(_GRIDS) >= 8:
            _GRIDS.pop(next(iter(_GRIDS)))
        grid = _GRIDS[key] = reachable_locations(station)
    return grid


def volume_uncertainty_mm(params15: np.ndarray, covariance15: np.ndarray, station: StationConfig,
                          encoder: EncoderTerms | None = None) -> dict:
    """Predicted standard uncertainty of the tip (mm) over the working volume.

    At each location ``sqrt(trace(J C J^T))`` (the length of the per-axis
    1-sigma vector) from the parameter covariance ``C`` (deg and m, 15x15)
    alone (with the encoder terms' covariance when ``encoder`` carries
    terms): the reading's own quantisation is the same for every
    calibration and is left out.

    Returns
    -------
    dict
        ``max``, ``mean`` (mm) and ``where`` (the location of the max:
        ``"C7 @ 40 mm, elbow up"``).
    """
    grid = working_volume(station)
    jac15 = joint_space_jacobian(np.asarray(params15, float), grid.angles_deg)
    jac, cov = with_terms(params15, grid.angles_deg, jac15, covariance15, encoder)
    var = np.einsum("nip,pq,niq->n", jac, cov, jac)
    sigma = np.sqrt(np.maximum(var, 0.0)) * 1e3
    i = int(np.argmax(sigma))
    return {
        "max": float(sigma[i]), "mean": float(np.mean(sigma)),
        "where": f"{grid.labels[i]} @ {grid.heights_mm[i]:g} mm, elbow {grid.elbows[i]}",
    }


def _nearest_height(z_mm: np.ndarray, heights: tuple[float, ...]) -> np.ndarray:
    h = np.asarray(heights, float)
    return h[np.argmin(np.abs(z_mm[:, None] - h[None, :]), axis=1)]


def coverage(targets_m: np.ndarray, angles_deg: np.ndarray, station: StationConfig) -> dict:
    """Which plate heights (mm) and elbows the poses cover."""
    heights = sorted(set(_nearest_height(np.asarray(targets_m, float)[:, 2] * 1e3,
                                         station.plate.heights_mm).tolist()))
    elbows = sorted(set(np.atleast_1d(elbow_of(np.asarray(angles_deg, float))).tolist()))
    return {"heights_mm": heights, "elbows": elbows, "n_poses": len(targets_m)}


def coverage_advice(cov: dict, station: StationConfig, noise: str = "") -> str:
    """What the poses lack, in words: ``"these poses cover height 0 mm only;
    take poses at 40 and 80 mm"``.  With ``noise`` (words for the joints'
    noise above quantisation) and nothing missing, the noise is named, not
    the coverage."""
    parts = []
    all_h = list(station.plate.heights_mm)
    missing_h = [h for h in all_h if h not in cov["heights_mm"]]
    if missing_h:
        have = " and ".join(f"{h:g}" for h in cov["heights_mm"])
        want = " and ".join(f"{h:g}" for h in missing_h)
        only = " only" if len(cov["heights_mm"]) == 1 else ""
        parts.append(f"these poses cover height{'s' if len(cov['heights_mm']) > 1 else ''} {have} mm{only}; "
                     f"take poses at {want} mm")
    missing_e = [e for e in ELBOWS if e not in cov["elbows"]]
    if missing_e:
        parts.append(f"{'they' if parts else 'these poses'} have the elbow {' and '.join(cov['elbows'])} only; "
                     "take poses with the elbow "
                     f"{' and '.join(missing_e)}")
    n_loc = cov.get("n_locations", cov["n_poses"])
    if n_loc < WELL_SPREAD_POSES:
        what = (f"{cov['n_poses']} poses" if n_loc == cov["n_poses"]
                else f"{n_loc} distinct locations ({cov['n_poses']} poses: copies of a pose count once)")
        parts.append(f"only {what}; take {WELL_SPREAD_POSES} or more spread over the plate, "
                     "every height and both elbows")
    if not parts and noise:
        parts.append(f"the poses cover every height and both elbows, but the joints are noisy ({noise}); "
                     "more poses narrow the uncertainty (about as one over the square root of their number), "
                     "a quieter arm more")
    if not parts:
        parts.append("the poses leave parts of the plate poorly determined; take more poses spread over "
                     "the whole plate")
    return "; ".join(parts)
