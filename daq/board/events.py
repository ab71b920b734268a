"""What the board's link did: one frozen class per event, as the codec has one per frame.

The session (:mod:`daq.board.session`) and the driver (:mod:`daq.board.driver`)
make them; the daemon counts them, logs them and sends each to the stream's
subscribers as a ``board`` event (:class:`daq.service.replies.BoardEvent`,
whose :meth:`~daq.service.replies.BoardEvent.link_event` gives the record
back); the web console passes them to its page.  A class's ``kind`` is its
name on the wire and in ``status``'s counts; :data:`LINK_EVENTS` is every
kind, the one list the daemon, the CLI and the page are checked against.
Pure: no port, no clock.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

__all__ = ["LINK_BREAKS", "LINK_EVENTS", "BoardBooted", "Disconnected", "LinkEvent", "PortRefused",
           "Reconnected", "Stalled", "WrongBoard", "link_event"]


@dataclass(frozen=True)
class LinkEvent:
    """Something the board's link did, at ``port``."""

    kind: ClassVar[str] = ""
    """The event's name on the wire (a ``board`` event's ``kind``) and in ``status``'s counts."""

    port: str

    def detail(self) -> dict[str, Any]:
        """The event's fields, JSON-ready (a ``board`` event's ``detail``)."""
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class BoardBooted(LinkEvent):
    """The board sent BOOT: it was reset (``reason``: power-on, watchdog, brown-out); the stream restarts."""

    kind: ClassVar[str] = "boot"
    reason: str


@dataclass(frozen=True)
class Stalled(LinkEvent):
    """No frame for ``seconds`` while streaming: the port is closed and reopened."""

    kind: ClassVar[str] = "stall"
    seconds: float


@dataclass(frozen=True)
class Disconnected(LinkEvent):
    """The link to the board was lost (``reason``: an unplug, a read error, a failed restart, ...)."""

    kind: ClassVar[str] = "disconnected"
    reason: str


@dataclass(frozen=True)
class Reconnected(LinkEvent):
    """The board answers again at the port (its ``serial``) and streams."""

    kind: ClassVar[str] = "reconnected"
    serial: str | None


@dataclass(frozen=True)
class WrongBoard(LinkEvent):
    """Another board (``serial``) answered at the port than the one read before (``expected``): not read."""

    kind: ClassVar[str] = "wrong_board"
    serial: str
    expected: str | None


@dataclass(frozen=True)
class PortRefused(LinkEvent):
    """The port could not be reopened (``reason``); the driver keeps trying."""

    kind: ClassVar[str] = "port_refused"
    reason: str


LINK_EVENTS: dict[str, type[LinkEvent]] = {
    cls.kind: cls for cls in (BoardBooted, Stalled, Disconnected, Reconnected, WrongBoard, PortRefused)}
"""Every board event's class by its kind."""

LINK_BREAKS: frozenset[type[LinkEvent]] = frozenset({Disconnected, Stalled, Reconnected, BoardBooted})
"""The events after which the readings before them and after them are not one still window."""


def link_event(kind: str, detail: Mapping[str, Any]) -> LinkEvent | None:
    """The record a ``board`` event's ``kind`` and ``detail`` stand for; None for a kind this
    version does not know, or a detail that lacks what its class needs (a newer peer's)."""
    cls = LINK_EVENTS.get(kind)
    if cls is None:
        return None
    names = {f.name for f in dataclasses.fields(cls)}
    if not names <= set(detail):
        return None
    return cls(**{name: detail[name] for name in names})
