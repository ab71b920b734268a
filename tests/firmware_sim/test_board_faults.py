"""Every fault is visible on the wire as specified, and the ground-truth log says so.

On the board's fake clock (the ``board`` and ``client`` fixtures), except what
only a real pty shows: the link moving to a new pty at an unplug, a plain
open reading the BOOT, and the frames still unread in a pty dying with it.
"""

from __future__ import annotations

import itertools
import os

import pytest
import serial
from sim_client import Client, VirtualClient
from support import wait_for

from calibrate.errors import InputError
from daq.enc3.codec import (
    Ack,
    AckStatus,
    Boot,
    BootReason,
    EncoderWord,
    FrameParser,
    FrameType,
    Ident,
    Info,
    Read,
    Sample,
    Start,
    Stop,
)
from firmware_sim import corrupt
from firmware_sim.api import BoardSpec
from firmware_sim.faults import ENCODER_FLAGS, Fault, parse_fault_rates
from firmware_sim.virtual import VirtualBoard

pytestmark = pytest.mark.timeout(60)


def stream(client: Client | VirtualClient, rate_hz: int, n: int, timeout_s: float = 15.0) -> None:
    client.send(Start(rate_hz))
    client.collect(lambda fr: sum(isinstance(f, Sample) for f in fr) >= n, timeout_s)


def stop(client: Client | VirtualClient, board) -> None:
    client.send(Stop())
    client.collect(lambda fr: any(isinstance(f, Ack) and f.cmd == FrameType.STOP for f in fr), 15.0)
    assert any(isinstance(f, Ack) and f.cmd == FrameType.STOP for f in client.frames), "no ACK of STOP"
    # the board has put everything on the wire; read the rest
    client.quiet(0.15)


def delivered(client: Client | VirtualClient) -> list[tuple[int, tuple[int, int, int]]]:
    return [(s.seq, s.words) for s in client.samples()]


def intact(board) -> list[tuple[int, tuple[int, int, int]]]:
    return [(s.seq, s.words) for s in board.sent if s.intact]


@pytest.mark.parametrize("fault", [Fault.BIT_FLIP, Fault.DROP_BYTES])
def test_corrupted_frames_are_lost_and_only_they(board, client, fault):
    stream(client, 400, 20)
    board.inject(fault, count=5)
    stream(client, 400, 60)
    stop(client, board)
    sent = board.sent
    bad = [s for s in sent if not s.intact]
    assert len(bad) == 5 and all(s.fault == fault.value for s in bad)
    assert delivered(client) == intact(board)
    assert client.parser.crc_errors + client.parser.bad_length >= 5
    assert board.stats[fault.value] == 1


def test_garbage_between_frames_loses_nothing(board, client):
    stream(client, 400, 10)
    board.inject(Fault.GARBAGE, count=6)
    stream(client, 400, 60)
    stop(client, board)
    assert all(s.intact for s in board.sent)
    assert delivered(client) == intact(board)
    assert client.parser.dropped_bytes >= 6


def test_corruption_helpers_never_make_a_false_frame():
    import numpy as np

    rng = np.random.default_rng(0)
    frames = [Sample(i, i * 1000, 1, (i, 0xA5A5, 0x00A5)).encode() for i in range(300)]
    for i in range(len(frames) - 1):
        nxt = frames[i + 1]
        for wire in (corrupt.flip_bit(frames[i], rng), corrupt.drop_byte(frames[i], rng)):
            assert FrameParser().feed(wire + nxt) == FrameParser().feed(nxt)
        junk = corrupt.garbage_before(nxt, rng)
        assert FrameParser().feed(junk + nxt) == FrameParser().feed(nxt)


def test_lose_ack_swallows_the_next_answer_only(board, client):
    board.inject(Fault.LOSE_ACK, count=1)
    client.send(Ident())
    assert client.quiet(0.3) == []
    client.send(Ident())
    assert isinstance(client.expect(Info), Info)
    board.inject("lose_ack", count=1)
    client.send(Start(200))
    client.collect(lambda fr: sum(isinstance(f, Sample) for f in fr) >= 5)
    assert not any(isinstance(f, Ack) for f in client.frames), "the START ACK was not swallowed"
    assert board.streaming  # the command itself was carried out
    client.send(Stop())
    assert client.expect(Ack) == Ack(FrameType.STOP, AckStatus.OK)


