"""CSV files of poses: reading tagged poses for import, counts for prediction.

Every problem is an :class:`~calibrate.errors.InputError` naming the file and
the line.  Files are read as a stream, never whole: :class:`PoseCsv` hands
out checked poses in chunks (the caller stores them inside one transaction
and rolls it back on the first error, so a file is imported whole or not at
all) and keeps the SHA-256 of every byte it read, so a pipe (``-``) or a
FIFO is hashed as well as a file.

Import files have a header row and the columns ``count1,count2,count3``
plus either ``hole,height_mm`` (a plate tag, e.g. ``C7,40``) or
``x_m,y_m,z_m`` (the tip position in frame 0, metres, which must be within
the arm's reach and on the plate); ``elbow`` (``up``/``down``) and ``note``
are optional.  Column names are matched without regard to case or
surrounding spaces; other columns are ignored.  Counts are ASCII digits.
"""

from __future__ import annotations

import csv
import hashlib
import io
import re
import stat
import sys
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, TextIO

import numpy as np

from calibrate.arm import ArmModel
from calibrate.errors import InputError
from calibrate.kinematics import float3
from calibrate.station import PlateHole, StationConfig, plate_hole, target_problem
from daq.numbers import MAX_DIGITS, parse_float, parse_int
from daq.store.storage import PoseRecord

COUNT_COLUMNS = ("count1", "count2", "count3")
XYZ_COLUMNS = ("x_m", "y_m", "z_m")
TAG_COLUMNS = ("hole", "height_mm")
STDIN = "-"
"""The file name that means standard input."""

CHUNK_ROWS = 10_000
"""Poses per chunk handed to the caller (bounds the memory an import needs)."""


class _RowError(Exception):
    """A bad cell; the caller adds the line number."""


@dataclass(frozen=True)
class CountsTable:
    """The rows of a counts CSV, kept as read, with their counts as an array."""

    fieldnames: tuple[str, ...]
    rows: tuple[dict[str, str], ...]
    counts: np.ndarray  # (N, 3) int


def source_name(path: str | Path) -> str:
    """How a file is named in messages (``-`` is standard input)."""
    return "standard input" if str(path) == STDIN else str(path)


class _HashingReader(io.RawIOBase):
    """A binary stream that hashes every byte read through it."""

    def __init__(self, raw: BinaryIO):
        self.raw = raw
        self.hash = hashlib.sha256()

    def readable(self) -> bool:
        return True

    def readinto(self, buffer) -> int:
        data = self.raw.read(len(buffer))
        n = len(data)
        buffer[:n] = data
        self.hash.update(data)
        return n


def _first_unclosed_quote(lines: Sequence[str], first_line: int) -> int | None:
    """The line where a quoted field that is never closed opens, or None.

    ``lines`` are the lines of one record as read, ``first_line`` the number
    of its first line.  Default CSV dialect: a quote opens a field only at
    its start, and ``""`` inside a quoted field is a quote.
    """
    start, plain, quoted, quote_in_quoted = range(4)
    state, opened = start, None
    for number, line in enumerate(lines, start=first_line):
        for ch in line:
            if state == quoted:
                if ch == '"':
                    state = quote_in_quoted
            elif ch in ",\r\n":
                state = start
            elif state == start and ch == '"':
                state, opened = quoted, number
            elif state == quote_in_quoted and ch == '"':
                state = quoted
            else:
                state = plain
    return opened if state == quoted else None


_UNDECODED = re.compile("[\udc80-\udcff]")


MAX_LINE_CHARS = 1 << 16
"""The longest line read (a pose row has about 100 characters): a longer one is refused unread."""


