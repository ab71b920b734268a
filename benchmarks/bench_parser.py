"""Parsing speed of the ENC3 stream parser, on one core.

Run: ``python3 benchmarks/bench_parser.py [--frames N] [--chunk BYTES]``.

Feeds a recorded-like stream of SAMPLE frames (with a little garbage and a
few corrupted frames, as a real link has) to

- ``FrameParser`` (daq.enc3.codec), the driver's parser;
- a naive baseline written the obvious way: a byte-at-a-time state machine
  that decodes each frame with ``decode_frame``;
- the driver's whole per-sample path: ``FrameParser`` plus
  ``LinkTracker.readings`` (validity, counts, counters);

all in this process, and prints frames per second, the ratio to the
board's fastest rate (5555 SAMPLE frames/s at 1 Mbaud) and to the baseline.
The target is >= 100,000 SAMPLE frames/s for the parser.
"""

from __future__ import annotations

import argparse
import random
import sys
import time

from _bench import add_smoke, print_machine, print_table

from calibrate.errors import ProtocolError
from daq.enc3.codec import SOF, FrameParser, Sample, decode_frame, encode_word
from daq.enc3.link_stats import LinkTracker

BOARD_MAX_FRAMES_S = 5555  # 1 Mbaud / 180 bit times per SAMPLE frame
TARGET_FRAMES_S = 100_000


def make_stream(n: int, seed: int = 1) -> tuple[bytes, int]:
    """``n`` SAMPLE frames, ~1% damaged and some garbage; returns (bytes, intact count)."""
    rng = random.Random(seed)
    parts = []
    intact = 0
    for i in range(n):
        words = tuple(encode_word(rng.randrange(1024)) for _ in range(3))
        frame = bytearray(Sample(i & 0xFFFF, i * 1000 & 0xFFFFFFFF, 1, words).encode())
        r = rng.random()
        if r < 0.005:
            frame[rng.randrange(3, len(frame))] ^= 1 << rng.randrange(8)
        elif r < 0.01:
            del frame[rng.randrange(len(frame))]
        else:
            intact += 1
        if rng.random() < 0.005:
            parts.append(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 12))))
        parts.append(bytes(frame))
    return b"".join(parts), intact


class NaiveParser:
    """Byte-at-a-time baseline: the state machine one writes first."""

    def __init__(self) -> None:
        self.buf = bytearray()

    def feed(self, data: bytes) -> list:
        out = []
        for b in data:
            buf = self.buf
            if not buf and b != SOF:
                continue
            buf.append(b)
            if len(buf) >= 3:
                need = buf[2] + 5
                if buf[2] > 64:
                    out.extend(self._resync())
                    continue
                if len(buf) == need:
                    try:
                        out.append(decode_frame(bytes(buf)))
                        buf.clear()
                    except ProtocolError:
                        out.extend(self._resync())
        return out

    def _resync(self) -> list:
        """Drop the SOF and rescan what was held (the spec's rule)."""
        held = bytes(self.buf[1:])
        self.buf = bytearray()
        return self.feed(held)  # re-feeding keeps it correct (and slow)


def time_feed(feed, stream: bytes, chunk: int, repeat: int) -> tuple[float, int]:
    best = float("inf")
    frames = 0
    for _ in range(repeat):
        feeder = feed()
        t0 = time.perf_counter()
        n = 0
        for k in range(0, len(stream), chunk):
            n += len(feeder(stream[k:k + chunk]))
        best = min(best, time.perf_counter() - t0)
        frames = n
    return best, frames


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200_000, help="SAMPLE frames in the stream")
    ap.add_argument("--chunk", type=int, default=512, help="bytes per feed() call (a read)")
    ap.add_argument("--repeat", type=int, default=3, help="best of this many runs")
    add_smoke(ap)
    args = ap.parse_args(argv)
    if args.smoke:
        args.frames, args.repeat = 2000, 1
    print_machine()

    stream, intact = make_stream(args.frames)
    print(f"stream: {args.frames} SAMPLE frames ({intact} intact), {len(stream)} bytes, "
          f"fed {args.chunk} bytes at a time, best of {args.repeat}")

    t_fast, n_fast = time_feed(lambda: FrameParser().feed, stream, args.chunk, args.repeat)
    t_naive, n_naive = time_feed(lambda: NaiveParser().feed, stream, args.chunk, 1)

    def full_path():
        parser, tracker = FrameParser(), LinkTracker()

        def feed(data):
            return tracker.readings(parser.feed(data), 0.0, "")
        return feed

    t_full, n_full = time_feed(full_path, stream, args.chunk, args.repeat)
    assert n_fast == intact == n_naive == n_full, (n_fast, n_naive, n_full, intact)

    fast, naive, full = n_fast / t_fast, n_naive / t_naive, n_full / t_full
    print_table(["path", "frames/s", f"x the board's fastest ({BOARD_MAX_FRAMES_S}/s)", "x the naive baseline"], [
        ["FrameParser", f"{fast:,.0f}", f"{fast / BOARD_MAX_FRAMES_S:.1f}", f"{fast / naive:.1f}"],
        ["naive baseline", f"{naive:,.0f}", f"{naive / BOARD_MAX_FRAMES_S:.1f}", "1.0"],
        ["parser + readings (the driver's whole per-sample path)", f"{full:,.0f}",
         f"{full / BOARD_MAX_FRAMES_S:.1f}", f"{full / naive:.1f}"],
    ])
    verdict = "meets" if fast >= TARGET_FRAMES_S else "MISSES"
    print(f"target {TARGET_FRAMES_S:,} frames/s: {verdict} it ({fast / TARGET_FRAMES_S:.2f}x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
