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

The detector (:func:`detect_drift`), per joint, tonight: **Shewhart** on
the standardised offset ``s = offset / se`` (``|s| > 3``), or a two-sided
**CUSUM** on the change since the first tracked night (the first within
Shewhart's limit), standardised by the
two nights' own errors and the calibration's error as the two pose sets see
it differently (``c``; ``C⁺ = max(0, C⁺ + c − k)``, ``C⁻`` alike,
``k = 0.5``, alarm at ``h = 4``): the calibration's own error is the same
every night and cancels in the change, so the sums are of independent
nights; ``c`` is clipped to ±3 in the sums, so that one wild night is
Shewhart's alarm of that night and not a CUSUM alarm for a week after.  A
drift is named with its start (back from tonight over the nights whose
offset is beyond one standard error on tonight's side) and its rate (the
least-squares slope of the offsets from the night before the start on,
degrees a day).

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
    zero_night_se_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)  # the night's own share of zero_se_deg
    # G = J_z⁺ J (3 x 15): how the calibration's error shows in tonight's zero offsets (empty: not known)
    gain: tuple[tuple[float, ...], ...] = ()

    def to_dict(self) -> dict[str, object]:
        return {"night": self.night.isoformat(), "n_poses": self.n_poses,
                "zero_offset_deg": list(self.zero_offset_deg), "zero_se_deg": list(self.zero_se_deg),
                "zero_night_se_deg": list(self.zero_night_se_deg),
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
    night_se = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    g = pz @ jac
    if covariance15 is not None:  # the calibration's own error, as tonight's poses see it in the zeros
        cov = cov + g @ np.asarray(covariance15, float) @ g.T
    se = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    res = r.reshape(-1, 3) * 1e3
    n = len(res)
    rse = res.std(axis=0, ddof=1) / math.sqrt(n) if n > 1 else np.full(3, np.inf)
    return NightOffsets(night, n, float3(dz), float3(se), float3(res.mean(axis=0)), float3(rse), float3(night_se),
                        tuple(tuple(float(v) for v in row) for row in g))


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


def _change_sd(n: NightOffsets, first: NightOffsets, j: int, covariance15: np.ndarray | None) -> float:
    """Standard error of joint ``j``'s change of offset from ``first`` to ``n``: the two nights' own,
    and the calibration's error as the two pose sets see it differently (``(G_n − G_1) C (G_n − G_1)ᵀ``)."""
    var = n.zero_night_se_deg[j] ** 2 + first.zero_night_se_deg[j] ** 2
    if covariance15 is not None and n.gain and first.gain:
        dg = np.asarray(n.gain[j]) - np.asarray(first.gain[j])
        var += float(dg @ np.asarray(covariance15, float) @ dg)
    return math.sqrt(max(var, 0.0))


def _alarm_tonight(ordered: Sequence[NightOffsets], j: int, s: Sequence[float], shewhart: float, k: float,
                   h: float, covariance15: np.ndarray | None) -> str | None:
    """Which rule has joint ``j`` in alarm on the latest night (None: neither)."""
    if not ordered:
        return None
    if abs(s[-1]) > shewhart:
        return "Shewhart"
    calm = [i for i, v in enumerate(s) if abs(v) <= shewhart]  # a wild night is no reference
    if not calm:
        return None
    first = ordered[calm[0]]
    hi = lo = 0.0
    for n in ordered[calm[0] + 1:]:
        # the CUSUM sums the change since the first night: the calibration's own error, the same
        # every night, cancels, so that it sums independent nights
        sd = _change_sd(n, first, j, covariance15)
        c = (n.zero_offset_deg[j] - first.zero_offset_deg[j]) / sd if sd > 0 else 0.0
        c = min(max(c, -shewhart), shewhart)  # one wild night is Shewhart's, not a lasting CUSUM alarm
        hi, lo = max(0.0, hi + c - k), max(0.0, lo - c - k)
    return "CUSUM" if hi > h or lo > h else None


def detect_drift(nights: Sequence[NightOffsets], calibrated_on: dt.date | None = None,
                 covariance15: np.ndarray | None = None, *, shewhart: float = SHEWHART_LIMIT, k: float = CUSUM_K,
                 h: float = CUSUM_H) -> list[Drift]:
    """The joints whose zero drifts tonight (the latest night in alarm; see the module's rule), an
    empty list when none does.  ``calibrated_on``: the date of the calibration the offsets are
    measured against (anchors the rate of a drift that began with the first night);
    ``covariance15`` its covariance (the change between two nights' pose sets carries its error too)."""
    ordered = sorted(nights, key=lambda n: n.night)
    out = []
    for j in range(3):
        s = [n.zero_offset_deg[j] / n.zero_se_deg[j] if n.zero_se_deg[j] > 0 else 0.0 for n in ordered]
        rule = _alarm_tonight(ordered, j, s, shewhart, k, h, covariance15)
        if rule is None:
            continue
        start = len(ordered) - 1  # back over the nights beyond one standard error on tonight's side
        while start > 0 and s[start - 1] * s[-1] > 0 and abs(s[start - 1]) > 1.0:
            start -= 1
        out.append(Drift(j + 1, _rate(ordered, j, start, calibrated_on), ordered[start].night,
                         ordered[-1].zero_offset_deg[j], rule))
    return out
