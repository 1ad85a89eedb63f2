"""Request and response bodies, one model per direction (``...In`` / ``...Public``).

Limits here are part of the API contract: they bound the work one request can ask for.
Times are integer steps or ISO 8601 instants (UTC when no offset is given); responses
give both, as ``{"step": 120, "time": "2026-12-13T21:02:00Z"}``.
"""

from __future__ import annotations

import datetime as dt
import re
from typing import Annotated, Any, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Discriminator, Field, Tag

from skylanes.service.crud import OPERATOR_NAME_PATTERN

__all__ = [
    "MAX_CONSTRAINTS",
    "MAX_GROUPS",
    "MAX_GROUP_SIZE",
    "MAX_PATH_VERTICES",
    "ConflictPublic",
    "DeliveryIn",
    "EndReason",
    "EventList",
    "EventPublic",
    "GroupOperationIn",
    "HealthPublic",
    "Instant",
    "OccupancyInterval",
    "OccupancyPublic",
    "OperationIn",
    "OperationList",
    "OperationPublic",
    "OperationSummary",
    "OperatorCreated",
    "OperatorIn",
    "OperatorPublic",
    "OperatorUpdate",
    "PathOperationIn",
    "RejectionPublic",
    "StateIn",
    "Step",
]

MAX_GROUPS = 32
MAX_GROUP_SIZE = 256
MAX_CONSTRAINTS = 64
MAX_PATH_VERTICES = 20_001
MAX_STEP = 2**40
"""Bound of step numbers in the API (far beyond any planning window; fits in int64)."""

Step = Annotated[int, Field(ge=-MAX_STEP, le=MAX_STEP, description="a time step")]


def _no_numbers(value: object) -> object:
    """Instants are ISO 8601 text: a number is a step, never Unix seconds."""
    if isinstance(value, int | float) or (isinstance(value, str) and _NUMERIC.match(value)):
        msg = "an instant must be an ISO 8601 date-time (numbers are steps)"
        raise ValueError(msg)
    return value


_NUMERIC = re.compile(r"^\s*[-+]?[0-9.eE+-]+\s*$")
Instant = Annotated[dt.datetime, BeforeValidator(_no_numbers)]
Steps = Annotated[int, Field(ge=0, le=MAX_STEP, description="a number of steps")]
Vertex = Annotated[int, Field(ge=0, le=2**31 - 1, description="a unit-graph vertex id")]
When = Annotated[
    Step | Instant,
    Field(description="an integer step or an ISO 8601 instant (UTC unless an offset is given)"),
]


class _In(BaseModel):
    model_config = ConfigDict(extra="forbid")


class PathIn(_In):
    """A proposed trajectory: a vertex per step from ``departure`` on."""

    departure: When
    vertices: list[Vertex] = Field(min_length=1, max_length=MAX_PATH_VERTICES)
    ground: list[bool] | None = Field(
        None,
        max_length=MAX_PATH_VERTICES - 1,
        description="per step: stands on the ground (only where it does not move)",
    )


class PathOperationIn(_In):
    """``Request(path)``: validated as VALIDATE_PATH."""

    path: PathIn


class MaxFlightIn(_In):
    """At most ``steps`` of flight from group ``start`` to group ``end``."""

    type: Literal["max_flight"]
    start: Annotated[int, Field(ge=0, lt=MAX_GROUPS)]
    end: Annotated[int, Field(ge=0, lt=MAX_GROUPS)]
    steps: Steps


class DeadlineIn(_In):
    """Reach group ``group`` no later than ``at``."""

    type: Literal["deadline"]
    group: Annotated[int, Field(ge=0, lt=MAX_GROUPS)]
    at: When


class DwellIn(_In):
    """Stay ``steps`` at the vertex of group ``group`` (on the ground, or hovering)."""

    type: Literal["dwell"]
    group: Annotated[int, Field(ge=0, lt=MAX_GROUPS)]
    steps: Annotated[int, Field(ge=0, le=86_400)]
    ground: bool = True


ConstraintIn = Annotated[MaxFlightIn | DeadlineIn | DwellIn, Field(discriminator="type")]


