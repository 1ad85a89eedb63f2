"""``skylanes compile`` (the kernels a first run calls) and what the service's start imports."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from skylanes._numba import JIT_DISABLED
from skylanes.graph import build_unit_graph, load_map, save_graph

pytestmark = pytest.mark.skipif(JIT_DISABLED, reason="nothing is compiled without the JIT")

_REACHED = textwrap.dedent(
    """
    import sys
    from skylanes.cli import main
    from skylanes.airspace import _bitmap, _blockstore
    from skylanes.planners import _fast_kernel as fk

    assert main(["compile"]) == 0
    kernels = {
        "search": fk.search,
        "reconstruct": fk.reconstruct,
        "load": _blockstore.load,
        "allocate_merged": _blockstore.allocate_merged,
        "apply": _blockstore.apply,
    }
    missing = [name for name, k in kernels.items() if not k.signatures]
    print("missing:", ",".join(missing))
    """
)


def test_compile_reaches_the_rebuild_and_the_merged_allocation():
    """The kernels of a service's start with operations held are among those it compiles.

    In a fresh process, so that only ``skylanes compile`` can have called them (each
    kernel called in a process holds the signature it was compiled or loaded for).
    """
    done = subprocess.run(
        [sys.executable, "-c", _REACHED], capture_output=True, text=True, timeout=600, check=False
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert "missing: \n" in done.stdout
    assert "the kernels are in numba's cache" in done.stdout


_START = textwrap.dedent(
    """
    import sys
    from skylanes.service import ServiceSettings, create_app

    create_app(ServiceSettings(map=sys.argv[1], db_url="sqlite://"))
    print(sorted(m for m in ("scipy.linalg", "jwt", "cryptography") if m in sys.modules))
    """
)


def test_the_service_starts_without_scipy_linalg_or_jwt(tmp_path):
    """From a saved graph, numba's probe for BLAS and the peers' token checks are not imported."""
    pytest.importorskip("fastapi")
    graph = save_graph(build_unit_graph(load_map("grid:3x3:20"), 10.0), tmp_path / "grid.npz")
    done = subprocess.run(
        [sys.executable, "-c", _START, str(graph)],
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip().splitlines()[-1] == "[]"


def test_numba_still_compiles_linear_algebra_after_the_probe_is_skipped():
    """``np.dot`` in a kernel compiled after :func:`skip_blas_probe` still uses SciPy's BLAS."""
    code = textwrap.dedent(
        """
        import numba, numpy as np
        from skylanes._blas import skip_blas_probe

        skip_blas_probe()
        dot = numba.njit(lambda a, b: np.dot(a, b))
        corr = numba.njit(lambda a, b: np.correlate(a, b))
        a = np.arange(3.0)
        print(dot(a, a), corr(a, a)[0])
        """
    )
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=600, check=False
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.split() == ["5.0", "5.0"]
