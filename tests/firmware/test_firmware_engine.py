"""``FirmwareEngine`` (the firmware's core behind the simulated board's pty) on a fake clock.

No pty and no thread: the engine is fed and ticked at chosen times with a
chosen room on the host's side, so that what a loaded machine does by chance
(a pty with room for a frame and a half, a reset right after) is done here
every time.
"""

from __future__ import annotations

import struct
from binascii import crc_hqx

from daq.enc3.codec import BootReason
from firmware_sim.api import BoardSpec
from firmware_sim.faults import Fault, FaultParams
from firmware_sim.firmware_engine import FirmwareBoard, whole_frames

START, SAMPLE, ACK, BOOT = 0x02, 0x10, 0x12, 0x13
RATE_HZ = 200


def _frames(wire: bytes) -> list[tuple[int, bytes]]:
    """The wire cut into frames by the spec's header, each CRC checked; no byte may be left over."""
    out, i = [], 0
    while i < len(wire):
        assert wire[i] == 0xA5, (i, wire[i:].hex())
        length = wire[i + 2]
        body = wire[i + 1:i + 3 + length]
        assert len(wire) >= i + length + 5, f"half a frame at byte {i}: {wire[i:].hex()}"
        (crc,) = struct.unpack("<H", wire[i + 3 + length:i + 5 + length])
        assert crc == crc_hqx(body, 0xFFFF), wire[i:].hex()
        out.append((body[0], bytes(body[2:])))
        i += length + 5
    return out


def _command(ftype: int, payload: bytes) -> bytes:
    body = bytes((ftype, len(payload))) + payload
    return bytes((0xA5,)) + body + struct.pack("<H", crc_hqx(body, 0xFFFF))


def test_a_reset_never_leaves_half_a_frame_in_front_of_its_boot():
    engine = FirmwareBoard(BoardSpec(seed=3))._engine
    t = 100.0
    engine.power_on(t)
    wire = bytearray(engine.tick(t, 4000))
    engine.feed(_command(START, RATE_HZ.to_bytes(2, "little")), t)
    wire += engine.tick(t, 4000)
    t += 0.2                                           # 40 samples due, room for a frame and a half
    wire += engine.tick(t, 27)
    engine.arm_fault(Fault.RESET, FaultParams(reason=BootReason.WATCHDOG), t)
    wire += engine.tick(t, 4000)
    frames = _frames(bytes(wire))
    assert [f for f in frames if f[0] != SAMPLE] == [(BOOT, b"\0"), (ACK, bytes((START, 0))), (BOOT, b"\1")]
    assert frames[-1] == (BOOT, b"\1") and sum(f[0] == SAMPLE for f in frames) == 1
    assert engine.tick(t + 0.2, 4000) == b""          # not streaming after the reset


def test_whole_frames_cuts_only_between_frames():
    ack = _command(ACK, bytes((START, 0)))            # 7 bytes
    two = ack + ack
    assert [whole_frames(two, room) for room in (0, 6, 7, 13, 14, 100)] == [0, 0, 7, 7, 14, 14]
    assert whole_frames(two[:10], 100) == 7           # the second frame's head waits for its rest
    assert whole_frames(b"\x00\x01", 1) == 1          # bytes that are no frame go out as they are
