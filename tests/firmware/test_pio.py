"""The SSI PIO program (firmware/ssi.py) in rp2040-pio-emulator, against three simulated AS5040s.

The program is taken from ``ssi.py`` itself: its ``@rp2.asm_pio`` function
runs under a stand-in for MicroPython's ``rp2`` that writes each call as a
line of pioasm, which ``adafruit-circuitpython-pioasm`` assembles.  The
emulator has no IN base, so the pins are renamed here: the three DO lines
are emulator pins 0..2 (GP4..GP6 on the board) and CSn, CLK the side-set
pins 8, 9 (GP2, GP3).  Each simulated encoder follows the datasheet's SSI
timing: the first CLK fall after CSn falls latches its word, each rise
shifts out the next bit, valid only ``t_DOvalid`` = 375 ns later (before
that the model drives the wrong level, so a sample taken too early fails).
"""

from __future__ import annotations

import importlib.util
import itertools
import sys
import types
from collections import deque
from dataclasses import dataclass, field

import pytest

from firmware_sim import firmware_core

T_DO_VALID_NS = 375
T_CLKFE_NS = 500
T_CLK_HALF_NS = 500
T_CSN_NS = 500
CSN, CLK = 8, 9


class _Instr:
    def __init__(self, text: str, lines: list[_Instr]) -> None:
        self.text = text
        lines.append(self)

    def side(self, value: int) -> _Instr:
        self.text += f" side {value}"
        return self

    def __getitem__(self, delay: int) -> _Instr:
        self.text += f" [{delay}]"
        return self


def _fake_rp2(programs: dict[str, tuple[str, dict]]) -> types.ModuleType:
    """``rp2`` as far as ``@rp2.asm_pio`` goes: each program becomes pioasm text."""
    rp2 = types.ModuleType("rp2")
    rp2.PIO = types.SimpleNamespace(OUT_HIGH=3, OUT_LOW=2, IN_HIGH=1, IN_LOW=0, SHIFT_LEFT=0, SHIFT_RIGHT=1)

    def asm_pio(**config):
        def assemble(fn):
            lines: list[_Instr] = []
            dsl = {
                "wrap_target": lambda: _Instr(".wrap_target", lines),
                "wrap": lambda: _Instr(".wrap", lines),
                "label": lambda name: _Instr(f"{name}:", lines),
                "pull": lambda mode: _Instr(f"pull {mode}", lines),
                "nop": lambda: _Instr("nop", lines),
                "set": lambda dest, value: _Instr(f"set {dest}, {value}", lines),
                "in_": lambda src, n: _Instr(f"in {src}, {n}", lines),
                "jmp": lambda cond, target: _Instr(f"jmp {cond} {target}", lines),
                "block": "block", "x": "x", "pins": "pins", "x_dec": "x--",
            }
            saved = {k: fn.__globals__.get(k, dsl) for k in dsl}
            fn.__globals__.update(dsl)
            try:
                fn()
            finally:
                for k, v in saved.items():
                    if v is dsl:
                        del fn.__globals__[k]
                    else:
                        fn.__globals__[k] = v
            side = len(config.get("sideset_init", ()))
            text = f".program {fn.__name__}\n.side_set {side}\n" + "\n".join(i.text for i in lines)
            programs[fn.__name__] = (text, config)
            return fn
        return assemble

    rp2.asm_pio = asm_pio
    rp2.StateMachine = object
    return rp2


@pytest.fixture(scope="module")
def program():
    programs: dict[str, tuple[str, dict]] = {}
    fakes = {"rp2": _fake_rp2(programs), "machine": types.ModuleType("machine")}
    saved = {k: sys.modules.get(k) for k in fakes}
    sys.modules.update(fakes)
    try:
        spec = importlib.util.spec_from_file_location("armcal_fw_ssi", firmware_core.firmware_dir() / "ssi.py")
        assert spec is not None and spec.loader is not None
        ssi = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(ssi)
    finally:
        for k, v in saved.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v
    import adafruit_pioasm

    text, config = programs["as5040_ssi"]
    return ssi, adafruit_pioasm.Program(text), config


@dataclass
class Encoders:
    """Three AS5040s on shared CSn/CLK, one DO line each, on the emulator's clock."""

    reads: deque[tuple[int, int, int]]
    ns_per_cycle: float
    edges: list[tuple[float, str, int]] = field(default_factory=list)
    samples_ns: list[float] = field(default_factory=list)
    _last: tuple[int, int] = (1, 1)
    _last_clock: int = 0
    _word: tuple[int, int, int] | None = None
    _bit: int = -1
    _rise_ns: float = 0.0
    _latched: bool = False

    def __call__(self, state) -> int:
        now_ns = state.clock * self.ns_per_cycle
        pins = ((state.pin_values >> CSN) & 1, (state.pin_values >> CLK) & 1)
        edge_ns = self._last_clock * self.ns_per_cycle  # the instruction before this one set them
        if pins[0] != self._last[0]:
            self.edges.append((edge_ns, "csn", pins[0]))
            if pins[0] == 0:
                self._latched, self._bit = False, -1
        if pins[1] != self._last[1]:
            self.edges.append((edge_ns, "clk", pins[1]))
            if pins[0] == 0 and pins[1] == 0 and not self._latched:
                self._latched, self._word = True, self.reads.popleft()
            elif pins[0] == 0 and pins[1] == 1 and self._latched:
                self._bit += 1
                self._rise_ns = edge_ns
        self._last, self._last_clock = pins, state.clock
        if pins[0] == 1 or self._word is None or self._bit < 0:
            return 0b111  # CSn high: DO tri-stated, pulled up; after CSn falls: logic high
        shift = 15 - self._bit
        level = 0
        for j, w in enumerate(self._word):
            bit = (w >> shift) & 1
            if now_ns - self._rise_ns < T_DO_VALID_NS:
                bit ^= 1  # not valid yet: the wrong level
            level |= bit << j
        return level


