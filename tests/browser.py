"""Headless Debian Chromium for the page tests: found on the PATH, never downloaded.

``make test`` installs it (``scripts/ensure-test-deps``); without it the page tests skip,
or fail under ``SKYLANES_REQUIRE_BROWSER=1``. :func:`open_page` drives it with Playwright
(``executable_path`` set to the system's Chromium, so that Playwright fetches no browser of
its own), with an empty profile and no background network.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from typing import TYPE_CHECKING, Any

import pytest

if TYPE_CHECKING:
    from collections.abc import Iterator
    from pathlib import Path

FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
"""Chromium's flags here (with ``--user-data-dir`` set to an empty folder)."""


def _missing(reason: str) -> None:
    if os.environ.get("SKYLANES_REQUIRE_BROWSER") == "1":
        pytest.fail(reason)
    pytest.skip(reason)


def chromium() -> str:
    """The system's Chromium (the test skips without it)."""
    found = shutil.which("chromium") or shutil.which("chromium-browser")
    if found is None:
        _missing("Chromium not found (make test installs it: scripts/ensure-test-deps)")
    assert found is not None
    return found


@contextlib.contextmanager
def open_page(profile: Path, *, width: int = 1280, height: int = 800) -> Iterator[Any]:
    """A Playwright page in the system's headless Chromium; page errors fail the test."""
    executable = chromium()
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        _missing("playwright not installed (pip install -e '.[test]')")
    profile.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as p:
        context = p.chromium.launch_persistent_context(
            str(profile),
            executable_path=executable,
            args=FLAGS,
            headless=True,
            viewport={"width": width, "height": height},
        )
        try:
            page = context.new_page()
            errors: list[str] = []
            page.on("pageerror", lambda exc: errors.append(str(exc)))
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.errors = errors
            yield page
            assert not errors, errors
        finally:
            context.close()
