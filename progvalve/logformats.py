"""The binary files rig loggers write, read as named channels (docs/calibration.md, §Formats).

A measured log may come as MATLAB ``.mat`` (v5, and v7.3, which is HDF5 with a MATLAB
header), HDF5, Apache Parquet, NI TDMS or ASAM MDF (``.mf4``) besides CSV. The format is
recognised from the file's first bytes (:func:`detect_format`), never from its name. Each
reader lists the file's channels without reading their samples (:attr:`ChannelFile.channels`)
and reads one channel at a time (:meth:`ChannelFile.values`), so a large file costs the
memory of the channels used, not of the file:

* ``.mat`` v5 (scipy.io): top-level numeric vectors, and the fields of structs as
  ``struct.field``. Variables are read by name; a struct is read whole.
* ``.mat`` v7.3 and HDF5 (h5py): 1-D (or n × 1) numeric datasets at any depth, named by their
  path without the leading ``/`` (``rig/p1_bar``); their ``unit``/``units`` attribute is the
  unit. A MATLAB struct is an HDF5 group.
* Parquet (pyarrow): the columns; one column is read at a time.
* TDMS (npTDMS): ``group/channel``; a waveform channel (``wf_increment``) has its own time
  base, ``wf_start_offset + k·wf_increment``; ``unit_string`` is the unit.
* MDF (asammdf): the channel names (a name that several channel groups carry is
  ``name@group``), each with its group's time channel as time base and its unit.

The libraries are the optional extra ``progvalve[logs]`` (the service's extra installs them);
a missing one is named in the refusal. Nothing here checks the samples: that is
:mod:`progvalve.measured_log`'s, the same for every format.
"""

from __future__ import annotations

import contextlib
import importlib
import io
import math
import os
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from typing import IO, Any, Literal

import numpy as np
from numpy.typing import NDArray

from progvalve.errors import MeasuredLogError

__all__ = [
    "BINARY_FORMATS",
    "Channel",
    "ChannelFile",
    "LogFormat",
    "detect_format",
    "open_channels",
]

LogFormat = Literal["csv", "mat5", "mat73", "hdf5", "parquet", "tdms", "mdf"]
BINARY_FORMATS: dict[str, str] = {
    "mat5": "MATLAB .mat (v5)",
    "mat73": "MATLAB .mat (v7.3, HDF5)",
    "hdf5": "HDF5",
    "parquet": "Apache Parquet",
    "tdms": "NI TDMS",
    "mdf": "ASAM MDF",
}
"""The binary formats, by the name :func:`detect_format` gives them."""
_LIBRARIES = {"mat5": "scipy.io", "mat73": "h5py", "hdf5": "h5py", "parquet": "pyarrow"}
_LIBRARIES |= {"tdms": "nptdms", "mdf": "asammdf"}
_PACKAGES = {"scipy.io": "scipy", "h5py": "h5py", "pyarrow": "pyarrow"}
_PACKAGES |= {"nptdms": "npTDMS", "asammdf": "asammdf"}

HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
HEAD_BYTES = 2048
"""Bytes :func:`detect_format` looks at (an HDF5 superblock may follow a user block of 512,
1024 or 2048 bytes; MATLAB v7.3 writes 512)."""

FloatArray = NDArray[np.float64]
TEXT_CHUNK = 65_536
"""Samples of a text channel read at a time (:meth:`ChannelFile.text_chunks`)."""


