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
  standard errors, and the residual means tonight's zero offsets leave
  (``(I − J_z J_z⁺) r``: what moving zeros cannot explain, a moved plate or
  probe, a link that grows), with theirs (the night's scatter, and the
  calibration's error as tonight's poses see it in them).

The detector (:func:`detect_drift`), per joint and per axis of the residual
means the zeros leave, tonight: **Shewhart** on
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
    # the residual means tonight's zero offsets leave (x, y, z, mm): what moving zeros cannot explain
    left_mean_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    left_se_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)  # with the calibration's share
    left_night_se_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)  # the night's own share
    # mean over the poses of (I - J_z J_z⁺) J (3 x 15, mm per unit): the calibration's error in left_mean_mm
    left_gain: tuple[tuple[float, ...], ...] = ()

    def to_dict(self) -> dict[str, object]:
        return {"night": self.night.isoformat(), "n_poses": self.n_poses,
                "zero_offset_deg": list(self.zero_offset_deg), "zero_se_deg": list(self.zero_se_deg),
                "zero_night_se_deg": list(self.zero_night_se_deg),
                "residual_mean_mm": list(self.residual_mean_mm), "residual_se_mm": list(self.residual_se_mm),
                "left_mean_mm": list(self.left_mean_mm), "left_se_mm": list(self.left_se_mm),
                "left_night_se_mm": list(self.left_night_se_mm)}


def night_offsets(night: dt.date, arm: ArmModel, covariance15: np.ndarray | None, counts: np.ndarray,
                  targets_m: np.ndarray) -> NightOffsets:
    """The zero offsets and residual means of one night's poses against the calibration ``arm`` (its
    15 parameters and its encoder terms; ``covariance15`` the 15 parameters', the gains then carry
    the terms' columns too, in :meth:`calibrate.arm.ArmModel.model_covariance`'s order)."""
    c = np.asarray(counts, float).reshape(-1, 3)
    r = (np.asarray(targets_m, float).reshape(-1, 3) - arm.tip_m(c)).reshape(-1)  # (3N,) m
    jac = arm.model_jacobian(c)
    jac = jac.reshape(-1, jac.shape[2])  # (3N, 15 + 2m) m per deg or m
    jz = jac[:, ZERO]  # (3N, 3) m per deg
    pz = np.linalg.pinv(jz)
    dz = pz @ r
    dof = max(len(r) - 3, 1)
    s2 = float(np.sum((r - jz @ dz) ** 2)) / dof
    cov = s2 * np.linalg.pinv(jz.T @ jz)
    night_se = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    g = pz @ jac
    cal = None if covariance15 is None else arm.model_covariance(covariance15)
    if cal is not None:  # the calibration's own error, as tonight's poses see it in the zeros
        cov = cov + g @ cal @ g.T
    se = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    res = r.reshape(-1, 3) * 1e3
    n = len(res)
    rse = res.std(axis=0, ddof=1) / math.sqrt(n) if n > 1 else np.full(3, np.inf)
    left = _left_means(r, jac, jz, pz, cal)
    return NightOffsets(night, n, float3(dz), float3(se), float3(res.mean(axis=0)), float3(rse), float3(night_se),
                        _rows(g), *left)


def _rows(m: np.ndarray) -> tuple[tuple[float, ...], ...]:
    return tuple(tuple(float(v) for v in row) for row in m)


def _left_means(r: np.ndarray, jac: np.ndarray, jz: np.ndarray, pz: np.ndarray, cal: np.ndarray | None
                ) -> tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float],
                           tuple[tuple[float, ...], ...]]:
    """(mean, se, the night's se, gain) of the residuals (mm) tonight's zero offsets leave, per axis.

    ``left = (I − J_z J_z⁺) r``; the night's own standard error of its mean is the scatter of the
    left residuals about it over √n; the calibration's error ``dp`` shows in the mean as
    ``mean_poses((I − J_z J_z⁺) J) dp`` (the gain), its share ``gain C gainᵀ``."""
    proj = np.eye(len(r)) - jz @ pz
    left = (proj @ r).reshape(-1, 3) * 1e3
    n = len(left)
    night_se = left.std(axis=0, ddof=1) / math.sqrt(n) if n > 1 else np.full(3, np.inf)
    gain = (proj @ jac).reshape(n, 3, -1).mean(axis=0) * 1e3  # (3, 15 + 2m) mm per unit
    var = night_se**2
    if cal is not None:
        var = var + np.diag(gain @ cal @ gain.T)
    return float3(left.mean(axis=0)), float3(np.sqrt(var)), float3(night_se), _rows(gain)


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


AXES = ("x", "y", "z")


@dataclass(frozen=True)
class MeanDrift:
    """A named drift of the residual mean along one axis that moving zeros do not explain (a moved
    plate or probe, a link that grows)."""

    axis: str  # "x", "y" or "z"
    rate_mm_per_day: float
    since: dt.date
    mean_mm: float  # the latest night's residual mean the zero offsets leave
    rule: str  # "Shewhart" or "CUSUM"

    def words(self) -> str:
        return (f"residual mean {self.axis} moving about {self.rate_mm_per_day:+.3f} mm/day since "
                f"{self.since.isoformat()} ({self.mean_mm:+.3f} mm on the latest night, beyond what the zeros "
                f"explain: the plate, the probe or a link; {self.rule})")

    def to_dict(self) -> dict[str, object]:
        return {"axis": self.axis, "rate_mm_per_day": self.rate_mm_per_day, "since": self.since.isoformat(),
                "mean_mm": self.mean_mm, "rule": self.rule, "words": self.words()}


