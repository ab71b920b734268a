"""Property tests of the codec: round trips, resynchronisation, no false frames.

A stream of frames cut into arbitrary chunks must come out whole and in order;
garbage between frames, a truncated frame or one flipped bit must cost at most
the frame that was damaged, never the good frame after it, and must never
yield a frame that was not sent.
"""

from hypothesis import given, settings
from hypothesis import strategies as st

from daq.enc3.codec import (
    MAX_PAYLOAD,
    SOF,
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
    decode_frame,
    encode_frame,
    encode_word,
)

u8 = st.integers(0, 0xFF)
u16 = st.integers(0, 0xFFFF)
u32 = st.integers(0, 0xFFFFFFFF)

samples = st.builds(Sample, u16, u32, u8, st.tuples(u16, u16, u16))
infos = st.builds(
    Info, u8, u8, u8, u8, u8,
    st.text(alphabet="ABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789-", min_size=1, max_size=8), u16,
)
frames_st = st.one_of(
    samples,
    samples,  # SAMPLE is what the link mostly carries: weight it
    infos,
    st.builds(Ack, u8, u8),
    st.builds(Boot, u8),
    st.builds(Start, u16),
    st.just(Ident()),
    st.just(Stop()),
    st.just(Read()),
)
frame_lists = st.lists(frames_st, min_size=1, max_size=30)


def chunked(data: bytes, cuts: list[int]) -> list[bytes]:
    """``data`` cut at the given positions (any order, duplicates allowed)."""
    points = sorted({c % (len(data) + 1) for c in cuts})
    out, prev = [], 0
    for p in points + [len(data)]:
        out.append(data[prev:p])
        prev = p
    return out


def parse_all(chunks) -> tuple[list, FrameParser]:
    parser = FrameParser()
    out = []
    for chunk in chunks:
        out.extend(parser.feed(chunk))
    return out, parser


@settings(max_examples=300, deadline=None)
@given(frame_lists, st.lists(st.integers(0, 10_000), max_size=40))
def test_any_frame_sequence_split_anywhere_round_trips(frames, cuts):
    wire = b"".join(f.encode() for f in frames)
    out, parser = parse_all(chunked(wire, cuts))
    # A last frame ending in 0xA5 waits for the bytes that tell whether that
    # byte starts a frame cutting it short; the quiet-link flush gives it.
    held = parser.flush()
    assert out + held == frames
    assert held == [] or (held == frames[-1:] and SOF in wire[-2:])
    assert parser.crc_errors == parser.bad_length == parser.unknown_type == parser.truncated == 0
    assert parser.dropped_bytes == 0 and parser.pending == 0
    assert [decode_frame(f.encode()) for f in frames] == frames


@settings(max_examples=300, deadline=None)
@given(
    frame_lists,
    st.lists(st.binary(min_size=1, max_size=40), min_size=1, max_size=10),
    st.randoms(use_true_random=False),
    st.lists(st.integers(0, 10_000), max_size=20),
)
def test_garbage_between_frames_costs_no_frame(frames, garbage, rnd, cuts):
    # Garbage may hold 0xA5; a false frame then needs a valid TYPE, the LEN of
    # that TYPE and a matching CRC by chance (about 2**-31 per SOF byte).
    pieces = [f.encode() for f in frames]
    for g in garbage:
        pieces.insert(rnd.randint(0, len(pieces)), g)
    out, parser = parse_all(chunked(b"".join(pieces), cuts))
    out += parser.flush()  # garbage at the very end may look like a frame's start
    assert out == frames


@settings(max_examples=300, deadline=None)
@given(frame_lists, st.data())
def test_truncated_frame_never_swallows_the_next(frames, data):
    victim = data.draw(st.integers(0, len(frames) - 1))
    raw = frames[victim].encode()
    keep = data.draw(st.integers(0, len(raw) - 1))
    pieces = [f.encode() for f in frames]
    pieces[victim] = raw[:keep]
    cuts = data.draw(st.lists(st.integers(0, 10_000), max_size=20))
    out, parser = parse_all(chunked(b"".join(pieces), cuts))
    # A truncated frame near the end holds the rest back until more bytes
    # come or the stream goes quiet (flush); then nothing good is lost.
    out += parser.flush()
    assert out == frames[:victim] + frames[victim + 1:]
    assert parser.pending == 0


