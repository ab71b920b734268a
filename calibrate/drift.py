"""Drift of the arm against the calibration in service: each night's zeros and residual means, and a
change detector.

Each night's poses (those no calibration in service was fitted to) are
measured with the calibration in service.  Two figures a night:

* the **per-joint zero offsets**: the three encoder zeros that would fit
  tonight's poses best with every other parameter held at the calibration's
  value (one linearised least-squares step, :func:`night_offsets`), with
  their standard errors: tonight's own scatter, and the calibration's own
  error as tonight's poses see it in the zeros (``G C Gᵀ``, ``G = J_z⁺ J``,
  ``C`` the calibration's covariance);
* the **residual means** (x, y, z, mm) of tonight's poses, with their
  standard errors.

The detector (:func:`detect_drift`), per joint on the standardised offsets
``s = offset / se``: **Shewhart** (one night beyond ``|s| > 3``) or a
two-sided **CUSUM** (``C⁺ = max(0, C⁺ + s − k)``, ``C⁻`` alike, ``k = 0.5``,
alarm at ``h = 4``; ``s`` clipped to ±3 in the sums, so that one wild night
is Shewhart's alarm of that night and not a CUSUM alarm for a week after).  A drift is named with its start (the first night of the
run that set the alarm off: the night after the CUSUM was last at zero) and
its rate (the least-squares slope of the offsets over the nights since the
calibration, degrees a day).

Pure: numpy in, frozen dataclasses out.
"""

from __future__ import annotations

import datetime as dt
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from calibrate.arm import ArmModel
from calibrate.kinematics import float3
from calibrate.params import ZERO
from calibrate.station import StationConfig

SHEWHART_LIMIT = 3.0
CUSUM_K = 0.5
CUSUM_H = 4.0


@dataclass(frozen=True)
class NightOffsets:
    """One night's zero offsets (deg) and residual means (mm) against a calibration."""

    night: dt.date
    n_poses: int
    zero_offset_deg: tuple[float, float, float]
    zero_se_deg: tuple[float, float, float]
    residual_mean_mm: tuple[float, float, float]
    residual_se_mm: tuple[float, float, float]

    def to_dict(self) -> dict[str, object]:
        return {"night": self.night.isoformat(), "n_poses": self.n_poses,
                "zero_offset_deg": list(self.zero_offset_deg), "zero_se_deg": list(self.zero_se_deg),
                "residual_mean_mm": list(self.residual_mean_mm), "residual_se_mm": list(self.residual_se_mm)}


def night_offsets(night: dt.date, params15: np.ndarray, covariance15: np.ndarray | None, counts: np.ndarray,
                  targets_m: np.ndarray, station: StationConfig) -> NightOffsets:
    """The zero offsets and residual means of one night's poses against the calibration ``params15``."""
    arm = ArmModel.of(np.asarray(params15, float), station)
    c = np.asarray(counts, float).reshape(-1, 3)
    r = (np.asarray(targets_m, float).reshape(-1, 3) - arm.tip_m(c)).reshape(-1)  # (3N,) m
    jac = arm.jacobian(c).reshape(-1, 15)  # (3N, 15) m per deg or m
    jz = jac[:, ZERO]  # (3N, 3) m per deg
    pz = np.linalg.pinv(jz)
    dz = pz @ r
    dof = max(len(r) - 3, 1)
    s2 = float(np.sum((r - jz @ dz) ** 2)) / dof
    cov = s2 * np.linalg.pinv(jz.T @ jz)
    if covariance15 is not None:  # the calibration's own error, as tonight's poses see it in the zeros
        g = pz @ jac
        cov = cov + g @ np.asarray(covariance15, float) @ g.T
    se = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    res = r.reshape(-1, 3) * 1e3
    n = len(res)
    rse = res.std(axis=0, ddof=1) / math.sqrt(n) if n > 1 else np.full(3, np.inf)
    return NightOffsets(night, n, float3(dz), float3(se), float3(res.mean(axis=0)), float3(rse))


@dataclass(frozen=True)
class Drift:
    """A named drift of one joint's zero."""

    joint: int  # 1..3
    rate_deg_per_day: float
    since: dt.date
    offset_deg: float  # the latest night's offset
    rule: str  # "Shewhart" or "CUSUM"

    def words(self) -> str:
        return (f"joint {self.joint} zero moving about {self.rate_deg_per_day:+.2f}°/day since "
                f"{self.since.isoformat()} ({self.offset_deg:+.3f}° on the latest night; {self.rule})")

    def to_dict(self) -> dict[str, object]:
        return {"joint": self.joint, "rate_deg_per_day": self.rate_deg_per_day, "since": self.since.isoformat(),
                "offset_deg": self.offset_deg, "rule": self.rule, "words": self.words()}


def _rate(nights: Sequence[NightOffsets], joint: int, start: int, calibrated_on: dt.date | None) -> float:
    """Least-squares slope (deg/day) of the offsets of the nights from ``start`` on, with the night
    before them; from the first night on, the calibration's own date (offset 0 by definition)
    stands in for that night when given."""
    first = max(start - 1, 0)
    days = [float((n.night - nights[0].night).days) for n in nights[first:]]
    z = [n.zero_offset_deg[joint] for n in nights[first:]]
    if start == 0 and calibrated_on is not None:
        days.insert(0, float((calibrated_on - nights[0].night).days))
        z.insert(0, 0.0)
    if len(days) < 2 or max(days) == min(days):
        return float("nan")
    return float(np.polyfit(np.array(days), np.array(z), 1)[0])


def detect_drift(nights: Sequence[NightOffsets], calibrated_on: dt.date | None = None, *,
                 shewhart: float = SHEWHART_LIMIT, k: float = CUSUM_K, h: float = CUSUM_H) -> list[Drift]:
    """The joints whose zero drifts tonight (the latest night in alarm; see the module's rule), an
    empty list when none does.  ``calibrated_on``: the date of the calibration the offsets are
    measured against (anchors the rate of a drift that began with the first night)."""
    ordered = sorted(nights, key=lambda n: n.night)
    out = []
    for j in range(3):
        hi = lo = 0.0
        start = 0
        alarm = None
        for i, n in enumerate(ordered):
            se = n.zero_se_deg[j]
            s = n.zero_offset_deg[j] / se if se > 0 else 0.0
            if hi == 0.0 and lo == 0.0:
                start = i
            c = min(max(s, -shewhart), shewhart)  # one wild night is Shewhart's, not a lasting CUSUM alarm
            hi, lo = max(0.0, hi + c - k), max(0.0, lo - c - k)
            if abs(s) > shewhart or hi > h or lo > h:
                alarm = (i, "Shewhart" if abs(s) > shewhart else "CUSUM", start)
        if alarm is not None and alarm[0] == len(ordered) - 1:  # in alarm tonight
            out.append(Drift(j + 1, _rate(ordered, j, alarm[2], calibrated_on), ordered[alarm[2]].night,
                             ordered[-1].zero_offset_deg[j], alarm[1]))
    return out
