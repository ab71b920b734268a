"""The ENC3 board's protocol, version 1, as the board speaks it: a hardware-free core.

Runs unchanged on CPython and on MicroPython (no dataclasses, no typing, no
``int.bit_count``, no integer above 2**30 on the hot path).  Like the host's
``daq/board/session.py`` it never touches a pin or reads a clock: its owner
(``board.py`` on an RP2040, the simulated board's adapter on a PC) hands it

    feed(data)          bytes the host wrote; every complete command is carried out
    rx_idle()           the host went quiet in the middle of a frame (50 ms): drop it
    tick()              the pacing timer fired: latch the encoders and queue a SAMPLE
    pending()           how many bytes wait for the host
    head()              the oldest waiting frame, a memoryview into its slot
                        (made once: writing it allocates nothing); pop() when sent
    take(out)           or: up to len(out) waiting bytes copied into out

and gives it one callable at construction, ``latch(raw)``, which reads the
three encoders into ``raw`` (the two 24-bit FIFO words of ``as5040``'s bit
triples) and returns the board's microsecond ticks at the latch (any clock
that wraps at ``ticks_period``; the core extends it to the protocol's 2**32
wrap).  ``rate_hz`` says at what rate the owner's timer should fire (0: off).

Frames are built in place in a queue of :data:`N_SLOTS` preallocated
slots, one frame a slot; a streamed sample allocates nothing.  When no slot
is free for a streamed sample (the host does not read) the board drops it,
counts ``seq`` on and sets OVERRUN on the next sample it sends.  Answers
(INFO, ACK, BOOT) keep :data:`ANSWER_SLOTS` slots that samples never take.
"""

import as5040

FW_MAJOR = 1
FW_MINOR = 0
PROTO = 1
N_ENC = 3
BITS = 10
MAX_RATE_HZ = 500
"""The most START accepts; docs/firmware.md gives the reasoning."""

SOF = 0xA5
MAX_PAYLOAD = 64
IDENT = 0x01
START = 0x02
STOP = 0x03
READ = 0x04
SAMPLE = 0x10
INFO = 0x11
ACK = 0x12
BOOT = 0x13

ACK_OK = 0
ACK_BAD_ARGUMENT = 1
ACK_UNKNOWN_COMMAND = 2
ACK_BUSY = 3

BOOT_POWER_ON = 0
BOOT_WATCHDOG = 1
BOOT_BROWN_OUT = 2

FLAG_STREAMED = 0x01
FLAG_OVERRUN = 0x02

SAMPLE_FRAME_BYTES = 18
SLOT_BYTES = 20
"""The longest frame the board sends (INFO)."""
N_SLOTS = 28
"""The transmit queue: 28 frames, 504 bytes of samples (the simulated board's 512-byte buffer)."""
ANSWER_SLOTS = 2
"""Slots that samples never take: room for an ACK and an INFO."""
_FRAME_LENGTHS = (6, 7, SAMPLE_FRAME_BYTES, SLOT_BYTES)  # BOOT, ACK, SAMPLE, INFO
TICKS_PERIOD = 1 << 30
"""MicroPython's ``time.ticks_us()`` wraps here."""

_COMMAND_LEN = {IDENT: 0, START: 2, STOP: 0, READ: 0}


def _crc_table():
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return table


CRC_TABLE = _crc_table()


