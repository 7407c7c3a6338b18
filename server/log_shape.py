"""A measured log's shape, checked before it is parsed: no line longer than
``PROGVALVE_MAX_LOG_LINE_BYTES``, no header with more columns than ``PROGVALVE_MAX_LOG_COLUMNS``.

The parser (:func:`progvalve.measured_log.read_measured_log`) holds a line whole, and a file
of one 49 MB line, or a header of a million columns, costs it a minute of CPU and hundreds of
MB. This scan reads the spooled upload once in chunks of 1 MiB, finds the line breaks with
numpy (CR, LF or CRLF, as the parser splits lines; UTF-16 files by their 16-bit units) and
stops at the first line over the limit, so such a file is refused with 422 naming the line
after reading about the limit's worth of it. The header is the first line that is neither
blank, a ``#`` comment nor an Excel ``sep=`` line; its columns are counted under whichever of
``,``, ``;`` and tab splits it most (a quoted separator counts too: the bound is
conservative).
"""

from __future__ import annotations

from typing import BinaryIO

import numpy as np

from progvalve.csv_dialect import DELIMITERS
from progvalve.errors import MeasuredLogError

CHUNK_BYTES = 1024 * 1024
_CR, _LF = 13, 10
_UTF16 = {b"\xff\xfe": "<u2", b"\xfe\xff": ">u2"}


def check_log_shape(f: BinaryIO, *, max_line_bytes: int, max_columns: int) -> None:
    """Raise :class:`MeasuredLogError` (with the 1-based line) for a line over
    ``max_line_bytes`` bytes or a header of more than ``max_columns`` columns; ``f`` is left
    at its start."""
    f.seek(0)
    head = f.read(2)
    dtype = _UTF16.get(head, "u1")
    unit = np.dtype(dtype).itemsize
    f.seek(0)
    line_no = 1  # the line the scan is in
    length = 0  # bytes of that line so far
    after_cr = False  # the previous chunk ended with CR (a LF next completes a CRLF)
    header: list[bytes] | None = []  # the pieces of the line being read until the header
    header_done = False
    carry = b""
    while True:
        raw = carry + f.read(CHUNK_BYTES)
        if not raw:
            break
        cut = len(raw) - len(raw) % unit
        raw, carry = raw[:cut], raw[cut:]
        units = np.frombuffer(raw, dtype=dtype)
        breaks = np.flatnonzero((units == _LF) | (units == _CR))
        # a LF right after a CR (in this chunk or at the end of the last) ends no line
        prev = np.empty(len(breaks), dtype=bool)
        if len(breaks):
            before = units[np.maximum(breaks - 1, 0)] == _CR
            before[breaks == 0] = after_cr
            prev = (units[breaks] == _LF) & before
        counted = ~prev
        start, k = 0, 0
        while not header_done and k < len(breaks):  # the lines before the header, one by one
            b = int(breaks[k])
            length += (b - start) * unit
            if length > max_line_bytes:
                _too_long(line_no, max_line_bytes)
            assert header is not None
            header.append(raw[start * unit : b * unit])
            text = _decode(b"".join(header), dtype)
            if _is_header(text):
                _check_columns(text, line_no, max_columns)
                header_done, header = True, None
            else:
                header = []
            line_no += int(counted[k])
            length, start, k = 0, b + 1, k + 1
        rest = breaks[k:]
        if len(rest):  # the other lines at once: their lengths from the gaps between breaks
            gaps = np.empty(len(rest), dtype=np.int64)
            gaps[0] = length + (int(rest[0]) - start) * unit
            gaps[1:] = (np.diff(rest) - 1) * unit
            lines = line_no + np.cumsum(counted[k:]) - counted[k:]
            over = np.flatnonzero(gaps > max_line_bytes)
            if len(over):
                _too_long(int(lines[over[0]]), max_line_bytes)
            line_no += int(counted[k:].sum())
            length, start = 0, int(rest[-1]) + 1
        after_cr = bool(len(units)) and units[-1] == _CR
        length += (len(units) - start) * unit
        if length > max_line_bytes:
            _too_long(line_no, max_line_bytes)
        if not header_done and header is not None:
            header.append(raw[start * unit :])
    if not header_done and header:
        text = _decode(b"".join(header), dtype)
        if _is_header(text):
            _check_columns(text, line_no, max_columns)
    f.seek(0)


def _decode(data: bytes, dtype: str) -> str:
    codec = {"<u2": "utf-16-le", ">u2": "utf-16-be"}.get(dtype, "latin-1")
    return data.decode(codec, errors="replace").lstrip("\ufeff").lstrip("\xef\xbb\xbf")


def _is_header(text: str) -> bool:
    stripped = text.strip()
    return bool(stripped) and not stripped.startswith("#") and not _is_sep_line(stripped)


def _is_sep_line(stripped: str) -> bool:
    return stripped.lower().startswith("sep=") and len(stripped) <= 5


def _check_columns(text: str, line_no: int, max_columns: int) -> None:
    n = max(text.count(sep) for sep in DELIMITERS) + 1
    if n > max_columns:
        raise MeasuredLogError(
            f"the header has {n:,} columns, more than this server's limit of {max_columns:,} "
            "(PROGVALVE_MAX_LOG_COLUMNS); export only the channels the log needs",
            line=line_no,
        )


def _too_long(line_no: int, max_line_bytes: int) -> None:
    raise MeasuredLogError(
        f"longer than this server's limit of {max_line_bytes:,} bytes per line "
        "(PROGVALVE_MAX_LOG_LINE_BYTES); is the file a CSV with one row per line?",
        line=line_no,
    )
