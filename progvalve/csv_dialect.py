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

A small file is decoded whole (:func:`decode`, :func:`split_lines`); a large one is read in
chunks by :class:`TextSource`, with the same checks and the same line numbers.

Every function takes the error class of its caller (a :class:`~progvalve.errors.CsvFileError`),
so a flow map's problem is a ``FlowMapError`` and a log's a ``MeasuredLogError``, each with
the line and column.
"""

from __future__ import annotations

import codecs
import csv
import io
import math
import os
import re
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Protocol

from progvalve.errors import CsvFileError

__all__ = [
    "DELIMITERS",
    "UNIT_HEADER",
    "ByteStream",
    "Decoded",
    "Lines",
    "Source",
    "TextSource",
    "choose_delimiter",
    "decode",
    "encoding_error",
    "latin1_note",
    "parse_number",
    "sort_lines",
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


CHUNK_BYTES = 1024 * 1024
"""Bytes read at a time from a file (and characters at a time from a text) read in chunks."""
_UTF8_BOM = b"\xef\xbb\xbf"
_UTF16_BOMS = (b"\xff\xfe", b"\xfe\xff")


class ByteStream(Protocol):
    """A seekable binary file: an open file, a spooled upload, :class:`io.BytesIO`."""

    def read(self, size: int = -1, /) -> bytes: ...
    def seek(self, offset: int, whence: int = 0, /) -> int: ...


Source = bytes | bytearray | memoryview | str | os.PathLike[str] | ByteStream
"""What a reader takes: the file's bytes, its already decoded text, a path or a binary file."""


@dataclass(frozen=True)
class Decoded:
    """The text of a file and how it was decoded."""

    text: str
    """The whole text (empty for a :class:`TextSource`, whose text is read in pieces)."""
    latin1: bool = False
    """Not UTF-8: read as Latin-1."""
    bad_byte: tuple[int, int, int] | None = None
    """(line, offset, byte) of the first non-UTF-8 byte of a Latin-1 read."""
    bad_lines: frozenset[int] = frozenset()
    """Lines with bytes >= 0x80 in a Latin-1 read."""


class _Breaks:
    """Running count of the line breaks (CRLF, CR or LF) of a text read in pieces."""

    def __init__(self) -> None:
        self.count = 0
        self._cr = False  # the last piece ended with CR: an LF next completes a CRLF

    def add(self, piece: str) -> None:
        if not piece:
            return
        n = piece.count("\n") + piece.count("\r") - piece.count("\r\n")
        if self._cr and piece[0] == "\n":
            n -= 1
        self.count += n
        self._cr = piece[-1] == "\r"

    def copy(self) -> _Breaks:
        out = _Breaks()
        out.count, out._cr = self.count, self._cr
        return out


def _nul_error(error: ErrorType, line: int) -> CsvFileError:
    return error(
        "contains NUL characters: not a text CSV (a UTF-16 file needs its byte-order mark)",
        line=line,
    )


def too_large(error: ErrorType, size: int, max_bytes: int) -> CsvFileError:
    """The refusal of a file over the size limit."""
    return error(f"file is {size} bytes, more than the limit of {max_bytes} bytes")


def _byte_chunks(stream: ByteStream, skip: int = 0) -> Iterator[bytes]:
    stream.seek(skip)
    while chunk := stream.read(CHUNK_BYTES):
        yield chunk


def _text_pieces(text: str) -> Iterator[str]:
    for i in range(0, len(text), CHUNK_BYTES):
        yield text[i : i + CHUNK_BYTES]


def _check_text(pieces: Iterable[str], error: ErrorType) -> int:
    """The number of physical lines of the text; ``error`` naming the line of its first NUL
    character if it has one."""
    breaks = _Breaks()
    for piece in pieces:
        nul = piece.find("\x00")
        if nul >= 0:
            breaks.add(piece[:nul])
            raise _nul_error(error, breaks.count + 1)
        breaks.add(piece)
    return breaks.count + 1


