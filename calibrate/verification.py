"""Verification of the arm on the plate, the way articulated-arm CMMs are accepted.

ISO 10360-12 accepts an articulated-arm CMM by a length error E (calibrated
lengths measured across the volume) and an articulated location error L (one
point probed from different articulations), each against a maximum
permissible error (MPE).  The plate is the calibrated artefact: every pair of
holes is a known length and every hole can be reached elbow up and down.

Definitions (see docs/verification.md)::

    point     a non-excluded verification pose: its measured position is the
              model's tip for its counts (measured_tips_m), its nominal
              position the plate's hole centre at its height
    location  a (hole, height) pair
    E         for every pair of points at two different locations:
              |measured_a - measured_b| - |nominal_a - nominal_b|
    L         for every location with two or more points: the largest distance
              between two of its measured points (the spread); L = max spread
    passed    every |E| <= MPE_E(length) = A + length / K  and  L <= MPE_L
              (simple acceptance, ISO 14253-1), less a guard band if asked;
              with the model's covariance, also the predicted worst length
              error over the whole volume, conditioned on the points (its
              95 % bound, quantisation's k = 2 share included), within MPE_E
              (:func:`with_volume`, :mod:`calibrate.worst_case`)

Pure: numpy in, frozen dataclasses out.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from calibrate.arm import ArmModel
from calibrate.conformity import (
    ConformityDecision,
    Repeatability,
    ValueGroup,
    decide,
    pooled_repeatability,
)
from calibrate.errors import InputError, Remedy
from calibrate.kinematics import float3
from calibrate.mpe import VerificationConfig
from calibrate.station import StationConfig

if TYPE_CHECKING:
    from calibrate.encoder_model import EncoderTerms
    from calibrate.encoder_select import BoundModel
    from calibrate.worst_case import LengthObserved, VolumeLengthError

COVERAGE_K = 2.0
#: figures equal to an MPE within this (mm) are at it, not over it (rounding of m -> mm)
EPS_MM = 1e-9


# ------------------------------------------------- the model's measured tip
# The one place verification turns counts into positions: the same function
# ``armcal predict`` uses, so a verification point is exactly what predict
# gives for its counts with the same calibration.


def measured_tips_m(arm: ArmModel, counts: np.ndarray) -> np.ndarray:
    """Tip positions (N, 3) in metres that the model ``arm`` (its 15 parameters and its encoder
    terms) measures for ``counts`` (N, 3)."""
    return arm.tip_m(np.asarray(counts, float).reshape(-1, 3))


def measured_tips_jacobian(arm: ArmModel, counts: np.ndarray) -> np.ndarray:
    """d measured tip / d every fitted value, (N, 3, 15 + 2m) in m per deg or m per m: the 15
    parameters' columns, then the encoder terms' (:meth:`calibrate.arm.ArmModel.model_jacobian`)."""
    return arm.model_jacobian(np.asarray(counts, float).reshape(-1, 3))


@dataclass(frozen=True)
class JudgedModel:
    """What a verification judges (:func:`judged_model`, :func:`verify_judged`): the arm, its
    covariance (deg and m, 15 x 15; None: the nominal arm, whose error the test alone judges), the
    encoder terms it allows for (their words) and its name."""

    arm: ArmModel
    covariance: np.ndarray | None
    allowed_for: tuple[str, ...] = ()
    label: str = ""


def judged_model(params15: np.ndarray, covariance15: np.ndarray, encoder: EncoderTerms | None,
                 bound: BoundModel | None, station: StationConfig, label: str = "") -> JudgedModel:
    """The model a verification judges a calibration with: its 15 values and encoder terms, and
    its covariance; when its poses could not hold an encoder's harmonic (``bound``, the record's or
    report's ``bound``), that harmonic allowed for as its k = 2 bound was: the covariance the fit
    widened for it, the harmonic at 0 with the datasheet's prior.  The points measure the same (a
    coefficient of 0 moves no tip); the worst length's U and the prediction over the volume carry
    the allowance, and :func:`verify_judged` names it in the result."""
    from calibrate.encoder_model import term_name

    if bound is None:
        return JudgedModel(ArmModel.of(params15, station, encoder), np.asarray(covariance15, float), (), label)
    carried = set(() if encoder is None else encoder.terms)
    allowed = tuple(term_name(t) for t in bound.encoder.terms if t not in carried)
    return JudgedModel(ArmModel.of(params15, station, bound.encoder), np.asarray(bound.covariance15, float),
                       allowed, label)


def verify_judged(model: JudgedModel, poses: VerificationPoses, station: StationConfig, mpe: VerificationConfig,
                  *, calibration_id: int | None = None, bar: BarInput | None = None) -> VerificationResult:
    """:func:`verify_model` of ``model``, its prediction over the volume naming the encoder terms it
    allowed for (``volume.allowed_for``)."""
    result = verify_model(model.arm, poses, station, mpe, covariance=model.covariance,
                          calibration_id=calibration_id, label=model.label, bar=bar)
    if result.volume is None or not model.allowed_for:
        return result
    return dataclasses.replace(result, volume=dataclasses.replace(result.volume, allowed_for=model.allowed_for))


# ------------------------------------------------------------------- points


@dataclass(frozen=True)
class Point:
    """A verification point: where the plate says it is and where the model measures it."""

    pose_id: int | None
    hole: str | None
    height_mm: float | None
    elbow: str | None
    nominal_m: tuple[float, float, float]
    measured_m: tuple[float, float, float]

    @property
    def location(self) -> tuple[str, float]:
        """(hole, height_mm); a pose given by coordinates is its own location (rounded to 1 µm)."""
        if self.hole is not None and self.height_mm is not None:
            return (self.hole, float(self.height_mm))
        x, y, z = (round(v * 1e6) for v in self.nominal_m)
        return (f"xyz({x},{y},{z})um", float(z) / 1000.0)

    def describe(self) -> dict[str, Any]:
        return {"pose_id": self.pose_id, "hole": self.hole, "height_mm": self.height_mm, "elbow": self.elbow}

    def describe_short(self) -> str:
        """``J15 @ 80 mm up`` (or the location of a pose given by coordinates)."""
        hole, height = self.location
        return f"{hole} @ {height:g} mm" + (f" {self.elbow}" if self.elbow else "")


def make_points(
    counts: np.ndarray,
    nominal_m: np.ndarray,
    arm: ArmModel,
    pose_ids: Sequence[int | None] | None = None,
    holes: Sequence[str | None] | None = None,
    heights_mm: Sequence[float | None] | None = None,
    elbows: Sequence[str | None] | None = None,
) -> list[Point]:
    """Verification points of poses measured with the model ``arm``."""
    c = np.asarray(counts, float).reshape(-1, 3)
    nom = np.asarray(nominal_m, float).reshape(-1, 3)
    n = len(c)
    meas = measured_tips_m(arm, c) if n else np.zeros((0, 3))
    ids = list(pose_ids) if pose_ids is not None else [None] * n
    hs = list(holes) if holes is not None else [None] * n
    zs = list(heights_mm) if heights_mm is not None else [None] * n
    es = list(elbows) if elbows is not None else [None] * n
    return [
        Point(ids[k], hs[k], zs[k], es[k], float3(nom[k]), float3(meas[k]))
        for k in range(n)
    ]


@dataclass(frozen=True)
class VerificationPoses:
    """The verification poses of a test: their counts (N, 3), the holes' centres (N, 3, m) and
    what each is (its pose id, hole, height and elbow; None where not known)."""

    counts: np.ndarray
    nominal_m: np.ndarray
    pose_ids: tuple[int | None, ...] | None = None
    holes: tuple[str | None, ...] | None = None
    heights_mm: tuple[float | None, ...] | None = None
    elbows: tuple[str | None, ...] | None = None

    @staticmethod
    def of(counts: np.ndarray, nominal_m: np.ndarray, pose_ids: Sequence[int | None] | None = None,
           holes: Sequence[str | None] | None = None, heights_mm: Sequence[float | None] | None = None,
           elbows: Sequence[str | None] | None = None) -> VerificationPoses:
        def tags(x: Sequence[Any] | None) -> tuple[Any, ...] | None:
            return None if x is None else tuple(x)

        return VerificationPoses(np.asarray(counts, float).reshape(-1, 3), np.asarray(nominal_m, float).reshape(-1, 3),
                                 tags(pose_ids), tags(holes), tags(heights_mm), tags(elbows))

    def points(self, arm: ArmModel) -> list[Point]:
        """:func:`make_points` of these poses with the model ``arm``."""
        return make_points(self.counts, self.nominal_m, arm, self.pose_ids, self.holes, self.heights_mm, self.elbows)


# -------------------------------------------------------------------- tests


@dataclass(frozen=True)
class LengthTest:
    """Every pair of points at two different locations."""

    i: np.ndarray  # (M,) index of the first point
    j: np.ndarray  # (M,) index of the second
    nominal_mm: np.ndarray  # (M,) plate distance
    measured_mm: np.ndarray  # (M,)
    error_mm: np.ndarray  # (M,) measured - nominal

    @property
    def n_pairs(self) -> int:
        return int(self.i.size)

    @property
    def worst(self) -> int | None:
        return int(np.argmax(np.abs(self.error_mm))) if self.n_pairs else None


def length_test(points: Sequence[Point]) -> LengthTest:
    """E for every pair of points at two different locations."""
    n = len(points)
    nom = np.array([p.nominal_m for p in points], float).reshape(-1, 3) * 1e3
    meas = np.array([p.measured_m for p in points], float).reshape(-1, 3) * 1e3
    loc = [p.location for p in points]
    ii, jj = np.triu_indices(n, k=1)
    keep = np.array([loc[a] != loc[b] for a, b in zip(ii, jj)], dtype=bool)
    ii, jj = ii[keep], jj[keep]
    ln = np.linalg.norm(nom[ii] - nom[jj], axis=1)
    lm = np.linalg.norm(meas[ii] - meas[jj], axis=1)
    return LengthTest(ii, jj, ln, lm, lm - ln)


@dataclass(frozen=True)
class LocationSpread:
    """The measured points of one location and their spread."""

    hole: str
    height_mm: float
    members: tuple[int, ...]  # indices into the points
    spread_mm: float  # largest distance between two of its measured points
    pair: tuple[int, int]  # the two points that are farthest apart


def articulation_test(points: Sequence[Point]) -> list[LocationSpread]:
    """The spread of every location with two or more points, in order of first appearance."""
    groups: dict[tuple[str, float], list[int]] = {}
    for k, p in enumerate(points):
        groups.setdefault(p.location, []).append(k)
    out = []
    for (hole, height), members in groups.items():
        if len(members) < 2:
            continue
        m = np.array([points[k].measured_m for k in members], float) * 1e3
        d = np.linalg.norm(m[:, None, :] - m[None, :, :], axis=2)
        a, b = np.unravel_index(int(np.argmax(d)), d.shape)
        out.append(LocationSpread(hole, height, tuple(members), float(d[a, b]),
                                  (members[min(a, b)], members[max(a, b)])))
    return out


# ------------------------------------------------------------- uncertainty


def distance_uncertainty_mm(
    points: Sequence[Point], a: int, b: int, jac: np.ndarray, cov: np.ndarray
) -> float:
    """1-sigma uncertainty (mm) of the measured distance between points a and b
    from the model's parameter covariance (deg and m): g·(J_a − J_b)·C·(J_a − J_b)ᵀ·g."""
    pa, pb = np.array(points[a].measured_m), np.array(points[b].measured_m)
    d = pa - pb
    norm = float(np.linalg.norm(d))
    if norm == 0.0:
        return 0.0
    g = d / norm
    row = g @ (jac[a] - jac[b])  # (15,) m per parameter unit
    return float(math.sqrt(max(float(row @ cov @ row), 0.0)) * 1e3)


