"""The one rule for "enough poses": when the station's poses can give a calibration.

A least-squares fit can be made from :data:`MIN_POSES_TO_FIT` poses, but a
fit is only shown better than the active calibration by its held-out error,
and a held-out error needs :data:`MIN_POSES_TO_CALIBRATE` poses at as many
distinct locations (every training fold keeps enough locations to fit, and
the folds hold whole locations, so copies of one pose count once).  Below that the nightly job stores
the fit but never promotes it.  So "a calibration is possible" means the
nightly job could promote one: capture, status and the nightly job all ask
:func:`calibration_readiness`.
"""

from __future__ import annotations

from dataclasses import dataclass

MIN_POSES_TO_FIT = 4
"""The fewest poses a least-squares fit is made from."""
MIN_POSES_TO_CALIBRATE = 8
"""The fewest distinct locations for a held-out error: every training fold must keep
4 locations more than it needs to fit at all."""


@dataclass(frozen=True)
class Readiness:
    """Whether ``n_poses`` are enough, and why not when they are not."""

    n_poses: int
    ok: bool
    reason: str

    def summary(self) -> str:
        """A few words for a status line."""
        return "a calibration is possible" if self.ok else f"a calibration needs at least {MIN_POSES_TO_CALIBRATE} poses"


def calibration_readiness(n_poses: int, n_locations: int | None = None) -> Readiness:
    """The rule: at least :data:`MIN_POSES_TO_CALIBRATE` non-excluded poses at as many
    distinct locations (hole, height, elbow): copies of a pose at one location count once
    (``n_locations``; None: every pose at its own location)."""
    n = int(n_poses)
    loc = n if n_locations is None else int(n_locations)
    if loc < n and loc < MIN_POSES_TO_CALIBRATE:
        return Readiness(n, False, (
            f"too few distinct locations for a calibration ({n} poses at {loc} locations; copies of a pose "
            f"count once, and at least {MIN_POSES_TO_CALIBRATE} locations are needed, "
            f"{MIN_POSES_TO_CALIBRATE - loc} more: a held-out error needs them)"
        ))
    if n >= MIN_POSES_TO_CALIBRATE:
        where = "" if loc == n else f" at {loc} distinct locations"
        return Readiness(n, True, f"{n} poses{where}: enough for a calibration the nightly job can promote")
    return Readiness(n, False, (
        f"too few poses for a calibration ({n}; at least {MIN_POSES_TO_CALIBRATE} are needed, "
        f"{MIN_POSES_TO_CALIBRATE - n} more: a fit is shown better than the active calibration only by "
        f"its held-out error, which needs {MIN_POSES_TO_CALIBRATE} poses)"
    ))
