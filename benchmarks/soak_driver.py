"""Soak the driver against the simulated board with faults on.

Run: ``python3 benchmarks/soak_driver.py [--seconds 60] [--rate 1000] [--baud 230400]``
(about a minute; not part of the test suite).

The simulated board streams at ``--rate`` Hz with random per-frame faults
(bit flips, dropped bytes, garbage, lost ACKs, encoder status errors,
overruns, resets with BOOT, count jitter) plus one unplug and one stall on a
schedule.  At the end the driver's deliveries are compared with the board's
ground truth (``board.sent``): every intact streamed SAMPLE must have been
delivered, in order, and nothing else.  Prints the figures; exits 0 when
the delivery is exact, 1 otherwise.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import itertools

from _bench import add_smoke, print_machine, print_table

from daq.board.driver import BoardDriver, LinkSettings
from firmware_sim.api import BoardSpec
from firmware_sim.board import Fault, SimulatedBoard

DEFAULT_FAULTS = {
    "bit_flip": 0.002,
    "drop_bytes": 0.001,
    "garbage": 0.002,
    "lose_ack": 0.05,
    "encoder_status": 0.001,
    "overrun": 0.0005,
    "reset": 0.0002,
}


def expected_gaps(intact_seqs: list[int]) -> int:
    """Seq gaps between consecutive intact samples (backward jumps are resets)."""
    lost = 0
    for a, b in itertools.pairwise(intact_seqs):
        gap = (b - a - 1) % 65536
        if gap < 32768:
            lost += gap
    return lost


def print_board(streamed: list, intact: list, by_fault: dict[str, int], bstats: dict) -> None:
    """What the board sent and what its faults did."""
    print(f"board sent {len(streamed)} streamed SAMPLE frames, {len(intact)} intact; "
          f"damaged by fault: {by_fault}")
    print(f"board: {bstats.get('internal_drops', 0)} dropped for a full transmit buffer, "
          f"{bstats.get('skipped_samples', 0)} skipped by injected overruns, "
          f"{bstats.get('answers_lost', 0)} answers lost, resets {bstats.get('reset_random', 0)} "
          f"random + {bstats.get('replugs', 0)} replug")


def print_driver(st, by_fault: dict[str, int], intact: list) -> None:
    """The driver's counters beside the ground truth."""
    print(f"driver counters: crc_errors {st.crc_errors} (bit flips {by_fault.get('bit_flip', 0)}), "
          f"lost_samples {st.lost_samples} (gaps in ground truth {expected_gaps([s for s, _ in intact])}), "
          f"overruns {st.overruns}, invalid {st.invalid_readings} {st.invalid_by_reason}, "
          f"board_resets {st.board_resets}, disconnects {st.disconnects}, reconnects {st.reconnects}, "
          f"stalls {st.stalls}, retries {st.retries}, bad_frames {st.bad_frames}, "
          f"dropped_bytes {st.dropped_bytes}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="how long to stream (default 60)")
    ap.add_argument("--rate", type=int, default=1000, help="stream rate in Hz (default 1000)")
    ap.add_argument("--baud", type=int, default=230400, help="link baud rate (default 230400)")
    ap.add_argument("--seed", type=int, default=1, help="seeds the board's faults")
    ap.add_argument("--no-unplug", action="store_true", help="skip the scheduled unplug and stall")
    add_smoke(ap)
    args = ap.parse_args(argv)
    if args.smoke:  # one second of faults, no unplug or stall (they need seconds to recover)
        args.seconds, args.rate, args.no_unplug = 1.0, 200, True
    print_machine()

    delivered: list[tuple[int, tuple[int, int, int]]] = []
    events: list[str] = []
    with SimulatedBoard(BoardSpec(seed=args.seed, baud=args.baud)) as board:
        drv = BoardDriver(board.link, link=LinkSettings(rate_hz=args.rate, stall_timeout_s=1.0), baud=args.baud, on_sample=lambda r: delivered.append((r.seq, r.words)), on_event=lambda ev: events.append(ev.kind))
        drv.open()
        board.set_fault_rates(DEFAULT_FAULTS, jitter_counts=1)
        t0 = time.monotonic()
        drv.start()
        schedule = [] if args.no_unplug else [
            (args.seconds * 0.3, Fault.UNPLUG, {"seconds": 2.0}),
            (args.seconds * 0.6, Fault.STALL, {"seconds": 2.5}),
        ]
        drop_times: list[tuple[float, int]] = []
        drops_before = 0
        while (now := time.monotonic() - t0) < args.seconds:
            drops = board.stats.get("internal_drops", 0)
            if drops > drops_before:
                drop_times.append((round(now, 1), drops - drops_before))
                drops_before = drops
            while schedule and now >= schedule[0][0]:
                _, fault, kw = schedule.pop(0)
                board.inject(fault, **kw)
                print(f"[{now:5.1f} s] injected {fault.value} {kw}", flush=True)
            time.sleep(0.2)
        board.set_fault_rates({})  # a clean STOP and tail
        try:
            drv.stop()
        except Exception as err:  # noqa: BLE001 - reported, the comparison still runs
            print(f"STOP failed: {err}")
        time.sleep(0.5)
        drv.close()
        sent = board.sent
        bstats = board.stats
    elapsed = time.monotonic() - t0

    streamed = [s for s in sent if s.flags & 1]
    intact = [(s.seq, s.words) for s in streamed if s.intact]
    by_fault: dict[str, int] = {}
    for s in streamed:
        if not s.intact:
            by_fault[s.fault] = by_fault.get(s.fault, 0) + 1
    exact = delivered == intact
    missing = len(set(intact) - set(delivered))
    extra = len(set(delivered) - set(intact))

    print(f"soak: {elapsed:.1f} s at {args.rate} Hz, {args.baud} baud, seed {args.seed}")
    print_board(streamed, intact, by_fault, bstats)
    print_table(["seconds", "rate Hz", "sent", "intact", "delivered", "missing", "not sent intact", "exact"],
                [[f"{elapsed:.1f}", args.rate, len(streamed), len(intact), len(delivered), missing, extra, exact]])
    print_driver(drv.stats, by_fault, intact)
    print(f"events: {', '.join(events) or 'none'}")
    if drop_times:
        print("transmit-buffer drops (s, n): " + ", ".join(f"{t}:{n}" for t, n in drop_times))
    print("PASS: every intact frame delivered, in order, nothing else" if exact else "FAIL")
    return 0 if exact else 1


if __name__ == "__main__":
    sys.exit(main())
