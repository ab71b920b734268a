"""The ENC3 session on a fake clock, with no port and no thread.

Every rule of the host side (which answer completes which command, when a
command is sent again and when it fails, what a BOOT or a silent stream
leads to, how garbage is survived) is driven here by bytes and times
chosen by the test, so each one is checked exactly, including at the edge
of its timeout.
"""

from __future__ import annotations

import pytest

from calibrate.errors import BoardTimeout, ProtocolError
from daq.board.events import BoardBooted, Reconnected, WrongBoard
from daq.board.session import QUIET_FLUSH_S, Command, Session
from daq.enc3.codec import (
    FLAG_STREAMED,
    Ack,
    AckStatus,
    Boot,
    BootReason,
    FrameType,
    Ident,
    Info,
    Read,
    Sample,
    Start,
    Stop,
    encode_word,
)
from daq.enc3.link_stats import Reading

INFO = Info(1, 1, 4, 3, 10, "FAKE0001", 500)
ACK_S = 0.5
RETRIES = 3
STALL_S = 2.0


def sample(seq: int, flags: int = FLAG_STREAMED, counts=(512, 256, 100)) -> bytes:
    return Sample(seq & 0xFFFF, seq * 1000, flags, tuple(encode_word(c) for c in counts)).encode()


def ack(ftype: FrameType, status: int = AckStatus.OK) -> bytes:
    return Ack(ftype, status).encode()


def new_session(**kw) -> Session:
    args = {"rate_hz": 200, "ack_timeout_s": ACK_S, "retries": RETRIES, "stall_timeout_s": STALL_S}
    args.update(kw)
    return Session("/dev/fake", **args)


def connected(t: float = 0.0) -> Session:
    """A session whose board has answered IDENT at time ``t``."""
    s = new_session(now=t)
    cmd, out = s.ident(t)
    assert bytes(out.write) == Ident().encode()
    done = s.feed(INFO.encode(), t + 0.01)
    assert done.finished == [cmd] and cmd.result == INFO
    s.accept_info(cmd.result)
    return s


def streaming(t: float = 0.0) -> Session:
    s = connected(t)
    cmd, out = s.start(t, 200)
    assert bytes(out.write) == Start(200).encode()
    assert s.feed(ack(FrameType.START), t + 0.02).finished == [cmd] and cmd.error is None
    return s


def kinds(out) -> list[str]:
    return [e.kind for e in out.events]


# ------------------------------------------------------------ command matching


def test_each_answer_goes_to_the_command_it_answers():
    s = connected()
    start, _ = s.start(1.0)
    read, _ = s.read(1.0)
    out = s.feed(ack(FrameType.STOP), 1.1)  # answers nothing pending
    assert out.finished == [] and not start.done and not read.done
    out = s.feed(sample(5, flags=0) + ack(FrameType.START), 1.2)
    assert out.finished == [read, start]
    assert isinstance(read.result, Reading) and not read.result.streamed
    assert read.result.seq == 5 and out.readings == []  # the READ answer is not streamed
    assert start.result == Ack(FrameType.START, AckStatus.OK)
    assert s.pending == []


def test_streamed_samples_before_the_stop_ack_are_delivered():
    s = streaming()
    stop, _ = s.stop(3.0)
    assert not s.want_stream
    out = s.feed(sample(1) + sample(2) + ack(FrameType.STOP), 3.01)
    assert [type(i) for i in out.items] == [Reading, Reading, Command]
    assert [r.seq for r in out.readings] == [1, 2] and out.finished == [stop]


def test_oldest_waiting_command_is_answered_first():
    s = connected()
    first, _ = s.ident(1.0)
    second, _ = s.ident(1.1)
    assert s.feed(INFO.encode(), 1.2).finished == [first]
    assert s.pending == [second]


