"""The firmware core's hot path timed where it runs: ``benchmarks/bench_firmware.py`` runs this.

Runs unchanged on CPython and MicroPython.  Prints one ``name value`` line
each: microseconds per streamed sample (timer tick, latch, split, frame,
CRC, queued, handed to the link as board.py does), per CRC of a SAMPLE's 15 bytes
(the table the core uses, and the bit-by-bit loop it replaced), per split
of the PIO's two FIFO words; and on MicroPython the heap bytes the
sample loop allocated (0: nothing allocated per sample).
"""

import sys
import time

import as5040
import enc3core

N_SAMPLES = 5000
N_CRC = 5000

try:
    _ticks = time.ticks_us  # type: ignore[attr-defined]
    _diff = time.ticks_diff  # type: ignore[attr-defined]
except AttributeError:  # CPython
    def _ticks():
        return time.perf_counter_ns() // 1000

    def _diff(a, b):
        return a - b

RAW = list(as5040.interleave(0x8020, 0x0021, 0xFFE1))


def _latch(raw):
    raw[0] = RAW[0]
    raw[1] = RAW[1]
    return 1000


def crc_bitwise(data, start, end):
    crc = 0xFFFF
    for i in range(start, end):
        crc ^= data[i] << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def per_sample_us():
    core = enc3core.Enc3Core(b"BENCH001", 0, _latch)
    core.pop()  # the BOOT
    core.feed(b"\xa5\x02\x02\xf4\x01" + bytes([0, 0]))  # a START with a bad CRC: ignored
    core.rate_hz = 500
    gc = None
    if sys.implementation.name == "micropython":
        import gc

        gc.collect()
        gc.disable()
        before = gc.mem_alloc()
    t0 = _ticks()
    for _ in range(N_SAMPLES):
        core.tick()
        core.head()  # what board.py writes to USB, straight from the slot
        core.pop()
    elapsed = _diff(_ticks(), t0)
    if gc is not None:
        print("heap_bytes_per_sample", (gc.mem_alloc() - before) // N_SAMPLES)
        gc.enable()
    return elapsed / N_SAMPLES


def per_crc_us(fn):
    body = bytearray(b"\x10\x0d\x07\x00\x40\xe2\x01\x00\x01\x20\x80\x21\x00\xe1\xff")
    t0 = _ticks()
    for _ in range(N_CRC):
        fn(body, 0, 15)
    return _diff(_ticks(), t0) / N_CRC


def per_split_us():
    words = [0, 0, 0]
    t0 = _ticks()
    for _ in range(N_CRC):
        as5040.split_words(RAW[0], RAW[1], words)
    return _diff(_ticks(), t0) / N_CRC


assert enc3core.crc16(b"123456789") == crc_bitwise(b"123456789", 0, 9) == 0x29B1
print("sample_us", per_sample_us())
print("crc_table_us", per_crc_us(enc3core.crc16))
print("crc_bitwise_us", per_crc_us(crc_bitwise))
print("split_words_us", per_split_us())
