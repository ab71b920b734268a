"""The ENC3 board's serial protocol, version 1: a pure codec.

Bytes in, typed frames out; no port is involved (the driver owns the port).
Frame layout (``enc3-serial-protocol.md``)::

    SOF 0xA5 | TYPE u8 | LEN u8 (0..64) | PAYLOAD | CRC16 LE over TYPE, LEN, PAYLOAD

CRC-16/CCITT-FALSE is ``binascii.crc_hqx(data, 0xFFFF)``.  All integers are
little-endian.  :class:`FrameParser` resynchronises as the spec requires: on
a bad LEN, an unknown TYPE, a payload length wrong for its TYPE, or a CRC
mismatch it drops only the SOF byte and searches again from the next byte,
so a corrupted frame never swallows the good frame after it.
"""

from __future__ import annotations

import struct
from binascii import crc_hqx
from dataclasses import dataclass
from enum import IntEnum

from armcal.errors import BoardProtocolError

SOF = 0xA5
MAX_PAYLOAD = 64
PROTOCOL_VERSION = 1
N_ENCODERS = 3
"""Encoders on an ENC3 board: one SAMPLE carries three words."""
ENCODER_BITS = 10
"""Resolution of each encoder: 1024 counts a turn."""


class FrameType(IntEnum):
    """TYPE byte of every frame in the spec."""

    IDENT = 0x01
    START = 0x02
    STOP = 0x03
    READ = 0x04
    SAMPLE = 0x10
    INFO = 0x11
    ACK = 0x12
    BOOT = 0x13


class AckStatus(IntEnum):
    """ACK status byte."""

    OK = 0
    BAD_ARGUMENT = 1
    UNKNOWN_COMMAND = 2
    BUSY = 3


class BootReason(IntEnum):
    """Why the board reset (BOOT payload)."""

    POWER_ON = 0
    WATCHDOG = 1
    BROWN_OUT = 2


FLAG_STREAMED = 0x01
FLAG_OVERRUN = 0x02


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF): the frame check."""
    return crc_hqx(data, 0xFFFF)


def encode_frame(ftype: int, payload: bytes = b"") -> bytes:
    """One whole frame: SOF, TYPE, LEN, PAYLOAD, CRC."""
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    body = bytes((ftype, len(payload))) + payload
    return bytes((SOF,)) + body + struct.pack("<H", crc16(body))


# --------------------------------------------------------------------------
# Frames


@dataclass(frozen=True, slots=True)
class Ident:
    """Host asks the board who it is; the board answers INFO."""

    def encode(self) -> bytes:
        return encode_frame(FrameType.IDENT)


@dataclass(frozen=True, slots=True)
class Start:
    """Host asks for SAMPLE frames at ``rate_hz``."""

    rate_hz: int

    def encode(self) -> bytes:
        return encode_frame(FrameType.START, struct.pack("<H", self.rate_hz))


@dataclass(frozen=True, slots=True)
class Stop:
    """Host stops the stream."""

    def encode(self) -> bytes:
        return encode_frame(FrameType.STOP)


@dataclass(frozen=True, slots=True)
class Read:
    """Host asks for one SAMPLE (flag bit 0 clear)."""

    def encode(self) -> bytes:
        return encode_frame(FrameType.READ)


_SAMPLE = struct.Struct("<HIBHHH")
_INFO = struct.Struct("<BBBBB8sH")


class SampleFlags:
    """What a SAMPLE's ``flags`` byte says, for every type that carries one."""

    __slots__ = ()
    flags: int

    @property
    def streamed(self) -> bool:
        return bool(self.flags & FLAG_STREAMED)

    @property
    def overrun(self) -> bool:
        return bool(self.flags & FLAG_OVERRUN)