def detect_format(head: bytes) -> LogFormat:
    """The format of a file from its first :data:`HEAD_BYTES` bytes (magic numbers).

    HDF5: ``\\x89HDF\\r\\n\\x1a\\n`` at 0 or after a user block; with the text
    ``MATLAB 7.3 MAT-file`` before it, MATLAB v7.3. MATLAB v5: the text ``MATLAB 5.0
    MAT-file`` and the endian indicator ``IM``/``MI`` at byte 126. Parquet: ``PAR1``.
    TDMS: ``TDSm``. MDF: ``MDF     `` (8 bytes). Anything else is taken for text (CSV).
    """
    if head.startswith(HDF5_SIGNATURE):
        return "hdf5"
    for offset in (512, 1024, 2048):
        if head[offset : offset + 8] == HDF5_SIGNATURE:
            return "mat73" if head.startswith(b"MATLAB 7.3 MAT-file") else "hdf5"
    if head.startswith(b"MATLAB") and head[126:128] in (b"IM", b"MI"):
        return "mat5"
    if head.startswith(b"PAR1"):
        return "parquet"
    if head.startswith(b"TDSm"):
        return "tdms"
    if head.startswith(b"MDF     "):
        return "mdf"
    return "csv"


@dataclass(frozen=True)
class Channel:
    """One channel of a binary log: its name in the file, samples, unit and time base."""

    name: str
    n_samples: int
    unit: str | None = None
    """The unit the file gives it (attribute, property or MDF unit), as written."""
    time_base: str | None = None
    """The key of the channel's own time base (channels on one time base share it), None
    when it has none (its samples are on the log's time channel)."""
    text: bool = False
    """Text samples (e.g. the working mode's names) rather than numbers."""

    @property
    def leaf(self) -> str:
        """The name's last part: ``rig/p1_bar`` and ``data.p1_bar`` are ``p1_bar``."""
        return self.name.replace(".", "/").rsplit("/", 1)[-1]


class ChannelFile:
    """A binary log opened for reading channel by channel (:func:`open_channels`)."""

    format: LogFormat
    channels: tuple[Channel, ...]

    def values(self, name: str) -> NDArray[Any]:
        """The samples of channel ``name``: float64, or str for a text channel."""
        raise NotImplementedError

    def time_s(self, name: str) -> FloatArray:
        """The own time base of channel ``name`` in s (only for a channel that has one)."""
        raise NotImplementedError

    def text_chunks(self, name: str) -> Iterator[NDArray[Any]]:
        """The samples of a text channel in consecutive pieces of at most :data:`TEXT_CHUNK`
        (so that a reader that gives texts as Python strings holds only a piece of them)."""
        yield self.values(name)

    def close(self) -> None:
        """Release the file."""

    def __enter__(self) -> ChannelFile:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def channel(self, name: str) -> Channel:
        for c in self.channels:
            if c.name == name:
                return c
        raise KeyError(name)


def _library(fmt: str) -> Any:
    module = _LIBRARIES[fmt]
    try:
        return importlib.import_module(module)
    except ImportError:
        raise MeasuredLogError(
            f"reading {BINARY_FORMATS[fmt]} needs the package {_PACKAGES[module]}, which is not "
            "installed (pip install 'progvalve[logs]')"
        ) from None


