"""Arrays as the viewer page reads them: little-endian bytes in base64."""

from __future__ import annotations

import base64
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import numpy.typing as npt

__all__ = ["b64"]


def b64(array: npt.ArrayLike, dtype: str) -> str:
    """``array`` as little-endian ``dtype`` bytes in base64 (what the page decodes).

    Examples
    --------
    >>> b64([1.5, 2.0], "<f4")
    'AADAPwAAAEA='
    """
    return base64.b64encode(np.ascontiguousarray(array, dtype=dtype).tobytes()).decode("ascii")