class _CsvStream:
    """A CSV file (or standard input) read line by line.

    Iterating gives ``(line, cells)`` for every non-blank record, the header
    first; ``sha256`` is the hash of every byte read so far (of the whole
    file once the iteration has ended).  A CSV syntax error, an unreadable
    file or text that is not UTF-8 is an :class:`InputError` naming the line;
    an unclosed quote names the line where the quote opened.
    """

    def __init__(self, path: str | Path, suffix: str = ""):
        self.path = path
        self.name = source_name(path)
        self.suffix = suffix
        if str(path) == STDIN:
            raw: BinaryIO = sys.stdin.buffer
            self._owned = None
        else:
            p = Path(path)
            try:
                kind = p.stat().st_mode
            except OSError:
                kind = 0
            if stat.S_ISCHR(kind) or stat.S_ISBLK(kind) or stat.S_ISSOCK(kind):
                raise InputError(f"{p} is a device, not a CSV file")
            try:
                raw = self._owned = p.open("rb")
            except FileNotFoundError as err:
                raise InputError(f"file {p} does not exist") from err
            except IsADirectoryError as err:
                raise InputError(f"{p} is a directory, not a CSV file") from err
            except OSError as err:
                raise InputError(f"file {p} cannot be read: {err.strerror}") from err
        self._hashing = _HashingReader(raw)
        # bytes that are not UTF-8 decode to lone surrogates, found line by line (so the message names the line)
        self._text = io.TextIOWrapper(io.BufferedReader(self._hashing, 1 << 16), encoding="utf-8-sig",
                                      errors="surrogateescape", newline="")
        self._pending: list[str] = []
        self.reader = csv.reader(self._lines(), strict=True)

    @property
    def sha256(self) -> str:
        return self._hashing.hash.hexdigest()

    def close(self) -> None:
        if self._owned is not None:
            self._owned.close()

    def __enter__(self) -> _CsvStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _lines(self) -> Iterator[str]:
        pending = self._pending
        number = 0
        while True:
            line = self._text.readline(MAX_LINE_CHARS + 1)
            if not line:
                return
            number += 1
            if len(line) > MAX_LINE_CHARS:
                raise InputError(f"{self.name} line {number}: longer than {MAX_LINE_CHARS} characters: not a "
                                 f"pose row{self.suffix}")
            if not line.isascii() and _UNDECODED.search(line):
                raise InputError(f"{self.name} line {number}: not UTF-8 text{self.suffix}")
            pending.append(line)
            yield line

    def __iter__(self) -> Iterator[tuple[int, list[str]]]:
        reader, pending = self.reader, self._pending
        while True:
            first = reader.line_num + 1
            try:
                cells = next(reader)
            except StopIteration:
                return
            except csv.Error as err:
                opened = _first_unclosed_quote(pending, first)
                if opened is not None:
                    raise InputError(
                        f"{self.name} line {opened}: a quote opened on this line is never closed{self.suffix}"
                    ) from err
                raise InputError(f"{self.name} line {reader.line_num}: not valid CSV: {err}{self.suffix}") from err
            except OSError as err:
                raise InputError(f"{self.name} cannot be read: {err.strerror}") from err
            pending.clear()
            if not cells or all(not c.strip() for c in cells):
                continue  # blank line
            yield reader.line_num, cells


def _header(stream: _CsvStream, rows: Iterator[tuple[int, list[str]]]) -> list[str]:
    try:
        return next(rows)[1]
    except StopIteration:
        raise InputError(f"{stream.name} is empty: a header row and at least one row are needed") from None


def _names(stream: _CsvStream, header: list[str]) -> dict[str, str]:
    """Normalised column name -> name as written."""
    names: dict[str, str] = {}
    for name in header:
        key = name.strip().lower()
        if not key:
            continue
        if key in names:
            raise InputError(f"{stream.name} line 1: column {key!r} appears twice in the header")
        names[key] = name
    return names


def _require(stream: _CsvStream, names: dict[str, str] | Sequence[str], columns: Sequence[str]) -> None:
    missing = [c for c in columns if c not in names]
    if missing:
        raise InputError(
            f"{stream.name} line 1: missing column{'s' if len(missing) > 1 else ''} {', '.join(missing)}"
        )


def _count(row: dict[str, str], col: str, counts_per_turn: int) -> int:
    text = row[col]
    if not text:
        raise _RowError(f"{col} is empty")
    if text.isascii() and text.isdigit() and len(text) <= MAX_DIGITS:  # what nearly every row holds:
        value = int(text)  # ASCII digits alone, which parse_int reads the same, at a third of its cost
    else:
        try:
            value = parse_int(text)
        except ValueError:
            raise _RowError(f"{col} {text!r} is not a whole number (ASCII digits 0-9)") from None
    if not 0 <= value < counts_per_turn:
        raise _RowError(f"{col} {value} is outside 0..{counts_per_turn - 1}")
    return value


def _number(row: dict[str, str], col: str) -> float:
    text = row[col]
    if not text:
        raise _RowError(f"{col} is empty")
    try:
        return parse_float(text)
    except ValueError:
        if text.lstrip("+-").lower() in ("nan", "inf", "infinity"):
            raise _RowError(f"{col} {text!r} is not a finite number") from None
        raise _RowError(f"{col} {text!r} is not a number (ASCII digits, like 0.25 or -1e-3)") from None


IMPORT_SUFFIX = "; nothing was imported"


