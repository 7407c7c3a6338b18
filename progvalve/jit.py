"""The one simulation engine, compiled or not: the ``kernel`` decorator.

Every equation of the plant and of the controllers is a plain Python function on scalars,
float arrays and parameter records (:mod:`progvalve.records`), decorated with :func:`kernel`.
numba compiles it (``numba.njit``, cached on disk); the very same function run by the Python
interpreter is the readable reference, used in two ways:

* ``simulate(..., engine="python")`` runs :func:`python_version` of the loop: a copy of each
  kernel's Python function whose calls go to the Python copies of the other kernels. Same code
  objects, so a debugger stops on the lines of the source files.
* ``NUMBA_DISABLE_JIT=1`` makes numba return the Python functions themselves: everything,
  including the default engine, then runs uncompiled.

Cache. numba's ``cache=True`` checks only the modification time of the file that defines a
function, not of the files it calls into. So the cache lives in a directory named after a
hash of every kernel source file and of the directory they are installed in (and the numba
version): editing any of them starts a fresh cache, and two installs of the same version (a
checkout and a wheel) that share a cache root each have their own directory, with its own
build (numba keys its entries on the source files' paths, so they share no kernel anyway).
Directory: ``$PROGVALVE_CACHE_DIR`` if set, else ``$NUMBA_CACHE_DIR/progvalve``, else
``$XDG_CACHE_HOME/progvalve/numba`` (``~/.cache/progvalve/numba``); under it one
``<numba version>-<source hash>`` subdirectory.

Loops. The kernels are compiled without LLVM's loop vectorizer. Their loops run over the
few entries of a plant state, a stage derivative or the five valves that the code before them
has just stored one by one; a vector load of such entries waits until those stores have
reached the cache (a store cannot be forwarded to a wider load), and the vector loop's
overlap checks come on top. Element by element the same operations run in the same order, so
the results are the same bit for bit (no reduction is reordered: there is no fast-math);
docs/performance.md gives the gain.

``error_model="numpy"``: a division by zero gives inf/NaN, which the loop reports as a failed
run naming the quantity that went non-finite (:mod:`progvalve.sim`). Uncompiled, the kernels
mostly compute on numpy scalars (read from the state vectors), which give the same inf/NaN
(the loop silences numpy's warnings); where a Python float raises instead (ZeroDivisionError,
OverflowError), the loop reports the run failed at that sample, naming the exception.
"""

from __future__ import annotations

import hashlib
import os
import sys
import types
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import numba
from numba.core.compiler_lock import global_compiler_lock

F = TypeVar("F", bound=Callable[..., Any])

_numba_config: Any = numba.config
_HERE = Path(__file__).resolve().parent
KERNEL_MODULES = (
    "jit",
    "records",
    "flowmap",
    "boom",
    "valves",
    "trajectory",
    "modes",
    "valveid",
    "arc",
    "pid",
    "metrics",
    "plant",
    "truetheta",
    "sim",
    "validation",
)
"""Modules of :mod:`progvalve` that define kernels (their sources key the cache)."""

JIT_OPTIONS: dict[str, Any] = {
    "cache": True,
    "error_model": "numpy",
    "nogil": True,
    "_nrt": False,
    "forceinline": False,
}
"""``_nrt=False``: no reference counting. The kernels allocate nothing (every array comes from
the caller), and numba's counting of the arrays inside the records passed from call to call
would otherwise cost two atomic operations per array per call, more than the arithmetic.
``forceinline`` is set on every kernel (:func:`inlined_kernel` sets it true): numba otherwise
lets a kernel that compiles while an inlined one compiles inherit that one's setting."""

COMPILED = not _numba_config.DISABLE_JIT
"""False under ``NUMBA_DISABLE_JIT=1``: every kernel is then its Python function."""


def source_hash() -> str:
    """SHA-256 (16 hex digits) over the kernel modules' sources and their directory."""
    h = hashlib.sha256(str(_HERE).encode())
    for name in KERNEL_MODULES:
        h.update(name.encode())
        h.update((_HERE / f"{name}.py").read_bytes())
    return h.hexdigest()[:16]


def cache_dir() -> Path:
    """Directory of this version of the compiled kernels (see the module docstring)."""
    if base := os.environ.get("PROGVALVE_CACHE_DIR"):
        root = Path(base)
    elif base := os.environ.get("NUMBA_CACHE_DIR"):
        root = Path(base) / "progvalve"
    else:
        xdg = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
        root = Path(xdg) / "progvalve" / "numba"
    return root / f"{numba.__version__}-{source_hash()}"


_CACHE_DIR = str(cache_dir())
_KERNELS: list[Any] = []
"""Every kernel, in definition order (the dispatchers when compiled)."""


