"""A typed wrapper around ``numba.njit`` for the compiled kernels.

Kernels are compiled with ``cache=True`` so that a second process does not pay the
compilation again; the cache lives in ``__pycache__`` beside the kernel's module.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar, cast

import numba

__all__ = ["jit"]

F = TypeVar("F", bound=Callable[..., Any])


def jit(func: F) -> F:
    """Compile ``func`` in nopython mode with an on-disk cache, keeping its signature."""
    return cast("F", numba.njit(cache=True, nogil=True)(func))
