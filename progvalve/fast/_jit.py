"""The ``kernel`` decorator and the raw-pointer access of the compiled core.

``kernel``: numba ``njit`` with an on-disk cache keyed on the kernel sources.

numba's ``cache=True`` checks only the modification time of the file that defines a
function, not of the files it calls into or of the layout constants it freezes. So the cache
lives in a directory named after a hash of every kernel source file (and the numba version):
editing any of them starts a fresh cache, and compiled code is never reused stale.

Cache directory: ``$PROGVALVE_CACHE_DIR`` if set, else ``$NUMBA_CACHE_DIR/progvalve``, else
``$XDG_CACHE_HOME/progvalve/numba`` (``~/.cache/progvalve/numba``); under it one
``<numba version>-<source hash>`` subdirectory. If it cannot be created numba falls back to its
own locations (``__pycache__``).

``as_ptr``: the data pointer of a C-contiguous float64 array, indexable like a 1-D array. numba
counts references to every array passed to a compiled function and most of those counts
survive in the caller (an atomic increment and decrement per call, about 15 ns here), which
would dominate the inner loop. So only :func:`progvalve.fast._loop.run_chunk` takes arrays;
it holds them for the whole call and hands raw pointers (``Ptr``) to everything it calls.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol, TypeVar

import numba
import numpy as np
from numba import types
from numba.extending import intrinsic
from numpy.typing import NDArray

F = TypeVar("F", bound=Callable[..., Any])

_numba_config: Any = numba.config


class Ptr(Protocol):
    """A ``float64*`` in compiled code (``as_ptr``): indexed like a 1-D float64 array."""

    def __getitem__(self, i: int) -> float: ...

    def __setitem__(self, i: int, value: float) -> None: ...


_HERE = Path(__file__).resolve().parent
_SOURCES = ("layout.py", "_jit.py", "_flowmap.py", "_plant.py", "_control.py", "_loop.py")

JIT_OPTIONS: dict[str, Any] = {"cache": True, "error_model": "numpy", "nogil": True}
"""``error_model="numpy"``: a division by zero gives inf/NaN (the run then fails as
non-finite) instead of a Python exception, which saves a branch per division."""


def source_hash() -> str:
    """SHA-256 (16 hex digits) over the kernel sources and the logged series' names."""
    from progvalve.sim import SERIES_NAMES  # the log rows the kernel writes

    h = hashlib.sha256(repr(SERIES_NAMES).encode())
    for name in _SOURCES:
        h.update(name.encode())
        h.update((_HERE / name).read_bytes())
    return h.hexdigest()[:16]


def cache_dir() -> Path:
    """Directory of this version of the compiled kernel (see the module docstring)."""
    if base := os.environ.get("PROGVALVE_CACHE_DIR"):
        root = Path(base)
    elif base := os.environ.get("NUMBA_CACHE_DIR"):
        root = Path(base) / "progvalve"
    else:
        xdg = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
        root = Path(xdg) / "progvalve" / "numba"
    return root / f"{numba.__version__}-{source_hash()}"


_CACHE_DIR = str(cache_dir())


def inlined_kernel(fn: F) -> F:
    """:func:`kernel` that numba also inlines into its callers (``inline="always"``).

    For the true-valve flow of the plant, evaluated 80 times per controller sample: one
    call site in ``derivative``, so one copy, and no call overhead in the inner loop.
    """
    prev = _numba_config.CACHE_DIR
    _numba_config.CACHE_DIR = _CACHE_DIR
    try:
        out: F = numba.njit(inline="always", **JIT_OPTIONS)(fn)
    finally:
        _numba_config.CACHE_DIR = prev
    return out


def kernel(fn: F) -> F:
    """``numba.njit(cache=True, error_model="numpy", nogil=True)`` caching in :func:`cache_dir`.

    numba picks a function's cache location when it is decorated, from
    ``_numba_config.CACHE_DIR``; it is set for that moment only, so other numba code in the
    process keeps its own cache location.
    """
    prev = _numba_config.CACHE_DIR
    _numba_config.CACHE_DIR = _CACHE_DIR
    try:
        out: F = numba.njit(**JIT_OPTIONS)(fn)
    finally:
        _numba_config.CACHE_DIR = prev
    return out


@intrinsic
def _data_pointer(typingctx: Any, arr: Any) -> Any:
    if not (isinstance(arr, types.Array) and arr.layout == "C" and arr.dtype == types.float64):
        return None
    sig = types.CPointer(types.float64)(arr)  # type: ignore[no-untyped-call]

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        return context.make_array(signature.args[0])(context, builder, args[0]).data

    return sig, codegen


def _flat_view(arr: NDArray[np.float64]) -> Ptr:
    flat: Ptr = arr.reshape(-1)
    return flat


as_ptr: Callable[[NDArray[np.float64]], Ptr] = (
    _flat_view if _numba_config.DISABLE_JIT else _data_pointer  # type: ignore[assignment]
)
"""Data pointer of a C-contiguous float64 array, for compiled code that holds the array.

With ``NUMBA_DISABLE_JIT=1`` (pure-Python debugging) it is a flat view instead.
"""
