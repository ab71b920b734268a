"""The host's session against the simulated board on one fake clock, with every fault.

Ground truth is ``board.sent``: every SAMPLE the board put on the wire and
whether it went out intact.  Each test checks that the session delivered
exactly the intact streamed frames, in order (so no corrupted frame was
accepted and none lost), and that its counters match what was injected.
The same rules over a real pty, through the driver's thread, are in
``test_driver_sim.py``.
"""

from __future__ import annotations

import numpy as np
import pytest
from sim_link import SimLink

from calibrate.arm import ArmModel
from daq.board.driver import BACKOFF_S
from daq.cli.board_cmds import display_angles_deg
from daq.enc3.codec import BootReason
from firmware_sim.faults import Fault

pytestmark = pytest.mark.timeout(60)


def assert_exact_delivery(run: SimLink) -> None:
    assert run.delivered() == run.expected()
    assert run.stats.samples == len(run.expected())


@pytest.fixture
def run():
    link = SimLink()
    link.start()
    return link


def test_clean_stream_every_frame_in_order(run):
    run.wait_sent(100)
    run.finish()
    assert_exact_delivery(run)
    st = run.stats
    assert st.lost_samples == st.crc_errors == st.invalid_readings == st.retries == 0
    assert all(r.streamed for r in run.readings)
    assert run.read_one().streamed is False


@pytest.mark.parametrize("fault", [Fault.BIT_FLIP, Fault.DROP_BYTES])
def test_damaged_frames_are_refused_counted_and_lost_alone(run, fault):
    run.wait_sent(20)
    run.board.inject(fault, count=5)
    run.wait_sent(60)
    run.finish()
    assert run.corrupted(fault.value) == 5
    assert_exact_delivery(run)
    assert run.stats.lost_samples == 5
    if fault is Fault.BIT_FLIP:
        assert run.stats.crc_errors == 5


def test_garbage_between_frames_costs_nothing(run):
    run.wait_sent(20)
    run.board.inject(Fault.GARBAGE, count=6)
    run.wait_sent(60)
    run.finish()
    assert_exact_delivery(run)
    assert run.stats.lost_samples == 0
    assert run.stats.dropped_bytes > 0


def test_lost_ack_is_retried(run):
    run.wait_sent(10)
    run.board.inject(Fault.LOSE_ACK, count=1)
    run.stop()  # first STOP's ACK is lost; the retry is answered
    assert run.stats.retries == 1
    run.board.inject(Fault.LOSE_ACK, count=2)
    run.start()
    run.wait_sent(20)
    run.finish()
    assert_exact_delivery(run)
    assert run.stats.retries == 3
    assert run.board.stats.get("answers_lost") == 3


@pytest.mark.parametrize("flag", ["ocf", "cof", "lin", "magnet_range", "parity"])
def test_each_invalid_encoder_flag_is_counted_by_reason(run, flag):
    run.wait_sent(10)
    run.board.inject(Fault.ENCODER_STATUS, joint=1, flag=flag, count=7)
    run.wait_sent(30)
    run.finish()
    assert_exact_delivery(run)
    st = run.stats
    assert st.invalid_readings == 7 and st.invalid_by_reason[flag] == 7
    bad = [r for r in run.readings if not r.valid[1]]
    assert len(bad) == 7
    arm = ArmModel.nominal(run.board.station)
    assert all(display_angles_deg(r, arm)[1] is None and r.reasons[1] == flag for r in bad)
    assert all(r.valid[0] and r.valid[2] and display_angles_deg(r, arm)[0] is not None for r in bad)


@pytest.mark.parametrize("flag", ["mag_inc", "mag_dec"])
def test_magnet_movement_is_a_warning_not_invalid(run, flag):
    run.wait_sent(10)
    run.board.inject(Fault.ENCODER_STATUS, joint=2, flag=flag, count=4)
    run.wait_sent(20)
    run.finish()
    assert_exact_delivery(run)
    assert run.stats.invalid_readings == 0
    assert run.stats.magnet_warnings == 4
    assert sum(r.warnings[2] for r in run.readings) == 4


def test_reset_with_boot_restarts_the_stream_by_itself(run):
    run.wait_sent(30)
    run.board.inject(Fault.RESET, reason=BootReason.BROWN_OUT)
    run.wait_sent(40)
    run.finish()
    assert_exact_delivery(run)
    st = run.stats
    assert st.board_resets == 1 and "boot" in run.events
    assert st.lost_samples == 0 and st.seq_discontinuities == 0  # seq 0 after BOOT is no gap
    seqs = [r.seq for r in run.readings]
    assert 0 in seqs[1:]


