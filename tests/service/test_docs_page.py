"""The API docs page renders in a real headless browser, with no network but the USS.

Chromium loads ``/docs`` from a running ``skylanes serve``; Swagger UI's files come from
the server itself (no CDN), fetch ``/openapi.json`` and render every operation. The DOM
after rendering must show the title and the operations.
"""

from __future__ import annotations

import subprocess
from typing import TYPE_CHECKING

from tests.browser import FLAGS, chromium

from .server import start_server

if TYPE_CHECKING:
    from pathlib import Path


def _render(url: str, profile: Path) -> str:
    """The DOM of ``url`` once its scripts ran (headless Chromium)."""
    flags = [
        *FLAGS,
        f"--user-data-dir={profile}",
        "--virtual-time-budget=15000",
        "--dump-dom",
    ]
    done = subprocess.run(
        [chromium(), *flags, url], capture_output=True, text=True, timeout=120, check=False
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