def _check_decoding(
    chunks: Iterable[bytes], codec: str, skip: int, error: ErrorType
) -> tuple[UnicodeDecodeError, int, int, int] | int:
    """Decode the whole file in pieces: the first failure as (exception, offset in the file,
    line by LF count, the byte there), else the number of physical lines. A NUL character
    raises ``error``, but only once the whole file decoded (a decoding failure comes first)."""
    decoder = codecs.getincrementaldecoder(codec)()
    pos, newlines, nul_line = skip, 0, None
    breaks = _Breaks()
    final = False
    it = iter(chunks)
    while not final:
        chunk = next(it, None)
        final = chunk is None
        data = b"" if chunk is None else chunk
        pending: bytes = decoder.getstate()[0]
        try:
            piece = decoder.decode(data, final=final)
        except UnicodeDecodeError as exc:
            buffered = pending + data
            offset = pos - len(pending) + exc.start
            line = newlines - pending.count(b"\n") + buffered.count(b"\n", 0, exc.start) + 1
            return exc, offset, line, buffered[exc.start]
        pos += len(data)
        newlines += data.count(b"\n")
        if nul_line is None:
            nul = piece.find("\x00")
            if nul >= 0:
                prefix = breaks.copy()
                prefix.add(piece[:nul])
                nul_line = prefix.count + 1
        breaks.add(piece)
    if nul_line is not None:
        raise _nul_error(error, nul_line)
    return breaks.count + 1


@dataclass(frozen=True)
class _Encoding:
    codec: str | None
    """None: the source is already text."""
    lines: int
    """Physical lines of the text."""
    skip: int = 0
    """Bytes of a UTF-8 byte-order mark before the text."""
    bad_byte: tuple[int, int, int] | None = None


def _choose_encoding(
    head: bytes, chunks: Callable[[int], Iterable[bytes]], error: ErrorType
) -> _Encoding:
    """UTF-8 (a BOM skipped), UTF-16 with a BOM, else Latin-1; ``chunks(skip)`` reads the
    file from byte ``skip`` on. Raises ``error`` for a broken UTF-16 file or NUL characters."""
    if head.startswith(_UTF16_BOMS):
        checked = _check_decoding(chunks(0), "utf-16", 0, error)
        if not isinstance(checked, int):
            exc, offset, line, _byte = checked
            raise error(
                f"starts with a UTF-16 byte-order mark but is not valid UTF-16 ({exc.reason} "
                f"at offset {offset}); save the file as UTF-8",
                line=line,
            )
        return _Encoding("utf-16", checked)
    skip = len(_UTF8_BOM) if head.startswith(_UTF8_BOM) else 0
    checked = _check_decoding(chunks(skip), "utf-8", skip, error)
    if isinstance(checked, int):
        return _Encoding("utf-8", checked, skip)
    _exc, offset, line, byte = checked
    lines = _check_decoding(chunks(0), "latin-1", 0, error)
    assert isinstance(lines, int)  # every byte is a Latin-1 character
    return _Encoding("latin-1", lines, 0, (line, offset, byte))


def decode(data: bytes | str, max_bytes: int, error: ErrorType) -> Decoded:
    """Text of the file: UTF-8 (BOM allowed), UTF-16 with a BOM, else Latin-1.

    Raises ``error`` for a file over ``max_bytes``, a broken UTF-16 file or NUL characters.
    A file too large to hold as text is read in pieces by :class:`TextSource` instead.
    """
    if isinstance(data, str):
        size = len(data.encode("utf-8", errors="surrogatepass"))
        if size > max_bytes:
            raise too_large(error, size, max_bytes)
        text = data.removeprefix("\ufeff")
        _check_text([text], error)
        return Decoded(text)
    data = bytes(data)
    if len(data) > max_bytes:
        raise too_large(error, len(data), max_bytes)
    enc = _choose_encoding(
        data[:3],
        lambda skip: (data[i : i + CHUNK_BYTES] for i in range(skip, len(data), CHUNK_BYTES)),
        error,
    )
    assert enc.codec is not None
    text = str(memoryview(data)[enc.skip :], enc.codec)
    if enc.codec == "utf-16":
        text = text.removeprefix("\ufeff")
    if enc.bad_byte is None:
        return Decoded(text)
    bad_lines = frozenset(
        n for n, raw in enumerate(LINE_BREAK.split(text), start=1) if not raw.isascii()
    )
    return Decoded(text, latin1=True, bad_byte=enc.bad_byte, bad_lines=bad_lines)


