"""Measured logs read in chunks: the result and the refusal do not depend on where the chunks
end, on what the file is given as (bytes, text, path, open file), and a refusal is the one a
reading of the whole file reports (the earliest column, not the earliest line)."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import pytest
from numpy.testing import assert_array_equal

from progvalve import csv_dialect
from progvalve.errors import MeasuredLogError
from progvalve.measured_log import MeasuredLog, read_measured_log
from tests.progvalve.test_measured_log import _bad_logs, _edit, _log, _text

SMALL_CHUNKS = (1, 2, 3, 7, 64)
"""Chunk sizes (bytes, and characters of a text) that split lines, CRLFs and UTF-8 and UTF-16
characters at every place."""


def _outcome(data: Any, **kw: Any) -> tuple[Any, ...]:
    try:
        log = read_measured_log(data, max_current_ma=800.0, **kw)
    except MeasuredLogError as exc:
        return ("refused", str(exc), exc.line, exc.column)
    return ("read", {k: v.tolist() for k, v in log.series.items()}, log.metadata())


def _files() -> list[tuple[str, bytes | str]]:
    rows = _log(mode=True, extra=["ps_bar", "temp_c"])
    semi = _log(sep=";")
    text = _text(rows)
    return [
        ("lf", text.encode()),
        ("crlf", text.replace("\n", "\r\n").encode()),
        ("cr", text.replace("\n", "\r").encode()),
        ("bom, comments, blank lines", b"\xef\xbb\xbf# rig A\n\n" + text.encode() + b"\n# end\n"),
        ("semicolons, decimal commas, sep line", ("sep=;\r\n" + _text(semi, ";")).encode()),
        ("utf-16", ("# Öl 42 °C\n" + text).encode("utf-16")),
        ("latin-1", ("# Öltemperatur 42 °C\r\n" + text).encode("latin-1")),
        ("text", "\ufeff# ü\n" + text),
        ("ma", _text(_log(command=("ma", 8.0))).encode()),
        *((f"bad: {case}", bad.encode()) for case, bad, *_ in _bad_logs()),
        *(
            (f"bad: {case}, CRLF", bad.replace("\n", "\r\n").encode())
            for case, bad, *_ in _bad_logs()
        ),
        *((f"bad: {case}, CR", bad.replace("\n", "\r").encode()) for case, bad, *_ in _bad_logs()),
        (
            "bad: latin-1, refused on an ASCII line",
            ("# Ö\n" + _text(_edit(rows, 5, "q_rad", "x"))).encode("latin-1"),
        ),
        (
            "bad: latin-1, refused on its own line",
            _text(_edit(rows, 5, "temp_c", "7")).encode() + "Ö,1\n".encode("latin-1"),
        ),
        ("bad: NUL late", text.encode() + b"1,\x002\n"),
        ("bad: utf-16 cut", ("# x\n" + text).encode("utf-16")[:-1]),
    ]


FILES = _files()


@pytest.mark.parametrize("chunk", SMALL_CHUNKS)
@pytest.mark.parametrize(("case", "data"), FILES, ids=[c for c, _ in FILES])
def test_small_chunks_read_as_one_chunk(
    case: str, data: bytes | str, chunk: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    whole = _outcome(data)
    if not case.startswith("bad"):
        assert whole[0] == "read", whole
    monkeypatch.setattr(csv_dialect, "CHUNK_BYTES", chunk)
    assert _outcome(data) == whole


def test_bytes_text_path_and_open_file_give_one_log(tmp_path: Path) -> None:
    text = "# rig A\n" + _text(_log(mode=True))
    path = tmp_path / "log.csv"
    path.write_bytes(text.encode())
    expected = _outcome(text.encode())
    assert expected[0] == "read"
    assert _outcome(text) == expected
    assert _outcome(bytearray(text.encode())) == expected
    assert _outcome(path) == expected
    with path.open("rb") as f:
        f.read(5)  # wherever the file stands, it is read from its start
        assert _outcome(f) == expected
    assert _outcome(io.BytesIO(text.encode())) == expected


def test_size_limit_of_a_file_and_of_a_path(tmp_path: Path) -> None:
    data = _text(_log()).encode()
    path = tmp_path / "log.csv"
    path.write_bytes(data)
    for src in (data, path, io.BytesIO(data)):
        with pytest.raises(MeasuredLogError, match=f"file is {len(data)} bytes, more than"):
            read_measured_log(src, max_bytes=len(data) - 1)
        assert read_measured_log(src, max_bytes=len(data)).n_rows == 20


def _refusal(rows: list[list[str]]) -> tuple[int | None, str | None, str]:
    with pytest.raises(MeasuredLogError) as info:
        read_measured_log(_text(rows).encode())
    return info.value.line, info.value.column, info.value.message


@pytest.mark.parametrize("chunk", [1 << 20, 5])
def test_refusal_precedence_is_that_of_the_whole_file(
    chunk: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(csv_dialect, "CHUNK_BYTES", chunk)
    base = _log()
    # time is checked before the angle: its error on line 16 wins over a bad angle on line 3
    rows = _edit(_edit(base, 2, "q_rad", "x"), 15, "t_s", "0.1")
    line, column, message = _refusal(rows)
    assert (line, column) == (16, "t_s") and "does not increase" in message
    # a malformed line anywhere wins over every cell
    rows = [r if i != 18 else r[:-1] for i, r in enumerate(_edit(base, 2, "t_s", "x"))]
    line, column, message = _refusal(rows)
    assert (line, column) == (19, None) and "expected 9 fields" in message
    # too few rows wins over a malformed line
    line, column, message = _refusal([r if i != 2 else r[:-1] for i, r in enumerate(base[:6])])
    assert (line, column) == (6, None) and "only 5 data rows" in message
    # within a column, the first bad cell; its range is checked only once every cell is a number
    rows = _edit(_edit(base, 4, "p1_bar", "400"), 17, "p1_bar", "y")
    line, column, message = _refusal(rows)
    assert (line, column) == (18, "p1_bar") and "not a number" in message


def test_non_utf8_file_with_a_bom_names_the_bad_byte() -> None:
    text = _text(_log()).encode()
    data = b"\xef\xbb\xbf" + text + b"1,\xff\n"
    with pytest.raises(MeasuredLogError) as info:
        read_measured_log(data)
    offset = data.index(0xFF)  # counted from the file's first byte, its BOM included
    assert str(info.value).startswith(
        f"line 22: not valid UTF-8 (byte 0xff at offset {offset}); read as Latin-1"
    )


def test_many_blank_lines_take_no_rows(monkeypatch: pytest.MonkeyPatch) -> None:
    # the columns are allocated for the lines of the file: blank lines are not rows
    data = _text(_log()).encode() + b"\n" * 100_000
    log: MeasuredLog = read_measured_log(data)
    assert log.n_rows == 20
    assert_array_equal(log.series["t_s"], read_measured_log(_text(_log()).encode()).series["t_s"])
