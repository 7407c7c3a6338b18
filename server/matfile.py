"""Series as MATLAB files, written variable by variable from the stored archive.

A MAT-file (level 5) is a 128-byte header followed by one data element per variable; each
variable here is a compressed element (``miCOMPRESSED``: a zlib stream of one ``miMATRIX``
element), so a file can be written one variable at a time. :func:`mat_chunks` reads each
stored series in place from its archive (:mod:`progvalve_server.series_archive`, either
format), decompressing it a block at a time (thinned by ``every``), feeds the chunks to the
variable's zlib stream, and sends the variable as soon as its stream is complete (the length
of a compressed element comes first). The process holds one compressed variable and one
chunk at a time, never the file: a 600 s run's 21 million values make a file of about
100 MB that is sent in pieces of a few MB.

Each series is a column vector of doubles named after the series with its SI unit
(:func:`mat_name`: ``p1_pa`` as it is, ``theta3_hat`` as ``theta3_hat_m3_s``, ``z1`` as
``z1_rad``), as ``scipy.io.savemat(..., oned_as="column")`` writes it; the extra text variables
(the run's id and config as JSON) are character arrays in UTF-8, as scipy writes them.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Generator, Iterable, Iterator, Mapping
from datetime import UTC, datetime

import numpy as np

from progvalve.vocabulary import SERIES_QUANTITIES
from progvalve_server.series_archive import Archive, open_archive
from progvalve_server.series_stream import OpenBlob, SeriesRequest

MI_INT8, MI_INT32, MI_UINT32, MI_DOUBLE = 1, 5, 6, 9
MI_MATRIX, MI_COMPRESSED, MI_UTF8 = 14, 15, 16
MX_CHAR_CLASS, MX_DOUBLE_CLASS = 4, 6
"""Data types and array classes of the MAT-file format (level 5)."""
COMPRESS_LEVEL = 1
"""zlib level: the series are deflated for transfer, not for archiving."""
MEDIA_TYPE = "application/x-matlab-data"


SI_SUFFIX = {
    "time": "s",
    "angle": "rad",
    "angular_rate": "rad_s",
    "angular_accel": "rad_s2",
    "pressure": "pa",
    "flow": "m3_s",
    "force": "n",
    "command": "pct",
}
"""The SI unit of a quantity as a series name ends with it (``q_rad``, ``q1_m3_s``)."""


def mat_name(series: str) -> str:
    """The MATLAB variable of a series: its name, with its SI unit added where the name lacks
    it (``theta2_hat`` → ``theta2_hat_rad_s2``, ``z3`` → ``z3_n``); unitless series
    (``theta1_hat``, ``mode``) keep their names."""
    quantity = SERIES_QUANTITIES.get(series)
    suffix = SI_SUFFIX.get(quantity) if quantity is not None else None
    if suffix is None or series.endswith(f"_{suffix}"):
        return series
    return f"{series}_{suffix}"


def _pad(n: int) -> bytes:
    return b"\0" * (-n % 8)


def _element(mdtype: int, data: bytes) -> bytes:
    return struct.pack("<II", mdtype, len(data)) + data + _pad(len(data))


def file_header() -> bytes:
    """The 128-byte header: text, no subsystem data, version 0x0100, little-endian (``IM``)."""
    stamp = datetime.now(UTC).strftime("%a %b %d %H:%M:%S %Y")
    text = f"MATLAB 5.0 MAT-file, Platform: progvalve, Created on: {stamp}".encode()
    return text[:116].ljust(116, b" ") + b"\0" * 8 + struct.pack("<H", 0x0100) + b"IM"


def _matrix_head(name: str, mx_class: int, dims: tuple[int, int], data_tag: bytes, n: int) -> bytes:
    """An ``miMATRIX`` element up to its data's tag: flags, dimensions, name (``n``: bytes of
    the data that follow, with their padding)."""
    body = (
        _element(MI_UINT32, struct.pack("<II", mx_class, 0))
        + _element(MI_INT32, struct.pack("<ii", *dims))
        + _element(MI_INT8, name.encode("ascii"))
        + data_tag
    )
    return struct.pack("<II", MI_MATRIX, len(body) + n) + body


def _compressed(pieces: Iterable[bytes]) -> Iterator[bytes]:
    """One ``miCOMPRESSED`` element of the concatenated ``pieces``: its tag, then its zlib
    stream in parts (held until the stream is complete, since its length comes first)."""
    co = zlib.compressobj(COMPRESS_LEVEL)
    parts = [p for p in (co.compress(piece) for piece in pieces) if p]
    parts.append(co.flush())
    yield struct.pack("<II", MI_COMPRESSED, sum(len(p) for p in parts))
    yield from parts


def _series_element(name: str, archive: Archive, series: str, every: int) -> Iterator[bytes]:
    kept, chunks = archive.chunks(series, every)
    data = (np.ascontiguousarray(c, dtype="<f8").tobytes() for c in chunks)
    nbytes = kept * 8
    yield _matrix_head(
        name, MX_DOUBLE_CLASS, (kept, 1), struct.pack("<II", MI_DOUBLE, nbytes), nbytes
    )
    yield from data  # a multiple of 8 bytes: no padding


def _text_element(name: str, text: str) -> bytes:
    data = text.encode("utf-8")
    tag = struct.pack("<II", MI_UTF8, len(data))
    padded = len(data) + len(_pad(len(data)))
    head = _matrix_head(name, MX_CHAR_CLASS, (1 if text else 0, len(text)), tag, padded)
    return head + data + _pad(len(data))


def mat_chunks(
    req: SeriesRequest, open_blob: OpenBlob, text: Mapping[str, str]
) -> Generator[bytes, None, None]:
    """A MAT-file of the series of ``req`` read from the archive that ``open_blob`` opens,
    then the ``text`` variables; a series deleted in between leaves only the text."""
    yield file_header()
    with open_blob() as blob:
        if blob is not None:
            with open_archive(blob) as archive:
                for name in req.names:
                    element = _series_element(mat_name(name), archive, name, req.every)
                    yield from _compressed(element)
    for name, value in text.items():
        yield from _compressed([_text_element(name, value)])