@dataclass(frozen=True, slots=True)
class Sample(SampleFlags):
    """One latched reading of the three encoders, raw words as clocked out."""

    seq: int
    t_us: int
    flags: int
    words: tuple[int, int, int]

    def encode(self) -> bytes:
        return encode_frame(
            FrameType.SAMPLE, _SAMPLE.pack(self.seq, self.t_us, self.flags, *self.words)
        )


@dataclass(frozen=True, slots=True)
class Info:
    """The board's identity, answer to IDENT."""

    proto: int
    fw_major: int
    fw_minor: int
    n_enc: int
    bits: int
    serial: str
    max_rate_hz: int

    @property
    def firmware(self) -> str:
        return f"{self.fw_major}.{self.fw_minor}"

    def encode(self) -> bytes:
        serial = serial_bytes(self.serial)[:8].ljust(8, b"\0")
        return encode_frame(
            FrameType.INFO,
            _INFO.pack(
                self.proto, self.fw_major, self.fw_minor, self.n_enc, self.bits, serial,
                self.max_rate_hz,
            ),
        )


@dataclass(frozen=True, slots=True)
class Ack:
    """The board's answer to START and STOP, or to a command it cannot honour."""

    cmd: int
    status: int

    @property
    def ok(self) -> bool:
        return self.status == AckStatus.OK

    def encode(self) -> bytes:
        return encode_frame(FrameType.ACK, bytes((self.cmd, self.status)))


@dataclass(frozen=True, slots=True)
class Boot:
    """Sent once by the board after a reset."""

    reason: int

    def encode(self) -> bytes:
        return encode_frame(FrameType.BOOT, bytes((self.reason,)))


@dataclass(frozen=True, slots=True)
class RawFrame:
    """An intact frame (CRC good) whose TYPE is unknown or whose LEN is wrong for it.

    Only a lenient :class:`FrameParser` yields these: the board side, which
    must answer an unknown command with ACK status 2 and a malformed one
    with status 1.
    """

    ftype: int
    payload: bytes

    def encode(self) -> bytes:
        return encode_frame(self.ftype, self.payload)


Frame = Ident | Start | Stop | Read | Sample | Info | Ack | Boot

PAYLOAD_LENGTH: dict[int, int] = {
    FrameType.IDENT: 0,
    FrameType.START: 2,
    FrameType.STOP: 0,
    FrameType.READ: 0,
    FrameType.SAMPLE: _SAMPLE.size,
    FrameType.INFO: _INFO.size,
    FrameType.ACK: 2,
    FrameType.BOOT: 1,
}


def serial_text(raw: bytes) -> str:
    """A serial's bytes (its NUL padding removed) as text, one text for each byte string.

    Printable ASCII reads as it is, a backslash as ``\\\\`` and any other byte as
    ``\\xNN``: two serials are the same text only when they are the same bytes (a
    decoding with replacement would read ``b"\\xff"`` and ``b"\\xfe"`` as one board).
    """
    return "".join("\\\\" if b == 0x5C else chr(b) if 0x20 <= b <= 0x7E else f"\\x{b:02x}" for b in raw)


def serial_bytes(text: str) -> bytes:
    """The bytes :func:`serial_text` made ``text`` of (printable ASCII as it is)."""
    out, i = bytearray(), 0
    while i < len(text):
        if text[i] == "\\" and text[i + 1:i + 2] == "\\":
            out.append(0x5C)
            i += 2
        elif text[i] == "\\" and text[i + 1:i + 2] == "x":
            out.append(int(text[i + 2:i + 4], 16))
            i += 4
        else:
            out += text[i].encode("ascii")
            i += 1
    return bytes(out)


def serial_problem(serial: str) -> str | None:
    """Why a board with this serial (as :func:`serial_text` gives it) cannot be told from another, or None.

    The spec's boards send printable ASCII padded with NUL bytes; an empty
    (all NUL, or blank) serial, or one with a byte that is not printable
    ASCII, names no board.
    """
    raw = serial_bytes(serial)
    if not raw.strip(b" "):
        return "empty (all NUL or blank)"
    if any(not 0x20 <= b <= 0x7E for b in raw):
        return "not printable ASCII"
    return None


