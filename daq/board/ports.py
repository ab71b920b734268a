"""The serial ports this machine has, as the board's owner needs to know them.

:func:`list_ports` asks pyserial for every port and adds the stable
``/dev/serial/by-id/`` link of each; :func:`find_port` picks one by device,
by-id path or USB serial number; :func:`udev_rule` writes the udev line that
names a USB board ``/dev/armcal-enc3`` for the dialout group.  Formatting the
list for a person is the command line's.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from armcal.errors import InputError

__all__ = ["SerialPort", "by_id_links", "find_port", "list_ports", "port_names", "udev_rule"]

BY_ID = Path("/dev/serial/by-id")


@dataclass(frozen=True)
class SerialPort:
    """One serial port: its device node, its by-id link (None when it has none), USB
    ``vid:pid`` and serial number (None for a port that is not USB), pyserial's description."""

    device: str
    by_id: str | None = None
    vid_pid: str | None = None
    serial_number: str | None = None
    description: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def by_id_links(base: Path = BY_ID) -> dict[str, str]:
    """The ``/dev/serial/by-id/`` link of each device node it names (resolved path -> link)."""
    links: dict[str, str] = {}
    if base.is_dir():
        for link in sorted(base.iterdir()):
            try:
                links[str(link.resolve())] = str(link)
            except OSError:
                continue
    return links


def list_ports() -> list[SerialPort]:
    """The serial ports pyserial sees, by device, with their by-id links."""
    from serial.tools import list_ports as lp

    links = by_id_links()
    out = []
    for info in sorted(lp.comports(), key=lambda i: i.device):
        usb = info.vid is not None and info.pid is not None
        out.append(SerialPort(
            device=info.device,
            by_id=links.get(str(Path(info.device).resolve())),
            vid_pid=f"{info.vid:04x}:{info.pid:04x}" if usb else None,
            serial_number=info.serial_number,
            description=info.description if info.description != "n/a" else None,
        ))
    return out


def find_port(ports: Iterable[SerialPort], want: str) -> SerialPort | None:
    """The first port whose device, by-id path or serial number is ``want``."""
    return next((p for p in ports if want in (p.device, p.by_id, p.serial_number)), None)


def udev_rule(port: SerialPort) -> str:
    """The udev rule that names this board ``/dev/armcal-enc3`` for the dialout group.

    Raises
    ------
    InputError
        The port is not USB (no VID:PID): it has a stable name already.
    """
    if not port.vid_pid:
        raise InputError(f"{port.device} is not a USB port (no VID:PID): it needs no udev rule; "
                         f"use port = \"{port.device}\"")
    vid, pid = port.vid_pid.split(":")
    serial = f', ATTRS{{serial}}=="{port.serial_number}"' if port.serial_number else ""
    return (f'SUBSYSTEM=="tty", ATTRS{{idVendor}}=="{vid}", ATTRS{{idProduct}}=="{pid}"{serial}, '
            f'SYMLINK+="armcal-enc3", GROUP="dialout", MODE="0660", TAG+="systemd"')


def port_names(ports: Sequence[SerialPort]) -> str:
    """The ports by their most stable names, for a message ("none" when there is none)."""
    return ", ".join(p.by_id or p.device for p in ports) or "none"
