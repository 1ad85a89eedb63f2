"""A typed wrapper around ``numba.njit`` for the compiled kernels, and what they share.

Kernels are compiled with ``cache=True`` so that a second process does not pay the
compilation again; the cache lives in ``__pycache__`` beside the kernel's module (or in
numba's user-wide cache directory when the package is installed read-only, or in
``NUMBA_CACHE_DIR`` when that is set).

**The cache cannot go stale.** Numba checks a cached kernel against its own source file
only, so a kernel that calls (or inlines) a helper of another module would keep the old
helper after that module is edited. Every kernel of the package is therefore cached
through a locator (:class:`_StampedInTree` and its two siblings) whose stamp also holds
:func:`kernel_digest`: a hash of the source of every kernel module of the package (any
module that imports numba or this module) and of every package module those import from
at module level. Editing any of them changes the stamp of every kernel, and numba then
compiles afresh instead of loading what it cached (the stale entries are overwritten in
place, with numba's own atomic writes, so processes starting at once need no lock).
Nothing is deleted and nothing else is written, which suits read-only installs.
``make clean-cache`` stays as a way to reclaim the disk space.

**``NUMBA_DISABLE_JIT=1``** turns every kernel into the plain Python function it is
written as, so a debugger can step through it. :func:`borrowed` and the bit counts
(:func:`trailing_zeros`, :func:`leading_zeros`), which are numba intrinsics when
compiled, then fall back to Python twins; with the JIT on, the kernels use the
intrinsics themselves and the fallbacks cost nothing.
"""

from __future__ import annotations

import hashlib
import pickle
import re
from collections.abc import Callable
from functools import cache
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar, cast

import numba
from numba import types
from numba.core import caching, config
from numba.core.errors import TypingError
from numba.cpython.unsafe import numbers as _unsafe_numbers
from numba.extending import intrinsic

if TYPE_CHECKING:
    import numpy as np

__all__ = [
    "JIT_DISABLED",
    "borrowed",
    "cached",
    "jit",
    "jit_inline",
    "kernel_digest",
    "kernel_modules",
    "leading_zeros",
    "trailing_zeros",
]

F = TypeVar("F", bound=Callable[..., Any])

JIT_DISABLED: bool = bool(getattr(config, "DISABLE_JIT", 0))  # (set from the environment)
"""Whether ``NUMBA_DISABLE_JIT`` is set: every kernel then runs as plain Python."""

# ---------------------------------------------------------------------------------------
# The cache stamp

PACKAGE_ROOT = Path(__file__).resolve().parent
"""The directory of the package whose kernels are cached with :func:`kernel_digest`."""

_PACKAGE = re.escape(__name__.rpartition(".")[0])  # skylanes
_USES_NUMBA = re.compile(rf"^\s*(?:import|from)\s+(?:numba|{_PACKAGE}\._numba)\b", re.MULTILINE)
# (at module level only: a kernel reads the module's globals, not a function's imports)
_IMPORTS_FROM = re.compile(rf"^from\s+({_PACKAGE}(?:\.\w+)*)\s+import\b", re.MULTILINE)


def _module_file(root: Path, name: str) -> Path | None:
    """The source file of the package module ``name`` (``skylanes.x.y``) under ``root``."""
    parts = name.split(".")[1:]
    base = root.joinpath(*parts)
    for path in (base.with_suffix(".py"), base / "__init__.py"):
        if path.is_file():
            return path
    return None


def kernel_modules(root: Path = PACKAGE_ROOT) -> list[Path]:
    """The source files whose edits invalidate the cached kernels of the package ``root``.

    Those are the kernel modules (any module that imports ``numba`` or ``skylanes._numba``)
    and the package modules they import names from at module level: a kernel freezes the
    globals it reads (constants, helpers, exception classes) when it is compiled.

    Parameters
    ----------
    root
        The package's directory (the one holding ``_numba.py``).

    Returns
    -------
    list of Path
        Sorted, without repeats.
    """
    found: set[Path] = set()
    for path in root.rglob("*.py"):
        try:
            text = path.read_text(encoding="utf-8", errors="replace")
        except OSError:  # (a file nobody can read is no module anybody imports)
            continue
        if not _USES_NUMBA.search(text):
            continue
        found.add(path)
        for name in _IMPORTS_FROM.findall(text):
            imported = _module_file(root, name)
            if imported is not None:
                found.add(imported)
    return sorted(found)


