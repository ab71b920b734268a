"""A verification result's JSON form read once into typed records, as the certificate reads it."""

import pytest
from pydantic import ValidationError

from daq.nightly.verification_model import VerificationRecord

POINT_A = {"pose_id": 36, "hole": "J15", "height_mm": 0.0, "elbow": "down"}
POINT_B = {"pose_id": 51, "hole": "J8", "height_mm": 40.0, "elbow": "up"}
DOCUMENT = {
    "calibration_id": 3, "model": "candidate", "n_points": 4,
    "length": {"n_pairs": 2, "e_max_mm": 2.1, "e_rms_mm": 0.7, "u_e_max_mm": 0.25,
               "worst": {"a": POINT_A, "b": POINT_B, "nominal_length_mm": 145.6, "measured_length_mm": 147.7,
                         "e_mm": 2.1, "mpe_mm": 3.79},
               "pairs": [{"a": 0, "b": 1, "nominal_length_mm": 145.6, "e_mm": 2.1}]},
    "articulation": {"n_locations": 1, "l_max_mm": 1.9, "u_l_max_mm": 0.19,
                     "worst": {"hole": "E8", "height_mm": 40.0, "n_points": 2, "spread_mm": 1.9,
                               "pose_ids": [47, 48], "elbows": ["up", None], "mpe_mm": 4.0},
                     "locations": [{"hole": "E8", "height_mm": 40.0, "n_points": 2, "spread_mm": 1.9}]},
    "guard_band_mm": 0.0, "guard_band_l_mm": 0.1,
    "test_uncertainty": {"k": 2.0, "u_hole_mm": 0.01, "u_gauge_mm": 0.002, "u_probe_mm": None, "probe_dof": 0,
                         "U_e_mm": 0.03, "U_l_mm": None},
    "passed": False, "failures": ["E 2.1 mm over MPE"],
    "conformity": {"decision": "not_proven", "U_mm": 0.03, "reasons": ["the volume"],
                   "governing": {"kind": "length", "what": "J15-J8", "value_mm": 2.1, "mpe_mm": 3.79, "U_mm": 0.03}},
    "repeatability": {"u_mm": 0.05, "dof": 13, "source": "the articulation test"},
    "bar": None,
    "volume": {"worst_e_mm": 1.2, "worst_e_k2_mm": 1.6, "worst_ratio_k2": 0.42, "where": "A1 - P16",
               "a key the pages do not read": 1},
    "mpe": {"length_a_mm": 3.5, "length_k": 500.0, "articulation_mm": 4.0},
}


def test_every_part_the_pages_state_is_an_attribute():
    v = VerificationRecord.parse(DOCUMENT)
    assert v.length.worst is not None and v.length.worst.b.hole == "J8" and v.length.worst.e_mm == 2.1
    assert v.length.pairs is not None and v.length.pairs[0].nominal_length_mm == 145.6
    assert v.articulation.worst is not None and v.articulation.worst.elbows == ("up", None)
    assert v.test_uncertainty is not None and v.test_uncertainty.U_l_mm is None
    assert v.conformity is not None and v.conformity.governing is not None
    assert v.conformity.governing.what == "J15-J8" and v.conformity.reasons == ("the volume",)
    assert v.repeatability is not None and v.repeatability.dof == 13
    assert (v.passed, v.failures, v.bar, v.guard_band_of_l_mm) == (False, ("E 2.1 mm over MPE",), None, 0.1)
    assert v.volume is not None and (v.volume.worst_e_k2_mm, v.volume.where) == (1.6, "A1 - P16")
    assert v.mpe is not None and (v.mpe.length_k, v.mpe.articulation_mm) == (500.0, 4.0)


def test_a_result_stored_before_a_part_existed_reads_with_that_part_none():
    old = {k: DOCUMENT[k] for k in ("n_points", "guard_band_mm", "passed")}
    old["length"] = {k: v for k, v in DOCUMENT["length"].items() if k != "pairs"}
    old["articulation"] = DOCUMENT["articulation"]
    v = VerificationRecord.parse(old)
    assert (v.length.pairs, v.test_uncertainty, v.conformity, v.repeatability) == (None, None, None, None)
    assert (v.volume, v.mpe) == (None, None)
    assert v.guard_band_of_l_mm == 0.0  # the length test's, when L has none of its own


def test_a_document_that_is_not_a_verification_result_is_refused():
    with pytest.raises(ValidationError):
        VerificationRecord.parse({"n_points": 4, "passed": True})
    with pytest.raises(ValidationError):
        VerificationRecord.parse({**DOCUMENT, "length": {**DOCUMENT["length"], "n_pairs": "many"}})


def test_a_verification_with_a_bar_reads_into_the_conformity_section():
    """From a real result (plate and bar) to the certificate's section, through the record."""
    import datetime as dt

    import numpy as np

    from calibrate.arm import ArmModel
    from calibrate.artefact import POSITIONS, ArtefactConfig
    from calibrate.bar_test import BarSeating
    from calibrate.conformity import Temperature
    from calibrate.mpe import VerificationConfig
    from calibrate.params import nominal_vector
    from calibrate.simulate import simulate_bar_seatings
    from calibrate.station import StationConfig
    from calibrate.verification import (
        BarInput,
        make_points,
        measured_tips_m,
        verify,
        with_conformity,
    )
    from daq.nightly.conformity_pages import conformity_html

    station = StationConfig()
    bar = ArtefactConfig(name="bar-200", length_mm=200.0, U_mm=0.002, certificate="K-1",
                         calibrated_on=dt.date(2026, 4, 12))
    p = nominal_vector(station)
    plan = [(pos.name, e, "up") for pos in POSITIONS for e in "AB"] + [("P1", "A", "up"), ("P1", "B", "up")]
    counts = simulate_bar_seatings(p, station, 200.0, plan, np.random.default_rng(8), jitter_counts=0.3)
    seat = tuple(BarSeating(n, e, el, tuple(t)) for (n, e, el), t in zip(plan, measured_tips_m(ArmModel.of(p, station), counts)))
    nominal = np.array([[-0.3, -0.14, 0.0], [-0.12, 0.14, 0.08], [-0.3, -0.14, 0.0]])
    pts = make_points(np.zeros((3, 3)), nominal, ArmModel.of(p, station), [1, 2, 3], ["A1", "J15", "A1"], [0.0, 80.0, 0.0],
                      ["up", "up", "up"])
    pts = [type(q)(q.pose_id, q.hole, q.height_mm, q.elbow, q.nominal_m, q.nominal_m) for q in pts]
    result = with_conformity(verify(pts, VerificationConfig()), station,
                             BarInput(bar, seat, Temperature.of(20.0, (18.0, 22.0), 0.3)))
    v = VerificationRecord.parse(result.to_dict())
    assert v.bar is not None and [x.position for x in v.bar.positions] == [pos.name for pos in POSITIONS]
    assert v.conformity is not None and v.conformity.decision == result.conformity.outcome.value
    page = conformity_html(v)
    assert "Independent artefact: length bar bar-200, 200.0000 mm at 20 °C (certificate K-1), at 20.0 °C (entered)" in page
    assert page.count("<tr><td>P") == len(POSITIONS)
