"""The tests of ``armcal sim --firmware``'s board that each board runs: the core on CPython
(test_sim_firmware.py) and the core in MicroPython under Node (test_sim_firmware_micropython.py).

Not a test module: each of those two files takes these tests with ``import *``
and sets ``board = board_fixture(KIND)``, so that each board is started once for
its file and the two files run on two workers side by side.

First a client that knows only the protocol spec (``spec_client.py``) checks
what the spec says: IDENT -> INFO, START -> ACK then paced SAMPLEs with valid
CRCs and consecutive seq, READ, STOP -> ACK with no streamed sample after it,
a watchdog reset (BOOT 1, seq from 0, not streaming) and a host that stops
reading (OVERRUN, then recovery).  Then the daemon captures a whole
calibration through the same board: eight poses over the three heights and
both elbows, a watchdog reset in the middle (BOOT, the stream started again,
nothing lost) and a host that stops reading for a while (the firmware
overruns, the daemon counts it and goes on).  Short settle windows at 250 Hz
keep it brief.
"""

from __future__ import annotations

import itertools
import threading

import pytest
from daemon_support import move_to, running_daemon, settings_for
from support import wait_for

from daq.enc3.codec import EncoderWord
from daq.service.ipc import DaemonClient
from daq.store.storage import open_store
from firmware_sim.api import BoardSpec
from firmware_sim.faults import Fault
from firmware_sim.firmware_engine import FirmwareBoard
from tests.firmware.node import require_micropython
from tests.firmware.spec_client import SpecClient, sample

__all__ = [
    "client",
    "test_a_client_of_the_spec_sees_a_conforming_board",
    "test_a_host_that_stops_reading_gets_overrun_then_recovery",
    "test_a_watchdog_reset_says_boot_and_restarts_seq",
    "test_a_whole_calibration_through_the_firmware_with_a_watchdog_reset_and_a_host_that_stops_reading",
]

IDENT, START, STOP, READ, SAMPLE, INFO, ACK, BOOT = 0x01, 0x02, 0x03, 0x04, 0x10, 0x11, 0x12, 0x13
RATE_HZ = 200
PLAN = [("B3", 0.0, "up"), ("H12", 40.0, "down"), ("E7", 80.0, "up"), ("I2", 0.0, "down"),
        ("A14", 40.0, "up"), ("F9", 80.0, "down"), ("C5", 0.0, "up"), ("G10", 40.0, "down")]


def board_fixture(kind: str):
    """The module's ``board`` fixture: the firmware's core on ``kind`` ("cpython" or "micropython"),
    started once for the file that assigns it."""

    @pytest.fixture(scope="module")
    def board(tmp_path_factory):
        if kind == "micropython":
            require_micropython()
        link = tmp_path_factory.mktemp(kind) / "enc3"
        fw = FirmwareBoard(BoardSpec(seed=3), link=link, micropython=kind == "micropython").start()
        yield fw
        fw.stop()

    return board


@pytest.fixture
def client(board):
    """A spec client on the board, which starts each test stopped and drained.

    Drained up to the INFO of an IDENT sent after the STOP: the board answers in order, so every
    answer left from the test before (its last STOP's ACK may still be on its way) comes first,
    and a test's next ACK is its own however late a loaded machine delivers the old ones.
    """
    spec = SpecClient(board.link)
    spec.send(STOP)
    spec.send(IDENT)
    spec.until(INFO)
    yield board, spec
    spec.send(STOP)
    spec.close()


def _samples(frames):
    return [sample(p) for t, p in frames if t == SAMPLE]


def _assert_accounted(samples, period_us: int) -> None:
    """The spec's rule between each two samples: seq one on, or a gap the OVERRUN flag owns up to.

    A busy machine may hold the reading thread up long enough for the board to drop samples;
    what the board must never do is lose one silently or stamp it with a wrong time.
    """
    for a, b in itertools.pairwise(samples):
        gap = (b[0] - a[0]) & 0xFFFF
        assert gap >= 1 and (gap == 1) != bool(b[2] & 0x02), (a[:3], b[:3])
        assert (b[1] - a[1]) & 0xFFFFFFFF == gap * period_us or not b[2] & 0x01, (a[:3], b[:3])


