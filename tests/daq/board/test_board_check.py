"""``armcal board check``'s verdict: a pure function of the counted readings, tested without a board."""

from __future__ import annotations

import pytest

from daq.board.check import (
    FAULT_WINDOW_SHARE,
    CheckRules,
    CheckStats,
    CheckTally,
    Code,
    Level,
    LinkCounters,
    judge,
)
from daq.enc3.codec import encode_word
from daq.enc3.link_stats import Reading

RULES = CheckRules(rate_hz=100, settle_s=0.3, settle_tolerance_counts=1)
GOOD = encode_word(300)


def _reading(i: int, words: tuple[int, int, int], rate_hz: float = 100.0) -> Reading:
    return Reading(seq=i % 65536, t_us=i * 10_000, flags=1, words=words, counts=(0, 0, 0), valid=(True,) * 3,
                   reasons=(None,) * 3, warnings=(False,) * 3, host_monotonic_s=i / rate_hz, host_utc="")


def _stats(words_of, n: int = 1000, link: LinkCounters | None = None, rate_hz: float = 100.0) -> CheckStats:
    tally = CheckTally().add_all(_reading(i, words_of(i), rate_hz) for i in range(n))
    return tally.stats(link or LinkCounters())


def _only(verdict, encoder):
    found = verdict.about(encoder)
    assert len(found) == 1, found
    return found[0]


def test_a_good_board_is_ready_with_one_good_line_an_encoder():
    stats = _stats(lambda i: (GOOD, GOOD, GOOD))
    verdict = judge(stats, RULES)
    assert verdict.level is Level.OK and verdict.exit_code == 0
    assert [_only(verdict, j).code for j in (1, 2, 3)] == [Code.GOOD] * 3
    assert stats.achieved_rate_hz == pytest.approx(100.0)
    e = stats.encoders[0]
    assert (e.samples, e.valid, e.noise_counts_rms, e.spread_counts) == (1000, 1000, 0.0, 0)


def test_a_magnet_too_far_is_said_as_the_builder_fixes_it():
    far = encode_word(300, mag_dec=True)
    verdict = judge(_stats(lambda i: (GOOD, far, GOOD)), RULES)
    f = _only(verdict, 2)
    assert (f.level, f.code) == (Level.FAULT, Code.TOO_FAR)
    assert f"encoder {f.encoder}: {f.words}" == "encoder 2: magnet too far from the chip (MagDEC 100 %): move it closer"
    assert verdict.exit_code == 1 and verdict.level_of(1) is Level.OK
    close = encode_word(300, mag_inc=True)
    assert _only(judge(_stats(lambda i: (close, GOOD, GOOD)), RULES), 1).code is Code.TOO_CLOSE


@pytest.mark.parametrize(("bit", "code"), [
    ({"cof": True}, Code.CORDIC_OVERFLOW),
    ({"lin": True}, Code.OFF_CENTRE),
    ({"ocf": False}, Code.NOT_READY),
    ({"parity_error": True}, Code.PARITY),
    ({"mag_inc": True, "mag_dec": True}, Code.FIELD_OUT_OF_RANGE),
])
def test_a_status_bit_is_a_fault_from_the_share_that_refuses_a_quarter_of_the_captures(bit, code):
    # 31 readings a settle window (0.3 s at 100 Hz): a quarter of the windows refused from 0.92 % on
    bad = encode_word(300, **bit)
    assert RULES.window_readings == 31
    assert RULES.refused_share(0.0092) == pytest.approx(FAULT_WINDOW_SHARE, abs=0.002)
    few = judge(_stats(lambda i: (GOOD, GOOD, bad if i % 200 == 0 else GOOD)), RULES)   # 0.5 %: 14 % refused
    many = judge(_stats(lambda i: (GOOD, GOOD, bad if i % 100 == 0 else GOOD)), RULES)  # 1 %: 27 % refused
    assert (_only(few, 3).code, _only(few, 3).level) == (code, Level.WARN) and few.exit_code == 0
    assert (_only(many, 3).code, _only(many, 3).level) == (code, Level.FAULT) and many.exit_code == 1
    assert "(" in _only(many, 3).words and "1 %" in _only(many, 3).words
    # at a slower rate fewer readings fill a window: the same share refuses fewer of them
    slow = CheckRules(rate_hz=20, settle_s=0.3)
    assert judge(_stats(lambda i: (GOOD, GOOD, bad if i % 100 == 0 else GOOD)), slow).about(3)[0].level is Level.WARN


