"""A real ``skylanes serve`` process for the tests that need one (crash, concurrency)."""

from __future__ import annotations

import contextlib
import os
import signal
import ssl
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx

from .conftest import _free_port


@dataclass
class Server:
    """A server process on a local port."""

    proc: subprocess.Popen[bytes]
    url: str

    def kill(self) -> None:
        """SIGKILL: no shutdown code runs."""
        os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(10)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(10)
        if self.proc.poll() is None:
            self.kill()


def start_server(
    db_url: str,
    *,
    map_: str = "grid:4x4:40",
    env: dict[str, str] | None = None,
    ca: Path | None = None,
    module: str = "skylanes.cli",
    **options: Any,
) -> Server:
    """Start ``skylanes serve`` and wait until ``/healthz`` answers.

    ``env`` is added to the environment; with ``ca`` (a certificate) it serves HTTPS.
    ``module``: the one run with ``python -m`` (a test's wrapper of the CLI).
    """
    port = _free_port()
    args = [sys.executable, "-m", module, "serve", map_, "--db", db_url]
    args += ["--port", str(port)]
    for k, v in options.items():
        args += [f"--{k.replace('_', '-')}", str(v)]
    # stderr goes to a file, not a pipe nobody reads while it runs (a full pipe would block
    # the server); SKYLANES_TEST_SERVER_LOG names it, else a temporary file
    log_path = os.environ.get("SKYLANES_TEST_SERVER_LOG")
    log = Path(log_path).open("a+b") if log_path else tempfile.TemporaryFile()  # noqa: SIM115
    proc = subprocess.Popen(
        args, stdout=subprocess.DEVNULL, stderr=log, env={**os.environ, **(env or {})}
    )
    url = f"{'https' if ca else 'http'}://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while True:
        if proc.poll() is not None:
            log.seek(0)
            err = log.read().decode(errors="replace")[-4000:]
            msg = f"server exited with {proc.returncode}: {err}"
            raise RuntimeError(msg)
        try:
            verify = ssl.create_default_context(cafile=str(ca)) if ca else True
            answer = httpx.get(f"{url}/healthz", timeout=1, verify=verify)
            if answer.status_code == 200:
                return Server(proc, url)
        except httpx.TransportError:
            pass
        if time.monotonic() > deadline:
            proc.kill()
            msg = "server did not start within 60 s"
            raise RuntimeError(msg)
        time.sleep(0.1)
