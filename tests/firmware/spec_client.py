"""A client of the ENC3 board that knows only shared/spec/enc3-serial-protocol.md.

Written from the spec alone (struct, binascii.crc_hqx, pyserial), none of
armcal's own codec or session, so that a board it accepts conforms to the
spec and not merely to armcal's reading of it.
"""

from __future__ import annotations

import struct
import time
from binascii import crc_hqx

import serial

SOF = 0xA5
LENGTHS = {0x10: 13, 0x11: 15, 0x12: 2, 0x13: 1}


def frame(ftype: int, payload: bytes = b"") -> bytes:
    body = bytes((ftype, len(payload))) + payload
    return bytes((SOF,)) + body + struct.pack("<H", crc_hqx(body, 0xFFFF))


class SpecClient:
    """Frames from the board, each ``(type, payload)``, CRC checked, resynchronising on the SOF."""

    def __init__(self, port: str) -> None:
        self.port = serial.serial_for_url(port, baudrate=115200, timeout=0.05)
        self._buf = bytearray()
        self._early: list[tuple[int, bytes]] = []  # parsed, not handed out yet
        self.bad_crc = 0

    def close(self) -> None:
        self.port.close()

    def send(self, ftype: int, payload: bytes = b"") -> None:
        self.port.write(frame(ftype, payload))

    def _parse(self) -> list[tuple[int, bytes]]:
        out = []
        buf = self._buf
        while True:
            i = buf.find(bytes((SOF,)))
            if i < 0:
                buf.clear()
                return out
            del buf[:i]
            if len(buf) < 3:
                return out
            ftype, length = buf[1], buf[2]
            if length > 64 or LENGTHS.get(ftype) != length:
                del buf[:1]
                continue
            if len(buf) < length + 5:
                return out
            body = bytes(buf[1:3 + length])
            (crc,) = struct.unpack("<H", buf[3 + length:5 + length])
            if crc != crc_hqx(body, 0xFFFF):
                self.bad_crc += 1
                del buf[:1]
                continue
            out.append((ftype, bytes(buf[3:3 + length])))
            del buf[:length + 5]

    def frames_for(self, seconds: float) -> list[tuple[int, bytes]]:
        end = time.monotonic() + seconds
        out, self._early = self._early, []
        while time.monotonic() < end:
            self._buf += self.port.read(4096)
            out += self._parse()
        return out

    def until(self, ftype: int, seconds: float = 15.0) -> list[tuple[int, bytes]]:
        """Frames up to and including the first of ``ftype``."""
        end = time.monotonic() + seconds
        out, self._early = self._early, []
        while True:
            for i, (t, _) in enumerate(out):
                if t == ftype:
                    self._early = out[i + 1:]
                    return out[:i + 1]
            if time.monotonic() >= end:
                break
            self._buf += self.port.read(4096)
            out += self._parse()
        raise TimeoutError(f"no frame of type 0x{ftype:02x} in {seconds} s")


    def samples_until(self, done, seconds: float = 10.0) -> list[tuple[int, int, int, tuple[int, int, int]]]:
        """SAMPLEs (as :func:`sample` reads them) until ``done(samples)`` holds; other frames are dropped."""
        end = time.monotonic() + seconds
        got: list[tuple[int, int, int, tuple[int, int, int]]] = []
        for t, p in self._early:
            if t == 0x10:
                got.append(sample(p))
        self._early = []
        while not done(got):
            if time.monotonic() >= end:
                raise TimeoutError(f"{len(got)} SAMPLEs in {seconds} s, and not what was waited for")
            self._buf += self.port.read(4096)
            got += [sample(p) for t, p in self._parse() if t == 0x10]
        return got


def sample(payload: bytes) -> tuple[int, int, int, tuple[int, int, int]]:
    seq, t_us, flags, e0, e1, e2 = struct.unpack("<HIBHHH", payload)
    return seq, t_us, flags, (e0, e1, e2)
