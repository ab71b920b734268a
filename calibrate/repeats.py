"""Repeated identical readings: the same encoder counts at the same target, more than once.

A pose stored twice (a file imported again, a capture repeated without
moving the arm) adds no information: the fit's figures and its uncertainty
rest on the readings that differ.  :func:`distinct_readings` counts them.
"""

from __future__ import annotations

import numpy as np


def distinct_readings(counts: np.ndarray, targets_m: np.ndarray) -> tuple[int, int]:
    """(distinct readings, poses that repeat one read before) of N poses.

    Two poses are the same reading when their three encoder counts and their
    target (to the nanometre) are equal.

    Parameters
    ----------
    counts : array_like, shape (N, 3)
        Encoder counts.
    targets_m : array_like, shape (N, 3)
        Known tip positions, metres.

    Returns
    -------
    (int, int)
        The number of distinct readings and ``N`` minus it.
    """
    c = np.asarray(counts, dtype=np.int64).reshape(-1, 3)
    t = np.round(np.asarray(targets_m, dtype=float).reshape(-1, 3) * 1e9).astype(np.int64)
    if len(c) == 0:
        return 0, 0
    n = len(np.unique(np.hstack([c, t]), axis=0))
    return n, len(c) - n
