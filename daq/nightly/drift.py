"""Drift of the arm against the calibration in service, from the store: the I/O around
:mod:`calibrate.drift`.

The nights are the UTC dates on which the calibration poses were captured
(``host_utc``, else when they were stored); those the calibration in service
was fitted to are its own, every later night is measured against it.  The
calibration's date is that of its latest own pose: the data's clock, never
the host's.

A night's poses on a plate setup whose placement the calibration carries
(:mod:`calibrate.setups`) are measured against the holes where that placement
puts them; poses on a setup the calibration neither was fitted on nor carries
are not tracked (a recorded re-clamp's shift across the arm would read as
joint 1's zero drifting): the next calibration, fitted across the setups, tracks them.
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass
from typing import Any

import numpy as np

from calibrate.drift import Drift, MeanDrift, NightOffsets, detect_drift, night_offsets
from calibrate.station import StationConfig
from daq.store.record import PlacementRecord
from daq.store.storage import Store, StoredPose

#: a night with fewer poses says too little of three zeros to be tracked
MIN_POSES_A_NIGHT = 6


@dataclass(frozen=True)
class DriftFinding:
    """The nights tracked against the calibration in service and the drifts named tonight."""

    calibration_id: int | None
    nights: tuple[NightOffsets, ...]
    drifts: tuple[Drift | MeanDrift, ...]  # the zeros' first, then the residual means'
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
    from daq.nightly.verify import arm_of, takes_probe

    active = store.calibrations.active()
    if active is None:
        return DriftFinding(None, (), (), ())
    probes = {s.id: s.probe_id for s in store.sessions.rows()}
    poses = [p for p in store.poses.rows()
             if takes_probe(None if p.session_id is None else probes.get(p.session_id), station)]
    own = set(active.pose_ids)
    plate = _PlateSetups.of(store, active, poses)
    poses = [p for p in poses if p.id in own or plate.tracked(p)]
    own_nights = [night_of(p) for p in poses if p.id in own]
    calibrated_on = max(own_nights) if own_nights else None
    by_night: dict[dt.date, list[StoredPose]] = {}
    for p in poses:
        if p.id not in own and (calibrated_on is None or night_of(p) > calibrated_on):
            by_night.setdefault(night_of(p), []).append(p)
    arm = arm_of(active, station)
    cov = active.record.fit.covariance_matrix
    nights = []
    for night in sorted(by_night):
        group = by_night[night]
        if len(group) < MIN_POSES_A_NIGHT:
            continue
        counts = np.array([p.counts for p in group], float)
        targets = plate.placed_m(group, station)
        nights.append(night_offsets(night, arm, cov, counts, targets))
    drifts = tuple(detect_drift(nights, calibrated_on, None if cov is None else arm.model_covariance(cov)))
    since = min((d.since for d in drifts), default=None)
    return DriftFinding(active.id, tuple(nights), drifts, () if since is None else _latest_since(by_night, since))


@dataclass(frozen=True)
class _PlateSetups:
    """Each session's plate setup, those the calibration in service was fitted on, and the
    placements it carries (by setup)."""

    of_session: dict[int, int | None]
    fitted_on: frozenset[int]
    placed: dict[int, PlacementRecord]

    @classmethod
    def of(cls, store: Store, active: Any, poses: list[StoredPose]) -> _PlateSetups:
        of_session = {s.id: s.plate_setup for s in store.sessions.rows()}
        own = set(active.pose_ids)
        fitted_on = frozenset(s for p in poses if p.id in own
                              if (s := of_session.get(p.session_id or -1)) is not None)
        return cls(of_session, fitted_on, {p.setup: p for p in active.record.fit.plate_setups})

    def setup(self, pose: StoredPose) -> int | None:
        return None if pose.session_id is None else self.of_session.get(pose.session_id)

    def tracked(self, pose: StoredPose) -> bool:
        s = self.setup(pose)
        return s is None or not self.fitted_on or s in self.fitted_on or s in self.placed

    def placed_m(self, group: list[StoredPose], station: StationConfig) -> np.ndarray:
        """(N, 3) m the poses' holes, where the calibration's placement of their setup puts them."""
        from calibrate.setups import placement_columns_mm
        from calibrate.station import plate_centre_xy_m

        targets = np.array([p.position_m for p in group], float)
        cx, cy = plate_centre_xy_m(station.plate)
        columns = placement_columns_mm(targets * 1e3, (cx * 1e3, cy * 1e3))
        for i, pose in enumerate(group):
            placed = self.placed.get(self.setup(pose) or -1)
            if placed is not None:
                terms = np.array([0.0 if v is None else v
                                  for v in (placed.x_mm, placed.y_mm, placed.z_mm, placed.rotation_deg)])
                targets[i] += columns[i] @ terms * 1e-3
        return targets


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
