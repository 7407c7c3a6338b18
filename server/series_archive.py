"""The archive a run's logged series are stored in, and every reader of a stored series.

A 12 s run logs 35 series of 12,001 samples (3.4 MB of float64). Two formats, told apart by
their first bytes (the ``format`` column of the store says the same), are read by
:func:`open_archive` one series at a time:

``pvs1`` (:data:`FORMAT`, the runs' series since this version; docs/service/operations.md,
§Storage)
    Each series is stored at the precision it carries, exactly: as ``int8`` or ``int16``
    when every value is such an integer (the working mode), as ``float32`` when every value
    is a float32 (each checked bit for bit, so ``-0.0``, NaN payloads and all else come back
    as they went in), else as float64. Its values are cut into blocks of
    :data:`BLOCK_VALUES`; each block is byte-shuffled (the first bytes of every value, then
    the second bytes, ...: the sign, exponent and leading mantissa bytes of neighbouring
    samples are alike and compress well) and compressed with zstd (level
    :data:`ZSTD_LEVEL`), one frame per block. Layout, little-endian::

        b"PVSERIE1"                       magic (8 bytes)
        the blocks, series after series
        directory                         JSON: {"n_rows": n, "series": [{"name": ...,
                                          "dtype": "<f8" | "<f4" | "|i1" | "<i2",
                                          "blocks": [[offset, size, count], ...]}, ...]}
        directory offset, size (2 × u64), b"PVSERIE1"

    About twelve times faster to write than the deflated ``npz`` (3 ms against 34 ms for a
    12 s rig run) and 13 % smaller.
``npz`` (runs stored before, and the measured logs' series)
    numpy's ``savez_compressed``: a zip of ``.npy`` float64 arrays, deflated.

Readers get float64 arrays either way, equal bit for bit to what was stored: the exports
(JSON, CSV, ``.mat``) and calibrations see the same numbers from both formats.
"""

from __future__ import annotations

import io
import json
import struct
import zipfile
from collections.abc import Iterator, Mapping, Sequence
from typing import IO, Any, BinaryIO

import numpy as np
import zstandard

FORMAT = "pvs1"
"""The format of newly stored run series (the store's ``format`` column)."""
MAGIC = b"PVSERIE1"
NPZ_MAGIC = b"PK\x03\x04"
BLOCK_VALUES = 65_536
"""Values per compressed block: a reader holds one block's bytes at a time."""
ZSTD_LEVEL = 1
"""zstd level of the blocks: level 3 is 0.6 % smaller and 30 % slower on run series."""
_TRAILER = struct.Struct("<QQ8s")
_NARROWER = (np.dtype("|i1"), np.dtype("<i2"))


class ArchiveError(ValueError):
    """Bytes that are neither a ``pvs1`` nor an ``npz`` series archive."""


def _precision(values: np.ndarray) -> np.ndarray:
    """``values`` (float64) in the narrowest dtype that gives them back bit for bit."""
    bits = values.view(np.uint64)
    single = values.astype("<f4")
    if not np.array_equal(single.astype("<f8").view(np.uint64), bits):
        return values
    for dtype in _NARROWER:
        with np.errstate(invalid="ignore", over="ignore"):  # NaN, inf or too large: no match
            narrow = values.astype(dtype)
        if np.array_equal(narrow.astype("<f8").view(np.uint64), bits):
            return narrow
    return single


def _shuffle(block: np.ndarray) -> bytes:
    """The bytes of ``block`` grouped by position within a value (byte k of every value)."""
    return np.ascontiguousarray(block.view(np.uint8).reshape(-1, block.itemsize).T).tobytes()


def _unshuffle(raw: bytes, dtype: np.dtype[Any], count: int) -> np.ndarray:
    grouped = np.frombuffer(raw, dtype=np.uint8).reshape(dtype.itemsize, count)
    return np.ascontiguousarray(grouped.T).view(dtype).reshape(count)


def write(series: Mapping[str, np.ndarray], out: IO[bytes]) -> None:
    """Write ``series`` (1-d arrays of one length) to ``out`` as a ``pvs1`` archive."""
    compressor = zstandard.ZstdCompressor(level=ZSTD_LEVEL)
    out.write(MAGIC)
    offset = len(MAGIC)
    entries = []
    n_rows = 0
    for name, raw in series.items():
        values = np.ascontiguousarray(raw, dtype="<f8").reshape(-1)
        n_rows = values.shape[0]
        stored = _precision(values)
        blocks = []
        for first in range(0, stored.shape[0], BLOCK_VALUES):
            block = stored[first : first + BLOCK_VALUES]
            data = compressor.compress(_shuffle(block))
            out.write(data)
            blocks.append([offset, len(data), int(block.shape[0])])
            offset += len(data)
        entries.append({"name": name, "dtype": stored.dtype.str, "blocks": blocks})
    directory = json.dumps({"n_rows": n_rows, "series": entries}).encode()
    out.write(directory)
    out.write(_TRAILER.pack(offset, len(directory), MAGIC))