def probing_repeatability_mm(points: Sequence[Point], locations: Sequence[LocationSpread]) -> tuple[float | None, int]:
    """(u, degrees of freedom): the standard uncertainty (k = 1, mm) of one probed point along
    one direction, pooled from the articulation test, or (None, 0) without a location of two points.

    Every location's points scatter about their mean: ``u² = Σ |p − mean|² / (3 Σ (n − 1))``
    (three axes).  The scatter holds the seating of the tip and what the model
    gets wrong between elbows, so it is an upper bound of the repeatability alone.
    """
    ss, dof = 0.0, 0
    for loc in locations:
        m = np.array([points[k].measured_m for k in loc.members], float) * 1e3
        ss += float(np.sum((m - m.mean(axis=0)) ** 2))
        dof += len(loc.members) - 1
    if dof == 0:
        return None, 0
    return math.sqrt(ss / (3.0 * dof)), dof


@dataclass(frozen=True)
class UncertaintyBudget:
    """The test uncertainty of E and L and its budget.

    Standard uncertainties (k = 1, mm) of one point: ``u_hole_mm`` (where the
    plate puts its hole: ±hole tolerance, uniform), ``u_gauge_mm`` (the plate's
    height: ±gauge-block tolerance, uniform), ``u_probe_mm`` (probing
    repeatability from the articulation test, None when not known).  A length
    has two points, each with all three: ``U_E = k·√(2 u_hole² + 2 u_gauge² +
    2 u_probe²)``.  A spread has two points in the same hole at the same height,
    so the plate and the blocks cancel: ``U_L = k·√2·u_probe``.
    """

    u_hole_mm: float
    u_gauge_mm: float
    u_probe_mm: float | None
    probe_dof: int
    k: float = COVERAGE_K

    @property
    def U_e_mm(self) -> float:
        """Expanded uncertainty (k) of a length error E, mm."""
        return self.k * math.sqrt(2.0 * (self.u_hole_mm**2 + self.u_gauge_mm**2 + (self.u_probe_mm or 0.0) ** 2))

    @property
    def U_l_mm(self) -> float | None:
        """Expanded uncertainty (k) of an articulation spread, mm (None: repeatability not known)."""
        return None if self.u_probe_mm is None else self.k * math.sqrt(2.0) * self.u_probe_mm

    def to_dict(self) -> dict[str, Any]:
        return {"k": self.k, "u_hole_mm": self.u_hole_mm, "u_gauge_mm": self.u_gauge_mm,
                "u_probe_mm": self.u_probe_mm, "probe_dof": self.probe_dof,
                "U_e_mm": self.U_e_mm, "U_l_mm": self.U_l_mm}


