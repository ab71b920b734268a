"""Verification against the plate's known lengths: the I/O around :mod:`calibrate.verification`.

:func:`verify_calibration` gathers the non-excluded verification poses from
the store, measures them with a stored calibration (or the nominal arm),
runs the length and articulation tests, and stores the result in the
``verifications`` table (``armcal verify``, the nightly job and the demo all
come through here).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from calibrate.arm import ArmModel
from calibrate.artefact import ArtefactConfig
from calibrate.kinematics import float3
from calibrate.params import INDEX, nominal_vector
from calibrate.station import DEFAULT_PROBE_ID, StationConfig
from calibrate.verification import (
    BarInput,
    JudgedModel,
    VerificationConfig,
    VerificationPoses,
    VerificationResult,
    judged_model,
    measured_tips_m,
    verify_judged,
)
from daq.nightly.verification_model import (
    ConformityFigures,
    PointRef,
    RepeatabilityFigures,
    VerificationRecord,
)
from daq.store.storage import Store, StoredCalibration, StoredPose


def verification_poses(store: Store, station: StationConfig | None = None, seatings: bool = False) -> list[StoredPose]:
    """The verification points: non-excluded verification poses on the plate, in id order; with
    ``station`` only those taken with its probe; with ``seatings`` the bar's seatings instead."""
    pts = [p for p in store.poses.rows(purpose="verification") if (p.artefact is not None) == seatings]
    if station is None:
        return pts
    probes = {s.id: s.probe_id for s in store.sessions.rows()}
    return probe_in_use(pts, [None if p.session_id is None else probes.get(p.session_id) for p in pts], station)


def probe_in_use(poses: list[StoredPose], probes: Sequence[str | None], station: StationConfig) -> list[StoredPose]:
    """The poses taken with the station's probe (``probes``: each pose's session probe id)."""
    return [p for p, probe in zip(poses, probes) if takes_probe(probe, station)]


def takes_probe(probe_id: str | None, station: StationConfig) -> bool:
    """Whether a pose of a session with ``probe_id`` was taken with the probe in use.  A session
    that recorded no probe (made before sessions recorded one) counts as the default probe's."""
    return (probe_id if probe_id is not None else DEFAULT_PROBE_ID) == station.probe.id


def calibration_values(calibration: StoredCalibration, station: StationConfig) -> np.ndarray:
    """A stored calibration's 15 values for the probe in use: a calibration made with another
    probe of known nominal length measures with its ``a3`` moved by the difference of lengths."""
    values = np.asarray(calibration.values, dtype=float).copy()
    probe = calibration.record.probe
    if probe is not None and probe.id != station.probe.id and probe.length_m is not None:
        values[INDEX["a3"]] += station.probe.nominal_length_m(station.arm) - float(probe.length_m)
    return values


def arm_of(calibration: StoredCalibration, station: StationConfig) -> ArmModel:
    """The arm a stored calibration measures with: its 15 values for the probe in use
    (:func:`calibration_values`) and its encoder terms, as ``armcal measure`` and the daemon read it."""
    return ArmModel.of(calibration_values(calibration, station), station, calibration.record.fit.encoder)


def model_of(calibration: StoredCalibration | None, station: StationConfig) -> JudgedModel:
    """What a verification judges: a stored calibration (for the probe in use, with its encoder terms
    and any harmonic its poses could not hold allowed for: :func:`calibrate.verification.judged_model`),
    or the nominal arm."""
    if calibration is None:
        return JudgedModel(ArmModel.of(nominal_vector(station), station), None, label="nominal arm")
    fit, label = calibration.record.fit, f"calibration {calibration.id}"
    cov = fit.covariance_matrix
    if cov is None:
        return JudgedModel(arm_of(calibration, station), None, label=label)
    return judged_model(calibration_values(calibration, station), cov, fit.encoder, fit.bound, station, label)