def test_a_refusal_fails_the_named_command_and_busy_is_retried():
    s = connected()
    start, _ = s.start(1.0)
    out = s.feed(ack(FrameType.START, AckStatus.BAD_ARGUMENT), 1.1)
    assert out.finished == [start]
    assert isinstance(start.error, ProtocolError) and "refused START: bad argument" in str(start.error)
    assert not s.want_stream  # a refused START leaves the board stopped
    read, _ = s.read(2.0)
    out = s.feed(ack(FrameType.READ, AckStatus.BUSY), 2.1)
    assert out.finished == [] and s.stats.busy_answers == 1 and not read.done
    out = s.tick(2.0 + ACK_S)
    assert bytes(out.write) == Read().encode() and read.attempts == 2
    assert s.feed(sample(9, flags=0), 2.6).finished == [read]


def test_unknown_ack_status_is_named_by_number():
    s = connected()
    read, _ = s.read(1.0)
    s.feed(ack(FrameType.READ, 9), 1.1)
    assert "refused READ: status 9" in str(read.error)


# ------------------------------------------------------- retries and timeout


def test_lost_answer_is_sent_again_at_each_deadline_then_times_out():
    s = new_session()
    cmd, out = s.ident(10.0)
    assert bytes(out.write) == Ident().encode()
    assert s.tick(10.0 + ACK_S - 1e-6).write == b""  # not yet
    for n in range(1, RETRIES + 1):
        out = s.tick(10.0 + n * ACK_S)
        assert bytes(out.write) == Ident().encode() and not cmd.done
        assert cmd.attempts == n + 1 and s.stats.retries == n
    out = s.tick(10.0 + (RETRIES + 1) * ACK_S)
    assert out.write == b"" and out.finished == [cmd]
    assert isinstance(cmd.error, BoardTimeout)
    assert str(cmd.error) == "board at /dev/fake did not answer IDENT (4 tries, 2.0 s)"
    assert s.pending == [] and s.stats.retries == RETRIES


def test_an_answer_after_a_retry_still_completes_the_command():
    s = new_session()
    cmd, _ = s.ident(0.0)
    s.tick(ACK_S)
    assert s.feed(INFO.encode(), ACK_S + 0.1).finished == [cmd] and cmd.result == INFO
    assert s.tick(10.0).items == []


def test_a_cancelled_command_is_not_retried():
    s = connected()
    cmd, _ = s.start(1.0)
    s.cancel(cmd)
    assert s.pending == [] and not s.want_stream
    assert s.tick(5.0).write == b""


def test_wrong_board_is_refused():
    s = new_session()
    with pytest.raises(ProtocolError, match="protocol 2 with 3 10-bit"):
        s.accept_info(Info(2, 1, 0, 3, 10, "V2", 500))
    assert not s.connected and s.info is None


def test_closing_fails_every_pending_command():
    s = connected()
    a, _ = s.read(1.0)
    b, _ = s.stop(1.0)
    out = s.fail_all(RuntimeError("closed"))
    assert out.finished == [a, b] and all(isinstance(c.error, RuntimeError) for c in (a, b))
    assert s.pending == [] and not s.connected


# ---------------------------------------------------------------- BOOT rule


def test_boot_while_streaming_sends_start_again_and_restarts_seq():
    s = streaming()
    s.feed(sample(100) + sample(101), 1.0)
    out = s.feed(Boot(BootReason.BROWN_OUT).encode(), 1.1)
    assert out.events == [BoardBooted(port="/dev/fake", reason="brown-out")]
    assert bytes(out.write) == Start(200).encode()
    assert s.stats.board_resets == 1
    out = s.feed(ack(FrameType.START) + sample(0) + sample(1), 1.2)
    assert out.finished == []  # the session's own command: nobody waits for it
    assert [r.seq for r in out.readings] == [0, 1]
    assert s.stats.lost_samples == 0 and s.stats.seq_discontinuities == 0
    assert s.pending == [] and s.connected


def test_boot_while_stopped_sends_nothing():
    s = connected()
    out = s.feed(Boot(BootReason.WATCHDOG).encode(), 1.0)
    assert kinds(out) == ["boot"] and out.write == b"" and s.pending == []
    assert s.feed(Boot(7).encode(), 1.1).events[0].detail()["reason"] == "reason 7"