def verification_uncertainty(points: Sequence[Point], locations: Sequence[LocationSpread], hole_tolerance_m: float,
                     gauge_tolerance_m: float, k: float = COVERAGE_K) -> UncertaintyBudget:
    """The :class:`UncertaintyBudget` of a verification on these points."""
    u_probe, dof = probing_repeatability_mm(points, locations)
    return UncertaintyBudget(hole_tolerance_m * 1e3 / math.sqrt(3.0), gauge_tolerance_m * 1e3 / math.sqrt(3.0),
                                 u_probe, dof, k)


# ----------------------------------------------------------------- verdict


@dataclass(frozen=True)
class VerificationResult:
    """The outcome of :func:`verify`; :meth:`to_dict` is the ``armcal verify --json`` object."""

    points: tuple[Point, ...]
    length: LengthTest
    locations: tuple[LocationSpread, ...]
    mpe: VerificationConfig
    guard_band_mm: float
    passed: bool
    failures: tuple[str, ...]
    calibration_id: int | None = None
    label: str = ""
    u_e_max_mm: float | None = None  # 1-sigma of the worst pair's E, from the model covariance
    u_l_max_mm: float | None = None  # 1-sigma of the worst location's spread
    test_uncertainty: UncertaintyBudget | None = None  # U (k = 2) of E and L: plate, blocks, probing
    guard_band_l_mm: float | None = None  # the guard band of L when it is not guard_band_mm
    volume: VolumeLengthError | None = None  # the prediction over the volume: what the test cannot see
    conformity: ConformityDecision | None = None  # the ISO 14253-1 decision with three outcomes (with_conformity)
    repeatability: Repeatability | None = None  # what the decision's U took for the arm's repeatability
    bar: Any = None  # calibrate.bar_test.BarTest: the independent artefact's length test, when probed

    @property
    def e_max_mm(self) -> float:
        w = self.length.worst
        return float(abs(self.length.error_mm[w])) if w is not None else float("nan")

    @property
    def e_rms_mm(self) -> float:
        e = self.length.error_mm
        return float(np.sqrt(np.mean(e**2))) if e.size else float("nan")

    @property
    def worst_location(self) -> LocationSpread | None:
        return max(self.locations, key=lambda s: s.spread_mm) if self.locations else None

    @property
    def l_max_mm(self) -> float | None:
        w = self.worst_location
        return w.spread_mm if w is not None else None

    def to_dict(self, include_pairs: bool = True) -> dict[str, Any]:
        lt = self.length
        w = lt.worst
        worst_pair = None
        if w is not None:
            a, b = int(lt.i[w]), int(lt.j[w])
            worst_pair = {
                "a": self.points[a].describe(), "b": self.points[b].describe(),
                "nominal_length_mm": float(lt.nominal_mm[w]), "measured_length_mm": float(lt.measured_mm[w]),
                "e_mm": float(lt.error_mm[w]), "mpe_mm": float(self.mpe.mpe_e_mm(lt.nominal_mm[w])),
            }
        wl = self.worst_location
        worst_loc = None
        if wl is not None:
            worst_loc = {
                "hole": wl.hole, "height_mm": wl.height_mm, "n_points": len(wl.members),
                "spread_mm": wl.spread_mm, "pose_ids": [self.points[k].pose_id for k in wl.members],
                "elbows": [self.points[k].elbow for k in wl.members],
                "mpe_mm": self.mpe.articulation_mm,
            }
        out: dict[str, Any] = {
            "calibration_id": self.calibration_id,
            "model": self.label,
            "n_points": len(self.points),
            "length": {
                "n_pairs": lt.n_pairs, "e_max_mm": self.e_max_mm if w is not None else None,
                "e_rms_mm": self.e_rms_mm if w is not None else None, "worst": worst_pair,
                "u_e_max_mm": self.u_e_max_mm,
            },
            "articulation": {
                "n_locations": len(self.locations), "l_max_mm": self.l_max_mm, "worst": worst_loc,
                "u_l_max_mm": self.u_l_max_mm,
                "locations": [
                    {"hole": s.hole, "height_mm": s.height_mm, "n_points": len(s.members), "spread_mm": s.spread_mm}
                    for s in self.locations
                ],
            },
            "mpe": {"length_a_mm": self.mpe.length_a_mm, "length_k": self.mpe.length_k,
                    "articulation_mm": self.mpe.articulation_mm},
            "guard_band_mm": self.guard_band_mm,
            "guard_band_l_mm": self.guard_band_mm if self.guard_band_l_mm is None else self.guard_band_l_mm,
            "test_uncertainty": None if self.test_uncertainty is None else self.test_uncertainty.to_dict(),
            "volume": None if self.volume is None else self.volume.to_dict(),
            "passed": self.passed,
            "failures": list(self.failures),
            "decision": None if self.conformity is None else self.conformity.outcome.value,
            "U_mm": None if self.conformity is None else self.conformity.U_mm,
            "conformity": None if self.conformity is None else self.conformity.to_dict(),
            "repeatability": None if self.repeatability is None else {
                "u_mm": self.repeatability.u_mm, "dof": self.repeatability.dof,
                "source": self.repeatability.source},
            "bar": None if self.bar is None else self.bar.to_dict(),
            "points": [
                {**p.describe(), "nominal_m": list(p.nominal_m), "measured_m": list(p.measured_m)}
                for p in self.points
            ],
        }
        if include_pairs:
            out["length"]["pairs"] = [
                {"a": int(a), "b": int(b), "nominal_length_mm": float(ln), "e_mm": float(e)}
                for a, b, ln, e in zip(lt.i, lt.j, lt.nominal_mm, lt.error_mm)
            ]
        return out


