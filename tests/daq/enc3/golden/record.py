"""Record the golden traces: ``python3 tests/daq/enc3/golden/record.py [--chk-only]``.

Hand-made traces are built from the spec's test vectors and known frames;
the others are recorded from the simulated board on a real pty, read the
way the driver reads (whatever ``in_waiting`` holds), with faults injected
while it streams.  Each trace's header keeps the ground truth (intact seqs
from ``board.sent``, counters from what was injected).  Rewrites every
``.log`` and ``.chk`` here: review the diff before committing.
"""

from __future__ import annotations

import random
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[4]))

import serial
from golden import HERE, ranges, replay, write_log

from daq.enc3.codec import Ack, BootReason, Ident, Sample, Start, Stop, encode_word

SPEC_VECTORS = [
    "a5 11 0f 01 01 04 03 0a 45 4e 43 33 2d 30 34 32 f4 01 b5 b1",
    "a5 12 02 02 00 0d 7a",
    "a5 10 0d 07 00 40 e2 01 00 01 20 80 21 00 e1 ff 81 aa",
    "a5 10 0d ff ff f0 ff ff ff 01 27 4b 40 01 70 13 bc c9",
    "a5 13 01 02 dc c5",
]


def hand_spec_vectors() -> None:
    raw = b"".join(bytes.fromhex(v) for v in SPEC_VECTORS)
    chunks = [raw[i:i + 7] for i in range(0, len(raw), 7)]  # cut mid-frame on purpose
    header = [
        "ENC3 byte trace: the spec's board-to-host test vectors, read 7 bytes at a time",
        "source: enc3-serial-protocol.md (normative)",
        # seq 7 then 65535 is a jump of 65528, more than half the range: counted as
        # a discontinuity (seq went backwards), not as 65527 lost samples
        "expect: samples=2 crc_errors=0 lost_samples=0 seq_discontinuities=1 "
        "invalid_readings=3 board_resets=1",
        "expect-seqs: 7,65535",
    ]
    write_log(HERE / "spec_vectors.log", header, chunks)


def hand_wrap_and_truncation() -> None:
    rng = random.Random(5)
    frames = []
    seqs = []
    for i, seq in enumerate(list(range(65530, 65536)) + list(range(6))):
        words = (encode_word(100 + i), encode_word(512), encode_word(1000))
        frames.append(Sample(seq, (0xFFFFFF00 + i * 5000) & 0xFFFFFFFF, 1, words).encode())
        seqs.append(seq)
    # frame 3 truncated after 9 bytes; frame 8 loses byte 5; garbage with a SOF after 10
    frames[3] = frames[3][:9]
    frames[8] = frames[8][:5] + frames[8][6:]
    frames.insert(11, bytes([0xA5, 0x10, 0x0D, 0x42]))
    # the stream ends with an ACK behind a truncated SAMPLE header: only flush frees it
    tail = Sample(6, 12345, 1, (encode_word(1), encode_word(2), encode_word(3))).encode()[:6]
    frames += [tail, Ack(0x03, 0).encode()]
    raw = b"".join(frames)
    chunks, k = [], 0
    while k < len(raw):
        n = rng.randint(1, 40)
        chunks.append(raw[k:k + n])
        k += n
    kept = [s for j, s in enumerate(seqs) if j not in (3, 8)]
    header = [
        "ENC3 byte trace: seq wrap 65535 -> 0, a truncated frame, a dropped byte, garbage,",
        "and an ACK held behind a truncated header until the link goes quiet",
        "source: hand-made (tests/golden/record.py)",
        "expect: samples=10 lost_samples=2 board_resets=0 invalid_readings=0 seq_discontinuities=0",
        f"expect-seqs: {ranges(kept)}",
    ]
    write_log(HERE / "wrap_truncation.log", header, chunks)