def test_a_burst_of_boots_keeps_one_restart_pending():
    s = streaming()
    for i in range(50):
        out = s.feed(Boot(BootReason.POWER_ON).encode(), 1.0 + i * 0.01)
        assert bytes(out.write) == Start(200).encode()
    assert len(s.pending) == 1 and s.stats.board_resets == 50
    s.feed(ack(FrameType.START), 2.0)
    assert s.pending == []


def test_restart_after_boot_that_never_answers_closes_the_port():
    s = streaming()
    s.feed(Boot(BootReason.POWER_ON).encode(), 1.0)
    t = 1.0
    for _ in range(RETRIES):
        t += ACK_S
        s.feed(sample(int(t * 10)), t - 0.01)  # frames still arrive: no stall
        assert s.tick(t).close is None
    out = s.tick(t + ACK_S)
    assert out.close is not None and out.close.startswith("START after a board reset failed")
    assert kinds(out) == ["disconnected"] and not s.connected
    assert s.stats.disconnects == 1 and s.want_stream  # still wanted after the reconnect


# ---------------------------------------------------------------- stall rule


def test_silence_while_streaming_is_a_stall_after_exactly_the_timeout():
    s = streaming()
    s.feed(sample(1), 5.0)
    assert s.tick(5.0 + STALL_S).items == []  # not more than the timeout yet
    out = s.tick(5.0 + STALL_S + 0.01)
    assert kinds(out) == ["stall", "disconnected"]
    assert out.events[0].detail() == {"port": "/dev/fake", "seconds": 2.01}
    assert out.close == "no frame while streaming"
    assert s.stats.stalls == 1 and s.stats.disconnects == 1 and not s.connected
    assert s.tick(100.0).items == []  # one stall, not one per tick


def test_silence_while_stopped_is_no_stall_and_start_restarts_the_clock():
    s = connected(0.0)
    assert s.tick(60.0).items == []
    s.start(60.0)
    assert s.tick(60.0 + STALL_S).close is None
    s.feed(ack(FrameType.START), 60.1)
    assert s.tick(60.1 + STALL_S).close is None
    assert s.tick(60.1 + STALL_S + 0.01).close == "no frame while streaming"


# ------------------------------------------------------------ reopened port


def test_reopened_port_idents_restarts_and_reports_reconnected():
    s = streaming()
    s.feed(sample(40), 1.0)
    lost = s.port_lost("read failed: EOF")
    assert lost.close is None and kinds(lost) == ["disconnected"]
    assert lost.events[0].detail()["reason"] == "read failed: EOF"
    out = s.port_opened(3.0)
    assert bytes(out.write) == Ident().encode()
    out = s.feed(INFO.encode(), 3.1)
    assert bytes(out.write) == Start(200).encode() and out.events == []
    out = s.feed(ack(FrameType.START), 3.2)
    assert out.events == [Reconnected(port="/dev/fake", serial="FAKE0001")]
    assert s.connected and s.stats.reconnects == 1
    s.feed(sample(900), 3.3)  # the seq baseline restarted: no loss counted
    assert s.stats.lost_samples == 0


def test_reopened_port_with_no_board_is_closed_again():
    s = streaming()
    s.port_lost("gone")
    s.port_opened(10.0)
    out = None
    for n in range(1, RETRIES + 2):
        out = s.tick(10.0 + n * ACK_S)
    assert out.close == "no answer to IDENT after reopening"
    assert out.events == []  # already reported as disconnected once
    assert s.stats.disconnects == 1


def test_reopened_port_with_the_wrong_board_is_closed():
    s = streaming()
    s.port_lost("gone")
    s.port_opened(10.0)
    out = s.feed(Info(1, 1, 0, 2, 10, "TWOENC", 500).encode(), 10.1)
    assert out.close is not None and "protocol 1 with 2 10-bit" in out.close
    assert not s.connected


