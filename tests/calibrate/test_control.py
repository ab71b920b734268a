"""Control limits of the interim checks: Shewhart and EWMA on constructed histories."""

import pytest

from calibrate.control import MIN_HISTORY, chart_series, judge

PHASE1 = [1.0, 1.2, 1.1, 0.9, 1.0]  # moving ranges 0.2, 0.1, 0.2, 0.1: sigma = 0.15 / 1.128


def test_no_limits_before_five_checks():
    v = judge(PHASE1[:4], 9.0)
    assert not v.limits and v.in_control and "no control limits yet (4 of 5" in v.words()
    assert MIN_HISTORY == 5


def test_shewhart_limits_from_the_moving_range():
    sigma = 0.15 / 1.128
    v = judge(PHASE1, 1.0)
    assert v.in_control and v.centre_mm == pytest.approx(1.04) and v.sigma_mm == pytest.approx(sigma)
    assert v.ucl_mm == pytest.approx(1.04 + 3 * sigma) and v.lcl_mm == pytest.approx(1.04 - 3 * sigma)
    out = judge(PHASE1, 1.04 + 3.1 * sigma)
    assert not out.in_control and out.rule.startswith("Shewhart: beyond the upper") and "OUT OF CONTROL" in out.words()


def test_the_ewma_sees_a_sustained_shift_no_single_check_shows():
    sigma = 0.15 / 1.128
    shifted = 1.04 + 1.5 * sigma  # inside the Shewhart limits every time
    verdicts = chart_series(PHASE1 + [shifted] * 8)
    assert all(not v.limits for v in verdicts[:5])
    judged = verdicts[5:]
    assert all(v.lcl_mm < v.value_mm < v.ucl_mm for v in judged)
    first_out = next(i for i, v in enumerate(judged) if not v.in_control)
    assert judged[first_out].rule == "EWMA: a sustained shift" and 1 <= first_out <= 7
    assert all(v.in_control for v in judged[:first_out])