@dataclass(frozen=True)
class _Tracked:
    """One night's value of one tracked figure (a joint's zero offset, or an axis's residual mean)."""

    night: dt.date
    value: float
    se: float  # with the calibration's share
    night_se: float  # the night's own
    gain: tuple[float, ...]  # how the calibration's error shows in it (empty: not known)


def _zeros(nights: Sequence[NightOffsets], j: int) -> list[_Tracked]:
    return [_Tracked(n.night, n.zero_offset_deg[j], n.zero_se_deg[j], n.zero_night_se_deg[j],
                     n.gain[j] if n.gain else ()) for n in nights]


def _means(nights: Sequence[NightOffsets], a: int) -> list[_Tracked]:
    return [_Tracked(n.night, n.left_mean_mm[a], n.left_se_mm[a], n.left_night_se_mm[a],
                     n.left_gain[a] if n.left_gain else ()) for n in nights]


def _rate(series: Sequence[_Tracked], start: int, calibrated_on: dt.date | None) -> float:
    """Least-squares slope (a day) of the values of the nights from ``start`` on, with the night
    before them; from the first night on, the calibration's own date (value 0 by definition)
    stands in for that night when given."""
    first = max(start - 1, 0)
    days = [float((n.night - series[0].night).days) for n in series[first:]]
    z = [n.value for n in series[first:]]
    if start == 0 and calibrated_on is not None:
        days.insert(0, float((calibrated_on - series[0].night).days))
        z.insert(0, 0.0)
    if len(days) < 2 or max(days) == min(days):
        return float("nan")
    return float(np.polyfit(np.array(days), np.array(z), 1)[0])


def _change_sd(n: _Tracked, first: _Tracked, covariance15: np.ndarray | None) -> float:
    """Standard error of the change of a figure from ``first`` to ``n``: the two nights' own, and
    the calibration's error as the two pose sets see it differently (``(G_n − G_1) C (G_n − G_1)ᵀ``)."""
    var = n.night_se**2 + first.night_se**2
    if covariance15 is not None and n.gain and first.gain:
        dg = np.asarray(n.gain) - np.asarray(first.gain)
        var += float(dg @ np.asarray(covariance15, float) @ dg)
    return math.sqrt(max(var, 0.0))


@dataclass(frozen=True)
class DetectorLimits:
    """The change detector's limits: Shewhart's (standard errors) and the CUSUM's ``k`` and ``h``."""

    shewhart: float = SHEWHART_LIMIT
    k: float = CUSUM_K
    h: float = CUSUM_H


def _alarm_tonight(series: Sequence[_Tracked], s: Sequence[float], limits: DetectorLimits,
                   covariance15: np.ndarray | None) -> str | None:
    """Which rule has the figure in alarm on the latest night (None: neither)."""
    if not series:
        return None
    if abs(s[-1]) > limits.shewhart:
        return "Shewhart"
    calm = [i for i, v in enumerate(s) if abs(v) <= limits.shewhart]  # a wild night is no reference
    if not calm:
        return None
    first = series[calm[0]]
    hi = lo = 0.0
    for n in series[calm[0] + 1:]:
        # the CUSUM sums the change since the first night: the calibration's own error, the same
        # every night, cancels, so that it sums independent nights
        sd = _change_sd(n, first, covariance15)
        c = (n.value - first.value) / sd if sd > 0 else 0.0
        c = min(max(c, -limits.shewhart), limits.shewhart)  # one wild night is Shewhart's, not a lasting alarm
        hi, lo = max(0.0, hi + c - limits.k), max(0.0, lo - c - limits.k)
    return "CUSUM" if hi > limits.h or lo > limits.h else None


def _detect(series: Sequence[_Tracked], calibrated_on: dt.date | None, covariance15: np.ndarray | None,
            limits: DetectorLimits) -> tuple[str, int, float] | None:
    """(rule, the start's index, the rate a day) of a figure in alarm tonight, None when it is not."""
    s = [n.value / n.se if n.se > 0 else 0.0 for n in series]
    rule = _alarm_tonight(series, s, limits, covariance15)
    if rule is None:
        return None
    start = len(series) - 1  # back over the nights beyond one standard error on tonight's side
    while start > 0 and s[start - 1] * s[-1] > 0 and abs(s[start - 1]) > 1.0:
        start -= 1
    return rule, start, _rate(series, start, calibrated_on)


def detect_drift(nights: Sequence[NightOffsets], calibrated_on: dt.date | None = None,
                 covariance15: np.ndarray | None = None, *, limits: DetectorLimits = DetectorLimits(),
                 means: bool = True) -> list[Drift | MeanDrift]:
    """The joints whose zero drifts tonight, then (with ``means``) the axes whose residual mean the
    zeros leave drifts tonight (the latest night in alarm; see the module's rule), an empty list when
    none does.  ``calibrated_on``: the date of the calibration the figures are measured against
    (anchors the rate of a drift that began with the first night); ``covariance15`` its covariance
    (the change between two nights' pose sets carries its error too), of every fitted value the
    nights' gains have columns for (:meth:`calibrate.arm.ArmModel.model_covariance`)."""
    ordered = sorted(nights, key=lambda n: n.night)
    out: list[Drift | MeanDrift] = []
    for j in range(3):
        series = _zeros(ordered, j)
        found = _detect(series, calibrated_on, covariance15, limits)
        if found is not None:
            rule, start, rate = found
            out.append(Drift(j + 1, rate, series[start].night, series[-1].value, rule))
    for a in range(3 if means else 0):
        series = _means(ordered, a)
        if not any(n.se > 0 for n in series):
            continue  # nights recorded before the residual means were tracked
        found = _detect(series, calibrated_on, covariance15, limits)
        if found is not None:
            rule, start, rate = found
            out.append(MeanDrift(AXES[a], rate, series[start].night, series[-1].value, rule))
    return out