def _digest(root: Path) -> str:
    sha = hashlib.sha256()
    for path in kernel_modules(root):
        sha.update(path.relative_to(root).as_posix().encode())
        sha.update(b"\0")
        sha.update(hashlib.sha256(path.read_bytes()).digest())
    return sha.hexdigest()


@cache
def kernel_digest(root: Path = PACKAGE_ROOT) -> str:
    """A hash of the sources of :func:`kernel_modules`, taken once per process.

    It is taken when the first kernel is defined (this module's :func:`borrowed`), as
    the modules are being imported, so it describes the code the process compiles.
    """
    return _digest(root)


def _is_ours(py_file: str) -> bool:
    try:
        return Path(py_file).resolve().is_relative_to(PACKAGE_ROOT)
    except OSError:
        return False


class _KernelStamp:
    """A numba cache locator whose stamp also holds :func:`kernel_digest`.

    Mixed in before one of numba's locators; it takes only the package's own functions
    and leaves any other to numba's locators.
    """

    def get_source_stamp(self) -> object:
        """Numba's stamp of the function's own file, with the digest of every kernel module."""
        return (super().get_source_stamp(), kernel_digest())  # type: ignore[misc]

    @classmethod
    def from_function(cls, py_func: Callable[..., Any], py_file: str) -> Any:  # noqa: ANN401
        """The locator of ``py_func`` if it is the package's and numba's locator takes it."""
        if not _is_ours(py_file):
            return None
        return super().from_function(py_func, py_file)  # type: ignore[misc]


def _from_caching(name: str) -> Any:  # noqa: ANN401
    """Numba's caching class ``name`` (public in recent numba, with a ``_`` before in older)."""
    return getattr(caching, name, None) or getattr(caching, "_" + name)


_cache_impl = _from_caching("CacheImpl")


class _StampedUserProvided(_KernelStamp, _from_caching("UserProvidedCacheLocator")):  # type: ignore[misc]
    """Numba's locator for ``NUMBA_CACHE_DIR``, stamped."""


class _StampedInTree(_KernelStamp, _from_caching("InTreeCacheLocator")):  # type: ignore[misc]
    """Numba's locator for ``__pycache__`` beside the module, stamped."""


class _StampedUserWide(_KernelStamp, _from_caching("UserWideCacheLocator")):  # type: ignore[misc]
    """Numba's locator for the user-wide cache directory (read-only installs), stamped."""


_STAMPED = [_StampedUserProvided, _StampedInTree, _StampedUserWide]
if not any(cls in _cache_impl._locator_classes for cls in _STAMPED):
    # in numba's order of preference, before numba's own (which then serve other packages)
    _cache_impl._locator_classes[:0] = _STAMPED


def cached(kernel: object) -> bool:
    """Whether numba's cache holds ``kernel`` compiled from the current sources.

    ``True`` when its cache index is there and stamped with today's sources (see
    :class:`_KernelStamp`): its first call then loads it instead of compiling it. Always
    ``True`` without the JIT (nothing is compiled) and ``False`` when the index cannot be
    read (the kernel is then compiled, as numba would).

    Parameters
    ----------
    kernel
        A kernel of the package (made by :func:`jit`).
    """
    if JIT_DISABLED:
        return True
    cache_file = getattr(getattr(kernel, "_cache", None), "_cache_file", None)
    if cache_file is None:
        return False
    try:
        return bool(cache_file._load_index())
    except (OSError, EOFError, ValueError, pickle.UnpicklingError):
        return False


# ---------------------------------------------------------------------------------------
# The decorators


