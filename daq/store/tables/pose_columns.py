"""Stored poses as columns (:class:`PoseColumns`), read a chunk at a time from a cursor: what a fit,
a report and a certificate read of a very large station, in bounded memory."""

from __future__ import annotations

import gc
import sqlite3
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from itertools import chain
from operator import itemgetter
from typing import Any


@contextmanager
def collector_paused() -> Iterator[None]:
    """Python's cyclic garbage collector off for a bulk read (on again after, as it was)."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


_COLUMN_CHUNK = 50_000  # rows fetched at a time into the columns


def read_columns(cursor: sqlite3.Cursor, n_numbers: int, n_tags: int) -> PoseColumns:
    """The rows of :meth:`daq.store.tables.poses.PosesTable.columns`'s query (its numbers first, then its tags) as
    columns, ``_COLUMN_CHUNK`` rows at a time: the numbers straight into one float array, the
    tags as shared objects (a million poses hold a few hundred distinct holes, heights,
    elbows, sessions and probes), so that no row outlives its chunk."""
    import numpy as np

    numbers = itemgetter(slice(0, n_numbers))
    blocks: list[np.ndarray] = []
    tags: list[list] = [[] for _ in range(n_tags)]
    shared: dict[object, object] = {}
    while rows := cursor.fetchmany(_COLUMN_CHUNK):
        flat = np.fromiter(chain.from_iterable(map(numbers, rows)), dtype=np.float64, count=len(rows) * n_numbers)
        blocks.append(flat.reshape(len(rows), n_numbers))
        for j, column in enumerate(tags):
            values = list(map(itemgetter(n_numbers + j), rows))
            column.extend(map(shared.setdefault, values, values))
        del rows
    if not blocks:
        return PoseColumns(np.zeros(0, dtype=np.int64), np.zeros((0, 3), dtype=int), np.zeros((0, 3)), (), (), ())
    data = np.concatenate(blocks) if len(blocks) > 1 else blocks[0]
    del blocks
    base = (data[:, 0].astype(np.int64), data[:, 1:4].astype(np.int64), np.ascontiguousarray(data[:, 4:7]),
            tuple(tags[0]), tuple(tags[1]), tuple(tags[2]))
    if n_tags == 3:
        return PoseColumns(*base)
    spreads = np.ascontiguousarray(data[:, 7:10])
    spreads[spreads < 0] = np.nan
    return PoseColumns(*base, tuple(tags[3]), spreads, tuple(tags[4]))


@dataclass(frozen=True)
class PoseColumns:
    """Stored poses as columns, for fitting (:meth:`daq.store.tables.poses.PosesTable.columns`).

    ``ids`` (N,), ``counts`` (N, 3) raw encoder counts, ``targets_m`` (N, 3)
    known tip positions (m), and per pose ``holes``, ``heights_mm`` and
    ``elbows`` (None where not tagged), ``sessions`` (session ids),
    ``sd_counts`` (N, 3) the joints' count standard deviations while the arm
    settled (NaN where not stored) and ``probes`` (the session's probe id).
    """

    ids: Any
    counts: Any
    targets_m: Any
    holes: tuple
    heights_mm: tuple
    elbows: tuple
    sessions: tuple = ()
    sd_counts: Any = None
    probes: tuple = ()

    def __len__(self) -> int:
        return len(self.ids)

    @classmethod
    def of(cls, poses: Sequence[Any]) -> PoseColumns:
        """The columns of a list of :class:`StoredPose` (or records; a missing id is -1)."""
        import numpy as np

        return cls(
            np.array([getattr(p, "id", -1) for p in poses], dtype=np.int64),
            np.array([p.counts for p in poses], dtype=int).reshape(-1, 3),
            np.array([p.position_m for p in poses], dtype=float).reshape(-1, 3),
            tuple(p.hole for p in poses), tuple(p.height_mm for p in poses), tuple(p.elbow for p in poses),
            tuple(getattr(p, "session_id", None) for p in poses),
            np.array([[np.nan if v is None else v for v in (getattr(p, f"sd{j}_counts", None) for j in (1, 2, 3))]
                      for p in poses], dtype=float).reshape(-1, 3),
        )

    def without(self, pose_ids) -> PoseColumns:
        """The same columns less the poses ``pose_ids``."""
        import numpy as np

        keep = ~np.isin(self.ids, np.asarray(list(pose_ids), dtype=np.int64))
        return self.subset(keep)

    def rows(self, index) -> PoseColumns:
        """The same columns for the poses at the increasing row indices ``index``."""
        import numpy as np

        keep = np.zeros(len(self), dtype=bool)
        keep[np.asarray(index, dtype=np.int64)] = True
        return self.subset(keep)

    def subset(self, keep) -> PoseColumns:
        """The same columns for the poses where the boolean mask ``keep`` (N,) is true."""
        import numpy as np

        keep = np.asarray(keep, dtype=bool)
        idx = np.flatnonzero(keep)

        def pick(col: tuple) -> tuple:
            return tuple(col[i] for i in idx) if col else ()

        return PoseColumns(self.ids[keep], self.counts[keep], self.targets_m[keep], pick(self.holes),
                           pick(self.heights_mm), pick(self.elbows), pick(self.sessions),
                           None if self.sd_counts is None else self.sd_counts[keep], pick(self.probes))
