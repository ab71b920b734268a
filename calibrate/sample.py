"""Which poses the fit of a very large station reads: every location, a few copies of each.

A station that has taken a million poses has taken them at a few hundred
locations (150 holes x 3 heights x 2 elbows = 900 on the default plate), and
the fit counts the copies of one location once (:func:`calibrate.fit.pose_weights`:
each copy weighs ``1/sqrt(m)``), so its information is bounded by the
locations, not the poses.  Above :data:`FIT_MAX_POSES` poses the nightly job
therefore fits a stratified sample: every location, and of each at most
``FIT_MAX_POSES // locations`` copies drawn at random (seeded, so a rerun
fits the same poses); when there are more locations than that (untagged
poses, each its own location), a random :data:`FIT_MAX_POSES` of the
locations, one copy each.  At or below :data:`FIT_MAX_POSES` every pose is
fitted, as always.  Every pose, fitted or not, is still judged by the
outlier guard on the fitted parameters.  The figures that justify the
limit are in ``benchmarks/README.md`` (``bench_nightly.py``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from calibrate.gof import location_groups

#: above this many poses the fit reads a stratified sample of them (see the module docstring)
FIT_MAX_POSES = 20_000


@dataclass(frozen=True)
class FitSample:
    """The rows of the poses a fit reads, and the rule that chose them.

    ``rows`` (n,) increasing indices into the poses; ``n_poses`` how many
    there were; ``n_locations`` their distinct locations; ``per_location``
    the most copies of a location kept (0 when every pose is kept).
    """

    rows: np.ndarray
    n_poses: int
    n_locations: int
    per_location: int = 0

    @property
    def everything(self) -> bool:
        """Every pose is fitted."""
        return len(self.rows) == self.n_poses

    def describe(self) -> str:
        """The rule in words, for the report's notes."""
        if self.everything:
            return f"all {self.n_poses} poses fitted"
        kept = min(self.n_locations, len(self.rows))
        return (f"fitted on a stratified sample of {len(self.rows)} of the {self.n_poses} poses "
                f"({kept} of {self.n_locations} locations, at most {self.per_location} "
                f"cop{'y' if self.per_location == 1 else 'ies'} of each, drawn at random; copies of a "
                "location count once in the fit); the outlier guard judged every pose")


def fit_sample(targets_m: np.ndarray, elbows: Sequence[str | None], seed: int,
               max_poses: int | None = None) -> FitSample:
    """The poses a fit reads: all of them up to ``max_poses``, else a sample stratified by location.

    Parameters
    ----------
    targets_m : ndarray, shape (N, 3)
        Known tip positions (m); with ``elbows``, a pose's location.
    elbows : sequence of str or None, length N
        Each pose's elbow tag.
    seed : int
        The fit's seed: the same poses and seed give the same sample.
    max_poses : int, optional
        The most poses fitted (default :data:`FIT_MAX_POSES`, read when called).

    Returns
    -------
    FitSample
    """
    max_poses = FIT_MAX_POSES if max_poses is None else max_poses
    t = np.asarray(targets_m, float).reshape(-1, 3)
    n = len(t)
    if n <= max_poses:
        return FitSample(np.arange(n), n, -1)
    groups, n_loc = location_groups(t, elbows)
    rows = stratified_rows(groups, n_loc, max_poses, np.random.default_rng([seed, 7]))
    return FitSample(rows, n, n_loc, 1 if n_loc > max_poses else max(1, max_poses // n_loc))


def stratified_rows(groups: np.ndarray, n_locations: int, max_poses: int,
                    rng: np.random.Generator | None = None) -> np.ndarray:
    """Indices (increasing) of at most ``max_poses`` poses that keep every location.

    Each location keeps ``max_poses // n_locations`` of its poses (at least
    one): its first ones in pose order, or with ``rng`` a random choice.  With
    more locations than ``max_poses``, one pose of each of ``max_poses``
    locations, evenly spaced through them (with ``rng``, chosen at random).

    Parameters
    ----------
    groups : ndarray of int, shape (N,)
        Each pose's location (:func:`calibrate.gof.location_groups`).
    n_locations : int
    max_poses : int
    rng : numpy.random.Generator, optional
    """
    n = len(groups)
    if n <= max_poses:
        return np.arange(n)
    within = np.arange(n) if rng is None else rng.random(n)  # the order within a location
    order = np.lexsort((within, groups))  # by location
    sorted_groups = groups[order]
    starts = np.flatnonzero(np.r_[True, sorted_groups[1:] != sorted_groups[:-1]])
    rank = np.arange(n) - np.repeat(starts, np.diff(np.r_[starts, n]))  # k-th pose of its location
    if n_locations > max_poses:
        keep = np.zeros(n_locations, dtype=bool)
        chosen = (np.linspace(0, n_locations - 1, max_poses).round().astype(int) if rng is None
                  else rng.choice(n_locations, size=max_poses, replace=False))
        keep[chosen] = True
        return np.sort(order[(rank == 0) & keep[sorted_groups]])
    return np.sort(order[rank < max(1, max_poses // n_locations)])
