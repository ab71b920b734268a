"""The firmware's hardware layer (board.py, ssi.py's bit-banged reader) on CPython, over stand-ins.

Not the chip: stand-ins for MicroPython's ``machine``, ``micropython``,
``rp2``, ``select``, ``time`` and ``sys.stdin``/``sys.stdout``, on one fake
microsecond clock that ``machine.idle()`` advances, firing the timer the
board set.  What this checks is the layer's own logic: the main loop hands
the host's bytes to the core, sets the timer to START's rate, latches once a
timer count with the clock's ticks, writes frames only while USB can take
them (a host that stops reading makes the core overrun, the loop never
blocks), feeds the watchdog every turn, maps the reset cause to BOOT's
reason, leaves for the REPL on CR Ctrl-C outside a frame with the watchdog
still fed; and that the bit-banged reader clocks three AS5040s in the
datasheet's order (a first fall latches, each rise shifts out a bit).
"""

from __future__ import annotations

import itertools
import sys
import types
from collections import deque
from dataclasses import dataclass, field

import pytest
from support import FakeClock

from daq.enc3.codec import Ack, AckStatus, Boot, BootReason, FrameParser, FrameType, Info, Sample
from firmware_sim import firmware_core

TICKS = 1 << 30
WORDS = (0x8020, 0x0021, 0xFFE1)


@dataclass
class Host:
    """The host's side of USB CDC: bytes it sends at given times, and whether it reads."""

    clock: FakeClock
    to_board: deque[tuple[int, int]] = field(default_factory=deque)  # (at_us, byte)
    from_board: bytearray = field(default_factory=bytearray)
    reading: bool = True

    def send(self, at_us: int, data: bytes) -> None:
        self.to_board.extend((at_us, b) for b in data)

    def readable(self) -> bool:
        return bool(self.to_board) and self.to_board[0][0] <= self.clock.us


class StdIn:
    def __init__(self, host: Host) -> None:
        self.buffer = self
        self._host = host

    def readinto(self, buf) -> int:
        _, b = self._host.to_board.popleft()
        buf[0] = b
        return 1


class StdOut:
    def __init__(self, host: Host) -> None:
        self.buffer = self
        self._host = host

    def write(self, data) -> int:
        self._host.from_board += bytes(data)
        return len(data)


class Poll:
    def __init__(self, host: Host) -> None:
        self._host, self._streams = host, []

    def register(self, stream, _flags) -> None:
        self._streams.append(stream)

    def poll(self, _timeout_ms: int = -1):
        out = []
        for s in self._streams:
            if (isinstance(s, StdIn) and self._host.readable()) or (isinstance(s, StdOut) and self._host.reading):
                out.append((s, 1))
        return out


class Machine(types.ModuleType):
    """``machine`` on the fake clock: Timer, WDT, Pin, idle, the reset cause, the unique id."""

    WDT_RESET = 3
    PWRON_RESET = 1

    def __init__(self, clock: FakeClock, bus: Bus | None = None) -> None:
        super().__init__("machine")
        self.clock, self.bus = clock, bus
        self.timers: list[Timer] = []
        self.wdt_feeds = 0
        self.wdt_timeout_ms: int | None = None
        self.led: list[int] = []
        machine = self

        class Timer:
            PERIODIC = 1

            def __init__(self, _id: int) -> None:
                self.period_us = 0
                self.callback = None
                self.next_us = 0
                machine.timers.append(self)

            def init(self, freq=None, period=None, mode=None, callback=None):
                self.period_us = round(1e6 / freq) if freq else period * 1000
                self.callback, self.next_us = callback, machine.clock.us + self.period_us

            def deinit(self):
                self.callback = None

        class WDT:
            def __init__(self, timeout: int) -> None:
                machine.wdt_timeout_ms = timeout

            def feed(self) -> None:
                machine.wdt_feeds += 1

        class Pin:
            OUT, IN, PULL_UP = 1, 0, 1

            def __init__(self, pin: int, mode=None, pull=None, value=None) -> None:
                self.pin = pin
                if value is not None:
                    self.value(value)

            def value(self, v=None):
                if v is None:
                    return machine.bus.level(self.pin) if machine.bus else 0
                if self.pin == 25:
                    machine.led.append(v)
                elif machine.bus:
                    machine.bus.drive(self.pin, v)
                return None

        self.Timer, self.WDT, self.Pin = Timer, WDT, Pin

    def unique_id(self) -> bytes:
        return bytes.fromhex("e6613852d34f2a21")

    def reset_cause(self) -> int:
        return self.WDT_RESET

    def disable_irq(self) -> int:
        return 0

    def enable_irq(self, _state: int) -> None:
        pass

    def idle(self) -> None:
        """A millisecond passes; the timers due fire."""
        self.clock.advance(1e-3)
        for t in self.timers:
            while t.callback is not None and t.next_us <= self.clock.us:
                t.next_us += t.period_us
                t.callback(t)


