"""The capture plan from a station database: its poses and its model in, a Plan out.

``armcal plan`` and the capture session's ``next`` (the daemon's ``next``
request) both plan from every non-excluded tagged calibration pose of the
station (all sessions, imports included) and the active calibration, or the
nominal arm when none is active.  The computation is
:func:`calibrate.plan.plan_from_taken`.

The poses are never read one by one: what a plan needs of them is one
15 x 15 information matrix and the set of slots taken
(:class:`calibrate.plan.TakenPoses`), summed in the database by identical
counts and slot (:meth:`daq.store.tables.poses.PosesTable.planned_readings`).  A
:class:`TakenState` remembers where the store stood (its last pose and last
audit row); the daemon brings it up to date with the poses stored and the
exclusions made since (:func:`taken_state`), so a plan after a capture reads
one pose, not a million.  When the count kept by the store's triggers
disagrees with the state's (a hand edit), or the model changes, it is summed
again from the store's ``reading_counts`` (a row a distinct reading, kept by
triggers).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import TYPE_CHECKING, Any

import numpy as np

from calibrate.params import nominal_vector
from calibrate.plan import EXCHANGE_PASSES, Plan, PlanChoice, TakenPoses, plan_from_taken
from calibrate.station import StationConfig
from daq.store.queries import (
    Marks,
    ReadingGroups,
    marks,
)

if TYPE_CHECKING:
    from daq.store.storage import Store

Tag = tuple[str, float, str]


def model_of(store: Store, station: StationConfig) -> tuple[np.ndarray, str]:
    """The active calibration's parameters and name, or the nominal arm's."""
    cal = store.calibrations.active_head()
    if cal is None:
        return nominal_vector(station), "nominal"
    return np.asarray(cal.values, float), f"calibration {cal.id}"


@dataclass(frozen=True)
class TakenState:
    """What the station's calibration poses give a plan, as of ``marks``, for the arm ``params15``.

    ``slots`` counts the poses at each (hole, height_mm rounded to the µm,
    elbow); ``taken.n`` how many poses it sums (checked against the store's
    own count, :attr:`Marks.planned_poses`).
    """

    params15: tuple[float, ...]
    marks: Marks
    taken: TakenPoses
    slots: Mapping[Tag, int]

    def plus(self, station: StationConfig, groups: ReadingGroups, now: Marks) -> TakenState:
        """This state with ``groups`` added (their ``n`` may be negative: poses taken away)."""
        if not len(groups):
            return TakenState(self.params15, now, self.taken, self.slots)
        add = TakenPoses.of(station, np.asarray(self.params15), groups.counts, groups.tags, groups.n)
        slots = dict(self.slots)
        for t, k in zip(groups.tags, groups.n.tolist()):
            key = (t[0], round(t[1], 6), t[2])
            left = slots.get(key, 0) + int(k)
            if left > 0:
                slots[key] = left
            else:
                slots.pop(key, None)
        taken = TakenPoses(self.taken.information + add.information, self.taken.n + add.n, frozenset(slots))
        return TakenState(self.params15, now, taken, MappingProxyType(slots))


def _empty(params15: np.ndarray) -> TakenState:
    none = TakenPoses(np.zeros((len(params15), len(params15))), 0, frozenset())
    return TakenState(tuple(float(v) for v in params15), Marks(0, 0, 0), none, MappingProxyType({}))


def taken_state(store: Store, station: StationConfig, params15: np.ndarray,
                before: TakenState | None = None) -> TakenState:
    """The plan's :class:`TakenState` now: ``before`` brought up to date, or summed anew.

    One read transaction: the marks and the rows read agree.
    """
    key = tuple(float(v) for v in params15)
    with store.snapshot():
        now = marks(store)
        fresh = _empty(params15)
        usable = (before is not None and before.params15 == key
                  and now.last_pose_id >= before.marks.last_pose_id and now.last_audit_id >= before.marks.last_audit_id)
        if before is not None and usable:
            then = before.marks
            state = before.plus(station, store.poses.readings_added(then.last_pose_id, now.last_pose_id), now)
            state = state.plus(station, store.audit.exclusion_changes(then.last_audit_id, now.last_audit_id,
                                                          then.last_pose_id), now)
            if state.taken.n == now.planned_poses:
                return state
        return fresh.plus(station, store.poses.planned_readings(), now)


def plan_for_store(store: Store | None, station: StationConfig, n: int = 5,
                   exchange_passes: int = EXCHANGE_PASSES) -> tuple[Plan, str]:
    """The next ``n`` poses for this station (None: a database not made yet, no pose and the
    nominal arm), and the name of the model planned with."""
    if store is None:
        params, model = nominal_vector(station), "nominal"
        state = _empty(params)
    else:
        params, model = model_of(store, station)
        state = taken_state(store, station, params)
    return plan_from_taken(station, params, state.taken, PlanChoice(n, exchange_passes=exchange_passes)), model


def plan_dict(plan: Plan, model: str) -> dict[str, Any]:
    """The JSON contract: ``{"plan": [...], "current_max_u_mm": ..., ...}``."""
    return {**plan.to_dict(), "model": model}
