"""``skylanes serve`` that stops for good inside the first transaction storing replans.

For the crash test of a peer's notification: the rows of the rerouting batch (zones,
new versions, events) are written, not committed, when the file ``SKYLANES_TEST_MARK``
is created; the server then waits to be killed. Run as ``python -m
tests.service.uss.paused_serve serve ...`` (the arguments of ``skylanes``).
"""

from __future__ import annotations

import os
import sys
import threading
from pathlib import Path
from typing import Any

from skylanes.cli import main
from skylanes.service import crud

_store = crud.store_replans


def _paused(session: Any, **kwargs: Any) -> None:
    _store(session, **kwargs)
    session.flush()  # (the rows written, the transaction still open)
    Path(os.environ["SKYLANES_TEST_MARK"]).touch()
    threading.Event().wait()  # (until SIGKILL)


if __name__ == "__main__":
    crud.store_replans = _paused  # type: ignore[assignment]
    sys.exit(main())