def test_a_dead_or_stuck_do_line_is_named_by_its_pin():
    dead = judge(_stats(lambda i: (GOOD, 0, GOOD)), RULES)
    assert _only(dead, 2).code is Code.NOT_CONNECTED and "GP5" in _only(dead, 2).words
    stuck = judge(_stats(lambda i: (GOOD, GOOD, 0xFFFF)), RULES)
    assert _only(stuck, 3).code is Code.STUCK_HIGH and "GP6" in _only(stuck, 3).words


def test_noise_at_rest_flicker_within_the_settle_tolerance_is_normal_beyond_it_a_fault():
    flicker = _stats(lambda i: (encode_word(1023 if i % 2 else 0), GOOD, encode_word(300 + i % 3)))
    assert flicker.encoders[0].spread_counts == 1  # across the 1023 -> 0 wrap: neighbours
    assert flicker.encoders[0].noise_counts_rms == pytest.approx(0.5)
    verdict = judge(flicker, RULES)
    assert (_only(verdict, 1).code, _only(verdict, 1).level) == (Code.FLICKER, Level.OK)
    wander = _only(verdict, 3)
    assert (wander.code, wander.level) == (Code.NOT_STEADY, Level.FAULT)
    assert "spread 2 counts" in wander.words and "a capture allows 1" in wander.words
    assert judge(flicker, CheckRules(settle_tolerance_counts=2)).level_of(3) is Level.OK


def test_the_link_no_samples_a_slow_board_resets_and_lost_frames():
    assert judge(_stats(lambda i: (GOOD,) * 3, n=0), RULES).findings[0].code is Code.NO_SAMPLES
    slow = judge(_stats(lambda i: (GOOD,) * 3, n=100, rate_hz=40.0), RULES)
    assert [(f.code, f.level) for f in slow.about(None)] == [(Code.SLOW, Level.FAULT)]
    assert "40 Hz of the 100 Hz asked" in slow.about(None)[0].words
    link = LinkCounters(lost_frames=3, crc_errors=2, board_resets=1)
    found = judge(_stats(lambda i: (GOOD,) * 3, link=link), RULES).about(None)
    assert [(f.code, f.level) for f in found] == [
        (Code.LOST_FRAMES, Level.WARN), (Code.RESETS, Level.FAULT), (Code.CRC_ERRORS, Level.WARN)]


def test_a_corrupted_words_bits_are_not_taken_for_the_chips():
    garbled = encode_word(300, cof=True, lin=True) ^ 0x0001  # parity wrong: its COF and LIN mean nothing
    verdict = judge(_stats(lambda i: (GOOD, garbled if i % 2 else GOOD, GOOD)), RULES)
    assert [f.code for f in verdict.about(2)] == [Code.PARITY]
    assert "parity errors 50 %" in verdict.about(2)[0].words


def test_the_pins_the_check_names_are_the_wiring_hardware_md_draws():
    import re

    from support import REPO

    from daq.board.check import DO_PINS

    text = (REPO / "docs/hardware.md").read_text()
    rows = {m[1].strip(): m[2] for m in re.finditer(r"^\| ([^|]+) \| \*\*(GP\d+)\*\*", text, re.M)}
    assert rows == {"CSn (chip select, shared)": "GP2", "CLK (SSI clock, shared)": "GP3",
                    "DO of joint 1": DO_PINS[0], "DO of joint 2": DO_PINS[1], "DO of joint 3": DO_PINS[2]}
    assert DO_PINS == ("GP4", "GP5", "GP6")
    rule = (REPO / "contrib/udev/99-armcal-rp2040.rules").read_text()
    assert 'ATTRS{idVendor}=="2e8a", ATTRS{idProduct}=="0005"' in rule and "2E8A:0005" in text
