"""Verification against the plate's known lengths: the I/O around :mod:`calibrate.verification`.

:func:`verify_calibration` gathers the non-excluded verification poses from
the store, measures them with a stored calibration (or the nominal arm),
runs the length and articulation tests, and stores the result in the
``verifications`` table (``armcal verify``, the nightly job and the demo all
come through here).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from calibrate.params import nominal_vector
from calibrate.station import StationConfig
from calibrate.verification import VerificationConfig, VerificationResult, verify_model
from daq.store.storage import Store, StoredCalibration, StoredPose


def verification_poses(store: Store) -> list[StoredPose]:
    """The verification points: non-excluded verification poses, in id order."""
    return store.poses(purpose="verification")


def model_of(calibration: StoredCalibration | None, station: StationConfig) -> tuple[np.ndarray, np.ndarray | None, str]:
    """(params15, covariance or None, label) of a stored calibration, or of the nominal arm."""
    if calibration is None:
        return nominal_vector(station), None, "nominal arm"
    return (np.asarray(calibration.values, dtype=float), calibration.covariance,
            f"calibration {calibration.id}")


def verify_calibration(
    store: Store,
    station: StationConfig,
    mpe: VerificationConfig,
    calibration: StoredCalibration | None,
    poses: list[StoredPose] | None = None,
    source: str = "verify",
    record: bool = True,
) -> VerificationResult:
    """Verify ``calibration`` (None: the nominal arm) on the store's verification points.

    Raises
    ------
    InputError
        No verification point, or all of them at one location.
    """
    pts = verification_poses(store) if poses is None else poses
    params, cov, label = model_of(calibration, station)
    counts = np.array([p.counts for p in pts], dtype=float).reshape(-1, 3)
    nominal = np.array([p.position_m for p in pts], dtype=float).reshape(-1, 3)
    result = verify_model(
        params, counts, nominal, station, mpe, covariance=cov,
        calibration_id=None if calibration is None else calibration.id, label=label,
        pose_ids=[p.id for p in pts], holes=[p.hole for p in pts], heights_mm=[p.height_mm for p in pts],
        elbows=[p.elbow for p in pts],
    )
    if record:
        store.add_verification(result.to_dict(include_pairs=False), result.calibration_id, source=source)
    return result


def format_verification(r: dict[str, Any]) -> str:
    """A verification result (``to_dict()``) as a few lines of text."""
    ln, art, mpe = r["length"], r["articulation"], r["mpe"]
    lines = [f"verification of the {r['model']} on {r['n_points']} verification points"]
    w = ln["worst"]
    lines.append(
        f"length test: {ln['n_pairs']} pairs, E max {ln['e_max_mm']:.3f} mm, E RMS {ln['e_rms_mm']:.3f} mm; "
        f"MPE_E = {mpe['length_a_mm']:g} mm + L/{mpe['length_k']:g}"
    )
    lines.append(
        f"  worst pair: {describe_point(w['a'])} - {describe_point(w['b'])}, nominal {w['nominal_length_mm']:.3f} mm, "
        f"measured {w['measured_length_mm']:.3f} mm, E {w['e_mm']:+.3f} mm (MPE {w['mpe_mm']:.3f} mm)"
    )
    if art["worst"] is None:
        lines.append("articulation test: no location has two points (take each location in both elbows)")
    else:
        wl = art["worst"]
        lines.append(
            f"articulation test: {art['n_locations']} locations, L max {art['l_max_mm']:.3f} mm "
            f"at {wl['hole']} @ {wl['height_mm']:g} mm ({wl['n_points']} points); MPE_L = {mpe['articulation_mm']:g} mm"
        )
    tu = r.get("test_uncertainty")
    if tu:
        ul = "-" if tu.get("U_l_mm") is None else f"{tu['U_l_mm']:.3f} mm"
        lines.append(f"test uncertainty U (k = {tu['k']:g}): E {tu['U_e_mm']:.3f} mm, L {ul} "
                     "(plate, gauge blocks, probing repeatability)")
    if r.get("guard_band_mm"):
        gl = r.get("guard_band_l_mm", r["guard_band_mm"])
        lines.append(f"guard band (ISO 14253-1 conformance zone): MPE_E less {r['guard_band_mm']:.3f} mm, "
                     f"MPE_L less {gl:.3f} mm")
    else:
        lines.append("decision rule: simple acceptance (ISO 14253-1); the test uncertainty is not subtracted")
    verdict = "PASSED" if r["passed"] else "FAILED: " + "; ".join(r["failures"])
    lines.append(f"result: {verdict}")
    return "\n".join(lines)


def describe_point(p: dict[str, Any], words: bool = False) -> str:
    """``J15 @ 80 mm up``, or with ``words`` ``J15 at 80 mm, elbow up (pose 31)``."""
    tag = p.get("hole") or f"pose {p.get('pose_id')}"
    if p.get("height_mm") is not None:
        tag += f" {'at' if words else '@'} {p['height_mm']:g} mm"
    if p.get("elbow"):
        tag += f", elbow {p['elbow']}" if words else f" {p['elbow']}"
    if words and p.get("hole") and p.get("pose_id") is not None:
        tag += f" (pose {p['pose_id']})"
    return tag
