"""The ENC3 board's protocol, version 1, as the board speaks it: a hardware-free core.

Runs unchanged on CPython and on MicroPython (no dataclasses, no typing, no
``int.bit_count``, no integer above 2**30 on the hot path).  Like the host's
``daq/board/session.py`` it never touches a pin or reads a clock: its owner
(``board.py`` on an RP2040, the simulated board's adapter on a PC) hands it

    feed(data)          bytes the host wrote; every complete command is carried out
    rx_idle()           the host went quiet in the middle of a frame (50 ms): drop it
    tick()              the pacing timer fired: latch the encoders and queue a SAMPLE
    pending(), take(out)
                        how many bytes wait for the host, and up to len(out)
                        of them moved into the owner's buffer

and gives it one callable at construction, ``latch(raw)``, which reads the
three encoders into ``raw`` (the two 24-bit FIFO words of ``as5040``'s bit
triples) and returns the board's microsecond ticks at the latch (any clock
that wraps at ``ticks_period``; the core extends it to the protocol's 2**32
wrap).  ``rate_hz`` says at what rate the owner's timer should fire (0: off).

Frames are built in place in a preallocated transmit ring; a streamed
sample allocates nothing.  When the ring has no room for a streamed sample
(the host does not read) the board drops it, counts ``seq`` on and sets
OVERRUN on the next sample it sends.  Answers (INFO, ACK, BOOT) keep a
reserve of :data:`ANSWER_RESERVE` bytes that samples never take.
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
TX_BUFFER_BYTES = 512
ANSWER_RESERVE = 40
"""Bytes of the ring that samples never take: room for an ACK and an INFO."""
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


def crc16(data, start=0, end=-1):
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection) of ``data[start:end]``."""
    if end < 0:
        end = len(data)
    table = CRC_TABLE
    crc = 0xFFFF
    i = start
    while i < end:
        crc = ((crc << 8) & 0xFFFF) ^ table[((crc >> 8) ^ data[i]) & 0xFF]
        i += 1
    return crc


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
        self.invalid = [0, 0, 0]
        self._tx = bytearray(TX_BUFFER_BYTES)
        self._head = 0
        self._count = 0
        self._frame = bytearray(3 + MAX_PAYLOAD + 2)  # one frame built here, then copied to the ring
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

    # ------------------------------------------------------------ transmit ring

    def pending(self):
        """Bytes waiting for the host."""
        return self._count

    def room(self):
        """Bytes the ring can still take."""
        return TX_BUFFER_BYTES - self._count

    def take(self, out):
        """Move up to ``len(out)`` waiting bytes into ``out`` (oldest first); return how many."""
        n = len(out)
        if n > self._count:
            n = self._count
        tx = self._tx
        head = self._head
        for i in range(n):
            out[i] = tx[head]
            head += 1
            if head == TX_BUFFER_BYTES:
                head = 0
        self._head = head
        self._count -= n
        return n

    def _put(self, n):
        """Copy the frame of ``n`` bytes built in ``_frame`` into the ring (byte by byte: no slice objects)."""
        tx = self._tx
        f = self._frame
        tail = (self._head + self._count) % TX_BUFFER_BYTES
        for i in range(n):
            tx[tail] = f[i]
            tail += 1
            if tail == TX_BUFFER_BYTES:
                tail = 0
        self._count += n

    def _seal(self, ftype, length):
        """Write SOF, TYPE, LEN and the CRC around the payload already in ``_frame``."""
        f = self._frame
        f[0] = SOF
        f[1] = ftype
        f[2] = length
        crc = crc16(f, 1, 3 + length)
        f[3 + length] = crc & 0xFF
        f[4 + length] = crc >> 8
        return length + 5

    def _answer(self, ftype, payload):
        """Queue an answer frame (INFO, ACK, BOOT); dropped only when even the reserve is full."""
        n = len(payload)
        f = self._frame
        for i in range(n):
            f[3 + i] = payload[i]
        size = self._seal(ftype, n)
        if size <= self.room():
            self._put(size)

    # ------------------------------------------------------------ samples

    def _sample(self, streamed):
        """Latch the encoders and queue a SAMPLE (a streamed one may be dropped)."""
        self._advance_clock(self._latch(self.raw))
        if streamed and self.room() < SAMPLE_FRAME_BYTES + ANSWER_RESERVE:
            self.seq = (self.seq + 1) & 0xFFFF
            self.overrun = True
            self.dropped += 1
            return
        words = self.words
        as5040.split_words(self.raw[0], self.raw[1], words)
        f = self._frame
        seq = self.seq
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
        for j in range(N_ENC):
            w = words[j]
            f[10 + 2 * j] = w & 0xFF
            f[11 + 2 * j] = w >> 8
            if as5040.fault_of(w):
                self.invalid[j] += 1
        self._put(self._seal(SAMPLE, 13))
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
