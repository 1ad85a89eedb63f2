"""Every exception skylanes raises, in one tree whose branches say what went wrong.

- :class:`InputError`: the caller's input is wrong (a bad parameter, map, graph file,
  request, schedule or output path), or it asks for a part of skylanes whose optional
  dependencies are not installed (:class:`MissingExtraError`). The command line answers
  with one line and exit code 2; the HTTP service with 422.
- :class:`NotFoundError`: the input names something that does not exist (an operation
  that holds nothing). Exit code 2; HTTP 404.
- :class:`RefusalError`: the input is well formed but the rules refuse it: the airspace
  (a resource is not available) or an operation's life cycle (an operation that has ended
  cannot be activated). Exit code 1; HTTP 409 (429 for an operator over its quotas,
  :class:`QuotaError`).
- :class:`ServiceError`: the system's own trouble, not the caller's: storage that failed,
  a database in use by another server, storage that disagrees with the settings, an
  airspace out of room. Exit code 1; HTTP 503.

The command line and the service read :attr:`SkylanesError.exit_code` and
:attr:`SkylanesError.http_status` from the class, so a new error gets the right answer
everywhere by choosing its branch.

Examples
--------
>>> from skylanes.errors import AllocationError, InputError, ParameterError
>>> issubclass(ParameterError, InputError), ParameterError.http_status
(True, 422)
>>> AllocationError.http_status, AllocationError.exit_code
(409, 1)
"""

from __future__ import annotations

from typing import Any, ClassVar, Protocol


class _Described(Protocol):
    def describe(self) -> str: ...


__all__ = [
    "AirspaceFullError",
    "AllocationError",
    "BusyError",
    "DatabaseInUseError",
    "DssConflictError",
    "DssUnavailableError",
    "EndedIntentError",
    "ForbiddenError",
    "GraphFileError",
    "InputError",
    "InvalidRequestError",
    "InvalidZoneError",
    "LaggingError",
    "MapError",
    "MapFormatError",
    "MapNotFoundError",
    "MissingExtraError",
    "MissingIntentsError",
    "NameTakenError",
    "NoDrivableRoadsError",
    "NoTelemetryError",
    "NotFoundError",
    "NotJsonError",
    "OutputError",
    "ParameterError",
    "QuotaError",
    "RefusalError",
    "ReplicaDoubtError",
    "ScheduleError",
    "ServiceError",
    "ServiceStateError",
    "SkylanesError",
    "StaleAirspaceError",
    "StorageError",
    "TransitionError",
    "UnauthorizedError",
    "UnknownOperationError",
    "UnknownOperatorError",
    "UnknownZoneError",
    "WorkBudgetError",
    "ZoneFileError",
]


class SkylanesError(Exception):
    """Base class of every error skylanes raises."""

    exit_code: ClassVar[int] = 1
    """The command line's exit code for this error."""
    http_status: ClassVar[int] = 500
    """The HTTP status the service answers this error with."""
    reason: ClassVar[str] = "error"
    """A short machine-readable word for the HTTP body's ``reason``."""


# -- bad input -------------------------------------------------------------------------
class InputError(SkylanesError, ValueError):
    """The caller's input is wrong: exit code 2, HTTP 422."""

    exit_code = 2
    http_status = 422
    reason = "invalid"


class ParameterError(InputError):
    """A numeric or structural parameter is out of its domain (e.g. ``d <= 0``)."""


class MapError(InputError):
    """A map source could not be turned into a flight graph."""


class MapNotFoundError(MapError, FileNotFoundError):
    """A map file does not exist or cannot be read."""


class MapFormatError(MapError):
    """A map source has an unknown format or malformed content (e.g. a bad grid spec)."""


class NoDrivableRoadsError(MapError):
    """A map holds no drivable road of the kept highway classes (after any crop)."""


class GraphFileError(InputError):
    """A saved graph file is missing, corrupt, or of an incompatible version."""


class InvalidRequestError(InputError):
    """A request or trajectory is malformed.

    For example an unknown vertex, an empty group, an illegal step, non-consecutive times,
    or a departure in the past of the airspace.
    """


class NotJsonError(InputError):
    """A body that JSON (RFC 8259) does not allow: ``NaN``, ``Infinity``, ``1e400``."""


class InvalidZoneError(InputError):
    """An airspace constraint (zone) is malformed.

    For example a self-intersecting or degenerate polygon, an empty altitude band, a window
    that ends before it starts, an announcement after the start, or a zone past the size
    limits (1,000 vertices, 10,000 km²).
    """


class ZoneFileError(InvalidZoneError):
    """A zone file is missing, unreadable, or neither GeoJSON nor EUROCAE ED-269 JSON."""


class WorkBudgetError(InputError):
    """A request needs more search work (labels, memory) than the budget it was given.

    Raised before the search when the request cannot fit the budget at all, and when a
    search spends the budget without an answer (the request is refused, not capped).
    """

    reason = "work_budget"


class ScheduleError(InputError):
    """A schedule table is unreadable or inconsistent (missing columns, gaps in time)."""


class OutputError(InputError, OSError):
    """An output file cannot be written (missing directory, a directory in the way, ...)."""


