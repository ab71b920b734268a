"""Putting the ENC3 firmware on an RP2040 board that runs MicroPython (``armcal firmware install``).

Through mpremote's serial transport (the ``firmware`` extra): enter the
board's raw REPL (a board running this firmware leaves the protocol when it
sees mpremote's CR, Ctrl-C outside any frame), write each file of
:data:`firmware_sim.firmware_core.BOARD_FILES` with ``main.py`` last (so a
board cut off halfway never boots half a firmware), reset the board, wait
for its port to come back and check that it answers IDENT with a
conforming INFO.  A port where no MicroPython answers gets the one message
a builder needs: how to put MicroPython on the board first.
"""

from __future__ import annotations

import contextlib
import importlib
import io
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

from calibrate.errors import BoardProtocolError, InputError, TransportError
from daq.enc3.codec import FrameParser, Ident, Info

NO_MICROPYTHON = (
    "the board at {port} does not answer as MicroPython: put MicroPython on it first (unplug it, "
    "hold BOOTSEL while plugging it in, copy the official MicroPython UF2 for the Raspberry Pi Pico "
    "onto the RPI-RP2 drive that appears, wait for it to reboot), then run this again "
    "(docs/firmware.md)"
)
POLL_S = 0.1


@dataclass(frozen=True)
class InstallResult:
    """What was installed where, and the INFO the board answered afterwards."""

    port: str
    files: tuple[str, ...]
    info: Info


@dataclass(frozen=True)
class InstallOptions:
    """How long to wait for each step, seconds."""

    repl_timeout_s: float = 5.0
    reboot_timeout_s: float = 15.0
    answer_timeout_s: float = 3.0


def _mpremote(name: str) -> Any:
    """A module of mpremote (the firmware extra), which ships no type information."""
    try:
        return importlib.import_module(f"mpremote.{name}")
    except ImportError as err:
        raise InputError("mpremote is not installed: pip install 'armcal[firmware]'") from err


def _transport_class() -> Callable[..., Any]:
    return cast(Callable[..., Any], _mpremote("transport_serial").SerialTransport)


def _mp_error() -> type[Exception]:
    """mpremote's own TransportError (not armcal's)."""
    return cast(type[Exception], _mpremote("transport").TransportError)


def _open_repl(port: str, options: InstallOptions) -> Any:
    """The board's raw REPL through mpremote, or the error that says what to do."""
    mp_error = _mp_error()
    if not os.path.exists(port):
        raise TransportError(f"no port at {port}: is the board plugged in? (armcal ports lists them)")
    try:
        transport = _transport_class()(port, baudrate=115200)
    except (mp_error, OSError) as err:
        raise TransportError(f"cannot open {port}: {err}") from err
    try:
        with contextlib.redirect_stdout(io.StringIO()):  # mpremote prints what it read instead
            transport.enter_raw_repl(soft_reset=False, timeout_overall=options.repl_timeout_s)
    except mp_error as err:
        transport.close()
        raise BoardProtocolError(NO_MICROPYTHON.format(port=port)) from err
    return transport


def _copy(transport: Any, folder: Path, files: tuple[str, ...]) -> None:
    mp_error = _mp_error()
    for name in files:
        try:
            transport.fs_writefile(name, (folder / name).read_bytes())
        except (mp_error, OSError) as err:
            raise TransportError(f"copying {name} onto the board failed: {err}") from err


def _reset(transport: Any) -> None:
    """Reset the board; its USB link goes away under our feet, so a failing write or close is expected."""
    mp_error = _mp_error()
    with contextlib.suppress(mp_error, OSError):
        transport.exec_raw_no_follow("import machine\nmachine.reset()")
    with contextlib.suppress(mp_error, OSError):
        transport.close()


def check_info(port: str, options: InstallOptions) -> Info:
    """Wait for the board's port, send IDENT and return its INFO (checked against the spec)."""
    import serial

    deadline = time.monotonic() + options.reboot_timeout_s
    while not os.path.exists(port):
        if time.monotonic() > deadline:
            raise TransportError(f"the board did not come back at {port} after its reset")
        time.sleep(POLL_S)
    try:
        link = serial.serial_for_url(port, baudrate=115200, timeout=POLL_S)
    except (serial.SerialException, OSError) as err:
        raise TransportError(f"cannot open {port} after the reset: {err}") from err
    parser = FrameParser()
    try:
        link.write(Ident().encode())
        end = time.monotonic() + options.answer_timeout_s
        while time.monotonic() < end:
            for frame in parser.feed(link.read(256)):
                if isinstance(frame, Info):
                    return _conforming(frame, port)
    except (serial.SerialException, OSError) as err:
        raise TransportError(f"reading {port} failed: {err}") from err
    finally:
        link.close()
    raise BoardProtocolError(f"the firmware was copied but the board at {port} does not answer IDENT: "
                             "unplug it and plug it in again, then run armcal firmware install once more")


def _conforming(info: Info, port: str) -> Info:
    if (info.proto, info.n_enc, info.bits) != (1, 3, 10) or not info.serial:
        raise BoardProtocolError(f"the board at {port} answers INFO proto {info.proto}, {info.n_enc} "
                                 f"encoders of {info.bits} bits: not this firmware")
    return info


def install_firmware(port: str, folder: Path, files: tuple[str, ...],
                     options: InstallOptions | None = None) -> InstallResult:
    """Copy ``files`` from ``folder`` onto the MicroPython board at ``port``, reset it, check INFO.

    Raises
    ------
    InputError
        mpremote is missing, or a firmware file is.
    TransportError
        The port is missing, busy, or went away.
    BoardProtocolError
        No MicroPython answers at the port (the message says how to flash it), or the
        board does not answer IDENT after the reset.
    """
    options = options or InstallOptions()
    missing = [name for name in files if not (folder / name).is_file()]
    if missing:
        raise InputError(f"firmware files missing from {folder}: {', '.join(missing)}")
    transport = _open_repl(port, options)
    try:
        _copy(transport, folder, files)
    except BaseException:
        transport.close()
        raise
    _reset(transport)
    return InstallResult(port, files, check_info(port, options))