def verify_calibration(
    store: Store,
    station: StationConfig,
    mpe: VerificationConfig,
    calibration: StoredCalibration | None,
    poses: list[StoredPose] | None = None,
    source: str = "verify",
    record: bool = True,
    artefacts: Sequence[ArtefactConfig] = (),
) -> VerificationResult:
    """Verify ``calibration`` (None: the nominal arm) on the store's verification points, and on
    the seatings of a configured bar (of ``artefacts``) when there are some.

    Raises
    ------
    InputError
        No verification point, or all of them at one location.
    """
    pts = verification_poses(store, station) if poses is None else poses
    model = model_of(calibration, station)
    bar = bar_input(store, station, model.arm, artefacts) if artefacts else None
    result = verify_judged(model, poses_of(pts), station, mpe,
                           calibration_id=None if calibration is None else calibration.id, bar=bar)
    if record:
        store.verifications.add(result.to_dict(include_pairs=False), result.calibration_id, source=source)
    return result


def poses_of(pts: Sequence[StoredPose]) -> VerificationPoses:
    """Stored verification poses as the :class:`VerificationPoses` of a test."""
    return VerificationPoses.of(np.array([p.counts for p in pts], dtype=float),
                                np.array([p.position_m for p in pts], dtype=float),
                                [p.id for p in pts], [p.hole for p in pts], [p.height_mm for p in pts],
                                [p.elbow for p in pts])


def bar_input(store: Store, station: StationConfig, arm: ArmModel,
              artefacts: Sequence[ArtefactConfig]) -> BarInput | None:
    """The seatings of the bar last probed (one of ``artefacts``) measured with ``arm``, and the
    test's temperature (its sessions', else the station's; none: the allowed range); None without
    seatings of a configured bar."""
    known = {a.name: a for a in artefacts}
    seats = [p for p in verification_poses(store, station, seatings=True) if p.artefact in known]
    if not seats:
        return None
    name = seats[-1].artefact
    return bar_of(store, station, arm, known[str(name)], [p for p in seats if p.artefact == name])


def bar_of(store: Store, station: StationConfig, arm: ArmModel, artefact: ArtefactConfig,
           seats: Sequence[StoredPose]) -> BarInput:
    """The bar ``seats`` (stored seatings of ``artefact``) measured with ``arm``, and the test's
    temperature (their sessions', else the station's; none: the allowed range)."""
    from calibrate.bar_test import BarSeating
    from calibrate.conformity import ENTERED_TEMPERATURE_U_K, Temperature

    tips = measured_tips_m(arm, np.array([p.counts for p in seats], float))
    temps = {s.id: s.temperature_c for s in store.sessions.rows()}
    entered = [t for p in seats if p.session_id is not None and (t := temps.get(p.session_id)) is not None]
    t_c = (sum(entered) / len(entered)) if entered else station.environment.temperature_c
    temperature = Temperature.of(t_c, station.environment.allowed_temperature_c, ENTERED_TEMPERATURE_U_K)
    return BarInput(artefact, tuple(BarSeating(str(p.artefact_position), str(p.artefact_end), p.elbow,
                                               float3(tip), p.id, float3(p.counts)) for p, tip in zip(seats, tips)),
                    temperature)