class PoseCsv:
    """An import file, read as a stream of checked poses.

    Use as a context manager; :meth:`chunks` gives lists of at most
    ``chunk_rows`` poses in file order, with their joint angles at the
    nominal encoder zeros and ``session_id`` unset.  Once the last chunk is
    out, ``rows`` is the number of poses and ``sha256`` the hash of the
    file's bytes.

    Raises (from :meth:`chunks`)
    ----------------------------
    InputError
        On the first bad row, naming its line (and, after reading the rest of
        the file, how many more are bad), a missing column, an empty file, a
        file with no rows, a CSV syntax error or text that is not UTF-8.  No
        chunk is given after the first bad row, so a caller that stores the
        chunks in one transaction and rolls it back on the error stores
        nothing.
    """

    def __init__(self, path: str | Path, station: StationConfig, chunk_rows: int | None = None):
        self.path = path
        self.name = source_name(path)
        self.station = station
        self.chunk_rows = CHUNK_ROWS if chunk_rows is None else int(chunk_rows)
        self.rows = 0
        self._stream = _CsvStream(path, suffix=IMPORT_SUFFIX)

    def __enter__(self) -> PoseCsv:
        return self

    def __exit__(self, *exc: object) -> None:
        self._stream.close()

    @property
    def sha256(self) -> str:
        return self._stream.sha256

    def chunks(self) -> Iterator[list[PoseRecord]]:
        stream = self._stream
        records = iter(stream)
        header = _header(stream, records)
        names = _names(stream, header)
        _require(stream, names, COUNT_COLUMNS)
        has_tag = all(c in names for c in TAG_COLUMNS)
        has_xyz = all(c in names for c in XYZ_COLUMNS)
        if not has_tag and not has_xyz:
            raise InputError(
                f"{stream.name} line 1: missing columns: either hole,height_mm or x_m,y_m,z_m is needed"
            )
        keys = [h.strip().lower() for h in header]
        width = len(header)
        errors: list[tuple[int, str]] = []
        chunk: list[dict[str, object]] = []
        holes: dict[tuple[str, float], PlateHole] = {}  # the plate has few holes; files repeat them
        for line, cells in records:
            if len(cells) != width:
                errors.append((line, f"has {len(cells)} fields but the header has {width}"))
                continue
            row = {k: c.strip() for k, c in zip(keys, cells) if k}
            try:
                pose = _pose_from_row(row, self.station, has_tag, has_xyz, holes)
            except (_RowError, InputError) as err:  # InputError: plate_hole's message
                errors.append((line, str(err)))
                continue
            if errors:
                continue  # keep reading only to count the bad rows
            chunk.append(pose)
            if len(chunk) >= self.chunk_rows:
                yield self._records(chunk)
                chunk = []
        if errors:
            _fail(stream.name, errors)
        if chunk:
            yield self._records(chunk)
        if not self.rows:
            raise InputError(f"{stream.name} has a header but no rows{IMPORT_SUFFIX}")

    def _records(self, poses: list[dict[str, object]]) -> list[PoseRecord]:
        counts = np.array([(p["count1"], p["count2"], p["count3"]) for p in poses], dtype=int)
        angles = ArmModel.nominal(self.station).angles_deg(counts)
        self.rows += len(poses)
        return [
            PoseRecord.model_validate(
                {**p, "angle1_deg": float(a[0]), "angle2_deg": float(a[1]), "angle3_deg": float(a[2])})
            for p, a in zip(poses, angles.tolist())
        ]


def _fail(name: str, errors: list[tuple[int, str]]) -> None:
    line, message = errors[0]
    more = f" (and {len(errors) - 1} more bad row{'s' if len(errors) > 2 else ''})" if len(errors) > 1 else ""
    raise InputError(f"{name} line {line}: {message}{more}{IMPORT_SUFFIX}")


def read_pose_csv(path: str | Path, station: StationConfig) -> list[PoseRecord]:
    """Every pose of an import file, checked (see :class:`PoseCsv`), in file order."""
    with PoseCsv(path, station) as f:
        return [r for chunk in f.chunks() for r in chunk]