def kernel(fn: F) -> F:
    """``numba.njit(cache=True, error_model="numpy", nogil=True)``, cached in :func:`cache_dir`.

    numba picks a function's cache location when it is decorated, from its config; it is set
    for that moment only, so other numba code in the process keeps its own cache location.
    """
    return _decorate(fn, JIT_OPTIONS)


def inlined_kernel(fn: F) -> F:
    """:func:`kernel` that LLVM inlines into its callers (``forceinline``: ``alwaysinline``).

    For the functions of the inner loop: numba passes named tuples (the records, the
    flow-map tables) to a called function as flattened arguments, a copy per call; inlined,
    there is no call and no copy. numba compiles the function once (per signature), as any
    kernel, and LLVM copies the optimised body into each call site; inlining numba's own IR
    instead (``inline="always"``) typed and lowered the body again at every call site, which
    took four fifths of the engine's build (docs/performance.md, §Cold start).
    """
    return _decorate(fn, {**JIT_OPTIONS, "forceinline": True})


def _decorate(fn: F, options: dict[str, Any]) -> F:
    prev = _numba_config.CACHE_DIR
    _numba_config.CACHE_DIR = _CACHE_DIR
    try:
        out: F = numba.njit(**options)(fn)
    finally:
        _numba_config.CACHE_DIR = prev
    if hasattr(out, "compile"):  # not under NUMBA_DISABLE_JIT
        _without_loop_vectorizer(out)
    _KERNELS.append(out)
    return out


def _without_loop_vectorizer(dispatcher: Any) -> None:
    """Make ``dispatcher`` compile with LLVM's loop vectorizer off (the module docstring, Loops).

    numba reads ``LOOP_VECTORIZE`` from its config when it optimises a compiled library; it is
    switched off while this kernel compiles (the kernels it calls compile inside that, and
    their code is optimised with it), under numba's compiler lock, so other numba code in the
    process keeps its setting.
    """
    compile_sig = dispatcher.compile

    def compile_without_loop_vectorizer(sig: Any) -> Any:
        with global_compiler_lock:
            prev = _numba_config.LOOP_VECTORIZE
            _numba_config.LOOP_VECTORIZE = 0
            try:
                return compile_sig(sig)
            finally:
                _numba_config.LOOP_VECTORIZE = prev

    dispatcher.compile = compile_without_loop_vectorizer


def refresh_cache_dir(root: Path | None = None) -> Path:
    """Point every kernel at :func:`cache_dir` as the environment now names it, or at this
    version's directory under ``root`` (a cache root, as ``PROGVALVE_CACHE_DIR``).

    numba fixes a kernel's cache location when the kernel is decorated, at import. A process
    that learns its cache directory only after importing progvalve (a pool worker whose
    environment is set when it starts, a service whose settings name the cache) calls this
    before its first compile.
    """
    global _CACHE_DIR
    new = str(cache_dir() if root is None else Path(root) / cache_dir().name)
    if new != _CACHE_DIR:
        _CACHE_DIR = new
        prev = _numba_config.CACHE_DIR
        _numba_config.CACHE_DIR = new
        try:
            for k in _KERNELS:
                if hasattr(k, "enable_caching"):
                    k.enable_caching()
        finally:
            _numba_config.CACHE_DIR = prev
    return Path(_CACHE_DIR)


def _py_func(k: Any) -> types.FunctionType:
    fn = getattr(k, "py_func", k)
    assert isinstance(fn, types.FunctionType)
    return fn


_TWINS: dict[int, types.FunctionType] = {}


def python_version(k: F) -> F:
    """The uncompiled twin of kernel ``k``: its Python function, calling Python twins.

    Each twin is the kernel's own code object with a copy of its module's globals in which
    every kernel is replaced by its twin; built once for all kernels defined so far.
    """
    if not COMPILED:
        return k
    if id(k) not in _TWINS:
        spaces: dict[str, dict[str, Any]] = {}
        made: dict[int, types.FunctionType] = {}
        for d in _KERNELS:
            fn = _py_func(d)
            space = spaces.setdefault(fn.__module__, {})
            made[id(d)] = types.FunctionType(
                fn.__code__, space, fn.__name__, fn.__defaults__, fn.__closure__
            )
            made[id(d)].__doc__ = fn.__doc__
        for name, space in spaces.items():
            for key, value in vars(sys.modules[name]).items():
                space[key] = made.get(id(value), value)
        _TWINS.clear()
        _TWINS.update(made)
    out: F = _TWINS[id(k)]  # type: ignore[assignment]
    return out


def active_cache_dir() -> Path:
    """The cache directory the kernels use now (set at import, moved by
    :func:`refresh_cache_dir`)."""
    return Path(_CACHE_DIR)


def kernels() -> tuple[Any, ...]:
    """Every kernel defined so far, in definition order (the dispatchers when compiled)."""
    return tuple(_KERNELS)
