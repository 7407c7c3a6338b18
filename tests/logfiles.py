"""Measured logs in the binary formats rig loggers write, for the tests and the benchmarks.

:func:`log_columns` reads a log CSV written by :func:`progvalve.measured_log.write_measured_log`
back as its columns in the file's own units (the numbers as the CSV holds them); the writers
put those same numbers into a MATLAB v5 or v7.3 file, HDF5, Parquet, TDMS or MDF 4 with the
libraries of the ``logs`` extra, under the project's names or a logger's own
(:data:`LOGGER_NAMES`), so that the files hold exactly the samples of the CSV.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Mapping
from pathlib import Path

import numpy as np

FORMATS = ("mat5", "mat73", "hdf5", "parquet", "tdms", "mdf")
"""The binary formats, by the name progvalve.logformats.detect_format gives them."""
SUFFIX = {
    "mat5": ".mat",
    "mat73": ".mat",
    "hdf5": ".h5",
    "parquet": ".parquet",
    "tdms": ".tdms",
    "mdf": ".mf4",
}
OWN_TIME_BASE = ("tdms", "mdf")
"""Formats whose channels carry their own time base: the files have no time channel."""
LOGGER_NAMES = {
    "t": "Zeit",
    "q": "BoomAngle",
    "x": "CylLength",
    "p1": "P_head",
    "p2": "P_rod",
    "ps": "P_supply",
    "pr": "P_tank",
    **{f"u{i}": f"Valve{i}_cmd" for i in range(1, 6)},
    "mode": "WorkMode",
}
"""A logger's own channel names, by the quantity of the project's name."""


def log_columns(csv_text: str) -> dict[str, np.ndarray]:
    """The columns of a log CSV (``,`` or ``;`` with decimal commas, ``#`` comments): the
    header names → float64 values, or str for ``mode``."""
    lines = [ln for ln in csv_text.splitlines() if ln.strip() and not ln.startswith("#")]
    sep = ";" if lines[0].count(";") > lines[0].count(",") else ","
    header = lines[0].split(sep)
    cells = [ln.split(sep) for ln in lines[1:]]
    out: dict[str, np.ndarray] = {}
    for j, name in enumerate(header):
        col = [row[j] for row in cells]
        if name == "mode":
            out[name] = np.array(col, dtype=str)
        else:
            out[name] = np.array([c.replace(",", ".") for c in col], dtype=np.float64)
    return out


def _quantity(name: str) -> str:
    return name.split("_", 1)[0]


def channel_names(columns: Mapping[str, np.ndarray], own: bool) -> dict[str, str]:
    """Project name → channel name: the logger's names (``own``) or the project's."""
    return {k: (LOGGER_NAMES.get(_quantity(k), k) if own else k) for k in columns}


def channel_map(columns: Mapping[str, np.ndarray], fmt: str, group: str = "rig") -> dict[str, str]:
    """The ``channels`` form field of a file written by :func:`write_log` with the logger's
    names: project name → the channel's full name in that format."""
    names = channel_names(columns, own=True)
    out = {}
    for key, name in names.items():
        if fmt in OWN_TIME_BASE and _quantity(key) == "t":
            continue
        out[key] = _full_name(fmt, name, group)
    return out


def _full_name(fmt: str, name: str, group: str) -> str:
    if fmt in ("hdf5", "mat73", "tdms"):
        return f"{group}/{name}"
    if fmt == "mat5":
        return f"{group}.{name}"
    return name


def write_log(
    fmt: str,
    columns: Mapping[str, np.ndarray],
    path: str | os.PathLike[str],
    *,
    own_names: bool = False,
    group: str = "rig",
    units: bool = False,
) -> None:
    """Write ``columns`` (:func:`log_columns`) as a log of format ``fmt`` at ``path``.

    HDF5 and v7.3 put the channels in the group ``group`` (a struct in v5 when
    ``own_names``, else top-level variables); TDMS channels are waveforms of group
    ``group`` and MDF signals of one channel group, both on the time column's raster with
    no time channel of their own. ``units`` stores the unit of a project name as the
    channel's unit attribute too.
    """
    names = channel_names(columns, own_names)
    t_key = next(k for k in columns if _quantity(k) == "t")
    t_s = columns[t_key] * (1e-3 if t_key.endswith("_ms") else 1.0)
    unit_of = {k: (k.split("_", 1)[1] if "_" in k else None) for k in columns}
    if fmt == "mat5":
        import scipy.io

        data = {
            names[k]: (v.astype(object) if v.dtype.kind == "U" else v) for k, v in columns.items()
        }
        scipy.io.savemat(path, {group: data} if own_names else data, do_compression=True)
    elif fmt in ("hdf5", "mat73"):
        _write_hdf5(fmt, columns, names, path, group, unit_of if units else {})
    elif fmt == "parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        fields, arrays = [], []
        for k, v in columns.items():
            arr = pa.array(v.tolist()) if v.dtype.kind == "U" else pa.array(v)
            u = unit_of[k]
            meta = {b"unit": u.encode()} if units and u else None
            fields.append(pa.field(names[k], arr.type, metadata=meta))
            arrays.append(arr)
        pq.write_table(pa.Table.from_arrays(arrays, schema=pa.schema(fields)), path)
    elif fmt == "tdms":
        from nptdms import ChannelObject, TdmsWriter

        dt = float(np.median(np.diff(t_s)))
        objs = []
        for k, v in columns.items():
            if k == t_key:
                continue
            props: dict[str, object] = {"wf_increment": dt, "wf_start_offset": float(t_s[0])}
            if units and unit_of[k]:
                props["unit_string"] = unit_of[k]
            objs.append(ChannelObject(group, names[k], v, properties=props))
        with TdmsWriter(str(path)) as w:
            w.write_segment(objs)
    elif fmt == "mdf":
        from asammdf import MDF, Signal

        mdf = MDF(version="4.10")
        sigs = []
        for k, v in columns.items():
            if k == t_key:
                continue
            unit = (unit_of[k] or "") if units else ""
            if v.dtype.kind == "U":
                text = np.array([s.encode() for s in v.tolist()])
                sigs.append(Signal(text, t_s, name=names[k], unit=unit, encoding="utf-8"))
            else:
                sigs.append(Signal(v, t_s, name=names[k], unit=unit))
        mdf.append(sigs)
        mdf.save(str(path), overwrite=True)
        mdf.close()
    else:
        raise ValueError(fmt)


def _write_hdf5(
    fmt: str,
    columns: Mapping[str, np.ndarray],
    names: Mapping[str, str],
    path: str | os.PathLike[str],
    group: str,
    unit_of: Mapping[str, str | None],
) -> None:
    import h5py

    mat = fmt == "mat73"
    with h5py.File(path, "w", userblock_size=512 if mat else 0) as h:
        g = h.require_group(group)
        if mat:
            g.attrs["MATLAB_class"] = np.bytes_("struct")
        for k, v in columns.items():
            if v.dtype.kind == "U":
                d = g.create_dataset(names[k], data=v.astype(object), dtype=h5py.string_dtype())
            else:  # MATLAB stores a 1 × n row vector as an (n, 1) dataset
                d = g.create_dataset(names[k], data=v.reshape(-1, 1) if mat else v)
                if mat:
                    d.attrs["MATLAB_class"] = np.bytes_("double")
            if unit_of.get(k):
                d.attrs["unit"] = unit_of[k]
    if mat:  # the MATLAB header in the user block
        text = b"MATLAB 7.3 MAT-file, Platform: GLNXA64, HDF5 schema 1.00 ."
        head = text.ljust(116, b" ") + b"\0" * 8 + b"\x00\x02IM"
        with open(path, "r+b") as f:
            f.write(head)


def log_bytes(fmt: str, columns: Mapping[str, np.ndarray], **options: object) -> bytes:
    """:func:`write_log` into bytes."""
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / f"log{SUFFIX[fmt]}"
        write_log(fmt, columns, p, **options)  # type: ignore[arg-type]
        return p.read_bytes()


__all__ = ["FORMATS", "channel_map", "log_bytes", "log_columns", "write_log"]