# Boot(141) is a5 13 01 8d bb a5: its CRC ends in 0xA5, so the Boot cut short
# by its last byte, followed by the next frame's SOF, reads as an intact Boot.
BOOT_141 = bytes.fromhex("a5 13 01 8d bb a5")
IDENT = bytes.fromhex("a5 01 00 3e 2e")


def test_boot_141_ends_in_a_sof_byte():
    assert Boot(141).encode() == BOOT_141 and Ident().encode() == IDENT


def test_a_frame_cut_short_by_the_next_frames_sof_gives_way_to_that_frame():
    parser = FrameParser()
    assert parser.feed(BOOT_141[:-1] + IDENT) == [Ident()]
    assert parser.pending == 0 and parser.truncated == 1 and parser.crc_errors == 0
    assert parser.dropped_bytes == 5  # the cut Boot's five bytes


def test_the_decision_waits_for_the_bytes_that_make_it_byte_by_byte():
    parser = FrameParser()
    out = [f for b in BOOT_141[:-1] + IDENT for f in parser.feed(bytes([b]))]
    assert out == [Ident()] and parser.pending == 0


def test_an_intact_frame_ending_in_a_sof_byte_followed_by_a_frame_keeps_both():
    parser = FrameParser()
    assert parser.feed(BOOT_141 + IDENT) == [Boot(141), Ident()]
    assert parser.truncated == parser.dropped_bytes == 0


def test_an_intact_frame_ending_in_a_sof_byte_waits_and_flush_gives_it():
    parser = FrameParser()
    assert parser.feed(BOOT_141) == []  # that 0xA5 may start a frame cutting it short
    assert parser.pending == len(BOOT_141)
    assert parser.feed(b"\x01") == []  # a5 01: IDENT's TYPE, its LEN not yet come
    assert parser.flush() == [Boot(141)]  # the quiet link: the Boot checks out, take it
    assert parser.pending == 0 and parser.dropped_bytes == 1 and parser.truncated == 0


def test_an_intact_frame_ending_in_a_sof_byte_followed_by_garbage_is_kept():
    parser = FrameParser()
    assert parser.feed(BOOT_141 + b"\x00\x00") == [Boot(141)]  # a5 00 00: no frame
    assert parser.dropped_bytes == 2 and parser.pending == 0


def test_a_frame_cut_short_by_a_sample_that_then_arrives_in_pieces():
    sample = Sample(7, 123456, 1, (0x8020, 0x0021, 0xFFE1)).encode()
    parser = FrameParser()
    wire = BOOT_141[:-1] + sample
    assert parser.feed(wire[:8]) == []  # the SAMPLE's header: wait for its CRC
    assert parser.feed(wire[8:]) == [decode_frame(sample)]


def test_the_same_bytes_as_a_next_frame_that_lost_its_sof_read_as_the_cut_short_case():
    # Boot(141) whole, then a SAMPLE without its SOF, is byte for byte Boot(141)
    # cut short by its last byte, then the SAMPLE whole: one reading only.
    sample = Sample(0, 0, 0, (0, 0, 0))
    assert BOOT_141 + sample.encode()[1:] == BOOT_141[:-1] + sample.encode()
    parser = FrameParser()
    assert parser.feed(BOOT_141 + sample.encode()[1:]) == [sample]


def test_the_board_side_parser_prefers_the_following_frame_too():
    parser = FrameParser(lenient=True)
    assert parser.feed(BOOT_141[:-1] + IDENT) == [Ident()]


