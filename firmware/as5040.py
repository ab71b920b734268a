"""The AS5040's SSI word: three encoders' bits apart, and what each word says.

Hardware-free: it runs unchanged on CPython and on MicroPython.  The three
AS5040s share CSn and CLK and each drives its own DO line; the PIO program
(``ssi.py``) samples the three DO lines together on every CLK edge, so a
read arrives as two 24-bit FIFO words of eight bit-triples each, most
significant bit first: in each triple bit 0 is joint 1's DO (GP4), bit 1
joint 2's (GP5), bit 2 joint 3's (GP6).  :func:`split_words` turns those
two into the three 16-bit words, which are the protocol's encoder words::

    bits 15..6  D9..D0   position, 0..1023 counts
    bit 5       OCF      offset compensation finished (1 = ready)
    bit 4       COF      CORDIC overflow (1 = position invalid)
    bit 3       LIN      linearity alarm (1 = not trustworthy)
    bit 2       MagINC   magnet moving towards the chip
    bit 1       MagDEC   magnet moving away (with MagINC: field out of range)
    bit 0       PAR      even parity over the whole word
"""

from array import array

OCF = 0x20
COF = 0x10
LIN = 0x08
MAG_INC = 0x04
MAG_DEC = 0x02
PAR = 0x01

# What :func:`fault_of` answers: 0 for a valid position, else the first fault
# by the protocol's rule (parity, then OCF, COF, LIN, field out of range).
VALID = 0
BAD_PARITY = 1
NOT_READY = 2
CORDIC_OVERFLOW = 3
LINEARITY = 4
FIELD_RANGE = 5

BITS_PER_WORD = 16
TRIPLES_PER_PUSH = 8

# parity of each byte value (1 = odd number of ones), built once
_ODD = bytearray(256)
for _v in range(256):
    _p = 0
    _x = _v
    while _x:
        _p ^= _x & 1
        _x >>= 1
    _ODD[_v] = _p


def parity_ok(word):
    """Whether the 16-bit word holds an even number of ones, PAR included."""
    return (_ODD[word & 0xFF] ^ _ODD[(word >> 8) & 0xFF]) == 0


def count_of(word):
    """The position D9..D0, counts (0..1023)."""
    return (word >> 6) & 0x3FF


def fault_of(word):
    """:data:`VALID`, or the first reason the protocol's rule finds the position invalid."""
    if not parity_ok(word):
        return BAD_PARITY
    if not word & OCF:
        return NOT_READY
    if word & COF:
        return CORDIC_OVERFLOW
    if word & LIN:
        return LINEARITY
    if (word & MAG_INC) and (word & MAG_DEC):
        return FIELD_RANGE
    return VALID


def magnet_warning(word):
    """MagINC or MagDEC alone: the magnet is moving along its axis; a warning only."""
    return bool(word & MAG_INC) != bool(word & MAG_DEC)


def _split_table():
    """For each 12-bit run of four triples: the four bits of each encoder, as three nibbles."""
    table = array("H", bytes(2 * 4096))
    for v in range(4096):
        n0 = 0
        n1 = 0
        n2 = 0
        for k in range(4):
            t = (v >> (9 - 3 * k)) & 7
            n0 = (n0 << 1) | (t & 1)
            n1 = (n1 << 1) | ((t >> 1) & 1)
            n2 = (n2 << 1) | (t >> 2)
        table[v] = n0 | (n1 << 4) | (n2 << 8)
    return table


_SPLIT = _split_table()


def split_words(first, second, words):
    """Three encoder words from the two 24-bit FIFO words of one read.

    Four look-ups of 12 bits each (8 KB of table): no loop, no allocation.

    Parameters
    ----------
    first, second : int
        The FIFO words in the order pushed (bits 15..8 of every encoder, then 7..0).
    words : list of 3 ints
        Filled in place with joint 1's, 2's and 3's word.
    """
    table = _SPLIT
    e = table[first >> 12]
    w0 = e & 15
    w1 = (e >> 4) & 15
    w2 = e >> 8
    e = table[first & 0xFFF]
    w0 = (w0 << 4) | (e & 15)
    w1 = (w1 << 4) | ((e >> 4) & 15)
    w2 = (w2 << 4) | (e >> 8)
    e = table[second >> 12]
    w0 = (w0 << 4) | (e & 15)
    w1 = (w1 << 4) | ((e >> 4) & 15)
    w2 = (w2 << 4) | (e >> 8)
    e = table[second & 0xFFF]
    words[0] = (w0 << 4) | (e & 15)
    words[1] = (w1 << 4) | ((e >> 4) & 15)
    words[2] = (w2 << 4) | (e >> 8)


def interleave(w0, w1, w2):
    """The two 24-bit FIFO words that :func:`split_words` reads back as ``w0, w1, w2``.

    What the PIO program pushes when the three DO lines carry these words;
    the simulated board and the tests build their bit streams with it.
    """
    pushes = [0, 0]
    for i in range(BITS_PER_WORD):
        bit = BITS_PER_WORD - 1 - i
        triple = ((w0 >> bit) & 1) | (((w1 >> bit) & 1) << 1) | (((w2 >> bit) & 1) << 2)
        half = i // TRIPLES_PER_PUSH
        pushes[half] = (pushes[half] << 3) | triple
    return pushes[0], pushes[1]
