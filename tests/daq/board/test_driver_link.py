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
