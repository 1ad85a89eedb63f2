"""A typed wrapper around ``numba.njit`` for the compiled kernels.

Kernels are compiled with ``cache=True`` so that a second process does not pay the
compilation again; the cache lives in ``__pycache__`` beside the kernel's module.

Numba checks a cached kernel against its own source file only: a kernel that calls (or
inlines) a helper from another module keeps the old helper after that module is edited.
After changing a kernel that others call, drop the caches (``make clean-cache``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any, TypeVar, cast

import numba
from numba import types
from numba.extending import intrinsic

if TYPE_CHECKING:
    import numpy as np

__all__ = ["borrowed", "jit", "jit_inline"]

F = TypeVar("F", bound=Callable[..., Any])


def jit(func: F) -> F:
    """Compile ``func`` in nopython mode with an on-disk cache, keeping its signature."""
    return cast("F", numba.njit(cache=True, nogil=True)(func))


def jit_inline(func: F) -> F:
    """:func:`jit` for a small helper of other kernels, inlined into each caller.

    For lookups of a few probes called millions of times per search: no call, and the
    caller's optimizer sees the helper's code. An inlined helper still binds the arrays
    it is given, with a reference count taken and given back by atomic instructions,
    unless they are :func:`borrowed` views. The function stays callable from Python.
    """
    return cast("F", numba.njit(cache=True, nogil=True, inline="always")(func))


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
    """A view of the C-contiguous array ``a`` that holds no reference to it (compiled only).

    Numba counts references to arrays with atomic instructions wherever a kernel binds an
    array to a new name, which inlined helpers do at every call: in the planner's loops
    that was about 40% of the search. The view's count is a no-op. The caller must keep
    ``a`` alive (an argument is, until the kernel returns) and must not let the view
    escape the kernel.
    """
    return numba.carray(_data_pointer(a), a.shape)  # type: ignore[attr-defined, call-arg, return-value]


borrowed = jit(_borrowed)