@dataclass(frozen=True)
class Sensitivity:
    """What the model's own uncertainty does to the points: ``jacobian`` (N, 3, P) d measured tip /
    d every fitted value and the model's P x P ``covariance`` (deg and m): P = 15, or 15 + 2m with
    encoder terms (:meth:`calibrate.arm.ArmModel.model_jacobian`, ``model_covariance``)."""

    jacobian: np.ndarray
    covariance: np.ndarray


def verify(
    points: Sequence[Point],
    mpe: VerificationConfig,
    *,
    guard_band_mm: float | None = 0.0,
    guard_band_l_mm: float | None = None,
    sensitivity: Sensitivity | None = None,
    calibration_id: int | None = None,
    label: str = "",
    uncertainty: Callable[[Sequence[Point], Sequence[LocationSpread]], UncertaintyBudget] | None = None,
) -> VerificationResult:
    """Run the length and articulation tests and decide.

    Parameters
    ----------
    points : sequence of Point
        The verification points measured with the model under test.
    mpe : VerificationConfig
        The MPEs.
    guard_band_mm : float
        Subtracted from every MPE before comparing (ISO 14253-1 conformance
        zone); 0 is simple acceptance.
    guard_band_l_mm : float, optional
        Subtracted from MPE_L instead (default: ``guard_band_mm``).
    sensitivity : Sensitivity, optional
        ``(N, 3, 15)`` d measured tip / d parameters and the model's 15x15
        covariance: give the uncertainty of the worst E and of L.
    calibration_id, label
        Which model, for the result.
    uncertainty : callable(points, locations) -> UncertaintyBudget, optional
        The test uncertainty; with it, ``guard_band_mm`` and ``guard_band_l_mm``
        may be given as None to take its U_E and U_L (a guard band by the
        test uncertainty).

    Raises
    ------
    InputError
        No point, or all points at one location (no length to test).
    """
    pts = tuple(points)
    if not pts:
        raise InputError("no verification points", remedy=Remedy.VERIFICATION_POSES)
    lt = length_test(pts)
    if lt.n_pairs == 0:
        raise InputError(f"all {len(pts)} verification points are at one location: the length test needs "
                         "points at two locations at least")
    spreads = tuple(articulation_test(pts))
    budget = None if uncertainty is None else uncertainty(pts, spreads)
    if guard_band_mm is None:
        guard_band_mm = 0.0 if budget is None else budget.U_e_mm
    if guard_band_l_mm is None:
        guard_band_l_mm = guard_band_mm if budget is None or budget.U_l_mm is None else budget.U_l_mm
    failures = []
    limit = mpe.mpe_e_mm(lt.nominal_mm) - guard_band_mm
    over = np.flatnonzero(np.abs(lt.error_mm) > limit + EPS_MM)
    if over.size:
        failures.append(f"{over.size} of {lt.n_pairs} lengths exceed MPE_E")
    if not spreads:
        failures.append("articulation test not done: no location has two points (take each in both elbows)")
    else:
        bad = [s for s in spreads if s.spread_mm > mpe.articulation_mm - guard_band_l_mm + EPS_MM]
        if bad:
            failures.append(f"{len(bad)} of {len(spreads)} locations spread more than MPE_L")
    u_e = u_l = None
    if sensitivity is not None:
        jac = np.asarray(sensitivity.jacobian, float)
        cov = np.asarray(sensitivity.covariance, float)
        w = lt.worst
        u_e = distance_uncertainty_mm(pts, int(lt.i[w]), int(lt.j[w]), jac, cov)
        if spreads:
            wl = max(spreads, key=lambda s: s.spread_mm)
            u_l = distance_uncertainty_mm(pts, wl.pair[0], wl.pair[1], jac, cov)
    return VerificationResult(
        points=pts, length=lt, locations=spreads, mpe=mpe, guard_band_mm=float(guard_band_mm),
        passed=not failures, failures=tuple(failures), calibration_id=calibration_id, label=label,
        u_e_max_mm=u_e, u_l_max_mm=u_l, test_uncertainty=budget,
        guard_band_l_mm=None if guard_band_l_mm == guard_band_mm else float(guard_band_l_mm),
    )


