"""Drift of the arm against the calibration in service, from the store: the I/O around
:mod:`calibrate.drift`.

The nights are the UTC dates on which the calibration poses were captured
(``host_utc``, else when they were stored); those the calibration in service
was fitted to are its own, every later night is measured against it.  The
calibration's date is that of its latest own pose: the data's clock, never
the host's.
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass

import numpy as np

from calibrate.drift import Drift, NightOffsets, detect_drift, night_offsets
from calibrate.station import StationConfig
from daq.store.storage import Store, StoredPose

#: a night with fewer poses says too little of three zeros to be tracked
MIN_POSES_A_NIGHT = 6


@dataclass(frozen=True)
class DriftFinding:
    """The nights tracked against the calibration in service and the drifts named tonight."""

    calibration_id: int | None
    nights: tuple[NightOffsets, ...]
    drifts: tuple[Drift, ...]
    poses_since: tuple[int, ...]  # the latest nights' poses since the drift began (what a refit should use)

    @property
    def named(self) -> bool:
        return bool(self.drifts)

    def words(self) -> str:
        return "drift: " + "; ".join(d.words() for d in self.drifts)

    def to_dict(self) -> dict[str, object]:
        return {"calibration_id": self.calibration_id, "nights": [n.to_dict() for n in self.nights],
                "drifts": [d.to_dict() for d in self.drifts]}


def night_of(pose: StoredPose) -> dt.date:
    """The UTC date a pose was captured (``host_utc``, else ``created_utc``)."""
    return dt.date.fromisoformat((pose.host_utc or pose.created_utc)[:10])


def track_drift(store: Store, station: StationConfig) -> DriftFinding:
    """Each night since the calibration in service against it, and the drifts the detector names."""
    from daq.nightly.verify import calibration_values, takes_probe

    active = store.calibrations.active()
    if active is None:
        return DriftFinding(None, (), (), ())
    probes = {s.id: s.probe_id for s in store.sessions.rows()}
    poses = [p for p in store.poses.rows()
             if takes_probe(None if p.session_id is None else probes.get(p.session_id), station)]
    own = set(active.pose_ids)
    own_nights = [night_of(p) for p in poses if p.id in own]
    calibrated_on = max(own_nights) if own_nights else None
    by_night: dict[dt.date, list[StoredPose]] = {}
    for p in poses:
        if p.id not in own and (calibrated_on is None or night_of(p) > calibrated_on):
            by_night.setdefault(night_of(p), []).append(p)
    params = calibration_values(active, station)
    cov = active.record.fit.covariance_matrix
    nights = []
    for night in sorted(by_night):
        group = by_night[night]
        if len(group) < MIN_POSES_A_NIGHT:
            continue
        counts = np.array([p.counts for p in group], float)
        targets = np.array([p.position_m for p in group], float)
        nights.append(night_offsets(night, params, cov, counts, targets, station))
    drifts = tuple(detect_drift(nights, calibrated_on, cov))
    since = min((d.since for d in drifts), default=None)
    return DriftFinding(active.id, tuple(nights), drifts, () if since is None else _latest_since(by_night, since))


def _latest_since(by_night: dict[dt.date, list[StoredPose]], since: dt.date) -> tuple[int, ...]:
    """The poses of the latest nights since ``since``: tonight's, or as many nights back as give a
    well-spread calibration's poses (a zero still moving makes older nights the arm as it was)."""
    from calibrate.volume import WELL_SPREAD_POSES

    ids: list[int] = []
    for night in sorted((n for n in by_night if n >= since), reverse=True):
        ids += [p.id for p in by_night[night]]
        if len(ids) >= WELL_SPREAD_POSES:
            break
    return tuple(sorted(ids))
