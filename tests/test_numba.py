"""The compiled helpers of ``skylanes._numba``."""

from __future__ import annotations

import numba
import numpy as np
import pytest

from skylanes._numba import borrowed


@numba.njit
def _fill_through_view(a, value):
    view = borrowed(a)
    for i in range(view.shape[0]):
        view[i] = value
    return view.sum()


@numba.njit
def _shape_of_view(a):
    return borrowed(a).shape


def test_a_borrowed_view_is_the_array_itself():
    a = np.zeros(5, dtype=np.int64)
    assert _fill_through_view(a, 3) == 15
    assert a.tolist() == [3] * 5  # written through, not a copy
    assert _shape_of_view(np.zeros((3, 4))) == (3, 4)


def test_only_contiguous_arrays_are_borrowed():
    strided = np.zeros(10, dtype=np.int64)[::2]  # no view of it could use its data as is
    with pytest.raises(numba.core.errors.TypingError):
        _fill_through_view(strided, 1)
