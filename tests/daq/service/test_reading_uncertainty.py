"""The live reading's ± (the capture toolbar) is armcal measure's uncertainty, as one radius."""

import time
from types import SimpleNamespace

import numpy as np

from calibrate.arm import prior_covariance
from calibrate.params import nominal_vector
from calibrate.station import StationConfig
from daq.nightly.measure import measurement
from daq.service.commands import StationService
from daq.settings import Settings
from daq.store.record import CalibrationRecord, FitRecord

STATION = StationConfig()
COUNTS = (500, 980, 330)


def _daemon(cal, monkeypatch):
    """A service whose store's calibration in service is ``cal`` (read as the daemon reads it: its head)."""
    service = StationService(Settings(tag_tolerance_mm=1.0, tag_tolerance_nominal_mm=8.0, station=STATION))
    service.store = SimpleNamespace(calibrations=SimpleNamespace(active_head=lambda: cal))
    return service


def reading_dict(service, reading):
    return service.reading_dict(reading)


def _reading():
    return SimpleNamespace(seq=1, t_us=0, flags=0, words=list(COUNTS), counts=list(COUNTS), valid=[True] * 3,
                           reasons=[""] * 3, warnings=[False] * 3, host_utc="2026-01-01T00:00:00Z",
                           host_monotonic_s=time.monotonic())


def _radius_mm(m):
    return float(np.linalg.norm(m.sigma_m) * 1e3)


def test_before_any_calibration_the_toolbar_carries_the_prior_like_measure(monkeypatch):
    nominal = nominal_vector(STATION)
    live = reading_dict(_daemon(None, monkeypatch), _reading())
    m = measurement(COUNTS, nominal, None, STATION, "nominal")
    assert m.covariance_source.startswith("prior")
    assert live["tip_u_mm"] == round(_radius_mm(m), 3)
    # the prior dominates: far more than the quantisation alone
    q_mm = float(np.linalg.norm(m.sigma_quantisation_m) * 1e3)
    assert live["tip_u_mm"] > 10 * q_mm


def test_with_a_calibration_the_toolbar_carries_its_covariance_like_measure(monkeypatch):
    values = nominal_vector(STATION)
    cov = prior_covariance(STATION) * 1e-4  # a well-determined calibration
    cal = SimpleNamespace(id=7, values=values.tolist(), record=CalibrationRecord(fit=FitRecord(covariance=cov.tolist())))
    live = reading_dict(_daemon(cal, monkeypatch), _reading())
    m = measurement(COUNTS, values, cov, STATION, "calibration 7")
    assert live["model"] == "calibration 7"
    assert live["tip_u_mm"] == round(_radius_mm(m), 3)
    nominal_live = reading_dict(_daemon(None, monkeypatch), _reading())
    assert live["tip_u_mm"] < nominal_live["tip_u_mm"] / 10


def test_a_calibration_with_encoder_terms_draws_the_live_tip_with_them_like_measure(monkeypatch):
    """The daemon's live tip, its angles and its ± come from the calibration's whole model: its encoder
    terms too, as armcal measure reads it; a capture's tag check and a seating's tip use the same model."""
    from calibrate.encoder_model import EncoderTerms
    from calibrate.station import plate_hole
    from daq.service import capture
    from daq.service.capture import SeatTarget

    values = nominal_vector(STATION)
    cov = prior_covariance(STATION) * 1e-4
    terms = EncoderTerms(((3, 1),), np.array([0.3, -0.2]), np.eye(2) * 1e-4)
    fit = FitRecord(covariance=cov.tolist(), encoder_terms=terms.to_dict())
    cal = SimpleNamespace(id=9, values=values.tolist(), record=CalibrationRecord(fit=fit))
    live = reading_dict(_daemon(cal, monkeypatch), _reading())
    m = measurement(COUNTS, values, cov, STATION, "calibration 9", terms)
    plain = measurement(COUNTS, values, cov, STATION, "calibration 9")
    assert live["tip_m"] == [round(v, 6) for v in m.tip_m] and m.tip_m != plain.tip_m
    assert live["tip_u_mm"] == round(_radius_mm(m), 3)
    hole = plate_hole(STATION.plate, "E8", 40.0)
    with_terms = capture.check_position(STATION, values, COUNTS, hole, 1.0, encoder=terms)
    assert with_terms.tip_m == m.tip_m and capture.check_position(STATION, values, COUNTS, hole, 1.0).tip_m == plain.tip_m
    tip, _, _ = capture.seat_problem(STATION, values, COUNTS, SeatTarget("bar", "P1", "A", hole.position_m), 1.0, terms)
    assert tip == m.tip_m