def verify_model(
    arm: ArmModel,
    poses: VerificationPoses,
    station: StationConfig,
    mpe: VerificationConfig,
    *,
    covariance: np.ndarray | None = None,
    calibration_id: int | None = None,
    label: str = "",
    bar: BarInput | None = None,
) -> VerificationResult:
    """:func:`verify` of ``poses`` measured with the model ``arm`` (its 15 parameters and its encoder
    terms; ``covariance`` the 15 parameters', the terms' own from ``arm.encoder``), with the test
    uncertainty of the station's plate and gauge blocks and the probing repeatability;
    the guard band (when ``mpe.guard_band``) is that test uncertainty, U_E on every MPE_E
    and U_L on MPE_L.  With ``covariance``, the prediction over the volume
    (:func:`with_volume`, conditioned on the points and on ``bar``'s lengths too); then the
    ISO 14253-1 decision (:func:`with_conformity`, over ``bar``'s positions too)."""
    points = poses.points(arm)
    sens = None
    if covariance is not None and len(points):
        sens = Sensitivity(measured_tips_jacobian(arm, poses.counts), arm.model_covariance(covariance))

    def budget(pts: Sequence[Point], locations: Sequence[LocationSpread]) -> UncertaintyBudget:
        return verification_uncertainty(pts, locations, station.plate.hole_tolerance_m, station.gauge_blocks.tolerance_m)

    guard = None if mpe.guard_band else 0.0
    result = verify(points, mpe, guard_band_mm=guard, guard_band_l_mm=guard, sensitivity=sens,
                    calibration_id=calibration_id, label=label, uncertainty=budget)
    if covariance is not None and np.all(np.isfinite(covariance)):
        lengths = None if bar is None else bar_length_observations(bar, arm, station)
        result = with_volume(result, arm, np.asarray(covariance, float), poses, station, lengths)
    return with_conformity(result, station, bar)


