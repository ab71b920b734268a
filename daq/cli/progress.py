"""The bar a long command draws on a terminal, from the library's progress steps.

:class:`TerminalProgress` is the ``progress`` callable the CLI hands to the
library (:class:`calibrate.progress.Step` in, a tqdm bar on stderr out): one
bar a stage, replaced when the next stage begins and cleared at the end.  It
draws only when stderr is a terminal and the command prints no JSON
(``--json``), so the journal of a systemd unit, a cron mail or a pipe never
sees a bar.
"""

from __future__ import annotations

import sys
from typing import Any, TextIO

from tqdm import tqdm

from calibrate.progress import Step


class TerminalProgress:
    """Draw :class:`~calibrate.progress.Step` s as tqdm bars on ``stream`` (default stderr).

    Parameters
    ----------
    stream : text stream, optional
        Where to draw (default ``sys.stderr``).
    enabled : bool, optional
        Draw or not; by default only when ``stream`` is a terminal.
    interval_s : float
        Least time between two redraws of a bar (the end of a stage is
        always drawn).

    Use it as a context manager (the last bar is cleared on exit) or call
    :meth:`close`.
    """

    def __init__(self, stream: TextIO | None = None, enabled: bool | None = None, interval_s: float = 0.1):
        self.stream = stream if stream is not None else sys.stderr
        self.interval_s = interval_s
        self.enabled = bool(self.stream.isatty()) if enabled is None else enabled
        self._bar: Any = None
        self._stage: str | None = None

    def __call__(self, step: Step) -> None:
        if not self.enabled:
            return
        if step.stage != self._stage or self._bar is None or self._bar.total != step.total:
            self.close()
            self._stage = step.stage
            self._bar = tqdm(total=step.total, desc=step.stage, unit=f" {step.unit}" if step.unit else "it",
                             file=self.stream, leave=False, dynamic_ncols=True,
                             mininterval=self.interval_s, miniters=1)
        bar = self._bar
        if step.detail:
            bar.set_postfix_str(step.detail, refresh=False)
        bar.update(step.done - bar.n)
        if step.total is not None and step.done >= step.total:
            bar.refresh()  # a stage's end is always shown, however fast it went

    def close(self) -> None:
        """Clear the bar being drawn, if any."""
        if self._bar is not None:
            self._bar.refresh()  # where the stage got to, then cleared
            self._bar.close()
            self._bar = None
            self._stage = None

    def __enter__(self) -> TerminalProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def terminal_progress(json_output: bool = False, stream: TextIO | None = None) -> TerminalProgress:
    """The bar of a command: quiet when it prints JSON, else drawn only on a terminal."""
    return TerminalProgress(stream, enabled=False if json_output else None)
