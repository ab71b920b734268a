"""The board's side of the link: a raw pseudo-terminal behind a stable symlink.

Like gpsd's ``gpsfake``, the board serves a real pty: the host opens the slave
(``/dev/pts/N``) with pyserial exactly as it opens ``/dev/ttyACM0``.  The
stable name (the symlink, like ``/dev/serial/by-id/...``) is re-pointed with
an atomic rename whenever the board comes back on a new pty.
"""

from __future__ import annotations

import array
import fcntl
import os
import termios
import tty
from pathlib import Path

from armcal.errors import InputError, TransportError


class PtyLink:
    """A pty pair whose slave is published under a stable symlink.

    The board keeps its own descriptor of the slave open, so the slave's
    settings (raw) survive the host closing and reopening it, and the master
    never sees a hang-up in between.
    """

    def __init__(self, link: str | Path) -> None:
        self.link = Path(link)
        self.master: int | None = None
        self._slave: int | None = None
        self._old_slave: int | None = None
        self.device: str | None = None
        if self.link.exists() and not self.link.is_symlink():
            raise InputError(f"link path {self.link} exists and is not a symlink; refusing to replace it")
        if not self.link.parent.is_dir():
            raise InputError(f"link directory {self.link.parent} does not exist")

    @property
    def plugged(self) -> bool:
        return self.master is not None

    def plug(self) -> str:
        """Open a new pty, publish it under the link; return the slave's path."""
        try:
            master, slave = os.openpty()
        except OSError as err:
            raise TransportError(f"cannot open a pseudo-terminal: {err.strerror}") from err
        tty.setraw(slave)
        os.set_blocking(master, False)
        self.master, self._slave = master, slave
        self.device = os.ttyname(slave)
        if self._old_slave is not None:
            # held until now so that the new pty cannot reuse the old number
            os.close(self._old_slave)
            self._old_slave = None
        tmp = self.link.with_name(f".{self.link.name}.{os.getpid()}.tmp")
        try:
            tmp.unlink(missing_ok=True)
            os.symlink(self.device, tmp)
            os.replace(tmp, self.link)
        except OSError as err:
            self.close()
            raise TransportError(f"cannot publish the board at {self.link}: {err.strerror}") from err
        return self.device

    def unread_bytes(self) -> int:
        """Bytes written to the host that it has not read yet (0 when unplugged)."""
        if self._slave is None:
            return 0
        buf = array.array("i", [0])
        try:
            fcntl.ioctl(self._slave, termios.FIONREAD, buf)
        except OSError:
            return 0
        return int(buf[0])

    def unplug(self) -> int:
        """Close the master (the host's reads fail) and remove the link.

        Returns
        -------
        int
            Bytes the host had not read yet; they are lost with the pty.
        """
        unread = self.unread_bytes()
        if self.master is not None:
            os.close(self.master)
            self.master = None
        self._old_slave, self._slave = self._slave, None
        self.device = None
        self._remove_link()
        return unread

    def _remove_link(self) -> None:
        try:
            if self.link.is_symlink():
                self.link.unlink()
        except OSError:
            pass

    def close(self) -> None:
        """Remove the link, then close every descriptor (idempotent).

        In that order: once the slave is closed its number is free for the
        next pty opened on this machine, and a host still reopening the link
        must not reach that other program's terminal through it.
        """
        self._remove_link()
        for name in ("master", "_slave", "_old_slave"):
            fd = getattr(self, name)
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
                setattr(self, name, None)
        self.device = None
        self._remove_link()
