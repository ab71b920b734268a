"""The ENC3 firmware's hardware layer on an RP2040 (MicroPython): pins, timer, watchdog, USB.

Everything the protocol decides is in ``enc3core`` (hardware-free); this
module only moves bytes and time to it:

- the host's bytes from USB CDC (``sys.stdin``, polled, Ctrl-C disabled so a
  0x03 inside a frame is data) into :meth:`Enc3Core.feed`;
- a hardware timer at the START rate: its interrupt only counts, and the
  main loop latches one SAMPLE per count (:meth:`Enc3Core.tick`);
- the encoders through ``ssi.PioReader`` (or ``ssi.BitBangReader`` when
  the PIO state machine cannot be had), with ``time.ticks_us()`` at the latch;
- the transmit queue to USB CDC a frame at a time, each written straight
  from its slot, only while the USB endpoint can take more (a host that
  stops reading fills the queue and the core overruns, never the loop blocking);
- a watchdog fed once a turn (:data:`WDT_TIMEOUT_MS`); BOOT's reason comes
  from ``machine.reset_cause()``;
- the LED on GP25 toggles every 64 samples while streaming.

Leaving the protocol for the REPL (``armcal firmware install`` through
mpremote): a CR then Ctrl-C (``\\r\\x03``) received outside any frame stops
the loop; a soft timer keeps feeding the watchdog while the REPL runs, and
the next reset boots the firmware again.  The hot path (a timer count, a
latch, a frame, a USB write) allocates nothing: buffers, views and bound
methods are made once here.
"""

import select
import sys
import time

import enc3core
import machine
import micropython
import ssi

LED_PIN = 25
WDT_TIMEOUT_MS = 2000
RX_IDLE_MS = 50
MAX_RX_PER_TURN = 16


def boot_reason():
    """BOOT's reason from the chip's reset cause (the constants this port defines)."""
    cause = machine.reset_cause()
    if cause == getattr(machine, "WDT_RESET", -1):
        return enc3core.BOOT_WATCHDOG
    if cause == getattr(machine, "BROWNOUT_RESET", -2):
        return enc3core.BOOT_BROWN_OUT
    return enc3core.BOOT_POWER_ON


def make_reader():
    """The PIO reader, or the bit-banged one when no state machine can be had."""
    try:
        return ssi.PioReader()
    except (OSError, ValueError):
        return ssi.BitBangReader()


class Board:
    """One ENC3 board: the core, its reader, its timer and its USB link."""

    def __init__(self, reader):
        self._reader = reader
        serial = enc3core.serial_from_uid(machine.unique_id())
        self.core = enc3core.Enc3Core(serial, boot_reason(), self._latch,
                                      first_ticks=time.ticks_us())
        self._due = 0
        self._rate = 0
        self._timer = machine.Timer(-1)
        self._on_timer_cb = self._on_timer
        self._byte = bytearray(1)
        self._rx_poll = select.poll()
        self._rx_poll.register(sys.stdin, select.POLLIN)
        self._tx_poll = select.poll()
        self._tx_poll.register(sys.stdout, select.POLLOUT)
        self._led = machine.Pin(LED_PIN, machine.Pin.OUT, value=0)
        self._last_rx_ms = time.ticks_ms()
        self._cr_outside = False

    def _latch(self, raw):
        ticks = time.ticks_us()
        if not self._reader.read(raw):  # no answer: all-zero words, OCF 0 (not ready)
            raw[0] = 0
            raw[1] = 0
        return ticks

    def _on_timer(self, _timer):
        self._due += 1

    def _pace(self):
        rate = self.core.rate_hz
        if rate == self._rate:
            return
        self._rate = rate
        if rate:
            self._timer.init(freq=rate, mode=machine.Timer.PERIODIC, callback=self._on_timer_cb)
        else:
            self._timer.deinit()
            self._due = 0

    def _receive(self):
        """The host's bytes, one at a time; False when the host asked for the REPL."""
        core = self.core
        for _ in range(MAX_RX_PER_TURN):
            if not self._rx_poll.poll(0):
                break
            sys.stdin.buffer.readinto(self._byte)
            b = self._byte[0]
            self._last_rx_ms = time.ticks_ms()
            if self._cr_outside and b == 0x03:
                return False
            self._cr_outside = b == 0x0D and not core.receiving()
            core.feed(self._byte)
        if core.receiving() and time.ticks_diff(time.ticks_ms(), self._last_rx_ms) > RX_IDLE_MS:
            core.rx_idle()
        return True

    def _latch_due(self):
        core = self.core
        while self._due:
            state = machine.disable_irq()
            self._due -= 1
            machine.enable_irq(state)
            core.tick()
        if self._rate:
            self._led.value((core.seq >> 6) & 1)

    def _send(self):
        core = self.core
        while core.pending() and self._tx_poll.poll(0):
            n = sys.stdout.buffer.write(core.head())
            core.pop(-1 if n is None else n)

    def run(self):
        """The main loop, until the host asks for the REPL."""
        wdt = machine.WDT(timeout=WDT_TIMEOUT_MS)
        micropython.kbd_intr(-1)
        try:
            while self._receive():
                wdt.feed()
                self._pace()
                self._latch_due()
                self._send()
                machine.idle()
        finally:
            micropython.kbd_intr(3)
            self._timer.deinit()
            self._led.value(0)
        keeper = machine.Timer(-1)
        keeper.init(period=WDT_TIMEOUT_MS // 4, mode=machine.Timer.PERIODIC,
                    callback=lambda _t: wdt.feed())
        return keeper


def main():
    """Run the board (``main.py`` calls this at every boot)."""
    return Board(make_reader()).run()
