"""The kernels' property tests as plain Python: ``make test-nojit``.

``make test-nojit`` runs the tests marked ``nojit`` with ``NUMBA_DISABLE_JIT=1``, where
every kernel is the Python function it is written as: far slower, so those tests draw
fewer examples there (:func:`examples`).
"""

from __future__ import annotations

from skylanes._numba import JIT_DISABLED

__all__ = ["JIT_DISABLED", "examples"]


def examples(compiled: int, plain: int) -> int:
    """Hypothesis's ``max_examples``: ``compiled`` with the JIT on, ``plain`` without it."""
    return plain if JIT_DISABLED else compiled
