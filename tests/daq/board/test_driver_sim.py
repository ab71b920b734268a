"""The driver's thread against the simulated board on real ptys.

Ground truth is ``board.sent``: every SAMPLE the board put on the wire and
whether it went out intact.  Each test checks that the driver delivered
exactly the intact streamed frames, in order, and that its counters match
what was injected.  Each fault on its own, and every rule of the link, is
tested on a fake clock in ``test_link_sim.py`` (the session and the board's
engine are the same code); here is what only the thread and a pty show:
streaming through termios, the port closed and reopened (a stall, a new pty
after an unplug), and the driver's bounded event log (its backoff is in
``test_driver_peer.py``).
"""

from __future__ import annotations

import numpy as np
import pytest
from support import wait_for

from calibrate.arm import ArmModel
from calibrate.kinematics import counts_to_angles_deg
from daq.board.driver import BoardDriver, LinkSettings
from daq.cli.board_cmds import display_angles_deg
from daq.enc3.codec import BootReason

board_mod = pytest.importorskip("firmware_sim.board")
SimulatedBoard, BoardSpec, Fault = board_mod.SimulatedBoard, board_mod.BoardSpec, board_mod.Fault

RATE_HZ = 200


class Run:
    """A board and a driver streaming from it; collects every reading."""

    def __init__(self, board_kw=None, **drv_kw):
        self.board = SimulatedBoard(BoardSpec(seed=7, **(board_kw or {}))).start()
        self.readings = []
        self.events = []
        self.drv = BoardDriver(
            self.board.link, baud=self.board.baud,
            link=LinkSettings(rate_hz=RATE_HZ, ack_timeout_s=0.3, retries=3, stall_timeout_s=1.0),
            on_sample=self.readings.append,
            on_event=lambda ev: self.events.append(ev.kind), **drv_kw,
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
        """STOP: every SAMPLE went out before its ACK, so it has arrived when stop() returns."""
        self.drv.stop()
        assert not self.board.streaming, "board still streaming after STOP"
        wait_for(lambda: len(self.readings) >= len(self.expected()), 5.0, what="last frames")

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
        b.inject(Fault.STALL, seconds=1.5)  # no frame for the stall timeout: the port is closed and reopened
        wait_for(lambda: run.drv.stats.reconnects == 1, 20.0, what="reconnect after the stall")
        run.wait_sent(30)
        b.inject(Fault.UNPLUG, seconds=1.0)
        wait_for(lambda: run.drv.stats.reconnects == 2, 20.0, what="reconnect after the unplug")
        run.wait_sent(30)
        run.finish()
        assert_exact_delivery(run)
        st = run.drv.stats
        assert st.crc_errors >= 3
        assert st.lost_samples == 3 + 2 + 4
        assert st.overruns == 1 and st.invalid_by_reason["cof"] == 3
        assert st.board_resets >= 1 and st.stalls >= 1 and st.reconnects == 2