def _decode_info(payload: bytes) -> Info:
    proto, fw_major, fw_minor, n_enc, bits, serial, max_rate = _INFO.unpack(payload)
    return Info(proto, fw_major, fw_minor, n_enc, bits, serial_text(serial.rstrip(b"\0")), max_rate)


def decode_payload(ftype: int, payload: bytes) -> Frame:
    """Typed frame from a TYPE and a payload whose CRC has been checked.

    Raises
    ------
    BoardProtocolError
        Unknown TYPE, or a payload length the TYPE does not have.
    """
    expected = PAYLOAD_LENGTH.get(ftype)
    if expected is None:
        raise BoardProtocolError(f"unknown frame type 0x{ftype:02x}")
    if len(payload) != expected:
        raise BoardProtocolError(
            f"frame type 0x{ftype:02x} needs {expected} payload bytes, got {len(payload)}"
        )
    if ftype == FrameType.SAMPLE:
        seq, t_us, flags, w0, w1, w2 = _SAMPLE.unpack(payload)
        return Sample(seq, t_us, flags, (w0, w1, w2))
    if ftype == FrameType.INFO:
        return _decode_info(payload)
    if ftype == FrameType.ACK:
        return Ack(payload[0], payload[1])
    if ftype == FrameType.BOOT:
        return Boot(payload[0])
    if ftype == FrameType.START:
        return Start(struct.unpack("<H", payload)[0])
    empty: dict[int, type[Ident | Stop | Read]] = {
        FrameType.IDENT: Ident,
        FrameType.STOP: Stop,
        FrameType.READ: Read,
    }
    return empty[ftype]()


def decode_frame(frame: bytes) -> Frame:
    """Decode exactly one whole frame (SOF to CRC), or raise BoardProtocolError."""
    if len(frame) < 5 or frame[0] != SOF:
        raise BoardProtocolError("not a frame: too short or no SOF")
    ln = frame[2]
    if ln > MAX_PAYLOAD or len(frame) != ln + 5:
        raise BoardProtocolError(f"frame length {len(frame)} does not match LEN {ln}")
    crc = frame[-2] | (frame[-1] << 8)
    if crc16(frame[1:-2]) != crc:
        raise BoardProtocolError("CRC mismatch")
    return decode_payload(frame[1], bytes(frame[3:-2]))


# How far back from the end of an intact frame the parser looks for the SOF of
# a frame that overlaps it.  A frame cut short by t bytes and followed by
# another reads as intact for certain only when the t bytes it lost equal the
# first t bytes of the next frame.  For t = 1 that is its CRC's last byte being
# 0xA5 (one frame in 256); for t = 2 its CRC must be 0xA5 and the next TYPE;
# beyond, the CRC must still equal two given bytes: the 2**-16 chance any false
# frame has, which looking further back could not improve on while it would
# hold more good frames back waiting for the bytes that decide.
_LOOK_BACK = 2


