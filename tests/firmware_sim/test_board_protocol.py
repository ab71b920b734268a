"""The spec's exchanges with the simulated board: on its fake clock, and over a real pty
where only a pty shows it (the link, the bytes on the wire, a plain open)."""

from __future__ import annotations

import itertools
import os
import struct

import pytest
from sim_client import Client, VirtualClient

from daq.enc3.codec import (
    Ack,
    AckStatus,
    Boot,
    FrameType,
    Ident,
    Info,
    Read,
    Sample,
    Start,
    Stop,
    encode_frame,
)
from firmware_sim.api import BoardSpec
from firmware_sim.board import SimulatedBoard
from firmware_sim.virtual import VirtualBoard

pytestmark = pytest.mark.timeout(60)


def test_link_is_a_symlink_to_a_raw_pty(pty_board, pty_client):
    assert os.path.islink(pty_board.link)
    assert os.path.realpath(pty_board.link) == pty_board.device
    assert pty_board.device.startswith("/dev/pts/")
    pty_client.send(Read())  # a command through termios, a frame back
    assert pty_client.expect(Sample).seq == 0


def test_ident_answers_info(board, client):
    client.send(Ident())
    info = client.expect(Info)
    assert info == Info(1, 1, 4, 3, 10, "SIM00001", 640)


def test_info_matches_the_spec_vector_on_the_wire():
    with SimulatedBoard(BoardSpec(serial="ENC3-042", max_rate_hz=500)) as b:
        c = Client(b.link)
        try:
            c.send(Ident())
            raw = b""
            want = bytes.fromhex("a5 11 0f 01 01 04 03 0a 45 4e 43 33 2d 30 34 32 f4 01 b5 b1")
            for _ in range(100):
                raw += c.port.read(64)
                if len(raw) >= len(want):
                    break
            assert raw == want
        finally:
            c.close()


def test_start_acks_then_streams_at_the_rate_asked(board, client):
    client.send(Start(200))
    ack = client.expect(Ack)
    assert ack == Ack(FrameType.START, AckStatus.OK)
    client.collect(lambda fr: len([f for f in fr if isinstance(f, Sample)]) >= 60, timeout_s=10)
    samples = client.samples()
    assert len(samples) >= 60
    # the ACK comes before the first sample
    assert isinstance(client.frames[0], Ack)
    assert all(s.streamed and not s.overrun for s in samples)
    seqs = [s.seq for s in samples]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    gaps = {b.t_us - a.t_us for a, b in itertools.pairwise(samples)}
    # the board latches on its own schedule: 5000 us apart, to the microsecond
    assert gaps <= {4999, 5000, 5001} and "schedule_resyncs" not in board.stats
    assert board.streaming and board.rate_hz == 200


def test_stop_acks_and_the_stream_ends(board, client):
    client.send(Start(300))
    client.collect(lambda fr: len(fr) > 20)
    client.send(Stop())
    ack = client.expect(Ack)
    assert ack == Ack(FrameType.STOP, AckStatus.OK)
    client.quiet(0.1)
    assert [f for f in client.quiet(0.4) if isinstance(f, Sample)] == []
    assert not board.streaming


def test_read_answers_one_sample_and_seq_counts_every_sample(board, client):
    client.send(Read())
    first = client.expect(Sample)
    assert not first.streamed and first.seq == 0
    assert list(client.quiet(0.2)) == []
    client.send(Start(100))
    client.collect(lambda fr: len(fr) >= 6)
    client.send(Stop())
    client.expect(Ack)
    client.send(Read())
    client.collect(lambda fr: sum(isinstance(f, Sample) and not f.streamed for f in fr) == 2)
    samples = client.samples()
    assert [s.seq for s in samples] == list(range(len(samples)))
    assert not samples[-1].streamed and all(s.streamed for s in samples[1:-1])


@pytest.mark.parametrize("rate", [0, 641, 65535])
def test_start_with_a_bad_rate_is_refused(board, client, rate):
    client.send(Start(rate))
    assert client.expect(Ack) == Ack(FrameType.START, AckStatus.BAD_ARGUMENT)
    assert not board.streaming