def max_samples(max_bytes: int) -> int:
    """Most samples a channel of a binary log of at most ``max_bytes`` may have: a CSV of that
    size holds about as many rows. A compressed file may unpack to far more than its size;
    this bounds the memory its reading takes."""
    return max(max_bytes // 20, 100_000)


def open_channels(f: IO[bytes], fmt: LogFormat, *, limit: int | None = None) -> ChannelFile:
    """Open the binary log ``f`` (a seekable binary file) of format ``fmt`` and list its
    channels. A file the format's library cannot read raises
    :class:`~progvalve.errors.MeasuredLogError` naming the format and the library's reason,
    and so does a channel of more than ``limit`` samples (:func:`max_samples`) or a ``.mat``
    file that unpacks to more than 16 such channels."""
    lib = _library(fmt)
    opener = {
        "mat5": _MatFile,
        "mat73": _HdfFile,
        "hdf5": _HdfFile,
        "parquet": _ParquetFile,
        "tdms": _TdmsFile,
        "mdf": _MdfFile,
    }[fmt]
    f.seek(0)
    with unreadable(fmt):
        if fmt == "mat5" and limit is not None:
            _check_mat5_inflated(f, 16 * 8 * limit)
        out: ChannelFile = opener(lib, f, fmt)
    for c in out.channels:
        if limit is not None and c.n_samples > limit:
            out.close()
            raise MeasuredLogError(
                f"channel {c.name!r} has {c.n_samples} samples, more than the {limit} a log "
                "of this size limit may have",
                column=c.name,
            )
    return out


@contextlib.contextmanager
def unreadable(fmt: str) -> Iterator[None]:
    """Turn what a format's library raises for a damaged file into a refusal naming it."""
    try:
        yield
    except MeasuredLogError:
        raise
    except Exception as exc:  # the libraries raise anything for a damaged file
        raise MeasuredLogError(
            f"unreadable {BINARY_FORMATS[fmt]} file: {type(exc).__name__}: {exc}"[:500]
        ) from None


def _check_mat5_inflated(f: IO[bytes], most: int) -> None:
    """Refuse a MATLAB v5 file whose compressed variables unpack to more than ``most`` bytes
    (checked by unpacking them a piece at a time, keeping nothing)."""
    f.seek(0)
    head = f.read(128)
    order = "<" if head[126:128] == b"IM" else ">"
    total = 0
    while len(tag := f.read(8)) == 8:
        kind, size = struct.unpack(f"{order}II", tag)
        if kind != 15:  # miCOMPRESSED; others are stored as they are
            f.seek(size + (-size % 8), os.SEEK_CUR)
            continue
        z = zlib.decompressobj()
        left = size
        while left > 0:
            piece = f.read(min(left, 1 << 20))
            if not piece:
                break
            left -= len(piece)
            data = z.decompress(piece, 1 << 22)
            total += len(data)
            while z.unconsumed_tail and total <= most:
                data = z.decompress(z.unconsumed_tail, 1 << 22)
                total += len(data)
            if total > most:
                raise MeasuredLogError(
                    f"the .mat file unpacks to more than {most} bytes, more than a log of this "
                    "size limit may hold"
                )
    f.seek(0)


def _as_vector(a: Any) -> NDArray[Any] | None:
    """A numeric or text array as 1-D (a row or column vector), None for anything else."""
    arr = np.asarray(a)
    if arr.ndim == 2 and 1 in arr.shape:
        arr = arr.reshape(-1)
    if arr.ndim != 1 or arr.size == 0:
        return None
    if arr.dtype.kind in "fiub":
        return arr.astype(np.float64, copy=False)
    if arr.dtype.kind in "US":
        return arr.astype(str)
    if arr.dtype.kind == "O" and all(isinstance(v, str) for v in arr.tolist()):
        return arr.astype(str)
    return None


# ----------------------------------------------------------------------------- MATLAB v5

_MAT_NUMERIC: tuple[str, ...] = ("double", "single", "logical")
_MAT_NUMERIC += tuple(f"{s}int{b}" for s in ("", "u") for b in (8, 16, 32, 64))


class _MatFile(ChannelFile):
    """MATLAB v5: top-level vectors and struct fields (``struct.field``)."""

    def __init__(self, sio: Any, f: IO[bytes], fmt: LogFormat) -> None:
        self.format, self._sio, self._f = fmt, sio, f
        listed = sio.whosmat(f)
        vectors, structs = [], []
        for name, shape, cls in listed:
            if cls == "struct":
                structs.append(name)
            elif cls in _MAT_NUMERIC:
                vectors.append((name, int(np.prod(shape))))
            elif cls in ("cell", "char"):
                vectors.append((name, int(max(shape)) if shape else 0))
        channels = [Channel(n, k, text=False) for n, k in vectors if k > 1]
        self._structs: dict[str, dict[str, NDArray[Any]]] = {}
        for name in structs:
            f.seek(0)
            loaded = sio.loadmat(f, variable_names=[name], simplify_cells=True)
            fields = loaded.get(name)
            if not isinstance(fields, dict):
                continue
            kept = {k: v for k, v in ((k, _as_vector(v)) for k, v in fields.items())}
            good = {k: v for k, v in kept.items() if v is not None}
            if not good:
                raise MeasuredLogError(
                    f"the struct {name!r} has no recognisable channel: none of its fields "
                    f"({', '.join(map(repr, fields)) or 'none'}) is a vector of numbers or "
                    "texts",
                    column=name,
                )
            self._structs[name] = good
            channels += [
                Channel(f"{name}.{k}", int(v.size), text=v.dtype.kind == "U")
                for k, v in good.items()
            ]
        self.channels = tuple(channels)
        self._names = {n for n, _ in vectors}

    def values(self, name: str) -> NDArray[Any]:
        struct, _, field = name.partition(".")
        if field and struct in self._structs:
            return self._structs[struct].pop(field)  # read once: released with its series
        self._f.seek(0)
        loaded = self._sio.loadmat(self._f, variable_names=[name], simplify_cells=True)
        v = _as_vector(loaded[name])
        if v is None:
            raise MeasuredLogError(
                f"the variable {name!r} is not a vector of numbers or texts", column=name
            )
        return v


# ------------------------------------------------------------------- HDF5, MATLAB v7.3


class _HdfFile(ChannelFile):
    """HDF5 (and MATLAB v7.3): 1-D datasets at any depth, named by their path."""

    def __init__(self, h5py: Any, f: IO[bytes], fmt: LogFormat) -> None:
        self.format, self._h5 = fmt, h5py.File(f, "r")
        found: list[Channel] = []
        self._paths: dict[str, str] = {}

        def visit(path: str, obj: Any) -> None:
            if path.startswith("#refs#") or not isinstance(obj, h5py.Dataset):
                return
            shape = obj.shape
            if len(shape) == 2 and 1 in shape:
                n = int(shape[0] * shape[1])
            elif len(shape) == 1:
                n = int(shape[0])
            else:
                return
            kind = obj.dtype.kind
            matlab = obj.attrs.get("MATLAB_class")
            if isinstance(matlab, bytes):
                matlab = matlab.decode()
            if matlab == "char" or kind not in "fiubSO":
                return
            text = kind in "SO"
            if text and h5py.check_string_dtype(obj.dtype) is None:
                return
            unit = None
            for key in ("unit", "units", "Unit", "Units"):
                if key in obj.attrs:
                    raw = obj.attrs[key]
                    unit = raw.decode() if isinstance(raw, bytes) else str(raw)
                    break
            found.append(Channel(path, n, unit=unit, text=text))
            self._paths[path] = path

        self._h5.visititems(visit)
        self.channels = tuple(found)

    def values(self, name: str) -> NDArray[Any]:
        ds = self._h5[self._paths[name]]
        if ds.dtype.kind in "SO":
            return np.asarray(ds.asstr()[()]).reshape(-1).astype(str)
        return np.asarray(ds[()], dtype=np.float64).reshape(-1)

    def text_chunks(self, name: str) -> Iterator[NDArray[Any]]:
        ds = self._h5[self._paths[name]]
        if ds.ndim != 1:
            yield self.values(name)
            return
        for a in range(0, ds.shape[0], TEXT_CHUNK):
            yield np.asarray(ds.asstr()[a : a + TEXT_CHUNK]).astype(str)

    def close(self) -> None:
        self._h5.close()


# ------------------------------------------------------------------------------ Parquet


class _ParquetFile(ChannelFile):
    """Apache Parquet: the columns of the table, read one at a time."""

    def __init__(self, pa: Any, f: IO[bytes], fmt: LogFormat) -> None:
        pq = importlib.import_module("pyarrow.parquet")

        self.format, self._pa = fmt, pa
        self._file = pq.ParquetFile(f)
        n = int(self._file.metadata.num_rows)
        chans = []
        for field in self._file.schema_arrow:
            t = field.type
            numeric = pa.types.is_integer(t) or pa.types.is_floating(t) or pa.types.is_boolean(t)
            text = pa.types.is_string(t) or pa.types.is_large_string(t)
            if not (numeric or text):
                continue
            meta = field.metadata or {}
            unit = meta.get(b"unit") or meta.get(b"units")
            chans.append(Channel(field.name, n, unit=unit.decode() if unit else None, text=text))
        self.channels = tuple(chans)

    def values(self, name: str) -> NDArray[Any]:
        col = self._file.read(columns=[name], use_threads=False).column(0)
        if self.channel(name).text:
            return np.array(col.to_pylist(), dtype=str)
        out: NDArray[Any] = col.to_numpy().astype(np.float64)  # a copy: Arrow's pages go
        del col
        self._pa.default_memory_pool().release_unused()
        return out

    def text_chunks(self, name: str) -> Iterator[NDArray[Any]]:
        col = self._file.read(columns=[name], use_threads=False).column(0)
        for a in range(0, len(col), TEXT_CHUNK):
            yield np.array(col.slice(a, TEXT_CHUNK).to_pylist(), dtype=str)

    def close(self) -> None:
        self._file.close()


# --------------------------------------------------------------------------------- TDMS


class _TdmsFile(ChannelFile):
    """NI TDMS: ``group/channel``; waveform channels have their own time base."""

    def __init__(self, nptdms: Any, f: IO[bytes], fmt: LogFormat) -> None:
        self.format = fmt
        self._file = nptdms.TdmsFile.open(f)
        self._by_name: dict[str, Any] = {}
        chans = []
        for group in self._file.groups():
            for ch in group.channels():
                name = f"{group.name}/{ch.name}"
                props = ch.properties
                text = ch.dtype is not None and np.dtype(ch.dtype).kind in "USO"
                numeric = ch.dtype is not None and np.dtype(ch.dtype).kind in "fiub"
                if not (text or numeric):
                    continue
                base = None
                if "wf_increment" in props:
                    inc = float(props["wf_increment"])
                    start = float(props.get("wf_start_offset", 0.0))
                    base = f"waveform {start!r} + k·{inc!r}, {len(ch)} samples"
                unit = props.get("unit_string")
                self._by_name[name] = ch
                chans.append(Channel(name, len(ch), unit=unit or None, time_base=base, text=text))
        self.channels = tuple(chans)

    def values(self, name: str) -> NDArray[Any]:
        ch = self._by_name[name]
        if self.channel(name).text:
            return np.asarray(ch[:], dtype=str)
        return np.asarray(ch[:], dtype=np.float64)

    def text_chunks(self, name: str) -> Iterator[NDArray[Any]]:
        ch = self._by_name[name]
        for a in range(0, len(ch), TEXT_CHUNK):
            yield np.asarray(ch[a : a + TEXT_CHUNK], dtype=str)

    def time_s(self, name: str) -> FloatArray:
        ch = self._by_name[name]
        props = ch.properties
        inc = float(props["wf_increment"])
        start = float(props.get("wf_start_offset", 0.0))
        if not (math.isfinite(inc) and inc > 0.0 and math.isfinite(start)):
            raise MeasuredLogError(
                f"the waveform time base of channel {name!r} has wf_increment {inc!r}: "
                "time does not increase",
                column=name,
            )
        return start + np.arange(len(ch), dtype=np.float64) * inc

    def close(self) -> None:
        self._file.close()


# ---------------------------------------------------------------------------------- MDF


MDF_RECORDS = 65_536
"""Records of an MDF channel group read at a time."""
_MDF_STRING_TYPES = frozenset((6, 7, 8, 9))
"""MDF 4 data types of text channels (Latin-1, UTF-8, UTF-16 LE/BE; MDF 3's string is 7)."""


class _MdfFile(ChannelFile):
    """ASAM MDF (4, and 3): channels by name, each on its channel group's time base."""

    def __init__(self, asammdf: Any, f: IO[bytes], fmt: LogFormat) -> None:
        self.format = fmt
        self._mdf = asammdf.MDF(f if isinstance(f, io.BufferedIOBase) else _FileLike(f))
        self._where: dict[str, tuple[int, int]] = {}
        chans = []
        counts: dict[str, int] = {}
        for group in self._mdf.groups:
            for ch in group.channels:
                counts[ch.name] = counts.get(ch.name, 0) + 1
        for gi, group in enumerate(self._mdf.groups):
            n = int(group.channel_group.cycles_nr)
            master = self._mdf.masters_db.get(gi)
            for ci, ch in enumerate(group.channels):
                if ci == master or not ch.name:
                    continue
                name = ch.name if counts[ch.name] == 1 else f"{ch.name}@{gi}"
                self._where[name] = (gi, ci)
                base = f"channel group {gi}" if master is not None else None
                unit = getattr(ch, "unit", None) or None
                text = getattr(ch, "data_type", None) in _MDF_STRING_TYPES
                chans.append(Channel(name, n, unit=unit, time_base=base, text=text))
        self.channels = tuple(chans)

    def _pieces(self, name: str) -> Iterator[NDArray[Any]]:
        """The channel's samples, :data:`MDF_RECORDS` records at a time (asammdf reads a
        channel group's whole records to give one of its channels)."""
        gi, ci = self._where[name]
        n = int(self._mdf.groups[gi].channel_group.cycles_nr)
        for a in range(0, max(n, 1), MDF_RECORDS):
            yield np.asarray(
                self._mdf.get(
                    group=gi,
                    index=ci,
                    raw=False,
                    ignore_invalidation_bits=True,
                    samples_only=True,
                    record_offset=a,
                    record_count=min(MDF_RECORDS, n - a),
                )[0]
            )

    def values(self, name: str) -> NDArray[Any]:
        out = np.empty(self.channel(name).n_samples)
        k = 0
        for piece in self._pieces(name):
            if piece.dtype.kind in "SUO":  # a text channel
                return np.concatenate(list(self.text_chunks(name)))
            out[k : k + piece.size] = piece
            k += piece.size
        return out[:k]

    def text_chunks(self, name: str) -> Iterator[NDArray[Any]]:
        for piece in self._pieces(name):
            yield _texts(piece)

    def time_s(self, name: str) -> FloatArray:
        gi, _ = self._where[name]
        return np.asarray(self._mdf.get_master(gi), dtype=np.float64)

    def close(self) -> None:
        self._mdf.close()


def _texts(piece: NDArray[Any]) -> NDArray[Any]:
    """Samples of an MDF text channel (bytes) as str."""
    if piece.dtype.kind == "S":
        return np.char.decode(piece, "utf-8", errors="replace")
    return np.array([v.decode() if isinstance(v, bytes) else str(v) for v in piece.tolist()])


class _FileLike(io.BufferedIOBase):
    """A binary file as asammdf takes one (it wants ``read``, ``seek``, ``tell`` and a
    ``name`` it does not open)."""

    def __init__(self, f: IO[bytes]) -> None:
        self._f = f
        self.name = "upload.mf4"

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def read(self, size: int | None = -1) -> bytes:
        return self._f.read(-1 if size is None else size)

    def read1(self, size: int = -1) -> bytes:
        return self._f.read(size)

    def readinto(self, b: Any) -> int:
        data = self._f.read(len(b))
        b[: len(data)] = data
        return len(data)

    def seek(self, offset: int, whence: int = 0) -> int:
        return self._f.seek(offset, whence)

    def tell(self) -> int:
        return self._f.tell()