def _run(program, encoders: Encoders):
    """Run the program until it has served every read the encoders hold; the FIFO's words back."""
    from pioemu import State, emulate

    _ssi, assembled, config = program
    kwargs = assembled.pio_kwargs
    n_reads = len(encoders.reads)

    def source(state):
        return encoders(state)

    source.__annotations__ = {"state": State}  # the emulator passes the whole state to an annotated source
    start = State(pin_directions=(1 << CSN) | (1 << CLK), pin_values=(1 << CSN) | (1 << CLK) | 0b111,
                  transmit_fifo=deque([0] * n_reads))
    steps = deque(emulate(
        assembled.assembled, input_source=source, initial_state=start,
        stop_when=lambda _op, s: s.clock > 200 * n_reads,
        auto_push=config["autopush"], push_threshold=config["push_thresh"], shift_isr_right=False,
        side_set_base=CSN, side_set_count=kwargs["sideset_pin_count"],
        wrap_target=kwargs.get("wrap_target", 0), wrap_top=kwargs.get("wrap", len(assembled.assembled) - 1),
    ), maxlen=1)
    return list(steps[0][1].receive_fifo)


# two reads: the RX FIFO holds four words, and nothing drains it here
WORDS = [(0x8020, 0x0021, 0xFFE1), (0x4B27, 0x0140, 0x1370)]


@pytest.fixture(scope="module")
def run(program):
    ssi = program[0]
    encoders = Encoders(deque(WORDS), 1e9 / ssi.PIO_FREQ_HZ)
    return ssi, _run(program, encoders), encoders


def test_the_words_pushed_are_the_words_the_encoders_sent(run):
    _ssi, fifo, _ = run
    as5040 = firmware_core.load("as5040")
    assert len(fifo) == 2 * len(WORDS)
    for i, sent in enumerate(WORDS):
        words = [0, 0, 0]
        as5040.split_words(fifo[2 * i], fifo[2 * i + 1], words)
        assert tuple(words) == sent
        assert (fifo[2 * i], fifo[2 * i + 1]) == as5040.interleave(*sent)


def test_the_waveform_keeps_the_datasheets_ssi_timing(run):
    ssi, _, enc = run
    edges = enc.edges
    csn_falls = [t for t, pin, v in edges if pin == "csn" and v == 0]
    csn_rises = [t for t, pin, v in edges if pin == "csn" and v == 1]
    assert len(csn_falls) == len(WORDS) == len(csn_rises)
    for fall, rise in zip(csn_falls, csn_rises):
        clk = [(t, v) for t, pin, v in edges if pin == "clk" and fall <= t < rise]  # CLK rises with CSn at the end
        assert clk[0][1] == 0 and clk[0][0] - fall >= T_CLKFE_NS       # CSn to the first CLK fall
        assert sum(1 for _, v in clk if v == 1) == 16                     # 16 bits, parity the 16th
        halves = [b[0] - a[0] for a, b in itertools.pairwise(clk)]
        assert min(halves) >= T_CLK_HALF_NS                               # so the clock is <= 1 MHz
        period_ns = halves[1] + halves[2]
        assert 1e9 / period_ns == ssi.SSI_CLOCK_HZ <= 1_000_000
    gaps = [f - r for r, f in zip(csn_rises, csn_falls[1:])]
    assert min(gaps) >= max(T_CSN_NS, ssi.HOLD_US * 1000)                 # CSn high between reads


def test_a_sample_taken_before_do_is_valid_comes_back_wrong(program):
    """The encoder model is strict: the same program clocked 4x faster samples DO 125 ns after the rise."""
    sent = (0xAAAA, 0x5555, 0x0F0F)
    encoders = Encoders(deque([sent]), 125.0)
    fifo = _run(program, encoders)
    words = [0, 0, 0]
    firmware_core.load("as5040").split_words(fifo[0], fifo[1], words)
    assert tuple(words) != sent


def test_one_read_fits_far_inside_a_sample_period(run):
    """CSn low to CSn high for the three encoders (34 us at 500 kHz), and request to request with the hold."""
    ssi, _, enc = run
    falls = [t for t, pin, v in enc.edges if pin == "csn" and v == 0]
    rises = [t for t, pin, v in enc.edges if pin == "csn" and v == 1]
    read_ns = rises[0] - falls[0]
    assert read_ns == (2 + 2 + 16 * 4) * 1e9 / ssi.PIO_FREQ_HZ      # t_CLKFE, first fall, 16 bits
    assert falls[1] - falls[0] < 1e9 / 500 / 10                     # under a tenth of a 500 Hz period
