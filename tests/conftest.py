"""Fixtures shared by every test directory (helpers are in support.py)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

# one BLAS thread a process: the suite runs five workers (and their daemons) on a
# small machine, where BLAS's own threads only contend with them; set before numpy loads
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np
import pytest
from support import pose_db

from calibrate.simulate import perturbed_arm
from calibrate.station import StationConfig

# Byte-code is written, whatever PYTHONDONTWRITEBYTECODE says: without it each of the five
# workers rewrites the asserts of every test module as it collects, and every armcal process
# a test starts compiles the packages again, on every run (__pycache__ is ignored by git)
sys.dont_write_bytecode = False
os.environ.pop("PYTHONDONTWRITEBYTECODE", None)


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


def pytest_configure(config):
    """Before the workers start, the controller rewrites the asserts of the test modules once
    (into __pycache__), so that the workers, which each collect every module, read them."""
    if hasattr(config, "workerinput") or not config.getoption("numprocesses", None):
        return
    try:
        from _pytest.assertion.rewrite import (
            PYC_TAIL,
            _read_pyc,
            _rewrite_test,
            _write_pyc,
            assertstate_key,
            get_cache_dir,
        )
        state = config.stash[assertstate_key]
    except (ImportError, KeyError):  # another pytest, or asserts not rewritten: the workers do it
        return
    for fn in sorted(Path(__file__).parent.rglob("test_*.py")):
        cache_dir = get_cache_dir(fn)
        pyc = cache_dir / (fn.name[:-3] + PYC_TAIL)
        if _read_pyc(fn, pyc, state.trace) is not None:
            continue
        try:
            cache_dir.mkdir(exist_ok=True)
        except OSError:  # a checkout that cannot be written: each worker rewrites for itself
            return
        source_hash, co = _rewrite_test(fn, config)
        _write_pyc(state, co, source_hash, pyc)


def pytest_collection_modifyitems(config, items):
    """The files with a ``slow`` test first: the suite's workers take whole files in this order,
    and a long file begun last would keep one worker busy after the others are done.

    Among them, the longest first: a ``slow(cpu_s=N)`` mark says what its file costs (CPU
    seconds, ``pytest -n0 FILE``), and xdist hands each worker two files at the start, so a
    long file listed sixth or later would wait behind another before it began."""
    weight: dict = {}
    for item in items:
        mark = item.get_closest_marker("slow")
        if mark is not None:
            weight[item.path] = max(weight.get(item.path, 0.0), float(mark.kwargs.get("cpu_s", 0.0)))
    # stable: each file keeps its order, and files of the same weight their collection order
    items.sort(key=lambda item: -weight.get(item.path, -1.0))
