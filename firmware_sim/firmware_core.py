"""The ENC3 firmware's own files (``firmware/``), found and loaded on a PC.

On a board the firmware's files sit side by side and import one another
by their bare names (``import enc3core``); :func:`load` loads them the same
way here, by path and under the same names, without putting ``firmware/``
on ``sys.path`` (where ``board`` or ``main`` could shadow something else).
:func:`node_runner` is the script that runs them in MicroPython under Node.
"""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path
from types import ModuleType

from calibrate.errors import InputError

FIRMWARE_ENV = "ARMCAL_FIRMWARE_DIR"
BOARD_FILES = ("as5040.py", "enc3core.py", "ssi.py", "board.py", "main.py")
"""What a board runs: copied by ``armcal firmware install``, main.py last."""
_DEPENDENCIES = {"enc3core": ("as5040",), "corehost": ("as5040", "enc3core"),
                 "selftest": ("as5040", "enc3core"), "board": ("as5040", "enc3core", "ssi")}


def firmware_dir() -> Path:
    """The firmware's folder: ``$ARMCAL_FIRMWARE_DIR``, else ``firmware/`` of this checkout.

    Raises
    ------
    InputError
        Neither holds the firmware's files.
    """
    env = os.environ.get(FIRMWARE_ENV)
    folder = Path(env) if env else Path(__file__).resolve().parents[1] / "firmware"
    if not (folder / "enc3core.py").is_file():
        raise InputError(f"no ENC3 firmware at {folder}: set ${FIRMWARE_ENV} to the firmware/ folder "
                         "of an armcal checkout")
    return folder


def load(name: str) -> ModuleType:
    """The firmware module ``name`` (``enc3core``, ``as5040``, ``corehost``, ...), loaded once.

    ``ssi`` and ``board`` import MicroPython's ``machine`` and ``rp2``: only a
    test that has put stand-ins for them in ``sys.modules`` loads those.
    """
    loaded = sys.modules.get(name)
    if loaded is not None and getattr(loaded, "__armcal_firmware__", False):
        return loaded
    for dep in _DEPENDENCIES.get(name, ()):
        load(dep)
    spec = importlib.util.spec_from_file_location(name, firmware_dir() / f"{name}.py")
    if spec is None or spec.loader is None:
        raise InputError(f"cannot load the firmware's {name}.py")
    module = importlib.util.module_from_spec(spec)
    module.__armcal_firmware__ = True  # type: ignore[attr-defined]
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def node_runner() -> Path:
    """``firmware/wasm/runner.mjs``: MicroPython under Node (``npm ci`` there first)."""
    return firmware_dir() / "wasm" / "runner.mjs"


def node_ready() -> str | None:
    """Why MicroPython under Node cannot run here, or None when it can."""
    import shutil

    wasm = firmware_dir() / "wasm"
    if shutil.which("node") is None:
        return "node is not installed (Node.js 20 or newer)"
    if not (wasm / "node_modules" / "@micropython" / "micropython-webassembly-pyscript").is_dir():
        return f"MicroPython for Node is not installed: run npm ci in {wasm}"
    return None
