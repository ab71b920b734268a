"""The firmware core's per-sample cost in real MicroPython, against the same core on CPython.

Run: ``nice -n 10 python3 benchmarks/bench_firmware.py [--repeats N]`` (about 10 s; needs
Node.js and ``npm ci`` in firmware/wasm).

Runs ``firmware/corebench.py`` (the core's hot path: a timer tick, the latch,
the SSI words split, the SAMPLE built and CRC'd in its slot, handed to the
link) on this CPython and inside MicroPython's WebAssembly port under Node,
best of ``--repeats`` each, and prints the figures side by side with their
ratio, plus MicroPython's heap bytes allocated per sample (0 means the hot
path allocates nothing) and the CRC table against the bit-by-bit loop.
The baseline is the same script on CPython, in the same run.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FIRMWARE = ROOT / "firmware"


def run(cmd: list[str]) -> dict[str, float]:
    out = subprocess.run(cmd, cwd=FIRMWARE, capture_output=True, text=True, check=True, timeout=300).stdout
    return {name: float(value) for name, value in (line.split() for line in out.splitlines())}


def best(cmd: list[str], repeats: int) -> dict[str, float]:
    runs = [run(cmd) for _ in range(repeats)]
    return {k: min(r[k] for r in runs) for k in runs[0]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3, help="runs of each, the best kept (default 3)")
    args = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f}; {args.repeats} runs each, best kept")
    cpython = best([sys.executable, "corebench.py"], args.repeats)
    micropython = best(["node", "wasm/runner.mjs", "script", "corebench.py"], args.repeats)
    print(f"{'us per':<16}{'CPython':>10}{'MicroPython':>14}{'ratio':>8}")
    for key, label in (("sample_us", "sample"), ("crc_table_us", "CRC (table)"),
                       ("crc_bitwise_us", "CRC (bitwise)"), ("split_words_us", "split words")):
        ratio = micropython[key] / cpython[key]
        print(f"{label:<16}{cpython[key]:>10.2f}{micropython[key]:>14.2f}{ratio:>7.1f}x")
    print(f"MicroPython heap bytes allocated per sample: {micropython['heap_bytes_per_sample']:.0f}")
    print(f"CRC table / bitwise in MicroPython: {micropython['crc_table_us'] / micropython['crc_bitwise_us']:.2f}")
    budget_us = 1e6 / 500
    print(f"a 500 Hz period is {budget_us:.0f} us: the MicroPython sample takes "
          f"{100 * micropython['sample_us'] / budget_us:.1f} % of it here")
    return 0


if __name__ == "__main__":
    sys.exit(main())