def test_a_client_of_the_spec_sees_a_conforming_board(client):
    _board, spec = client
    spec.send(IDENT)
    info = next(p for t, p in spec.until(INFO) if t == INFO)
    proto, _fw_major, _fw_minor, n_enc, bits = info[:5]
    serial, max_rate = info[5:13], int.from_bytes(info[13:15], "little")
    assert (proto, n_enc, bits) == (1, 3, 10) and serial.rstrip(b"\0") and max_rate == 500
    spec.send(START, RATE_HZ.to_bytes(2, "little"))
    got = spec.until(ACK)
    assert got[-1] == (ACK, bytes((START, 0)))
    streamed = spec.samples_until(lambda got: len(got) >= 20, seconds=15.0)
    assert all(s[2] & 0x01 for s in streamed)
    spec.send(STOP)
    tail = spec.until(ACK)
    assert tail[-1] == (ACK, bytes((STOP, 0)))
    assert not _samples(spec.frames_for(0.1))
    spec.send(READ)
    read = _samples(spec.until(SAMPLE))
    assert len(read) == 1 and not read[0][2] & 0x01                  # a READ answer: flag bit 0 clear
    _assert_accounted(streamed + _samples(tail) + read, 1_000_000 // RATE_HZ)
    assert spec.bad_crc == 0
    spec.send(START, (max_rate + 1).to_bytes(2, "little"))
    assert spec.until(ACK)[-1] == (ACK, bytes((START, 1)))


def test_a_watchdog_reset_says_boot_and_restarts_seq(client):
    board, spec = client
    spec.send(START, RATE_HZ.to_bytes(2, "little"))
    assert spec.until(ACK)[-1] == (ACK, bytes((START, 0)))   # streaming when the reset comes
    board.inject(Fault.RESET, reason="watchdog")
    frames = spec.until(BOOT)
    assert frames[-1] == (BOOT, bytes((1,)))
    assert not _samples(spec.frames_for(0.1))       # not streaming after a reset
    spec.send(READ)
    assert _samples(spec.until(SAMPLE))[0][0] == 0  # seq restarts at 0


def test_a_host_that_stops_reading_gets_overrun_then_recovery(client):
    board, spec = client
    spec.send(START, (500).to_bytes(2, "little"))
    assert spec.until(ACK)[-1] == (ACK, bytes((START, 0)))
    drops = board.stats.get("internal_drops", 0)
    wait_for(lambda: board.stats.get("internal_drops", 0) > drops,  # the host reads nothing meanwhile
             what="the firmware to drop samples it has no room for")
    got = spec.samples_until(  # the backlog, the first sample after the drops, then a few more
        lambda got: any(g[2] & 0x02 for g in got[:-5]), seconds=15.0)
    spec.send(STOP)
    spec.until(ACK)
    assert any(s[2] & 0x02 for s in got)
    _assert_accounted(got, 1_000_000 // 500)                      # every drop owned up to, no time lost


class _PausableSerial:
    """The driver's port, whose reads wait while the host is made to stop reading."""

    def __init__(self, ser, reading: threading.Event) -> None:
        self._ser, self._reading = ser, reading

    def __getattr__(self, name):
        return getattr(self._ser, name)

    @property
    def in_waiting(self) -> int:
        self._reading.wait(5.0)
        return self._ser.in_waiting

    def read(self, n: int = 1) -> bytes:
        self._reading.wait(5.0)
        return self._ser.read(n)


@pytest.mark.slow
def test_a_whole_calibration_through_the_firmware_with_a_watchdog_reset_and_a_host_that_stops_reading(
        board, tmp_path):
    reading = threading.Event()
    reading.set()
    settings = settings_for(tmp_path, board, rate_hz=250, settle_s=0.1)
    with running_daemon(settings, operator="ana") as daemon, DaemonClient(settings.socket) as client:
        done = []

        def capture(i: int) -> None:
            hole, height, elbow = PLAN[i]
            counts = move_to(board, client, hole, height, elbow)
            done.append((counts, client.request("capture", timeout_s=30, hole=hole, height_mm=height)))

        for i in range(3):
            capture(i)
        board.inject(Fault.RESET, reason="watchdog")
        wait_for(lambda: client.request("status")["board"]["stats"]["board_resets"] == 1, what="the reset")
        for i in (3, 4):
            capture(i)
        # the host stops reading: the pty fills, then the firmware's ring, and it drops samples
        ser = daemon.service.driver._ser
        daemon.service.driver._ser = _PausableSerial(ser, reading)
        drops = board.stats.get("internal_drops", 0)
        reading.clear()
        try:
            wait_for(lambda: board.stats.get("internal_drops", 0) > drops, what="the firmware to overrun")
        finally:
            reading.set()
        wait_for(lambda: client.request("status")["board"]["stats"]["overruns"] >= 1, what="the overrun seen")
        for i in (5, 6, 7):
            capture(i)
        status = client.request("status")
        assert status["board"]["events"].get("boot") == 1 and status["poses"]["session"] == 8
        assert done[-1][1]["calibration_possible"] is True
        sid = daemon.session_id
    assert any(s.flags & 0x02 for s in board.sent)   # OVERRUN went out on the wire
    with open_store(settings.db) as store:
        rows = store.poses.rows(session_id=sid)
        assert [r.id for r in rows] == [r["pose"]["id"] for _, r in done]
        for row, (counts, _), (hole, _h, elbow) in zip(rows, done, PLAN):
            assert (row.hole, row.elbow) == (hole, elbow) and row.counts == counts
            assert [EncoderWord.decode(w).count for w in (row.word1, row.word2, row.word3)] == list(counts)
        assert store.sessions.get(sid).firmware == "1.0"
