"""The driver's pure bookkeeping (LinkTracker): sequence gaps, resets, validity."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calibrate.arm import ArmModel
from calibrate.kinematics import counts_to_angles_deg
from calibrate.station import EncoderMounting, StationConfig
from daq.cli.board_cmds import display_angles_deg
from daq.enc3.codec import Sample, encode_word
from daq.enc3.link_stats import LinkTracker


def sample(seq, counts=(512, 512, 512), flags=1, **bad):
    return Sample(seq & 0xFFFF, 0, flags, tuple(encode_word(c, **bad) for c in counts))


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 0xFFFF), st.lists(st.booleans(), min_size=2, max_size=300), st.data())
def test_lost_samples_equal_the_frames_dropped_across_the_wrap(start, keep, data):
    keep[0] = keep[-1] = True  # a loss is only seen once a later frame arrives
    seqs = [(start + i) & 0xFFFF for i, k in enumerate(keep) if k]
    tracker = LinkTracker()
    i = 0
    while i < len(seqs):  # arbitrary batches, as reads deliver them
        n = data.draw(st.integers(1, 20))
        tracker.readings([sample(s) for s in seqs[i:i + n]], 0.0, "")
        i += n
    assert tracker.stats.lost_samples == keep.count(False)
    assert tracker.stats.samples == len(seqs)
    assert tracker.stats.seq_discontinuities == 0


def test_boot_and_reconnect_restart_the_sequence():
    t = LinkTracker()
    t.readings([sample(s) for s in (100, 101, 102)], 0.0, "")
    t.on_boot()
    t.readings([sample(0), sample(1)], 0.0, "")
    t.restart_sequence()
    t.readings([sample(500), sample(502)], 0.0, "")
    assert t.stats.board_resets == 1
    assert t.stats.lost_samples == 1 and t.stats.seq_discontinuities == 0


def test_backwards_seq_without_boot_is_a_discontinuity_not_a_loss():
    t = LinkTracker()
    t.readings([sample(1000), sample(10)], 0.0, "")
    assert t.stats.lost_samples == 0 and t.stats.seq_discontinuities == 1


def test_validity_reasons_and_angles_follow_the_mounting():
    mounting = EncoderMounting(zeros_deg=(-179.5, -180.25, 10.0), signs=(1, -1, 1))
    arm = ArmModel.nominal(StationConfig(encoders=mounting))  # the board hands out counts; the model, angles
    t = LinkTracker()
    good = sample(1, counts=(0, 256, 1000))
    (r,) = t.readings([good], 12.5, "2026-01-01T00:00:00+00:00")
    want = counts_to_angles_deg(np.array([0, 256, 1000]), mounting.zeros_deg, mounting.signs)
    assert display_angles_deg(r, arm) == pytest.approx(list(want))
    assert not hasattr(r, "angles_deg")
    assert r.host_monotonic_s == 12.5 and r.host_utc.startswith("2026")
    words = (encode_word(5, lin=True), encode_word(6, mag_inc=True), encode_word(7, parity_error=True))
    (bad,) = t.readings([Sample(2, 0, 3, words)], 0.0, "")
    assert bad.valid == (False, True, False) and bad.reasons == ("lin", None, "parity")
    shown = display_angles_deg(bad, arm)
    assert shown[0] is None and shown[2] is None and shown[1] is not None
    assert bad.warnings == (False, True, False) and bad.overrun
    assert t.stats.invalid_readings == 2 and t.stats.overruns == 1 and t.stats.magnet_warnings == 1
    assert t.stats.invalid_by_reason["lin"] == 1 and t.stats.invalid_by_reason["parity"] == 1


def test_frames_read_together_are_dated_by_the_board_clock_back_from_their_arrival():
    """A host that reads late gets many frames at once: each is dated when the board latched it."""
    t = LinkTracker()
    period_us = 10_000
    (first,) = t.readings([Sample(0, 1_000_000, 0, (0, 0, 0))], 5.0, "")
    late = [Sample(i, 1_000_000 + i * period_us, 0, (0, 0, 0)) for i in range(1, 31)]
    got = t.readings(late, 5.5, "")  # 30 frames latched over 0.29 s, read in one go at 5.5 s
    stamps = [r.host_monotonic_s for r in got]
    assert first.host_monotonic_s == 5.0 and stamps[-1] == 5.5
    assert stamps == pytest.approx([5.5 - (30 - i) * 0.01 for i in range(1, 31)])
    # across the 32-bit clock's wrap, the same
    t = LinkTracker()
    wrap = [Sample(i, (2**32 - 20_000 + i * period_us) % 2**32, 0, (0, 0, 0)) for i in range(4)]
    assert [r.host_monotonic_s for r in t.readings(wrap, 9.0, "")] == pytest.approx([8.97, 8.98, 8.99, 9.0])


def test_a_board_clock_that_cannot_be_trusted_dates_nothing_before_the_previous_reading():
    t = LinkTracker()
    t.readings([Sample(0, 0, 0, (0, 0, 0))], 1.0, "")
    # a clock far ahead of the frame before it: not a batch held up in transit, dated at arrival
    jump = t.readings([Sample(1, 0, 0, (0, 0, 0)), Sample(2, 30_000_000, 0, (0, 0, 0))], 1.2, "")
    assert [r.host_monotonic_s for r in jump] == [1.2, 1.2]
    # never before the previous reading's date, and never backwards within a batch
    back = t.readings([Sample(3, 30_000_000, 0, (0, 0, 0)), Sample(4, 30_500_000, 0, (0, 0, 0))], 1.3, "")
    assert [r.host_monotonic_s for r in back] == [1.2, 1.3]
    odd = t.readings([Sample(5, 31_000_000, 0, (0, 0, 0)), Sample(6, 30_990_000, 0, (0, 0, 0))], 1.4, "")
    assert [r.host_monotonic_s for r in odd] == [1.4, 1.4]
