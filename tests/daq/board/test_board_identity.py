"""A board is told by its serial's bytes, and a board whose serial says nothing is not the station's."""

from __future__ import annotations

import pytest

from calibrate.errors import CaptureRefused
from daq.enc3.codec import _INFO, FrameType, Info, decode_payload, serial_problem
from daq.service.commands import StationService
from daq.settings import Settings


def _info(raw: bytes) -> Info:
    frame = decode_payload(FrameType.INFO, _INFO.pack(1, 1, 4, 3, 10, raw.ljust(8, b"\0"), 500))
    assert isinstance(frame, Info)
    return frame


def test_serials_that_decode_to_the_same_text_are_different_boards():
    a, b = _info(b"ENC3\xff042"), _info(b"ENC3\xfe042")  # both "ENC3\ufffd042" when decoded with replacement
    assert a.serial != b.serial
    assert a.encode() != b.encode() and _info(b"ENC3\xff042").encode() == a.encode()  # the bytes, round trip
    assert _info(b"ENC3-042").serial == "ENC3-042"  # a printable serial reads as it is
    assert _info(b"ENC3\\x41").serial != _info(b"ENC3A").serial  # a backslash in a serial is one of its bytes


@pytest.mark.parametrize("raw, why", [
    (b"", "empty"), (b"\0" * 8, "empty"), (b"    ", "empty"),
    (b"EN\x07C3", "not printable"), (b"ENC\0\0042", "not printable"), (b"ENC3\xe9", "not printable"),
])
def test_an_empty_or_unprintable_serial_is_unidentifiable(raw, why):
    assert why in (serial_problem(_info(raw).serial) or "")


def test_a_printable_serial_identifies_its_board():
    assert serial_problem(_info(b"ENC3-042").serial) is None


class _Driver:
    def __init__(self, info: Info):
        self.info = info


@pytest.mark.parametrize("raw", [b"\0" * 8, b"EN\x1bC3"])
def test_a_board_that_cannot_be_identified_stores_nothing_and_claims_no_station(tmp_path, raw):
    service = StationService(Settings(db=tmp_path / "armcal.sqlite", socket=tmp_path / "armcal.sock",
                                      port="/dev/null"))
    service.open_database()
    try:
        service.driver = _Driver(_info(raw))  # type: ignore[assignment]
        with pytest.raises(CaptureRefused, match=r"the board answering cannot be identified: its serial .* is "
                                                 r"(empty|not printable).*: nothing stored") as refused:
            service._check_board()
        assert refused.value.detail["reason"] == "unidentified_board"
        assert service._db().board.get() is None  # no board claimed the station
    finally:
        service.driver = None
        service.close()