class TextSource:
    """A file's text read in pieces, for files too large to hold whole as text (or as lines).

    Opening it reads the file once to check what :func:`decode` checks (the size limit, the
    encoding, NUL characters); :meth:`lines` then reads and decodes it again, a chunk of
    :data:`CHUNK_BYTES` at a time, and gives its physical lines in batches. Use it as a
    context manager (a path is opened and closed by it).
    """

    def __init__(self, data: Source, max_bytes: int, error: ErrorType) -> None:
        self._error = error
        self._text: str | None = None
        self._stream: ByteStream | None = None
        self._close: Callable[[], None] | None = None
        self._bad_lines: set[int] = set()
        self.size = 0
        """The file's size in bytes (UTF-8 bytes of a text)."""
        if isinstance(data, str):
            size = sum(
                len(piece.encode("utf-8", errors="surrogatepass")) for piece in _text_pieces(data)
            )
            if size > max_bytes:
                raise too_large(error, size, max_bytes)
            self._text = data
            self.size = size
            self._encoding = _Encoding(None, _check_text(self.pieces(), error))
            return
        if isinstance(data, bytes | bytearray | memoryview):
            stream: ByteStream = io.BytesIO(data)
        elif isinstance(data, os.PathLike):
            f = open(os.fspath(data), "rb")  # noqa: SIM115 - closed by close()
            stream, self._close = f, f.close
        else:
            stream = data
        self._stream = stream
        try:
            size = stream.seek(0, io.SEEK_END)
            if size > max_bytes:
                raise too_large(error, size, max_bytes)
            self.size = size
            stream.seek(0)
            head = stream.read(3)
            self._encoding = _choose_encoding(head, lambda skip: _byte_chunks(stream, skip), error)
        except BaseException:
            self.close()
            raise

    def __enter__(self) -> TextSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._close is not None:
            self._close()
            self._close = None

    @property
    def line_count(self) -> int:
        """Physical lines of the file (as :func:`split_lines` numbers them)."""
        return self._encoding.lines

    def max_rows(self, n_fields: int) -> int:
        """Most data lines of ``n_fields`` fields the file can hold: each has ``n_fields - 1``
        separators and a line break, and no more lines than the file has."""
        return min(self.line_count, (self.size + 1) // max(n_fields, 1) + 1)

    @property
    def latin1(self) -> bool:
        """Not UTF-8: read as Latin-1."""
        return self._encoding.bad_byte is not None

    def pieces(self) -> Iterator[str]:
        """The decoded text, in pieces of about :data:`CHUNK_BYTES` (a BOM removed)."""
        if self._text is not None:
            text = self._text
            first = True
            for piece in _text_pieces(text):
                yield piece.removeprefix("\ufeff") if first else piece
                first = False
            return
        assert self._stream is not None and self._encoding.codec is not None
        decoder = codecs.getincrementaldecoder(self._encoding.codec)()
        strip = self._encoding.codec == "utf-16"  # a second mark after the decoder's own
        chunks = _byte_chunks(self._stream, self._encoding.skip)
        while True:
            chunk = next(chunks, None)
            piece = decoder.decode(b"" if chunk is None else chunk, final=chunk is None)
            if strip and piece:
                piece, strip = piece.removeprefix("\ufeff"), False
            if piece:
                yield piece
            if chunk is None:
                return

    def lines(self) -> Iterator[tuple[int, list[str]]]:
        """The physical lines (split at CRLF, CR or LF, as :func:`split_lines` does) in
        batches: (1-based number of the batch's first line, its lines)."""
        line_no, carry = 1, ""
        for piece in self.pieces():
            buf = carry + piece
            held = ""
            if buf.endswith("\r"):  # an LF may follow in the next piece: one CRLF
                buf, held = buf[:-1], "\r"
            parts = LINE_BREAK.split(buf)
            carry = parts.pop() + held
            if parts:
                self._note_bad(line_no, parts)
                yield line_no, parts
                line_no += len(parts)
        parts = LINE_BREAK.split(carry)
        self._note_bad(line_no, parts)
        yield line_no, parts

    def _note_bad(self, first: int, lines: list[str]) -> None:
        if self.latin1:
            self._bad_lines.update(n for n, t in enumerate(lines, first) if not t.isascii())

    def decoded(self) -> Decoded:
        """How the file was decoded, with the non-ASCII lines read so far (for
        :func:`encoding_error` and :func:`latin1_note`)."""
        return Decoded(
            "",
            latin1=self.latin1,
            bad_byte=self._encoding.bad_byte,
            bad_lines=frozenset(self._bad_lines),
        )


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


def sort_lines(out: Lines, first_line_no: int, lines: Iterable[str], error: ErrorType) -> int:
    """Sort consecutive physical lines (the first numbered ``first_line_no``) into ``out``:
    ``#`` comments and blank lines out, an optional ``sep=`` line, the first other line is
    the header, the rest data (appended to ``out.body``). Returns the number of data lines
    added. Called once per batch of a file read in pieces, or once for a whole text."""
    added = 0
    for line_no, line in enumerate(lines, start=first_line_no):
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
        added += 1
    return added


def split_lines(text: str, error: ErrorType) -> Lines:
    """Sort the lines of ``text`` (:func:`sort_lines`)."""
    out = Lines()
    sort_lines(out, 1, LINE_BREAK.split(text), error)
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