def with_volume(result: VerificationResult, arm: ArmModel, covariance15: np.ndarray, poses: VerificationPoses,
                station: StationConfig, lengths: LengthObserved | None = None) -> VerificationResult:
    """The result with the predicted worst length error over the whole volume, conditioned on what
    the verification points (and a bar's ``lengths``) measured
    (:func:`calibrate.worst_case.predicted_length_error`), and failed when its 95 % bound exceeds
    the MPE somewhere (``|E| + U_q > MPE_E``): the test passed where it looked, the model says it
    would not everywhere."""
    from calibrate.worst_case import observed_points, predicted_length_error

    seen = dataclasses.replace(observed_points(arm, poses.counts, poses.nominal_m, station), lengths=lengths)
    vol = predicted_length_error(arm, covariance15, station, result.mpe, observed=seen)
    failures = list(result.failures)
    if vol.worst_ratio_k2 > 1.0 + EPS_MM:
        failures.append(f"the volume the test did not measure: {vol.describe()}, beyond MPE_E")
    return dataclasses.replace(result, volume=vol, failures=tuple(failures), passed=not failures)


def plate_repeatability(points: Sequence[Point]) -> Repeatability | None:
    """The arm's repeatability from repeated seatings on the plate: points at one location in one
    elbow, taken more than once (None: no such repeat)."""
    groups: dict[tuple[tuple[str, float], str | None], list[tuple[float, float, float]]] = {}
    for p in points:
        groups.setdefault((p.location, p.elbow), []).append(p.measured_m)
    return pooled_repeatability([np.array(g) * 1e3 for g in groups.values()], "repeated seatings on the plate")


def combined_repeatability(parts: Sequence[Repeatability | None]) -> Repeatability | None:
    """Several repeatability estimates pooled by their degrees of freedom."""
    known = [r for r in parts if r is not None]
    if not known:
        return None
    dof = sum(r.dof for r in known)
    u = math.sqrt(sum(r.u_mm**2 * r.dof for r in known) / dof)
    return Repeatability(u, dof, " and ".join(r.source for r in known))


@dataclass(frozen=True)
class BarInput:
    """The independent artefact's seatings of a verification, and the test's temperature."""

    artefact: Any  # calibrate.artefact.ArtefactConfig
    seatings: tuple[Any, ...]  # calibrate.bar_test.BarSeating
    temperature: Any  # calibrate.conformity.Temperature


