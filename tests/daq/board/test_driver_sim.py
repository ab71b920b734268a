"""The driver against the simulated board on real ptys, with every fault.

Ground truth is ``board.sent``: every SAMPLE the board put on the wire and
whether it went out intact.  Each test checks that the driver delivered
exactly the intact streamed frames, in order (so no corrupted frame was
accepted and none lost), and that its counters match what was injected.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from support import wait_for

from calibrate.arm import ArmModel
from calibrate.kinematics import counts_to_angles_deg
from daq.board.driver import BoardDriver
from daq.cli.board_cmds import display_angles_deg
from daq.enc3.codec import BootReason

board_mod = pytest.importorskip("firmware_sim.board")
SimulatedBoard, Fault = board_mod.SimulatedBoard, board_mod.Fault

RATE_HZ = 200


class Run:
    """A board and a driver streaming from it; collects every reading."""

    def __init__(self, board_kw=None, **drv_kw):
        self.board = SimulatedBoard(seed=7, **(board_kw or {})).start()
        self.readings = []
        self.events = []
        kw = {"rate_hz": RATE_HZ, "ack_timeout_s": 0.3, "retries": 3, "stall_timeout_s": 1.0}
        kw.update(drv_kw)
        self.drv = BoardDriver(
            self.board.link, baud=self.board.baud,
            on_sample=self.readings.append,
            on_event=lambda kind, detail: self.events.append(kind), **kw,
        )

    def __enter__(self):
        try:
            self.drv.open()
            self.drv.start()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self):
        self.drv.close()
        self.board.stop()

    def wait_sent(self, n, timeout_s=15.0):
        """Until the board has sent ``n`` more streamed samples than now."""
        target = len(self.board.sent) + n
        wait_for(lambda: len(self.board.sent) >= target, timeout_s, what=f"the board to send {target} samples")

    def finish(self):
        """STOP, then let every frame on the wire arrive."""
        self.drv.stop()
        n_sent = len(self.board.sent)
        time.sleep(0.3)
        assert len(self.board.sent) == n_sent, "board still streaming after STOP"
        wait_for(lambda: len(self.readings) >= len(self.expected()), 5.0, what="last frames")
        time.sleep(0.1)

    def expected(self):
        return [(s.seq, s.words) for s in self.board.sent if s.intact and s.flags & 1]

    def delivered(self):
        return [(r.seq, r.words) for r in self.readings]

    def corrupted(self, fault):
        return sum(1 for s in self.board.sent if not s.intact and s.fault == fault)


def assert_exact_delivery(run):
    assert run.delivered() == run.expected()
    assert run.drv.stats.samples == len(run.expected())


@pytest.mark.timeout(60)
def test_clean_stream_every_frame_in_order_and_angles_from_mounting():
    with Run() as run:
        run.board.set_joint_angles_deg((10.0, -35.0, 60.0))
        run.wait_sent(100)
        run.finish()
        assert_exact_delivery(run)
        st = run.drv.stats
        assert st.lost_samples == st.crc_errors == st.invalid_readings == 0
        last = run.readings[-1]
        assert last.counts == run.board.counts
        zeros = run.board.station.encoders.zeros_deg
        angles = display_angles_deg(last, ArmModel.nominal(run.board.station))
        assert np.allclose(angles, counts_to_angles_deg(np.array(last.counts), zeros))
        # the true arm's encoder zeros differ from nominal by under a degree
        assert np.allclose(angles, (10.0, -35.0, 60.0), atol=1.5)
        assert all(r.streamed for r in run.readings)
        assert run.drv.read_one().streamed is False


@pytest.mark.timeout(60)
def test_bit_flips_are_refused_and_counted():
    with Run() as run:
        run.wait_sent(20)
        run.board.inject(Fault.BIT_FLIP, count=5)
        run.wait_sent(60)
        run.finish()
        assert run.corrupted("bit_flip") == 5
        assert_exact_delivery(run)
        assert run.drv.stats.crc_errors == 5
        assert run.drv.stats.lost_samples == 5


@pytest.mark.timeout(60)
def test_dropped_bytes_lose_only_the_damaged_frames():
    with Run() as run:
        run.wait_sent(20)
        run.board.inject(Fault.DROP_BYTES, count=4)
        run.wait_sent(60)
        run.finish()
        assert run.corrupted("drop_bytes") == 4
        assert_exact_delivery(run)
        assert run.drv.stats.lost_samples == 4


@pytest.mark.timeout(60)
def test_garbage_between_frames_costs_nothing():
    with Run() as run:
        run.wait_sent(20)
        run.board.inject(Fault.GARBAGE, count=6)
        run.wait_sent(60)
        run.finish()
        assert_exact_delivery(run)
        assert run.drv.stats.lost_samples == 0
        assert run.drv.stats.dropped_bytes > 0


@pytest.mark.timeout(60)
def test_lost_ack_is_retried():
    with Run() as run:
        run.wait_sent(10)
        run.board.inject(Fault.LOSE_ACK, count=1)
        run.drv.stop()  # first STOP's ACK is lost; the retry is answered
        assert run.drv.stats.retries >= 1
        run.board.inject(Fault.LOSE_ACK, count=2)
        run.drv.start()
        run.wait_sent(20)
        run.finish()
        assert_exact_delivery(run)
        assert run.drv.stats.retries >= 3
        assert run.board.stats.get("answers_lost") == 3


@pytest.mark.timeout(60)
@pytest.mark.parametrize("flag", ["ocf", "cof", "lin", "magnet_range", "parity"])
def test_each_invalid_encoder_flag_is_counted_by_reason(flag):
    with Run() as run:
        run.wait_sent(10)
        run.board.inject(Fault.ENCODER_STATUS, joint=1, flag=flag, count=7)
        run.wait_sent(30)
        run.finish()
        assert_exact_delivery(run)
        st = run.drv.stats
        assert st.invalid_readings == 7 and st.invalid_by_reason[flag] == 7
        bad = [r for r in run.readings if not r.valid[1]]
        assert len(bad) == 7
        arm = ArmModel.nominal(run.board.station)
        assert all(display_angles_deg(r, arm)[1] is None and r.reasons[1] == flag for r in bad)
        assert all(r.valid[0] and r.valid[2] and display_angles_deg(r, arm)[0] is not None for r in bad)


@pytest.mark.timeout(60)
@pytest.mark.parametrize("flag", ["mag_inc", "mag_dec"])
def test_magnet_movement_is_a_warning_not_invalid(flag):
    with Run() as run:
        run.wait_sent(10)
        run.board.inject(Fault.ENCODER_STATUS, joint=2, flag=flag, count=4)
        run.wait_sent(20)
        run.finish()
        assert_exact_delivery(run)
        assert run.drv.stats.invalid_readings == 0
        assert run.drv.stats.magnet_warnings == 4
        assert sum(r.warnings[2] for r in run.readings) == 4


@pytest.mark.timeout(90)
def test_a_reset_storm_keeps_the_event_log_bounded_and_counts_what_it_dropped():
    with Run(max_events=5) as run:
        run.wait_sent(20)
        for _ in range(12):
            run.board.inject(Fault.RESET, reason=BootReason.BROWN_OUT)
            run.wait_sent(5)
        run.finish()
        boots = run.events.count("boot")
        assert boots == 12 == run.drv.stats.board_resets
        assert len(run.drv.events) == 5
        assert run.drv.events_dropped == len(run.events) - 5
        assert [kind for _, kind, _ in run.drv.events] == run.events[-5:]


@pytest.mark.timeout(60)
def test_reset_with_boot_restarts_the_stream_by_itself():
    with Run() as run:
        run.wait_sent(30)
        run.board.inject(Fault.RESET, reason=BootReason.BROWN_OUT)
        run.wait_sent(40)
        run.finish()
        assert_exact_delivery(run)
        st = run.drv.stats
        assert st.board_resets == 1 and "boot" in run.events
        assert st.lost_samples == 0 and st.seq_discontinuities == 0  # seq 0 after BOOT is no gap
        seqs = [r.seq for r in run.readings]
        assert 0 in seqs[1:]


@pytest.mark.timeout(60)
def test_unplug_for_a_few_seconds_reconnects_without_restart():
    with Run() as run:
        run.wait_sent(30)
        old_device = run.board.device
        t_unplug = time.monotonic()
        run.board.inject(Fault.UNPLUG, seconds=3.0)  # a few seconds: the backoff reaches 1 s
        wait_for(lambda: "disconnected" in run.events, 5.0, what="the driver to see the port go")
        assert run.drv.connected is False
        wait_for(lambda: run.drv.stats.reconnects == 1, 20.0, what="reconnect")
        assert time.monotonic() - t_unplug >= 3.0
        run.wait_sent(40)
        run.finish()
        assert run.board.device != old_device
        assert_exact_delivery(run)  # samples unread at the unplug are not intact
        st = run.drv.stats
        assert st.disconnects == 1 and st.reconnects == 1
        assert run.events.count("disconnected") == 1 and "reconnected" in run.events
        assert st.lost_samples == 0 and st.crc_errors == 0


@pytest.mark.timeout(60)
def test_stalled_stream_is_treated_as_a_lost_port():
    with Run() as run:
        run.wait_sent(30)
        run.board.inject(Fault.STALL, seconds=2.0)
        wait_for(lambda: run.drv.stats.reconnects >= 1, 20.0, what="reconnect after stall")
        run.wait_sent(40)
        run.finish()
        assert_exact_delivery(run)
        st = run.drv.stats
        assert st.stalls >= 1 and "stall" in run.events
        assert st.lost_samples == 0


@pytest.mark.timeout(60)
def test_jitter_changes_counts_not_delivery():
    with Run() as run:
        run.board.inject(Fault.JITTER, counts=2)
        run.wait_sent(60)
        run.finish()
        assert_exact_delivery(run)
        counts = np.array([r.counts for r in run.readings])
        assert np.ptp(counts, axis=0).max() >= 1


@pytest.mark.timeout(60)
def test_board_overrun_is_counted_as_lost_and_flagged():
    with Run() as run:
        run.wait_sent(20)
        run.board.inject(Fault.OVERRUN, count=5)
        run.wait_sent(30)
        run.finish()
        assert_exact_delivery(run)
        st = run.drv.stats
        assert st.overruns == 1 and st.lost_samples == 5
        assert sum(r.overrun for r in run.readings) == 1


@pytest.mark.timeout(60)
def test_sequence_wrap_is_not_a_gap():
    with Run(board_kw={"first_seq": 65500}) as run:
        run.wait_sent(80)
        run.finish()
        assert_exact_delivery(run)
        seqs = [r.seq for r in run.readings]
        assert 65535 in seqs and 0 in seqs
        assert run.drv.stats.lost_samples == 0 and run.drv.stats.seq_discontinuities == 0


@pytest.mark.timeout(90)
def test_every_fault_in_one_session():
    with Run() as run:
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
        b.inject(Fault.UNPLUG, seconds=1.0)
        wait_for(lambda: run.drv.stats.reconnects == 1, 20.0, what="reconnect")
        run.wait_sent(30)
        run.finish()
        assert_exact_delivery(run)
        st = run.drv.stats
        assert st.crc_errors >= 3
        assert st.lost_samples == 3 + 2 + 4
        assert st.overruns == 1 and st.invalid_by_reason["cof"] == 3
        assert st.board_resets >= 1 and st.reconnects == 1