@pytest.mark.parametrize("flag", ENCODER_FLAGS)
def test_encoder_status_sets_the_flag_for_count_samples(board, client, flag):
    board.inject(Fault.ENCODER_STATUS, joint=1, flag=flag, count=2)
    for _ in range(3):
        client.send(Read())
        client.expect(Sample)
    words = [[EncoderWord.decode(w) for w in s.words] for s in client.samples()]
    for k, row in enumerate(words):
        assert row[0].valid and row[2].valid and not row[0].magnet_warning
        w = row[1]
        assert w.count == board.counts[1]
        if k == 2:
            assert w.valid and not w.magnet_warning
        elif flag in ("mag_inc", "mag_dec"):
            assert w.valid and w.magnet_warning and getattr(w, flag)
        else:
            assert w.invalid_reason == flag
            assert w.parity_ok == (flag != "parity")


def test_reset_sends_boot_stops_streaming_and_restarts_seq(board, client):
    stream(client, 300, 20)
    board.inject(Fault.RESET, reason=BootReason.BROWN_OUT)
    boot = client.expect(Boot)
    assert boot == Boot(BootReason.BROWN_OUT)
    after = client.quiet(0.3)
    assert not any(isinstance(f, Sample) for f in after)
    assert not board.streaming
    client.send(Read())
    assert client.expect(Sample).seq == 0


def test_overrun_skips_seq_and_flags_the_next_sample(board, client):
    client.send(Read())
    first = client.expect(Sample)
    board.inject(Fault.OVERRUN, count=5)
    client.send(Read())
    second = client.expect(Sample)
    client.send(Read())
    third = client.expect(Sample)
    assert second.seq == first.seq + 6 and second.overrun
    assert third.seq == second.seq + 1 and not third.overrun


def test_jitter_moves_counts_by_at_most_n(board, client):
    board.inject(Fault.JITTER, counts=1)
    stream(client, 500, 80)
    board.inject(Fault.JITTER, counts=0)
    stop(client, board)
    true_counts = board.counts
    diffs = set()
    for s in client.samples():
        for j, w in enumerate(s.words):
            d = (EncoderWord.decode(w).count - true_counts[j] + 512) % 1024 - 512
            diffs.add(d)
    assert diffs <= {-1, 0, 1} and {-1, 1} & diffs
    client.send(Read())
    last = client.expect(Sample)
    assert [EncoderWord.decode(w).count for w in last.words] == list(true_counts)


def test_stall_stops_the_stream_without_closing_then_resumes(board, client):
    stream(client, 400, 10)
    board.inject(Fault.STALL, seconds=2.0)
    client.quiet(0.1)  # what was already on the wire
    silent = client.quiet(1.0)
    assert silent == []
    client.collect(lambda fr: sum(isinstance(f, Sample) for f in fr) >= 40, timeout_s=10)
    stop(client, board)
    seqs = [s.seq for s in client.samples()]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # nothing skipped, port stayed open
    assert delivered(client) == intact(board)


def test_unplug_moves_the_link_to_a_new_pty_that_comes_back_powered_on(pty_board):
    board = pty_board
    client = Client(board.link)
    try:
        stream(client, 300, 10)
        old = board.device
        board.inject(Fault.UNPLUG, seconds=1.0)
        assert not os.path.lexists(board.link)
        assert board.device is None
        with pytest.raises(serial.SerialException):
            for _ in range(50):
                client.poll()
        wait_for(lambda: os.path.lexists(board.link), 10, 0.05, what="the board to plug in again")
        assert os.path.realpath(board.link) == board.device != old
    finally:
        client.close()
    # the ground truth knows which frames were still in the pty when it vanished
    got = [(s.seq, s.words) for s in client.samples()]
    assert got == intact(board)
    fresh = Client(board.link)
    try:
        fresh.send(Ident())
        assert isinstance(fresh.expect(Info), Info)
        fresh.send(Read())
        s = fresh.expect(Sample)
        assert s.seq == 0 and not board.streaming
    finally:
        fresh.close()
    assert board.stats["replugs"] == 1


def test_replug_sends_boot_power_on(pty_board):
    board = pty_board
    fd = os.open(board.link, os.O_RDONLY | os.O_NOCTTY)
    os.close(fd)
    board.inject(Fault.UNPLUG, seconds=0.2)
    wait_for(lambda: os.path.lexists(board.link), 10, 0.02, what="the board to plug in again")
    fd = os.open(board.link, os.O_RDONLY | os.O_NOCTTY)  # plain open: no input flush
    try:
        assert os.read(fd, 64) == Boot(BootReason.POWER_ON).encode()
    finally:
        os.close(fd)


