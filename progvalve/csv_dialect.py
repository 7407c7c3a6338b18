"""The CSV dialects that spreadsheets, catalogues and data loggers write, shared by every file
the library reads: flow maps (:mod:`progvalve.flowmap_csv`) and measured logs
(:mod:`progvalve.measured_log`).

What is recognised (docs/model/flowmaps.md, §Dialects):

* encodings: UTF-8 with or without a byte-order mark, UTF-16 with one, or, failing UTF-8,
  Latin-1 (the reader adds a warning, and an error on a line holding non-UTF-8 bytes blames
  the encoding);
* line ends CRLF, CR or LF; blank lines skipped; lines starting with ``#`` are comments;
* field separators ``,``, ``;`` or tab, named by an Excel ``sep=`` first line or chosen as the
  one under which the header has the most known columns;
* decimal commas (``0,56``) in ``;``-separated files only; quoted fields.

Every function takes the error class of its caller (a :class:`~progvalve.errors.CsvFileError`),
so a flow map's problem is a ``FlowMapError`` and a log's a ``MeasuredLogError``, each with
the line and column.
"""

from __future__ import annotations

import csv
import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field

from progvalve.errors import CsvFileError

__all__ = [
    "DELIMITERS",
    "UNIT_HEADER",
    "Decoded",
    "Lines",
    "choose_delimiter",
    "decode",
    "encoding_error",
    "latin1_note",
    "parse_number",
    "split_fields",
    "split_lines",
]

ErrorType = type[CsvFileError]

LINE_BREAK = re.compile(r"\r\n|\r|\n")
NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")
"""A plain decimal number (no thousands separators, no ``nan``/``inf``, no underscores)."""
DECIMAL_COMMA = re.compile(r"[+-]?(?:\d+,?\d*|,\d+)(?:[eE][+-]?\d+)?")
DELIMITERS = (",", ";", "\t")
"""Field separators recognised in the header; a decimal comma is read only with ``;``."""
SEP_DIRECTIVE = re.compile(r"\s*sep=(.)\s*", re.IGNORECASE)
"""Excel's optional first line ``sep=;`` naming the separator."""
UNIT_HEADER = re.compile(r"(?P<name>[^\[\]()]*?)\s*[\[(]\s*(?P<unit>[^\[\]()]*?)\s*[\])]\s*")
"""A header field with its unit in brackets: ``Q [l/min]``, ``dp (bar)``."""


@dataclass(frozen=True)
class Decoded:
    """The text of a file and how it was decoded."""

    text: str
    latin1: bool = False
    """Not UTF-8: read as Latin-1."""
    bad_byte: tuple[int, int, int] | None = None
    """(line, offset, byte) of the first non-UTF-8 byte of a Latin-1 read."""
    bad_lines: frozenset[int] = frozenset()
    """Lines with bytes >= 0x80 in a Latin-1 read."""


def decode(data: bytes | str, max_bytes: int, error: ErrorType) -> Decoded:
    """Text of the file: UTF-8 (BOM allowed), UTF-16 with a BOM, else Latin-1.

    Raises ``error`` for a file over ``max_bytes``, a broken UTF-16 file or NUL characters.
    """
    if isinstance(data, str):
        size = len(data.encode("utf-8", errors="surrogatepass"))
    else:
        data = bytes(data)
        size = len(data)
    if size > max_bytes:
        raise error(f"file is {size} bytes, more than the limit of {max_bytes} bytes")
    if isinstance(data, str):
        return Decoded(_text_checked(data.removeprefix("\ufeff"), error))
    if data.startswith((b"\xff\xfe", b"\xfe\xff")):
        try:
            return Decoded(_text_checked(data.decode("utf-16").removeprefix("\ufeff"), error))
        except UnicodeDecodeError as exc:
            raise error(
                f"starts with a UTF-16 byte-order mark but is not valid UTF-16 ({exc.reason} "
                f"at offset {exc.start}); save the file as UTF-8",
                line=data.count(b"\n", 0, exc.start) + 1,
            ) from None
    try:
        return Decoded(_text_checked(data.decode("utf-8-sig"), error))
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        bad_byte = (line, exc.start, data[exc.start])
    text = _text_checked(data.decode("latin-1"), error)
    bad_lines = frozenset(
        n
        for n, raw in enumerate(LINE_BREAK.split(text), start=1)
        if any(ord(ch) >= 0x80 for ch in raw)
    )
    return Decoded(text, latin1=True, bad_byte=bad_byte, bad_lines=bad_lines)


def encoding_error(decoded: Decoded, exc: CsvFileError) -> CsvFileError:
    """The error to raise for ``exc`` found in a file read as Latin-1 (``decoded.latin1``).

    When the refused line holds non-UTF-8 bytes, the encoding is the likelier culprit and the
    error says so; otherwise ``exc``'s message gains a note on the encoding.
    """
    assert decoded.bad_byte is not None
    bad_line, offset, byte = decoded.bad_byte
    error = type(exc)
    if exc.line is None or exc.line in decoded.bad_lines:
        return error(
            f"not valid UTF-8 (byte 0x{byte:02x} at offset {offset}); read as Latin-1 "
            f"it is refused too: {exc}; save the file as UTF-8",
            line=bad_line,
        )
    return error(
        f"{exc.message} (the file is not valid UTF-8 and was read as Latin-1)",
        line=exc.line,
        column=exc.column,
    )


