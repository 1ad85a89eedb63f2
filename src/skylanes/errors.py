"""Typed exceptions raised by skylanes.

Every error that bad input can cause is a subclass of :class:`SkylanesError`, so callers
(and the CLI, which turns them into one-line messages with exit code 2) can catch them all
at once while still telling them apart.
"""

from __future__ import annotations

__all__ = [
    "GraphFileError",
    "InvalidRequestError",
    "MapError",
    "MapFormatError",
    "MapNotFoundError",
    "NoDrivableRoadsError",
    "OutputError",
    "ParameterError",
    "ScheduleError",
    "SkylanesError",
]


class SkylanesError(Exception):
    """Base class of every error skylanes raises on bad input."""


class ParameterError(SkylanesError, ValueError):
    """A numeric or structural parameter is out of its domain (e.g. ``d <= 0``)."""


class MapError(SkylanesError):
    """A map source could not be turned into a flight graph."""


class MapNotFoundError(MapError, FileNotFoundError):
    """A map file does not exist or cannot be read."""


class MapFormatError(MapError, ValueError):
    """A map source has an unknown format or malformed content (e.g. a bad grid spec)."""


class NoDrivableRoadsError(MapError, ValueError):
    """A map holds no drivable road of the kept highway classes (after any crop)."""


class GraphFileError(SkylanesError, ValueError):
    """A saved graph file is missing, corrupt, or of an incompatible version."""


class InvalidRequestError(SkylanesError, ValueError):
    """A request or trajectory is malformed.

    For example an unknown vertex, an empty group, an illegal step, non-consecutive times,
    or a departure in the past of the airspace.
    """


class ScheduleError(SkylanesError, ValueError):
    """A schedule table is unreadable or inconsistent (missing columns, gaps in time)."""


class OutputError(SkylanesError, OSError):
    """An output file cannot be written (missing directory, a directory in the way, ...)."""
