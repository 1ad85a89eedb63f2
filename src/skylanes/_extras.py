"""The optional extras of the package and a check that one is installed.

The core (graph, airspace, planners, verify, simulator, delivery and their commands) needs
only the package's own dependencies; ``skylanes[service]`` adds the HTTP service and
``skylanes[experiments]`` the Dask sweeps. Code that needs an extra imports its packages
where it uses them and calls :func:`require_extra` first, so that a missing one is
reported with the name to install.

Examples
--------
>>> require_extra("skylanes graph-stats", "no-such-extra")
Traceback (most recent call last):
...
KeyError: 'no-such-extra'
"""

from __future__ import annotations

import importlib.util

from skylanes.errors import MissingExtraError

__all__ = ["EXTRAS", "require_extra"]

EXTRAS: dict[str, tuple[str, ...]] = {
    "service": (
        "fastapi",
        "fastapi_offline",
        "uvicorn",
        "sqlalchemy",
        "pydantic",
        "pydantic_settings",
        "prometheus_client",
    ),
    "experiments": ("dask", "distributed", "dask_jobqueue"),
}
"""The top-level modules each extra provides that its code imports."""


def _installed(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):  # a blocked or half-imported module
        return False


def require_extra(what: str, extra: str) -> None:
    """Raise :class:`~skylanes.errors.MissingExtraError` if ``extra`` is not installed.

    Parameters
    ----------
    what
        What needs it, for the message (``"skylanes experiment"``).
    extra
        A key of :data:`EXTRAS`.
    """
    for module in EXTRAS[extra]:
        if not _installed(module):
            raise MissingExtraError(what, extra, module)
