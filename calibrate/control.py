"""Control limits of the interim checks, from the station's own history: Shewhart and EWMA.

Each interim check gives one value (mm: in ``armcal check``, the RMS distance of its points from
their holes).  The
first :data:`MIN_HISTORY` checks with the calibration in service set the
limits (phase I: fewer, no limits yet, said so); every later check is judged
against them (phase II):

* **Shewhart individuals chart**: centre ``x̄`` (the history's mean),
  ``σ = MR̄ / 1.128`` (the mean moving range of consecutive checks, the
  within-station scatter, not inflated by a slow trend), limits
  ``x̄ ± 3σ``;
* **EWMA**: ``z_i = λ x_i + (1 − λ) z_{i−1}`` from ``z_0 = x̄``, ``λ = 0.2``,
  limits ``x̄ ± 3σ √(λ / (2 − λ))`` (the asymptotic ones): it sees a
  sustained shift of one σ that no single check shows.

A check is **out of control** when it is beyond a Shewhart limit or its EWMA
is beyond an EWMA limit.

Pure: floats in, a frozen record out.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import pairwise

MIN_HISTORY = 5
SHEWHART_L = 3.0
EWMA_LAMBDA = 0.2
EWMA_L = 3.0
D2 = 1.128  # the moving range of two: E[MR] = d2 σ


@dataclass(frozen=True)
class ControlVerdict:
    """One check against the history's limits."""

    value_mm: float
    n_history: int
    in_control: bool
    limits: bool  # False: too little history for limits (the check is stored, not judged)
    centre_mm: float | None = None
    sigma_mm: float | None = None
    lcl_mm: float | None = None
    ucl_mm: float | None = None
    ewma_mm: float | None = None
    ewma_lcl_mm: float | None = None
    ewma_ucl_mm: float | None = None
    rule: str | None = None  # what put it out of control

    def words(self) -> str:
        if not self.limits:
            return (f"check value {self.value_mm:.3f} mm; no control limits yet ({self.n_history} of "
                    f"{MIN_HISTORY} checks in the station's history)")
        state = "in control" if self.in_control else f"OUT OF CONTROL ({self.rule})"
        return (f"check value {self.value_mm:.3f} mm, {state}: Shewhart limits {self.lcl_mm:.3f} .. "
                f"{self.ucl_mm:.3f} mm, EWMA {self.ewma_mm:.3f} mm within {self.ewma_lcl_mm:.3f} .. "
                f"{self.ewma_ucl_mm:.3f} mm (from {self.n_history} checks)")

    def to_dict(self) -> dict[str, object]:
        return {"value_mm": self.value_mm, "n_history": self.n_history, "in_control": self.in_control,
                "limits": self.limits, "centre_mm": self.centre_mm, "sigma_mm": self.sigma_mm,
                "lcl_mm": self.lcl_mm, "ucl_mm": self.ucl_mm, "ewma_mm": self.ewma_mm,
                "ewma_lcl_mm": self.ewma_lcl_mm, "ewma_ucl_mm": self.ewma_ucl_mm, "rule": self.rule,
                "words": self.words()}


def judge(history_mm: Sequence[float], value_mm: float, recent_mm: Sequence[float] = ()) -> ControlVerdict:
    """``value_mm`` against the limits of ``history_mm`` (phase I, oldest first); the EWMA starts at
    the centre and runs through ``recent_mm`` (the checks judged since) and then ``value_mm``."""
    h = [float(x) for x in history_mm]
    v = float(value_mm)
    if len(h) < MIN_HISTORY:
        return ControlVerdict(v, len(h), True, False)
    centre = sum(h) / len(h)
    mr = [abs(b - a) for a, b in pairwise(h)]
    sigma = (sum(mr) / len(mr)) / D2
    lcl, ucl = centre - SHEWHART_L * sigma, centre + SHEWHART_L * sigma
    z = centre
    for x in [*recent_mm, v]:
        z = EWMA_LAMBDA * float(x) + (1 - EWMA_LAMBDA) * z
    half = EWMA_L * sigma * math.sqrt(EWMA_LAMBDA / (2 - EWMA_LAMBDA))
    rule = None
    if not lcl <= v <= ucl:
        rule = f"Shewhart: beyond {'the upper' if v > ucl else 'the lower'} limit"
    elif not centre - half <= z <= centre + half:
        rule = "EWMA: a sustained shift"
    return ControlVerdict(v, len(h), rule is None, True, centre, sigma, lcl, ucl, z, centre - half, centre + half,
                          rule)


def chart_series(values_mm: Sequence[float]) -> list[ControlVerdict]:
    """Every check judged in order (what the chart draws and what ``armcal check`` decides): the
    first :data:`MIN_HISTORY` checks set the limits (phase I, not judged); every later one is
    judged against them, and the EWMA runs through every later check, out of control or not
    (phase II)."""
    out: list[ControlVerdict] = []
    phase1: list[float] = []
    after: list[float] = []
    for v in values_mm:
        if len(phase1) < MIN_HISTORY:
            out.append(judge(phase1, v))
            phase1.append(float(v))
        else:
            out.append(judge(phase1, v, after))
            after.append(float(v))
    return out
