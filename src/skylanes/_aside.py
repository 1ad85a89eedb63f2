"""Compile a kernel in a second process, into numba's cache, while this one goes on.

A first run after an install compiles every kernel it calls; numba compiles one at a time
in a process (its compiler holds a lock and the GIL). :func:`compile_aside` starts a child
Python that compiles one kernel for the given argument types into the same cache (the
same ``NUMBA_CACHE_DIR``, or ``__pycache__`` beside the sources, with the same stamp, see
:mod:`skylanes._numba`), so that on a machine with two cores this process compiles its
other kernels meanwhile and then loads that one from the cache (:meth:`Aside.wait`). If
the child cannot start or fails, nothing is lost: the kernel is compiled here when first
called, as without it.

The child must be the only process to compile that kernel and the kernels it calls
while it runs (numba's cache index of a kernel is rewritten, not merged, when a new
entry is saved): the caller waits for it before it calls them.

Run as ``python -m skylanes._aside``, it reads ``(module, name, argument types)``
pickled from its standard input and compiles ``module.name`` for those types.
"""

from __future__ import annotations

import importlib
import logging
import os
import pickle
import subprocess
import sys
from typing import Any

import numba

__all__ = ["Aside", "compile_aside"]

logger = logging.getLogger(__name__)


class Aside:
    """A kernel being compiled in a child process (:func:`compile_aside`)."""

    def __init__(self, name: str, child: subprocess.Popen[bytes]) -> None:
        self.name = name
        self._child: subprocess.Popen[bytes] | None = child

    def wait(self, timeout: float | None = None) -> bool:
        """Wait for the child; whether it compiled the kernel into the cache.

        After it returns, calling the kernel loads it from the cache (or, if the child
        failed, compiles it here). Waiting again returns at once.
        """
        child = self._child
        if child is None:
            return False
        self._child = None
        try:
            child.wait(timeout)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()
            logger.warning("compiling %s aside took too long; compiling it here", self.name)
            return False
        if child.returncode:
            logger.warning(
                "compiling %s aside failed (exit status %d); compiling it here",
                self.name,
                child.returncode,
            )
            return False
        return True

    def cancel(self) -> None:
        """Stop the child (the caller gave up: an error, an interrupt) and forget it."""
        child, self._child = self._child, None
        if child is not None:
            child.kill()
            child.wait()


def compile_aside(kernel: Any, args: tuple[Any, ...]) -> Aside | None:  # noqa: ANN401
    """Start compiling ``kernel`` for the types of ``args`` in a child process.

    Parameters
    ----------
    kernel
        A cached kernel of the package (made by :func:`skylanes._numba.jit`).
    args
        Arguments of the types it will be called with (only their numba types go to the
        child: ``numba.typeof`` of each).

    Returns
    -------
    Aside or None
        ``None`` when no child could be started (the kernel is then compiled here).
    """
    py_func = kernel.py_func
    arg_types = tuple(numba.typeof(a) for a in args)  # type: ignore[no-untyped-call]
    job = pickle.dumps((py_func.__module__, py_func.__qualname__, arg_types))
    try:
        child = subprocess.Popen(  # noqa: S603 (this interpreter, a module of this package)
            [sys.executable, "-m", __name__],
            stdin=subprocess.PIPE,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            env=os.environ.copy(),
        )
        assert child.stdin is not None
        with child.stdin:
            child.stdin.write(job)
    except OSError as exc:
        logger.debug("cannot compile %s aside: %s", py_func.__qualname__, exc)
        return None
    return Aside(py_func.__qualname__, child)


def _main() -> None:
    module, name, arg_types = pickle.loads(sys.stdin.buffer.read())  # noqa: S301 (the parent)
    getattr(importlib.import_module(module), name).compile(arg_types)


if __name__ == "__main__":
    _main()
