"""Fixtures shared by every test directory (helpers are in support.py)."""

from __future__ import annotations

import os

# one BLAS thread a process: the suite runs five workers (and their daemons) on a
# small machine, where BLAS's own threads only contend with them; set before numpy loads
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np
import pytest
from support import pose_db

from calibrate.simulate import perturbed_arm
from calibrate.station import StationConfig


@pytest.fixture(scope="session")
def true_arm() -> np.ndarray:
    """The 15 parameters of one perturbed arm, the "real" arm of the simulations (read-only)."""
    arm = perturbed_arm(StationConfig(), np.random.default_rng(3))
    arm.flags.writeable = False
    return arm


@pytest.fixture
def db(tmp_path, true_arm):
    """A station database of 24 simulated poses of ``true_arm``."""
    return pose_db(tmp_path / "armcal.sqlite", true_arm)


#: a path no user can have a file at (and every user may look for)
NO_SYSTEM_CONFIG = "/nonexistent-armcal-test/armcal.toml"


@pytest.fixture(autouse=True)
def _no_system_config(monkeypatch):
    """Every test runs as on a machine without a station install: no /etc/armcal/armcal.toml is read."""
    monkeypatch.setenv("ARMCAL_SYSTEM_CONFIG", NO_SYSTEM_CONFIG)


def pytest_collection_modifyitems(config, items):
    """The files with a ``slow`` test first: the suite's workers take whole files in this order,
    and a long file begun last would keep one worker busy after the others are done."""
    slow_files = {item.path for item in items if item.get_closest_marker("slow")}
    items.sort(key=lambda item: item.path not in slow_files)  # stable: each file keeps its order
