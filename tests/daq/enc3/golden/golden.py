"""Golden byte traces of the board-to-host stream, gpsd ``regress-driver`` style.

A ``.log`` file is a recorded trace: ``#`` header lines, then one line of hex
per read the host made (the chunking is part of the recording).  Header
lines ``# expect: key=value ...`` and ``# expect-seqs: a-b,c,...`` hold the
ground truth known when the trace was made (from the simulated board's
``sent`` list or from how a hand-made trace was built).

A ``.chk`` file is the decoded output of replaying the ``.log`` through the
driver's pure path (:class:`FrameParser` then :class:`LinkTracker`): one JSON
line per frame, then a ``{"stats": ...}`` line.  ``python3 -m
tests.golden.record`` rewrites both; review the diff before committing it.
"""

from __future__ import annotations

import json
from pathlib import Path

from calibrate.arm import ArmModel
from calibrate.station import StationConfig
from daq.cli.board_cmds import display_angles_deg
from daq.enc3.codec import Ack, Boot, FrameParser, Info, Sample
from daq.enc3.link_stats import LinkTracker

HERE = Path(__file__).parent


def read_log(path: Path) -> tuple[list[bytes], dict[str, str], list[int] | None]:
    """Chunks, ``expect`` pairs and expected seqs of a ``.log`` trace."""
    chunks, expect, seqs = [], {}, None
    for line in path.read_text().splitlines():
        if line.startswith("# expect:"):
            for item in line.split(":", 1)[1].split():
                key, _, value = item.partition("=")
                expect[key] = value
        elif line.startswith("# expect-seqs:"):
            seqs = parse_ranges(line.split(":", 1)[1].strip())
        elif line.startswith("#") or not line.strip():
            continue
        else:
            chunks.append(bytes.fromhex(line))
    return chunks, expect, seqs


def write_log(path: Path, header: list[str], chunks: list[bytes]) -> None:
    lines = [f"# {h}" for h in header] + [c.hex(" ") for c in chunks if c]
    path.write_text("\n".join(lines) + "\n")


def ranges(seqs: list[int]) -> str:
    """``[1, 2, 3, 7, 9, 10]`` -> ``'1-3,7,9-10'`` (order kept; wrap starts a new run)."""
    out: list[str] = []
    start = prev = None
    for s in seqs:
        if prev is not None and s == prev + 1:
            prev = s
            continue
        if start is not None:
            out.append(f"{start}-{prev}" if prev != start else f"{start}")
        start = prev = s
    if start is not None:
        out.append(f"{start}-{prev}" if prev != start else f"{start}")
    return ",".join(out)


def parse_ranges(text: str) -> list[int]:
    seqs: list[int] = []
    for part in filter(None, text.split(",")):
        a, _, b = part.partition("-")
        seqs.extend(range(int(a), int(b or a) + 1))
    return seqs


def _frame_record(f) -> dict:
    if isinstance(f, Info):
        return {"frame": "INFO", "proto": f.proto, "firmware": f.firmware, "n_enc": f.n_enc,
                "bits": f.bits, "serial": f.serial, "max_rate_hz": f.max_rate_hz}
    if isinstance(f, Ack):
        return {"frame": "ACK", "cmd": f.cmd, "status": f.status}
    if isinstance(f, Boot):
        return {"frame": "BOOT", "reason": f.reason}
    return {"frame": type(f).__name__.upper()}


def replay(chunks: list[bytes]) -> tuple[list[str], list[int], dict]:
    """Decode a trace: the ``.chk`` lines, the seqs of the readings, the final stats."""
    parser, tracker = FrameParser(), LinkTracker()
    arm = ArmModel.nominal(StationConfig())  # the angles armcal monitor shows
    lines: list[str] = []
    seqs: list[int] = []

    def take(frames):
        batch: list[Sample] = []

        def emit_batch():
            for r in tracker.readings(batch, 0.0, ""):
                seqs.append(r.seq)
                lines.append(json.dumps({
                    "seq": r.seq, "t_us": r.t_us, "flags": r.flags, "words": list(r.words),
                    "counts": list(r.counts), "valid": list(r.valid), "reasons": list(r.reasons),
                    "warnings": list(r.warnings),
                    "angles_deg": [None if a is None else round(a, 6) for a in display_angles_deg(r, arm)],
                }))
            batch.clear()

        for f in frames:
            if type(f) is Sample:
                batch.append(f)
                continue
            emit_batch()
            if isinstance(f, Boot):
                tracker.on_boot()
            lines.append(json.dumps(_frame_record(f)))
        emit_batch()

    for chunk in chunks:
        take(parser.feed(chunk))
    take(parser.flush())  # the trace ends: the link went quiet
    tracker.stats.absorb_parser(parser)
    stats = tracker.stats.snapshot()
    lines.append(json.dumps({"stats": stats}, sort_keys=True))
    return lines, seqs, stats


def traces() -> list[Path]:
    return sorted(HERE.glob("*.log"))
