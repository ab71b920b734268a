"""MicroPython under Node for the firmware's tests: there, or a skip that names why (a failure in CI)."""

from __future__ import annotations

import os

import pytest

from firmware_sim import firmware_core


def require_micropython() -> None:
    """Skip (outside CI) or fail (in CI, where .ci/run installs it) when Node or the package is missing."""
    why = firmware_core.node_ready()
    if why is None:
        return
    if os.environ.get("CI"):
        pytest.fail(f"CI must run the firmware in MicroPython: {why}")
    pytest.skip(why)