def jit(func: F) -> F:
    """Compile ``func`` in nopython mode with an on-disk cache, keeping its signature."""
    return cast("F", numba.njit(cache=True, nogil=True)(func))


_INLINED: set[Callable[..., Any]] = set()
"""The Python functions of the :func:`jit_inline` helpers."""


def _into_kernel(expr: Any, caller: Any, callee: Any) -> bool:  # noqa: ANN401, ARG001
    """Numba's inlining decision for a :func:`jit_inline` helper: inline into kernels only.

    A helper called by another helper is inlined once that one is in the kernel (numba
    looks at the inlined code again), so each helper's code is copied into the kernel
    once per call site, and never first into a helper that is then copied in turn.
    """
    return caller.func_id.func not in _INLINED


def jit_inline(func: F) -> F:
    """:func:`jit` for a small helper of other kernels, inlined into each caller.

    For lookups of a few probes called millions of times per search: no call, and the
    caller's optimizer sees the helper's code. An inlined helper still binds the arrays
    it is given, with a reference count taken and given back by atomic instructions,
    unless they are :func:`borrowed` views. The function stays callable from Python.
    """
    _INLINED.add(func)
    return cast("F", numba.njit(cache=True, nogil=True, inline=_into_kernel)(func))


# ---------------------------------------------------------------------------------------
# Views without reference counts


@intrinsic
def _data_pointer(typingctx: Any, arr: Any) -> Any:  # noqa: ANN401, ARG001
    """The data pointer of a C-contiguous array (typing fails for any other layout)."""
    if not isinstance(arr, types.Array) or arr.layout != "C":
        return None
    sig = types.CPointer(arr.dtype)(arr)  # type: ignore[no-untyped-call]

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:  # noqa: ANN401
        ary = context.make_array(signature.args[0])(context, builder, args[0])
        return ary.data

    return sig, codegen


A = TypeVar("A", bound="np.ndarray[Any, Any]")


def _borrowed(a: A) -> A:
    """A view of the C-contiguous array ``a`` that holds no reference to it.

    Numba counts references to arrays with atomic instructions wherever a kernel binds an
    array to a new name, which inlined helpers do at every call: in the planner's loops
    those atomic instructions are a large share of the search (profile a plan with
    ``perf`` to see them). The view's count is a no-op. The caller must keep
    ``a`` alive (an argument is, until the kernel returns) and must not let the view
    escape the kernel. Without the JIT, :func:`_borrowed_py` stands in for it.
    """
    return numba.carray(_data_pointer(a), a.shape)  # type: ignore[attr-defined, call-arg, return-value]


def _borrowed_py(a: A) -> A:
    """:func:`_borrowed` without the JIT: ``a`` itself, once checked C-contiguous.

    Plain Python counts references anyway; the check keeps the compiled contract (the
    compiled view fails to type for any other layout).
    """
    if not a.flags.c_contiguous:
        msg = "borrowed() takes C-contiguous arrays only"
        raise TypingError(msg)
    return a


def _trailing_zeros_py(x: int | np.unsignedinteger[Any]) -> int:
    """Zero bits below the lowest set bit of the 64-bit word ``x`` (64 for 0)."""
    v = int(x)
    return (v & -v).bit_length() - 1 if v else 64


def _leading_zeros_py(x: int | np.unsignedinteger[Any]) -> int:
    """Zero bits above the highest set bit of the 64-bit word ``x`` (64 for 0)."""
    return 64 - int(x).bit_length()


if JIT_DISABLED:
    borrowed = _borrowed_py
    trailing_zeros: Callable[[Any], Any] = _trailing_zeros_py
    leading_zeros: Callable[[Any], Any] = _leading_zeros_py
else:
    borrowed = jit(_borrowed)
    # the counts of trailing and leading zero bits (LLVM's cttz, ctlz): in kernels only
    trailing_zeros = cast("Callable[[Any], Any]", _unsafe_numbers.trailing_zeros)
    leading_zeros = cast("Callable[[Any], Any]", _unsafe_numbers.leading_zeros)
