"""The firmware's hardware-free core on CPython and in real MicroPython (its WebAssembly port under Node).

``firmware/selftest.py`` drives the core through the spec's vectors, the
AS5040 words a builder meets (bad parity, OCF 0, COF 1, LIN, field out of
range, a magnet moving) fed as the PIO program's bit triples, the board's
receiver rules and a host that stops reading; each line is one answer in
hex.  Here the host's own codec decodes every line, and MicroPython's
output must be CPython's byte for byte.  Node and MicroPython start once
for the whole file.
"""

from __future__ import annotations

import contextlib
import io
import os
import subprocess
import sys
from pathlib import Path

import pytest

from daq.enc3.codec import (
    Ack,
    AckStatus,
    Boot,
    BootReason,
    EncoderWord,
    FrameParser,
    FrameType,
    Info,
    Sample,
)
from firmware_sim import firmware_core
from tests.firmware.node import require_micropython

SPEC_VECTORS = {  # enc3-serial-protocol.md, "Test vectors"
    "sample_seq7": "a5 10 0d 07 00 40 e2 01 00 01 20 80 21 00 e1 ff 81 aa",
    "sample_seq65535": "a5 10 0d ff ff f0 ff ff ff 01 27 4b 40 01 70 13 bc c9",
    "info": "a5 11 0f 01 01 04 03 0a 45 4e 43 33 2d 30 34 32 f4 01 b5 b1",
    "ack_start": "a5 12 02 02 00 0d 7a",
    "boot_brown_out": "a5 13 01 02 dc c5",
}
COMMAND_VECTORS = {"IDENT": "a5 01 00 3e 2e", "START": "a5 02 02 64 00 26 c0",
                   "STOP": "a5 03 00 5c 48", "READ": "a5 04 00 cb d1"}


def _run_on_cpython() -> str:
    out = io.StringIO()
    sys.modules.pop("selftest", None)
    with contextlib.redirect_stdout(out):
        firmware_core.load("selftest")
    return out.getvalue()


@pytest.fixture(scope="module")
def cpython_lines() -> dict[str, str]:
    text = _run_on_cpython()
    return dict(line.split(" ", 1) for line in text.splitlines())


def frames(hex_text: str) -> list:
    return FrameParser().feed(bytes.fromhex(hex_text)) if hex_text != "-" else []


def only(hex_text: str):
    found = frames(hex_text)
    assert len(found) == 1, hex_text
    return found[0]


def test_the_spec_vectors_byte_for_byte(cpython_lines):
    for label, expected in SPEC_VECTORS.items():
        assert bytes.fromhex(cpython_lines[label]) == bytes.fromhex(expected), label
    assert cpython_lines["crc_check"] == "0x29b1"
    selftest = firmware_core.load("enc3core")
    for name, expected in COMMAND_VECTORS.items():
        ftype = getattr(FrameType, name)
        payload = b"\x64\x00" if name == "START" else b""
        body = bytes((ftype, len(payload))) + payload
        crc = selftest.crc16(body)
        assert b"\xa5" + body + bytes((crc & 0xFF, crc >> 8)) == bytes.fromhex(expected)


