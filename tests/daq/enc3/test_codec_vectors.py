"""The spec's normative test vectors, byte for byte."""

import pytest

from daq.enc3.codec import (
    Ack,
    Boot,
    EncoderWord,
    FrameParser,
    Ident,
    Info,
    Read,
    Sample,
    Start,
    Stop,
    crc16,
    decode_frame,
    encode_word,
)

VECTORS = [
    (Ident(), "a5 01 00 3e 2e"),
    (Start(100), "a5 02 02 64 00 26 c0"),
    (Stop(), "a5 03 00 5c 48"),
    (Read(), "a5 04 00 cb d1"),
    (Sample(7, 123456, 1, (0x8020, 0x0021, 0xFFE1)), "a5 10 0d 07 00 40 e2 01 00 01 20 80 21 00 e1 ff 81 aa"),
    (Sample(65535, 0xFFFFFFF0, 1, (0x4B27, 0x0140, 0x1370)), "a5 10 0d ff ff f0 ff ff ff 01 27 4b 40 01 70 13 bc c9"),
    (Info(1, 1, 4, 3, 10, "ENC3-042", 500), "a5 11 0f 01 01 04 03 0a 45 4e 43 33 2d 30 34 32 f4 01 b5 b1"),
    (Ack(0x02, 0), "a5 12 02 02 00 0d 7a"),
    (Boot(2), "a5 13 01 02 dc c5"),
]


def test_crc_check_value():
    assert crc16(b"123456789") == 0x29B1


@pytest.mark.parametrize("frame,hexbytes", VECTORS)
def test_vector_encodes_and_decodes(frame, hexbytes):
    raw = bytes.fromhex(hexbytes)
    assert frame.encode() == raw
    assert decode_frame(raw) == frame
    assert FrameParser().feed(raw) == [frame]


def test_first_sample_words():
    assert [encode_word(c) for c in (512, 0, 1023)] == [0x8020, 0x0021, 0xFFE1]
    assert all(EncoderWord.decode(w).valid for w in (0x8020, 0x0021, 0xFFE1))


def test_second_sample_words():
    assert encode_word(300, mag_inc=True, mag_dec=True) == 0x4B27
    assert encode_word(5, ocf=False) == 0x0140
    assert encode_word(77, cof=True) == 0x1370
    reasons = [EncoderWord.decode(w).invalid_reason for w in (0x4B27, 0x0140, 0x1370)]
    assert reasons == ["magnet_range", "ocf", "cof"]
    assert [EncoderWord.decode(w).count for w in (0x4B27, 0x0140, 0x1370)] == [300, 5, 77]


def test_magnet_movement_alone_is_a_warning_not_an_error():
    w = EncoderWord.decode(encode_word(10, mag_inc=True))
    assert w.valid and w.magnet_warning
    assert EncoderWord.decode(encode_word(10, parity_error=True)).invalid_reason == "parity"
    assert EncoderWord.decode(encode_word(10, lin=True)).invalid_reason == "lin"


def test_lenient_parser_returns_unknown_and_malformed_frames_for_the_board_to_answer():
    from daq.enc3.codec import RawFrame, encode_frame

    unknown = encode_frame(0x7E, b"\x01\x02")
    short_start = encode_frame(0x02, b"\x64")
    stream = unknown + short_start + Ident().encode()
    # the host's parser drops both and keeps the good frame after them
    assert FrameParser().feed(stream) == [Ident()]
    # the board's parser hands them over so they can be answered (ACK 2, ACK 1)
    assert FrameParser(lenient=True).feed(stream) == [
        RawFrame(0x7E, b"\x01\x02"), RawFrame(0x02, b"\x64"), Ident(),
    ]
    # a CRC mismatch is still dropped in both modes
    bad = bytearray(unknown)
    bad[-1] ^= 0x01
    assert FrameParser(lenient=True).feed(bytes(bad) + Read().encode()) == [Read()]