def crc16(data, start=0, end=-1, crc=0xFFFF):
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection) of ``data[start:end]``.

    ``crc`` continues a CRC already run over the bytes before ``start``.
    """
    if end < 0:
        end = len(data)
    table = CRC_TABLE
    i = start
    while i < end:
        crc = ((crc << 8) & 0xFFFF) ^ table[((crc >> 8) ^ data[i]) & 0xFF]
        i += 1
    return crc


_SAMPLE_CRC_PREFIX = crc16(bytes((SAMPLE, 13)))  # every SAMPLE's TYPE and LEN, run once


def serial_from_uid(uid):
    """INFO's 8-character serial from the chip's unique id: its last 4 bytes in hex."""
    digits = "0123456789ABCDEF"
    out = bytearray(8)
    tail = bytes(uid)[-4:]
    if len(tail) < 4:
        tail = bytes(4 - len(tail)) + tail
    for i in range(4):
        out[2 * i] = ord(digits[tail[i] >> 4])
        out[2 * i + 1] = ord(digits[tail[i] & 0xF])
    return bytes(out)


class Enc3Core:
    """The board's whole protocol behaviour, driven by its owner.

    Parameters
    ----------
    serial : bytes
        INFO's serial, 1..8 ASCII bytes (padded with NUL).
    boot_reason : int
        Why the chip reset (``BOOT_*``): the BOOT frame queued at once.
    latch : callable
        ``latch(raw) -> ticks_us``: read the encoders into ``raw`` (two ints).
    ticks_period : int
        Where the owner's tick counter wraps (a power of two).
    first_ticks : int
        The tick counter at reset, when the protocol clock reads ``clock_start_us``.
    clock_start_us : int
        The protocol clock at reset (0 on a board; near 2**32 to see its wrap soon).
    version : (int, int)
        The firmware version INFO reports.
    """

    def __init__(self, serial, boot_reason, latch, ticks_period=TICKS_PERIOD, first_ticks=0,
                 clock_start_us=0, version=(FW_MAJOR, FW_MINOR)):
        serial = bytes(serial)
        if not 1 <= len(serial) <= 8 or serial.count(b"\0") == len(serial):
            raise ValueError("serial must be 1..8 ASCII bytes, not all NUL")
        self._serial = serial + bytes(8 - len(serial))
        self._latch = latch
        self._version = version
        self._mask = ticks_period - 1
        self._last_ticks = first_ticks & self._mask
        self._clock_lo = clock_start_us & 0xFFFF  # the 32-bit clock as two 16-bit halves (small ints)
        self._clock_hi = (clock_start_us >> 16) & 0xFFFF
        self.raw = [0, 0]
        self.words = [0, 0, 0]
        self.seq = 0
        self.rate_hz = 0
        self.overrun = False
        self.dropped = 0
        self._slots = [bytearray(SLOT_BYTES) for _ in range(N_SLOTS)]
        self._lens = bytearray(N_SLOTS)
        self._views = [{n: memoryview(slot)[:n] for n in _FRAME_LENGTHS} for slot in self._slots]
        self._first = 0    # the oldest waiting slot
        self._used = 0     # slots waiting
        self._bytes = 0    # bytes waiting
        self._offset = 0   # bytes of the oldest frame already taken
        self._rx = bytearray(3 + MAX_PAYLOAD + 2)
        self._rx_len = 0
        self._answer(BOOT, (boot_reason,))

    # ------------------------------------------------------------ the clock

    def _advance_clock(self, ticks):
        """Extend the owner's wrapping ticks to the protocol's 32-bit clock."""
        delta = (ticks - self._last_ticks) & self._mask
        self._last_ticks = ticks & self._mask
        lo = self._clock_lo + (delta & 0xFFFF)
        hi = self._clock_hi + (delta >> 16) + (lo >> 16)
        self._clock_lo = lo & 0xFFFF
        self._clock_hi = hi & 0xFFFF

    # ------------------------------------------------------------ transmit queue

    def pending(self):
        """Bytes waiting for the host."""
        return self._bytes

    def head(self):
        """The oldest waiting frame as a memoryview made once (writing it allocates nothing), or None.

        Call :meth:`pop` with what the link took.
        """
        if not self._used:
            return None
        i = self._first
        if self._offset:  # the link took part of it before: a new view (rare)
            return memoryview(self._slots[i])[self._offset:self._lens[i]]
        return self._views[i][self._lens[i]]

    def pop(self, n=-1):
        """The link took ``n`` bytes of the oldest frame (all of it when ``n`` < 0)."""
        i = self._first
        left = self._lens[i] - self._offset
        if n < 0 or n >= left:
            self._bytes -= left
            self._offset = 0
            self._first = (i + 1) % N_SLOTS
            self._used -= 1
        else:
            self._bytes -= n
            self._offset += n

    def take(self, out):
        """Copy up to ``len(out)`` waiting bytes into ``out`` (oldest first); return how many."""
        n = 0
        room = len(out)
        while self._used and n < room:
            slot = self._slots[self._first]
            end = self._lens[self._first]
            k = self._offset
            while k < end and n < room:
                out[n] = slot[k]
                n += 1
                k += 1
            self.pop(k - self._offset)
        return n

    def _slot(self):
        """The next free slot's index (the caller has checked that one is free)."""
        return (self._first + self._used) % N_SLOTS

    def _push(self, i, length):
        self._lens[i] = length
        self._used += 1
        self._bytes += length

    def _answer(self, ftype, payload):
        """Queue an answer frame (INFO, ACK, BOOT); dropped only when every slot is taken."""
        if self._used >= N_SLOTS:
            return
        i = self._slot()
        f = self._slots[i]
        n = len(payload)
        f[0] = SOF
        f[1] = ftype
        f[2] = n
        for k in range(n):
            f[3 + k] = payload[k]
        crc = crc16(f, 1, 3 + n)
        f[3 + n] = crc & 0xFF
        f[4 + n] = crc >> 8
        self._push(i, n + 5)

    # ------------------------------------------------------------ samples

    def _sample(self, streamed):
        """Latch the encoders and queue a SAMPLE (a streamed one may be dropped)."""
        self._advance_clock(self._latch(self.raw))
        if streamed and self._used >= N_SLOTS - ANSWER_SLOTS:
            self.seq = (self.seq + 1) & 0xFFFF
            self.overrun = True
            self.dropped += 1
            return
        words = self.words
        as5040.split_words(self.raw[0], self.raw[1], words)
        i = self._slot()
        f = self._slots[i]
        seq = self.seq
        f[0] = SOF
        f[1] = SAMPLE
        f[2] = 13
        f[3] = seq & 0xFF
        f[4] = seq >> 8
        lo = self._clock_lo
        hi = self._clock_hi
        f[5] = lo & 0xFF
        f[6] = lo >> 8
        f[7] = hi & 0xFF
        f[8] = hi >> 8
        flags = FLAG_STREAMED if streamed else 0
        if self.overrun:
            flags |= FLAG_OVERRUN
            self.overrun = False
        f[9] = flags
        w = words[0]
        f[10] = w & 0xFF
        f[11] = w >> 8
        w = words[1]
        f[12] = w & 0xFF
        f[13] = w >> 8
        w = words[2]
        f[14] = w & 0xFF
        f[15] = w >> 8
        crc = crc16(f, 3, 16, _SAMPLE_CRC_PREFIX)
        f[16] = crc & 0xFF
        f[17] = crc >> 8
        self._push(i, SAMPLE_FRAME_BYTES)
        self.seq = (seq + 1) & 0xFFFF

    def tick(self):
        """The pacing timer fired: a streamed SAMPLE, when streaming."""
        if self.rate_hz:
            self._sample(True)

    # ------------------------------------------------------------ commands

    def _info(self):
        p = bytearray(15)
        p[0] = PROTO
        p[1] = self._version[0]
        p[2] = self._version[1]
        p[3] = N_ENC
        p[4] = BITS
        p[5:13] = self._serial
        p[13] = MAX_RATE_HZ & 0xFF
        p[14] = MAX_RATE_HZ >> 8
        return p

    def _command(self, ftype, length):
        """Carry out one intact frame from the host (payload at ``_rx[3:3+length]``)."""
        expected = _COMMAND_LEN.get(ftype)
        if expected is None:
            self._answer(ACK, (ftype, ACK_UNKNOWN_COMMAND))
        elif length != expected:
            self._answer(ACK, (ftype, ACK_BAD_ARGUMENT))
        elif ftype == IDENT:
            self._answer(INFO, self._info())
        elif ftype == START:
            rate = self._rx[3] | (self._rx[4] << 8)
            if not 1 <= rate <= MAX_RATE_HZ:
                self._answer(ACK, (START, ACK_BAD_ARGUMENT))
            else:
                self._answer(ACK, (START, ACK_OK))
                self.rate_hz = rate
        elif ftype == STOP:
            self.rate_hz = 0
            self._answer(ACK, (STOP, ACK_OK))
        else:
            self._sample(False)

    def feed(self, data):
        """Bytes the host wrote: each complete, intact command is carried out in order."""
        for b in data:
            self._byte(b)

    def _byte(self, b):
        rx = self._rx
        n = self._rx_len
        if n == 0 and b != SOF:
            return
        rx[n] = b
        n += 1
        self._rx_len = n
        if n == 3 and rx[2] > MAX_PAYLOAD:
            self._resync()
        elif n >= 5 and n == rx[2] + 5:
            length = rx[2]
            crc = crc16(rx, 1, 3 + length)
            if crc == rx[3 + length] | (rx[4 + length] << 8):
                self._rx_len = 0
                self._command(rx[1], length)
            else:
                self._resync()

    def _resync(self):
        """Drop the SOF of a bad frame and search again from the next byte."""
        rest = bytes(self._rx[1:self._rx_len])
        self._rx_len = 0
        self.feed(rest)

    def receiving(self):
        """Whether a frame from the host is half received."""
        return self._rx_len > 0

    def rx_idle(self):
        """The host went quiet mid-frame: what it sent will never complete; look for a SOF after it."""
        while self._rx_len:
            self._resync()