def test_each_encoder_word_decodes_to_its_count_and_status(cpython_lines):
    selftest = sys.modules["selftest"]
    for label, count, _status, bad_parity in selftest.STATUS_CASES:
        sample = only(cpython_lines["read_" + label])
        assert isinstance(sample, Sample) and not sample.streamed
        words = [EncoderWord.decode(w) for w in sample.words]
        assert [w.count for w in words] == [count, 1023 - count, count // 2]
        assert words[1].valid and words[2].valid
        expected = {"good": None, "bad_parity": "parity", "ocf_0": "ocf", "cof_1": "cof",
                    "lin": "lin", "mag_inc_dec": "magnet_range", "mag_inc": None, "mag_dec": None}
        assert words[0].invalid_reason == expected[label], label
        assert words[0].magnet_warning == (label in ("mag_inc", "mag_dec")), label
        assert bad_parity == (label == "bad_parity")
    as5040 = firmware_core.load("as5040")
    board_says = {"good": as5040.VALID, "bad_parity": as5040.BAD_PARITY, "ocf_0": as5040.NOT_READY,
                  "cof_1": as5040.CORDIC_OVERFLOW, "lin": as5040.LINEARITY, "mag_inc_dec": as5040.FIELD_RANGE,
                  "mag_inc": as5040.VALID, "mag_dec": as5040.VALID}
    for label, code in board_says.items():  # the firmware's own decoder agrees with the host's
        assert cpython_lines["fault_" + label] == f"{code} {int(label in ('mag_inc', 'mag_dec'))}", label


def test_a_moving_magnet_streams_paced_samples_through_both_wraps(cpython_lines):
    assert only(cpython_lines["ack_start_500"]) == Ack(FrameType.START, AckStatus.OK)
    samples = [only(cpython_lines[f"moving_{i}"]) for i in range(8)]
    assert [s.seq for s in samples] == [65533, 65534, 65535, 0, 1, 2, 3, 4]
    assert [s.t_us for s in samples] == [2000 * (i + 1) for i in range(8)]  # ticks wrapped at 2**30
    assert [EncoderWord.decode(s.words[0]).count for s in samples] == [1020, 1021, 1022, 1023, 0, 1, 2, 3]
    assert all(s.streamed and not s.overrun for s in samples)
    assert all(EncoderWord.decode(s.words[1]).magnet_warning for s in samples)
    last = frames(cpython_lines["stop_after_queued"])
    assert [type(f).__name__ for f in last] == ["Sample", "Sample", "Ack"]  # queued samples first
    assert last[-1] == Ack(FrameType.STOP, AckStatus.OK)
    assert cpython_lines["tick_after_stop"] == "-"
    wrap = only(cpython_lines["sample_seq65535"])
    assert (wrap.seq, wrap.t_us) == (65535, 0xFFFFFFF0)


def test_the_receiver_rules(cpython_lines):
    assert only(cpython_lines["unknown_type"]) == Ack(0x10, AckStatus.UNKNOWN_COMMAND)
    assert only(cpython_lines["ident_wrong_len"]) == Ack(FrameType.IDENT, AckStatus.BAD_ARGUMENT)
    assert only(cpython_lines["start_0"]) == Ack(FrameType.START, AckStatus.BAD_ARGUMENT)
    assert only(cpython_lines["start_over_max"]) == Ack(FrameType.START, AckStatus.BAD_ARGUMENT)
    assert cpython_lines["bad_crc_ignored"] == "-"
    info = only(cpython_lines["garbage_then_ident"])
    assert isinstance(info, Info) and info.serial == "SIM00001" and (info.n_enc, info.bits) == (3, 10)
    assert info.max_rate_hz == 500 and info.proto == 1
    assert isinstance(only(cpython_lines["partial_then_read"]), Sample)
    assert frames(cpython_lines["start_twice"]) == [Ack(FrameType.START, AckStatus.OK)] * 2
    assert cpython_lines["rate"] == "50"
    assert only(cpython_lines["boot_watchdog"]) == Boot(BootReason.WATCHDOG)
    assert cpython_lines["serial"] == "b'D34F2A21'"


def test_a_host_that_stops_reading_gets_overrun_then_recovery(cpython_lines):
    pending, dropped = cpython_lines["pending"].split()[0], cpython_lines["pending"].split()[2]
    assert int(pending) == (28 - 2) * 18 and int(dropped) > 0   # every slot but the answers' reserve
    assert int(cpython_lines["room_for_info"]) > int(pending)  # INFO fits in the reserve
    backlog = frames(cpython_lines["backlog"])
    assert isinstance(backlog[-1], Info)
    queued = [f for f in backlog if isinstance(f, Sample)]
    after, recovered = only(cpython_lines["after_overrun"]), only(cpython_lines["recovered"])
    assert after.overrun and after.seq == queued[-1].seq + int(dropped) + 1
    assert not recovered.overrun and recovered.seq == after.seq + 1


# ------------------------------------------------------------------ real MicroPython


def test_micropython_under_node_gives_cpythons_bytes(cpython_lines):
    require_micropython()
    text = _run_on_cpython()
    proc = subprocess.run(
        ["node", str(firmware_core.node_runner()), "script", str(firmware_core.firmware_dir() / "selftest.py")],
        capture_output=True, text=True, timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == text


def test_mpy_cross_compiles_every_firmware_file(tmp_path: Path):
    import mpy_cross

    sources = sorted(firmware_core.firmware_dir().glob("*.py"))
    assert {p.name for p in sources} >= set(firmware_core.BOARD_FILES)
    for src in sources:
        proc = mpy_cross.run("-o", str(tmp_path / (src.stem + ".mpy")), str(src),
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, (src.name, err.decode(errors="replace"))
        assert (tmp_path / (src.stem + ".mpy")).stat().st_size > 0


def test_the_hardware_layer_type_checks_against_micropythons_rp2_stubs(tmp_path: Path):
    """firmware/typecheck.py (mypy over the firmware with the rp2 port's and MicroPython's stdlib stubs)."""
    script = firmware_core.firmware_dir() / "typecheck.py"
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120,
                          env={**os.environ, "MYPY_CACHE_DIR": str(tmp_path / "mypy-cache")})
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "no issues found in" in proc.stdout and "source files" in proc.stdout
