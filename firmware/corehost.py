"""The firmware's core driven by text lines: how a PC runs it as the simulated board's firmware.

Hardware-free and MicroPython-compatible, like the core it drives: the
simulated board (``firmware_sim/firmware_engine.py``) calls :func:`handle`
in-process on CPython, or sends the same lines to MicroPython under Node
(``wasm/runner.mjs serve``), so both run the very same code.  One request a
line, one answer a line::

    P room ticks raw0 raw1 reason,serial_hex,clock_start_us,first_seq
                                  reset: a new core, which queues BOOT(reason)
    F room ticks raw0 raw1 HEX    bytes from the host (a READ latches raw0, raw1 at ticks)
    T room ticks raw0 raw1 -      the pacing timer fired: the encoders read raw0, raw1 at ticks
    T room ticks raw0 raw1 T1,T2,...
                                  it fired again at ticks T1, T2, ... (a board catching up on
                                  what its timer counted while its loop was held up)
    I room ticks raw0 raw1 -      the host went quiet mid-frame
    N room ticks raw0 raw1 -      nothing but the bytes due

    answer: rate_hz pending dropped HEX
                                  (HEX: up to ``room`` bytes for the host, '-' for none;
                                  dropped: streamed samples the core dropped since reset)

``ticks`` is the board's microsecond counter, wrapping at 2**30 as
MicroPython's ``time.ticks_us()`` does; ``raw0, raw1`` are the two 24-bit
FIFO words of the three encoders' bit triples (``as5040.interleave``).
"""

import enc3core

_now = [0, 0, 0]  # ticks, raw0, raw1 of the request being handled
_core = [None]
_out = bytearray(4096)


def _latch(raw):
    raw[0] = _now[1]
    raw[1] = _now[2]
    return _now[0]


def _power_on(arg):
    reason, serial_hex, clock_start, first_seq = arg.split(",")
    core = enc3core.Enc3Core(bytes.fromhex(serial_hex), int(reason), _latch,
                             first_ticks=_now[0], clock_start_us=int(clock_start))
    core.seq = int(first_seq) & 0xFFFF
    _core[0] = core


def handle(line):
    """Carry out one request line; return its answer line (without the newline)."""
    op, room, ticks, raw0, raw1, arg = line.split()
    _now[0] = int(ticks)
    _now[1] = int(raw0)
    _now[2] = int(raw1)
    if op == "P":
        _power_on(arg)
    core = _core[0]
    if core is None:
        raise ValueError("no core yet: the first request must be P")
    if op == "F":
        core.feed(bytes.fromhex(arg))
    elif op == "T":
        core.tick()
        if arg != "-":
            for later in arg.split(","):
                _now[0] = int(later)
                core.tick()
    elif op == "I":
        core.rx_idle()
    room = int(room)
    if room > len(_out):
        room = len(_out)
    n = core.take(memoryview(_out)[:room])
    text = bytes(_out[:n]).hex() if n else "-"
    return f"{core.rate_hz} {core.pending()} {core.dropped} {text}"