def test_reopened_port_with_another_board_of_the_same_kind_is_refused_and_closed():
    s = streaming()
    s.port_lost("gone")
    out = s.port_opened(10.0)
    other = Info(1, 1, 4, 3, 10, "FAKE0002", 500)
    out = s.feed(other.encode(), 10.1)
    assert out.close is not None and "serial 'FAKE0002', expected 'FAKE0001'" in out.close
    assert out.events == [WrongBoard(port="/dev/fake", serial="FAKE0002", expected="FAKE0001")]
    assert bytes(out.write) == b""  # no START to a board that is not this one
    assert not s.connected and s.info == INFO and s.stats.reconnects == 0
    s.port_opened(11.0)  # the right board back at the path: taken again
    s.feed(INFO.encode(), 11.1)
    out = s.feed(ack(FrameType.START), 11.2)
    assert kinds(out) == ["reconnected"] and s.connected


# ------------------------------------------------------- resync on garbage


def test_garbage_and_damaged_frames_cost_only_themselves():
    s = streaming()
    good = [sample(i) for i in range(1, 7)]
    flipped = bytearray(good[2])
    flipped[8] ^= 0x10
    noise = bytes([0xA5, 0x10, 0x0D, 0xA5, 0xFF, 0x00, 0xA5, 0x13, 0x40]) + b"\x00\xa5" * 5
    stream = good[0] + noise + good[1] + bytes(flipped) + good[3] + good[4][:7] + good[5]
    seqs = []
    for i in range(0, len(stream), 5):  # arbitrary chunks, as reads deliver them
        seqs += [r.seq for r in s.feed(stream[i:i + 5], 1.0 + i * 1e-4).readings]
    assert seqs == [1, 2, 4, 6]
    assert s.stats.crc_errors >= 2 and s.stats.samples == 4 and s.stats.lost_samples == 2


def test_a_truncated_frame_before_silence_is_given_up_after_the_quiet_time():
    s = streaming()
    s.feed(sample(1), 1.0)
    assert s.feed(sample(2)[:10], 1.1).readings == []  # the rest never comes
    assert s.parser.pending == 10
    assert s.tick(1.1 + QUIET_FLUSH_S).items == []  # not quiet for long enough
    out = s.tick(1.1 + QUIET_FLUSH_S + 0.01)
    assert out.items == [] and s.parser.pending == 0
    assert s.stats.truncated_frames == 1
    out = s.feed(sample(4), 1.5, "utc")
    assert [r.seq for r in out.readings] == [4] and out.readings[0].host_utc == "utc"
    assert s.stats.lost_samples == 2


def test_a_short_frame_held_behind_a_truncated_one_is_released_on_flush():
    s = streaming()
    # the cut SAMPLE's LEN claims 18 bytes; the whole BOOT after it makes only 12
    assert s.feed(sample(1)[:6] + Boot(BootReason.WATCHDOG).encode(), 1.0).items == []
    out = s.tick(1.0 + QUIET_FLUSH_S + 0.01)
    assert kinds(out) == ["boot"] and s.stats.truncated_frames == 1
    assert bytes(out.write) == Start(200).encode()  # the BOOT rule applies as usual


def test_echoed_host_frames_are_ignored():
    s = streaming()
    out = s.feed(Ident().encode() + Stop().encode() + sample(1), 1.0)
    assert [type(i) for i in out.items] == [Reading] and s.stats.bad_frames == 0


# ------------------------------------------------------------ bounded state


def test_session_keeps_no_history_of_what_it_reported():
    s = streaming()
    t = 1.0
    for i in range(2000):
        t += 0.001
        out = s.feed(sample(i) + Boot(BootReason.POWER_ON).encode() + b"\xa5\x00garbage", t)
        assert len(out.items) == 2  # one reading, one boot event, handed out once
    assert len(s.pending) <= 1  # one re-START at most, however many resets
    assert s.parser.pending < 64
    assert not any(isinstance(v, list) and len(v) > 1 for v in vars(s).values())


def test_the_session_never_reads_a_clock(monkeypatch):
    import time

    def forbidden():
        raise AssertionError("the session read the clock")

    for name in ("monotonic", "time", "perf_counter"):
        monkeypatch.setattr(time, name, forbidden)
    s = streaming()
    s.feed(sample(1) + Boot(0).encode(), 1.0)
    s.tick(1.5)
    s.tick(9.0)
    s.port_opened(10.0)
    assert s.stats.board_resets == 1
