"""The API docs page renders in a real headless browser, with no network but the USS.

Chromium loads ``/docs`` from a running ``skylanes serve``; Swagger UI's files come from
the server itself (no CDN), fetch ``/openapi.json`` and render every operation. The DOM
after rendering must show the title and the operations.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from typing import TYPE_CHECKING

import pytest

from .server import start_server

if TYPE_CHECKING:
    from pathlib import Path


def _chromium() -> str:
    found = shutil.which("chromium") or shutil.which("chromium-browser")
    if found is None:
        reason = "Chromium not found (make test installs it: scripts/ensure-test-deps)"
        if os.environ.get("SKYLANES_REQUIRE_BROWSER") == "1":
            pytest.fail(reason)
        pytest.skip(reason)
    return found


def _render(url: str, profile: Path) -> str:
    """The DOM of ``url`` once its scripts ran (headless Chromium)."""
    flags = [
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        f"--user-data-dir={profile}",
        "--virtual-time-budget=15000",
        "--dump-dom",
    ]
    done = subprocess.run(
        [_chromium(), *flags, url], capture_output=True, text=True, timeout=120, check=False
    )
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout


def test_docs_page_renders_every_operation_offline(tmp_path: Path):
    server = start_server(f"sqlite:///{tmp_path / 'uss.db'}")
    try:
        dom = _render(f"{server.url}/docs", tmp_path / "profile")
    finally:
        server.stop()
    assert "/static-offline-docs/swagger-ui-bundle.js" in dom  # served here, not by a CDN
    assert "skylanes USS" in dom  # Swagger UI rendered the schema's title
    for path in ("/v1/operations", "/v1/deliveries", "/v1/airspace/occupancy", "/healthz"):
        assert f'data-path="{path}"' in dom, path
    assert "Request(path) or Request(WG)" in dom  # an operation's summary