@dataclass
class Bus:
    """Three AS5040s on CSn GP2, CLK GP3, DO GP4..GP6, driven pin by pin."""

    words: tuple[int, int, int]
    csn: int = 1
    clk: int = 1
    latched: bool = False
    bit: int = -1

    def drive(self, pin: int, v: int) -> None:
        if pin == 2:
            if v == 0 and self.csn == 1:
                self.latched, self.bit = False, -1
            self.csn = v
        elif pin == 3:
            if self.csn == 0 and self.clk == 1 and v == 0 and not self.latched:
                self.latched = True           # the first fall latches
            elif self.csn == 0 and self.clk == 0 and v == 1 and self.latched:
                self.bit += 1                 # each rise shifts out the next bit
            self.clk = v

    def level(self, pin: int) -> int:
        if self.csn or self.bit < 0:
            return 1
        return (self.words[pin - 4] >> (15 - self.bit)) & 1


class Reader:
    def __init__(self, words) -> None:
        self.raw = firmware_core.load("as5040").interleave(*words)

    def read(self, raw) -> bool:
        raw[0], raw[1] = self.raw
        return True


def _frame(ftype: int, payload: bytes = b"") -> bytes:
    from daq.enc3.codec import encode_frame

    return encode_frame(ftype, payload)


@pytest.fixture
def layer(monkeypatch):
    """board.py and ssi.py loaded over the stand-ins, with a clock, a host and a bus of their own."""
    clock = FakeClock((TICKS - 30_000) / 1e6)  # the tick counter wraps during the run
    host = Host(clock)
    bus = Bus(WORDS)
    machine = Machine(clock, bus)
    calls: list[int] = []
    micropython = types.ModuleType("micropython")
    micropython.kbd_intr = calls.append
    rp2 = types.ModuleType("rp2")
    rp2.PIO = types.SimpleNamespace(OUT_HIGH=3, SHIFT_LEFT=0)
    rp2.asm_pio = lambda **_kw: (lambda fn: fn)

    def no_state_machine(*_a, **_kw):
        raise ValueError("no state machine free")

    rp2.StateMachine = no_state_machine
    for name, module in (("machine", machine), ("micropython", micropython), ("rp2", rp2)):
        monkeypatch.setitem(sys.modules, name, module)
    for name in ("ssi", "board"):
        monkeypatch.delitem(sys.modules, name, raising=False)
    ssi = firmware_core.load("ssi")
    board = firmware_core.load("board")
    fake_time = types.SimpleNamespace(
        ticks_us=lambda: clock.us % TICKS, ticks_ms=lambda: (clock.us // 1000) % TICKS,
        ticks_diff=lambda a, b: ((a - b + TICKS // 2) % TICKS) - TICKS // 2)
    monkeypatch.setattr(board, "time", fake_time)
    monkeypatch.setattr(ssi, "time", fake_time)
    monkeypatch.setattr(board, "sys", types.SimpleNamespace(stdin=StdIn(host), stdout=StdOut(host)))
    monkeypatch.setattr(board, "select", types.SimpleNamespace(poll=lambda: Poll(host), POLLIN=1, POLLOUT=4))
    yield types.SimpleNamespace(board=board, ssi=ssi, machine=machine, host=host, clock=clock, kbd=calls)
    for name in ("ssi", "board"):
        sys.modules.pop(name, None)


def test_the_main_loop_serves_the_protocol_on_the_timer_and_leaves_for_the_repl(layer):
    host, t0 = layer.host, layer.clock.us
    host.send(t0 + 1000, _frame(FrameType.IDENT))
    host.send(t0 + 3000, _frame(FrameType.START, (100).to_bytes(2, "little")))
    host.send(t0 + 55_500, _frame(FrameType.STOP))
    host.send(t0 + 80_000, b"\r\x03")
    board = layer.board.Board(Reader(WORDS))
    keeper = board.run()
    frames = FrameParser().feed(bytes(host.from_board))
    assert frames[0] == Boot(BootReason.WATCHDOG)                      # machine.reset_cause()
    assert frames[1] == Info(1, 1, 0, 3, 10, "D34F2A21", 500)           # serial from the unique id
    assert frames[2] == Ack(FrameType.START, AckStatus.OK) and frames[-1] == Ack(FrameType.STOP, AckStatus.OK)
    samples = [f for f in frames if isinstance(f, Sample)]
    assert len(samples) == 5 and all(s.streamed and not s.overrun and s.words == WORDS for s in samples)
    assert [s.seq for s in samples] == list(range(5))
    assert {b.t_us - a.t_us for a, b in itertools.pairwise(samples)} == {10_000}  # across the 2**30 wrap
    assert layer.kbd == [-1, 3]                                          # Ctrl-C off while serving
    assert layer.machine.wdt_timeout_ms == 2000 and layer.machine.wdt_feeds >= 80
    feeds = layer.machine.wdt_feeds
    keeper.callback(keeper)                                              # the REPL's watchdog keeper
    assert layer.machine.wdt_feeds == feeds + 1 and keeper.period_us == 500_000
    assert layer.machine.timers[0].callback is None                      # pacing stopped with STOP


def test_a_host_that_stops_reading_never_blocks_the_loop_and_sees_overrun(layer):
    host, t0 = layer.host, layer.clock.us
    host.send(t0 + 1000, _frame(FrameType.START, (500).to_bytes(2, "little")))
    host.send(t0 + 400_000, b"\r\x03")
    board = layer.board.Board(Reader(WORDS))
    original_idle = layer.machine.idle

    def idle() -> None:
        original_idle()
        host.reading = not (t0 + 50_000 <= layer.clock.us < t0 + 250_000)

    layer.machine.idle = idle
    board.run()
    samples = [f for f in FrameParser().feed(bytes(host.from_board)) if isinstance(f, Sample)]
    flagged = [s for s in samples if s.overrun]
    assert len(flagged) == 1 and board.core.dropped > 0
    before = samples[samples.index(flagged[0]) - 1]
    assert flagged[0].seq == before.seq + board.core.dropped + 1           # the gap is the drops
    assert len(samples) + board.core.dropped == samples[-1].seq + 1        # every seq accounted for
    assert layer.machine.led and set(layer.machine.led) <= {0, 1}


def test_without_a_state_machine_the_bit_banged_reader_clocks_the_three_encoders(layer):
    reader = layer.board.make_reader()
    assert isinstance(reader, layer.ssi.BitBangReader)
    raw = [0, 0]
    for words in (WORDS, (0x4B27, 0x0140, 0x1370)):
        layer.machine.bus.words = words
        assert reader.read(raw)
        split = [0, 0, 0]
        firmware_core.load("as5040").split_words(raw[0], raw[1], split)
        assert tuple(split) == words
        assert layer.machine.bus.csn == 1 and layer.machine.bus.clk == 1  # idle high after the read
