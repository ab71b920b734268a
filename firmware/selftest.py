"""The firmware core's conformance run: every answer it gives, one line of hex each.

Runs unchanged on CPython and on MicroPython (``wasm/runner.mjs script
selftest.py``); the tests compare the two outputs byte for byte and decode
every line with the host's codec.  Each line is ``label hex``: the label
says what was fed, the hex is everything the core queued for the host.
The encoders are fed as the PIO program delivers them: the two FIFO words
of the three DO lines' bit triples.
"""

import as5040
import enc3core

VALID = as5040.OCF


def word(count, status):
    """The AS5040 word for ``count`` and status bits, with its even parity."""
    w = (count << 6) | status
    if not as5040.parity_ok(w):
        w |= as5040.PAR
    return w


class Encoders:
    """Three simulated AS5040s and a microsecond counter that wraps at 2**30."""

    def __init__(self):
        self.words = [word(0, VALID), word(0, VALID), word(0, VALID)]
        self.ticks = 0

    def latch(self, raw):
        first, second = as5040.interleave(self.words[0], self.words[1], self.words[2])
        raw[0] = first
        raw[1] = second
        return self.ticks


def frame(ftype, payload=b""):
    body = bytes([ftype, len(payload)]) + bytes(payload)
    crc = enc3core.crc16(body)
    return b"\xa5" + body + bytes([crc & 0xFF, crc >> 8])


IDENT = frame(enc3core.IDENT)
STOP = frame(enc3core.STOP)
READ = frame(enc3core.READ)


def start(rate_hz):
    return frame(enc3core.START, bytes([rate_hz & 0xFF, rate_hz >> 8]))


def show(label, core):
    out = bytearray(4096)
    n = core.take(out)
    print(label, bytes(out[:n]).hex() if n else "-")


def spec_vectors():
    enc = Encoders()
    core = enc3core.Enc3Core(b"ENC3-042", enc3core.BOOT_BROWN_OUT, enc.latch, version=(1, 4))
    show("boot_brown_out", core)
    core.feed(IDENT)
    show("info", core)
    core.feed(start(100))
    show("ack_start", core)
    core.seq = 7
    enc.ticks = 123456
    enc.words = [0x8020, 0x0021, 0xFFE1]
    core.tick()
    show("sample_seq7", core)
    core = enc3core.Enc3Core(b"ENC3-042", enc3core.BOOT_POWER_ON, enc.latch,
                             clock_start_us=0xFFFFFFF0, first_ticks=123456)
    core.take(bytearray(64))
    core.seq = 65535
    enc.words = [0x4B27, 0x0140, 0x1370]
    core.feed(start(100))
    core.take(bytearray(64))
    core.tick()
    show("sample_seq65535", core)


STATUS_CASES = (
    ("good", 512, VALID, False),
    ("bad_parity", 100, VALID, True),
    ("ocf_0", 200, 0, False),
    ("cof_1", 300, VALID | as5040.COF, False),
    ("lin", 400, VALID | as5040.LIN, False),
    ("mag_inc_dec", 500, VALID | as5040.MAG_INC | as5040.MAG_DEC, False),
    ("mag_inc", 600, VALID | as5040.MAG_INC, False),
    ("mag_dec", 700, VALID | as5040.MAG_DEC, False),
)


def status_words():
    """One READ a case; joint 1 carries the case, joints 2 and 3 good words around it."""
    enc = Encoders()
    core = enc3core.Enc3Core(b"SIM00001", enc3core.BOOT_WATCHDOG, enc.latch)
    show("boot_watchdog", core)
    for label, count, status, bad_parity in STATUS_CASES:
        w = word(count, status)
        if bad_parity:
            w ^= as5040.PAR
        enc.words = [w, word(1023 - count, VALID), word(count // 2, VALID)]
        enc.ticks += 1000
        core.feed(READ)
        show("read_" + label, core)
        print("fault_" + label, as5040.fault_of(w), int(as5040.magnet_warning(w)))


def moving_magnet():
    """A magnet turning through 0: counts 1020..1023, 0..3, streamed at 500 Hz; ticks wrap at 2**30."""
    enc = Encoders()
    core = enc3core.Enc3Core(b"SIM00001", enc3core.BOOT_POWER_ON, enc.latch,
                             first_ticks=(1 << 30) - 3000)
    core.take(bytearray(64))
    core.seq = 65533
    enc.ticks = (1 << 30) - 3000
    core.feed(start(500))
    show("ack_start_500", core)
    for i in range(8):
        c = (1020 + i) % 1024
        enc.words = [word(c, VALID), word((c * 7) % 1024, VALID | as5040.MAG_INC),
                     word(1023 - c, VALID)]
        enc.ticks = (enc.ticks + 2000) % (1 << 30)
        core.tick()
        show(f"moving_{i}", core)
    core.tick()
    core.tick()
    core.feed(STOP)
    show("stop_after_queued", core)
    core.tick()
    show("tick_after_stop", core)


def commands():
    """The board's receiver rules: unknown TYPE, wrong LEN, bad rates, bad CRC, garbage, rate change."""
    enc = Encoders()
    core = enc3core.Enc3Core(b"SIM00001", enc3core.BOOT_POWER_ON, enc.latch)
    core.take(bytearray(64))
    core.feed(frame(0x10, b"\x01\x02"))
    show("unknown_type", core)
    core.feed(frame(enc3core.IDENT, b"\x00"))
    show("ident_wrong_len", core)
    core.feed(start(0))
    show("start_0", core)
    core.feed(start(enc3core.MAX_RATE_HZ + 1))
    show("start_over_max", core)
    bad = bytearray(IDENT)
    bad[-1] ^= 1
    core.feed(bytes(bad))
    show("bad_crc_ignored", core)
    core.feed(b"\xa5\xa5\x41\x00" + IDENT)
    show("garbage_then_ident", core)
    core.feed(IDENT[:3])
    core.rx_idle()
    core.feed(READ)
    show("partial_then_read", core)
    core.feed(start(200))
    core.feed(start(50))
    show("start_twice", core)
    print("rate", core.rate_hz)


def overrun():
    """A host that stops reading: the ring fills, samples are dropped, OVERRUN marks the next one sent."""
    enc = Encoders()
    core = enc3core.Enc3Core(b"SIM00001", enc3core.BOOT_POWER_ON, enc.latch)
    core.take(bytearray(64))
    core.feed(start(500))
    core.take(bytearray(64))
    for _ in range(40):
        enc.ticks += 2000
        core.tick()
    print("pending", core.pending(), "dropped", core.dropped)
    core.feed(IDENT)
    print("room_for_info", core.pending())
    show("backlog", core)
    enc.ticks += 2000
    core.tick()
    show("after_overrun", core)
    enc.ticks += 2000
    core.tick()
    show("recovered", core)


def main():
    print("crc_check", hex(enc3core.crc16(b"123456789")))
    print("serial", enc3core.serial_from_uid(b"\xe6\x61\x38\x52\xd3\x4f\x2a\x21"))
    spec_vectors()
    status_words()
    moving_magnet()
    commands()
    overrun()


main()
