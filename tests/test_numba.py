"""The compiled helpers of ``skylanes._numba``, their plain fallbacks, and the cache stamp."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numba
import numpy as np
import pytest

import skylanes
from skylanes import _numba
from skylanes._numba import borrowed, leading_zeros, trailing_zeros


@numba.njit
def _fill_through_view(a, value):
    view = borrowed(a)
    for i in range(view.shape[0]):
        view[i] = value
    return view.sum()


@numba.njit
def _shape_of_view(a):
    return borrowed(a).shape


@numba.njit
def _bit_counts(x):
    return np.int64(trailing_zeros(x)), np.int64(leading_zeros(x))


@pytest.mark.nojit
def test_a_borrowed_view_is_the_array_itself():
    a = np.zeros(5, dtype=np.int64)
    assert _fill_through_view(a, 3) == 15
    assert a.tolist() == [3] * 5  # written through, not a copy
    assert _shape_of_view(np.zeros((3, 4))) == (3, 4)


@pytest.mark.nojit
def test_only_contiguous_arrays_are_borrowed():
    strided = np.zeros(10, dtype=np.int64)[::2]  # no view of it could use its data as is
    with pytest.raises(numba.core.errors.TypingError):
        _fill_through_view(strided, 1)


@pytest.mark.nojit
def test_bit_counts_of_64_bit_words():
    for k in (0, 1, 5, 31, 32, 63):
        x = np.uint64(1) << np.uint64(k)
        assert _bit_counts(x) == (k, 63 - k)
        assert _bit_counts(x | np.uint64(1 << 63)) == (k, 0)  # the highest bit set as well
    assert _bit_counts(np.uint64(0b1011000)) == (3, 57)


def test_the_plain_bit_counts_match_the_intrinsics():
    """The fallbacks of ``NUMBA_DISABLE_JIT=1`` against the intrinsics (which need the JIT)."""
    if _numba.JIT_DISABLED:
        pytest.skip("the intrinsics need the JIT")
    rng = np.random.default_rng(0)
    words = rng.integers(1, 2**63, 200, dtype=np.uint64) >> rng.integers(0, 63, 200).astype(
        np.uint64
    )
    for x in [*words, np.uint64(1), np.uint64(2**64 - 1), np.uint64(2**63)]:
        plain = (_numba._trailing_zeros_py(x), _numba._leading_zeros_py(x))
        assert _bit_counts(x) == plain, x
    assert _numba._trailing_zeros_py(0) == _numba._leading_zeros_py(0) == 64


# --- the cache stamp ---------------------------------------------------------------------


def write_package(root: Path, files: dict[str, str]) -> None:
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(textwrap.dedent(text), encoding="utf-8")


def test_every_module_that_defines_kernels_is_stamped():
    if _numba.JIT_DISABLED:
        pytest.skip("no kernel is compiled")
    import importlib
    import pkgutil

    stamped = set(_numba.kernel_modules())
    root = Path(skylanes.__file__).parent
    assert root / "_numba.py" in stamped
    assert root / "cli.py" not in stamped
    kernels = 0
    for info in pkgutil.walk_packages(skylanes.__path__, "skylanes."):
        if info.name.startswith("skylanes.service"):  # (no kernels; heavy imports)
            continue
        module = importlib.import_module(info.name)
        for value in vars(module).values():
            func = getattr(value, "py_func", value)  # a dispatcher, or the plain function
            if callable(func) and getattr(func, "__module__", None) == info.name:
                path = Path(module.__file__ or "")
                if isinstance(value, numba.core.dispatcher.Dispatcher):
                    kernels += 1
                    assert path in stamped, info.name
    assert kernels > 20


def test_the_digest_follows_the_kernel_modules_and_what_they_import(tmp_path):
    pkg = tmp_path / "skylanes"
    write_package(
        pkg,
        {
            "_numba.py": "import numba\n",
            "kernels.py": """\
                from skylanes._numba import jit
                from skylanes.consts import K

                def plain():
                    from skylanes.late import Y  # (no kernel sees it)
                """,
            "consts.py": "K = 1\n",
            "late.py": "Y = 2\n",
            "sub/__init__.py": "",
            "sub/more.py": "import numba\nfrom skylanes.sub import X\n",
            "other.py": "import json\n",
        },
    )
    names = {p.relative_to(pkg).as_posix() for p in _numba.kernel_modules(pkg)}
    assert names == {"_numba.py", "kernels.py", "consts.py", "sub/more.py", "sub/__init__.py"}
    before = _numba._digest(pkg)
    for name in ("other.py", "late.py"):  # not kernel modules
        (pkg / name).write_text("Y = 3  # edited\n", encoding="utf-8")
        assert _numba._digest(pkg) == before, name
    for name in sorted(names):
        path = pkg / name
        path.write_text(path.read_text(encoding="utf-8") + "# edited\n", encoding="utf-8")
        after = _numba._digest(pkg)
        assert after != before, name
        before = after


def test_a_kernel_never_loads_with_an_older_version_of_a_helper_module(tmp_path):
    """Edit a helper that a cached kernel of another module inlines: the kernel recompiles.

    Numba alone would load the cached kernel (its own file did not change) with the old
    helper inside. The package is a copy of ``_numba.py`` and two modules, run afresh in
    a process for each step, with the cache beside them.
    """
    pkg = tmp_path / "kernpkg"
    write_package(
        pkg,
        {
            "__init__.py": "",
            "helper.py": """\
                from kernpkg._numba import jit_inline

                @jit_inline
                def value(x):
                    return x + 1
                """,
            "kernel.py": """\
                from kernpkg._numba import jit
                from kernpkg.helper import value

                @jit
                def run(x):
                    return value(x)
                """,
        },
    )
    shutil.copy(Path(_numba.__file__), pkg / "_numba.py")
    env = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_")}
    env["PYTHONPATH"] = str(tmp_path)
    probe = "from kernpkg.kernel import run; print(run(1), sum(run.stats.cache_hits.values()))"

    def result() -> tuple[int, int]:
        out = subprocess.run(
            [sys.executable, "-c", probe],
            env=env,
            cwd=tmp_path,
            capture_output=True,
            text=True,
            check=True,
        )
        value, hits = out.stdout.split()
        return int(value), int(hits)

    assert result() == (2, 0)  # compiled, and cached
    assert list((pkg / "__pycache__").glob("kernel.run-*.nbi"))
    assert result() == (2, 1)  # loaded from the cache
    helper = pkg / "helper.py"
    helper.write_text(helper.read_text().replace("x + 1", "x + 10"), encoding="utf-8")
    assert result() == (11, 0)  # the helper's edit is seen: compiled again
    assert result() == (11, 1)