def test_random_rates_are_seeded_and_lose_only_what_they_corrupt():
    runs = []
    for _ in range(2):
        with VirtualBoard(BoardSpec(seed=4)) as b:
            b.set_fault_rates({"bitflip": 0.1, "drop": 0.05, "garbage": 0.1, "status": 0.05})
            c = VirtualClient(b)
            stream(c, 600, 150)
            stop(c, b)
            got, truth = delivered(c), intact(b)
            assert got == truth, f"{len(got)} delivered, {len(truth)} intact; stats {b.stats}"
            runs.append({s.seq: (s.fault, s.words) for s in b.sent})
            assert b.stats.get("bit_flip_random", 0) > 0
    # the faults hit the same samples in the same way in both runs
    assert len(runs[0]) >= 150 and runs[0] == runs[1]
    assert any(fault for fault, _ in runs[0].values())


def test_fault_spec_parsing():
    rates, jitter = parse_fault_rates("bitflip=0.01, garbage=0.02,jitter=1")
    assert rates == {Fault.BIT_FLIP: 0.01, Fault.GARBAGE: 0.02} and jitter == 1
    assert parse_fault_rates("") == ({}, None)
    for bad in ("bitflip", "bitflip=x", "bitflip=2", "nosuch=0.1", "unplug=0.1", "jitter=0.5"):
        with pytest.raises(InputError):
            parse_fault_rates(bad)


def test_bad_fault_parameters_are_refused(board):
    with pytest.raises(InputError):
        board.inject("nosuch")
    with pytest.raises(InputError):
        board.inject(Fault.BIT_FLIP, count=0)
    with pytest.raises(InputError):
        board.inject(Fault.ENCODER_STATUS, joint=3)
    with pytest.raises(InputError):
        board.inject(Fault.ENCODER_STATUS, flag="wobble")
    with pytest.raises(InputError):
        board.inject(Fault.STALL, minutes=1)
    with pytest.raises(InputError):
        board.inject(Fault.RESET, reason="meltdown")
    assert board.stats == {}


def test_a_host_that_stops_reading_makes_the_board_overrun(board, client):
    client.send(Start(600))
    client.expect(Ack)
    client.away(1.5)  # not reading: the host's side fills, then the board's own buffer
    stream(client, 600, 1200, timeout_s=20)
    stop(client, board)
    samples = client.samples()
    assert board.stats.get("internal_drops", 0) > 0
    assert delivered(client) == intact(board)
    for a, s in itertools.pairwise(samples):
        assert ((s.seq - a.seq) % 65536 != 1) == s.overrun


def test_unplug_marks_every_unread_frame_lost(board, client):
    client.send(Start(600))
    client.away(0.6)  # the host reads nothing at all
    board.inject(Fault.UNPLUG, seconds=0.3)
    sent = board.sent
    assert len(sent) > 100
    assert [s.fault for s in sent] == ["unplug"] * len(sent)
    assert board.stats["lost_in_unplug"] == len(sent)


def test_unplug_of_a_real_pty_marks_every_frame_it_still_held_lost(pty_board):
    """What FIONREAD counts is exact: the board never lets more into the pty than it can see."""
    board = pty_board
    client = Client(board.link)
    try:
        client.send(Start(600))
        wait_for(lambda: len(board.sent) > 100, 10, what="a hundred samples in the pty")  # read by nobody
        board.inject(Fault.UNPLUG, seconds=0.3)
    finally:
        client.close()
    sent = board.sent
    assert [s.fault for s in sent] == ["unplug"] * len(sent)


def test_random_overruns_always_carry_the_flag(board, client):
    board.set_fault_rates({"overrun": 0.05})
    stream(client, 600, 300)
    stop(client, board)
    samples = client.samples()
    assert board.stats.get("overrun_random", 0) > 0
    assert sum(s.overrun for s in samples) == board.stats["overrun_random"]
    for a, s in itertools.pairwise(samples):
        assert ((s.seq - a.seq) % 65536 != 1) == s.overrun


def test_random_faults_do_not_depend_on_when_the_host_reads():
    runs = []
    for pause_s in (0.0, 1.2):
        with VirtualBoard(BoardSpec(seed=6)) as b:
            b.set_fault_rates({"bitflip": 0.05, "garbage": 0.05, "status": 0.05}, jitter_counts=1)
            c = VirtualClient(b)
            c.send(Start(600))
            c.away(pause_s)  # a host that stops reading makes the board drop samples
            stream(c, 600, 900, timeout_s=20)
            stop(c, b)
            runs.append(({s.seq: (s.fault, s.words) for s in b.sent}, b.stats.get("internal_drops", 0)))
    (first, _), (second, drops) = runs
    assert drops > 0
    common = sorted(set(first) & set(second))
    assert len(common) >= 300
    assert [first[q] for q in common] == [second[q] for q in common]
