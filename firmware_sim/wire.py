"""The board's side of the link: a raw pseudo-terminal behind a stable symlink,
and the scanner for the host's commands.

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

from calibrate.errors import InputError, TransportError
from daq.protocol import MAX_PAYLOAD, SOF, crc16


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
        """Close every descriptor and remove the link (idempotent)."""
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


class CommandScanner:
    """Finds the host's frames in the bytes it writes, whatever their TYPE.

    Unlike :class:`daq.protocol.FrameParser` (the host's parser, which drops
    frames of unknown TYPE), the board must see an intact frame of a TYPE it
    does not know in order to answer it with ACK status 2.  Resynchronisation
    is the spec's: a bad LEN or a CRC mismatch drops only the SOF byte.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.crc_errors = 0
        self.dropped_bytes = 0

    def reset(self) -> None:
        self._buf.clear()

    @property
    def pending(self) -> int:
        """Bytes held back waiting for the rest of a frame."""
        return len(self._buf)

    def expire(self) -> list[tuple[int, bytes]]:
        """Give up on the partial frame held back (the host went quiet in the middle).

        A false SOF whose LEN promises more bytes than ever come would otherwise
        hold up the real command behind it; like the board's inter-byte
        timeout, drop that SOF and scan the rest again.
        """
        if not self._buf:
            return []
        rest = bytes(self._buf[1:])
        self._buf.clear()
        self.dropped_bytes += 1
        return self.feed(rest)

    def feed(self, data: bytes) -> list[tuple[int, bytes]]:
        """Add bytes; return ``(type, payload)`` of every intact frame completed."""
        buf = self._buf
        buf += data
        out: list[tuple[int, bytes]] = []
        i = 0
        n = len(buf)
        while True:
            j = buf.find(SOF, i)
            if j < 0:
                self.dropped_bytes += n - i
                i = n
                break
            self.dropped_bytes += j - i
            if n - j < 3:
                i = j
                break
            ln = buf[j + 2]
            if ln > MAX_PAYLOAD:
                self.dropped_bytes += 1
                i = j + 1
                continue
            end = j + 5 + ln
            if end > n:
                i = j
                break
            if crc16(bytes(buf[j + 1 : end - 2])) != (buf[end - 2] | (buf[end - 1] << 8)):
                self.crc_errors += 1
                self.dropped_bytes += 1
                i = j + 1
                continue
            out.append((buf[j + 1], bytes(buf[j + 3 : end - 2])))
            i = end
        del buf[:i]
        return out