@settings(max_examples=500, deadline=None)
@given(frame_lists, st.data())
def test_single_bit_flip_loses_only_the_damaged_frame(frames, data):
    victim = data.draw(st.integers(0, len(frames) - 1))
    raw = bytearray(frames[victim].encode())
    bit = data.draw(st.integers(0, len(raw) * 8 - 1))
    raw[bit // 8] ^= 1 << (bit % 8)
    pieces = [f.encode() for f in frames]
    pieces[victim] = bytes(raw)
    cuts = data.draw(st.lists(st.integers(0, 10_000), max_size=20))
    out, parser = parse_all(chunked(b"".join(pieces), cuts))
    out += parser.flush()  # a last frame ending in 0xA5 waits for the quiet link
    assert out == frames[:victim] + frames[victim + 1:]
    if bit >= 24:  # payload or CRC: the frame is found and its CRC fails
        assert parser.crc_errors >= 1


@settings(max_examples=300, deadline=None)
@given(frame_lists, st.data())
def test_dropped_byte_loses_only_the_damaged_frame(frames, data):
    victim = data.draw(st.integers(0, len(frames) - 1))
    raw = bytearray(frames[victim].encode())
    dropped = data.draw(st.integers(0, len(raw) - 1))
    del raw[dropped]
    pieces = [f.encode() for f in frames]
    pieces[victim] = bytes(raw)
    out, parser = parse_all([b"".join(pieces)])
    out += parser.flush()
    lost = victim
    if dropped == 0 and victim > 0 and pieces[victim - 1][-1] == SOF:
        # A frame ending in 0xA5, then the next without its SOF: byte for byte
        # the stream of the first cut short by its last byte and the next
        # intact.  The parser reads it so (the next frame is never swallowed).
        lost = victim - 1
    assert out == frames[:lost] + frames[lost + 1:]


@given(st.binary(max_size=400), st.lists(st.integers(0, 10_000), max_size=20))
@settings(max_examples=300, deadline=None)
def test_random_bytes_without_a_valid_frame_yield_nothing(blob, cuts):
    # The only frames random bytes can produce are ones whose CRC holds:
    # whatever the parser returns must re-encode to bytes present in the blob.
    out, parser = parse_all(chunked(blob, cuts))
    out += parser.flush()
    assert parser.pending == 0
    for frame in out:
        assert frame.encode() in blob


@given(u8, st.binary(min_size=0, max_size=MAX_PAYLOAD))
def test_wrong_length_for_type_is_rejected_not_misread(ftype, payload):
    wire = encode_frame(ftype, payload)
    out, parser = parse_all([wire])
    out += parser.flush()  # a frame ending in 0xA5 waits for the quiet link
    known = {0x01: 0, 0x02: 2, 0x03: 0, 0x04: 0, 0x10: 13, 0x11: 15, 0x12: 2, 0x13: 1}
    if known.get(ftype) == len(payload):
        assert len(out) == 1
    else:
        assert out == []
        assert parser.unknown_type + parser.bad_length >= 1


@given(st.integers(0, 1023), st.booleans(), st.booleans(), st.booleans(), st.booleans(),
       st.booleans(), st.booleans())
def test_encoder_word_round_trips_every_status_bit(count, ocf, cof, lin, inc, dec, par_err):
    word = encode_word(count, ocf=ocf, cof=cof, lin=lin, mag_inc=inc, mag_dec=dec,
                       parity_error=par_err)
    w = EncoderWord.decode(word)
    assert (w.count, w.ocf, w.cof, w.lin, w.mag_inc, w.mag_dec) == (count, ocf, cof, lin, inc, dec)
    assert w.parity_ok is (not par_err)
    expect_valid = (not par_err) and ocf and not cof and not lin and not (inc and dec)
    assert w.valid is expect_valid
    assert w.magnet_warning is (inc != dec)


def test_sof_inside_payload_and_crc_is_not_a_frame_start():
    # seq 0xA5A5 and words full of 0xA5: the parser must take the frame whole.
    s = Sample(0xA5A5, 0xA5A5A5A5, 1, (0xA5A5, 0xA5A5, 0xA5A5))
    raw = s.encode()
    assert raw.count(bytes((SOF,))) > 5
    out, parser = parse_all([raw, raw[:7], raw])
    assert out == [s, s]
    assert parser.crc_errors >= 1  # the truncated copy was tried and refused