def _record(name: str, title: str, script, baud: int = 230400, rate_hz: int = 500,
            seed: int = 11, extra_expect: str = "") -> None:
    from firmware_sim.api import BoardSpec
    from firmware_sim.board import SimulatedBoard

    chunks: list[bytes] = []
    with SimulatedBoard(BoardSpec(seed=seed, baud=baud)) as board:
        ser = serial.serial_for_url(board.link, baudrate=baud, timeout=0.02)
        try:
            def pump(seconds: float) -> None:
                end = time.monotonic() + seconds
                while time.monotonic() < end:
                    data = ser.read(ser.in_waiting or 1)
                    if data:
                        chunks.append(data)

            ser.write(Ident().encode())
            pump(0.1)
            ser.write(Start(rate_hz).encode())
            pump(0.1)
            script(board, pump, ser)
            ser.write(Stop().encode())
            pump(0.3)
        finally:
            ser.close()
        sent = list(board.sent)
        stats = board.stats
    intact = [s.seq for s in sent if s.intact]
    lost = sum(1 for s in sent if not s.intact)
    lost += stats.get("skipped_samples", 0) + stats.get("internal_drops", 0)
    expect = f"samples={len(intact)} lost_samples={lost} board_resets={stats.get('reset', 0)}"
    if "bit_flip" in stats and "drop_bytes" not in stats:  # a dropped byte may fail a CRC or not
        expect += f" crc_errors={sum(1 for s in sent if s.fault == 'bit_flip')}"
    expect = f"{expect} {extra_expect}".strip()
    header = [
        f"ENC3 byte trace: {title}",
        f"source: firmware_sim SimulatedBoard(seed={seed}, baud={baud}), START {rate_hz} Hz, "
        "recorded by tests/golden/record.py",
        "injected: " + ", ".join(f"{k}={v}" for k, v in sorted(stats.items())
                                 if k in ("bit_flip", "drop_bytes", "garbage", "overrun",
                                          "reset", "encoder_status", "skipped_samples")),
        f"expect: {expect}",
        f"expect-seqs: {ranges(intact)}",
    ]
    write_log(HERE / f"{name}.log", header, chunks)


def sim_link_faults() -> None:
    def script(board, pump, ser):
        from firmware_sim.board import Fault

        pump(0.1)
        board.inject(Fault.BIT_FLIP, count=3)
        pump(0.1)
        board.inject(Fault.GARBAGE, count=4)
        pump(0.1)
        board.inject(Fault.BIT_FLIP, count=2)
        pump(0.1)

    _record("sim_bitflip_garbage", "bit flips and garbage between frames", script)

    def script2(board, pump, ser):
        from firmware_sim.board import Fault

        pump(0.1)
        board.inject(Fault.DROP_BYTES, count=4)
        pump(0.15)

    _record("sim_dropped_bytes", "a byte dropped from four frames", script2, seed=12)


def sim_status_reset_overrun() -> None:
    def script(board, pump, ser):
        from firmware_sim.board import Fault

        pump(0.05)
        for joint, flag in enumerate(["ocf", "cof", "lin"]):
            board.inject(Fault.ENCODER_STATUS, joint=joint, flag=flag, count=2)
        pump(0.05)
        for joint, flag in enumerate(["magnet_range", "parity", "mag_inc"]):
            board.inject(Fault.ENCODER_STATUS, joint=joint, flag=flag, count=2)
        pump(0.05)
        board.inject(Fault.ENCODER_STATUS, joint=0, flag="mag_dec", count=1)
        pump(0.05)
        board.inject(Fault.OVERRUN, count=3)
        pump(0.1)
        board.inject(Fault.RESET, reason=BootReason.BROWN_OUT)
        pump(0.05)
        # the host sends START again after BOOT, as the driver does
        ser.write(Start(500).encode())
        pump(0.1)

    _record("sim_status_reset_overrun", "every encoder status flag, an overrun, a reset with BOOT",
            script, seed=13,
            # 5 invalid flags x 2 samples; mag_inc x 2 and mag_dec x 1 are warnings only
            extra_expect="invalid_readings=10 magnet_warnings=3 overruns=1")


def main() -> None:
    if "--chk-only" not in sys.argv[1:]:  # --chk-only: keep the recorded bytes, redo the .chk
        hand_spec_vectors()
        hand_wrap_and_truncation()
        sim_link_faults()
        sim_status_reset_overrun()
    for log in sorted(HERE.glob("*.log")):
        from golden import read_log

        chunks, _, _ = read_log(log)
        lines, _, _ = replay(chunks)
        log.with_suffix(".chk").write_text("\n".join(lines) + "\n")
        print(f"{log.name}: {len(chunks)} chunks -> {log.with_suffix('.chk').name}, "
              f"{len(lines) - 1} frames")


if __name__ == "__main__":
    main()
