"""A verification result as the report reads it: typed frozen records, parsed once at the edge.

:meth:`calibrate.verification.VerificationResult.to_dict` is the result's JSON form (what
``armcal verify --json`` prints and the store keeps). The certificate and the conformity page
take it here, once, with :meth:`VerificationRecord.parse`, and read attributes from then on
(``v.length.e_max_mm``, not ``v["length"]["e_max_mm"]``). The records hold what the pages
state; a key the pages do not use is left in the JSON. A result stored before a part existed
(no conformity decision, no test uncertainty, no pairs) parses with that part None.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class _Record(BaseModel):
    """A frozen record of a part of the JSON form; keys it does not name are ignored."""

    model_config = ConfigDict(frozen=True, extra="ignore")


class PointRef(_Record):
    """A verification point as the result names it."""

    pose_id: int | None = None
    hole: str | None = None
    height_mm: float | None = None
    elbow: str | None = None


class WorstPair(_Record):
    """The pair of points with the largest length error E."""

    a: PointRef
    b: PointRef
    nominal_length_mm: float
    measured_length_mm: float
    e_mm: float
    mpe_mm: float


class PairError(_Record):
    """One length of the length test (``a``, ``b``: the points' indices)."""

    a: int
    b: int
    nominal_length_mm: float
    e_mm: float


class LengthFigures(_Record):
    """The length test: E over every pair of points at two locations."""

    n_pairs: int
    e_max_mm: float | None = None
    e_rms_mm: float | None = None
    worst: WorstPair | None = None
    u_e_max_mm: float | None = None  # 1-sigma of the worst E from the model covariance
    pairs: tuple[PairError, ...] | None = None  # None: stored without its pairs


class LocationSpread(_Record):
    """One location of the articulation test and the spread of its points."""

    hole: str
    height_mm: float
    n_points: int
    spread_mm: float


class WorstLocation(LocationSpread):
    """The location with the largest spread, with its points' poses and elbows."""

    pose_ids: tuple[int | None, ...] = ()
    elbows: tuple[str | None, ...] = ()
    mpe_mm: float


class ArticulationFigures(_Record):
    """The articulation test: the spread L of each location's points."""

    n_locations: int
    l_max_mm: float | None = None
    worst: WorstLocation | None = None
    u_l_max_mm: float | None = None  # 1-sigma of the worst spread from the model covariance
    locations: tuple[LocationSpread, ...] = ()


class TestUncertainty(_Record):
    """The test's expanded uncertainty U and its budget (standard uncertainties of one point, mm)."""

    __test__ = False  # a record, not a pytest class

    k: float
    u_hole_mm: float
    u_gauge_mm: float
    u_probe_mm: float | None = None
    probe_dof: int
    U_e_mm: float
    U_l_mm: float | None = None


class Governing(_Record):
    """The test value that governs the decision."""

    kind: str
    what: str
    value_mm: float
    mpe_mm: float
    U_mm: float


class ConformityFigures(_Record):
    """The ISO 14253-1 decision with three outcomes."""

    decision: str  # a calibrate.conformity.Conformity value
    U_mm: float | None = None
    governing: Governing | None = None
    reasons: tuple[str, ...] = ()


class RepeatabilityFigures(_Record):
    """What the decision's U took for the arm's repeatability."""

    u_mm: float
    dof: int
    source: str


class BarLength(_Record):
    """One position of the independent artefact's length test."""

    position: str
    n_a: int
    n_b: int
    measured_mm: float
    e_mm: float
    mpe_mm: float
    U_mm: float


class BarFigures(_Record):
    """The independent artefact's (a ball bar's, a step gauge's) length test."""

    artefact: str
    kind: str
    calibrated_length_mm: float
    certificate: str | None = None
    temperature_c: float
    temperature_entered: bool
    u_cal_mm: float
    u_thermal_mm: float
    u_repeat_mm: float
    positions: tuple[BarLength, ...] = ()


class MpeFigures(_Record):
    """The MPEs the result was judged against: ``MPE_E = length_a_mm + L / length_k``, ``MPE_L``."""

    length_a_mm: float
    length_k: float
    articulation_mm: float


class VolumeFigures(_Record):
    """The prediction over the volume the test did not measure (:class:`calibrate.worst_case.VolumeLengthError`)."""

    worst_e_mm: float
    worst_e_k2_mm: float
    worst_ratio_k2: float
    where: str
    allowed_for: tuple[str, ...] = ()  # the encoder harmonics the calibration could not hold, allowed for


class VerificationRecord(_Record):
    """A verification result (``VerificationResult.to_dict()``) as the report reads it."""

    calibration_id: int | None = None
    model: str = ""
    n_points: int
    length: LengthFigures
    articulation: ArticulationFigures
    guard_band_mm: float
    guard_band_l_mm: float | None = None  # None: a result stored before L had a guard band of its own
    test_uncertainty: TestUncertainty | None = None
    passed: bool
    failures: tuple[str, ...] = ()
    conformity: ConformityFigures | None = None
    repeatability: RepeatabilityFigures | None = None
    bar: BarFigures | None = None
    mpe: MpeFigures | None = None  # None: a result stored without its MPEs
    volume: VolumeFigures | None = None  # None: no prediction over the volume

    @classmethod
    def parse(cls, document: object) -> VerificationRecord:
        """The record of a verification result's JSON form (a ``pydantic.ValidationError`` when it is
        not one)."""
        return cls.model_validate(document)

    @property
    def guard_band_of_l_mm(self) -> float:
        """The guard band of the articulation test (that of the length test when not stated)."""
        return self.guard_band_mm if self.guard_band_l_mm is None else self.guard_band_l_mm
