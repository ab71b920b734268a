"""The firmware core's per-sample cost in real MicroPython, against the same core on CPython.

Run: ``nice -n 10 python3 benchmarks/bench_firmware.py [--repeats N] [--smoke]`` (about 10 s;
``--smoke``: one run each, a few seconds; needs Node.js and ``npm ci`` in firmware/wasm).

Runs ``firmware/corebench.py`` (the core's hot path: a timer tick, the latch,
the SSI words split, the SAMPLE built and CRC'd in its slot, handed to the
link) on this CPython and inside MicroPython's WebAssembly port under Node,
best of ``--repeats`` each, and prints the figures side by side with their
ratio, plus MicroPython's heap bytes allocated per sample (0 means the hot
path allocates nothing) and the CRC table against the bit-by-bit loop.
The baseline is the same script on CPython, in the same run.

Targets (exit 1 when one is missed): no heap allocated per MicroPython sample
(docs/firmware.md, "No heap allocation per sample"), the MicroPython sample
within the 2000 us of a 500 Hz period (``max_rate_hz``), and the table CRC
faster than the bit-by-bit loop it replaced.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _bench import add_smoke, print_machine, print_table

ROOT = Path(__file__).resolve().parents[1]
FIRMWARE = ROOT / "firmware"
PERIOD_500_HZ_US = 1e6 / 500


def run(cmd: list[str]) -> dict[str, float]:
    try:
        out = subprocess.run(cmd, cwd=FIRMWARE, capture_output=True, text=True, check=True, timeout=300).stdout
    except (OSError, subprocess.SubprocessError) as err:
        detail = getattr(err, "stderr", None) or err
        raise SystemExit(f"bench_firmware: {' '.join(cmd)} failed (Node.js and npm ci in firmware/wasm?): "
                         f"{str(detail).strip()[-500:]}") from None
    return {name: float(value) for name, value in (line.split() for line in out.splitlines())}


def best(cmd: list[str], repeats: int) -> dict[str, float]:
    runs = [run(cmd) for _ in range(repeats)]
    return {k: min(r[k] for r in runs) for k in runs[0]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3, help="runs of each, the best kept (default 3)")
    add_smoke(ap)
    args = ap.parse_args(argv)
    repeats = 1 if args.smoke else args.repeats
    print_machine()
    print(f"{repeats} runs each, best kept")
    cpython = best([sys.executable, "corebench.py"], repeats)
    micropython = best(["node", "wasm/runner.mjs", "script", "corebench.py"], repeats)
    rows = []
    for key, label in (("sample_us", "sample"), ("crc_table_us", "CRC (table)"),
                       ("crc_bitwise_us", "CRC (bitwise)"), ("split_words_us", "split words")):
        ratio = micropython[key] / cpython[key]
        rows.append([label, f"{cpython[key]:.2f}", f"{micropython[key]:.2f}", f"{ratio:.1f}x"])
    print_table(["us per", "CPython", "MicroPython", "ratio"], rows)
    heap_bytes = micropython["heap_bytes_per_sample"]
    crc_share = micropython["crc_table_us"] / micropython["crc_bitwise_us"]
    print(f"MicroPython heap bytes allocated per sample: {heap_bytes:.0f}")
    print(f"CRC table / bitwise in MicroPython: {crc_share:.2f}")
    print(f"a 500 Hz period is {PERIOD_500_HZ_US:.0f} us: the MicroPython sample takes "
          f"{100 * micropython['sample_us'] / PERIOD_500_HZ_US:.1f} % of it here")
    met = heap_bytes == 0 and micropython["sample_us"] < PERIOD_500_HZ_US and crc_share < 1
    print(f"targets (0 heap bytes a sample, a sample within the period, the table CRC faster): "
          f"{'met' if met else 'missed'}")
    return 0 if met else 1

if __name__ == "__main__":
    sys.exit(main())
