"""``armcal sim --firmware [--micropython]``: the firmware's core behind a real pty, seen by a client of the spec.

The client (``spec_client.py``) knows only the protocol spec.  Each board
(the core on CPython, and the core in MicroPython under Node) is started
once for the file; the checks are the spec's: IDENT -> INFO, START -> ACK
then paced SAMPLEs with valid CRCs and consecutive seq, READ, STOP -> ACK
with no streamed sample after it, a watchdog reset (BOOT 1, seq from 0,
not streaming) and a host that stops reading (OVERRUN, then recovery).
"""

from __future__ import annotations

import itertools
import time

import pytest

from firmware_sim import firmware_core
from firmware_sim.faults import Fault
from firmware_sim.firmware_engine import FirmwareBoard
from tests.firmware.spec_client import SpecClient, sample

IDENT, START, STOP, READ, SAMPLE, INFO, ACK, BOOT = 0x01, 0x02, 0x03, 0x04, 0x10, 0x11, 0x12, 0x13
RATE_HZ = 200
pytestmark = pytest.mark.timeout(60)


@pytest.fixture(scope="module", params=["cpython", "micropython"])
def client(request, tmp_path_factory):
    if request.param == "micropython":
        why = firmware_core.node_ready()
        if why is not None:
            import os

            if os.environ.get("CI"):
                pytest.fail(f"CI must run the firmware in MicroPython: {why}")
            pytest.skip(why)
    link = tmp_path_factory.mktemp(request.param) / "ttyENC3"
    board = FirmwareBoard(link=link, micropython=request.param == "micropython").start()
    spec = SpecClient(str(link))
    yield board, spec
    spec.close()
    board.stop()


def _samples(frames):
    return [sample(p) for t, p in frames if t == SAMPLE]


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
    streamed = _samples(spec.frames_for(0.3))
    assert len(streamed) >= 10
    seqs = [s[0] for s in streamed]
    assert seqs == [(seqs[0] + i) & 0xFFFF for i in range(len(seqs))]
    assert {s[2] for s in streamed} == {0x01}
    assert {(b[1] - a[1]) & 0xFFFFFFFF for a, b in itertools.pairwise(streamed)} <= {4999, 5000, 5001}
    spec.send(STOP)
    tail = spec.until(ACK)
    assert tail[-1] == (ACK, bytes((STOP, 0)))
    assert not _samples(spec.frames_for(0.1))
    spec.send(READ)
    read = _samples(spec.until(SAMPLE))
    assert len(read) == 1 and read[0][2] == 0 and read[0][0] == (seqs[-1] + len(_samples(tail)) + 1) & 0xFFFF
    assert spec.bad_crc == 0
    spec.send(START, (max_rate + 1).to_bytes(2, "little"))
    assert spec.until(ACK)[-1] == (ACK, bytes((START, 1)))


def test_a_watchdog_reset_says_boot_and_restarts_seq(client):
    board, spec = client
    spec.send(START, RATE_HZ.to_bytes(2, "little"))
    spec.until(ACK)
    board.inject(Fault.RESET, reason="watchdog")
    frames = spec.until(BOOT)
    assert frames[-1] == (BOOT, bytes((1,)))
    assert not _samples(spec.frames_for(0.1))       # not streaming after a reset
    spec.send(READ)
    assert _samples(spec.until(SAMPLE))[0][0] == 0  # seq restarts at 0


def test_a_host_that_stops_reading_gets_overrun_then_recovery(client):
    board, spec = client
    spec.send(START, (500).to_bytes(2, "little"))
    spec.until(ACK)
    deadline = time.monotonic() + 20  # the host stops reading: the pty fills, then the firmware's ring
    while board.stats.get("frames_sent", 0) and time.monotonic() < deadline:
        before = board.sent_count
        time.sleep(0.2)
        if board.sent_count == before:
            break
    got = _samples(spec.frames_for(0.6))
    spec.send(STOP)
    spec.until(ACK)
    flagged = [s for s in got if s[2] & 0x02]
    assert flagged, "no OVERRUN after the host stopped reading"
    after = got[got.index(flagged[0]) + 1:]
    assert after and not any(s[2] & 0x02 for s in after[-5:])  # reading again: no more drops
