"""The one format of every time armcal stores or prints.

UTC, ISO 8601 with microseconds and a ``Z``: ``2026-12-15T17:20:01.123456Z``.
It sorts as text in time order and :func:`datetime.fromisoformat` reads it
back (Python 3.11), as it reads the ``+00:00`` form that older rows of
``poses.host_utc`` hold.
"""

from __future__ import annotations

from datetime import UTC, datetime

__all__ = ["utc_now"]


def utc_now() -> str:
    """The current UTC time in the stored format."""
    return datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")
