"""Numba's set-up without SciPy's linear algebra, for a process that must start fast.

When it loads its NumPy support (at the first compiled call of a process), numba imports
``scipy.linalg.cython_blas`` to learn whether a BLAS is there, and importing
``scipy.linalg`` is a noticeable part of the service's start. No kernel of the package
calls BLAS. :func:`skip_blas_probe`, called before any kernel runs, makes numba's NumPy
support load while that module is hidden: numba then takes BLAS as absent for
``np.convolve`` and ``np.correlate`` only, which fall back to a plain loop in kernels
compiled in that process; ``np.dot`` and ``np.linalg`` look SciPy up again when they are
compiled and work as before.

This module does not import numba at its top (numba is imported when the function is
called), so that the modules calling it are no kernel modules (see
:mod:`skylanes._numba`).
"""

from __future__ import annotations

import importlib
import sys

__all__ = ["skip_blas_probe"]

_BLAS = "scipy.linalg.cython_blas"


def skip_blas_probe() -> None:
    """Load numba's NumPy support without importing ``scipy.linalg`` (see the module).

    Nothing happens once numba's NumPy support is loaded, or if SciPy's BLAS is
    imported already.

    Examples
    --------
    >>> import sys
    >>> skip_blas_probe()
    >>> "numba.np.arraymath" in sys.modules
    True
    """
    if "numba.np.arraymath" in sys.modules or _BLAS in sys.modules:
        return
    sys.modules[_BLAS] = None  # type: ignore[assignment] # (importing it raises ImportError)
    try:
        importlib.import_module("numba.np.arraymath")
    finally:
        del sys.modules[_BLAS]