class GroupOperationIn(_In):
    """``Request(WG)``: one vertex of each group, in order, under the constraints."""

    waypoint_groups: list[
        Annotated[list[Vertex], Field(min_length=1, max_length=MAX_GROUP_SIZE)]
    ] = Field(min_length=2, max_length=MAX_GROUPS)
    earliest_departure: When | None = Field(None, description="default: the next step")
    constraints: list[ConstraintIn] = Field(default_factory=list, max_length=MAX_CONSTRAINTS)
    horizon_steps: Annotated[int, Field(ge=1, le=86_400)] | None = Field(
        None, description="cap on the whole flight, in steps from the earliest departure"
    )
    priority: int = Field(
        0,
        ge=0,
        le=100,
        description=(
            "0 (the default) to 100, at most the operator's max_priority: the request may "
            "take what operations of a lower priority hold until they are activated"
        ),
    )


def _operation_kind(body: object) -> str | None:
    """Which kind of request a body is, by its key: ``path`` or ``waypoint_groups``."""
    if isinstance(body, dict):
        if "path" in body:
            return "path"
        return "groups" if "waypoint_groups" in body else None
    if isinstance(body, PathOperationIn):
        return "path"
    return "groups" if isinstance(body, GroupOperationIn) else None


OperationIn = Annotated[
    Annotated[PathOperationIn, Tag("path")] | Annotated[GroupOperationIn, Tag("groups")],
    Discriminator(
        _operation_kind,
        custom_error_type="operation_kind",
        custom_error_message=(
            "a request has 'path' (a trajectory to validate) or 'waypoint_groups' (groups to plan)"
        ),
    ),
]
"""``Request(path)`` or ``Request(WG)``, told apart by their key; only the errors of the
kind a body is are reported."""


class DeliveryIn(_In):
    """The UAS-ECDS delivery request (paper Section IV): warehouses, client, chargers."""

    client: Vertex
    start_warehouses: list[Vertex] = Field(min_length=1, max_length=MAX_GROUP_SIZE)
    final_warehouses: list[Vertex] = Field(min_length=1, max_length=MAX_GROUP_SIZE)
    chargers: list[Vertex] = Field(default_factory=list, max_length=MAX_GROUP_SIZE)
    earliest_departure: When | None = Field(None, description="default: the next step")
    max_time_client: Annotated[int, Field(ge=1, le=86_400)]
    max_time_wf: Annotated[int, Field(ge=1, le=86_400)]
    battery: Annotated[int, Field(ge=1, le=86_400)]
    charge_time: Annotated[int, Field(ge=0, le=86_400)] = 0


class TimeStamp(BaseModel):
    """A step and the instant it starts."""

    step: int
    time: str


class VisitPublic(BaseModel):
    """Where and when the flight visits one waypoint group."""

    group: int
    vertex: int
    arrival: TimeStamp
    departure: TimeStamp


class TrajectoryPublic(BaseModel):
    """The approved trajectory: the unit vertex at each step from the departure."""

    departure: TimeStamp
    arrival: TimeStamp
    vertices: list[int]
    ground: list[bool]


EndReason = Literal["completed", "ended_early", "cancelled", "preempted", "diverted", "not_stored"]
"""Why an operation ended (see :data:`skylanes.service.db.END_REASONS`)."""
State = Literal["accepted", "activated", "nonconforming", "contingent", "ended"]
"""ASTM F3548's states: ``nonconforming`` (off its plan, being replanned) and
``contingent`` (holding: it reached neither its groups nor a landing site) are set by
the USS."""


class _Operation(BaseModel):
    id: str
    operator: str
    kind: Literal["path", "groups", "delivery"]
    state: State
    end_reason: EndReason | None = Field(
        None,
        description=(
            "completed (arrived), ended_early (ended by its operator in flight), cancelled "
            "(before its departure), preempted or diverted (by the USS)"
        ),
    )
    end: TimeStamp | None = Field(None, description="the step in which it ended")
    held_until: TimeStamp | None = Field(
        None,
        description=(
            "it holds (or held) the trajectory's resources of the steps from the departure "
            "to this one, excluded: the arrival unless it ended early; the departure if it "
            "held nothing; null if ended before this was recorded"
        ),
    )
    trajectory_version: int = Field(1, description="the version of the trajectory held")
    visits: list[VisitPublic]
    delivery_case: int | None = None
    created_at: dt.datetime
    affected_by: list[str] = Field(
        default_factory=list,
        description="ids of the zones in force that this operation crosses (approved before)",
    )