class FrameParser:
    """Streaming frame parser: feed it arbitrary chunks, get whole frames back.

    By default (the host's side) a frame must have a known TYPE and that
    TYPE's payload length, or its SOF is dropped.  With ``lenient=True``
    (the board's side) any LEN up to 64 is framed, and an intact frame whose
    TYPE is unknown or whose length is wrong for it comes back as a
    :class:`RawFrame`, so that it can be answered.

    Counters (cumulative): ``crc_errors``, ``bad_length`` (LEN over 64 or
    wrong for its TYPE), ``unknown_type``, ``truncated`` (frames cut short by the next frame's SOF, and partial frames
    given up by :meth:`flush`), ``dropped_bytes`` (bytes skipped while
    searching for a frame, garbage and dropped SOFs alike) and ``frames``.
    """

    __slots__ = (
        "_buf",
        "_lenient",
        "bad_length",
        "crc_errors",
        "dropped_bytes",
        "frames",
        "truncated",
        "unknown_type",
    )

    def __init__(self, lenient: bool = False) -> None:
        self._buf = bytearray()
        self._lenient = lenient
        self.crc_errors = 0
        self.bad_length = 0
        self.unknown_type = 0
        self.truncated = 0
        self.dropped_bytes = 0
        self.frames = 0

    @property
    def pending(self) -> int:
        """Bytes held back waiting for the rest of a frame."""
        return len(self._buf)

    def reset(self) -> None:
        """Forget any partial frame (after the port was reopened)."""
        self._buf.clear()

    def flush(self) -> list[Frame | RawFrame]:
        """The stream went quiet: decide with the bytes held back.

        A frame truncated on the link makes the parser wait for LEN + 5
        bytes, holding back any good frame that followed it, and an intact
        frame whose last bytes could start another frame waits for the bytes
        that tell which of the two is real.  When no byte has arrived for a
        while (the driver's idle timeout) no more are coming: a frame that
        checks out is taken, a partial one loses its SOF, as for a CRC
        mismatch, and every intact frame in what is left is returned.
        """
        out = self._scan(b"", True)
        while self._buf:
            self.truncated += 1
            self.dropped_bytes += 1
            del self._buf[0]
            out.extend(self._scan(b"", True))
        return out

    def _overlapping(self, k: int, end: int, final: bool) -> bool | None:
        """Does an intact frame start at one of the SOF bytes from ``k`` up to ``end``?

        ``None`` when the bytes that decide have not arrived yet (never when
        ``final``: a frame that has not arrived does not check out).
        """
        buf = self._buf
        n = len(buf)
        lengths = PAYLOAD_LENGTH
        while k >= 0:
            if n - k < 3:
                return False if final else None
            ln = buf[k + 2]
            if ln > MAX_PAYLOAD if self._lenient else lengths.get(buf[k + 1]) != ln:
                k = buf.find(SOF, k + 1, end)
                continue
            kend = k + 5 + ln
            if kend > n:
                if not final:
                    return None
            elif crc_hqx(buf[k + 1 : kend - 2], 0xFFFF) == (buf[kend - 2] | (buf[kend - 1] << 8)):
                return True
            k = buf.find(SOF, k + 1, end)
        return False

    def feed(self, data: bytes) -> list[Frame | RawFrame]:
        """Add bytes; return every whole, intact frame they complete, in order."""
        return self._scan(data, False)

    def _scan(self, data: bytes, final: bool) -> list[Frame | RawFrame]:
        buf = self._buf
        buf += data
        out: list[Frame | RawFrame] = []
        n = len(buf)
        i = 0
        lengths = PAYLOAD_LENGTH
        lenient = self._lenient
        while True:
            j = buf.find(SOF, i)
            if j < 0:
                self.dropped_bytes += n - i
                i = n
                break
            self.dropped_bytes += j - i
            if n - j < 3:
                i = j
                break
            ftype = buf[j + 1]
            ln = buf[j + 2]
            expected = lengths.get(ftype)
            if lenient:
                if ln > MAX_PAYLOAD:
                    self.bad_length += 1
                    self.dropped_bytes += 1
                    i = j + 1
                    continue
            elif expected is None:
                self.unknown_type += 1
                self.dropped_bytes += 1
                i = j + 1
                continue
            elif ln != expected:
                self.bad_length += 1
                self.dropped_bytes += 1
                i = j + 1
                continue
            end = j + 5 + ln
            if end > n:
                i = j
                break
            if crc_hqx(buf[j + 1 : end - 2], 0xFFFF) != (buf[end - 2] | (buf[end - 1] << 8)):
                self.crc_errors += 1
                self.dropped_bytes += 1
                i = j + 1
                continue
            if buf[end - 2] == SOF or buf[end - 1] == SOF:  # the CRC's bytes (_LOOK_BACK)
                overlap = self._overlapping(buf.find(SOF, end - _LOOK_BACK, end), end, final)
                if overlap is None:  # the bytes that decide have not come yet
                    i = j
                    break
                if overlap:  # cut short by the next frame's SOF: that frame is the real one
                    self.truncated += 1
                    self.dropped_bytes += 1
                    i = j + 1
                    continue
            if ln != expected:  # lenient only: unknown TYPE or a length wrong for it
                out.append(RawFrame(ftype, bytes(buf[j + 3 : end - 2])))
            elif ftype == FrameType.SAMPLE:
                seq, t_us, flags, w0, w1, w2 = _SAMPLE.unpack_from(buf, j + 3)
                out.append(Sample(seq, t_us, flags, (w0, w1, w2)))
            else:
                out.append(decode_payload(ftype, bytes(buf[j + 3 : end - 2])))
            i = end
        if i:
            del buf[:i]
        self.frames += len(out)
        return out


