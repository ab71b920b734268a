"""Replay the recorded byte traces and compare with their expected outputs.

Each ``.log`` is replayed through the driver's pure path (frame parser and
link tracker); the decoded output must match its ``.chk`` line for line, and
the ground truth in its header (seqs of the intact frames, counters of what
was injected) must hold.  Regenerate with ``python3 tests/daq/enc3/golden/record.py``.
"""

import json

import pytest
from golden import read_log, replay, traces

TRACES = traces()


def test_there_are_traces():
    names = {p.stem for p in TRACES}
    assert {"spec_vectors", "wrap_truncation"} <= names
    assert any(n.startswith("sim_") for n in names)


@pytest.mark.parametrize("log", TRACES, ids=lambda p: p.stem)
def test_trace_matches_its_check_file(log):
    chunks, _, _ = read_log(log)
    lines, _, _ = replay(chunks)
    expected = log.with_suffix(".chk").read_text().splitlines()
    for i, (got, want) in enumerate(zip(lines, expected)):
        assert json.loads(got) == json.loads(want), f"{log.name} line {i + 1}"
    assert len(lines) == len(expected)


@pytest.mark.parametrize("log", TRACES, ids=lambda p: p.stem)
def test_trace_meets_its_ground_truth(log):
    chunks, expect, seqs = read_log(log)
    _, got_seqs, stats = replay(chunks)
    assert expect, f"{log.name} has no expect line"
    for key, value in expect.items():
        assert stats[key] == int(value), f"{log.name}: {key}"
    if seqs is not None:
        assert got_seqs == seqs


@pytest.mark.parametrize("log", TRACES, ids=lambda p: p.stem)
def test_trace_rechunked_decodes_the_same(log):
    # the recorded chunking must not matter: one byte at a time gives the same frames
    chunks, _, _ = read_log(log)
    whole = b"".join(chunks)
    lines, _, _ = replay(chunks)
    bytewise, _, _ = replay([whole[i:i + 1] for i in range(len(whole))])
    assert bytewise[:-1] == lines[:-1]