class MissingExtraError(InputError):
    """A command or function needs an optional extra that is not installed.

    ``extra`` is the name to install (``pip install 'skylanes[EXTRA]'``), ``module`` the
    first of its packages found missing.
    """

    reason = "missing_extra"

    def __init__(self, what: str, extra: str, module: str) -> None:
        super().__init__(
            f"{what} needs the {extra!r} extra ({module} is not installed): "
            f"pip install 'skylanes[{extra}]'"
        )
        self.extra = extra
        self.module = module


# -- names that do not exist -----------------------------------------------------------
class NotFoundError(SkylanesError, LookupError):
    """The input names something that does not exist: exit code 2, HTTP 404."""

    exit_code = 2
    http_status = 404
    reason = "not_found"


class UnknownOperationError(NotFoundError, KeyError):
    """No operation with this id holds resources in the airspace."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""  # (KeyError would quote it)


class EndedIntentError(NotFoundError):
    """An operation has ended: ASTM F3548 keeps no operational intent of it."""


class UnknownOperatorError(NotFoundError):
    """No operator has this name."""


class UnknownZoneError(NotFoundError, KeyError):
    """No zone with this id is in the airspace (or the service)."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""  # (KeyError would quote it)


# -- refusals by the rules -------------------------------------------------------------
class RefusalError(SkylanesError):
    """Well-formed input that the airspace or the life cycle refuses: exit 1, HTTP 409."""

    exit_code = 1
    http_status = 409
    reason = "refused"


class AllocationError(RefusalError):
    """A trajectory could not be allocated because a resource is not available.

    ``conflict`` is the :class:`skylanes.plans.Conflict` that says where and with whom.
    """

    reason = "conflict"

    def __init__(self, conflict: _Described) -> None:
        super().__init__(conflict.describe())
        self.conflict = conflict


class NameTakenError(RefusalError):
    """A name that must be unique (an operator's) is taken."""

    reason = "name_taken"


class ForbiddenError(RefusalError):
    """The caller may see this but not change it (HTTP 403)."""

    http_status = 403
    reason = "forbidden"


class UnauthorizedError(RefusalError):
    """A caller that cannot be identified: no credentials, or ones not valid (HTTP 401)."""

    http_status = 401
    reason = "unauthorized"


class NoTelemetryError(RefusalError):
    """An operation whose drone has not been heard yet: no position to share (HTTP 412)."""

    http_status = 412
    reason = "no_telemetry"


class TransitionError(RefusalError):
    """A state change the operation's life cycle does not allow."""

    reason = "invalid_transition"


class QuotaError(RefusalError):
    """An operator is over one of its limits (the service's quotas): HTTP 429.

    ``retry_after`` is the number of seconds after which the same request may pass
    (sent as ``Retry-After``).
    """

    http_status = 429
    reason = "quota"

    def __init__(self, message: str, *, retry_after: float) -> None:
        super().__init__(message)
        self.retry_after = retry_after


# -- the system's own trouble ----------------------------------------------------------
class ServiceError(SkylanesError):
    """Trouble of the system itself, not of the caller's input: exit 1, HTTP 503."""

    exit_code = 1
    http_status = 503
    reason = "unavailable"


class StorageError(ServiceError):
    """Storage failed (the commit of a batch of new operations, for example)."""


class DatabaseInUseError(ServiceError):
    """Another ``skylanes serve`` holds this database."""


class ServiceStateError(ServiceError):
    """Storage and settings disagree (another map, hover policy or step), or are corrupt."""


class AirspaceFullError(ServiceError):
    """The airspace's storage cannot grow any more (the block pool is full)."""


class BusyError(ServiceError):
    """The service has no room to take the request now; ``retry_after`` seconds may help."""

    reason = "busy"

    def __init__(self, message: str, retry_after: int = 1) -> None:
        super().__init__(message)
        self.retry_after = retry_after


class StaleAirspaceError(BusyError):
    """Another server changed the shared airspace meanwhile: the change may be tried again."""

    reason = "stale"


class ReplicaDoubtError(ServiceStateError):
    """A change of another server that this server's airspace cannot take in place.

    Raised and caught inside the service (the airspace is rebuilt from storage instead);
    it never reaches a client.
    """


class DssUnavailableError(ServiceError):
    """The DSS or a peer USS did not answer as ASTM F3548 says (down, 5xx, garbled).

    An approval that needs it is refused: it could not be coordinated.
    """

    reason = "dss_unavailable"


class DssConflictError(RefusalError):
    """The DSS kept refusing a reference (other intents it holds were not yet known here)."""

    reason = "dss_conflict"


class MissingIntentsError(DssConflictError):
    """The DSS refused a reference: the intents it names (``missing``) are not known here.

    Raised and caught inside the service (they are fetched, and the request planned
    again around them); a client sees :class:`DssConflictError` only if it keeps happening.
    """

    def __init__(self, message: str, missing: list[Any]) -> None:
        super().__init__(message)
        self.missing = missing


class LaggingError(BusyError):
    """The server is too far behind the shared log of changes to approve anything now."""

    reason = "lagging"