def bar_length_observations(bar: BarInput, arm: ArmModel, station: StationConfig) -> LengthObserved | None:
    """The bar's positions as observations of the calibration's error (for the prediction over the
    volume, :func:`calibrate.worst_case.conditioned`): each position whose two ends have seatings with
    counts gives ``measured - L(T) = g (J_B - J_A) dp + noise``, ``g`` the bar's direction and ``J``
    the mean of its end's seatings' Jacobians; the noise is the two ends' quantisation and seating
    (the plate points' ``tip_sigma``) and the bar's own U (certificate and temperature, k = 1).
    None without such a position."""
    from calibrate.conformity import bar_length_u_mm, corrected_length_mm
    from calibrate.worst_case import LengthObserved

    art = bar.artefact
    nominal_mm = corrected_length_mm(art.length_mm, art.cte_per_k, bar.temperature.t_c)
    _, u_cal, u_th, _ = bar_length_u_mm(nominal_mm, art.U_mm, art.cte_per_k, art.cte_u_per_k, bar.temperature, None)
    ends: dict[str, dict[str, list[tuple[float, float, float]]]] = {}
    for s in bar.seatings:
        if s.counts is not None:
            ends.setdefault(s.position, {"A": [], "B": []})[s.end].append(s.counts)
    rows, err, var = [], [], []
    for sides in ends.values():
        if not sides["A"] or not sides["B"]:
            continue
        ja, jb = arm.model_jacobian(np.array(sides["A"], float)), arm.model_jacobian(np.array(sides["B"], float))
        a, b = arm.tip_m(np.array(sides["A"], float)).mean(axis=0), arm.tip_m(np.array(sides["B"], float)).mean(axis=0)
        measured_m = float(np.linalg.norm(b - a))
        if not measured_m > 0.0:  # both ends read alike (one cone seated twice): no direction to observe along
            continue  # (the bar test still reports the position's length error)
        g = (b - a) / measured_m
        q = arm.quantisation_covariance_m2(jac=ja).mean(axis=0) + arm.quantisation_covariance_m2(jac=jb).mean(axis=0)
        rows.append(g @ (jb.mean(axis=0) - ja.mean(axis=0)))
        err.append(measured_m - nominal_mm * 1e-3)
        var.append(float(g @ q @ g) + 2.0 * station.calibration.tip_sigma_m**2 + ((u_cal**2 + u_th**2) * 1e-6))
    if not rows:
        return None
    return LengthObserved(np.array(rows), np.array(err), np.array(var))


def with_conformity(result: VerificationResult, station: StationConfig, bar: BarInput | None = None
                    ) -> VerificationResult:
    """The result with its ISO 14253-1 decision (conforms, does_not_conform, not_proven) over
    every test value: each plate length's |E| against MPE_E(L), each spread against MPE_L and, with
    ``bar`` (its seatings), each bar position's |E| (:func:`calibrate.bar_test.bar_test`).

    Each value's U (k = 2) is the test's: the plate's holes and gauge blocks (or the bar's
    certificate and temperature) and the arm's repeatability from repeated seatings (at one
    location in one elbow, on the plate or the bar's ends).  Without a repeated seating the
    articulation test's scatter stands in for it (an upper bound: it holds the model's
    elbow-to-elbow error).  The prediction over the volume the test did not measure is a value
    of its own with its own U (:func:`volume_value`): it keeps a result from ``conforms`` when
    its 95 % bound exceeds MPE_E (``worst_ratio_k2 > 1``), never makes it ``does_not_conform``:
    only a measured value beyond MPE + U does.
    """
    from calibrate.bar_test import bar_repeatability, bar_test

    pts = result.points
    repeat = combined_repeatability([plate_repeatability(pts), None if bar is None else bar_repeatability(bar.seatings)])
    if repeat is None and result.test_uncertainty is not None and result.test_uncertainty.u_probe_mm is not None:
        tu = result.test_uncertainty
        repeat = Repeatability(float(tu.u_probe_mm or 0.0), tu.probe_dof,
                               "the articulation test's scatter (no repeated seating: an upper bound)")
    u_rep = 0.0 if repeat is None else repeat.u_mm
    u_hole = station.plate.hole_tolerance_m * 1e3 / math.sqrt(3.0)
    u_gauge = station.gauge_blocks.tolerance_m * 1e3 / math.sqrt(3.0)
    lt = result.length
    U_e = COVERAGE_K * math.sqrt(2.0 * (u_hole**2 + u_gauge**2 + u_rep**2))
    U_l = COVERAGE_K * math.sqrt(2.0) * u_rep
    mpe = result.mpe
    groups = [ValueGroup("plate length", np.abs(lt.error_mm), np.asarray(mpe.mpe_e_mm(lt.nominal_mm), float),
                         np.full(lt.n_pairs, U_e),
                         tuple(f"{pts[int(a)].describe_short()} - {pts[int(b)].describe_short()}"
                               for a, b in zip(lt.i, lt.j)))]
    if result.locations:
        groups.append(ValueGroup("articulation", np.array([s.spread_mm for s in result.locations]),
                                 np.full(len(result.locations), mpe.articulation_mm),
                                 np.full(len(result.locations), U_l),
                                 tuple(f"{s.hole} @ {s.height_mm:g} mm" for s in result.locations)))
    tested = None
    if bar is not None:
        tested = bar_test(bar.artefact, bar.seatings, mpe, bar.temperature, repeat)
        groups.append(tested.test_values())
    vol = result.volume
    if vol is not None:
        groups.append(volume_value(vol.worst_ratio, vol.worst_ratio_k2, vol.worst_length_mm, mpe))
    unproven = []
    if not result.locations:
        unproven.append("articulation test not done: no location has two points")
    decision = decide(groups, unproven=unproven)
    return dataclasses.replace(result, conformity=decision, repeatability=repeat, bar=tested)