class EventPublic(BaseModel):
    """One state change of an operation, from the audit log."""

    id: int
    operation: str
    operator: str
    actor: str | None = Field(description="who made the change; null for the USS itself")
    from_state: State | None = Field(description="null when the operation was approved")
    to_state: State
    reason: str | None
    step: TimeStamp | None = Field(description="the step the change took effect in")
    trajectory_version: int
    at: dt.datetime = Field(description="when it was recorded")
    detail: dict[str, Any] | None = Field(
        None,
        description=(
            "what an in-flight event says besides its reason: the zones (affected_by_zone), "
            "the outcome, cause, version, first step planned again, landing site and why "
            "(replanned, diverted, contingent, unchanged), the deviation (nonconforming)"
        ),
    )


class EventList(BaseModel):
    """A page of the audit log, in the order it was recorded."""

    events: list[EventPublic]
    count: int


class OperationPublic(_Operation):
    """An operation as its operator sees it."""

    trajectory: TrajectoryPublic


class TrajectorySummary(BaseModel):
    """A trajectory in a listing: its span, and its steps as asked (``trajectory=``).

    ``compact``: ``vertex_runs`` are ``[vertex, count]`` (a vertex held ``count`` steps in a
    row counts once: hovering and ground steps make one run), ``ground_runs`` are
    ``[flag, count]`` over the steps. ``full``: ``vertices`` and ``ground`` as in
    :class:`TrajectoryPublic`. ``none``: neither.
    """

    departure: TimeStamp
    arrival: TimeStamp
    vertices: list[int] | None = None
    ground: list[bool] | None = None
    vertex_runs: list[tuple[int, int]] | None = None
    ground_runs: list[tuple[bool, int]] | None = None


class OperationSummary(_Operation):
    """An operation in a listing."""

    trajectory: TrajectorySummary


class OperationList(BaseModel):
    """A page of operations: at most ``limit``, and at most ``max_list_bytes`` of them."""

    operations: list[OperationSummary]
    count: int
    next_offset: int | None = Field(
        None, description="ask again with offset=next_offset for the rest"
    )


class ConflictPublic(BaseModel):
    """The first conflict: at ``step`` the ``resource`` is blocked by ``blocking_resource``."""

    step: int
    time: str
    resource: int
    blocking_resource: int
    held_by_same_operator: bool
    holder_operation: str | None = Field(
        None, description="the blocking operation's id, given only when it is the caller's"
    )


class RejectionPublic(BaseModel):
    """Why a request was rejected (HTTP 409)."""

    detail: str
    reason: str
    kind: str
    conflict: ConflictPublic | None = None
    zone: str | None = Field(None, description="the zone behind a rejection with reason zone")
    zones: list[str] = Field(
        default_factory=list,
        description="every zone behind a rejection with reason zone (zone is the first): for "
        "a search, the zones its plan with the zones disregarded would cross",
    )


class StateIn(_In):
    """A state change (ASTM F3548 naming): ``accepted -> activated -> ended``."""

    state: Literal["activated", "ended"]


class OperatorIn(_In):
    """A new operator."""

    name: str = Field(min_length=1, max_length=128, pattern=OPERATOR_NAME_PATTERN)
    role: Literal["operator", "authority", "admin"] = "operator"
    max_priority: int = Field(0, ge=0, le=100, description="the highest priority it may ask for")


class OperatorUpdate(_In):
    """Enable or disable an operator, or set the highest priority it may ask for."""

    disabled: bool | None = None
    max_priority: int | None = Field(None, ge=0, le=100)


class OperatorPublic(BaseModel):
    """An operator (never its key)."""

    id: int
    name: str
    role: str
    disabled: bool
    max_priority: int = 0
    created_at: dt.datetime


class OperatorCreated(OperatorPublic):
    """A new operator with its API key, shown this once."""

    api_key: str


class OccupancyStep(BaseModel):
    """Resources in use during one step."""

    step: int
    time: str
    resources: list[int]


class OccupancyInterval(BaseModel):
    """Traffic per street during ``interval_steps`` steps from ``start``."""

    start: TimeStamp
    streets: list[int] = Field(description="street ids (the segments of /v1/graph)")
    operations: list[int] = Field(
        description="per street: how many operations use it during the interval"
    )