def pack(series: Mapping[str, np.ndarray]) -> bytes:
    """The series as ``pvs1`` bytes (:func:`write` into memory)."""
    buf = io.BytesIO()
    write(series, buf)
    return buf.getvalue()


class Archive:
    """A stored series archive, open for reading one series at a time (either format)."""

    format: str
    fields: tuple[str, ...]

    def read(self, name: str) -> np.ndarray:
        """Series ``name`` as float64, as stored."""
        kept, chunks = self.chunks(name, 1)
        parts = list(chunks)
        out = np.concatenate(parts) if parts else np.zeros(0)
        assert out.shape[0] == kept
        return out

    def chunks(self, name: str, every: int) -> tuple[int, Iterator[np.ndarray]]:
        """How many values of series ``name`` every ``every``-th sample keeps, and those
        values as float64 arrays, a block at a time."""
        raise NotImplementedError

    def close(self) -> None:
        """Nothing to release beyond the file, which the caller owns."""

    def __enter__(self) -> Archive:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _thin(values: np.ndarray, first: int, every: int) -> np.ndarray:
    """The values of a block starting at sample ``first`` that every ``every``-th keeps."""
    return values[(-first % every) :: every]


class _Pvs1(Archive):
    format = FORMAT

    def __init__(self, f: IO[bytes]) -> None:
        self._f = f
        f.seek(-_TRAILER.size, io.SEEK_END)
        offset, size, magic = _TRAILER.unpack(f.read(_TRAILER.size))
        if magic != MAGIC:
            raise ArchiveError("a pvs1 series archive without its trailer")
        f.seek(offset)
        directory = json.loads(f.read(size))
        self.n_rows = int(directory["n_rows"])
        self._series = {e["name"]: e for e in directory["series"]}
        self.fields = tuple(self._series)

    def chunks(self, name: str, every: int) -> tuple[int, Iterator[np.ndarray]]:
        entry = self._series[name]
        dtype = np.dtype(entry["dtype"])
        blocks: list[list[int]] = entry["blocks"]
        total = sum(b[2] for b in blocks)

        def values() -> Iterator[np.ndarray]:
            decompressor = zstandard.ZstdDecompressor()
            first = 0
            for offset, size, count in blocks:
                self._f.seek(offset)
                raw = decompressor.decompress(self._f.read(size), max_output_size=count * 8)
                block = _unshuffle(raw, dtype, count)
                yield _thin(block, first, every).astype("<f8")
                first += count

        return -(-total // every), values()


NPZ_CHUNK_VALUES = 262_144
"""Values of an ``npz`` member read at a time."""


class _Npz(Archive):
    format = "npz"

    def __init__(self, f: IO[bytes]) -> None:
        self._zip = zipfile.ZipFile(f)
        self.fields = tuple(n.removesuffix(".npy") for n in self._zip.namelist())

    def chunks(self, name: str, every: int) -> tuple[int, Iterator[np.ndarray]]:
        member = self._zip.open(f"{name}.npy")
        version = np.lib.format.read_magic(member)
        if version == (1, 0):
            shape, _fortran, dtype = np.lib.format.read_array_header_1_0(member)
        else:
            shape, _fortran, dtype = np.lib.format.read_array_header_2_0(member)
        n = int(np.prod(shape))

        def values() -> Iterator[np.ndarray]:
            with member:
                first = 0
                while first < n:
                    count = min(NPZ_CHUNK_VALUES * every, n - first)
                    raw = member.read(count * dtype.itemsize)
                    block = np.frombuffer(raw, dtype=dtype)
                    yield _thin(block, first, every).astype("<f8")
                    first += count

        return -(-n // every), values()

    def close(self) -> None:
        self._zip.close()


def open_archive(source: bytes | IO[bytes]) -> Archive:
    """The archive in ``source`` (bytes, or a seekable file the caller keeps open)."""
    f: IO[bytes] = io.BytesIO(source) if isinstance(source, bytes) else source
    start = f.tell()
    head = f.read(len(MAGIC))
    f.seek(start)
    if head == MAGIC:
        return _Pvs1(f)
    if head.startswith(NPZ_MAGIC):
        return _Npz(f)
    raise ArchiveError("not a stored series archive (neither pvs1 nor npz)")


def archive_fields(source: bytes | BinaryIO) -> tuple[str, ...]:
    """The series names of an archive, from its directory (nothing decompressed)."""
    with open_archive(source) as a:
        return a.fields


def load(source: bytes | IO[bytes], names: Sequence[str] | None = None) -> dict[str, np.ndarray]:
    """Every series (or those of ``names``) of an archive as float64 arrays."""
    with open_archive(source) as a:
        return {name: a.read(name) for name in (a.fields if names is None else names)}