def test_a_reset_storm_is_one_boot_and_one_restart_each(run):
    run.wait_sent(20)
    for _ in range(12):
        run.board.inject(Fault.RESET, reason=BootReason.BROWN_OUT)
        run.wait_sent(5)
    run.finish()
    assert run.events.count("boot") == 12 == run.stats.board_resets
    assert_exact_delivery(run)


def test_unplug_for_a_few_seconds_reconnects_once_the_backoff_reaches_it(run):
    run.wait_sent(30)
    t_unplug = run.now
    run.board.inject(Fault.UNPLUG, seconds=3.0)  # a few seconds: the backoff reaches its longest delay
    run.run_until(lambda: "disconnected" in run.events, 1.0, "the port to go")
    assert not run.session.connected
    run.run_until(lambda: run.stats.reconnects == 1, 10.0, "a reconnect")
    # the board was back at +3 s; the host looks every BACKOFF_S[-1] s by then
    assert 3.0 <= run.now - t_unplug <= 3.0 + BACKOFF_S[-1] + 0.4
    run.wait_sent(40)
    run.finish()
    assert run.board.generation == 1
    assert_exact_delivery(run)  # samples unread at the unplug are not intact
    st = run.stats
    assert st.disconnects == 1 and st.reconnects == 1
    assert run.events.count("disconnected") == 1 and "reconnected" in run.events
    assert st.lost_samples == 0 and st.crc_errors == 0


def test_stalled_stream_is_treated_as_a_lost_port(run):
    run.wait_sent(30)
    run.board.inject(Fault.STALL, seconds=2.0)
    run.run_until(lambda: run.stats.reconnects >= 1, 20.0, "a reconnect after the stall")
    run.wait_sent(40)
    run.finish()
    assert_exact_delivery(run)
    st = run.stats
    assert st.stalls >= 1 and "stall" in run.events
    assert st.lost_samples == 0


def test_jitter_changes_counts_not_delivery(run):
    run.board.inject(Fault.JITTER, counts=2)
    run.wait_sent(60)
    run.finish()
    assert_exact_delivery(run)
    counts = np.array([r.counts for r in run.readings])
    assert np.ptp(counts, axis=0).max() >= 1


def test_board_overrun_is_counted_as_lost_and_flagged(run):
    run.wait_sent(20)
    run.board.inject(Fault.OVERRUN, count=5)
    run.wait_sent(30)
    run.finish()
    assert_exact_delivery(run)
    st = run.stats
    assert st.overruns == 1 and st.lost_samples == 5
    assert sum(r.overrun for r in run.readings) == 1


def test_sequence_wrap_is_not_a_gap():
    run = SimLink(board_kw={"first_seq": 65500})
    run.start()
    run.wait_sent(80)
    run.finish()
    assert_exact_delivery(run)
    seqs = [r.seq for r in run.readings]
    assert 65535 in seqs and 0 in seqs
    assert run.stats.lost_samples == 0 and run.stats.seq_discontinuities == 0


def test_every_fault_in_one_session(run):
    b = run.board
    run.wait_sent(20)
    b.inject(Fault.BIT_FLIP, count=3)
    b.inject(Fault.GARBAGE, count=3)
    run.wait_sent(20)
    b.inject(Fault.DROP_BYTES, count=2)
    run.wait_sent(20)
    b.inject(Fault.OVERRUN, count=4)  # alone: a damaged frame would take its flag along
    run.wait_sent(20)
    b.inject(Fault.ENCODER_STATUS, joint=0, flag="cof", count=3)
    run.wait_sent(10)  # a reset drops what is still queued in the board
    b.inject(Fault.RESET, reason=BootReason.WATCHDOG)
    run.wait_sent(30)
    b.inject(Fault.STALL, seconds=1.5)
    run.run_until(lambda: run.stats.reconnects == 1, 20.0, "a reconnect after the stall")
    run.wait_sent(30)
    b.inject(Fault.UNPLUG, seconds=1.0)
    run.run_until(lambda: run.stats.reconnects == 2, 20.0, "a reconnect after the unplug")
    run.wait_sent(30)
    run.finish()
    assert_exact_delivery(run)
    st = run.stats
    assert st.crc_errors >= 3  # the dropped bytes and the garbage may cost a CRC check too
    assert st.lost_samples == 3 + 2 + 4
    assert st.overruns == 1 and st.invalid_by_reason["cof"] == 3
    assert st.board_resets >= 1 and st.stalls == 1 and st.reconnects == 2


def test_start_long_after_open_is_not_a_stall():
    run = SimLink(stall_timeout_s=0.5)
    run.run(5.0)  # idle, not streaming: silence is expected
    run.start()
    run.wait_sent(30)
    run.finish()
    assert_exact_delivery(run)
    assert run.stats.stalls == 0 and run.stats.disconnects == 0