def test_unknown_type_gets_status_2_and_a_bad_payload_status_1(board, client):
    client.send(encode_frame(0x07, b"\x01"))
    assert client.expect(Ack) == Ack(0x07, AckStatus.UNKNOWN_COMMAND)
    client.send(encode_frame(FrameType.START, b"\x64"))
    assert client.expect(Ack) == Ack(FrameType.START, AckStatus.BAD_ARGUMENT)
    client.send(encode_frame(FrameType.SAMPLE, bytes(13)))
    assert client.expect(Ack) == Ack(FrameType.SAMPLE, AckStatus.UNKNOWN_COMMAND)


def test_a_command_with_a_bad_crc_is_ignored(board, client):
    bad = bytearray(Ident().encode())
    bad[-1] ^= 0x40
    client.send(bytes(bad))
    assert client.quiet(0.4) == []
    # garbage in front of a good command does not hide it
    client.send(b"\xa5\x00\xa5\xff\x13" + Ident().encode())
    assert isinstance(client.expect(Info), Info)


def test_seq_wraps_and_the_clock_wraps():
    with VirtualBoard(BoardSpec(first_seq=65533, clock_start_us=2**32 - 20_000)) as b:
        c = VirtualClient(b)
        c.send(Start(500))
        c.collect(lambda fr: len([f for f in fr if isinstance(f, Sample)]) >= 30)
        samples = c.samples()
        seqs = [s.seq for s in samples[:6]]
        assert seqs == [65533, 65534, 65535, 0, 1, 2]
        t = [s.t_us for s in samples]
        assert t[0] > 2**32 - 20_000 - 1
        assert any(b_ < a for a, b_ in itertools.pairwise(t)), "the clock never wrapped"
        assert all((b_ - a) % 2**32 in (1999, 2000, 2001) for a, b_ in itertools.pairwise(t))


def test_boot_at_start_when_asked():
    b = SimulatedBoard(BoardSpec(boot=True))
    b.start()
    try:
        with open(b.link, "rb", buffering=0) as tty:  # no flush on open, unlike pyserial
            data = os.read(tty.fileno(), 64)
        assert data == Boot(0).encode()
    finally:
        b.stop()


def test_more_than_the_link_carries_overruns():
    # the board is told it may stream 2000 Hz, but 115200 baud carries 640 SAMPLEs a second
    with VirtualBoard(BoardSpec(max_rate_hz=2000)) as b:
        c = VirtualClient(b)
        c.send(Start(2000))
        c.collect(lambda fr: len(fr) > 400, timeout_s=10)
        c.send(Stop())
        c.expect(Ack)
        samples = c.samples()
        assert sum(s.overrun for s in samples) > 10
        # every seq gap is the board's own drop: the sample after it says OVERRUN
        for a, s in itertools.pairwise(samples):
            assert ((s.seq - a.seq) % 65536 != 1) == s.overrun
        assert b.stats["internal_drops"] > 10


def test_rates_at_the_spec_maximum_are_accepted():
    assert SimulatedBoard(BoardSpec(baud=1_000_000)).info.max_rate_hz == 5555
    assert SimulatedBoard(BoardSpec(baud=230400)).max_rate_hz == 1280
    start = Start(640).encode()
    assert struct.unpack("<H", start[3:5])[0] == 640


def test_the_board_paces_its_bytes_to_the_baud_rate():
    # 19200 baud carries 1920 bytes a second (8N1), about 106 SAMPLE frames; the
    # board is allowed 1000 Hz, so only pacing keeps a pty (which ignores the baud
    # rate) from carrying ~18000 bytes a second
    baud, byte_rate = 19200, 1920
    with VirtualBoard(BoardSpec(baud=baud, max_rate_hz=1000)) as b:
        c = VirtualClient(b)
        c.send(Start(1000))
        c.expect(Ack)
        t0 = b.now
        received = 0
        while (elapsed := b.now - t0) < 1.5:
            b.advance(0.01)
            received += len(b.read())
        # up to 8 ms of write-ahead and one whole frame on top of the wire time
        assert byte_rate * (elapsed - 0.01) - 18 <= received <= byte_rate * (elapsed + 0.008) + 18, received
        assert b.stats["internal_drops"] > 0  # 1000 Hz does not fit: the board drops, flags OVERRUN