# --------------------------------------------------------------------------
# Encoder words

_OCF, _COF, _LIN, _INC, _DEC, _PAR = 0x20, 0x10, 0x08, 0x04, 0x02, 0x01


@dataclass(frozen=True, slots=True)
class EncoderWord:
    """One encoder's 16-bit word, decoded (EMS22A / AS5040 layout)."""

    raw: int
    count: int
    ocf: bool
    cof: bool
    lin: bool
    mag_inc: bool
    mag_dec: bool
    parity_ok: bool

    @classmethod
    def decode(cls, word: int) -> EncoderWord:
        """Split a raw 16-bit word into its count (bits 15..6) and status bits.

        Parameters
        ----------
        word : int
            The word as the encoder clocks it out (``enc0..enc2`` of a SAMPLE).

        Returns
        -------
        EncoderWord
            ``count`` in 0..1023 counts, each flag, and ``parity_ok`` (even parity
            over the whole word); :attr:`valid` applies the spec's rule.
        """
        return cls(
            raw=word,
            count=(word >> 6) & 0x3FF,
            ocf=bool(word & _OCF),
            cof=bool(word & _COF),
            lin=bool(word & _LIN),
            mag_inc=bool(word & _INC),
            mag_dec=bool(word & _DEC),
            parity_ok=(word.bit_count() % 2 == 0),
        )

    @property
    def invalid_reason(self) -> str | None:
        """Why the position is not valid (``None`` when it is), the spec's rule."""
        if not self.parity_ok:
            return "parity"
        if not self.ocf:
            return "ocf"
        if self.cof:
            return "cof"
        if self.lin:
            return "lin"
        if self.mag_inc and self.mag_dec:
            return "magnet_range"
        return None

    @property
    def valid(self) -> bool:
        """Parity holds, OCF = 1, COF = 0, LIN = 0 and not both MagINC and MagDEC."""
        return self.invalid_reason is None

    @property
    def magnet_warning(self) -> bool:
        """MagINC or MagDEC alone: the magnet is moving; a warning, not an error."""
        return self.mag_inc != self.mag_dec


INVALID_REASONS = ("parity", "ocf", "cof", "lin", "magnet_range")


def encode_word(
    count: int,
    *,
    ocf: bool = True,
    cof: bool = False,
    lin: bool = False,
    mag_inc: bool = False,
    mag_dec: bool = False,
    parity_error: bool = False,
) -> int:
    """The 16-bit word an encoder clocks out for ``count`` and these status bits."""
    if not 0 <= count <= 0x3FF:
        raise ValueError(f"count {count} outside 0..1023")
    word = (count << 6) | (_OCF * ocf) | (_COF * cof) | (_LIN * lin) | (_INC * mag_inc) | (_DEC * mag_dec)
    if word.bit_count() % 2:
        word |= _PAR
    if parity_error:
        word ^= _PAR
    return word