def latin1_note(decoded: Decoded) -> str:
    """The warning of a file accepted after a Latin-1 read."""
    assert decoded.bad_byte is not None
    bad_line, _offset, byte = decoded.bad_byte
    return (
        f"the file is not valid UTF-8 (byte 0x{byte:02x} on line {bad_line}); it was read "
        "as Latin-1 (ISO 8859-1): check the text of its comments and header"
    )


def _text_checked(text: str, error: ErrorType) -> str:
    nul = text.find("\x00")
    if nul >= 0:
        raise error(
            "contains NUL characters: not a text CSV (a UTF-16 file needs its byte-order mark)",
            line=len(LINE_BREAK.split(text[:nul])),
        )
    return text


@dataclass
class Lines:
    """A file's lines sorted: comments, the header and the data lines (with their numbers)."""

    comments: list[str] = field(default_factory=list)
    delimiter: str | None = None
    """The separator named by a ``sep=`` line, if any."""
    header: str | None = None
    header_line: int = 0
    body: list[tuple[int, str]] = field(default_factory=list)
    """Data lines after the header: (1-based physical line number, text)."""


def split_lines(text: str, error: ErrorType) -> Lines:
    """Sort the lines of ``text``: ``#`` comments and blank lines out, an optional ``sep=``
    line, the first other line is the header, the rest data."""
    out = Lines()
    for line_no, line in enumerate(LINE_BREAK.split(text), start=1):
        stripped = line.strip()
        if not stripped:
            continue
        if stripped.startswith("#"):
            out.comments.append(stripped[1:].strip())
            continue
        if out.header is None:
            sep = SEP_DIRECTIVE.fullmatch(line)
            if sep is not None and out.delimiter is None:
                out.delimiter = sep.group(1)
                if out.delimiter not in DELIMITERS:
                    raise error(
                        f"unsupported separator {out.delimiter!r} in {stripped!r}; use ',', ';' "
                        "or a tab",
                        line=line_no,
                    )
                continue
            out.header, out.header_line = line, line_no
            continue
        out.body.append((line_no, line))
    return out


def split_fields(line: str, line_no: int, delimiter: str, error: ErrorType) -> list[str]:
    """The fields of one line (quoted fields as the csv module reads them)."""
    if '"' not in line:
        return line.split(delimiter)
    try:
        return next(csv.reader([line], delimiter=delimiter, strict=True))
    except csv.Error as exc:
        raise error(f"malformed CSV quoting: {exc}", line=line_no) from None


def choose_delimiter(
    line: str,
    line_no: int,
    delimiter: str | None,
    known: Callable[[str], bool],
    error: ErrorType,
) -> tuple[list[str], str]:
    """Header fields and the separator: ``delimiter`` if given, else the one under which
    the most fields are ``known`` (then the most fields, then the order of
    :data:`DELIMITERS`). ``known`` may raise ``error`` for a recognised quantity in an unknown
    unit: such a field counts as known (its unit is reported by the caller)."""
    if delimiter is not None:
        return split_fields(line, line_no, delimiter, error), delimiter
    best: tuple[int, int, int] | None = None
    chosen: tuple[list[str], str] = ([line], ",")
    for rank, sep in enumerate(DELIMITERS):
        try:
            fields = split_fields(line, line_no, sep, error)
        except CsvFileError:
            continue
        found = 0
        for f in fields:
            try:
                found += known(f)
            except CsvFileError:
                found += 1
        score = (found, len(fields), -rank)
        if best is None or score > best:
            best, chosen = score, (fields, sep)
    if best is None:  # the quoting is malformed under every separator
        split_fields(line, line_no, ",", error)
    return chosen


def parse_number(
    text: str, line_no: int, column: str, decimal_comma: bool, error: ErrorType
) -> float:
    """A plain decimal number (a decimal comma with ``decimal_comma``); ``error`` naming the
    line and column for anything else, NaN and infinities included."""
    s = text.strip()
    if decimal_comma and "," in s and DECIMAL_COMMA.fullmatch(s) is not None:
        s = s.replace(",", ".")
    if NUMBER.fullmatch(s) is None:
        if not s:
            raise error("not a number: '' (an empty cell)", line=line_no, column=column)
        try:
            value = float(s)
        except ValueError:
            value = 0.0  # not a number at all; reported below
        else:
            if not math.isfinite(value):
                raise error(f"non-finite number {s!r}", line=line_no, column=column)
        hint = ""
        if "," in s and not decimal_comma:
            hint = " (a decimal comma is read only in ';'-separated files)"
        elif "," in s and "." in s:
            hint = " (thousands separators are not supported)"
        raise error(f"not a number: {s!r}{hint}", line=line_no, column=column)
    value = float(s)
    if not math.isfinite(value):
        raise error(f"non-finite number {s!r}", line=line_no, column=column)
    return value + 0.0