def _pose_from_row(
    row: dict[str, str], station: StationConfig, has_tag: bool, has_xyz: bool,
    holes: dict[tuple[str, float], PlateHole] | None = None,
) -> dict[str, object]:
    cpt = station.encoders.counts_per_turn
    counts = [_count(row, c, cpt) for c in COUNT_COLUMNS]
    hole_text = row.get("hole", "") if has_tag else ""
    xyz_given = has_xyz and any(row[c] for c in XYZ_COLUMNS)
    hole = height = None
    if hole_text:
        height = _number(row, "height_mm")
        tagged = holes.get((hole_text, height)) if holes is not None else None
        if tagged is None:
            tagged = plate_hole(station.plate, hole_text, height)
            if holes is not None:
                holes[(hole_text, height)] = tagged
        hole, xyz = tagged.label, tagged.position_m
        if xyz_given:
            given = [_number(row, c) for c in XYZ_COLUMNS]
            tol = station.plate.hole_tolerance_m + 1e-6
            if max(abs(g - t) for g, t in zip(given, xyz)) > tol:
                raise _RowError(
                    f"x_m,y_m,z_m ({', '.join(f'{g:g}' for g in given)}) are not hole {hole} at "
                    f"{height:g} mm ({', '.join(f'{t:g}' for t in xyz)})"
                )
    elif xyz_given:
        xyz = float3(_number(row, c) for c in XYZ_COLUMNS)
        if has_tag and row.get("height_mm"):
            raise _RowError("height_mm is given without a hole")
        why = target_problem(station, xyz)
        if why:
            raise _RowError(f"x_m,y_m,z_m ({', '.join(f'{v:g}' for v in xyz)}) {why}")
    else:
        raise _RowError("neither a hole nor x_m,y_m,z_m is given" if has_tag and has_xyz
                        else ("hole is empty" if has_tag else "x_m,y_m,z_m are empty"))
    elbow_text = row.get("elbow", "").lower()
    if elbow_text not in ("", "up", "down"):
        raise _RowError(f"elbow {row['elbow']!r} is neither 'up' nor 'down'")
    return {
        "hole": hole, "height_mm": height, "x_m": xyz[0], "y_m": xyz[1], "z_m": xyz[2],
        "elbow": elbow_text or None, "count1": counts[0], "count2": counts[1], "count3": counts[2],
        "note": row.get("note") or None,
    }


def read_counts_csv(path: str | Path, counts_per_turn: int) -> CountsTable:
    """Read a CSV with ``count1,count2,count3`` columns, keeping every column.

    Raises
    ------
    InputError
        On a missing column, a bad count (naming its line) or an empty file.
    """
    with _CsvStream(path) as stream:
        records = iter(stream)
        header = [h.strip() for h in _header(stream, records)]
        keys = [h.lower() for h in header]
        _require(stream, keys, COUNT_COLUMNS)
        if len({k for k in keys if k}) != len([k for k in keys if k]):
            raise InputError(f"{stream.name} line 1: a column name appears twice in the header")
        rows: list[dict[str, str]] = []
        counts: list[list[int]] = []
        for line, cells in records:
            if len(cells) != len(header):
                raise InputError(f"{stream.name} line {line}: has {len(cells)} fields but the header has {len(header)}")
            by_key = {k: c.strip() for k, c in zip(keys, cells)}
            try:
                counts.append([_count(by_key, c, counts_per_turn) for c in COUNT_COLUMNS])
            except _RowError as err:
                raise InputError(f"{stream.name} line {line}: {err}") from None
            rows.append(dict(zip(header, cells)))
    if not rows:
        raise InputError(f"{stream.name} has a header but no rows")
    return CountsTable(tuple(header), tuple(rows), np.array(counts, dtype=int).reshape(-1, 3))


FORMULA_LEADS = ("=", "+", "-", "@", "\t", "\r")
"""A cell starting with one of these is read as a formula by a spreadsheet (OWASP: CSV injection)."""
_PLAIN_NUMBER = re.compile(r"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")


def spreadsheet_safe(value: object) -> object:
    """A CSV cell a spreadsheet shows as text: a leading ``'`` before a formula lead.

    Text starting with ``=``, ``+``, ``-``, ``@``, a tab or a CR gets a ``'`` in
    front (what spreadsheets take as "this is text"); a plain ASCII number
    (``-0.512``, ``+3e-4``) is left as it is, since a spreadsheet reads it as
    the number.  Anything but a string is returned unchanged.
    """
    if isinstance(value, str) and value.startswith(FORMULA_LEADS) and not _PLAIN_NUMBER.fullmatch(value):
        return "'" + value
    return value


def write_csv(stream: TextIO, fieldnames: Sequence[str], rows: Iterable[Mapping[str, object]]) -> None:
    """Write rows as CSV with a header (``\\n`` line ends), every text cell :func:`spreadsheet_safe`."""
    writer = csv.DictWriter(stream, fieldnames=[str(spreadsheet_safe(f)) for f in fieldnames],
                            lineterminator="\n")
    writer.writeheader()
    names = list(fieldnames)
    writer.writerows({str(spreadsheet_safe(k)): spreadsheet_safe(row.get(k)) for k in names if k in row}
                     for row in rows)