def volume_value(ratio: float, bound: float, length_mm: float, mpe: VerificationConfig) -> ValueGroup:
    """The prediction over the volume as a test value that cannot reject: the median over the
    calibration's error samples of the worst ``(|E| + U_q) / MPE_E`` (``ratio``: ``worst_ratio``), its
    U the distance to their 95 % bound (``bound - ratio``: ``worst_ratio_k2 - worst_ratio``), both in mm
    at the MPE of ``length_mm``, the length that is most often the worst.  It conforms when
    ``bound <= 1``."""
    length = float(length_mm)
    m = float(mpe.mpe_e_mm(length)) if math.isfinite(length) else float(mpe.length_a_mm)
    return ValueGroup("volume prediction", np.array([ratio * m]), np.array([m]), np.array([max(bound - ratio, 0.0) * m]),
                      (f"worst length over the volume (about {length:.0f} mm)",), rejects=False)


def worse_beyond_uncertainty(candidate: VerificationResult, active: VerificationResult,
                             k: float = COVERAGE_K) -> list[str]:
    """Which of E max and L max of ``candidate`` are worse than ``active``'s by more than
    k times their combined uncertainty (an empty list: not worse)."""
    worse = []

    def check(name: str, c: float | None, a: float | None, uc: float | None, ua: float | None) -> None:
        if c is None or a is None:
            return
        u = math.hypot(uc or 0.0, ua or 0.0)
        if c - a > k * u:
            worse.append(f"{name} {c:.3f} mm against {a:.3f} mm (k = {k:g} combined uncertainty {k * u:.3f} mm)")

    check("E max", candidate.e_max_mm, active.e_max_mm, candidate.u_e_max_mm, active.u_e_max_mm)
    check("L max", candidate.l_max_mm, active.l_max_mm, candidate.u_l_max_mm, active.u_l_max_mm)
    return worse


# -------------------------------------------------- uncertainty over the plate


@dataclass(frozen=True)
class PlateUncertainty:
    """Predicted expanded uncertainty (k = 2) of the measured tip at every hole of one height.

    ``u_mm[row, column, elbow]`` is ``k * sqrt(trace(J C Jᵀ))`` in mm: J the
    tip's Jacobian w.r.t. the parameters at the pose (found by inverse
    kinematics of the calibrated arm), C the calibration's covariance; NaN
    where the elbow cannot reach the hole.  The calibration's share only:
    the encoders' quantisation comes on top.
    """

    height_mm: float
    columns: str
    rows: int
    elbows: tuple[str, ...]
    u_mm: np.ndarray  # (rows, columns, elbows)

    @property
    def worst_mm(self) -> np.ndarray:
        """(rows, columns): the worse elbow at each hole."""
        with np.errstate(all="ignore"):
            return np.nanmax(self.u_mm, axis=2)


def plate_uncertainty(params15: np.ndarray, covariance15: np.ndarray, station: StationConfig,
                      k: float = COVERAGE_K) -> list[PlateUncertainty]:
    """:class:`PlateUncertainty` for every plate height."""
    from calibrate.ik import ELBOWS, inverse_kinematics_many_deg
    from calibrate.jacobian import joint_space_jacobian
    from calibrate.station import plate_hole

    p = np.asarray(params15, float)
    cov = np.asarray(covariance15, float)
    plate = station.plate
    out = []
    for h in plate.heights_mm:
        tips = np.array([plate_hole(plate, f"{col}{r + 1}", h).position_m
                         for r in range(plate.rows) for col in plate.columns], dtype=float)
        u = np.full((plate.rows * len(plate.columns), len(ELBOWS)), np.nan)
        for e, elbow in enumerate(ELBOWS):  # every hole at once; a hole out of reach stays NaN
            theta, reached = inverse_kinematics_many_deg(p, tips, elbow, station)
            if reached.any():
                jac = joint_space_jacobian(p, theta[reached])  # (M, 3, 15) m per unit
                var = np.einsum("mij,jk,mik->m", jac, cov, jac)
                u[reached, e] = k * np.sqrt(np.maximum(var, 0.0)) * 1e3
        out.append(PlateUncertainty(float(h), plate.columns, plate.rows, tuple(ELBOWS),
                                    u.reshape(plate.rows, len(plate.columns), len(ELBOWS))))
    return out


def correlation_matrix(covariance15: np.ndarray, which: np.ndarray) -> np.ndarray:
    """Correlations of the parameters selected by the boolean mask ``which`` (NaN where a variance is 0)."""
    cov = np.asarray(covariance15, float)[np.ix_(which, which)]
    sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    with np.errstate(divide="ignore", invalid="ignore"):
        return cov / np.outer(sd, sd)