def format_verification(r: VerificationRecord) -> str:
    """A verification result (its ``to_dict()``, parsed) as a few lines of text."""
    ln, art, mpe = r.length, r.articulation, r.mpe
    lines = [f"verification of the {r.model} on {r.n_points} verification points"]
    mpe_e = "" if mpe is None else f"; MPE_E = {mpe.length_a_mm:g} mm + L/{mpe.length_k:g}"
    w = ln.worst
    if w is None or ln.e_max_mm is None or ln.e_rms_mm is None:
        lines.append(f"length test: no pair of locations{mpe_e}")
    else:
        lines.append(f"length test: {ln.n_pairs} pairs, E max {ln.e_max_mm:.3f} mm, E RMS {ln.e_rms_mm:.3f} mm{mpe_e}")
        lines.append(
            f"  worst pair: {describe_point(w.a)} - {describe_point(w.b)}, nominal {w.nominal_length_mm:.3f} mm, "
            f"measured {w.measured_length_mm:.3f} mm, E {w.e_mm:+.3f} mm (MPE {w.mpe_mm:.3f} mm)"
        )
    wl = art.worst
    if wl is None or art.l_max_mm is None:
        lines.append("articulation test: no location has two points (take each location in both elbows)")
    else:
        mpe_l = "" if mpe is None else f"; MPE_L = {mpe.articulation_mm:g} mm"
        lines.append(
            f"articulation test: {art.n_locations} locations, L max {art.l_max_mm:.3f} mm "
            f"at {wl.hole} @ {wl.height_mm:g} mm ({wl.n_points} points){mpe_l}"
        )
    lines += _uncertainty_lines(r)
    verdict = "PASSED" if r.passed else "FAILED: " + "; ".join(r.failures)
    lines.append(f"result: {verdict}")
    if r.conformity is not None:
        lines.append(decision_line(r.conformity, r.repeatability))
    return "\n".join(lines)


def _uncertainty_lines(r: VerificationRecord) -> list[str]:
    """The test uncertainty, the volume the test cannot see and the decision rule, in words."""
    lines = []
    tu = r.test_uncertainty
    if tu is not None:
        ul = "-" if tu.U_l_mm is None else f"{tu.U_l_mm:.3f} mm"
        lines.append(f"test uncertainty U (k = {tu.k:g}): E {tu.U_e_mm:.3f} mm, L {ul} "
                     "(plate, gauge blocks, probing repeatability)")
    vol = r.volume
    if vol is not None:
        measured = "" if r.length.e_max_mm is None else f" beside the measured E max {r.length.e_max_mm:.3f} mm"
        lines.append(
            f"the volume the test cannot see: predicted worst E {vol.worst_e_mm:.3f} mm "
            f"(95 % bound {vol.worst_e_k2_mm:.3f} mm, {vol.worst_ratio_k2:.2f} of the MPE, widest at "
            f"{vol.where}){measured}"
        )
        if vol.allowed_for:
            lines.append(f"  allowing for the encoders' {'; '.join(vol.allowed_for)} (the calibration's poses could "
                         "not hold them: taken at the datasheet's bound)")
    if r.guard_band_mm:
        lines.append(f"guard band (ISO 14253-1 conformance zone): MPE_E less {r.guard_band_mm:.3f} mm, "
                     f"MPE_L less {r.guard_band_of_l_mm:.3f} mm")
    else:
        lines.append("decision rule: simple acceptance (ISO 14253-1); the test uncertainty is not subtracted")
    return lines


def decision_line(conf: ConformityFigures, repeat: RepeatabilityFigures | None) -> str:
    """The ISO 14253-1 decision (``to_dict()["conformity"]``, parsed) in one line."""
    from calibrate.conformity import Conformity

    words = Conformity(conf.decision).words()
    g = conf.governing
    if g is None:
        return f"decision (ISO 14253-1): {words}"
    rep = "" if repeat is None else f"; repeatability {repeat.u_mm:.3f} mm (k = 1) from {repeat.source}"
    why = "".join(f"; {x}" for x in conf.reasons)
    return (f"decision (ISO 14253-1): {words}: governed by the {g.kind} {g.what}, {g.value_mm:.3f} mm "
            f"against MPE {g.mpe_mm:.3f} mm, U = {g.U_mm:.3f} mm (k = 2){rep}{why}")


def describe_point(p: PointRef, words: bool = False) -> str:
    """``J15 @ 80 mm up``, or with ``words`` ``J15 at 80 mm, elbow up (pose 31)``."""
    tag = p.hole or f"pose {p.pose_id}"
    if p.height_mm is not None:
        tag += f" {'at' if words else '@'} {p.height_mm:g} mm"
    if p.elbow:
        tag += f", elbow {p.elbow}" if words else f" {p.elbow}"
    if words and p.hole and p.pose_id is not None:
        tag += f" (pose {p.pose_id})"
    return tag
