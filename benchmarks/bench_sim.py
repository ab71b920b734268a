"""The simulated board's timing on a real pty, against its own fake clock, in this process.

Run: ``python3 benchmarks/bench_sim.py [--seconds S]``.

The tests run the board's engine on a fake clock (``firmware_sim.virtual``),
where its timing is exact by construction; what a real pty and a loaded
machine make of it is measured here, as ratios, never asserted in a test:

- **pacing**: bytes a pyserial reader receives from the pty board in
  ``S`` seconds at 19200 baud (the board allowed 1000 Hz, more than the
  link carries), against the bytes the same board on its fake clock puts
  on the wire in ``S`` board seconds (the exact figure, 1920 bytes/s):
  a ratio of 1.00 is exact pacing; above 1 would be the board outrunning
  the baud rate (only its 8 ms write-ahead may);
- **give-up time**: how long ``BoardDriver.open()`` takes to give up on a
  silent pty (ACK timeout 0.3 s, 2 retries), against the session's rule
  ((1 + retries) x ACK timeout); the rest is the thread's wake-ups and the
  machine's load;
- **fake clock**: board seconds per wall second of the virtual board
  streaming 600 Hz to a host that reads every 10 ms, against the pty board
  (one board second per wall second): how much faster the fault, pacing
  and back-pressure tests run on it.

Prints the load average first: on a shared machine the pty figures move
with it, the fake clock's do not.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import serial
from _bench import add_smoke, print_machine, print_table

from calibrate.errors import BoardTimeout
from daq.board.driver import BoardDriver, LinkSettings
from daq.enc3.codec import Ack, FrameParser, Start, Stop
from firmware_sim.api import BoardSpec
from firmware_sim.board import SimulatedBoard
from firmware_sim.virtual import VirtualBoard

BAUD, MAX_RATE_HZ = 19200, 1000


def pacing_pty(seconds: float) -> tuple[int, float]:
    with SimulatedBoard(BoardSpec(baud=BAUD, max_rate_hz=MAX_RATE_HZ)) as board:
        port = serial.Serial(board.link, BAUD, timeout=0.05)
        try:
            port.write(Start(MAX_RATE_HZ).encode())
            first = b""
            while not first:
                first = port.read(4096)
            t0 = time.monotonic()
            received = 0
            while (elapsed := time.monotonic() - t0) < seconds:
                received += len(port.read(4096))
            port.write(Stop().encode())
        finally:
            port.close()
    return received, elapsed


def pacing_virtual(seconds: float) -> int:
    board = VirtualBoard(BoardSpec(baud=BAUD, max_rate_hz=MAX_RATE_HZ)).start()
    board.write(Start(MAX_RATE_HZ).encode())
    parser = FrameParser()
    while not any(isinstance(f, Ack) for f in parser.feed(board.read())):
        board.advance(0.001)
    t0, received = board.now, 0
    while board.now - t0 < seconds:
        board.advance(0.01)
        received += len(board.read())
    return received


def give_up_s(ack_s: float = 0.3, retries: int = 2) -> float:
    master, slave = os.openpty()
    try:
        t0 = time.monotonic()
        try:
            BoardDriver(os.ttyname(slave), link=LinkSettings(ack_timeout_s=ack_s, retries=retries)).open()
        except BoardTimeout:
            pass
        return time.monotonic() - t0
    finally:
        os.close(master)
        os.close(slave)


def fake_clock_speed(board_seconds: float) -> float:
    board = VirtualBoard(BoardSpec(seed=1)).start()
    board.write(Start(600).encode())
    t0 = time.perf_counter()
    end = board.now + board_seconds
    while board.now < end:
        board.advance(0.01)
        board.read()
    return board_seconds / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=2.0, help="length of each pacing run (default 2)")
    add_smoke(ap)
    args = ap.parse_args(argv)
    ack_s, board_s = (0.3, 10.0) if not args.smoke else (0.05, 0.5)
    if args.smoke:
        args.seconds = 0.2
    print_machine()
    exact = pacing_virtual(args.seconds)
    got, elapsed = pacing_pty(args.seconds)
    rule = 3 * ack_s
    took = give_up_s(ack_s)
    speed = fake_clock_speed(board_s)
    print_table(["figure", "measured", "reference", "ratio"], [
        [f"pacing at {BAUD} baud, bytes/s", f"pty {got / elapsed:.0f}",
         f"fake clock {exact / args.seconds:.0f} (baud/10 = {BAUD // 10})", f"{got / elapsed / (exact / args.seconds):.3f}"],
        ["driver's give-up on a silent port, s", f"{took:.2f}", f"the rule: {rule:.2f}", f"{took / rule:.2f}"],
        ["board seconds per wall second streaming 600 Hz", f"fake clock {speed:.0f}", "pty board 1", f"{speed:.0f}"],
    ])
    return 0


if __name__ == "__main__":
    sys.exit(main())
