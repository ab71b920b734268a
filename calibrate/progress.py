"""Progress of a long step, reported by the library and drawn (or not) by its caller.

The library never draws anything: a long step (an import, a fit and its
cross-validation, a report) calls the ``progress`` callable it was given
with a :class:`Step` now and then; the command line draws it as a bar on a
terminal (:mod:`daq.cli.progress`) and a scheduler passes nothing.  A step
with ``total`` None is counted without an end (rows of a stream).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class Step:
    """``done`` of ``total`` ``unit`` of the stage ``stage`` (``total`` None: not known).

    ``detail`` is a short figure to show beside it (``best cost 12.3 χ²``).
    """

    stage: str
    done: int
    total: int | None = None
    unit: str = ""
    detail: str = ""


ProgressCallback = Callable[[Step], object]
"""What a long step calls with each :class:`Step`."""


def report_step(progress: ProgressCallback | None, stage: str, done: int, total: int | None = None,
                unit: str = "", detail: str = "") -> None:
    """Call ``progress`` with one :class:`Step`, when there is a ``progress`` to call."""
    if progress is not None:
        progress(Step(stage, done, total, unit, detail))