class OccupancyPublic(BaseModel):
    """Occupancy of a window: counts per street and interval, or resources per step.

    ``view=streets`` (anyone): ``intervals``. ``view=resources`` (authorities and admins):
    ``steps``, with edge ids ``0 .. E-1`` and hover points ``E + v``. A page holds at most
    ``occupancy_page_entries`` numbers; ``next`` is the ``from`` of the next page.
    """

    now: TimeStamp
    view: Literal["streets", "resources"]
    n_edges: int
    interval_steps: int | None = None
    intervals: list[OccupancyInterval] | None = None
    steps: list[OccupancyStep] | None = None
    next: int | None = Field(None, description="ask again with from=next for the rest")


class HealthPublic(BaseModel):
    """Liveness; with a valid key, a few facts too."""

    status: Literal["ok", "lagging"]
    now: TimeStamp | None = None
    operations_in_airspace: int | None = None
    hover: str | None = None
    semantics: str | None = None
    step_seconds: float | None = None
    log_behind_changes: int | None = Field(
        None,
        description=(
            "several servers on one PostgreSQL database: changes of the others not "
            "applied here yet"
        ),
    )
    log_lag_seconds: float | None = Field(
        None,
        description=(
            "several servers on one PostgreSQL database: seconds since this server's "
            "airspace was last known to hold every committed change (0: up to date); "
            "past max_lag_s it approves nothing and /healthz answers 503 (lagging)"
        ),
    )


# -- in flight ---------------------------------------------------------------------------
MAX_POSITIONS = 100


class ReportedPosition(_In):
    """Where the drone is now (WGS 84, altitude in the flight graph's datum)."""

    lon: Annotated[float, Field(ge=-180, le=180)]
    lat: Annotated[float, Field(ge=-90, le=90)]
    altitude_m: Annotated[float, Field(ge=-1000, le=100_000)]


class ReplanIn(_In):
    """A replan: from the plan, or from where the drone is (off its plan)."""

    position: ReportedPosition | None = Field(
        None,
        description=(
            "where the drone is now, when it is off its plan: it rejoins the graph at the "
            "nearest unit vertex it can reach by the first step planned again"
        ),
    )


class ReplanPublic(BaseModel):
    """What a replan did, and the operation as it is now."""

    outcome: Literal["rerouted", "diverted", "holding", "landed", "cancelled", "unchanged"]
    version: int = Field(description="the trajectory version the operation now holds")
    since: TimeStamp = Field(description="the first step planned again (before it, unchanged)")
    landing: int | None = Field(None, description="a diverted operation's landing site")
    reason: str | None = Field(
        None, description="why the groups (and the landing sites) could not be reached"
    )
    operation: OperationPublic


class VersionPublic(BaseModel):
    """One numbered trajectory of an operation."""

    version: int
    outcome: Literal["approved", "rerouted", "diverted", "holding", "landed", "cancelled"]
    cause: str | None = Field(
        description="operator, zone, telemetry, comm_loss or hold (a holding one retried)"
    )
    rejoined: bool = Field(
        default=False, description="the drone was off its plan and rejoins the graph at since"
    )
    landing: int | None = Field(None, description="the landing site of a diverted or landed one")
    since: TimeStamp | None = Field(description="the first step planned again (none: approved)")
    planned_at: TimeStamp | None = Field(description="the present step when it was planned")
    reason: str | None
    trajectory: TrajectoryPublic
    visits: list[VisitPublic]


class VersionList(BaseModel):
    """Every trajectory of an operation, oldest first; the last is the one it holds."""

    versions: list[VersionPublic]
    count: int


class PositionIn(_In):
    """Where the drone was at an instant (WGS 84, altitude above the ground)."""

    time: When
    lon: Annotated[float, Field(ge=-180, le=180)]
    lat: Annotated[float, Field(ge=-90, le=90)]
    altitude_m: Annotated[float, Field(ge=-1000, le=100_000)]


class TelemetryIn(_In):
    """Positions of one operation's drone, oldest first."""

    positions: list[PositionIn] = Field(min_length=1, max_length=MAX_POSITIONS)


class PositionPublic(BaseModel):
    """A reported position, as stored."""

    time: dt.datetime
    lon: float
    lat: float
    altitude_m: float
    received_at: dt.datetime


class TelemetryAnswer(BaseModel):
    """Positions stored, and what the USS made of them."""

    stored: int
    state: State = Field(description="the operation's state after them")
    trajectory_version: int


class TelemetryList(BaseModel):
    """An operation's reported positions, in the order received."""

    positions: list[PositionPublic]
    count: int
