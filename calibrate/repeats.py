"""Repeated identical readings: the same encoder counts at the same target, more than once.

A pose stored twice (a file imported again, a capture repeated without
moving the arm) adds no information: the fit's figures and its uncertainty
rest on the readings that differ.  :func:`distinct_readings` counts them;
:func:`row_groups` numbers equal rows of integer keys (one sort, no Python
loop over the rows), for this and for grouping poses by location.
"""

from __future__ import annotations

import numpy as np


def _row_hash(k: np.ndarray) -> np.ndarray:
    """A 64-bit hash of each row of ``k`` (N, K) int64 (FNV-style mixing, wrapping)."""
    h = np.zeros(len(k), dtype=np.uint64)
    with np.errstate(over="ignore"):
        for j in range(k.shape[1]):
            h = (h ^ k[:, j].view(np.uint64)) * np.uint64(0x100000001B3) + np.uint64(j + 1)
    return h


def row_groups(keys: np.ndarray) -> tuple[np.ndarray, int]:
    """Equal rows of an integer key array share a group, numbered in order of first appearance.

    One sort of a 64-bit hash of each row, checked: when two different rows
    share a hash the rows themselves are sorted instead, so the groups are
    exact either way.

    Parameters
    ----------
    keys : array_like of int, shape (N, K)

    Returns
    -------
    (groups (N,) int, number of groups)
    """
    k = np.asarray(keys, dtype=np.int64)
    n = len(k)
    if n == 0:
        return np.zeros(0, dtype=np.int64), 0
    k = k.reshape(n, -1)
    h = _row_hash(k)
    order = np.argsort(h, kind="stable")  # stable: within a group, the original order
    s, sh = k[order], h[order]
    same_hash = sh[1:] == sh[:-1]
    differ = np.any(s[1:] != s[:-1], axis=1)
    if np.any(same_hash & differ):  # a collision: sort the rows themselves
        order = np.lexsort(k.T[::-1])
        s = k[order]
        differ = np.any(s[1:] != s[:-1], axis=1)
    new = np.ones(n, dtype=bool)
    new[1:] = differ  # equal rows hash alike, so after either sort a group is a run of equal rows
    groups = np.empty(n, dtype=np.int64)
    groups[order] = np.cumsum(new) - 1
    first = order[new]  # each group's first pose (the stable sort keeps it first)
    renumber = np.empty(len(first), dtype=np.int64)
    renumber[np.argsort(first, kind="stable")] = np.arange(len(first))
    return renumber[groups], len(first)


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
    n = row_groups(np.hstack([c, t]))[1]
    return n, len(c) - n
