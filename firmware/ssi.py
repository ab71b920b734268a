"""The SSI read of three AS5040s on an RP2040: a PIO program, and a bit-banged fallback.

Wiring (docs/firmware.md): the three encoders share CSn on GP2 and CLK on
GP3; their DO lines are GP4 (joint 1), GP5 (joint 2) and GP6 (joint 3).
Both readers fill ``raw`` with the two 24-bit words of bit triples that
``as5040.split_words`` takes apart, so the rest of the firmware cannot tell
them apart.

Timing, from the AS5040 datasheet's SSI table, with the state machine at
:data:`PIO_FREQ_HZ` (one cycle = 500 ns):

    t_CLKFE   CSn low to the first CLK fall   >= 500 ns   here 1 us (2 cycles)
    T_CLK/2   each CLK half period            >= 500 ns   here 1 us (2 cycles): 500 kHz
    t_DOvalid CLK rise to DO valid            <= 375 ns   sampled 500 ns after the rise
    t_CSn     CSn high between two reads      >= 500 ns   here >= 22 us (the monoflop hold)

The first CLK fall latches the position; each of the 16 rises then shifts
out one bit, D9 first, the 16th being the even parity.  After the last bit
CSn stays high for :data:`HOLD_US` before the program accepts the next
request, longer than any SSI monoflop time, so a read never starts on an
encoder that has not refreshed its output register.
"""

import time

import machine
import rp2

TYPE_CHECKING = False
if TYPE_CHECKING:  # the PIO assembler's names, which rp2.asm_pio puts in scope at assembly
    from rp2.asm_pio import *  # noqa: F403

CSN_PIN = 2
CLK_PIN = 3
DO_FIRST_PIN = 4
N_DO = 3
PIO_FREQ_HZ = 2_000_000
SSI_CLOCK_HZ = PIO_FREQ_HZ // 4
HOLD_US = 22
READ_TIMEOUT_US = 500


@rp2.asm_pio(
    sideset_init=[rp2.PIO.OUT_HIGH, rp2.PIO.OUT_HIGH],
    in_shiftdir=rp2.PIO.SHIFT_LEFT,
    autopush=True,
    push_thresh=24,
)
def as5040_ssi():
    # side-set bit 0 = CSn (GP2), bit 1 = CLK (GP3); one cycle = 500 ns
    wrap_target()
    pull(block).side(0b11)              # idle, CSn and CLK high: wait for a read request
    set(x, 15).side(0b10)[1]            # CSn falls; CLK high 2 cycles more (t_CLKFE)
    nop().side(0b00)[1]                 # first CLK fall: the encoders latch their position
    label("bit")
    nop().side(0b10)                    # CLK rises: each encoder shifts out its next bit
    in_(pins, 3).side(0b10)             # the three DO lines, one cycle after the rise
    jmp(x_dec, "bit").side(0b00)[1]     # CLK falls for 2 cycles; 16 bits in all
    set(x, 9).side(0b11)[3]             # CSn rises: hold it high (t_CSn, monoflop)
    label("hold")
    jmp(x_dec, "hold").side(0b11)[3]
    wrap()


class PioReader:
    """The three encoders read by a PIO state machine: one request, two FIFO words back."""

    def __init__(self, sm_id=0):
        self._sm = rp2.StateMachine(
            sm_id, as5040_ssi, freq=PIO_FREQ_HZ,
            sideset_base=machine.Pin(CSN_PIN), in_base=machine.Pin(DO_FIRST_PIN),
        )
        for pin in range(DO_FIRST_PIN, DO_FIRST_PIN + N_DO):
            machine.Pin(pin, machine.Pin.IN, machine.Pin.PULL_UP)
        self._sm.active(1)

    def read(self, raw):
        """Start one read and wait for its two FIFO words (34 us); False on a timeout."""
        sm = self._sm
        sm.put(0)
        start = time.ticks_us()
        while sm.rx_fifo() < 2:
            if time.ticks_diff(time.ticks_us(), start) > READ_TIMEOUT_US:
                return False
        raw[0] = sm.get()
        raw[1] = sm.get()
        return True


class BitBangReader:
    """The same read with the CPU toggling the pins: for a board whose PIO blocks are taken.

    Slower (about 60 us a bit in bytecode, far under the 1 MHz limit) but
    the same waveform in order: CSn low, a first CLK fall, 16 rises each
    followed by a sample of the three DO lines, CSn high.
    """

    def __init__(self):
        self._csn = machine.Pin(CSN_PIN, machine.Pin.OUT, value=1)
        self._clk = machine.Pin(CLK_PIN, machine.Pin.OUT, value=1)
        self._do = [machine.Pin(p, machine.Pin.IN, machine.Pin.PULL_UP)
                    for p in range(DO_FIRST_PIN, DO_FIRST_PIN + N_DO)]

    def read(self, raw):
        """Clock out one word from each encoder into ``raw``; always True."""
        csn = self._csn
        clk = self._clk
        d0 = self._do[0]
        d1 = self._do[1]
        d2 = self._do[2]
        csn.value(0)
        clk.value(0)
        first = 0
        second = 0
        for i in range(16):
            clk.value(1)
            triple = d0.value() | (d1.value() << 1) | (d2.value() << 2)
            clk.value(0)
            if i < 8:
                first = (first << 3) | triple
            else:
                second = (second << 3) | triple
        clk.value(1)
        csn.value(1)
        raw[0] = first
        raw[1] = second
        return True
